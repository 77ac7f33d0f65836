"""The hand-fit error ``e(R, T, theta)`` that both steps of the divide-and-conquer iteration minimise.

The error compares the model's 21 keypoints, placed in the world by the palm pose and the joint
angles, with the observed (triangulated) 3D keypoints::

    e(R, T, theta) = sum_i w_i || R x_i(theta) + T - y_i ||^2        (metres squared)

where ``x_i(theta)`` is keypoint ``i`` of :func:`mvcap.hand.forward_kinematics` in the palm frame,
``y_i`` the observed keypoint and ``w_i >= 0`` its weight: 1 for keypoints used, 0 for unobserved
ones or outliers. An observation with any NaN coordinate gets weight 0 automatically, so the
triangulation's "not enough views" NaN rows simply drop out.

For fixed ``theta`` the palm-pose step (:func:`mvcap.pose.ls_palm_pose`) minimises ``e`` over
``(R, T)`` in closed form; for fixed ``(R, T)`` the inverse-kinematics step (:func:`mvcap.ik.ik_lm`)
minimises it over ``theta``. Alternating the two never increases ``e``.

References
----------
Y. Wu and T. S. Huang, "Capturing Articulated Human Hand Motion: A Divide-and-Conquer Approach",
ICCV 1999, eqs. (10)-(11): the error between the model's and the observed feature points, here
written for 3D points triangulated by a multi-camera rig rather than image points of one camera.
"""

from __future__ import annotations

import numpy as np

from mvcap.hand import N_KEYPOINTS, HandModel, forward_kinematics

__all__ = ["hand_error", "hand_residuals", "observation_weights"]


def observation_weights(observed: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Per-keypoint weights with unobserved keypoints set to zero.

    Parameters
    ----------
    observed : array, shape (..., N, 3)
        Observed points; a row with any non-finite coordinate is unobserved.
    weights : array, shape (..., N), optional
        Non-negative weights (broadcast against ``observed``); all ones by default. NaN counts as 0.

    Returns
    -------
    weights : array, shape (..., N)
        Float weights, 0 wherever the observation or the given weight is not finite.

    Raises
    ------
    ValueError
        A weight is negative (a negative weight would reward moving away from the observation).
    """
    observed = np.asarray(observed, dtype=np.float64)
    if observed.ndim < 2 or observed.shape[-1] != 3:
        raise ValueError(f"observed points must have shape (..., N, 3), got {observed.shape}")
    finite = np.all(np.isfinite(observed), axis=-1)
    if weights is None:
        return finite.astype(np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if np.any(weights < 0):
        raise ValueError("weights must be non-negative")
    return np.where(finite & np.isfinite(weights), weights, 0.0)


def _check_hand_inputs(observed: np.ndarray, angles: np.ndarray) -> None:
    if observed.shape[-2:] != (N_KEYPOINTS, 3):
        raise ValueError(f"observed keypoints must have shape (..., {N_KEYPOINTS}, 3), got {observed.shape}")
    if angles.shape[-1:] != (20,):
        raise ValueError(f"joint angles must have shape (..., 20), got {angles.shape}")


def hand_residuals(
    model: HandModel,
    rotation: np.ndarray,
    translation: np.ndarray,
    angles: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Model keypoints in the world minus the observed keypoints, zero where a keypoint is not used.

    Parameters
    ----------
    model : HandModel
    rotation : array, shape (..., 3, 3)
        Palm-to-world rotation ``R``.
    translation : array, shape (..., 3)
        Palm-to-world translation ``T`` (m): ``x_world = R x_palm + T``.
    angles : array, shape (..., 20)
        All 20 joint angles (radians), as :func:`mvcap.hand.forward_kinematics` takes them.
    observed : array, shape (..., 21, 3)
        Observed keypoints in the world (m); NaN rows are unobserved.
    weights : array, shape (..., 21), optional
        Keypoint weights (see :func:`observation_weights`); all ones by default.

    Returns
    -------
    residuals : array, shape (..., 21, 3)
        ``R x_i(theta) + T - y_i`` (m); rows with weight 0 or a NaN observation are exactly 0. The
        residuals are not scaled by the weights.

    References
    ----------
    Wu & Huang 1999, eqs. (10)-(11).
    """
    observed = np.asarray(observed, dtype=np.float64)
    angles = np.asarray(angles, dtype=np.float64)
    _check_hand_inputs(observed, angles)
    used = observation_weights(observed, weights) > 0
    predicted = forward_kinematics(model, angles, rotation, translation)
    return np.where(used[..., None], predicted - np.where(used[..., None], observed, 0.0), 0.0)


def hand_error(
    model: HandModel,
    rotation: np.ndarray,
    translation: np.ndarray,
    angles: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """The fit error ``e = sum_i w_i ||r_i||^2`` of a hand state against observed keypoints.

    Parameters
    ----------
    model : HandModel
    rotation : array, shape (..., 3, 3)
        Palm-to-world rotation ``R``.
    translation : array, shape (..., 3)
        Palm-to-world translation ``T`` (m).
    angles : array, shape (..., 20)
        All 20 joint angles (radians).
    observed : array, shape (..., 21, 3)
        Observed keypoints in the world (m); NaN rows are unobserved.
    weights : array, shape (..., 21), optional
        Keypoint weights (see :func:`observation_weights`); all ones by default.

    Returns
    -------
    error : array, shape (...)
        Weighted sum of squared distances, m^2; NaN if the hand state itself is NaN (for example
        the pose of a degenerate palm fit).

    References
    ----------
    Wu & Huang 1999, eqs. (10)-(11).
    """
    residuals = hand_residuals(model, rotation, translation, angles, observed, weights)
    used_weights = observation_weights(np.asarray(observed, dtype=np.float64), weights)
    return np.einsum("...k,...kc,...kc->...", used_weights, residuals, residuals)
