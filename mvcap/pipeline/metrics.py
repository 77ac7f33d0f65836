"""Accuracy against ground truth: keypoint, palm-pose and joint-angle errors (vectorised over frames)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from mvcap.geometry.camera import Rig
from mvcap.geometry.rotations import matrices_from_quaternions_xyzw
from mvcap.pipeline.stages.keypoints2d import DETECTIONS
from mvcap.pipeline.stages.solve import ITERATIONS, STATE
from mvcap.pipeline.topics import Batch

__all__ = [
    "METRICS_SCHEMA",
    "joint_rmse_deg",
    "metric_rows",
    "mpjpe_mm",
    "rotation_error_deg",
]


def mpjpe_mm(fitted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Mean per-joint position error, mm: fitted and true keypoints, shape (..., 21, 3) -> (...)."""
    return np.mean(np.linalg.norm(np.asarray(fitted) - np.asarray(truth), axis=-1), axis=-1) * 1e3


def rotation_error_deg(rotation: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Angle of ``truth^T rotation``, degrees: rotations shape (..., 3, 3) -> (...)."""
    relative = np.einsum("...ji,...jk->...ik", np.asarray(truth), np.asarray(rotation))
    cosine = (np.trace(relative, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def joint_rmse_deg(angles: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Root-mean-square joint-angle error over the joints, degrees: shape (..., 20) -> (...)."""
    return np.degrees(np.sqrt(np.mean((np.asarray(angles) - np.asarray(truth)) ** 2, axis=-1)))


METRICS_SCHEMA = {
    "title": "mvcap.Metrics",
    "description": "Per-frame figures for the Plot panel; null where not defined for the frame.",
    "type": "object",
    "properties": {
        "frame": {"type": "integer"},
        "timestamp_ns": {"type": "integer"},
        "solved": {"type": "integer", "description": "1 if the frame was solved"},
        "reproj_err_px": {"type": ["number", "null"], "description": "median reprojection error of the fit, px"},
        "n_inliers": {"type": "integer", "description": "keypoints used by the fit"},
        "error_mm": {"type": ["number", "null"], "description": "RMS 3D residual of the used keypoints, mm"},
        "iterations": {"type": "integer", "description": "G+L rounds of the two-step iteration"},
        "mpjpe_mm": {"type": ["number", "null"], "description": "mean keypoint error vs ground truth, mm"},
        "palm_rotation_error_deg": {"type": ["number", "null"], "description": "vs ground truth, degrees"},
        "palm_translation_error_mm": {"type": ["number", "null"], "description": "vs ground truth, mm"},
        "joint_rmse_deg": {"type": ["number", "null"], "description": "joint-angle RMSE vs ground truth, deg"},
    },
}


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def metric_rows(rig: Rig, outputs: Mapping[str, Batch], truth: Mapping[str, np.ndarray] | None) -> list[dict[str, Any]]:
    from mvcap.pipeline.metrics import joint_rmse_deg, mpjpe_mm, rotation_error_deg
    from mvcap.pipeline.stages import reprojection_rms

    state, iterations = outputs[STATE.topic], outputs[ITERATIONS.topic]
    reprojection = reprojection_rms(rig, state["keypoints"], outputs[DETECTIONS.topic]["points"])
    rows = []
    rotations = matrices_from_quaternions_xyzw(state["rotation"])
    for i in range(len(state["frame"])):
        n = int(state["n_inliers"][i])
        row: dict[str, Any] = {
            "frame": int(state["frame"][i]), "timestamp_ns": int(state["timestamp_ns"][i]),
            "solved": int(state["solved"][i]), "reproj_err_px": _finite_or_none(reprojection[i]), "n_inliers": n,
            "error_mm": _finite_or_none(np.sqrt(state["error"][i] / n) * 1e3) if n else None,
            "iterations": int(iterations["iterations"][i]),
            "mpjpe_mm": None, "palm_rotation_error_deg": None, "palm_translation_error_mm": None,
            "joint_rmse_deg": None,
        }
        if truth is not None and truth["matched"][i] and state["solved"][i]:
            row["mpjpe_mm"] = _finite_or_none(mpjpe_mm(state["keypoints"][i], truth["keypoints"][i]))
            row["palm_rotation_error_deg"] = _finite_or_none(rotation_error_deg(rotations[i], truth["rotation"][i]))
            row["palm_translation_error_mm"] = _finite_or_none(
                np.linalg.norm(state["translation"][i] - truth["translation"][i]) * 1e3)
            row["joint_rmse_deg"] = _finite_or_none(joint_rmse_deg(state["angles"][i], truth["angles"][i]))
        rows.append(row)
    return rows


class _TruthMatcher:
    """Join ground-truth frames to multi-view frames by time (nearest within the grouping tolerance)."""

    def __init__(self, frames: Iterator[Any], tolerance_ns: int) -> None:
        self._iterator = frames
        self._tolerance = tolerance_ns
        self._pending: list = []

    def match(self, times_ns: np.ndarray) -> dict[str, np.ndarray]:
        n = len(times_ns)
        out = {"matched": np.zeros(n, bool), "keypoints": np.full((n, 21, 3), np.nan),
               "rotation": np.full((n, 3, 3), np.nan), "translation": np.full((n, 3), np.nan),
               "angles": np.full((n, 20), np.nan)}
        for i, t in enumerate(times_ns.tolist()):
            while len(self._pending) < 3:
                item = next(self._iterator, None)
                if item is None:
                    break
                self._pending.append(item)
            while self._pending and self._pending[0].timestamp_ns < t - self._tolerance:
                self._pending.pop(0)
            if self._pending and abs(self._pending[0].timestamp_ns - t) <= self._tolerance:
                truth = self._pending.pop(0)
                out["matched"][i] = True
                out["keypoints"][i], out["rotation"][i] = truth.keypoints3d, truth.palm_rotation
                out["translation"][i], out["angles"][i] = truth.palm_translation, truth.joints
        return out


