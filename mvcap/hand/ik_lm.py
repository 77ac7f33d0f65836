"""Inverse kinematics of the fingers for a fixed palm pose: the gradient (least-squares) baseline.

For a palm pose ``(R, T)`` held fixed, :func:`ik_lm` finds the joint angles that minimise the fit
error ``e`` of :mod:`mvcap.hand.objective` by bounded Gauss-Newton / Levenberg-Marquardt iterations
(scipy's trust-region-reflective ``least_squares``) started from the previous frame's angles. This
is the ``L(R, T)`` step of Wu & Huang's two-step iteration in its gradient form: it converges fast
near the answer but, like any local method, can be trapped after large inter-frame finger motion,
which is what the genetic-algorithm variant addresses.

Only the finger keypoints depend on the angles, so the problem is posed on them alone, in the palm
frame: since ``R`` is a rotation, ``||R x + T - y|| = ||x - R^T (y - T)||``. Each finger's keypoints
depend only on that finger's four angles; the five chains are solved as one small problem with an
analytic Jacobian (:func:`finger_jacobian`), block-diagonal by finger.

References
----------
Y. Wu and T. S. Huang, "Capturing Articulated Human Hand Motion: A Divide-and-Conquer Approach",
ICCV 1999 (the inverse-kinematics step and its fingertip-only variant).
M. A. Branch, T. F. Coleman and Y. Li, "A subspace, interior, and conjugate gradient method for
large-scale bound-constrained minimization problems", SIAM J. Sci. Comput. 21(1), 1999 (``trf``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mvcap.geometry.rigid import observation_weights
from mvcap.hand.errors import HandError
from mvcap.hand.model import ABDUCTION_SIGN, FINGER_KEYPOINTS, N_JOINTS, N_KEYPOINTS, HandModel
from mvcap.hand.objective import CHAIN_DEPENDENCE, hand_error

__all__ = ["FINGERTIP_KEYPOINTS", "IKResult", "finger_jacobian", "ik_lm"]

#: Indices of the five fingertips among the 21 keypoints, shape (5,).
FINGERTIP_KEYPOINTS = FINGER_KEYPOINTS[:, -1]
# The three moving keypoints of each finger (after its palm-fixed base), shape (5, 3).
_MOVING_KEYPOINTS = FINGER_KEYPOINTS[:, 1:]


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of :func:`ik_lm`.

    Attributes
    ----------
    angles : array, shape (20,)
        All joint angles (radians), the free ones expanded with :meth:`HandModel.expand`.
    free : array, shape (16,) or (20,)
        The free joint angles.
    error : float
        The fit error ``e`` (m^2) at ``angles``, over the keypoints the IK used (see :func:`ik_lm`);
        never larger than ``initial_error``.
    initial_error : float
        ``e`` at the starting angles (after clipping them into the joint limits).
    nfev : int
        Residual evaluations spent (0 when nothing was observed).
    success : bool
        The optimiser met a convergence criterion (rather than running out of ``max_nfev``); also
        True when there was nothing to fit.
    """

    angles: np.ndarray
    free: np.ndarray
    error: float
    initial_error: float
    nfev: int
    success: bool


