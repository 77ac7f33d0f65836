"""Multi-camera extrinsic calibration from planar-board views: camera graph, initialisation, bundle adjustment.

The cameras' intrinsics come from elsewhere (per-camera ``cv2.calibrateCamera``); this module finds
where the cameras are. :func:`calibrate_extrinsics` runs four steps:

1. **Board pose in each view.** IPPE (the closed form for planar targets) on the corners undistorted
   with :meth:`mvcap.geometry.camera.Camera.undistort_points`, refined by Levenberg-Marquardt; corners far off
   the fit are trimmed and the fit repeated. Views with too few corners, corners on one line, or a
   large residual are rejected and counted.
2. **Camera graph.** Two cameras are linked by the frames in which both see the board. A maximum
   spanning tree (Prim's algorithm from the best-connected camera) keeps the links with most shared
   views. Along each tree edge the relative pose is a robust average over the shared frames of
   ``T_child<-board @ inv(T_parent<-board)``: the medoid rotation picks the inliers (angle to it),
   whose chordal L2 mean is the rotation; the translation is their median. Composing along the tree
   places every camera. Each view of a frame proposes a board pose; the proposal that best explains
   all the frame's views starts the adjustment (a view with a wrong pose cannot seed its frame).
3. **Bundle adjustment.** :func:`scipy.optimize.least_squares` (trust-region reflective, robust loss,
   ``x_scale="jac"``) over the camera poses (the first camera is fixed: it is the world frame while
   solving), the board poses and optionally the intrinsics. Rotations are Rodrigues vectors; the
   residuals are the distorted projections of all board corners minus the detections, computed for
   all corners at once; the sparse Jacobian structure (``jac_sparsity``) keeps the finite-difference
   Jacobian at ~12 residual evaluations however many cameras and frames there are. Corners that the
   robust loss weights below one half are then dropped and the solve repeated from the robust
   optimum, so the final estimate is the least-squares one over the inliers.
4. **World frame.** The first camera (``origin="first"``) or a board (``origin="board:<frame>"``).

Chessboard corners are ordered only up to a half turn of the board; step 2 resolves the order of
every view against the others (the relative pose that most frames agree with), so chessboards work
like ChArUco boards as long as each camera shares views with the others.

Everything is deterministic: cameras keep the order of the ``intrinsics`` mapping, frames are
sorted, ties are broken by that order and no random numbers are drawn, so the same input gives the
same output bits.

References
----------
B. Triggs, P. McLauchlan, R. Hartley, A. Fitzgibbon, "Bundle adjustment: a modern synthesis",
Vision Algorithms: Theory and Practice, LNCS 1883, 2000.
T. Collins, A. Bartoli, "Infinitesimal plane-based pose estimation", IJCV 109(3), 2014 (IPPE).
R. Hartley, J. Trumpf, Y. Dai, H. Li, "Rotation averaging", IJCV 103(3), 2013 (chordal L2 mean).
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from mvcap.calibration.board import Board
from mvcap.errors import MvcapError
from mvcap.geometry.camera import Camera, Rig
from mvcap.geometry.rigid import nearest_rotation

__all__ = [
    "LOSSES",
    "BoardObservation",
    "BundleError",
    "CalibrationGraphError",
    "CameraGraph",
    "ExtrinsicResult",
    "calibrate_extrinsics",
    "camera_graph",
    "loss_weights",
]

log = logging.getLogger("mvcap.calibration.bundle")

#: Robust losses of :func:`scipy.optimize.least_squares` accepted by :func:`calibrate_extrinsics`.
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")

# A corner whose error the robust loss weights below this counts as an outlier (and is dropped from
# the final least-squares solve).
_OUTLIER_WEIGHT = 0.5
# Board-pose fits: corners further off than max(_TRIM_FACTOR x median, _TRIM_MIN_PX) are trimmed ...
_TRIM_FACTOR = 5.0
_TRIM_MIN_PX = 2.0
# ... and a view whose remaining corners still have an RMS above this is rejected (wrong detection or
# intrinsics that do not fit the lens).
_MAX_VIEW_RMS_PX = 5.0
# Corners closer to one line than this fraction of a square (RMS distance) give no usable pose.
_MIN_SPREAD_SQUARES = 0.25
# Relative-pose averaging: samples further than max(_ANGLE_FACTOR x median, _MIN_ANGLE_DEG) from the
# medoid rotation are outliers.
_ANGLE_FACTOR = 4.0
_MIN_ANGLE_DEG = 1.0
# Chessboard half-turn resolution: a frame agrees with a candidate relative rotation within this.
_AGREE_ANGLE_DEG = 10.0
# Board-pose proposals: a corner's reprojection error counts at most this much.
_PROPOSAL_CAP_PX = 20.0
# Depth below which a projected point is clamped (keeps residuals finite during the solve).
_MIN_DEPTH_M = 1e-6
# Intrinsic parameter vector of one camera: fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6.
_N_INTRINSICS = 12
_FOCAL_CENTER = slice(0, 4)


class BundleError(MvcapError, ValueError):
    """Invalid input to the extrinsic calibration (observation, option); the message is one line."""


class CalibrationGraphError(BundleError):
    """The board views do not link the cameras (a camera shares no view, the graph is disconnected, too few views)."""


# --------------------------------------------------------------------------------------------------
# Inputs and outputs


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


@dataclass
class ExtrinsicResult:
    """The calibrated rig and the diagnostics of :func:`calibrate_extrinsics`.

    Attributes
    ----------
    rig : Rig
        All cameras, in the order of the ``intrinsics`` argument, world frame per ``origin``;
        ``rms_px`` of each camera is the RMS of its inlier reprojection errors.
    board_poses : dict
        ``frame -> (4, 4)`` board->world transform, metres, for every frame used.
    graph : CameraGraph
        The camera graph of the accepted views.
    residuals : dict
        ``camera -> (K,)`` reprojection error magnitudes (pixels) of its inlier corners after the adjustment.
    pair_residuals : dict
        ``(a, b) -> (K,)`` error magnitudes of both cameras' inlier corners in the frames both see
        (keys as :attr:`CameraGraph.shared_frames`).
    n_outliers : dict
        ``camera -> n``: corners the robust loss weighted below one half (excluded from the final solve).
    iterations : int
        Jacobian evaluations (trust-region iterations) of all solves.
    cost_initial, cost_final : float
        ``0.5 * sum(rho(r_i^2))`` over all residual components (pixels, with the robust loss), at the
        initial estimate and at the solution.
    rejected_views : dict
        ``(camera, frame) -> reason`` for views not used (too few corners, degenerate, bad fit).
    """

    rig: Rig
    board_poses: dict[int, np.ndarray]
    graph: CameraGraph
    residuals: dict[str, np.ndarray]
    pair_residuals: dict[tuple[str, str], np.ndarray]
    n_outliers: dict[str, int]
    iterations: int
    cost_initial: float
    cost_final: float
    rejected_views: dict[tuple[str, int], str] = field(default_factory=dict)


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
# Robust loss (scipy.optimize.least_squares' definitions, z = (r / f_scale)^2)


def _loss_rho(z: np.ndarray, loss: str) -> np.ndarray:
    if loss == "linear":
        return z
    if loss == "soft_l1":
        return 2.0 * (np.sqrt(1.0 + z) - 1.0)
    if loss == "huber":
        return np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0)
    if loss == "cauchy":
        return np.log1p(z)
    return np.arctan(z)


def loss_weights(errors_px: np.ndarray, loss: str, f_scale_px: float) -> np.ndarray:
    """Weight ``rho'(z)`` that a robust loss gives a residual of the given size.

    Parameters
    ----------
    errors_px : array, shape (...)
        Residual magnitudes, pixels.
    loss : str
        One of :data:`LOSSES` (``scipy.optimize.least_squares`` definitions).
    f_scale_px : float
        Soft inlier threshold of the loss, pixels.

    Returns
    -------
    weights : array, shape (...)
        1 for small residuals, falling toward 0 for large ones (always 1 for ``"linear"``).
    """
    z = (np.asarray(errors_px, dtype=np.float64) / f_scale_px) ** 2
    if loss == "linear":
        return np.ones_like(z)
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    if loss == "arctan":
        return 1.0 / (1.0 + z * z)
    raise BundleError(f"loss must be one of {', '.join(LOSSES)}, got {loss!r}")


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
        ok, rvec, tvec = cv2.solvePnP(obj, img, identity, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return "no board pose fits the corners"
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, identity, None, rvec, tvec)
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
# Step 3: bundle adjustment


@dataclass(frozen=True)
class _Problem:
    """Flattened corner observations and the parameter layout of the adjustment."""

    object_points: np.ndarray  # (P, 3) board-frame corner of each observed corner
    pixels: np.ndarray  # (P, 2) its detection
    point_view: np.ndarray  # (P,) view index
    view_camera: np.ndarray  # (V,) camera index
    view_board: np.ndarray  # (V,) board (frame) index
    n_cameras: int
    n_boards: int
    skew: np.ndarray  # (C,) fixed K[0, 1]
    intrinsics: np.ndarray  # (C, 12) initial fx fy cx cy k1..k6
    free_intrinsics: np.ndarray  # (C, 12) bool: which intrinsics are parameters

    @property
    def point_camera(self) -> np.ndarray:
        return self.view_camera[self.point_view]

    @property
    def n_pose_parameters(self) -> int:
        return 6 * (self.n_cameras - 1) + 6 * self.n_boards

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera poses (C, 6) (first camera zero), board poses (B, 6) and intrinsics (C, 12)."""
        cameras = np.zeros((self.n_cameras, 6))
        cameras[1:] = x[: 6 * (self.n_cameras - 1)].reshape(-1, 6)
        boards = x[6 * (self.n_cameras - 1) : self.n_pose_parameters].reshape(-1, 6)
        intrinsics = self.intrinsics.copy()
        intrinsics[self.free_intrinsics] = x[self.n_pose_parameters :]
        return cameras, boards, intrinsics

    def pack(self, cameras: np.ndarray, boards: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
        return np.concatenate([cameras[1:].ravel(), boards.ravel(), intrinsics[self.free_intrinsics]])

    def project(self, x: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """Distorted pixel projections of the observed corners (all, or the rows ``points``): (P, 2)."""
        cameras, boards, intrinsics = self.unpack(x)
        camera_rotations = Rotation.from_rotvec(cameras[:, :3]).as_matrix()
        board_rotations = Rotation.from_rotvec(boards[:, :3]).as_matrix()
        view_rotations = camera_rotations[self.view_camera] @ board_rotations[self.view_board]
        view_translations = (
            np.einsum("vij,vj->vi", camera_rotations[self.view_camera], boards[self.view_board, 3:])
            + cameras[self.view_camera, 3:]
        )
        view = self.point_view if points is None else self.point_view[points]
        corners = self.object_points if points is None else self.object_points[points]
        in_camera = np.einsum("pij,pj->pi", view_rotations[view], corners) + view_translations[view]
        camera = self.view_camera[view]
        return _distorted_pixels(in_camera, intrinsics[camera], self.skew[camera])

    def residuals(self, x: np.ndarray, points: np.ndarray) -> np.ndarray:
        return (self.project(x, points) - self.pixels[points]).ravel()

    def jacobian_sparsity(self, points: np.ndarray) -> csr_matrix:
        """Which parameters each residual component depends on, shape (2 P', n_parameters)."""
        camera = self.point_camera[points]
        board = self.view_board[self.point_view[points]]
        columns_per_point = []
        # Camera pose: 6 columns, none for the fixed first camera (marked -1 and dropped).
        camera_columns = np.where(camera[:, None] > 0, 6 * (camera[:, None] - 1) + np.arange(6), -1)
        columns_per_point.append(camera_columns)
        columns_per_point.append(6 * (self.n_cameras - 1) + 6 * board[:, None] + np.arange(6))
        if self.free_intrinsics.any():
            intrinsic_index = np.full(self.free_intrinsics.shape, -1)
            intrinsic_index[self.free_intrinsics] = self.n_pose_parameters + np.arange(self.free_intrinsics.sum())
            columns_per_point.append(intrinsic_index[camera])
        columns = np.concatenate(columns_per_point, axis=1)  # (P', k)
        columns = np.repeat(columns, 2, axis=0)  # both residual components of a point
        rows = np.broadcast_to(np.arange(columns.shape[0])[:, None], columns.shape)
        keep = columns >= 0
        n_parameters = self.n_pose_parameters + int(self.free_intrinsics.sum())
        return csr_matrix(
            (np.ones(int(keep.sum()), dtype=np.int8), (rows[keep], columns[keep])),
            shape=(columns.shape[0], n_parameters),
        )


def _distorted_pixels(in_camera: np.ndarray, intrinsics: np.ndarray, skew: np.ndarray) -> np.ndarray:
    """OpenCV pinhole + distortion projection of camera-frame points (P, 3) with per-point intrinsics (P, 12).

    The model of :meth:`mvcap.geometry.camera.Camera.project` (``cv::projectPoints``), vectorised over points
    that each carry their camera's parameters.
    """
    depth = np.maximum(in_camera[:, 2], _MIN_DEPTH_M)
    x = in_camera[:, 0] / depth
    y = in_camera[:, 1] / depth
    fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = intrinsics.T
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fx * xd + skew * yd + cx, fy * yd + cy], axis=-1)


