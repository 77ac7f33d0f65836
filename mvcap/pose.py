"""Palm pose: weighted least-squares rigid fits of model points to observed 3D points.

:func:`fit_rigid` is the closed-form weighted Kabsch/Umeyama solution (rotation and translation, no
scale) for any number of point sets at once; :func:`ls_palm_pose` applies it to the hand, giving the
least-squares version of Wu & Huang's palm-pose step ``G(theta)``: for fixed joint angles it returns
the pose that minimises the fit error :func:`mvcap.objective.hand_error` exactly.
"""

from __future__ import annotations

import numpy as np

from mvcap.hand import N_KEYPOINTS, HandModel, forward_kinematics
from mvcap.objective import observation_weights

__all__ = ["COLLINEAR_RTOL", "fit_rigid", "ls_palm_pose"]

#: A weighted model point set whose second-largest scatter eigenvalue is at most this fraction of the
#: largest (second singular value below 1e-6 of the first) is treated as collinear: the rotation about
#: its line is then undetermined.
COLLINEAR_RTOL = 1e-12


def fit_rigid(
    model: np.ndarray, observed: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transform ``observed ~ R model + T``, vectorised over leading axes.

    Minimises ``sum_i w_i || R m_i + T - y_i ||^2`` over rotations ``R`` (det +1) and translations
    ``T``: with weighted centroids ``m_bar, y_bar`` and the cross-covariance
    ``H = sum_i w_i (m_i - m_bar)(y_i - y_bar)^T = U S V^T``, the optimum is
    ``R = V diag(1, 1, d) U^T`` with ``d = sign(det(V U^T))`` and ``T = y_bar - R m_bar``.

    Parameters
    ----------
    model : array, shape (..., N, 3)
        Points in the model frame (broadcast against ``observed``).
    observed : array, shape (..., N, 3)
        Corresponding observed points.
    weights : array, shape (..., N), optional
        Non-negative weights; all ones by default. Rows with weight 0 or NaN, or with a non-finite
        model or observed point, are ignored.

    Returns
    -------
    rotation : array, shape (..., 3, 3)
        Proper rotation ``R`` (det +1), even when a reflection would fit better.
    translation : array, shape (..., 3)
        ``T``, in the units of the points.
        Both are NaN for a point set with fewer than 3 usable points or whose usable model points are
        collinear (see :data:`COLLINEAR_RTOL`).

    Raises
    ------
    ValueError
        Shapes do not match or a weight is negative.

    References
    ----------
    S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
    IEEE Trans. PAMI 13(4):376-380, 1991 (the sign correction ``d``).
    K. S. Arun, T. S. Huang and S. D. Blostein, "Least-squares fitting of two 3-D point sets", IEEE
    Trans. PAMI 9(5):698-700, 1987.
    """
    model = np.asarray(model, dtype=np.float64)
    observed = np.asarray(observed, dtype=np.float64)
    if model.ndim < 2 or model.shape[-1] != 3 or observed.ndim < 2 or observed.shape[-1] != 3:
        raise ValueError(f"point sets must have shape (..., N, 3), got {model.shape} and {observed.shape}")
    try:
        shape = np.broadcast_shapes(model.shape, observed.shape)
    except ValueError as exc:
        raise ValueError(f"model points {model.shape} and observed points {observed.shape} do not match") from exc
    finite = np.all(np.isfinite(model), axis=-1)
    weights = observation_weights(observed, weights) * finite
    weights = np.broadcast_to(weights, shape[:-1])
    model = np.where(weights[..., None] > 0, model, 0.0)
    observed = np.where(weights[..., None] > 0, observed, 0.0)

    total = weights.sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = np.where(total[..., None] > 0, weights / total[..., None], 0.0)
    model_centroid = np.einsum("...n,...nc->...c", normalised, model)
    observed_centroid = np.einsum("...n,...nc->...c", normalised, observed)
    model_centred = model - model_centroid[..., None, :]
    observed_centred = observed - observed_centroid[..., None, :]
    cross = np.einsum("...n,...ni,...nj->...ij", normalised, model_centred, observed_centred)
    scatter = np.einsum("...n,...ni,...nj->...ij", normalised, model_centred, model_centred)

    eigenvalues = np.linalg.eigvalsh(scatter)  # ascending
    degenerate = (np.count_nonzero(weights > 0, axis=-1) < 3) | (
        eigenvalues[..., 1] <= COLLINEAR_RTOL * eigenvalues[..., 2]
    )

    u, _, vt = np.linalg.svd(cross)
    v = np.swapaxes(vt, -1, -2)
    sign = np.sign(np.linalg.det(v) * np.linalg.det(u))
    # det(V U^T) is +-1 for orthogonal factors; a zero can only come from a degenerate set.
    correction = np.ones(sign.shape + (3,))
    correction[..., 2] = np.where(sign < 0, -1.0, 1.0)
    rotation = np.einsum("...ij,...j,...kj->...ik", v, correction, u)
    translation = observed_centroid - np.einsum("...ij,...j->...i", rotation, model_centroid)
    rotation = np.where(degenerate[..., None, None], np.nan, rotation)
    translation = np.where(degenerate[..., None], np.nan, translation)
    return rotation, translation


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
    :func:`mvcap.objective.hand_error` over ``(R, T)`` exactly for these angles.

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
        raise ValueError(f"observed keypoints must have shape (..., {N_KEYPOINTS}, 3), got {observed.shape}")
    return fit_rigid(forward_kinematics(model, angles), observed, weights)