def finger_jacobian(model: HandModel, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Palm-frame positions of every finger's moving keypoints and their derivatives by the angles.

    Parameters
    ----------
    model : HandModel
    angles : array, shape (..., 5, 4)
        ``[base flex, base abd, middle flex, distal flex]`` of each finger (radians), as in
        :func:`mvcap.hand.model.finger_forward_kinematics` (no DIP coupling applied here).

    Returns
    -------
    positions : array, shape (..., 5, 3, 3)
        Per finger, its three moving keypoints (e.g. PIP, DIP, tip) in the palm frame (m); equal to
        :func:`mvcap.hand.model.finger_forward_kinematics`.
    jacobian : array, shape (..., 5, 3, 3, 4)
        ``d positions[..., f, k, :] / d angles[..., f, j]`` (m/rad), indexed ``[..., f, k, coordinate, j]``.

    Notes
    -----
    A finger is a planar chain: with the cumulative flexions ``phi_j`` and the in-plane direction
    ``a(psi)`` turned by the abduction ``psi`` about the dorsal axis ``d``, segment ``j`` is
    ``s_j = L_j (cos phi_j a - sin phi_j d)``. Keypoint ``k`` is the base plus ``s_0 + ... + s_k``, so
    flexion ``m`` moves it by ``sum_{j=m..k} ds_j/dphi_j`` and the abduction by
    ``(sum_{j<=k} L_j cos phi_j) da/dpsi``.

    References
    ----------
    Wu & Huang 1999, eq. (1).
    """
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape[-2:] != (5, 4):
        raise HandError(f"finger angles must have shape (..., 5, 4), got {angles.shape}")
    rotations = model.base_rotations  # (5, 3, 3): columns rest direction, flexion axis, dorsal direction
    lengths = model.segments  # (5, 3)
    abduction_sign = ABDUCTION_SIGN

    psi = abduction_sign * angles[..., 1]  # (..., 5)
    phi = np.cumsum(angles[..., [0, 2, 3]], axis=-1)  # (..., 5, 3)
    cos_psi, sin_psi = np.cos(psi)[..., None], np.sin(psi)[..., None]
    along = cos_psi * rotations[:, :, 0] + sin_psi * rotations[:, :, 1]  # (..., 5, 3)
    along_by_psi = -sin_psi * rotations[:, :, 0] + cos_psi * rotations[:, :, 1]
    dorsal = rotations[:, :, 2]  # (5, 3)

    in_plane = lengths * np.cos(phi)  # (..., 5, 3) segment components along a
    out_of_plane = lengths * np.sin(phi)  # and against d
    segments = in_plane[..., None] * along[..., None, :] - out_of_plane[..., None] * dorsal[:, None, :]
    positions = model.palm[1:][:, None, :] + np.cumsum(segments, axis=-2)  # (..., 5, 3, 3)

    # ds_j/dphi_j, shape (..., 5, 3 segments, 3 coordinates); prefix sums give sum_{j<=k}.
    turns = -out_of_plane[..., None] * along[..., None, :] - in_plane[..., None] * dorsal[:, None, :]
    prefix = np.cumsum(turns, axis=-2)
    shifted = np.concatenate([np.zeros_like(prefix[..., :1, :]), prefix[..., :-1, :]], axis=-2)
    # d keypoint_k / d flexion_m = prefix_k - prefix_{m-1} for m <= k, else 0: shape (..., 5, k, c, m)
    by_flexion = prefix[..., :, None, :] - shifted[..., None, :, :]  # (..., 5, k, m, c)
    by_flexion = np.where(np.tril(np.ones((3, 3), dtype=bool))[:, :, None], by_flexion, 0.0)
    by_abduction = (
        np.cumsum(in_plane, axis=-1)[..., None] * (abduction_sign[:, None] * along_by_psi)[..., None, :]
    )  # (..., 5, k, c)

    jacobian = np.empty(positions.shape + (4,))
    jacobian[..., 0] = by_flexion[..., 0, :]
    jacobian[..., 1] = by_abduction
    jacobian[..., 2] = by_flexion[..., 1, :]
    jacobian[..., 3] = by_flexion[..., 2, :]
    if model.side == "left":
        positions[..., 1] *= -1.0
        jacobian[..., 1, :] *= -1.0
    return positions, jacobian


def _free_start(model: HandModel, initial: np.ndarray) -> np.ndarray:
    initial = np.asarray(initial, dtype=np.float64)
    n_free = len(model.free_limits)
    if initial.shape == (N_JOINTS,) and n_free != N_JOINTS:
        initial = model.free(initial)
    if initial.shape != (n_free,):
        raise HandError(f"initial angles must have shape ({n_free},) free or ({N_JOINTS},) all, got {initial.shape}")
    if not np.all(np.isfinite(initial)):
        raise HandError("initial angles must be finite")
    return np.clip(initial, model.free_limits[:, 0], model.free_limits[:, 1])


def ik_lm(
    model: HandModel,
    rotation: np.ndarray,
    translation: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None,
    initial: np.ndarray,
    *,
    fingertips_only: bool = False,
    prior_mean: np.ndarray | None = None,
    prior_weights: np.ndarray | None = None,
    max_nfev: int = 100,
    ftol: float = 1e-10,
) -> IKResult:
    """Least-squares inverse kinematics of the fingers for a fixed palm pose (the baseline ``L(R, T)``).

    Minimises the fit error ``e`` (:func:`mvcap.hand.objective.hand_error`) over the free joint angles
    within :attr:`HandModel.free_limits`, from ``initial``, with scipy's bounded trust-region
    ``least_squares`` (``method="trf"``) and an analytic Jacobian. The palm keypoints do not depend
    on the angles and only add a constant to ``e``; unobserved keypoints (weight 0 or NaN) drop out,
    and angles that move no used keypoint (e.g. every angle of a finger with nothing observed) keep
    their initial values.

    Parameters
    ----------
    model : HandModel
    rotation : array, shape (3, 3)
        Palm-to-world rotation ``R`` (held fixed).
    translation : array, shape (3,)
        Palm-to-world translation ``T`` (m, held fixed).
    observed : array, shape (21, 3)
        Observed (triangulated) keypoints in the world (m); NaN rows are unobserved.
    weights : array, shape (21,) or None
        Keypoint weights (0 for outliers); None weighs every observed keypoint 1.
    initial : array, shape (16,) or (20,)
        Starting angles, typically the previous frame's: the free angles (16 with the DIP coupling,
        20 without), or all 20 angles (the coupled DIPs are then ignored). Clipped into the limits.
    fingertips_only : bool
        Fit only the five fingertips (the paper's multi-camera variant). Each finger then has as many
        free angles as its tip has coordinates (the thumb one more), so the IK has several exact
        solutions in general and the one found depends on ``initial``.
    prior_mean : array, shape (20,), optional
        Angles ``mu`` of the prior term of ``e`` (typically theta(t-1)).
    prior_weights : array, shape (20,), optional
        Its weights ``lambda`` (m^2 / rad^2), e.g. non-zero for :func:`mvcap.hand.objective.unobserved_joints`.
        The prior enters as extra residuals ``sqrt(lambda_j) (theta_j - mu_j)``.
    max_nfev : int
        Budget of residual evaluations.
    ftol : float
        Relative tolerance on the decrease of ``e`` that stops the iteration.

    Returns
    -------
    IKResult
        ``error`` is ``e`` over the palm keypoints and the finger keypoints fitted (only the tips
        with ``fingertips_only``). If the optimiser ends worse than it started, the starting angles
        are returned, so ``error <= initial_error`` always holds.

    References
    ----------
    Wu & Huang 1999 (inverse kinematics with the palm pose fixed); Branch, Coleman & Li 1999 (trf).
    """
    # Long: the docstring (the method, options and guarantees); the body is the steps below.
    rotation, translation, observed, start, used_weights, prior_mean, prior_weights = _checked_ik_inputs(
        model, rotation, translation, observed, weights, initial, fingertips_only, prior_mean, prior_weights, max_nfev
    )

    def error_of(free: np.ndarray) -> float:
        return float(hand_error(model, rotation, translation, model.expand(free), observed, used_weights,
                                prior_mean=prior_mean, prior_weights=prior_weights))

    initial_error = error_of(start)
    moving_weights = used_weights[_MOVING_KEYPOINTS].ravel()  # (15,)
    rows = np.flatnonzero(moving_weights > 0)
    expansion, prior_rows, prior_offsets, active = _active_angles(model, len(start), rows, prior_mean, prior_weights)
    if active.size == 0:
        return IKResult(model.expand(start), start, initial_error, initial_error, 0, True)
    residuals, jacobian = _least_squares_problem(
        model, rotation, translation, observed, start, active, moving_weights, rows, expansion, prior_rows,
        prior_offsets,
    )

    # Imported here, not at module level: scipy.optimize takes ~0.3 s to import, a third of the start-up of every
    # `mvcap process`, and the default pipeline (GA) does not need it.
    from scipy.optimize import least_squares

    limits = model.free_limits[active]
    solution = least_squares(
        residuals,
        start[active],
        jac=jacobian,
        bounds=(limits[:, 0], limits[:, 1]),
        method="trf",
        ftol=ftol,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=max_nfev,
    )
    free = start.copy()
    free[active] = np.clip(solution.x, limits[:, 0], limits[:, 1])
    final_error = error_of(free)
    converged = bool(solution.status > 0)
    # trf starts from a point moved strictly inside the bounds, so it can end marginally worse than a
    # start that was already optimal on a bound.
    if not final_error <= initial_error:  # also catches NaN
        return IKResult(model.expand(start), start, initial_error, initial_error, int(solution.nfev), converged)
    return IKResult(model.expand(free), free, final_error, initial_error, int(solution.nfev), converged)


def _checked_ik_inputs(
    model: HandModel,
    rotation: np.ndarray,
    translation: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None,
    initial: np.ndarray,
    fingertips_only: bool,
    prior_mean: np.ndarray | None,
    prior_weights: np.ndarray | None,
    max_nfev: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The arguments of :func:`ik_lm` checked: the pose, observations, start, keypoint weights and prior as float64.

    The keypoint weights (21,) are 0 for unobserved keypoints and, with ``fingertips_only``, for all but the tips.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    observed = np.asarray(observed, dtype=np.float64)
    if rotation.shape != (3, 3) or translation.shape != (3,) or observed.shape != (N_KEYPOINTS, 3):
        raise HandError(
            f"ik_lm takes rotation (3, 3), translation (3,) and observed (21, 3), got {rotation.shape}, "
            f"{translation.shape} and {observed.shape}"
        )
    if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
        raise HandError("ik_lm needs a finite palm pose")
    if max_nfev < 1:
        raise HandError(f"max_nfev must be at least 1, got {max_nfev}")
    start = _free_start(model, initial)
    used_weights = observation_weights(observed, weights)
    if used_weights.shape != (N_KEYPOINTS,):
        raise HandError(f"weights must have shape ({N_KEYPOINTS},), got {used_weights.shape}")
    if fingertips_only:
        not_tips = _MOVING_KEYPOINTS[:, :-1].ravel()
        used_weights[not_tips] = 0.0

    if prior_weights is not None:
        prior_weights = np.asarray(prior_weights, dtype=np.float64)
        prior_mean = np.asarray(prior_mean, dtype=np.float64)
        if prior_weights.shape != (N_JOINTS,) or prior_mean.shape != (N_JOINTS,):
            raise HandError(f"prior_mean and prior_weights must have shape ({N_JOINTS},)")
    return rotation, translation, observed, start, used_weights, prior_mean, prior_weights


def _active_angles(
    model: HandModel, n_free: int, rows: np.ndarray, prior_mean: np.ndarray | None, prior_weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The free angles :func:`ik_lm` optimises: those that move a used keypoint or have a prior.

    ``rows`` are the used moving keypoints (indices into the 15 of the five fingers). Returns the expansion
    ``d angles / d free`` (20, n_free), the prior's residual rows (P, n_free) and offsets (P,), and the
    indices of the active free angles.
    """
    # d angles / d free, shape (20, n_free): expand() is linear.
    expansion = model.expand(np.eye(n_free)).T
    dependence = np.zeros((5, 3, 5, 4), dtype=bool)
    dependence[np.arange(5), :, np.arange(5), :] = CHAIN_DEPENDENCE
    free_dependence = (dependence.reshape(15, N_JOINTS).astype(np.float64) @ np.abs(expansion)) > 0
    # Prior residuals sqrt(lambda_j) (angle_j - mu_j); angle = expansion @ free, so their Jacobian is linear.
    prior_rows = np.zeros((0, n_free)) if prior_weights is None else (
        np.sqrt(prior_weights)[:, None] * expansion)[prior_weights > 0]
    prior_offsets = np.zeros(0) if prior_weights is None else (np.sqrt(prior_weights) * prior_mean)[prior_weights > 0]
    active = np.flatnonzero(free_dependence[rows].any(axis=0) | (np.abs(prior_rows) > 0).any(axis=0))
    return expansion, prior_rows, prior_offsets, active


def _least_squares_problem(
    model: HandModel,
    rotation: np.ndarray,
    translation: np.ndarray,
    observed: np.ndarray,
    start: np.ndarray,
    active: np.ndarray,
    moving_weights: np.ndarray,
    rows: np.ndarray,
    expansion: np.ndarray,
    prior_rows: np.ndarray,
    prior_offsets: np.ndarray,
) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """The residual and Jacobian functions of the active angles for scipy's ``least_squares`` (see :func:`ik_lm`).

    Both evaluate the fingers' forward kinematics and its Jacobian once per point ``x`` (a one-entry cache).
    """
    # Palm-frame targets of the used moving keypoints: R^T (y - T) for row vectors is (y - T) @ R.
    targets = ((observed[_MOVING_KEYPOINTS].reshape(15, 3) - translation) @ rotation)[rows]
    row_scale = np.sqrt(moving_weights[rows])[:, None]
    active_expansion = expansion[:, active]
    # scipy's exact trust-region solver converges only linearly (100+ evaluations instead of ~6) on
    # problems with fewer residuals than unknowns, e.g. the five tips (15) against 16 angles; zero
    # residuals appended up to the number of unknowns change nothing but the shape and cure that.
    padding = max(0, active.size - 3 * rows.size - len(prior_rows))
    active_prior = prior_rows[:, active]
    cache: dict[str, np.ndarray] = {}

    def evaluate(x: np.ndarray) -> None:
        if "x" in cache and np.array_equal(cache["x"], x):
            return
        free = start.copy()
        free[active] = x
        positions, by_angles = finger_jacobian(model, model.expand(free).reshape(5, 4))
        block = np.zeros((5, 3, 3, 5, 4))  # block-diagonal by finger: [finger, keypoint, xyz, finger, angle]
        block[np.arange(5), :, :, np.arange(5), :] = by_angles
        by_free = block.reshape(15, 3, N_JOINTS)[rows] @ active_expansion  # (rows, 3, n_active)
        cache["x"] = x.copy()
        scaled_residuals = ((positions.reshape(15, 3)[rows] - targets) * row_scale).ravel()
        scaled_jacobian = (by_free * row_scale[:, :, None]).reshape(-1, active.size)
        cache["residuals"] = np.concatenate([scaled_residuals, prior_rows @ free - prior_offsets, np.zeros(padding)])
        cache["jacobian"] = np.concatenate([scaled_jacobian, active_prior, np.zeros((padding, active.size))])

    def residuals(x: np.ndarray) -> np.ndarray:
        evaluate(x)
        return cache["residuals"]

    def jacobian(x: np.ndarray) -> np.ndarray:
        evaluate(x)
        return cache["jacobian"]

    return residuals, jacobian
