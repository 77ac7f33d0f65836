"""The initial extrinsics of a rig from planar-board views: a board pose per view, the camera graph, the tree.

Steps 1 and 2 of :func:`mvcap.calibration.bundle.calibrate_extrinsics`:

1. **Board pose in each view** (:func:`_fit_views`). IPPE (the closed form for planar targets) on the corners
   undistorted with :meth:`mvcap.geometry.camera.Camera.undistort_points`, refined by Levenberg-Marquardt; corners
   far off the fit are trimmed and the fit repeated. Views with too few corners, corners on one line, or a large
   residual are rejected and counted.
2. **Camera graph** (:func:`camera_graph`, :class:`CameraGraph`). Two cameras are linked by the frames in which
   both see the board. A maximum spanning tree (Prim's algorithm from the best-connected camera) keeps the links
   with most shared views. Along each tree edge the relative pose is a robust average over the shared frames of
   ``T_child<-board @ inv(T_parent<-board)``: the medoid rotation picks the inliers (angle to it), whose chordal L2
   mean is the rotation; the translation is their median. Composing along the tree places every camera. Each view
   of a frame proposes a board pose; the proposal that best explains all the frame's views starts the adjustment
   (a view with a wrong pose cannot seed its frame). Chessboard corners are ordered only up to a half turn of the
   board: every view's order is resolved against the others (the relative pose most frames agree with).

The observations (:class:`BoardObservation`) and the errors of the extrinsic calibration are defined here too.

References
----------
T. Collins, A. Bartoli, "Infinitesimal plane-based pose estimation", IJCV 109(3), 2014 (IPPE).
R. Hartley, J. Trumpf, Y. Dai, H. Li, "Rotation averaging", IJCV 103(3), 2013 (chordal L2 mean).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from mvcap.calibration.board import Board
from mvcap.errors import MvcapError
from mvcap.geometry.camera import Camera
from mvcap.geometry.rigid import nearest_rotation

__all__ = [
    "BoardObservation",
    "BundleError",
    "CalibrationGraphError",
    "CameraGraph",
    "InitialExtrinsics",
    "camera_graph",
    "initial_extrinsics",
]

# The name of the module these lines were logged from before the split: the run's log stays the same.
log = logging.getLogger("mvcap.calibration.bundle")

# Board-pose fits: corners further off than max(_TRIM_FACTOR x median, _TRIM_MIN_PX) are trimmed ...
_TRIM_FACTOR = 5.0
_TRIM_MIN_PX = 2.0
# ... and a view whose remaining corners still have an RMS above this is rejected (wrong detection or
# intrinsics that do not fit the lens).
_MAX_VIEW_RMS_PX = 5.0
# Corners closer to one line than this fraction of a square (RMS distance) give no usable pose.
_MIN_SPREAD_SQUARES = 0.25
# ... and corner pixels closer to one line (or one point) than this (RMS distance, px): OpenCV raises or returns a
# pose that fits the degenerate pixels (a board far away).
_MIN_IMAGE_SPREAD_PX = 1.0
# Relative-pose averaging: samples further than max(_ANGLE_FACTOR x median, _MIN_ANGLE_DEG) from the
# medoid rotation are outliers.
_ANGLE_FACTOR = 4.0
_MIN_ANGLE_DEG = 1.0
# Chessboard half-turn resolution: a frame agrees with a candidate relative rotation within this.
_AGREE_ANGLE_DEG = 10.0
# Board-pose proposals: a corner's reprojection error counts at most this much.
_PROPOSAL_CAP_PX = 20.0


# --------------------------------------------------------------------------------------------------
# Inputs and the graph


class BundleError(MvcapError, ValueError):
    """Invalid input to the extrinsic calibration (observation, option); the message is one line."""


class CalibrationGraphError(BundleError):
    """The board views do not link the cameras (a camera shares no view, the graph is disconnected, too few views)."""


@dataclass(frozen=True, eq=False)
class BoardObservation:
    """The board corners one camera detected in one frame.

    Parameters
    ----------
    camera : str
        Camera name.
    frame : int
        Frame index: the same number across cameras means the same instant (the same board pose).
    ids : array of int, shape (M,)
        Corner ids, rows of :meth:`mvcap.calibration.board.Board.object_points`, unique.
    pixels : array, shape (M, 2)
        Detected corners in pixels of the distorted (recorded) image.

    Raises
    ------
    BundleError
        Shapes do not match, ids repeat or are negative, or pixels are not finite.
    """

    camera: str
    frame: int
    ids: np.ndarray
    pixels: np.ndarray

    def __post_init__(self) -> None:
        what = f"board observation (camera {self.camera!r}, frame {self.frame!r})"
        if isinstance(self.frame, bool) or not isinstance(self.frame, int | np.integer):
            raise BundleError(f"{what}: frame must be an integer")
        ids = np.asarray(self.ids)
        pixels = np.asarray(self.pixels, dtype=np.float64)
        if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise BundleError(f"{what}: ids must be a 1-D array of integers, got shape {ids.shape} {ids.dtype}")
        if pixels.shape != (ids.size, 2):
            raise BundleError(f"{what}: pixels must have shape ({ids.size}, 2) to match ids, got {pixels.shape}")
        if ids.size and (ids.min() < 0 or np.unique(ids).size != ids.size):
            raise BundleError(f"{what}: corner ids must be unique and non-negative")
        if not np.all(np.isfinite(pixels)):
            raise BundleError(f"{what}: pixels contain NaN or infinity")
        ids = np.array(ids, dtype=np.int64)
        pixels = np.array(pixels, dtype=np.float64, order="C")
        ids.setflags(write=False)
        pixels.setflags(write=False)
        object.__setattr__(self, "frame", int(self.frame))
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "pixels", pixels)


@dataclass
class CameraGraph:
    """Which cameras share board views, and the spanning tree used to place them.

    Attributes
    ----------
    cameras : list of str
        All cameras, in the caller's order.
    shared_frames : dict
        ``(a, b) -> n``: number of frames in which both cameras see the board (with at least
        ``min_corners`` corners each). Only pairs with ``n >= 1``; ``a`` comes before ``b`` in ``cameras``.
    tree : list of tuple of str
        Spanning-tree edges ``(parent, child)`` in the order they were added (Prim's algorithm from
        the best-connected camera, always taking the edge with most shared views; on a disconnected
        graph, one tree per component).
    components : list of list of str
        Connected components, each in ``cameras`` order, ordered by their first camera.
    views : dict
        ``camera -> n``: frames in which the camera sees the board (with at least ``min_corners`` corners).
    """

    cameras: list[str]
    shared_frames: dict[tuple[str, str], int]
    tree: list[tuple[str, str]]
    components: list[list[str]]
    views: dict[str, int] = field(default_factory=dict)

    def shared(self, a: str, b: str) -> int:
        """Number of frames both ``a`` and ``b`` see, in either argument order."""
        return self.shared_frames.get((a, b), self.shared_frames.get((b, a), 0))

    @property
    def connected(self) -> bool:
        return len(self.components) == 1

    def describe(self) -> str:
        """Human-readable summary: one line per tree edge, e.g. ``cam1 <- cam0 (12 shared views)``."""
        lines = []
        if self.tree:
            root = self.tree[0][0]
            lines.append(f"{root}: tree root ({self.views.get(root, 0)} board views)")
        for parent, child in self.tree:
            lines.append(f"{child} <- {parent} ({self.shared(parent, child)} shared views)")
        if len(self.components) > 1:
            groups = " | ".join(", ".join(component) for component in self.components)
            lines.append(f"not connected: {len(self.components)} groups share no board view: {groups}")
        return "\n".join(lines)

    def check(self) -> None:
        """Raise :class:`CalibrationGraphError` unless the board views link all cameras.

        The message names the camera(s) or groups and says which views to record.
        """
        if self.connected:
            return
        isolated = [component[0] for component in self.components if len(component) == 1]
        if isolated:
            unseen = [name for name in isolated if self.views.get(name, 0) == 0]
            if len(isolated) == 1:
                name = isolated[0]
                seen = (
                    "sees the board in no frame"
                    if name in unseen
                    else f"sees the board in {self.views[name]} frames but shares none with another camera"
                )
                raise CalibrationGraphError(
                    f"camera {name} shares no board view with any other camera ({name} {seen}): record frames "
                    f"where {name} and a neighbour both see the board"
                )
            names = ", ".join(isolated)
            raise CalibrationGraphError(
                f"cameras {names} share no board view with any other camera: record frames where each of them "
                "and a neighbour both see the board"
            )
        groups = " | ".join("[" + ", ".join(component) + "]" for component in self.components)
        raise CalibrationGraphError(
            f"the cameras form {len(self.components)} groups that share no board view: {groups}; record frames "
            "where a camera of one group and a camera of another both see the board"
        )


# --------------------------------------------------------------------------------------------------
# Small geometry helpers


def _transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Homogeneous transforms from rotations (..., 3, 3) and translations (..., 3): shape (..., 4, 4)."""
    out = np.zeros((*rotation.shape[:-2], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def _invert(transform: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms, shape (..., 4, 4)."""
    rotation_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    return _transform(rotation_t, -np.einsum("...ij,...j->...i", rotation_t, transform[..., :3, 3]))


def _rotation_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles between rotations ``a`` (..., 3, 3) and ``b`` (..., 3, 3), degrees, shape (...)."""
    cosine = (np.einsum("...ij,...ij->...", a, b) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def _half_turn(board: Board) -> np.ndarray:
    """Board->board transform of a half turn about the corner grid's centre, shape (4, 4).

    Corner ``N - 1 - i`` of :meth:`Board.object_points` is this transform applied to corner ``i``
    (row-major order reversed), which is the ambiguity of chessboard detections.
    """
    points = board.object_points()
    center = (points[0] + points[-1]) / 2
    rotation = np.diag([-1.0, -1.0, 1.0])
    return _transform(rotation, center - rotation @ center)


# --------------------------------------------------------------------------------------------------
# Step 1: board pose in each view


@dataclass(frozen=True)
class _ViewPose:
    """Board->camera pose of one accepted view and its fit."""

    board_to_camera: np.ndarray  # (4, 4)
    inliers: int
    rms_px: float


def _fit_view(
    camera: Camera, object_points: np.ndarray, pixels: np.ndarray, square_length: float, min_corners: int
) -> _ViewPose | str:
    """Board pose from one view by IPPE + LM with trimming; a rejection reason when it is unusable.

    ``object_points`` (M, 3) board-frame corners, ``pixels`` (M, 2) their detections.
    """
    if len(pixels) < min_corners:
        return f"{len(pixels)} corners (fewer than {min_corners})"
    planar = object_points[:, :2] - object_points[:, :2].mean(axis=0)
    spread = np.linalg.svd(planar, compute_uv=False)[-1] / math.sqrt(len(planar))
    if spread < _MIN_SPREAD_SQUARES * square_length:
        return "corners (nearly) on one line"
    if not np.isfinite(pixels).all():
        return "corners with non-finite pixel positions"
    image_spread = np.linalg.svd(pixels - pixels.mean(axis=0), compute_uv=False)[-1] / math.sqrt(len(pixels))
    if image_spread < _MIN_IMAGE_SPREAD_PX:
        return "corners (nearly) on one line or at one pixel in the image"
    normalized = camera.undistort_points(pixels)
    if not np.all(np.isfinite(normalized)):
        return "corners outside the lens model's range"
    keep = np.ones(len(pixels), dtype=bool)
    identity = np.eye(3)
    rms = math.inf
    for _ in range(3):
        if keep.sum() < max(min_corners, 4):
            return f"only {keep.sum()} corners fit one board pose"
        obj = np.ascontiguousarray(object_points[keep])
        img = np.ascontiguousarray(normalized[keep])
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, img, identity, None, flags=cv2.SOLVEPNP_IPPE)
            if ok:
                rvec, tvec = cv2.solvePnPRefineLM(obj, img, identity, None, rvec, tvec)
        except cv2.error:  # degenerate corners (one pixel, one line) make OpenCV raise on some CPUs
            ok = False
        if not ok or not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            return "no board pose fits the corners"
        rotation = cv2.Rodrigues(rvec)[0]
        in_camera = object_points @ rotation.T + tvec.ravel()
        if np.any(in_camera[:, 2] <= 0):
            return "board pose puts corners behind the camera"
        predicted = camera.normalized_to_pixels(in_camera[:, :2] / in_camera[:, 2:])
        errors = np.linalg.norm(predicted - pixels, axis=1)
        threshold = max(_TRIM_FACTOR * float(np.median(errors[keep])), _TRIM_MIN_PX)
        new_keep = errors <= threshold
        rms = float(np.sqrt(np.mean(errors[new_keep] ** 2))) if new_keep.any() else math.inf
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if keep.sum() < min_corners:
        return f"only {keep.sum()} corners fit one board pose"
    if rms > _MAX_VIEW_RMS_PX:
        return f"board pose fit RMS {rms:.2f} px (over {_MAX_VIEW_RMS_PX:g} px)"
    return _ViewPose(_transform(rotation, tvec.ravel()), int(keep.sum()), rms)


def _fit_views(
    board: Board, observations: Sequence[BoardObservation], cameras: Mapping[str, Camera], min_corners: int
) -> tuple[
    dict[tuple[str, int], np.ndarray],
    dict[tuple[str, int], tuple[int, float]],
    dict[tuple[str, int], BoardObservation],
    dict[tuple[str, int], str],
]:
    """Board pose of every view: poses ``T_camera<-board`` (4, 4), quality (corners, depth), accepted, rejected."""
    object_points = board.object_points()
    view_poses: dict[tuple[str, int], np.ndarray] = {}
    view_quality: dict[tuple[str, int], tuple[int, float]] = {}
    accepted: dict[tuple[str, int], BoardObservation] = {}
    rejected: dict[tuple[str, int], str] = {}
    for obs in observations:
        fit = _fit_view(cameras[obs.camera], object_points[obs.ids], obs.pixels, board.square_length, min_corners)
        key = (obs.camera, obs.frame)
        if isinstance(fit, str):
            rejected[key] = fit
            continue
        view_poses[key] = fit.board_to_camera
        view_quality[key] = (fit.inliers, float(fit.board_to_camera[2, 3]))
        accepted[key] = obs
    return view_poses, view_quality, accepted, rejected


# --------------------------------------------------------------------------------------------------
# Step 2: camera graph and initial poses


def _usable_counts(observations: Sequence[BoardObservation], min_corners: int) -> dict[tuple[str, int], int]:
    return {(obs.camera, obs.frame): obs.ids.size for obs in observations if obs.ids.size >= min_corners}


def _graph_from_views(views: Mapping[str, set[int]], cameras: Sequence[str]) -> CameraGraph:
    names = list(cameras)
    weights = np.zeros((len(names), len(names)), dtype=np.int64)
    shared: dict[tuple[str, str], int] = {}
    for i, a in enumerate(names):
        for j in range(i + 1, len(names)):
            b = names[j]
            count = len(views.get(a, set()) & views.get(b, set()))
            weights[i, j] = weights[j, i] = count
            if count:
                shared[(a, b)] = count
    components: list[list[str]] = []
    tree: list[tuple[str, str]] = []
    unplaced = set(range(len(names)))
    degree = weights.sum(axis=1)
    while unplaced:
        # Root: the best-connected camera left (most shared views in total; earliest on ties).
        root = min(unplaced, key=lambda k: (-degree[k], k))
        placed = [root]
        unplaced.discard(root)
        while True:
            best: tuple[int, int, int] | None = None
            for parent in placed:
                for child in sorted(unplaced):
                    weight = int(weights[parent, child])
                    if weight and (best is None or weight > best[0]):
                        best = (weight, parent, child)
            if best is None:
                break
            tree.append((names[best[1]], names[best[2]]))
            placed.append(best[2])
            unplaced.discard(best[2])
        components.append(sorted(placed))
    components.sort(key=lambda component: component[0])
    return CameraGraph(
        cameras=names,
        shared_frames=shared,
        tree=tree,
        components=[[names[k] for k in component] for component in components],
        views={name: len(views.get(name, set())) for name in names},
    )


def camera_graph(observations: Sequence[BoardObservation], cameras: Sequence[str], min_corners: int = 6) -> CameraGraph:
    """The graph of cameras linked by shared board views, and its maximum spanning tree.

    Parameters
    ----------
    observations : sequence of BoardObservation
        Board detections; views with fewer than ``min_corners`` corners do not count.
    cameras : sequence of str
        All camera names (a camera without any view is an isolated node).
    min_corners : int
        Corners a view needs to count.

    Returns
    -------
    CameraGraph
        Edge weights are the numbers of frames both cameras see. Call :meth:`CameraGraph.check` to
        raise a :class:`CalibrationGraphError` when the cameras are not all linked.
    """
    names = list(cameras)
    if len(set(names)) != len(names):
        raise BundleError(f"camera names must be unique, got {names}")
    known = set(names)
    views: dict[str, set[int]] = {name: set() for name in names}
    for camera, frame in _usable_counts(observations, min_corners):
        if camera not in known:
            raise BundleError(f"board observation of camera {camera!r}, which is not one of {', '.join(names)}")
        views[camera].add(frame)
    return _graph_from_views(views, names)


def _average_relative_pose(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean of relative poses (n, 4, 4): (4, 4) pose and the inlier mask (n,).

    The medoid rotation (least total angle to the others) selects the inliers; their chordal L2
    mean is the rotation and the component-wise median of their translations is the translation.
    """
    rotations = samples[:, :3, :3]
    angles = _rotation_angles_deg(rotations[:, None], rotations[None, :])
    medoid = int(np.argmin(angles.sum(axis=1)))
    to_medoid = angles[medoid]
    inliers = to_medoid <= max(_ANGLE_FACTOR * float(np.median(to_medoid)), _MIN_ANGLE_DEG)
    rotation = nearest_rotation(rotations[inliers].sum(axis=0))
    translation = np.median(samples[inliers, :3, 3], axis=0)
    return _transform(rotation, translation), inliers


def _choose_half_turns(parent_poses: np.ndarray, child_poses: np.ndarray, half_turn: np.ndarray) -> np.ndarray:
    """For each shared frame, whether the child's view must be turned by half a board turn (n,) bool.

    Candidates ``T_child @ H^k @ inv(T_parent)`` for k = 0, 1; the candidate rotation that most
    frames agree with (within ``_AGREE_ANGLE_DEG`` with their better choice) wins, the earliest on ties.
    """
    inverse_parent = _invert(parent_poses)
    candidates = np.stack([child_poses @ inverse_parent, child_poses @ half_turn @ inverse_parent], axis=1)
    flat = candidates.reshape(-1, 4, 4)[:, :3, :3]
    angles = _rotation_angles_deg(flat[:, None, None], candidates[None, :, :, :3, :3])  # (2n, n, 2)
    support = (angles.min(axis=2) <= _AGREE_ANGLE_DEG).sum(axis=1)
    best = int(np.argmax(support))
    return np.argmin(angles[best], axis=1).astype(bool)


def _view_frames(view_poses: Mapping[tuple[str, int], np.ndarray]) -> dict[str, set[int]]:
    frames: dict[str, set[int]] = {}
    for camera, frame in view_poses:
        frames.setdefault(camera, set()).add(frame)
    return frames


def _initial_camera_poses(
    graph: CameraGraph, view_poses: Mapping[tuple[str, int], np.ndarray], half_turn: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Camera poses ``T_camera<-root`` (4, 4) composed along the spanning tree (one connected graph).

    With ``half_turn`` (chessboards), each shared frame's child view is first turned or not to agree
    with the relative pose most frames support (:func:`_choose_half_turns`).
    """
    frames = _view_frames(view_poses)
    root = graph.tree[0][0] if graph.tree else graph.cameras[0]
    poses = {root: np.eye(4)}
    for parent, child in graph.tree:
        shared = sorted(frames[parent] & frames[child])
        parent_views = np.stack([view_poses[(parent, f)] for f in shared])
        child_views = np.stack([view_poses[(child, f)] for f in shared])
        if half_turn is not None:
            turns = _choose_half_turns(parent_views, child_views, half_turn)
            child_views = np.where(turns[:, None, None], child_views @ half_turn, child_views)
        relative, inliers = _average_relative_pose(child_views @ _invert(parent_views))
        log.debug("%s <- %s: %d of %d shared frames agree", child, parent, int(inliers.sum()), len(shared))
        poses[child] = relative @ poses[parent]
    return poses


def _best_view(cameras: Sequence[str], frame: int, view_quality: Mapping[tuple[str, int], tuple[int, float]]) -> str:
    """The camera whose view of ``frame`` has most corners (nearest board on ties, then earliest)."""
    return min(cameras, key=lambda c: (-view_quality[(c, frame)][0], view_quality[(c, frame)][1]))


def _resolve_half_turns(
    graph: CameraGraph,
    view_poses: dict[tuple[str, int], np.ndarray],
    view_quality: Mapping[tuple[str, int], tuple[int, float]],
    half_turn: np.ndarray,
) -> set[tuple[str, int]]:
    """Chessboards: the views whose corner order must be reversed to agree with the other views.

    Cameras are placed along the tree with per-edge consensus on the half turns; then in every frame
    each view is compared with the board pose of the frame's best view and turned if that agrees
    better. ``view_poses`` of the turned views are updated in place.
    """
    camera_poses = _initial_camera_poses(graph, view_poses, half_turn)
    by_frame: dict[int, list[str]] = {}
    for camera, frame in view_poses:
        by_frame.setdefault(frame, []).append(camera)
    turned: set[tuple[str, int]] = set()
    for frame, cameras in sorted(by_frame.items()):
        best = _best_view(cameras, frame, view_quality)
        board_to_root = _invert(camera_poses[best]) @ view_poses[(best, frame)]
        for camera in cameras:
            if camera == best:
                continue
            predicted = (camera_poses[camera] @ board_to_root)[:3, :3]
            plain = view_poses[(camera, frame)]
            flipped = plain @ half_turn
            if _rotation_angles_deg(predicted, flipped[:3, :3]) < _rotation_angles_deg(predicted, plain[:3, :3]):
                view_poses[(camera, frame)] = flipped
                turned.add((camera, frame))
    return turned


def _initial_board_pose(
    views: Sequence[tuple[Camera, np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
) -> np.ndarray:
    """Board->world pose (4, 4) of one frame from its views, best view first.

    Each view is ``(camera, T_camera<-world, T_camera<-board, corners (M, 3), pixels (M, 2))``. Every
    view proposes ``inv(T_camera<-world) @ T_camera<-board``; the proposal with the smallest mean
    reprojection error over all the frame's views (each corner's error capped at
    ``_PROPOSAL_CAP_PX``, so one bad view cannot dominate) wins, the best view on ties. A view whose
    own pose went wrong (the planar two-fold ambiguity, a bad detection) thus does not seed the frame.
    """
    proposals = np.stack(
        [_invert(world_to_camera) @ board_to_camera for _, world_to_camera, board_to_camera, _, _ in views]
    )
    if len(views) == 1:
        return proposals[0]
    scores = np.zeros(len(proposals))
    for camera, world_to_camera, _, corners, pixels in views:
        in_camera = world_to_camera @ proposals  # (k, 4, 4) board->camera per proposal
        points = np.einsum("kij,mj->kmi", in_camera[:, :3, :3], corners) + in_camera[:, None, :3, 3]
        depth = points[..., 2:]
        with np.errstate(divide="ignore", invalid="ignore"):
            predicted = camera.normalized_to_pixels(points[..., :2] / depth)
        errors = np.linalg.norm(predicted - pixels, axis=-1)
        errors = np.where(
            (depth[..., 0] > 0) & np.isfinite(errors), np.minimum(errors, _PROPOSAL_CAP_PX), _PROPOSAL_CAP_PX
        )
        scores += errors.mean(axis=1)
    return proposals[int(np.argmin(scores))]


# --------------------------------------------------------------------------------------------------
# Steps 1 and 2 together


@dataclass(frozen=True, eq=False)
class InitialExtrinsics:
    """The start of the bundle adjustment: accepted views, the camera graph, camera and board poses.

    Attributes
    ----------
    graph : CameraGraph
        The camera graph of the accepted views.
    views : dict of str to set of int
        Camera -> frames of its accepted views.
    accepted : dict of (str, int) to BoardObservation
        The accepted views, in the order of the observations given.
    rejected : dict of (str, int) to str
        Why each other view was rejected.
    view_ids : dict of (str, int) to array of int
        Corner ids of each accepted view in the board frame all views share (a half-turned chessboard view's
        corner ``i`` is corner ``N - 1 - i``).
    camera_poses : array, shape (C, 4, 4)
        ``T_camera<-world`` per camera in the order of the cameras, the first camera being the world.
    frames : list of int
        Frames with accepted views, ascending.
    board_poses : array, shape (B, 4, 4)
        ``T_world<-board`` per frame of ``frames``.
    """

    graph: CameraGraph
    views: dict[str, set[int]]
    accepted: dict[tuple[str, int], BoardObservation]
    rejected: dict[tuple[str, int], str]
    view_ids: dict[tuple[str, int], np.ndarray]
    camera_poses: np.ndarray
    frames: list[int]
    board_poses: np.ndarray

    @property
    def frame_index(self) -> dict[int, int]:
        """Frame -> its row of ``board_poses``."""
        return {frame: i for i, frame in enumerate(self.frames)}


def initial_extrinsics(
    board: Board, observations: Sequence[BoardObservation], cameras: Mapping[str, Camera], min_corners: int
) -> InitialExtrinsics:
    """Steps 1 and 2 of :func:`mvcap.calibration.bundle.calibrate_extrinsics`: board poses, graph, initial poses.

    Parameters
    ----------
    board : Board
    observations : sequence of BoardObservation
        Checked views, sorted by camera (in the order of ``cameras``) and frame.
    cameras : mapping of str to Camera
        Intrinsics per camera; its order is the rig's, its first camera the world.
    min_corners : int
        Corners a view needs to be used.

    Returns
    -------
    InitialExtrinsics

    Raises
    ------
    CalibrationGraphError
        The accepted views do not link the cameras (or a single camera has none).
    """
    names = list(cameras)
    view_poses, view_quality, accepted, rejected = _fit_views(board, observations, cameras, min_corners)
    if rejected:
        log.info("rejected %d of %d board views", len(rejected), len(observations))
        for (camera, frame), reason in rejected.items():
            log.debug("rejected view camera %s frame %d: %s", camera, frame, reason)
    views: dict[str, set[int]] = {name: set() for name in names}
    for camera, frame in view_poses:
        views[camera].add(frame)
    graph = _graph_from_views(views, names)
    if len(names) > 1:
        graph.check()
    elif not view_poses:
        raise CalibrationGraphError(f"camera {names[0]} has no usable board view (at least {min_corners} corners)")
    log.info("camera graph:\n%s", graph.describe())

    turned: set[tuple[str, int]] = set()
    if board.type == "chessboard" and len(names) > 1:
        turned = _resolve_half_turns(graph, view_poses, view_quality, _half_turn(board))
        if turned:
            log.info("chessboard: %d views use the half-turned corner order", len(turned))
    root_poses = _initial_camera_poses(graph, view_poses)
    world_from_root = root_poses[names[0]]  # T_cam0<-root: the solve's world is the first camera
    camera_poses = np.stack([root_poses[name] @ _invert(world_from_root) for name in names])
    n_corners = len(board.object_points())
    # A half-turned chessboard view's corner i is corner N - 1 - i of the board frame the others use.
    view_ids = {key: n_corners - 1 - obs.ids if key in turned else obs.ids for key, obs in accepted.items()}
    frames = sorted({frame for _, frame in view_poses})
    board_poses = _initial_board_poses(
        board, cameras, frames, camera_poses, view_poses, view_quality, view_ids, accepted
    )
    return InitialExtrinsics(graph, views, accepted, rejected, view_ids, camera_poses, frames, board_poses)


def _initial_board_poses(
    board: Board,
    cameras: Mapping[str, Camera],
    frames: Sequence[int],
    camera_poses: np.ndarray,
    view_poses: Mapping[tuple[str, int], np.ndarray],
    view_quality: Mapping[tuple[str, int], tuple[int, float]],
    view_ids: Mapping[tuple[str, int], np.ndarray],
    accepted: Mapping[tuple[str, int], BoardObservation],
) -> np.ndarray:
    """``T_world<-board`` (B, 4, 4) of each frame, from its views best first (:func:`_initial_board_pose`)."""
    object_points = board.object_points()
    names = list(cameras)
    camera_index = {name: i for i, name in enumerate(names)}
    frame_index = {frame: i for i, frame in enumerate(frames)}
    board_poses = np.zeros((len(frames), 4, 4))
    for frame in frames:
        seeing = sorted(
            (name for name in names if (name, frame) in view_poses),
            key=lambda c: (-view_quality[(c, frame)][0], view_quality[(c, frame)][1], camera_index[c]),
        )
        views_of_frame = [
            (
                cameras[name],
                camera_poses[camera_index[name]],
                view_poses[(name, frame)],
                object_points[view_ids[(name, frame)]],
                accepted[(name, frame)].pixels,
            )
            for name in seeing
        ]
        board_poses[frame_index[frame]] = _initial_board_pose(views_of_frame)
    return board_poses
