"""The palm-pose step G(theta) of Wu & Huang's iteration: the palm's R, T for fixed joint angles.

:func:`ls_palm_pose` is the least-squares version: it minimises the fit error
:func:`mvcap.hand.objective.hand_error` exactly. :func:`lms_palm_pose` is the paper's robust one, Least
Median of Squares over minimal subsets of 3 triangulated keypoints (:func:`mvcap.geometry.pose.lms_rigid`).

References
----------
Y. Wu and T. S. Huang, "Capturing Articulated Human Hand Motion: A Divide-and-Conquer Approach", ICCV 1999,
Sec. 3.2.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mvcap.geometry.pose import LmsResult, PoseError, lms_rigid
from mvcap.geometry.rigid import fit_rigid
from mvcap.hand.errors import HandError
from mvcap.hand.model import N_KEYPOINTS, HandModel, forward_kinematics

__all__ = [
    "lms_palm_pose",
    "ls_palm_pose",
]


def ls_palm_pose(
    model: HandModel,
    angles: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares palm pose for given joint angles: Wu & Huang's ``G(theta)``, LS version.

    Fits all 21 model keypoints ``FK(theta)`` in the palm frame - the 6 palm keypoints and the finger
    keypoints the angles predict - to the observed keypoints. Because the fit error ``e`` is a
    weighted sum of squared 3D distances, this closed-form fit minimises
    :func:`mvcap.hand.objective.hand_error` over ``(R, T)`` exactly for these angles.

    Parameters
    ----------
    model : HandModel
    angles : array, shape (..., 20)
        All 20 joint angles (radians).
    observed : array, shape (..., 21, 3)
        Observed (triangulated) keypoints in the world (m); NaN rows are unobserved.
    weights : array, shape (..., 21), optional
        Keypoint weights (0 for outliers); all ones by default.

    Returns
    -------
    rotation : array, shape (..., 3, 3)
        Palm-to-world rotation ``R``.
    translation : array, shape (..., 3)
        Palm-to-world translation ``T`` (m), so that ``x_world = R x_palm + T``.
        NaN where fewer than 3 non-collinear keypoints are observed.

    References
    ----------
    Y. Wu and T. S. Huang, "Capturing Articulated Human Hand Motion: A Divide-and-Conquer Approach",
    ICCV 1999 (the pose step of the two-step iteration; least squares instead of LMS).
    Umeyama 1991; Arun, Huang & Blostein 1987 (see :func:`fit_rigid`).
    """
    observed = np.asarray(observed, dtype=np.float64)
    if observed.shape[-2:] != (N_KEYPOINTS, 3):
        raise HandError(f"observed keypoints must have shape (..., {N_KEYPOINTS}, 3), got {observed.shape}")
    return fit_rigid(forward_kinematics(model, angles), observed, weights)


def lms_palm_pose(
    hand: HandModel,
    angles: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None = None,
    **lms_options: Any,
) -> LmsResult:
    """Wu & Huang's robust palm pose ``G(theta)``: LMS fit of the model keypoints ``FK(theta)`` to the observed ones.

    The model points are all 21 keypoints in the palm frame for the given joint angles - the 6 palm keypoints
    and the finger keypoints the angles predict. Finger keypoints the (possibly out-of-date) angles no longer
    predict become LMS outliers, so the palm pose follows the palm and the fingers that still fit.

    Parameters
    ----------
    hand : HandModel
    angles : array, shape (20,)
        Joint angles (radians) of the model.
    observed : array, shape (21, 3)
        Observed keypoints in the world (m); NaN rows are unobserved.
    weights : array, shape (21,), optional
        Keypoint weights; 0 excludes a keypoint.
    **lms_options
        Passed to :func:`lms_rigid` (``n_subsets``, ``outlier_fraction``, ``confidence``, ``cutoff``, ``seed``).

    Returns
    -------
    LmsResult
        Palm-to-world pose (``x_world = R x_palm + T``) and the keypoint inliers, shape (21,).

    References
    ----------
    Wu & Huang 1999, Sec. 3.1 (eq. 8) and 3.2; Rousseeuw & Leroy 1987 (see :func:`lms_rigid`).
    """
    angles = np.asarray(angles, dtype=np.float64)
    observed = np.asarray(observed, dtype=np.float64)
    if angles.shape != (20,):
        raise PoseError(f"joint angles must have shape (20,), got {angles.shape}")
    if observed.shape != (N_KEYPOINTS, 3):
        raise PoseError(f"observed keypoints must have shape ({N_KEYPOINTS}, 3), got {observed.shape}")
    return lms_rigid(forward_kinematics(hand, angles), observed, weights, **lms_options)


