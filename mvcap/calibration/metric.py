"""The metric check of a calibration: frames held out of it, and the board's square length recovered from them.

:func:`choose_holdout` sets aside a seeded ~15 % of the frames seen by two or more cameras (keeping the camera
graph connected); :func:`metric_check` triangulates their corners with the new calibration and fits the board to
them with a similarity transform, whose scale times the nominal square length is the recovered square length.

References
----------
S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
IEEE TPAMI 13(4), 1991 (the similarity fit, :func:`mvcap.geometry.rigid.fit_similarity`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mvcap.calibration.board import Board
from mvcap.calibration.intrinsics import _MIN_INTRINSIC_VIEWS
from mvcap.calibration.views import _MIN_VIEW_SPREAD, ViewDetection
from mvcap.geometry.camera import Rig
from mvcap.geometry.rigid import fit_similarity
from mvcap.geometry.triangulation import triangulate_rig

__all__ = [
    "MetricCheck",
    "choose_holdout",
    "metric_check",
    "triangulate_board",
]

# Hold-out for the metric check.
_HOLDOUT_FRACTION = 0.15
_MIN_FRAMES_FOR_HOLDOUT = 6


_MIN_SHARED_AFTER_HOLDOUT = 3
# Board co-visibility counts only views with this many corners (mvcap.calibration.graph.camera_graph's default).
_GRAPH_MIN_CORNERS = 6


def _frame_cameras(views: Mapping[str, Sequence[ViewDetection]]) -> dict[int, list[str]]:
    """Frame -> cameras whose view of it has enough corners to link cameras, ascending frames."""
    cameras: dict[int, list[str]] = {}
    for name, camera_views in views.items():
        for view in camera_views:
            if view.ids.size >= _GRAPH_MIN_CORNERS:
                cameras.setdefault(view.frame, []).append(name)
    return dict(sorted(cameras.items()))


def _components(names: Sequence[str], frame_cameras: Mapping[int, Sequence[str]]) -> int:
    parent = {name: name for name in names}

    def root(name: str) -> str:
        while parent[name] != name:
            parent[name] = parent[parent[name]]
            name = parent[name]
        return name

    for cameras in frame_cameras.values():
        for other in cameras[1:]:
            parent[root(other)] = root(cameras[0])
    return len({root(name) for name in names})


def choose_holdout(
    views: Mapping[str, Sequence[ViewDetection]], seed: int, keep: frozenset[int] = frozenset()
) -> list[int]:
    """Frames to set aside for the metric check: about 15 % of those seen by two or more cameras.

    Parameters
    ----------
    views : dict of str to list of ViewDetection
        Usable views per camera.
    seed : int
        Seeds the choice.
    keep : set of int
        Frames that must stay in the calibration (e.g. the origin frame).

    Returns
    -------
    frames : list of int
        Ascending. Empty with fewer than 6 multi-camera frames. A frame is only held out if every camera
        keeps at least three quarters of its views (and at least 4), at least 3 frames shared with other
        cameras (or all it had), and the cameras stay as connected as before.
    """
    frame_cameras = _frame_cameras(views)
    candidates = [frame for frame, cameras in frame_cameras.items() if len(cameras) >= 2 and frame not in keep]
    if len(candidates) < _MIN_FRAMES_FOR_HOLDOUT:
        return []
    target = max(1, int(_HOLDOUT_FRACTION * len(candidates)))
    names = list(views)
    counts = {name: len(camera_views) for name, camera_views in views.items()}
    minimum = {name: max(_MIN_INTRINSIC_VIEWS, math.ceil(0.75 * count)) for name, count in counts.items()}

    def shared(frames: Mapping[int, Sequence[str]]) -> dict[str, int]:
        result = dict.fromkeys(names, 0)
        for cameras in frames.values():
            if len(cameras) >= 2:
                for name in cameras:
                    result[name] += 1
        return result

    needed_shared = {name: min(_MIN_SHARED_AFTER_HOLDOUT, n) for name, n in shared(frame_cameras).items()}
    components = _components(names, frame_cameras)
    remaining = dict(frame_cameras)
    held: list[int] = []
    for index in np.random.default_rng([seed, 5]).permutation(len(candidates)):
        frame = candidates[int(index)]
        trial = {f: cameras for f, cameras in remaining.items() if f != frame}
        trial_counts = dict(counts)
        for name in remaining[frame]:
            trial_counts[name] -= 1
        trial_shared = shared(trial)
        if (
            all(trial_counts[name] >= minimum[name] for name in names)
            and all(trial_shared[name] >= needed_shared[name] for name in names)
            and _components(names, trial) == components
        ):
            remaining, counts = trial, trial_counts
            held.append(frame)
            if len(held) == target:
                break
    return sorted(held)


@dataclass(frozen=True)
class MetricCheck:
    """Board square length recovered by triangulating the corners of board views.

    Attributes
    ----------
    frames : tuple of int
        Frames used (corners seen by at least two cameras).
    held_out : bool
        True when these frames were left out of the calibration (otherwise the check is optimistic).
    nominal_mm : float
        ``square_length`` of the board definition, mm.
    recovered_mm : float
        Mean over frames of the scale of the similarity fit of the board to the triangulated corners, times
        the nominal square length, mm.
    recovered_std_mm : float
        Its standard deviation over frames, mm.
    adjacent_mean_mm, adjacent_std_mm : float
        Mean and standard deviation of the distances between triangulated neighbouring corners, mm.
    n_adjacent : int
        Number of neighbour pairs.
    shape_rms_mm : float
        RMS distance of the triangulated corners from the fitted board (flatness and shape), mm.
    n_corners : int
        Triangulated corners.
    """

    frames: tuple[int, ...]
    held_out: bool
    nominal_mm: float
    recovered_mm: float
    recovered_std_mm: float
    adjacent_mean_mm: float
    adjacent_std_mm: float
    n_adjacent: int
    shape_rms_mm: float
    n_corners: int

    @property
    def error_mm(self) -> float:
        return self.recovered_mm - self.nominal_mm

    @property
    def error_percent(self) -> float:
        return 100.0 * self.error_mm / self.nominal_mm


def _neighbour_pairs(board: Board) -> np.ndarray:
    """Pairs of corner ids one square apart along x or y, shape (K, 2)."""
    columns = board.grid_squares[0] - 1
    rows = board.grid_squares[1] - 1
    grid = np.arange(rows * columns).reshape(rows, columns)
    return np.concatenate(
        [np.stack([grid[:, :-1].ravel(), grid[:, 1:].ravel()], axis=1),
         np.stack([grid[:-1].ravel(), grid[1:].ravel()], axis=1)]
    )


def triangulate_board(board: Board, rig: Rig, frame_views: Mapping[str, ViewDetection]) -> np.ndarray:
    """World positions of the board corners seen by two or more cameras in one frame, (N, 3), NaN elsewhere."""
    pixels = np.full((board.corner_count, len(rig), 2), np.nan)
    for index, name in enumerate(rig.names):
        view = frame_views.get(name)
        if view is not None:
            pixels[view.ids, index] = view.pixels
    return triangulate_rig(rig, pixels)


def metric_check(
    board: Board, rig: Rig, frames: Mapping[int, Mapping[str, ViewDetection]], held_out: bool
) -> MetricCheck | None:
    """Recover the board's square length by triangulating its corners with a calibrated rig.

    Parameters
    ----------
    board : Board
    rig : Rig
        The calibration.
    frames : dict of int to dict of str to ViewDetection
        Frame -> camera -> view (consistently numbered across cameras).
    held_out : bool
        Whether the frames were left out of the calibration (recorded in the result).

    Returns
    -------
    MetricCheck or None
        None when no frame has at least 4 corners seen by two cameras, not on one line.

    Notes
    -----
    Per frame, the corners are triangulated (DLT on undistorted coordinates, :func:`triangulate_rig`) and the
    board's corner grid fitted with a similarity transform (Umeyama 1991); the scale of that fit times the
    nominal square length is the frame's recovered square length. Unlike the reprojection error, this checks
    the metric scale and the 3D consistency of the cameras, independently of the data they were fitted to.

    References
    ----------
    Umeyama 1991 (see the module references).
    """
    objects = board.object_points()
    pairs = _neighbour_pairs(board)
    lengths, adjacent, residuals, used = [], [], [], []
    for frame, frame_views in sorted(frames.items()):
        points = triangulate_board(board, rig, frame_views)
        finite = np.isfinite(points).all(axis=1)
        if finite.sum() < 4:
            continue
        board_xy = objects[finite, :2]
        singular = np.linalg.svd(board_xy - board_xy.mean(axis=0), compute_uv=False)
        if singular[1] < _MIN_VIEW_SPREAD * singular[0]:
            continue
        scale, _, _, residual = fit_similarity(objects[finite], points[finite])
        lengths.append(scale * board.square_length)
        residuals.append(residual)
        both = finite[pairs].all(axis=1)
        adjacent.append(np.linalg.norm(points[pairs[both, 0]] - points[pairs[both, 1]], axis=1))
        used.append(frame)
    if not used:
        return None
    distances = np.concatenate(adjacent)
    residual = np.concatenate(residuals)
    return MetricCheck(
        frames=tuple(used),
        held_out=held_out,
        nominal_mm=1000.0 * board.square_length,
        recovered_mm=1000.0 * float(np.mean(lengths)),
        recovered_std_mm=1000.0 * float(np.std(lengths)),
        adjacent_mean_mm=1000.0 * float(np.mean(distances)) if distances.size else math.nan,
        adjacent_std_mm=1000.0 * float(np.std(distances)) if distances.size else math.nan,
        n_adjacent=int(distances.size),
        shape_rms_mm=1000.0 * float(np.sqrt(np.mean(residual**2))),
        n_corners=int(residual.size),
    )
