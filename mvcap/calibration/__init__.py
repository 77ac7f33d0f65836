"""Rig calibration from board footage: boards, corner detection, intrinsics, extrinsics, the report.

- :mod:`~mvcap.calibration.board`: ChArUco and chessboard definitions (``board.yaml``) and corner detection.
- :mod:`~mvcap.calibration.calibrate`: ``mvcap calibrate``: reading the footage, intrinsics, the report, the
  calibration MCAP.
- :mod:`~mvcap.calibration.bundle`: the camera graph, the initial extrinsics and the sparse bundle adjustment.

May import: :mod:`mvcap.formats` and below (not the simulator, the viewer scene or the pipeline).
"""