def _pose_vector(transform: np.ndarray) -> np.ndarray:
    """Rodrigues vector and translation of transforms (..., 4, 4): shape (..., 6)."""
    rotvec = Rotation.from_matrix(transform[..., :3, :3].reshape(-1, 3, 3)).as_rotvec()
    return np.concatenate([rotvec.reshape(*transform.shape[:-2], 3), transform[..., :3, 3]], axis=-1)


def _pose_matrix(vector: np.ndarray) -> np.ndarray:
    """Transforms (..., 4, 4) from Rodrigues vector + translation (..., 6)."""
    rotation = Rotation.from_rotvec(vector[..., :3].reshape(-1, 3)).as_matrix().reshape(*vector.shape[:-1], 3, 3)
    return _transform(rotation, vector[..., 3:])


def _camera_intrinsics(camera: Camera) -> np.ndarray:
    return np.concatenate([[camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]], camera.dist8])


def _free_intrinsics(camera: Camera, refine: bool) -> np.ndarray:
    """Which of fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 are refined: the first eight, and k3 / k4-k6 if used."""
    free = np.zeros(_N_INTRINSICS, dtype=bool)
    if refine:
        free[:8] = True
        dist = camera.dist8
        free[8] = dist[4] != 0
        free[9:] = bool(np.any(dist[5:] != 0))
    return free


