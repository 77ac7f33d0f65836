"""Accuracy against ground truth: keypoint, palm-pose and joint-angle errors (vectorised over frames)."""

from __future__ import annotations

import numpy as np

__all__ = ["joint_rmse_deg", "mpjpe_mm", "rotation_error_deg"]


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
