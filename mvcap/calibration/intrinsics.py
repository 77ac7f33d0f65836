"""Intrinsic calibration of one camera from its board views (:func:`calibrate_intrinsics`).

Views are chosen greedily for coverage of the image; ``cv2.calibrateCamera``'s closed form (Zhang's homography
method) gives starting points that a joint least-squares solve over the intrinsics and every view's pose refines;
``k3`` is fixed at zero unless a 4-fold held-out check shows that it predicts unseen views better; views whose
per-view RMS is more than three times the median are dropped once (or kept without a few outlier corners).

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000 (planar-target
intrinsics, ``cv2.calibrateCamera``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from mvcap.calibration.board import Board
from mvcap.calibration.inputs import CalibrationInputError
from mvcap.calibration.views import ViewDetection, corners_fix_no_pose
from mvcap.geometry.camera import Camera

__all__ = [
    "IntrinsicFit",
    "calibrate_intrinsics",
    "known_intrinsics_rejections",
]

# The name of the module these lines were logged from before the split: the run's log stays the same.
log = logging.getLogger("mvcap.calibration.calibrate")

# Intrinsics: most views used per camera (chosen for coverage), the fewest accepted.
_MAX_INTRINSIC_VIEWS = 40
_MIN_INTRINSIC_VIEWS = 4
#: The rejection reason of a view whose corners fix no board pose.
_NO_POSE = "no board pose fits its corners"


# Views whose per-view RMS exceeds this multiple of the median are dropped once (blur, misdetections).
_REJECT_FACTOR = 3.0
# ... unless dropping at most this share of the view's corners (single misdetected corners) brings it back under.
_MAX_OUTLIER_CORNERS = 0.1
# k3 is freed only when the held-out check lowers the prediction RMS of unseen views by this fraction.
_K3_MIN_GAIN = 0.01
_K3_FOLDS = 4


_K3_MIN_VIEWS = 8
# Coverage grid over the image (columns; rows follow the aspect ratio).
_COVERAGE_COLUMNS = 8


@dataclass(frozen=True, eq=False)
class IntrinsicFit:
    """The intrinsic calibration of one camera.

    Attributes
    ----------
    camera : Camera
        ``K`` and ``dist`` (4 coefficients ``k1 k2 p1 p2`` when ``k3`` is fixed, else 5), ``R = I``, ``t = 0``,
        ``rms_px`` the calibration's RMS.
    rms_px : float
        Reprojection RMS over the used views, ``sqrt(mean(dx^2 + dy^2))``.
    used : tuple of int
        Frames used.
    rejected : dict of int to str
        Frame -> reason, for views dropped for a high per-view RMS.
    unused : tuple of int
        Frames left out by the coverage selection (only when there are more than 40 views).
    k3_free : bool
        Whether ``k3`` was estimated.
    holdout_rms_px : tuple of float
        Prediction RMS of unseen views (4-fold) with ``k3`` fixed and free; NaN when not checked.
    coverage : float
        Share of the cells of an 8-column grid over the image that hold a used corner.
    per_view_rms_px : dict of int to float
        Frame -> per-view RMS of the final fit.
    dropped_corners : dict of int to int
        Frame -> number of outlier corners removed from a view that was kept.
    """

    camera: Camera
    rms_px: float
    used: tuple[int, ...]
    rejected: Mapping[int, str]
    unused: tuple[int, ...]
    k3_free: bool
    holdout_rms_px: tuple[float, float]
    coverage: float
    per_view_rms_px: Mapping[int, float]
    dropped_corners: Mapping[int, int] = field(default_factory=dict)


def _coverage_grid(image_size: tuple[int, int]) -> tuple[int, int]:
    width, height = image_size
    return _COVERAGE_COLUMNS, max(2, round(_COVERAGE_COLUMNS * height / width))


def _cell_histogram(pixels: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Corners per cell of the coverage grid, flattened, shape (cells,)."""
    columns, rows = _coverage_grid(image_size)
    width, height = image_size
    column = np.clip((pixels[:, 0] + 0.5) * columns / width, 0, columns - 1).astype(np.int64)
    row = np.clip((pixels[:, 1] + 0.5) * rows / height, 0, rows - 1).astype(np.int64)
    return np.bincount(row * columns + column, minlength=rows * columns)


