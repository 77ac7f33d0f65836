"""File formats: MCAP, the recorded session, ROS 2 bags, videos, calibration files and Foxglove messages.

- :mod:`~mvcap.formats.mcap_io`: the MCAP reader and writer (JSON and protobuf channels, bounded reads), gathered
  from :mod:`~mvcap.formats.mcap_writer` (atomic, deterministic writing), :mod:`~mvcap.formats.mcap_reader`
  (guarded reading, decoding, :func:`~mvcap.formats.mcap_reader.decode_all`) and
  :mod:`~mvcap.formats.mcap_records` (bounded parsing of records and chunks).
- :mod:`~mvcap.formats.session`: the session format (docs/session-format.md): reader, frame records, frame
  grouping; it re-exports :mod:`~mvcap.formats.session_schema` (topic and schema names, JSON schemas, the
  camera-name rule) and :mod:`~mvcap.formats.session_writer` (the writer).
- :mod:`~mvcap.formats.session_summary`: what ``mvcap info`` reports about a session.
- :mod:`~mvcap.formats.foxglove`: Foxglove encoders every writer shares (camera calibration, /tf, frustums).
- :mod:`~mvcap.formats.rig_io`: mvcap's calibration YAML and anipose's TOML.
- :mod:`~mvcap.formats.calib_import`: foreign calibrations (anipose, FreeMoCap, Pose2Sim, OpenCV, handpose3d).
- :mod:`~mvcap.formats.video_import`: videos into sessions.
- :mod:`~mvcap.formats.ros2`: ROS 2 bags into sessions, re-exporting :mod:`~mvcap.formats.ros2_bag` (the bag as an
  image source), :mod:`~mvcap.formats.ros2_images` (raw images to PNG) and :mod:`~mvcap.formats.ros2_topics`
  (message definitions, topic-to-camera rules, errors).

May import: :mod:`mvcap.hand` (keypoint names), :mod:`mvcap.geometry` and the basics.
"""
