"""Slot ``triangulate``: 3D keypoints from the views, by DLT or robustly (``/triangulate/points3d``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mvcap.geometry.triangulation import extrinsic_matrices, reprojection_errors, triangulate_dlt
from mvcap.pipeline.stages.base import Stage, frame_header
from mvcap.pipeline.stages.keypoints2d import DETECTIONS
from mvcap.pipeline.stages.params import Param, flag, integer, number
from mvcap.pipeline.stages.undistort import NORMALIZED
from mvcap.pipeline.topics import Batch, Field, TopicSpec

__all__ = [
    "POINTS3D",
    "DltTriangulateStage",
    "RobustTriangulateStage",
]

POINTS3D = TopicSpec(
    "/triangulate/points3d", "mvcap.Points3D",
    "Triangulated keypoints (world, metres), null with fewer than min_views views.",
    (
        Field("points", (21, 3), "float", "x, y, z world metres", nullable=True),
        Field("n_views", (21,), "int", "number of views used"),
        Field("reprojection_error_px", (21, "C"), "float", "reprojection error per camera, px", nullable=True),
        Field("inlier_views", (21, "C"), "bool", "views used for the point"),
        Field("covariance", (21, 3, 3), "float", "3D covariance from the reprojection model and the 2D noise, m^2 "
              "(method robust; null for dlt)", nullable=True),
    ),
    per_camera_names=True,
)


class _TriangulateStage(Stage):
    """What both triangulation methods share: the count of keypoints left untriangulated."""

    slot = "triangulate"
    writes = (POINTS3D,)
    _keypoints = 0
    _untriangulated = 0

    def summary(self) -> dict[str, Any]:
        return {"keypoints": self._keypoints, "untriangulated (fewer than min_views views)": self._untriangulated}

    def _count(self, points: np.ndarray) -> None:
        self._keypoints += points.shape[0] * points.shape[1]
        self._untriangulated += int(np.count_nonzero(~np.isfinite(points[..., 0])))


class DltTriangulateStage(_TriangulateStage):
    """Linear (DLT) triangulation over all views of every keypoint, the least-squares baseline."""

    method = "dlt"
    # At least two rays meet in a point; 256 views is beyond any rig (a larger count only leaves every point NaN).
    defaults: ClassVar[dict[str, Param]] = {"min_views": integer(2, 2, 256)}
    reads = (NORMALIZED.topic, DETECTIONS.topic)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        normalized = inputs[NORMALIZED.topic]["points"]  # (B, C, 21, 2)
        pixels = inputs[DETECTIONS.topic]["points"]
        rig = self.context.rig
        extrinsics = extrinsic_matrices(rig)
        per_point = np.swapaxes(normalized, 1, 2)  # (B, 21, C, 2)
        valid = np.all(np.isfinite(per_point), axis=-1)
        n_views = valid.sum(axis=-1)
        points = triangulate_dlt(extrinsics, per_point, valid)
        points[n_views < max(2, self.params["min_views"])] = np.nan
        errors = reprojection_errors(rig, points, np.swapaxes(pixels, 1, 2))
        self._count(points)
        return {POINTS3D.topic: frame_header(inputs[NORMALIZED.topic]) | {
            "points": points,
            "n_views": np.where(np.isfinite(points[..., 0]), n_views, 0),
            "reprojection_error_px": errors,
            "inlier_views": valid & np.isfinite(points[..., :1]),
            "covariance": np.full(points.shape + (3,), np.nan),
        }}


class RobustTriangulateStage(_TriangulateStage):
    """Outlier-proof triangulation: best-supported camera pair per point, refit on the consistent views.

    See :func:`mvcap.geometry.triangulation.triangulate_robust`; detection scores weight the refit.
    """

    method = "robust"
    defaults: ClassVar[dict[str, Param]] = {
        # Pixel distances: positive (null gate: 6.07 noise_px); 10^6 px is far beyond any image.
        "threshold_px": number(None, 0.0, 1e6, low_open=True),
        "noise_px": number(1.0, 0.0, 1e6, low_open=True),
        "min_views": integer(2, 2, 256),  # as for dlt
        # Hypotheses per point; the work is bounded by the rig's pairs anyway (32640 = all pairs of 256 cameras).
        "max_pairs": integer(28, 1, 32_640),
        "refine": flag(True),
    }
    reads = (DETECTIONS.topic,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        from mvcap.geometry.triangulation import triangulate_robust

        detections = inputs[DETECTIONS.topic]
        pixels = np.swapaxes(detections["points"], 1, 2)  # (B, 21, C, 2)
        scores = np.swapaxes(detections["scores"], 1, 2)
        result = triangulate_robust(
            self.context.rig, pixels, scores, threshold_px=self.params["threshold_px"],
            noise_px=self.params["noise_px"], min_views=self.params["min_views"],
            max_pairs=self.params["max_pairs"], refine=self.params["refine"], seed=self.context.seed,
        )
        self._count(result.points)
        return {POINTS3D.topic: frame_header(detections) | {
            "points": result.points,
            "n_views": result.n_views,
            "reprojection_error_px": result.reprojection_error_px,
            "inlier_views": result.inliers,
            "covariance": result.covariance,
        }}


