"""Linear (DLT) triangulation of keypoints seen by several calibrated cameras, and its diagnostics.

This is the least-squares baseline of the 3D reconstruction: every view of a point contributes two
linear equations in its homogeneous coordinates and all of them are solved together by SVD, so one
gross outlier pulls the point away. :func:`triangulate_robust` is the outlier-proof variant: two-view
hypotheses scored by their consensus in all views, a weighted refit on the consistent views,
Gauss-Newton refinement of the reprojection error and the covariance of the result.

All functions are vectorised over any leading axes: the keypoints of all frames are triangulated by
one batched SVD, without a Python loop per point.

The intended call uses each camera's extrinsic matrix ``[R | t]`` and undistorted normalised
coordinates (:meth:`mvcap.geometry.camera.Camera.undistort_points`), see :func:`triangulate_rig`: their
entries are all of order one, which keeps the 2C x 4 systems well conditioned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mvcap.geometry.camera import Camera, Rig
from mvcap.geometry.errors import TriangulationError
from mvcap.validate import check_count, check_positive

__all__ = [
    "DEFAULT_THRESHOLD_SIGMAS",
    "RobustTriangulation",
    "TriangulationError",
    "camera_pairs",
    "count_views",
    "extrinsic_matrices",
    "normalized_observations",
    "reprojection_errors",
    "triangulate_dlt",
    "triangulate_rig",
    "triangulate_robust",
]


def count_views(valid: np.ndarray) -> np.ndarray:
    """Number of valid views of each point.

    Parameters
    ----------
    valid : array of bool, shape (..., C)

    Returns
    -------
    count : array of int, shape (...)
    """
    return np.count_nonzero(np.asarray(valid, dtype=bool), axis=-1)


def _usable_views(
    points: np.ndarray, valid: np.ndarray | None, weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Which views take part, shape (..., C), and the square root of their weights, shape (..., C)."""
    usable = np.all(np.isfinite(points), axis=-1)
    if valid is not None:
        usable = usable & np.asarray(valid, dtype=bool)
    if weights is None:
        return usable, usable.astype(np.float64)
    weights = np.broadcast_to(np.asarray(weights, dtype=np.float64), usable.shape)
    if np.any(weights < 0):
        raise TriangulationError("triangulation weights must be non-negative")
    usable = usable & np.isfinite(weights) & (weights > 0)
    return usable, np.sqrt(np.where(usable, weights, 0.0))