def _select_for_coverage(views: Sequence[ViewDetection], image_size: tuple[int, int], limit: int) -> list[int]:
    """Indices of up to ``limit`` views chosen greedily to spread the corners over the image.

    Each step takes the view with the largest gain of ``sum over cells sqrt(corners in cell)`` (the square root
    rewards new cells over crowding covered ones); ties go to the earlier view.
    """
    if len(views) <= limit:
        return list(range(len(views)))
    histograms = np.stack([_cell_histogram(view.pixels, image_size) for view in views]).astype(np.float64)
    counts = np.zeros(histograms.shape[1])
    available = np.ones(len(views), dtype=bool)
    chosen = []
    for _ in range(limit):
        gains = np.sqrt(counts + histograms).sum(axis=1) - np.sqrt(counts).sum()
        gains[~available] = -np.inf
        best = int(np.argmax(gains))
        chosen.append(best)
        available[best] = False
        counts += histograms[best]
    return sorted(chosen)


def _without_outlier_corners(board: Board, view: ViewDetection, K: np.ndarray, dist: np.ndarray, limit_px: float
                             ) -> ViewDetection | None:
    """The view without its outlier corners if that brings its RMS under ``limit_px``, else None (reject it).

    A single misdetected corner (a ChArUco corner interpolated from a wrong marker, a chessboard corner on a
    reflection) sinks a view's RMS. With the camera's intrinsics, the view's pose alone is refitted and its
    worst corner dropped, one at a time (at most :data:`_MAX_OUTLIER_CORNERS` of the corners), until the RMS
    is under the limit; a view whose error is spread over its corners (blur, a bad board) stays rejected.
    """
    objects = board.object_points()[view.ids].astype(np.float64)
    pixels = view.pixels.astype(np.float64)
    keep = np.ones(view.ids.size, dtype=bool)
    for _ in range(int(_MAX_OUTLIER_CORNERS * view.ids.size)):
        fit = _view_pose(objects[keep], pixels[keep], K, dist)
        if fit is None:
            return None
        try:
            projected, _ = cv2.projectPoints(objects, fit[0][:3], fit[0][3:], K, dist)
        except cv2.error:
            return None
        residuals = np.where(keep, np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1), -np.inf)
        keep[int(np.argmax(residuals))] = False
        refit = _view_pose(objects[keep], pixels[keep], K, dist)
        if refit is not None and refit[1] <= limit_px:
            return view.with_corners(view.ids[keep], view.pixels[keep])
    return None


def _view_pose(
    object_points: np.ndarray, pixels: np.ndarray, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """Best board pose of one view for given intrinsics: both IPPE solutions refined by LM, the lower error kept.

    Returns the pose vector (6,) (Rodrigues vector, translation) and its RMS (px), or None when no pose fits:
    the corners are degenerate (:func:`~mvcap.calibration.views.corners_fix_no_pose`) or OpenCV finds no
    pose (or fails).
    """
    if corners_fix_no_pose(pixels):
        return None
    best: tuple[np.ndarray, float] | None = None
    try:
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(object_points, pixels, K, dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        rvecs, tvecs = (), ()
    for rvec, tvec in zip(rvecs, tvecs, strict=True):
        try:
            rvec, tvec = cv2.solvePnPRefineLM(object_points, pixels, K, dist, rvec, tvec)
            projected, _ = cv2.projectPoints(object_points, rvec, tvec, K, dist)
        except cv2.error:
            continue
        rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pixels) ** 2, axis=1))))
        if tvec.ravel()[2] > 0 and math.isfinite(rms) and (best is None or rms < best[1]):
            best = (np.concatenate([rvec.ravel(), tvec.ravel()]), rms)
    return best


