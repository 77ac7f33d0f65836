"""Palm pose: weighted least-squares rigid fits of model points to observed 3D points.

:func:`fit_rigid` is the closed-form weighted Kabsch/Umeyama solution (rotation and translation, no
scale) for any number of point sets at once; :func:`ls_palm_pose` applies it to the hand, giving the
least-squares version of Wu & Huang's palm-pose step ``G(theta)``: for fixed joint angles it returns
the pose that minimises the fit error :func:`mvcap.hand.objective.hand_error` exactly.

The paper's robust version is Least Median of Squares (Sec. 3.2): :func:`lms_rigid` / :func:`lms_palm_pose`
for 3D-3D (minimal subsets of 3 triangulated keypoints), :func:`lms_pose_2d` for 2D-3D in one camera or a
rig (subsets of 4 image observations, each fitted by :func:`haralick_pose`), both with Rousseeuw's outlier
identification and an LS refit on the inliers.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from functools import lru_cache
from numbers import Integral

import numpy as np

from mvcap.geometry.camera import Camera, Rig
from mvcap.geometry.errors import PoseError
from mvcap.geometry.rigid import fit_rigid, fit_rigid_batch, fit_rigid_triples, observation_weights
from mvcap.validate import check_greater_than, check_interval, check_positive_integer

__all__ = [
    "SUBSET_COLLINEAR_RTOL",
    "LmsResult",
    "PoseError",
    "haralick_pose",
    "lms_pose_2d",
    "lms_rigid",
    "required_subsets",
]


# --------------------------------------------------------------------------------------------------
# Least median of squares (Wu & Huang 1999, Sec. 3.2)

#: A minimal subset whose model points have a second scatter eigenvalue below this fraction of the largest
#: (thickness below ~1e-3 of the length) is skipped: its rotation about the near-common line is noise.
SUBSET_COLLINEAR_RTOL = 1e-6
#: Up to this many distinct subsets are enumerated (then filtered and drawn from without repeats);
#: larger problems draw random subsets with rejection of repeats.
_ENUMERATION_LIMIT = 20_000
#: Rousseeuw & Leroy's consistency factor 1 / Phi^-1(0.75) for Gaussian residuals.
_GAUSS_MAD = 1.4826
#: The robust scale is floored at this fraction of the data's extent, so that noise-free data does not
#: reject its own rounding errors as outliers.
_SCALE_FLOOR = 1e-9


@dataclass
class LmsResult:
    """Outcome of a least-median-of-squares pose fit.

    Attributes
    ----------
    rotation : array, shape (3, 3)
        Model-to-world rotation ``R`` of the LS refit on the inliers (NaN if there were too few usable
        points or no non-degenerate subset).
    translation : array, shape (3,)
        Model-to-world translation ``T`` (``x_world = R x_model + T``), metres; NaN likewise.
    inliers : array, shape (N,) or (C, N) for a rig, bool
        Observations whose residual under the least-median subset pose is at most ``cutoff * scale``.
    scale : float
        Robust residual scale ``s0`` (metres for 3D-3D, pixels for 2D-3D); NaN when degenerate.
    median_residual : float
        Square root of the least median of squared residuals, same unit as ``scale``.
    n_subsets : int
        Number of minimal subsets evaluated.
    failure : str or None
        Why there is no pose (the pose is then NaN), None when there is one. A failed result is falsy, so
        ``if not result: ... result.failure`` is the test (as scikit-image's ``FailedEstimation``).
    """

    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    scale: float
    median_residual: float
    n_subsets: int
    failure: str | None = None

    def __post_init__(self) -> None:
        if self.failure is None and not np.all(np.isfinite(self.rotation)):
            self.failure = "the inliers of the best subset are degenerate (collinear) for the refit"

    def __bool__(self) -> bool:
        return self.failure is None


def _failed(inlier_shape: tuple[int, ...], failure: str, n_subsets: int = 0) -> LmsResult:
    return LmsResult(
        rotation=np.full((3, 3), np.nan),
        translation=np.full(3, np.nan),
        inliers=np.zeros(inlier_shape, dtype=bool),
        scale=float("nan"),
        median_residual=float("nan"),
        n_subsets=n_subsets,
        failure=failure,
    )


def _check_lms_options(n_subsets: int | None, outlier_fraction: float, confidence: float, cutoff: float) -> None:
    """The options the LMS estimators share; a :class:`PoseError` names the first one out of range."""
    if n_subsets is not None:
        check_positive_integer("n_subsets", n_subsets, PoseError)
    check_interval("outlier_fraction", outlier_fraction, 0.0, 1.0, low_closed=True, high_closed=False, error=PoseError)
    check_interval("confidence", confidence, 0.0, 1.0, low_closed=False, high_closed=False, error=PoseError)
    check_greater_than("cutoff", cutoff, 0.0, PoseError)


def required_subsets(outlier_fraction: float, confidence: float, subset_size: int) -> int:
    """Number of random minimal subsets ``m`` that contain at least one all-inlier subset with probability ``P``.

    ``m = ceil(log(1 - P) / log(1 - (1 - eps)^p))`` (Rousseeuw & Leroy 1987, ch. 5, eq. 1.3), at least 1.

    Parameters
    ----------
    outlier_fraction : float
        Assumed outlier fraction ``eps`` in [0, 1).
    confidence : float
        Probability ``P`` in (0, 1).
    subset_size : int
        Minimal subset size ``p``.

    Returns
    -------
    int
    """
    _check_lms_options(None, outlier_fraction, confidence, 1.0)
    clean = (1.0 - outlier_fraction) ** subset_size
    if clean >= 1.0:
        return 1
    return max(1, math.ceil(math.log(1.0 - confidence) / math.log1p(-clean)))


@lru_cache(maxsize=64)
def _all_combinations(n: int, p: int) -> np.ndarray:
    combos = np.fromiter(itertools.chain.from_iterable(itertools.combinations(range(n), p)), dtype=np.intp)
    combos = combos.reshape(-1, p)
    combos.flags.writeable = False
    return combos


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis, (..., 3) x (..., 3) (``np.cross`` costs more than the arithmetic here)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _non_collinear(points: np.ndarray) -> np.ndarray:
    """Whether point sets, shape (S, p, 3), span more than a line (see :data:`SUBSET_COLLINEAR_RTOL`).

    For the scatter ``M`` with eigenvalues ``l1 >= l2 >= l3``, ``((tr M)^2 - tr M^2) / 2 = l1 l2 + l1 l3 + l2 l3``
    is about ``l1 l2`` for a thin set, so its ratio to ``(tr M)^2`` approximates ``l2 / l1`` without an eigensolver.
    For a triangle ``abc`` this sum of minors is ``|(b - a) x (c - a)|^2 / 3`` and ``tr M`` the sum of squared
    side lengths over 3.
    """
    if points.shape[-2] == 3:
        side_ab = points[..., 1, :] - points[..., 0, :]
        side_ac = points[..., 2, :] - points[..., 0, :]
        side_bc = points[..., 2, :] - points[..., 1, :]
        minors = np.sum(_cross(side_ab, side_ac) ** 2, axis=-1) / 3.0
        trace = (np.sum(side_ab**2, axis=-1) + np.sum(side_ac**2, axis=-1) + np.sum(side_bc**2, axis=-1)) / 3.0
    else:
        centred = points - points.mean(axis=-2, keepdims=True)
        scatter = np.matmul(np.swapaxes(centred, -1, -2), centred)
        trace = np.trace(scatter, axis1=-2, axis2=-1)
        minors = 0.5 * (trace**2 - np.sum(scatter * np.swapaxes(scatter, -1, -2), axis=(-2, -1)))
    return minors > SUBSET_COLLINEAR_RTOL * trace**2


def _draw_subsets(
    model_points: np.ndarray, point_of: np.ndarray, p: int, count: int, rng: np.random.Generator
) -> np.ndarray:
    """Distinct subsets of ``p`` observations (rows of indices), with distinct, non-collinear model points.

    Parameters
    ----------
    model_points : array, shape (M, 3)
        Model points.
    point_of : array, shape (n,)
        Model point index of each observation.
    p, count : int
        Subset size and the number of subsets wanted.
    rng : numpy.random.Generator

    Returns
    -------
    subsets : array, shape (S, p), S <= count
        Observation indices; all valid subsets (exhaustive) when there are at most ``count`` of them.
    """
    n = point_of.shape[0]
    if n < p:
        return np.empty((0, p), dtype=np.intp)

    repeated_points = np.unique(point_of).size < n

    def valid(rows: np.ndarray) -> np.ndarray:
        points = point_of[rows]
        usable = _non_collinear(model_points[points])
        if repeated_points:
            ordered = np.sort(points, axis=1)
            usable &= np.all(ordered[:, 1:] != ordered[:, :-1], axis=1)
        return usable

    if math.comb(n, p) <= _ENUMERATION_LIMIT:
        candidates = _all_combinations(n, p)
        if candidates.shape[0] <= count:
            return candidates[valid(candidates)]
        # Walk a random permutation of all subsets, checking validity only of as many as needed.
        order = rng.permutation(candidates.shape[0])
        chosen_parts, found, start = [], 0, 0
        while found < count and start < order.size:
            block = candidates[order[start : start + 2 * (count - found) if start else count]]
            start += block.shape[0]
            block = block[valid(block)][: count - found]
            chosen_parts.append(block)
            found += block.shape[0]
        return np.concatenate(chosen_parts)
    chosen = np.empty((0, p), dtype=np.intp)
    for _ in range(20):  # the repeat and rejection rates are tiny here, so this ends after one or two rounds
        keys = rng.random((2 * count, n))
        rows = np.sort(np.argpartition(keys, p - 1, axis=1)[:, :p], axis=1)
        rows = rows[valid(rows)]
        merged = np.concatenate([chosen, rows])
        _, first = np.unique(merged, axis=0, return_index=True)
        chosen = merged[np.sort(first)][:count]
        if chosen.shape[0] >= count:
            break
    return chosen


def _robust_scale(least_median_square: float, n: int, p: int, extent: float) -> float:
    """Rousseeuw & Leroy's preliminary scale ``s0 = 1.4826 (1 + 5 / (n - p)) sqrt(median r^2)``, floored."""
    correction = 1.0 + 5.0 / (n - p) if n > p else 1.0 + 5.0
    return max(_GAUSS_MAD * correction * math.sqrt(least_median_square), _SCALE_FLOOR * extent)


def _order_statistic(values: np.ndarray, n: int) -> np.ndarray:
    """The median used by LMS: the ``(n // 2 + 1)``-th smallest along the last axis (the median for odd n)."""
    return np.partition(values, n // 2, axis=-1)[..., n // 2]


def lms_rigid(
    model: np.ndarray,
    observed: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    n_subsets: int | None = None,
    outlier_fraction: float = 0.5,
    confidence: float = 0.99,
    cutoff: float = 2.5,
    seed: int = 0,
) -> LmsResult:
    """Least-median-of-squares rigid transform ``observed ~ R model + T`` with Rousseeuw's outlier rejection.

    1. Draw minimal subsets of ``p = 3`` usable correspondences without repeats (deterministic from ``seed``),
       skipping triples whose model points are (nearly) collinear (:data:`SUBSET_COLLINEAR_RTOL`). The number of
       subsets is ``m = ceil(log(1 - P) / log(1 - (1 - eps)^3))`` for ``eps = outlier_fraction`` and
       ``P = confidence`` (35 for the defaults) unless ``n_subsets`` is given; when there are no more than ``m``
       distinct valid triples, all of them are evaluated (exhaustive search).
    2. Fit every subset at once (the closed-form proper Kabsch/Umeyama solution for triples, vectorised over
       all subsets, see :func:`fit_rigid_triples`), compute
       the squared residuals ``r_i^2 = ||R m_i + T - y_i||^2`` of ALL usable points for every subset and keep the
       subset with the least median (the ``(n // 2 + 1)``-th smallest of the ``n`` usable residuals).
    3. Robust scale ``s0 = 1.4826 (1 + 5 / (n - p)) sqrt(min median r^2)``; inliers are ``r_i <= cutoff * s0``.
       (1.4826 is calibrated for 1-D Gaussian residuals; for 3-D distances it makes ``s0`` about 2.9 sigma
       per axis, so the 2.5 cutoff (~7 sigma) rejects gross outliers only.)
    4. Weighted LS refit (:func:`fit_rigid`) on the inliers.

    Parameters
    ----------
    model : array, shape (N, 3)
        Model points.
    observed : array, shape (N, 3)
        Corresponding observed points; NaN rows are unusable.
    weights : array, shape (N,), optional
        Non-negative weights. Points with weight 0 (or NaN) take no part at all; positive weights count
        equally in the subsets and the median and weight the final LS refit.
    n_subsets : int, optional
        Number of subsets to evaluate instead of the one derived from ``outlier_fraction`` and ``confidence``.
    outlier_fraction : float
        Assumed outlier fraction ``eps`` in [0, 1); LMS itself tolerates up to 50 %.
    confidence : float
        Probability ``P`` of drawing at least one all-inlier subset.
    cutoff : float
        Inlier threshold in units of the robust scale.
    seed : int
        Seed of the subset draw; the same inputs and seed give the identical result.

    Returns
    -------
    LmsResult
        NaN pose (and no inliers) if fewer than 3 usable points or no non-degenerate triple exist.

    Raises
    ------
    PoseError
        Shapes do not match, a weight is negative, or an option is out of range.

    References
    ----------
    P. J. Rousseeuw and A. M. Leroy, "Robust Regression and Outlier Detection", Wiley, 1987 (LMS, the
    number of subsets, the scale estimate ``s0`` and the outlier rule).
    Y. Wu and T. S. Huang, "Capturing Articulated Human Hand Motion: A Divide-and-Conquer Approach",
    ICCV 1999, Sec. 3.2 (LMS pose with an LS refit without the outliers).
    S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
    IEEE Trans. PAMI 13(4):376-380, 1991.
    """
    # Long: the docstring (the four steps, options and references); the body is those steps.
    _check_lms_options(n_subsets, outlier_fraction, confidence, cutoff)
    model, observed, usable_weights = _checked_correspondences(model, observed, weights)
    n_points = model.shape[0]
    usable = np.flatnonzero(usable_weights > 0)
    p = 3
    count = n_subsets if n_subsets is not None else required_subsets(outlier_fraction, confidence, p)
    if usable.size < p:
        return _failed((n_points,), f"{usable.size} usable correspondences (need {p})")
    model_used, observed_used = model[usable], observed[usable]
    subsets = _draw_subsets(model_used, np.arange(usable.size), p, count, np.random.default_rng(seed))
    if subsets.shape[0] == 0:
        return _failed((n_points,), "every subset of the usable points is collinear")
    squared, medians = _triple_squared_residuals(model_used, observed_used, subsets)
    best = int(np.argmin(medians))

    extent = float(np.sqrt(np.mean(np.sum((observed_used - observed_used.mean(axis=0)) ** 2, axis=1))))
    scale = _robust_scale(float(medians[best]), usable.size, p, extent)
    inliers = np.zeros(n_points, dtype=bool)
    inliers[usable] = np.sqrt(squared[best]) <= cutoff * scale
    refit_rotation, refit_translation = fit_rigid(model, observed, np.where(inliers, usable_weights, 0.0))
    return LmsResult(
        rotation=refit_rotation,
        translation=refit_translation,
        inliers=inliers,
        scale=scale,
        median_residual=math.sqrt(float(medians[best])),
        n_subsets=int(subsets.shape[0]),
    )


def _checked_correspondences(
    model: np.ndarray, observed: np.ndarray, weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The point sets of :func:`lms_rigid` (N, 3) as float64, and each correspondence's weight, (N,), 0 if unusable."""
    model = np.asarray(model, dtype=np.float64)
    observed = np.asarray(observed, dtype=np.float64)
    if model.ndim != 2 or model.shape[1] != 3 or model.shape != observed.shape:
        raise PoseError(
            f"model and observed points must both have shape (N, 3), got {model.shape} and {observed.shape}"
        )
    n_points = model.shape[0]
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (n_points,):
            raise PoseError(f"weights must have shape ({n_points},), got {weights.shape}")
    try:
        usable_weights = observation_weights(observed, weights) * np.all(np.isfinite(model), axis=1)
    except ValueError as exc:
        raise PoseError(str(exc)) from exc
    return model, observed, usable_weights


def _triple_squared_residuals(
    model: np.ndarray, observed: np.ndarray, subsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step 2 of :func:`lms_rigid`: squared residuals (S, n) of all n points under each triple's fit, and their medians.

    ``model`` and ``observed`` (n, 3) are the usable points, ``subsets`` (S, 3) rows of indices into them;
    the residuals are ``inf`` where a subset has no pose (a collinear observed triple).
    """
    rotation, translation = fit_rigid_triples(model[subsets], observed[subsets])
    # Component-first layout (3, n, S): three (n, 3) x (3, S) products and contiguous length-S rows.
    offset = np.matmul(model[None], rotation) + (translation[:, None, :] - observed.T[:, :, None])
    squared = (offset[0] ** 2 + offset[1] ** 2 + offset[2] ** 2).T  # (S, n)
    squared = np.where(np.isfinite(squared), squared, np.inf)  # a collinear observed triple has no pose
    return squared, _order_statistic(squared, model.shape[0])


# --------------------------------------------------------------------------------------------------
# 2D-3D: Haralick's iterative LS pose and its LMS


def _weak_perspective_depth(model: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Depth at which the model's spread matches the rays' image spread: (..., N, 3) x 2 -> (...)."""
    image = rays[..., :2] / rays[..., 2:3]
    model_spread = np.sum((model - model.mean(axis=-2, keepdims=True)) ** 2, axis=(-2, -1))
    image_spread = np.sum((image - image.mean(axis=-2, keepdims=True)) ** 2, axis=(-2, -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(model_spread / image_spread)


def _nearest_point_to_rays(rays: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """Least-squares intersection of lines ``origin + d ray``: (..., N, 3) x 2 -> (..., 3)."""
    unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    projector = np.eye(3) - unit[..., :, None] * unit[..., None, :]
    system = projector.sum(axis=-3)
    rhs = np.einsum("...nij,...nj->...i", projector, origins)
    return np.linalg.solve(system, rhs[..., None])[..., 0]


def _haralick_iterate(
    model: np.ndarray,
    rays: np.ndarray,
    origins: np.ndarray,
    depths: np.ndarray,
    tol: float,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Haralick's alternation for a batch: model, rays, origins (B, n, 3), depths (B, n) -> R, T, iterations."""
    batch = model.shape[0]
    ray_norm2 = np.einsum("bni,bni->bn", rays, rays)
    scatter = np.sum((model - model.mean(axis=1, keepdims=True)) ** 2, axis=(1, 2))
    rotation = np.full((batch, 3, 3), np.nan)
    translation = np.full((batch, 3), np.nan)
    iterations = np.zeros(batch, dtype=np.int64)
    previous = np.full(batch, np.inf)
    active = np.arange(batch)
    depths = depths.copy()
    centre = origins[:, 0]
    # One camera: scaling the targets about its centre keeps them on their rays, so each step also fits that
    # scale (Umeyama's scale for the fitted rotation) and rescales about the centre. Plain rigid steps creep
    # towards the right overall depth at a rate ~ (object size / distance)^2 (hundreds of iterations for a hand
    # at arm's length); with the scale the depth is right after one step. Noise-free data stay a fixed point.
    scaling = np.max(np.linalg.norm(origins - centre[:, None], axis=-1), axis=1) <= 1e-12 * (
        1.0 + np.max(np.linalg.norm(origins, axis=-1), axis=1)
    )
    for _ in range(max_iterations):
        if active.size == 0:
            break
        targets = origins[active] + depths[active, :, None] * rays[active]
        step_rotation, step_translation = fit_rigid_batch(model[active], targets)
        rescale = scaling[active]
        if np.any(rescale):
            model_centred = model[active] - model[active].mean(axis=1, keepdims=True)
            target_mean = targets.mean(axis=1)
            rotated = np.einsum("bij,bnj->bni", step_rotation, model_centred)
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = np.einsum("bni,bni->b", rotated, targets - target_mean[:, None]) / scatter[active]
            shifted = (
                centre[active]
                + (target_mean - centre[active]) / scale[:, None]
                - np.einsum("bij,bj->bi", step_rotation, model[active].mean(axis=1))
            )
            step_translation = np.where(rescale[:, None], shifted, step_translation)
        moved = np.einsum("bij,bnj->bni", step_rotation, model[active]) + step_translation[:, None, :]
        offset = moved - origins[active]
        new_depths = np.einsum("bni,bni->bn", offset, rays[active]) / ray_norm2[active]
        error = np.sum((offset - new_depths[..., None] * rays[active]) ** 2, axis=(1, 2))
        rotation[active], translation[active], depths[active] = step_rotation, step_translation, new_depths
        iterations[active] += 1
        # Relative change of e; exact data stop once e is at rounding level (fit to 1e-12 of the model's size).
        converged = ~(np.abs(previous[active] - error) > tol * error) | (error <= 1e-24 * scatter[active])
        converged |= ~np.isfinite(error)
        previous[active] = error
        active = active[~converged]
    return rotation, translation, iterations


def haralick_pose(
    model: np.ndarray,
    rays: np.ndarray,
    *,
    origins: np.ndarray | None = None,
    initial_depths: np.ndarray | None = None,
    tol: float = 1e-10,
    max_iterations: int = 100,
) -> tuple[np.ndarray, np.ndarray, int | np.ndarray]:
    """Least-squares pose from 2D-3D correspondences by Haralick's depth/rigid-fit alternation.

    With back-projected rays ``v_i`` (normalised image coordinates ``[x, y, 1]``) the observed point is
    ``y_i = d_i v_i`` at an unknown depth ``d_i``. Starting from initial depths, alternate

    * the SVD rigid fit (:func:`fit_rigid`, unweighted) of the model points ``{x_i}`` to ``{y_i}``, giving
      ``R^k, T^k``, and
    * the depth update ``d_i = ((R^k x_i + T^k) . v_i) / |v_i|^2`` (the foot of the model point on its ray),

    until the change of the object-space error ``e = sum_i ||R x_i + T - d_i v_i||^2`` between iterations is
    at most ``tol`` times ``e`` (``tol`` is dimensionless), or ``e`` is at rounding level (at most ``1e-24``
    times the model's scatter ``sum_i ||x_i - x_bar||^2``) for exact data.
    For one camera (all origins equal) each rigid fit also fits the scale of the targets about the camera centre
    (Umeyama's scale for the fitted rotation) and rescales the pose about the centre, which keeps every target
    on its ray: the plain iteration needs hundreds of steps to correct the overall depth of an object that is
    small against its distance, with the scale it is corrected at once. Exact data are a fixed point of both.

    Multi-view form: with ``origins`` each ray is a world line ``c_i + d v_i`` (``c_i`` the centre of the camera
    that saw point ``i``, ``v_i = R_cam^T [x, y, 1]`` its ray in the world frame); the observed point becomes
    ``y_i = c_i + d_i v_i`` and the depth update ``d_i = ((R x_i + T - c_i) . v_i) / |v_i|^2``. The same model
    point may appear once per camera that saw it. The rigid fit then places the model in the world frame, and
    ``e`` is the sum of squared distances of the moved model points from their rays, over all cameras. With one
    camera and ``origins`` zero this is exactly Haralick's single-camera algorithm in the camera frame.

    Parameters
    ----------
    model : array, shape (..., N, 3)
        Model points (N >= 3, not collinear).
    rays : array, shape (..., N, 3)
        Ray directions; ``[x, y, 1]`` in the camera frame for one camera.
    origins : array, shape (..., N, 3), optional
        Ray origins (camera centres); all zero by default (one camera, camera frame).
    initial_depths : array, shape (..., N), optional
        Starting depths (in units of ``|v_i|``). By default: for one camera (all origins equal) every point
        starts at the weak-perspective depth at which the model's spread equals the rays' image spread; for
        several origins, at the foot of the least-squares intersection point of all rays (needs rays from
        several well-separated cameras; pass explicit depths otherwise).
    tol : float
        Relative error-change threshold (see above).
    max_iterations : int
        Iteration cap.

    Returns
    -------
    rotation : array, shape (..., 3, 3)
        Model-to-camera (or model-to-world with ``origins``) rotation, proper.
    translation : array, shape (..., 3)
        Translation: ``x = R x_model + T``. Both NaN for fewer than 3 or collinear model points.
    iterations : int or array of int, shape (...)
        Iterations performed (``max_iterations`` when not converged).

    References
    ----------
    R. M. Haralick, H. Joo, C.-N. Lee, X. Zhuang, V. G. Vaidya and M. B. Kim, "Pose estimation from
    corresponding point data", IEEE Trans. SMC 19(6):1426-1446, 1989.
    Wu & Huang 1999, Sec. 3.2 (the LS pose of each LMS subset).
    """
    # Long: the docstring (the alternation, its multi-view form, options); the body is four short steps.
    model, rays, origins, shape = _haralick_inputs(model, rays, origins, tol, max_iterations)
    batch_shape = shape[:-2]
    depths = _start_depths(model, rays, origins, initial_depths, shape)
    good = _solvable(model, rays, origins, depths)
    rotation = np.full((model.shape[0], 3, 3), np.nan)
    translation = np.full((model.shape[0], 3), np.nan)
    iterations = np.zeros(model.shape[0], dtype=np.int64)
    if np.any(good):
        rotation[good], translation[good], iterations[good] = _haralick_iterate(
            model[good], rays[good], origins[good], depths[good], tol, int(max_iterations)
        )
    rotation = rotation.reshape(batch_shape + (3, 3))
    translation = translation.reshape(batch_shape + (3,))
    if not batch_shape:
        return rotation, translation, int(iterations[0])
    return rotation, translation, iterations.reshape(batch_shape)


def _haralick_inputs(
    model: np.ndarray, rays: np.ndarray, origins: np.ndarray | None, tol: float, max_iterations: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]:
    """The arguments of :func:`haralick_pose` checked and flattened: model, rays, origins (B, N, 3), broadcast shape."""
    model = np.asarray(model, dtype=np.float64)
    rays = np.asarray(rays, dtype=np.float64)
    if model.ndim < 2 or model.shape[-1] != 3 or rays.shape[-1:] != (3,) or rays.shape[-2] != model.shape[-2]:
        raise PoseError(f"model points and rays must have shape (..., N, 3), got {model.shape} and {rays.shape}")
    if not (isinstance(max_iterations, Integral) and max_iterations >= 1):
        raise PoseError(f"max_iterations must be a positive integer, got {max_iterations!r}")
    if not tol >= 0.0:
        raise PoseError(f"tol must be non-negative, got {tol!r}")
    shape = np.broadcast_shapes(model.shape, rays.shape, () if origins is None else np.shape(origins))
    n = shape[-2]
    model = np.broadcast_to(model, shape).reshape(-1, n, 3)
    rays = np.broadcast_to(rays, shape).reshape(-1, n, 3)
    origins = (
        np.zeros_like(rays) if origins is None else np.broadcast_to(np.asarray(origins, float), shape).reshape(-1, n, 3)
    )
    return model, rays, origins, shape


def _start_depths(
    model: np.ndarray, rays: np.ndarray, origins: np.ndarray, initial_depths: np.ndarray | None, shape: tuple[int, ...]
) -> np.ndarray:
    """The depths (B, N) :func:`haralick_pose` starts from: given, or its defaults for one camera or several."""
    n = shape[-2]
    if initial_depths is not None:
        return np.broadcast_to(np.asarray(initial_depths, dtype=np.float64), shape[:-1]).reshape(-1, n)
    spread = np.max(np.linalg.norm(origins - origins.mean(axis=1, keepdims=True), axis=-1), axis=1)
    depths = np.repeat(_weak_perspective_depth(model, rays)[:, None], n, axis=1)
    several = spread > 1e-12
    if np.any(several):
        with np.errstate(all="ignore"):
            point = _nearest_point_to_rays(rays[several], origins[several])
        offset = point[:, None, :] - origins[several]
        depths[several] = np.einsum("bni,bni->bn", offset, rays[several]) / np.sum(rays[several] ** 2, axis=-1)
    return depths


def _solvable(model: np.ndarray, rays: np.ndarray, origins: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """Which problems (B,) :func:`haralick_pose` can solve: finite, at least 3 points, not collinear."""
    n = model.shape[1]
    good = np.all(np.isfinite(model) & np.isfinite(rays) & np.isfinite(origins), axis=(1, 2))
    good &= np.all(np.isfinite(depths), axis=1) & (n >= 3)
    if n >= 3:
        good &= _non_collinear(np.where(np.isfinite(model), model, 0.0))
    return good


def _camera_depths(model: np.ndarray, rays_cam: np.ndarray, cam_of: np.ndarray, n_cameras: int) -> np.ndarray:
    """Robust weak-perspective depth per camera (median spreads, so outliers barely move it), per observation."""
    depth = np.full(n_cameras, np.nan)
    for camera in range(n_cameras):  # a handful of cameras
        mine = cam_of == camera
        if np.count_nonzero(mine) < 3:
            continue
        image = rays_cam[mine, :2]
        points = model[mine]
        image_spread = np.median(np.linalg.norm(image - np.median(image, axis=0), axis=1))
        model_spread = np.median(np.linalg.norm(points - np.median(points, axis=0), axis=1))
        if image_spread > 0:
            depth[camera] = model_spread / image_spread
    fallback = np.nanmedian(depth) if np.any(np.isfinite(depth)) else 1.0
    return np.where(np.isfinite(depth), depth, fallback)[cam_of]


def lms_pose_2d(
    model: np.ndarray,
    camera: Camera | Rig,
    pixels: np.ndarray,
    *,
    n_subsets: int | None = None,
    outlier_fraction: float = 0.5,
    confidence: float = 0.99,
    cutoff: float = 2.5,
    seed: int = 0,
    tol: float = 1e-10,
    max_iterations: int = 100,
) -> LmsResult:
    """Least-median-of-squares pose from image points in one camera or a rig (Wu & Huang's 2D-3D LMS).

    Observations are (camera, point) pairs with finite pixels. Each is back-projected (undistorted) to a world
    ray ``c + d v`` from its camera centre ``c`` (:func:`haralick_pose`, multi-view form).

    1. Minimal subsets of ``p = 4`` observations of 4 distinct, non-collinear model points are drawn without
       repeats (deterministic from ``seed``). Four rather than three: three correspondences have up to four
       exact P3P poses and Haralick's iteration converges to whichever is nearest its start, whereas four
       generic points determine the pose uniquely, so every subset gives one meaningful candidate. The count is
       ``m = ceil(log(1 - P) / log(1 - (1 - eps)^4))`` (72 for the defaults) unless ``n_subsets`` is given,
       exhaustive when there are no more distinct valid subsets.
    2. Every subset's LS pose by Haralick's iteration, all subsets in one vectorised batch, starting each camera's
       rays at that camera's robust weak-perspective depth of the hand.
    3. Residual = reprojection error in pixels (with distortion) of ALL observations in all cameras; keep the
       subset with the least median of squares (the ``(n // 2 + 1)``-th smallest of the ``n`` observations).
    4. Rousseeuw's scale ``s0 = 1.4826 (1 + 5 / (n - p)) sqrt(median)``; inliers have residual ``<= cutoff s0``.
    5. Haralick LS refit on all inlier observations, started from the least-median pose.

    Parameters
    ----------
    model : array, shape (N, 3)
        Model points (for example the hand keypoints in the palm frame).
    camera : Camera or Rig
        One camera or a rig of C cameras.
    pixels : array, shape (N, 2) for a Camera or (C, N, 2) for a Rig
        Observed pixels (distorted image); NaN where not observed.
    n_subsets, outlier_fraction, confidence, cutoff, seed
        As in :func:`lms_rigid` (with ``p = 4``).
    tol, max_iterations
        Passed to the Haralick iterations.

    Returns
    -------
    LmsResult
        Model-to-world pose ``x_world = R x_model + T``; ``inliers`` shape (N,) for a Camera or (C, N) for a
        Rig; ``scale`` and ``median_residual`` in pixels. NaN pose when there are fewer than 4 usable
        observations of distinct points or no valid subset.

    Raises
    ------
    PoseError
        Shapes do not match or an option is out of range.

    References
    ----------
    Wu & Huang 1999, Sec. 3.2; Haralick et al., IEEE Trans. SMC 19(6), 1989; Rousseeuw & Leroy 1987.
    """
    # Long: the docstring (the five steps, why subsets of four, options); the body is those steps.
    _check_lms_options(n_subsets, outlier_fraction, confidence, cutoff)
    model, pixels, cameras, inlier_shape = _checked_image_points(model, camera, pixels)
    n_points = model.shape[0]

    usable = np.all(np.isfinite(pixels), axis=-1) & np.all(np.isfinite(model), axis=-1)
    cam_of, point_of = np.nonzero(usable)
    p = 4
    count = n_subsets if n_subsets is not None else required_subsets(outlier_fraction, confidence, p)
    if cam_of.size < p:
        return _failed(inlier_shape, f"{cam_of.size} usable image observations (need {p})")
    rays, origins, observed, depths = _observation_rays(model, cameras, pixels, usable, cam_of, point_of)

    subsets = _draw_subsets(model, point_of, p, count, np.random.default_rng(seed))
    if subsets.shape[0] == 0:
        return _failed(inlier_shape, "every subset of the usable points is collinear")
    rotation, translation, squared, medians = _subset_squared_reprojections(
        model, cameras, observed, cam_of, point_of, rays, origins, depths, subsets, tol, max_iterations
    )
    best = int(np.argmin(medians))
    if not np.isfinite(medians[best]):
        return _failed(inlier_shape, "no subset gave a pose (every 4-point fit failed)", int(subsets.shape[0]))

    scale = _robust_scale(float(medians[best]), cam_of.size, p, 1.0)
    keep = np.sqrt(squared[best]) <= cutoff * scale
    inliers = np.zeros((len(cameras), n_points), dtype=bool)
    inliers[cam_of[keep], point_of[keep]] = True
    refit_rotation, refit_translation = _refit_on_inliers(
        model, point_of[keep], rays[keep], origins[keep], rotation[best], translation[best], tol, max_iterations
    )
    return LmsResult(
        rotation=refit_rotation,
        translation=refit_translation,
        inliers=inliers.reshape(inlier_shape),
        scale=scale,
        median_residual=math.sqrt(float(medians[best])),
        n_subsets=int(subsets.shape[0]),
    )


def _checked_image_points(
    model: np.ndarray, camera: Camera | Rig, pixels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[Camera], tuple[int, ...]]:
    """The arguments of :func:`lms_pose_2d` checked: model (N, 3), pixels (C, N, 2), the cameras, the inliers' shape."""
    model = np.asarray(model, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64)
    if model.ndim != 2 or model.shape[1] != 3:
        raise PoseError(f"model points must have shape (N, 3), got {model.shape}")
    n_points = model.shape[0]
    single = isinstance(camera, Camera)
    cameras = [camera] if single else list(camera.cameras)
    expected = (n_points, 2) if single else (len(cameras), n_points, 2)
    if pixels.shape != expected:
        raise PoseError(
            f"pixels must have shape {expected} for this {'camera' if single else 'rig'}, got {pixels.shape}"
        )
    pixels = pixels.reshape(len(cameras), n_points, 2)
    inlier_shape = (n_points,) if single else (len(cameras), n_points)
    return model, pixels, cameras, inlier_shape


def _observation_rays(
    model: np.ndarray,
    cameras: list[Camera],
    pixels: np.ndarray,
    usable: np.ndarray,
    cam_of: np.ndarray,
    point_of: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World rays of the n usable observations (``usable`` (C, N), indexed by ``cam_of`` and ``point_of``).

    Returns the ray directions ``R_cam^T [x, y, 1]`` (n, 3), their origins (camera centres, (n, 3)), the
    observed pixels (n, 2) and each ray's start depth (n,), its camera's robust weak-perspective depth.
    """
    normalised = np.concatenate(
        [cam.undistort_points(pixels[index][usable[index]]) for index, cam in enumerate(cameras)]
    )
    rays_cam = np.concatenate([normalised, np.ones((normalised.shape[0], 1))], axis=1)
    rotations = np.stack([cam.R for cam in cameras])
    rays = np.einsum("nji,nj->ni", rotations[cam_of], rays_cam)  # R_cam^T v
    origins = np.stack([cam.center for cam in cameras])[cam_of]
    observed = pixels[cam_of, point_of]
    depths = _camera_depths(model[point_of], rays_cam, cam_of, len(cameras))
    return rays, origins, observed, depths


def _subset_squared_reprojections(
    model: np.ndarray,
    cameras: list[Camera],
    observed: np.ndarray,
    cam_of: np.ndarray,
    point_of: np.ndarray,
    rays: np.ndarray,
    origins: np.ndarray,
    depths: np.ndarray,
    subsets: np.ndarray,
    tol: float,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steps 2-3 of :func:`lms_pose_2d`: each subset's pose, and the squared reprojection errors of all observations.

    Returns the rotations (S, 3, 3), translations (S, 3), squared errors (S, n) (``inf`` where a point
    does not project) and their medians (S,).
    """
    rotation, translation, _ = _haralick_iterate(
        model[point_of[subsets]], rays[subsets], origins[subsets], depths[subsets], tol, max_iterations
    )
    world = np.einsum("sij,nj->sni", rotation, model) + translation[:, None, :]
    predicted = np.stack([cam.project(world) for cam in cameras])  # (C, S, N, 2)
    squared = np.sum((predicted[cam_of, :, point_of] - observed[:, None, :]) ** 2, axis=-1).T  # (S, n)
    squared = np.where(np.isfinite(squared), squared, np.inf)
    return rotation, translation, squared, _order_statistic(squared, cam_of.size)


def _refit_on_inliers(
    model: np.ndarray,
    point_of: np.ndarray,
    rays: np.ndarray,
    origins: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    tol: float,
    max_iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 5 of :func:`lms_pose_2d`: Haralick's LS pose of the inlier observations, from the least-median pose.

    ``point_of``, ``rays`` and ``origins`` are those of the inlier observations only. NaN pose when they
    see fewer than 3 distinct model points or collinear ones.
    """
    refit_rotation, refit_translation = np.full((3, 3), np.nan), np.full(3, np.nan)
    kept_points = np.unique(point_of)
    if kept_points.size >= 3 and _non_collinear(model[kept_points][None])[0]:
        start = np.einsum("ij,nj->ni", rotation, model[point_of]) + translation - origins
        start_depths = np.einsum("ni,ni->n", start, rays) / np.einsum("ni,ni->n", rays, rays)
        fitted = _haralick_iterate(
            model[point_of][None], rays[None], origins[None], start_depths[None], tol, max_iterations
        )
        refit_rotation, refit_translation = fitted[0][0], fitted[1][0]
    return refit_rotation, refit_translation
