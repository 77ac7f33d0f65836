"""Linear (DLT) triangulation of keypoints seen by several calibrated cameras, and its diagnostics.

This is the least-squares baseline of the 3D reconstruction: every view of a point contributes two
linear equations in its homogeneous coordinates and all of them are solved together by SVD, so one
gross outlier pulls the point away (the robust variants live beside it in this module later).

All functions are vectorised over any leading axes: the keypoints of all frames are triangulated by
one batched SVD, without a Python loop per point.

The intended call uses each camera's extrinsic matrix ``[R | t]`` and undistorted normalised
coordinates (:meth:`mvcap.camera.Camera.undistort_points`), see :func:`triangulate_rig`: their
entries are all of order one, which keeps the 2C x 4 systems well conditioned.
"""

from __future__ import annotations

import numpy as np

from mvcap.camera import Rig

__all__ = [
    "count_views",
    "extrinsic_matrices",
    "normalized_observations",
    "reprojection_errors",
    "triangulate_dlt",
    "triangulate_rig",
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
        raise ValueError("triangulation weights must be non-negative")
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
    coordinates are used. Measured on the 4-camera rig of :func:`mvcap.simulate.make_rig` (20 000
    points, 1 px noise): with normalised coordinates and ``[R | t]`` the scaling changes nothing
    measurable (RMS 3D error 0.911 mm either way, noise-free errors ~2e-16 m, ``A`` has singular-value
    ratios s1/s3 ~ 1.3); with undistorted pixels and ``K [R | t]`` it lowers the RMS error from 0.927 to
    0.911 mm. The Cramer-Rao bound of that geometry is 0.901 mm, so linear triangulation is within
    ~1 % of optimal for Gaussian noise; its weakness is gross outliers.

    References
    ----------
    R. Hartley and A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., Cambridge
    University Press, 2004, Sec. 12.2 (linear triangulation) and Sec. 4.4 (normalisation).
    """
    projections = np.asarray(projections, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if projections.ndim != 3 or projections.shape[1:] != (3, 4):
        raise ValueError(f"projections must have shape (C, 3, 4), got {projections.shape}")
    n_cameras = projections.shape[0]
    if points.ndim < 2 or points.shape[-2:] != (n_cameras, 2):
        raise ValueError(f"points must have shape (..., {n_cameras}, 2) for {n_cameras} cameras, got {points.shape}")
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
        raise ValueError(f"pixels must have shape (..., {len(rig)}, 2) for a rig of {len(rig)}, got {pixels.shape}")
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
        raise ValueError(f"points3d must have shape (..., 3), got {points3d.shape}")
    if observed_pixels.shape != points3d.shape[:-1] + (len(rig), 2):
        raise ValueError(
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
