"""File formats: MCAP, the recorded session, ROS 2 bags, videos, calibration files and Foxglove messages.

- :mod:`~mvcap.formats.mcap_io`: the MCAP reader and writer (JSON and protobuf channels, bounded reads).
- :mod:`~mvcap.formats.session`: the session format (docs/session-format.md): writer, reader, frame grouping.
- :mod:`~mvcap.formats.foxglove`: Foxglove encoders every writer shares (camera calibration, /tf, frustums).
- :mod:`~mvcap.formats.rig_io`: mvcap's calibration YAML and anipose's TOML.
- :mod:`~mvcap.formats.calib_import`: foreign calibrations (anipose, FreeMoCap, Pose2Sim, OpenCV, handpose3d).
- :mod:`~mvcap.formats.video_import`, :mod:`~mvcap.formats.ros2`: videos and ROS 2 bags into sessions.

May import: :mod:`mvcap.hand` (keypoint names), :mod:`mvcap.geometry` and the basics.
"""