@dataclass(frozen=True)
class _IntrinsicProblem:
    """One camera's board views flattened for :func:`scipy.optimize.least_squares`.

    Parameters: ``fx fy cx cy k1 k2 p1 p2 [k3]`` then a pose (Rodrigues vector, translation) per view.
    """

    object_points: np.ndarray  # (P, 3)
    pixels: np.ndarray  # (P, 2)
    point_view: np.ndarray  # (P,)
    n_views: int
    k3_free: bool

    @property
    def n_intrinsics(self) -> int:
        return 9 if self.k3_free else 8

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """K (3, 3), dist (5,), poses (V, 6)."""
        fx, fy, cx, cy = x[:4]
        dist = np.zeros(5)
        dist[: self.n_intrinsics - 4] = x[4 : self.n_intrinsics]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return K, dist, x[self.n_intrinsics :].reshape(self.n_views, 6)

    def errors(self, x: np.ndarray) -> np.ndarray:
        """Projection minus detection of every corner, (P, 2) px."""
        from scipy.spatial.transform import Rotation

        K, dist, poses = self.split(x)
        rotations = Rotation.from_rotvec(poses[:, :3]).as_matrix()
        in_camera = np.einsum("pij,pj->pi", rotations[self.point_view], self.object_points) + poses[self.point_view, 3:]
        depth = np.maximum(in_camera[:, 2], 1e-9)
        # A trial pose can put corners behind or beside the camera; bounding x/z, y/z (100 is 89.4 deg off axis,
        # far outside any lens) keeps the distortion polynomial finite instead of overflowing.
        xy = np.clip(in_camera[:, :2] / depth[:, None], -100.0, 100.0)
        k1, k2, p1, p2, k3 = dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        projected = np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)
        return projected - self.pixels

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Dense Jacobian of ``errors(x).ravel()`` by central differences, (2 P, parameters).

        A view's residuals depend only on its own pose, so one pose coordinate of all views is stepped at
        once: 2 x (intrinsics + 6) evaluations however many views there are.
        """
        n = self.n_intrinsics
        jacobian = np.zeros((2 * len(self.pixels), x.size))
        rows = np.arange(2 * len(self.pixels))
        view_of_row = np.repeat(self.point_view, 2)
        for column in range(n + 6):
            step = 1e-6 * max(1.0, abs(float(x[column])))
            delta = np.zeros_like(x)
            if column < n:
                delta[column] = step
            else:
                delta[n + column - n :: 6] = step
            derivative = (self.errors(x + delta) - self.errors(x - delta)).ravel() / (2 * step)
            if column < n:
                jacobian[:, column] = derivative
            else:
                jacobian[rows, n + 6 * view_of_row + column - n] = derivative
        return jacobian


def _refine(
    board: Board, views: Sequence[ViewDetection], K: np.ndarray, dist: np.ndarray, k3_free: bool
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`_refine_views` on the views whose pose can be fitted under the starting intrinsics.

    A view without a pose (a near edge-on or nearly collinear one) is left out with a per-view RMS of
    infinity, so the caller rejects it, instead of failing the camera's whole calibration.
    """
    objects = board.object_points()
    fittable = [i for i, view in enumerate(views) if _view_pose(objects[view.ids], view.pixels, K, dist) is not None]
    if len(fittable) < _MIN_INTRINSIC_VIEWS:
        return None
    result = _refine_views(board, [views[i] for i in fittable], K, dist, k3_free)
    if result is None:
        return None
    rms, K_out, dist_out, kept_per_view = result
    per_view = np.full(len(views), np.inf)
    per_view[fittable] = kept_per_view
    return rms, K_out, dist_out, per_view


