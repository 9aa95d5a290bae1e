"""MCAP bridge: real G1 logs (ROS 2) into dwmp datasets, dataset episodes out to Foxglove / Rerun.

- :mod:`.ros2_import`: ``dwmp import-mcap`` — resampling onto the 50 Hz wire format (method in
  its docstring), episodes written by the collector's ``EpisodeWriter``.
- :mod:`.topic_map`: the ``--map`` YAML (topics per role, joint names, frames).
- :mod:`.messages`: raw messages -> numbers per role (mcap_ros2 / mcap_protobuf decoders, checked fast paths).
- :mod:`.reader`: damaged-file detection and partial reading.
- :mod:`.foxglove_export`: ``dwmp export-mcap`` — protobuf messages in Foxglove schemas.
- :mod:`.ros2_msgs`: standard ROS 2 message definitions and a real ROS 2 log writer (tests, benchmarks).
"""