def _solve(
    problem: _Problem, x0: np.ndarray, points: np.ndarray, loss: str, f_scale_px: float
) -> tuple[np.ndarray, int]:
    result = least_squares(
        problem.residuals,
        x0,
        jac_sparsity=problem.jacobian_sparsity(points),
        method="trf",
        loss=loss,
        f_scale=f_scale_px,
        x_scale="jac",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=200,
        # The Gauss-Newton steps come from lsmr; with its defaults (tolerances 1e-6, at most
        # min(m, n) iterations) the steps are inexact on the poorly conditioned intrinsics-pose
        # coupling and the solve creeps for hundreds of iterations (169 on the sample's full views,
        # against 11 with these).
        tr_options={"atol": 1e-10, "btol": 1e-10, "maxiter": 10 * x0.size},
        args=(points,),
    )
    return result.x, int(result.njev or 0)


def _cost(errors: np.ndarray, loss: str, f_scale_px: float) -> float:
    """``0.5 * sum(rho)`` of residual components (..., 2) as scipy defines it (``f_scale^2 * rho(z)``)."""
    return float(0.5 * f_scale_px**2 * _loss_rho((errors / f_scale_px) ** 2, loss).sum())


# --------------------------------------------------------------------------------------------------
# The calibration


def _parse_origin(origin: str) -> int | None:
    if origin == "first":
        return None
    if isinstance(origin, str) and origin.startswith("board:"):
        try:
            return int(origin.removeprefix("board:"))
        except ValueError:
            pass
    raise BundleError(f"origin must be 'first' or 'board:<frame>' (e.g. board:0), got {origin!r}")