def _refine_views(
    board: Board, views: Sequence[ViewDetection], K: np.ndarray, dist: np.ndarray, k3_free: bool
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """Least-squares intrinsics from a starting K and dist: RMS, K, dist (5,), per-view RMS (V,); None if stuck.

    Every view's pose starts from :func:`_view_pose` under the starting intrinsics; then all are solved
    jointly (trust-region reflective with the sparse Jacobian). Views whose other IPPE pose fits better
    under the solution are switched and the solve repeated once, so no view stays in the mirror-image
    local minimum that planar poses have.
    """
    from scipy.optimize import least_squares

    objects = board.object_points()
    object_points = [np.ascontiguousarray(objects[view.ids]) for view in views]
    problem = _IntrinsicProblem(
        object_points=np.concatenate(object_points),
        pixels=np.concatenate([view.pixels for view in views]),
        point_view=np.repeat(np.arange(len(views)), [view.ids.size for view in views]),
        n_views=len(views),
        k3_free=k3_free,
    )
    intrinsics = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(dist, float).ravel()[:5]])
    intrinsics = np.concatenate([intrinsics, np.zeros(max(0, 9 - intrinsics.size))])[: problem.n_intrinsics]
    poses: list[np.ndarray] | None = None
    for _ in range(2):
        K_now, dist_now, _ = problem.split(np.concatenate([intrinsics, np.zeros(6 * len(views))]))
        fitted = [_view_pose(points, view.pixels, K_now, dist_now) for points, view in zip(object_points, views,
                                                                                             strict=True)]
        if any(pose is None for pose in fitted):
            return None
        candidates = [pose[0] for pose in fitted]  # type: ignore[index]
        if poses is not None:
            current = problem.errors(np.concatenate([intrinsics, np.concatenate(poses)]))
            per_view = np.sqrt(np.bincount(problem.point_view, np.sum(current**2, axis=1)) /
                               np.bincount(problem.point_view))
            switched = [v for v in range(len(views)) if fitted[v][1] < per_view[v] - 1e-9]  # type: ignore[index]
            if not switched:
                break
            poses = [candidates[v] if v in switched else poses[v] for v in range(len(views))]
        else:
            poses = candidates
        result = least_squares(
            lambda x: problem.errors(x).ravel(),
            np.concatenate([intrinsics, np.concatenate(poses)]),
            jac=problem.jacobian,
            method="lm",
            x_scale="jac",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            max_nfev=500,
        )
        intrinsics = result.x[: problem.n_intrinsics]
        poses = list(result.x[problem.n_intrinsics :].reshape(-1, 6))
    x = np.concatenate([intrinsics, np.concatenate(poses)])
    errors = np.sum(problem.errors(x) ** 2, axis=1)
    K_out, dist_out, _ = problem.split(x)
    if not (np.isfinite(errors).all() and K_out[0, 0] > 0 and K_out[1, 1] > 0):
        return None
    per_view = np.sqrt(np.bincount(problem.point_view, errors) / np.bincount(problem.point_view))
    return float(np.sqrt(np.mean(errors))), K_out, dist_out, per_view


