"""2D hand detection: MediaPipe's hand landmarker and the model file it needs.

- :mod:`~mvcap.detection.models`: ``mvcap models fetch``, building the ``.task`` file from a wheel, with hashes.
- :mod:`~mvcap.detection.landmarker`: :class:`~mvcap.detection.landmarker.HandDetector` and the choice of the
  tracked hand.

May import: :mod:`mvcap.formats` and below.
"""
