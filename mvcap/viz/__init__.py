"""What a viewer shows of a run: the 3D hand scene, image annotations and the Foxglove layout.

- :mod:`~mvcap.viz.scene`: the palm frame, the hand scene and the per-camera annotations of each frame.
- :mod:`~mvcap.viz.layout`: the ``layout.json`` of a run (Foxglove and Lichtblick).

The camera encoders shared with the session and calibration writers are in :mod:`mvcap.formats.foxglove`.

May import: :mod:`mvcap.formats` and below.
"""
