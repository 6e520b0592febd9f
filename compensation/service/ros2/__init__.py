"""The ROS 2 wire profile's pieces: ROS 2 names and type hashes on zenoh as rmw_zenoh writes them
(``names``), ronaf's messages in CDR (``codec``) and a ROS 2 node on a zenoh session (``node``).
``service.profiles`` puts them behind the same interface as ronaf's own wire."""