def _check_options(loss: str, f_scale_px: float, min_corners: int) -> None:
    if loss not in LOSSES:
        raise BundleError(f"loss must be one of {', '.join(LOSSES)}, got {loss!r}")
    if not (isinstance(f_scale_px, int | float) and math.isfinite(f_scale_px) and f_scale_px > 0):
        raise BundleError(f"f_scale_px must be a positive number of pixels, got {f_scale_px!r}")
    if isinstance(min_corners, bool) or not isinstance(min_corners, int) or min_corners < 4:
        raise BundleError(f"min_corners must be an integer of at least 4 (a board pose needs 4), got {min_corners!r}")


def _board_origin_transform(board_to_world: np.ndarray) -> np.ndarray:
    """``T_world<-new``: the new world is the board frame turned so that z leaves the printed face.

    The board's own z points into the board (OpenCV); a half turn about its x axis makes the world
    z axis the board normal on the side the cameras see, i.e. up for a board lying face up.
    """
    return board_to_world @ _transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3))


def _check_observations(observations: Sequence[BoardObservation], names: list[str], n_corners: int) -> None:
    seen: set[tuple[str, int]] = set()
    for obs in observations:
        if obs.camera not in names:
            raise BundleError(
                f"board observation of camera {obs.camera!r}, which has no intrinsics (cameras: {', '.join(names)})"
            )
        if (obs.camera, obs.frame) in seen:
            raise BundleError(f"two board observations of camera {obs.camera} in frame {obs.frame}")
        seen.add((obs.camera, obs.frame))
        if obs.ids.size and obs.ids.max() >= n_corners:
            raise BundleError(
                f"board observation (camera {obs.camera}, frame {obs.frame}): corner id {int(obs.ids.max())} "
                f"out of range for a board with {n_corners} corners"
            )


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


