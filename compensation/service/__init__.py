"""The service layer: the wire, the zenoh nodes (streamer, simulated cell), recording, real-time settings."""
