"""Slot ``undistort``: detections into undistorted normalised image coordinates (``/undistort/points``)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mvcap.pipeline.stages.base import Stage, frame_header
from mvcap.pipeline.stages.keypoints2d import DETECTIONS
from mvcap.pipeline.topics import Batch, Field, TopicSpec

__all__ = [
    "NORMALIZED",
    "UndistortStage",
]

NORMALIZED = TopicSpec(
    "/undistort/points", "mvcap.NormalizedPoints",
    "Undistorted normalised image coordinates (x/z, y/z in each camera frame), null where not detected.",
    (Field("points", ("C", 21, 2), "float", "normalised x, y per camera and keypoint", nullable=True),),
    per_camera_names=True,
)


class UndistortStage(Stage):
    """Pixels of the distorted image -> undistorted normalised coordinates, per camera."""

    slot, method = "undistort", "newton"
    reads = (DETECTIONS.topic,)
    writes = (NORMALIZED,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        detections = inputs[DETECTIONS.topic]
        pixels = detections["points"]
        normalized = np.stack(
            [camera.undistort_points(pixels[:, c]) for c, camera in enumerate(self.context.rig.cameras)], axis=1
        )
        return {NORMALIZED.topic: frame_header(detections) | {"points": normalized}}


