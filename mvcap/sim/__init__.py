"""Simulation: sessions with ground truth, rendered images, and calibration boards as cameras see them.

- :mod:`~mvcap.sim.simulate`: ``mvcap simulate``: rigs, hand motion, detections with noise and outliers.
- :mod:`~mvcap.sim.render`: the hand drawn into a camera's image.
- :mod:`~mvcap.sim.boards`: ``mvcap simulate-boards``: board poses and rendered board images.

May import: :mod:`mvcap.calibration` (board definitions), :mod:`mvcap.formats` and below; never the pipeline.
"""
