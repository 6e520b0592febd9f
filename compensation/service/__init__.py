"""The service layer: the wire and its profiles (ronaf's own, ROS 2), the streamer, recording, certificates, real-time
settings."""