def triangulate_dlt(
    projections: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Linear triangulation of points seen by C cameras, vectorised over any leading axes.

    Each usable view ``c`` of a point with image coordinates ``(u, v)`` contributes the rows
    ``u P_c[2] - P_c[0]`` and ``v P_c[2] - P_c[1]`` of a homogeneous system ``A X = 0``; each row is
    scaled to unit length and then by ``sqrt(weight)``, and unusable views contribute zero rows, so
    every point has the same ``2C x 4`` system and all of them are solved by one batched SVD (``X``
    is the right singular vector of the smallest singular value).

    Parameters
    ----------
    projections : array, shape (C, 3, 4)
        Projection matrix of each camera, mapping homogeneous world points to the coordinates in
        ``points``: ``[R | t]`` for normalised coordinates, ``K [R | t]`` for undistorted pixels.
    points : array, shape (..., C, 2)
        Image coordinates of each point in each view; a view with a NaN coordinate is unusable.
    valid : array of bool, shape (..., C), optional
        Views to use (in addition to the finite ones); all by default.
    weights : array, shape (..., C), optional
        Non-negative weight of each view's squared algebraic residuals (e.g. detector confidence);
        weight 0 or NaN drops the view. Equal weights by default.

    Returns
    -------
    points3d : array, shape (..., 3)
        World coordinates; NaN where fewer than two views are usable or the solution lies at
        infinity (e.g. all usable rays parallel).

    Notes
    -----
    Unit-length rows make the solution independent of how each projection matrix is scaled (any
    ``s P_c`` is the same camera) and stop views with longer focal lengths from dominating when pixel
    coordinates are used. Measured on the 4-camera rig of :func:`mvcap.sim.rig.make_rig` (20 000
    points, 1 px noise): with normalised coordinates and ``[R | t]`` the scaling changes nothing
    measurable (RMS 3D error 0.911 mm either way, noise-free errors ~2e-16 m, ``A`` has singular-value
    ratios s1/s3 ~ 1.3); with undistorted pixels and ``K [R | t]`` it lowers the RMS error from 0.927 to
    0.911 mm. The Cramer-Rao bound of that geometry is 0.901 mm, so linear triangulation is within
    ~1 % of optimal for Gaussian noise; its weakness is gross outliers.

    References
    ----------
    R. Hartley and A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., Cambridge
    University Press, 2004, Sec. 12.2 (linear triangulation) and Sec. 4.4 (normalisation).

    Examples
    --------
    Two cameras 20 cm apart, normalised coordinates of one point:

    >>> projections = np.array([np.hstack([np.eye(3), np.zeros((3, 1))]),
    ...                         np.hstack([np.eye(3), [[-0.2], [0.0], [0.0]]])])
    >>> point = np.array([0.1, 0.05, 1.0])
    >>> homogeneous = projections @ np.append(point, 1.0)
    >>> xy = homogeneous[:, :2] / homogeneous[:, 2:]
    >>> bool(np.allclose(triangulate_dlt(projections, xy), point))
    True
    >>> triangulate_dlt(projections, np.array([xy[0], [np.nan, np.nan]]))  # one usable view
    array([nan, nan, nan])
    """
    # Long: the docstring (the method, shapes, an example); the body is short.
    projections = np.asarray(projections, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if projections.ndim != 3 or projections.shape[1:] != (3, 4):
        raise TriangulationError(f"projections must have shape (C, 3, 4), got {projections.shape}")
    n_cameras = projections.shape[0]
    if points.ndim < 2 or points.shape[-2:] != (n_cameras, 2):
        raise TriangulationError(
            f"points must have shape (..., {n_cameras}, 2) for {n_cameras} cameras, got {points.shape}"
        )
    usable, row_scale = _usable_views(points, valid, weights)
    batch_shape = points.shape[:-2]

    coordinates = np.where(usable[..., None], points, 0.0)
    # rows[..., c, k, :] = coordinate_k * P_c[2] - P_c[k], shape (..., C, 2, 4)
    rows = coordinates[..., :, :, None] * projections[:, None, 2, :] - projections[:, :2, :]
    norms = np.linalg.norm(rows, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(norms > 0, row_scale[..., None, None] / norms, 0.0)
    system = (rows * scale).reshape(-1, 2 * n_cameras, 4)

    enough = count_views(usable).reshape(-1) >= 2
    homogeneous = np.full((system.shape[0], 4), np.nan)
    if np.any(enough):
        _, _, vt = np.linalg.svd(system[enough])
        homogeneous[enough] = vt[:, -1, :]
    w = homogeneous[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        # A point at infinity (w ~ 0 relative to the direction) has no finite position.
        finite = np.abs(w) > 1e-12 * np.linalg.norm(homogeneous[:, :3], axis=-1)
        result = np.where(finite[:, None], homogeneous[:, :3] / w[:, None], np.nan)
    return result.reshape(batch_shape + (3,))


def extrinsic_matrices(rig: Rig) -> np.ndarray:
    """``[R | t]`` of every camera of a rig, shape (C, 3, 4): projections for normalised coordinates."""
    return np.stack([np.hstack([camera.R, camera.t[:, None]]) for camera in rig.cameras])


def normalized_observations(rig: Rig, pixels: np.ndarray) -> np.ndarray:
    """Undistort the detections of every camera of a rig into normalised image coordinates.

    Parameters
    ----------
    rig : Rig
        C cameras.
    pixels : array, shape (..., C, 2)
        Pixel coordinates of the recorded (distorted) images; NaN rows stay NaN.

    Returns
    -------
    xy : array, shape (..., C, 2)
        Normalised coordinates ``(x/z, y/z)`` in each camera's frame.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim < 2 or pixels.shape[-2:] != (len(rig), 2):
        raise TriangulationError(
            f"pixels must have shape (..., {len(rig)}, 2) for a rig of {len(rig)}, got {pixels.shape}"
        )
    return np.stack([camera.undistort_points(pixels[..., c, :]) for c, camera in enumerate(rig.cameras)], axis=-2)


def triangulate_rig(
    rig: Rig,
    pixels: np.ndarray,
    valid: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """DLT triangulation of detections in distorted pixels: undistort, then :func:`triangulate_dlt`.

    Parameters
    ----------
    rig : Rig
        C calibrated cameras.
    pixels : array, shape (..., C, 2)
        Detections in the recorded images (e.g. ``MultiViewFrame.points``), NaN where missing.
    valid : array of bool, shape (..., C), optional
        Views to use; all finite ones by default.
    weights : array, shape (..., C), optional
        Per-view weights, see :func:`triangulate_dlt`.

    Returns
    -------
    points3d : array, shape (..., 3)
        World coordinates (m); NaN where fewer than two views are usable.

    References
    ----------
    Hartley & Zisserman 2004, Sec. 12.2.
    """
    return triangulate_dlt(extrinsic_matrices(rig), normalized_observations(rig, pixels), valid, weights)


def reprojection_errors(rig: Rig, points3d: np.ndarray, observed_pixels: np.ndarray) -> np.ndarray:
    """Distance between each observation and the projection of its 3D point, in each camera.

    Parameters
    ----------
    rig : Rig
        C cameras.
    points3d : array, shape (..., 3)
        World points (m); NaN rows give NaN errors.
    observed_pixels : array, shape (..., C, 2)
        Observations in the recorded (distorted) images; NaN where unobserved.

    Returns
    -------
    errors : array, shape (..., C)
        Pixels. NaN where the view is unobserved or the point is NaN; ``inf`` where the view observed
        the point but the point lies at or behind that camera (no projection can explain it).
    """
    points3d = np.asarray(points3d, dtype=np.float64)
    observed_pixels = np.asarray(observed_pixels, dtype=np.float64)
    if points3d.shape[-1:] != (3,):
        raise TriangulationError(f"points3d must have shape (..., 3), got {points3d.shape}")
    if observed_pixels.shape != points3d.shape[:-1] + (len(rig), 2):
        raise TriangulationError(
            f"observed_pixels must have shape {points3d.shape[:-1] + (len(rig), 2)} for points of shape "
            f"{points3d.shape} and {len(rig)} cameras, got {observed_pixels.shape}"
        )
    projected = np.moveaxis(rig.project(points3d), 0, -2)  # (..., C, 2)
    errors = np.linalg.norm(projected - observed_pixels, axis=-1)
    behind = (
        np.all(np.isfinite(points3d), axis=-1)[..., None]
        & np.all(np.isfinite(observed_pixels), axis=-1)
        & ~np.all(np.isfinite(projected), axis=-1)
    )
    return np.where(behind, np.inf, errors)


# --------------------------------------------------------------------------------------------------
# Robust triangulation

#: 99 % quantile of a 2D standard Gaussian's length, sqrt(chi2_2(0.99)) = sqrt(-2 ln 0.01) (closed form
#: for two degrees of freedom).
_CHI2_2_99_SQRT = math.sqrt(-2.0 * math.log(0.01))
#: Default inlier gate in units of the pixel noise sigma: twice the 99 % radius of a 2D Gaussian, see
#: :func:`triangulate_robust` (Notes) for why the margin of 2.
DEFAULT_THRESHOLD_SIGMAS = 2.0 * _CHI2_2_99_SQRT
_REFINE_ITERATIONS = 5


@dataclass(frozen=True)
class RobustTriangulation:
    """Result of :func:`triangulate_robust`; leading axes ``...`` are those of the input pixels.

    Attributes
    ----------
    points : array, shape (..., 3)
        World coordinates (m); NaN where fewer than ``min_views`` consistent views were found.
    inliers : array of bool, shape (..., C)
        The views the point was fitted to (all False where ``points`` is NaN).
    reprojection_error_px : array, shape (..., C)
        Distance between each observed view and the projection of the point (pixels), inlier or not;
        NaN where the view is unobserved or the point is NaN, ``inf`` where it lies behind that camera.
    n_views : array of int, shape (...)
        Number of inlier views (0 where ``points`` is NaN).
    covariance : array, shape (..., 3, 3)
        Covariance of ``points`` (m^2) from the linearised projections of the inlier views and the
        pixel noise ``noise_px``; NaN where ``points`` is NaN.
    """

    points: np.ndarray
    inliers: np.ndarray
    reprojection_error_px: np.ndarray
    n_views: np.ndarray
    covariance: np.ndarray


def camera_pairs(rig: Rig) -> np.ndarray:
    """All camera pairs of a rig, best-conditioned for triangulation first.

    A pair's quality is the sine of the angle between the directions from the rig's common target
    (the point closest, in least squares, to all optical axes) to its two camera centres: rays
    crossing at right angles pin a point best, nearly parallel or opposite rays worst. Where the
    optical axes do not define a target (all parallel), the baseline length is used instead. Ties keep
    the order of the camera indices, so the ranking is deterministic.

    Parameters
    ----------
    rig : Rig
        C >= 2 cameras.

    Returns
    -------
    pairs : array of int, shape (C (C - 1) / 2, 2)
        Camera indices ``(a, b)`` with ``a < b``, best pair first.
    """
    centers = rig.centers
    axes = np.stack([camera.R[2] for camera in rig.cameras])  # optical axes in world coordinates, (C, 3)
    first, second = np.triu_indices(len(rig), k=1)
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]  # (C, 3, 3) onto each axis' normal plane
    normal_matrix = projectors.sum(axis=0)
    if np.linalg.cond(normal_matrix) < 1e8:
        target = np.linalg.solve(normal_matrix, np.einsum("cij,cj->i", projectors, centers))
        directions = centers - target
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        quality = np.linalg.norm(np.cross(directions[first], directions[second]), axis=1)
    else:
        quality = np.linalg.norm(centers[first] - centers[second], axis=1)
    order = np.lexsort((np.arange(first.size), -np.round(quality, 12)))
    return np.stack([first[order], second[order]], axis=1)


def _project_with_jacobian(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixels of world points and their derivatives with respect to the point.

    Parameters
    ----------
    camera : Camera
    points : array, shape (N, 3)

    Returns
    -------
    pixels : array, shape (N, 2)
        NaN for points at or behind the camera plane.
    jacobian : array, shape (N, 2, 3)
        ``d pixels / d point`` (pixels per metre); NaN where ``pixels`` is.
    """
    camera_points = points @ camera.R.T + camera.t
    z = camera_points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse_z = np.where(z > 0, 1.0 / z, np.nan)
    x, y = camera_points[:, 0] * inverse_z, camera_points[:, 1] * inverse_z
    k1, k2, p1, p2, k3, k4, k5, k6 = camera.dist8
    r2 = x * x + y * y
    numerator = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    denominator = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    radial = numerator / denominator
    numerator_slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    denominator_slope = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    radial_slope = (numerator_slope * denominator - numerator * denominator_slope) / denominator**2  # d radial/d r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    cross = 2 * x * y * radial_slope + 2 * p1 * x + 2 * p2 * y  # d xd / d y = d yd / d x
    distortion = np.empty((len(points), 2, 2))
    distortion[:, 0, 0] = radial + 2 * x * x * radial_slope + 2 * p1 * y + 6 * p2 * x
    distortion[:, 0, 1] = cross
    distortion[:, 1, 0] = cross
    distortion[:, 1, 1] = radial + 2 * y * y * radial_slope + 6 * p1 * y + 2 * p2 * x
    K = camera.K
    pixels = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)
    # d (x, y) / d camera point, (N, 2, 3)
    perspective = np.zeros((len(points), 2, 3))
    perspective[:, 0, 0] = inverse_z
    perspective[:, 1, 1] = inverse_z
    perspective[:, 0, 2] = -x * inverse_z
    perspective[:, 1, 2] = -y * inverse_z
    jacobian = K[:2, :2] @ distortion @ perspective @ camera.R
    return pixels, jacobian


def _project_all(rig: Rig, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_project_with_jacobian` in every camera: pixels (N, C, 2), jacobians (N, C, 2, 3)."""
    projected = [_project_with_jacobian(camera, points) for camera in rig.cameras]
    return np.stack([p for p, _ in projected], axis=1), np.stack([j for _, j in projected], axis=1)


def _view_errors(rig: Rig, points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Reprojection distance (N, C) of points (N, 3) to observations (N, C, 2); NaN if either is missing."""
    projected = np.stack([camera.project(points) for camera in rig.cameras], axis=1)
    return np.linalg.norm(projected - pixels, axis=-1)


def _linear_points(projections: np.ndarray, xy: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Inhomogeneous weighted DLT of each point from its own views, by 3 x 3 normal equations.

    Parameters
    ----------
    projections : array, shape (N, V, 3, 4) or (V, 3, 4)
        ``[R | t]`` of each point's views.
    xy : array, shape (N, V, 2)
        Normalised coordinates; rows with zero weight may hold anything finite.
    weights : array, shape (N, V)
        Non-negative view weights, 0 for views that do not take part.

    Returns
    -------
    points : array, shape (N, 3)
        NaN where the views do not determine a point (fewer than two, or parallel rays).

    Notes
    -----
    The rows of :func:`triangulate_dlt` (unit length, scaled by ``sqrt(weight)``) with the homogeneous
    coordinate fixed to 1 (Hartley & Zisserman 2004, Sec. 12.2, "inhomogeneous method"): the point is
    finite near the rig, so nothing is lost, and a batched 3 x 3 solve is several times faster than
    the batched SVD of the homogeneous system. Exact on noise-free data.
    """
    rows = xy[..., :, :, None] * projections[..., :, None, 2, :] - projections[..., :, :2, :]  # (N, V, 2, 4)
    rows = rows * (np.sqrt(weights)[..., None, None] / np.linalg.norm(rows, axis=-1, keepdims=True))
    rows = rows.reshape(rows.shape[0], -1, 4)
    linear = rows[..., :3]
    normal = np.matmul(np.swapaxes(linear, 1, 2), linear)
    right = -np.matmul(np.swapaxes(linear, 1, 2), rows[..., 3:])[..., 0]
    # Relative determinant: ~1 for well-crossing unit rows, ~0 when the rays are (nearly) parallel.
    scale = np.trace(normal, axis1=1, axis2=2) / 3.0
    with np.errstate(invalid="ignore", divide="ignore"):
        solvable = np.abs(np.linalg.det(normal)) > 1e-12 * scale**3
    points = np.full((rows.shape[0], 3), np.nan)
    points[solvable] = np.linalg.solve(normal[solvable], right[solvable][..., None])[..., 0]
    return points


def _pair_slots(
    pairs: np.ndarray, observed: np.ndarray, max_pairs: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Which camera pairs each point's hypotheses come from.

    Of the pairs whose two views both observe the point, the best-ranked ``max_pairs - max_pairs // 2``
    are taken, and the rest of the budget is a random sample (``rng``, different per point) of the
    remaining ones, so that a camera that is wrong for a point cannot be in all of its hypotheses
    just because it belongs to the widest pairs.

    Returns
    -------
    slots : array of int, shape (N, P)
        Index into ``pairs`` of each hypothesis, P = min(max_pairs, number of pairs).
    usable : array of bool, shape (N, P)
        Whether the slot holds a pair observed in both views.
    """
    n_points, n_pairs = observed.shape[0], len(pairs)
    both = observed[:, pairs[:, 0]] & observed[:, pairs[:, 1]]  # (N, n_pairs), pairs in rank order
    n_slots = min(max_pairs, n_pairs)
    if n_slots == n_pairs:
        slots = np.broadcast_to(np.arange(n_pairs), (n_points, n_pairs))
        return slots, both
    n_ranked = n_slots - n_slots // 2
    # Position of each pair among the point's observed pairs (0 = best), -1 if unobserved.
    position = np.where(both, np.cumsum(both, axis=1) - 1, -1)
    random_keys = n_ranked + rng.random((n_points, n_pairs))
    keys = np.where(~both, np.inf, np.where(position < n_ranked, position, random_keys))
    slots = np.argsort(keys, axis=1, kind="stable")[:, :n_slots]
    usable = np.isfinite(np.take_along_axis(keys, slots, axis=1))
    return slots, usable


def _normal_equations(
    jacobian: np.ndarray, residual: np.ndarray, weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``sum_c w_c J_c^T J_c`` (N, 3, 3) and ``sum_c w_c J_c^T r_c`` (N, 3) from J (N, C, 2, 3), r (N, C, 2)."""
    root = np.sqrt(weights)
    weighted = (jacobian * root[..., None, None]).reshape(len(jacobian), -1, 3)  # (N, 2C, 3)
    transposed = np.swapaxes(weighted, 1, 2)
    hessian = np.matmul(transposed, weighted)
    gradient = np.matmul(transposed, (residual * root[..., None]).reshape(len(residual), -1, 1))[..., 0]
    return hessian, gradient


def _refine(
    rig: Rig, points: np.ndarray, pixels: np.ndarray, weights: np.ndarray, iterations: int
) -> np.ndarray:
    """Gauss-Newton steps on the weighted squared reprojection error of every point at once.

    ``points`` (N, 3) start values (NaN rows are left alone), ``pixels`` (N, C, 2), ``weights`` (N, C)
    with 0 for views that do not take part. A step is kept only where it lowers the cost, so a point
    never gets worse than its start.
    """

    def residuals_and_cost(candidate: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        projected, jacobian = _project_all(rig, candidate)
        residual = projected - pixels
        used = weights > 0
        cost = np.sum(np.where(used, weights * np.sum(residual**2, axis=-1), 0.0), axis=-1)
        # A used view behind the camera (NaN projection) makes the candidate unacceptable.
        cost = np.where(np.any(used & ~np.all(np.isfinite(residual), axis=-1), axis=-1), np.inf, cost)
        return np.where(used[..., None], residual, 0.0), np.where(used[..., None, None], jacobian, 0.0), cost

    active = np.all(np.isfinite(points), axis=-1)
    points = points.copy()
    residual, jacobian, cost = residuals_and_cost(np.where(active[:, None], points, 0.0))
    for _ in range(iterations):
        if not active.any():
            break
        hessian, gradient = _normal_equations(jacobian, residual, weights)
        with np.errstate(invalid="ignore"):
            solvable = active & np.isfinite(cost) & (np.linalg.det(hessian) > 0)
        step = np.zeros_like(points)
        step[solvable] = -np.linalg.solve(hessian[solvable], gradient[solvable][..., None])[..., 0]
        candidate = np.where(solvable[:, None], points + step, np.where(active[:, None], points, 0.0))
        new_residual, new_jacobian, new_cost = residuals_and_cost(candidate)
        better = solvable & (new_cost < cost)
        points = np.where(better[:, None], candidate, points)
        residual = np.where(better[:, None, None], new_residual, residual)
        jacobian = np.where(better[:, None, None, None], new_jacobian, jacobian)
        cost = np.where(better, new_cost, cost)
        # Converged where the step no longer moves the point by more than a nanometre.
        active &= better & (np.linalg.norm(step, axis=-1) > 1e-9)
    return points


def _fit(
    rig: Rig,
    extrinsics: np.ndarray,
    normalized: np.ndarray,
    pixels: np.ndarray,
    inliers: np.ndarray,
    weights: np.ndarray,
    refine: bool,
) -> np.ndarray:
    """Weighted DLT on the inlier views, then optional Gauss-Newton refinement: (N, 3)."""
    used = np.where(inliers, weights, 0.0)
    points = _linear_points(extrinsics, np.where(used[..., None] > 0, normalized, 0.0), used)
    if refine:
        points = _refine(rig, points, pixels, np.where(inliers, weights, 0.0), _REFINE_ITERATIONS)
    return points


def triangulate_robust(
    rig: Rig,
    pixels: np.ndarray,
    scores: np.ndarray | None = None,
    *,
    threshold_px: float | None = None,
    noise_px: float = 1.0,
    min_views: int = 2,
    max_pairs: int = 28,
    refine: bool = True,
    seed: int = 0,
) -> RobustTriangulation:
    """Outlier-proof triangulation of detections from C cameras, vectorised over all points at once.

    1. Undistort every detection to normalised coordinates (:func:`normalized_observations`).
    2. Hypotheses: for up to ``max_pairs`` camera pairs per point (the best-conditioned pairs of
       :func:`camera_pairs` among those observing it, half of the budget, and a seeded random sample
       of its other observed pairs for the rest), the two-view DLT point. Each hypothesis is projected
       (with distortion) into all C cameras and its inliers are the observed views within
       ``threshold_px`` of it. Each point keeps the hypothesis with the most inliers, ties broken by
       the lowest sum of inlier errors.
    3. Weighted DLT on those inliers (weights = ``scores``), then Gauss-Newton refinement of the
       weighted squared reprojection error (``refine``).
    4. Inliers are re-evaluated once at the refined point (all observed views within ``threshold_px``)
       and the point is refitted where they changed.
    5. Points with fewer than ``min_views`` inliers are NaN. Covariance
       ``noise_px^2 (sum_c w_c J_c^T J_c)^-1`` with ``J_c`` the 2 x 3 Jacobian of view c's pixel
       projection at the point, summed over the inlier views.

    The loop is over hypothesis slots (at most ``max_pairs``), each step vectorised over all points, so
    the cost is ``O(points x max_pairs x C)``: linear in the number of cameras for a fixed budget.

    Parameters
    ----------
    rig : Rig
        C >= 2 calibrated cameras.
    pixels : array, shape (..., C, 2)
        Detections in the recorded (distorted) images, NaN where missing.
    scores : array, shape (..., C), optional
        Detection confidences in (0, 1]; view c is modelled as having pixel noise
        ``noise_px / sqrt(score_c)`` (a score is an inverse-variance factor, 1 = nominal noise). A
        score of 0 or NaN drops the view. All views count equally by default.
    threshold_px : float, optional
        Inlier gate on the reprojection distance in pixels; ``DEFAULT_THRESHOLD_SIGMAS * noise_px``
        (= 6.07 ``noise_px``) by default. The gate does not widen for low scores: a confident and a
        doubtful detection must both be geometrically consistent to be used.
    noise_px : float
        Standard deviation of the detection noise on each pixel axis (for score 1).
    min_views : int
        Fewest consistent views (>= 2) to report a point.
    max_pairs : int
        Hypothesis budget per point (>= 1); 28 covers all pairs of up to 8 cameras.
    refine : bool
        Gauss-Newton refinement after each DLT refit (the maximum-likelihood point for Gaussian noise)
        instead of the linear solution alone.
    seed : int
        Seed (>= 0) of the random part of the hypothesis sample, used only when a point is observed by
        more pairs than ``max_pairs``; the same input and seed give identical output. The sample is
        drawn for the whole call, so it also depends on which points are triangulated together.

    Returns
    -------
    RobustTriangulation

    Raises
    ------
    TriangulationError
        Wrong shapes, negative scores or invalid options.

    Notes
    -----
    Default gate. At the true point a view's error is 2D Gaussian with sigma ``noise_px`` per axis, so
    its length exceeds ``sqrt(chi2_2(0.99)) noise_px = 3.03 noise_px`` with probability 1 %. A
    hypothesis is fitted to two views only and is uncertain itself: a third view's residual has
    covariance ``noise_px^2 (I + J_c Cov_ab J_c^T)``, ``Cov_ab`` the two-view covariance in units of
    ``noise_px^2``. Its largest eigenvalue ``k`` (99th percentile over the workspace) is 0.5-6 for the
    pairs of :func:`mvcap.sim.rig.make_rig` (4 cameras), up to 16 for the narrowest pairs of 8
    cameras; ``k <= 3`` means a residual sigma of at most ``2 noise_px``, hence the margin of 2. The
    hypothesis stage only has to find one good pair per point: measured with 1 px noise, a third view
    is wrongly rejected by a pair's hypothesis in 0.05 % (median pair; worst pair 0.3 % with 4
    cameras, 4 % with 8), and after the refit on all inliers, whose residuals have sigma below
    ``noise_px``, no true inlier of 5000 points was rejected with 4, 8 or 16 cameras. Gross errors
    (the simulator's are >= 10 px) lie far outside the gate.

    Ambiguity. With only two correct views of four, a correct pair and a pair of one correct and one
    wrong detection (lying near the epipolar line of the other) both explain two views; the lower
    error sum decides, which is sometimes wrong. Such points are a few per cent of those with two
    outliers, see ``benchmarks/triangulation.py``.

    Covariance. The refined point minimises ``sum_c w_c |r_c|^2``; to first order its error is
    ``-(J^T W J)^-1 J^T W e`` and with ``Cov(e_c) = noise_px^2 / w_c I`` this has covariance
    ``noise_px^2 (J^T W J)^-1`` (the Cramer-Rao bound of the inlier views). Without refinement the DLT
    point is within ~1 % of it (see :func:`triangulate_dlt`).

    References
    ----------
    M. A. Fischler and R. C. Bolles, "Random sample consensus: a paradigm for model fitting with
    applications to image analysis and automated cartography", Comm. ACM 24(6), 1981, pp. 381-395.
    R. Hartley and A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., Cambridge
    University Press, 2004: Sec. 12.2 (linear triangulation), Sec. 4.7 (robust estimation and the
    chi-square inlier threshold), Sec. 5.2 and A6.2 (covariance of a least-squares estimate and
    Gauss-Newton).
    """
    # Long: the docstring (steps, options, the gate's derivation); the body is the five steps as functions.
    n_cameras = len(rig)
    pixels, noise_px, threshold_px, min_views, max_pairs, seed = _checked_robust_options(
        rig, pixels, noise_px, threshold_px, min_views, max_pairs, seed
    )
    batch_shape = pixels.shape[:-2]
    pixels = pixels.reshape(-1, n_cameras, 2)
    observed, weights = _observed_views(pixels, scores, batch_shape)
    pixels = np.where(observed[..., None], pixels, np.nan)

    extrinsics = extrinsic_matrices(rig)
    normalized = normalized_observations(rig, pixels)
    best_inliers = _best_hypotheses(rig, extrinsics, normalized, pixels, observed, threshold_px, max_pairs, seed)
    views = _Views(rig, extrinsics, normalized, pixels, weights, refine)
    points, inliers, enough = _fit_consensus(views, best_inliers, min_views)
    points, inliers, errors = _refit_at_new_consensus(views, points, inliers, enough, observed, threshold_px, min_views)
    valid = (count_views(inliers) >= min_views) & np.all(np.isfinite(points), axis=-1)
    inliers &= valid[:, None]
    points[~valid] = np.nan
    errors[~valid] = np.nan
    covariance = _covariance(rig, points, inliers, weights, valid, noise_px)

    return RobustTriangulation(
        points=points.reshape(batch_shape + (3,)),
        inliers=inliers.reshape(batch_shape + (n_cameras,)),
        reprojection_error_px=errors.reshape(batch_shape + (n_cameras,)),
        n_views=count_views(inliers).reshape(batch_shape),
        covariance=covariance.reshape(batch_shape + (3, 3)),
    )


class _Views(NamedTuple):
    """The flattened observations of :func:`triangulate_robust` and the settings every :func:`_fit` of them uses."""

    rig: Rig
    extrinsics: np.ndarray  # (C, 3, 4)
    normalized: np.ndarray  # (N, C, 2)
    pixels: np.ndarray  # (N, C, 2)
    weights: np.ndarray  # (N, C)
    refine: bool


def _checked_robust_options(
    rig: Rig, pixels: np.ndarray, noise_px: float, threshold_px: float | None, min_views: int, max_pairs: int,
    seed: int,
) -> tuple[np.ndarray, float, float, int, int, int]:
    """The arguments of :func:`triangulate_robust` checked: pixels (..., C, 2) as float64, then the options."""
    n_cameras = len(rig)
    if n_cameras < 2:
        raise TriangulationError(f"robust triangulation needs a rig of at least 2 cameras, got {n_cameras}")
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim < 2 or pixels.shape[-2:] != (n_cameras, 2):
        raise TriangulationError(
            f"pixels must have shape (..., {n_cameras}, 2) for a rig of {n_cameras} cameras, got {pixels.shape}"
        )
    noise_px = check_positive("noise_px", noise_px, TriangulationError)
    threshold_px = (
        DEFAULT_THRESHOLD_SIGMAS * noise_px
        if threshold_px is None
        else check_positive("threshold_px", threshold_px, TriangulationError)
    )
    min_views = check_count("min_views", min_views, 2, TriangulationError)
    max_pairs = check_count("max_pairs", max_pairs, 1, TriangulationError)
    seed = check_count("seed", seed, 0, TriangulationError)
    return pixels, noise_px, threshold_px, min_views, max_pairs, seed


def _observed_views(
    pixels: np.ndarray, scores: np.ndarray | None, batch_shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Which views observe each point (finite pixels, positive score), (N, C), and their weights, (N, C).

    ``pixels`` (N, C, 2) are the detections flattened over ``batch_shape``, the leading axes ``scores``
    must broadcast to; a view's weight is its score (1 without scores), 0 where it does not observe.
    """
    n_cameras = pixels.shape[1]
    observed = np.all(np.isfinite(pixels), axis=-1)
    if scores is None:
        return observed, np.ones(observed.shape)
    try:
        weights = np.broadcast_to(np.asarray(scores, dtype=np.float64), batch_shape + (n_cameras,))
    except ValueError as exc:
        raise TriangulationError(
            f"scores must have shape {batch_shape + (n_cameras,)} (one per view), got {np.shape(scores)}"
        ) from exc
    weights = weights.reshape(-1, n_cameras)
    if np.any(weights < 0) or np.any(np.isinf(weights)):
        raise TriangulationError("scores must be finite and non-negative")
    observed &= np.isfinite(weights) & (weights > 0)
    return observed, np.where(observed, weights, 0.0)


def _best_hypotheses(
    rig: Rig,
    extrinsics: np.ndarray,
    normalized: np.ndarray,
    pixels: np.ndarray,
    observed: np.ndarray,
    threshold_px: float,
    max_pairs: int,
    seed: int,
) -> np.ndarray:
    """Step 2 of :func:`triangulate_robust`: the inliers (N, C) of each point's best two-view hypothesis.

    The best hypothesis has the most inliers, ties broken by the lowest sum of inlier errors; a point
    without any observed pair has no inliers.
    """
    n_points, n_cameras = observed.shape
    pairs = camera_pairs(rig)
    slots, usable = _pair_slots(pairs, observed, max_pairs, np.random.default_rng(seed))

    # Keep per point the pair with the best (inlier count, -inlier error sum).
    best_key = np.full(n_points, -np.inf)
    best_inliers = np.zeros(observed.shape, dtype=bool)
    # Ranks a hypothesis by inlier count first: the error sum is always below threshold x C.
    count_scale = threshold_px * n_cameras + 1.0
    rows = np.arange(n_points)
    for slot in range(slots.shape[1]):
        take = usable[:, slot]
        if not take.any():
            continue
        pair = pairs[slots[take, slot]]
        index = rows[take]
        hypothesis = _linear_points(
            extrinsics[pair], normalized[index[:, None], pair], np.ones(pair.shape)
        )
        errors = _view_errors(rig, hypothesis, pixels[index])
        with np.errstate(invalid="ignore"):
            inliers = errors < threshold_px
        key = count_scale * np.count_nonzero(inliers, axis=-1) - np.sum(np.where(inliers, errors, 0.0), axis=-1)
        better = key > best_key[index]
        best_key[index[better]] = key[better]
        best_inliers[index[better]] = inliers[better]
    return best_inliers


def _fit_consensus(
    views: _Views, best_inliers: np.ndarray, min_views: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3 of :func:`triangulate_robust`: :func:`_fit` of the points with at least ``min_views`` inliers.

    Returns the points (N, 3), NaN where too few inliers, their inliers (N, C) and that mask, (N,).
    """
    rig, extrinsics, normalized, pixels, weights, refine = views
    enough = count_views(best_inliers) >= min_views
    inliers = best_inliers & enough[:, None]
    points = np.full((len(best_inliers), 3), np.nan)
    if enough.any():
        points[enough] = _fit(
            rig, extrinsics, normalized[enough], pixels[enough], inliers[enough], weights[enough], refine
        )
    return points, inliers, enough


def _refit_at_new_consensus(
    views: _Views,
    points: np.ndarray,
    inliers: np.ndarray,
    enough: np.ndarray,
    observed: np.ndarray,
    threshold_px: float,
    min_views: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 4 of :func:`triangulate_robust`: one re-evaluation of the consensus at the fitted points.

    Where the observed views within ``threshold_px`` of a point differ from its inliers, they become its
    inliers, and the point is refitted to them if they are at least ``min_views``. Returns the points
    (N, 3, ``points`` updated in place), the inliers (N, C) and the reprojection errors (N, C).
    """
    rig, extrinsics, normalized, pixels, weights, refine = views
    errors = reprojection_errors(rig, points, pixels)
    with np.errstate(invalid="ignore"):
        new_inliers = observed & (errors < threshold_px)
    changed = enough & np.any(new_inliers != inliers, axis=-1)
    refit = changed & (count_views(new_inliers) >= min_views)
    if refit.any():
        points[refit] = _fit(
            rig, extrinsics, normalized[refit], pixels[refit], new_inliers[refit], weights[refit], refine
        )
        errors[refit] = reprojection_errors(rig, points[refit], pixels[refit])
    return points, np.where(changed[:, None], new_inliers, inliers), errors


def _covariance(
    rig: Rig, points: np.ndarray, inliers: np.ndarray, weights: np.ndarray, valid: np.ndarray, noise_px: float
) -> np.ndarray:
    """Step 5 of :func:`triangulate_robust`: ``noise_px^2 (sum_c w_c J_c^T J_c)^-1`` over the inlier views.

    Shape (N, 3, 3); NaN for the points that are not ``valid`` or whose information matrix is singular.
    """
    covariance = np.full((len(points), 3, 3), np.nan)
    if valid.any():
        _, jacobian = _project_all(rig, points[valid])
        view_weights = np.where(inliers[valid], weights[valid], 0.0)
        jacobian = np.where(view_weights[..., None, None] > 0, jacobian, 0.0)
        information, _ = _normal_equations(jacobian, np.zeros(jacobian.shape[:-1]), view_weights)
        with np.errstate(invalid="ignore"):
            invertible = np.linalg.det(information) > 0
        block = np.full((np.count_nonzero(valid), 3, 3), np.nan)
        block[invertible] = noise_px**2 * np.linalg.inv(information[invertible])
        covariance[valid] = block
    return covariance
