"""Geometry: the camera model, rotations, rigid fits, triangulation and the robust (LMS) pose estimators.

Pure functions on arrays, vectorised over frames and points, in metres and radians, with OpenCV's camera
convention ``x_cam = R x_world + t``. Nothing here knows about hands, files or the pipeline.

- :mod:`~mvcap.geometry.camera`: :class:`~mvcap.geometry.camera.Camera` (pinhole + OpenCV distortion) and
  :class:`~mvcap.geometry.camera.Rig`.
- :mod:`~mvcap.geometry.rotations`: matrix <-> quaternion ``[x, y, z, w]``.
- :mod:`~mvcap.geometry.rigid`: least-squares rigid fits (Kabsch/Umeyama) and the nearest rotation.
- :mod:`~mvcap.geometry.triangulation`: DLT and robust multi-view triangulation with covariance.
- :mod:`~mvcap.geometry.pose`: Least Median of Squares rigid pose (3D-3D) and Haralick's 2D-3D pose.
- :mod:`~mvcap.geometry.errors`: :class:`~mvcap.geometry.errors.GeometryError` (an ``MvcapError`` and a
  ``ValueError``) and its subclasses ``CalibrationError``, ``TriangulationError`` and ``PoseError``.

May import: numpy, scipy, OpenCV and :mod:`mvcap.errors`, :mod:`mvcap.validate`.
"""