def _calibrate(
    board: Board,
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    k3_free: bool,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Intrinsics of one camera: RMS, K (3, 3), dist (5,), per-view RMS (V,).

    Without ``start``, two starting points are refined and the better result kept: OpenCV's closed-form
    start on all views (Zhang's homography method inside ``cv2.calibrateCamera``) and the same on the views
    that show at least 60 % of the corners (partial views with few corners make the closed form unstable).
    ``cv2.calibrateCamera`` itself is only the start: its default (Schur) engine in OpenCV 5 diverges on
    some sets with partial ChArUco views (8 % focal-length error on the sample's cam3) and its Bouguet
    engine is ten times slower, so the joint least-squares solve is :func:`_refine`.
    """
    if start is not None:
        starts = [start]
    else:
        objects = board.object_points()
        flags = 0 if k3_free else cv2.CALIB_FIX_K3
        subsets = [list(views)]
        large = [view for view in views if view.ids.size >= 0.6 * board.corner_count]
        if _MIN_INTRINSIC_VIEWS <= len(large) < len(views):
            subsets.append(large)
        starts = []
        for subset in subsets:
            try:
                _, K, dist, _, _ = cv2.calibrateCamera(
                    [objects[view.ids].astype(np.float64) for view in subset],
                    [view.pixels.astype(np.float64) for view in subset],
                    image_size, None, None, flags=flags,
                )
            except cv2.error:
                continue
            starts.append((K, dist.ravel()[:5] if k3_free else np.concatenate([dist.ravel()[:4], [0.0]])))
    results = [result for K, dist in starts if (result := _refine(board, views, K, dist, k3_free)) is not None]
    if not results and start is None:
        # A plain pinhole guess as the last resort: the focal length of a 60 deg horizontal field of view.
        width, height = image_size
        focal = width / (2 * math.tan(math.radians(30)))
        K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
        results = [result for result in [_refine(board, views, K, np.zeros(5), k3_free)] if result is not None]
    best = min(results, key=lambda result: result[0], default=None)
    if best is None:
        raise CalibrationInputError("no intrinsic calibration fits the board views (check the board definition)")
    return best


def _pnp_residuals(board: Board, view: ViewDetection, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Reprojection residual lengths of one view after fitting its pose alone (PnP), shape (M,) px."""
    objects = board.object_points()[view.ids].astype(np.float64)
    pixels = view.pixels.astype(np.float64)
    unfitted = np.full(len(objects), np.inf)
    if corners_fix_no_pose(pixels):
        return unfitted
    # OpenCV raises (rather than returning ok=False) on some degenerate views, depending on the CPU's kernels.
    try:
        ok, rvec, tvec = cv2.solvePnP(objects, pixels, K, dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        ok = False
    if not ok:
        try:
            ok, rvec, tvec = cv2.solvePnP(objects, pixels, K, dist)
        except cv2.error:
            ok = False
    if not ok:
        return unfitted
    try:
        rvec, tvec = cv2.solvePnPRefineLM(objects, pixels, K, dist, rvec, tvec)
        projected, _ = cv2.projectPoints(objects, rvec, tvec, K, dist)
    except cv2.error:
        return unfitted
    return np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1)


def _holdout_rms(
    board: Board,
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    k3_free: bool,
    start: tuple[np.ndarray, np.ndarray],
    seed: int,
) -> float:
    """RMS with which intrinsics fitted on 3/4 of the views predict the other quarter (4-fold).

    Each fold's fit starts from ``start`` (K, dist: the fit of the same model on all views), which makes it
    converge in a few steps.
    """
    K_all, dist_all = start
    folds = np.random.default_rng([seed, 3]).permutation(len(views)) % _K3_FOLDS
    squared, count = 0.0, 0
    for fold in range(_K3_FOLDS):
        train = [view for view, f in zip(views, folds, strict=True) if f != fold]
        test = [view for view, f in zip(views, folds, strict=True) if f == fold]
        _, K, dist, _ = _calibrate(board, train, image_size, k3_free, start=(K_all, dist_all))
        for view in test:
            residuals = _pnp_residuals(board, view, K, dist)
            if not np.isfinite(residuals).all():
                continue  # a view without a pose: rejected by the fit, it predicts nothing here either
            squared += float(np.sum(residuals**2))
            count += residuals.size
    return math.sqrt(squared / count) if count else math.nan


def calibrate_intrinsics(
    board: Board, views: Sequence[ViewDetection], image_size: tuple[int, int], name: str, seed: int = 0
) -> IntrinsicFit:
    """Intrinsic calibration of one camera from its board views (``cv2.calibrateCamera``).

    Parameters
    ----------
    board : Board
    views : sequence of ViewDetection
        Usable views (found, passed :func:`view_problem`), in frame order.
    image_size : tuple of int
        ``(width, height)``.
    name : str
        Camera name.
    seed : int
        Seeds the folds of the ``k3`` check.

    Returns
    -------
    IntrinsicFit

    Raises
    ------
    CalibrationInputError
        Fewer than 4 usable views.

    Notes
    -----
    1. Up to 40 views are chosen greedily for coverage of the image (:func:`_select_for_coverage`).
    2. ``k3`` (the sixth-order radial term) is fixed at zero unless freeing it lowers the 4-fold held-out
       prediction RMS (each held-out view's pose fitted alone by PnP with the fold's intrinsics) by at
       least 1 %: a free ``k3`` fits the training views a little better almost always, but only a lens
       that needs it (wide angle, strong distortion) predicts new views better, and an unneeded ``k3``
       extrapolates badly outside the covered part of the image. Checked with at least 8 views.
    3. Views whose per-view RMS is over three times the median are dropped (blurred images, misdetected
       corners), once, and the camera is calibrated again. The skew is zero, the aspect ratio free.

    References
    ----------
    Zhang 2000 (see the module references); OpenCV ``calibrateCamera``.
    """
    # A view whose corners fix no pose (all at one pixel, on one line) is out before any fit: it cannot help, and
    # cv2.calibrateCamera iterates for tens of seconds on it before its error rejects it.
    posable = [view for view in views if not corners_fix_no_pose(view.pixels)]
    no_pose = {view.frame: _NO_POSE for view in views if corners_fix_no_pose(view.pixels)}
    views = posable
    if len(views) < _MIN_INTRINSIC_VIEWS:
        raise CalibrationInputError(
            f"camera {name}: only {len(views)} usable board views, intrinsics need at least {_MIN_INTRINSIC_VIEWS} "
            f"(record more, with the board tilted 30-50 deg in different directions)"
        )
    selected_indices = _select_for_coverage(views, image_size, _MAX_INTRINSIC_VIEWS)
    selected = [views[index] for index in selected_indices]
    unused = tuple(view.frame for index, view in enumerate(views) if index not in set(selected_indices))
    k3_free, holdout, (rms, K, dist, per_view) = _choose_k3(board, selected, image_size, seed)
    median = float(np.median(per_view))
    too_high = per_view > _REJECT_FACTOR * median
    rejected: dict[int, str] = dict(no_pose)
    dropped: dict[int, int] = {}
    if too_high.any() and len(selected) - int(too_high.sum()) >= _MIN_INTRINSIC_VIEWS:
        selected, cleaned, dropped = _clean_high_views(board, selected, per_view, too_high, median, K, dist, name)
        rejected |= cleaned
        rms, K, dist, per_view = _calibrate(board, selected, image_size, k3_free, start=(K, dist))
    coverage = np.sum([_cell_histogram(view.pixels, image_size) for view in selected], axis=0)
    camera = Camera(name, image_size, K, dist if k3_free else dist[:4], rms_px=rms)
    return IntrinsicFit(
        camera=camera,
        rms_px=rms,
        used=tuple(view.frame for view in selected),
        rejected=rejected,
        unused=unused,
        k3_free=k3_free,
        holdout_rms_px=holdout,
        coverage=float(np.mean(coverage > 0)),
        per_view_rms_px={view.frame: float(e) for view, e in zip(selected, per_view, strict=True)},
        dropped_corners=dropped,
    )


def _choose_k3(
    board: Board, views: Sequence[ViewDetection], image_size: tuple[int, int], seed: int
) -> tuple[bool, tuple[float, float], tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """Fit with ``k3`` fixed and (with 8 views or more) free; free it only if it predicts held-out views 1 % better.

    Returns whether ``k3`` is free, the 4-fold held-out RMS with it fixed and free (NaN when not checked) and the
    chosen fit (:func:`_calibrate`'s RMS, K, dist, per-view RMS).
    """
    fits = {False: _calibrate(board, views, image_size, False)}
    holdout = (math.nan, math.nan)
    if len(views) >= _K3_MIN_VIEWS:
        fits[True] = _calibrate(board, views, image_size, True)
        holdout = tuple(  # type: ignore[assignment]
            _holdout_rms(board, views, image_size, free, (fits[free][1], fits[free][2]), seed)
            for free in (False, True)
        )
    k3_free = bool(holdout[1] < (1.0 - _K3_MIN_GAIN) * holdout[0])
    return k3_free, holdout, fits[k3_free]


def _clean_high_views(
    board: Board,
    views: Sequence[ViewDetection],
    per_view: np.ndarray,
    too_high: np.ndarray,
    median: float,
    K: np.ndarray,
    dist: np.ndarray,
    name: str,
) -> tuple[list[ViewDetection], dict[int, str], dict[int, int]]:
    """The views without those over three times the median RMS, unless dropping a few outlier corners saves them.

    Returns the views kept (some without outlier corners), the rejected frames with the reason, and the number of
    corners dropped per kept frame.
    """
    kept = []
    rejected: dict[int, str] = {}
    dropped: dict[int, int] = {}
    for view, error, high in zip(views, per_view, too_high, strict=True):
        cleaned = _without_outlier_corners(board, view, K, dist, _REJECT_FACTOR * median) if high else view
        if cleaned is None:
            rejected[view.frame] = (
                _NO_POSE if not math.isfinite(error)
                else f"per-view RMS {error:.3g} px > {_REJECT_FACTOR:g} x median {median:.3g} px"
            )
            continue
        if cleaned is not view:
            dropped[view.frame] = view.ids.size - cleaned.ids.size
            log.info("camera %s frame %d: %d outlier corners dropped (per-view RMS %.3g px)", name, view.frame,
                     dropped[view.frame], error)
        kept.append(cleaned)
    return kept, rejected, dropped


def known_intrinsics_rejections(
    board: Board, views: Sequence[ViewDetection], camera: Camera
) -> tuple[dict[int, str], dict[int, float]]:
    """With given intrinsics: per-view PnP RMS, and the views over three times the median (as for a fit)."""
    per_view = {
        view.frame: float(np.sqrt(np.mean(_pnp_residuals(board, view, camera.K, camera.dist) ** 2))) for view in views
    }
    median = float(np.median(list(per_view.values()))) if per_view else math.nan
    rejected = {
        frame: "no board pose fits its corners (given intrinsics)" if not math.isfinite(error)
        else f"per-view RMS {error:.3g} px > {_REJECT_FACTOR:g} x median {median:.3g} px (given intrinsics)"
        for frame, error in per_view.items()
        if error > _REJECT_FACTOR * median
    }
    return rejected, per_view