def calibrate_extrinsics(
    board: Board,
    observations: Sequence[BoardObservation],
    intrinsics: Mapping[str, Camera],
    *,
    refine_intrinsics: bool = False,
    origin: str = "first",
    loss: str = "soft_l1",
    f_scale_px: float = 1.0,
    seed: int = 0,
    min_corners: int = 6,
) -> ExtrinsicResult:
    """Camera poses (and optionally intrinsics) of a rig from views of a planar board.

    Parameters
    ----------
    board : Board
        The board the observations' corner ids refer to.
    observations : sequence of BoardObservation
        Detections, at most one per (camera, frame). Order does not matter.
    intrinsics : mapping of str to Camera
        ``K``, ``dist`` and ``image_size`` of every camera (``R``, ``t`` are ignored). Its order is
        the rig's order, and its first camera is the world frame for ``origin="first"``.
    refine_intrinsics : bool
        Also refine fx, fy, cx, cy, k1, k2, p1, p2 (and k3, or k4-k6, where nonzero) of every camera
        jointly with the poses; the skew stays fixed.
    origin : str
        ``"first"``: the first camera is the world frame (``R = I``, ``t = 0``). ``"board:<frame>"``:
        that frame's board is: origin at the board frame's origin (outer corner of the first
        square), x along the board's x (the corner rows), z the board normal pointing out of the
        printed face (up for a board lying face up), y = z x x.
    loss : str
        Robust loss of the adjustment, one of :data:`LOSSES`.
    f_scale_px : float
        Soft inlier threshold of the loss, pixels: corners with errors well above it barely pull;
        those the loss weights below one half are excluded from the final solve and counted as outliers.
    seed : int
        Accepted for interface uniformity; the method draws no random numbers (the result does not depend on it).
    min_corners : int
        Corners a view needs to be used.

    Returns
    -------
    ExtrinsicResult
        The rig, board poses, camera graph and reprojection diagnostics.

    Raises
    ------
    CalibrationGraphError
        A camera shares no view with the others, the cameras form disconnected groups, or there are
        too few views.
    BundleError
        Invalid options or observations (unknown camera, duplicate view, corner id out of range).
    """
    del seed  # deterministic method: nothing is drawn
    _check_options(loss, f_scale_px, min_corners)
    origin_frame = _parse_origin(origin)
    names = list(intrinsics)
    if not names:
        raise BundleError("intrinsics: no cameras given")
    cameras = {name: intrinsics[name].replace(name=name) for name in names}
    object_points = board.object_points()
    _check_observations(observations, names, len(object_points))
    camera_index = {name: i for i, name in enumerate(names)}
    ordered = sorted(observations, key=lambda o: (camera_index[o.camera], o.frame))

    # Step 1: a board pose per view.
    view_poses, view_quality, accepted, rejected = _fit_views(board, ordered, cameras, min_corners)
    if rejected:
        log.info("rejected %d of %d board views", len(rejected), len(ordered))
        for (camera, frame), reason in rejected.items():
            log.debug("rejected view camera %s frame %d: %s", camera, frame, reason)

    # Step 2: graph and initial poses.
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
    frames = sorted({frame for _, frame in view_poses})
    frame_index = {frame: i for i, frame in enumerate(frames)}
    # A half-turned chessboard view's corner i is corner N - 1 - i of the board frame the others use.
    view_ids = {key: len(object_points) - 1 - obs.ids if key in turned else obs.ids for key, obs in accepted.items()}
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
    if origin_frame is not None and origin_frame not in frame_index:
        raise BundleError(
            f"origin board:{origin_frame}: no accepted view of board frame {origin_frame} "
            f"(frames with views: {frames[0]}..{frames[-1]})"
        )

    # Step 3: bundle adjustment.
    keys = sorted(accepted, key=lambda k: (camera_index[k[0]], k[1]))
    point_ids = [view_ids[key] for key in keys]
    problem = _Problem(
        object_points=object_points[np.concatenate(point_ids)],
        pixels=np.concatenate([accepted[key].pixels for key in keys]),
        point_view=np.repeat(np.arange(len(keys)), [accepted[key].ids.size for key in keys]),
        view_camera=np.array([camera_index[camera] for camera, _ in keys]),
        view_board=np.array([frame_index[frame] for _, frame in keys]),
        n_cameras=len(names),
        n_boards=len(frames),
        skew=np.array([cameras[name].K[0, 1] for name in names]),
        intrinsics=np.stack([_camera_intrinsics(cameras[name]) for name in names]),
        free_intrinsics=np.stack([_free_intrinsics(cameras[name], refine_intrinsics) for name in names]),
    )
    n_parameters = problem.n_pose_parameters + int(problem.free_intrinsics.sum())
    n_residuals = 2 * len(problem.pixels)
    if n_residuals <= n_parameters:
        raise CalibrationGraphError(
            f"too few board corners: {n_residuals // 2} corners for {n_parameters} unknowns; record more views "
            "in which several cameras see the board"
        )
    x0 = problem.pack(_pose_vector(camera_poses), _pose_vector(board_poses), problem.intrinsics)
    all_points = np.arange(len(problem.pixels))
    errors0 = problem.project(x0) - problem.pixels
    cost_initial = _cost(errors0, loss, f_scale_px)
    x, iterations = _solve(problem, x0, all_points, loss, f_scale_px)
    outlier = loss_weights(np.linalg.norm(problem.project(x) - problem.pixels, axis=1), loss, f_scale_px)
    outlier = outlier < _OUTLIER_WEIGHT
    if outlier.any():
        x, more = _solve(problem, x, np.flatnonzero(~outlier), loss, f_scale_px)
        iterations += more
    errors = problem.project(x) - problem.pixels
    magnitudes = np.linalg.norm(errors, axis=1)
    outlier = loss_weights(magnitudes, loss, f_scale_px) < _OUTLIER_WEIGHT
    cost_final = _cost(errors, loss, f_scale_px)
    log.info(
        "bundle adjustment: %d corners, %d unknowns, %d outliers, cost %.4g -> %.4g in %d iterations",
        len(magnitudes),
        n_parameters,
        int(outlier.sum()),
        cost_initial,
        cost_final,
        iterations,
    )

    # Step 4: world frame and results.
    camera_vectors, board_vectors, refined = problem.unpack(x)
    camera_poses = _pose_matrix(camera_vectors)
    board_poses = _pose_matrix(board_vectors)
    if origin_frame is not None:
        new_world = _board_origin_transform(board_poses[frame_index[origin_frame]])
        camera_poses = camera_poses @ new_world
        board_poses = _invert(new_world) @ board_poses
    point_camera = problem.point_camera
    point_frame = np.array(frames)[problem.view_board[problem.point_view]]
    residuals: dict[str, np.ndarray] = {}
    n_outliers: dict[str, int] = {}
    rig_cameras = []
    for index, name in enumerate(names):
        mine = point_camera == index
        residuals[name] = magnitudes[mine & ~outlier]
        n_outliers[name] = int(np.count_nonzero(mine & outlier))
        values = refined[index]
        K = np.array([[values[0], problem.skew[index], values[2]], [0.0, values[1], values[3]], [0.0, 0.0, 1.0]])
        # A camera given without distortion gets the four refined coefficients k1 k2 p1 p2.
        size = max(cameras[name].dist.size, 4 if refine_intrinsics else 0)
        rms = float(np.sqrt(np.mean(residuals[name] ** 2))) if residuals[name].size else None
        rig_cameras.append(
            cameras[name].replace(
                K=K,
                dist=values[4 : 4 + size],
                R=camera_poses[index, :3, :3],
                t=camera_poses[index, :3, 3],
                rms_px=rms,
            )
        )
    pair_residuals: dict[tuple[str, str], np.ndarray] = {}
    for a, b in graph.shared_frames:
        both = sorted(views[a] & views[b])
        select = np.isin(point_frame, both) & np.isin(point_camera, [camera_index[a], camera_index[b]])
        pair_residuals[(a, b)] = magnitudes[select & ~outlier]
    return ExtrinsicResult(
        rig=Rig(rig_cameras),
        board_poses={frame: board_poses[frame_index[frame]] for frame in frames},
        graph=graph,
        residuals=residuals,
        pair_residuals=pair_residuals,
        n_outliers=n_outliers,
        iterations=iterations,
        cost_initial=cost_initial,
        cost_final=cost_final,
        rejected_views=rejected,
    )
