"""Board poses for a synthetic calibration data set, spread over the volume the cameras share.

:func:`sample_board_poses` picks, pose by pose, the least-seen camera and a partner, and places the board
where both see it, preferring image regions its corners have covered least.

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000: tilted
views of a planar target (fronto-parallel views alone leave the focal length undetermined).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mvcap.calibration.board import Board, BoardError
from mvcap.geometry.camera import Camera, Rig
from mvcap.sim.board_views import (
    MAX_VIEW_ANGLE_DEG,
    default_min_visible_fraction,
    true_corner_pixels,
    visible_corners,
)

__all__ = ["sample_board_poses"]

log = logging.getLogger("mvcap.sim.board_poses")

# Board-centre depth along the lead camera's ray, relative to its distance to the workspace centre.
_DEPTH_RANGE = (0.7, 1.25)
# Radius of the sampled volume around the workspace centre, relative to the mean camera distance.
_VOLUME_RADIUS = 0.7
# Rows and columns of the image grid over which the pose sampler spreads the corners.
_COVERAGE_GRID = (4, 6)
# Candidate poses tried per target before that target (camera or pair) is declared infeasible.
_POSE_ATTEMPTS = 400


def _workspace_center(rig: Rig, board: Board) -> np.ndarray:
    """The point nearest to all optical axes (least squares), shape (3,).

    A single camera (or parallel axes) has no such point: then the point on the mean axis at which the
    board's longer side spans half the image width.
    """
    centers = rig.centers
    axes = np.stack([camera.R[2] for camera in rig.cameras])  # optical axes in world: R^T e_z
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]
    normal_matrix = projectors.sum(axis=0)
    if len(rig) > 1 and np.linalg.cond(normal_matrix) < 1e6:
        return np.linalg.solve(normal_matrix, np.einsum("cij,cj->i", projectors, centers))
    focal = np.mean([camera.K[0, 0] for camera in rig.cameras])
    width = np.mean([camera.width for camera in rig.cameras])
    distance = focal * max(board.size) / (0.5 * width)
    mean_axis = axes.mean(axis=0)
    return centers.mean(axis=0) + distance * mean_axis / np.linalg.norm(mean_axis)


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def _rotate(vector: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation of ``vector`` (3,) about the unit ``axis`` (3,) by ``angle`` radians."""
    return (
        vector * np.cos(angle)
        + np.cross(axis, vector) * np.sin(angle)
        + axis * (axis @ vector) * (1 - np.cos(angle))
    )


def _board_pose(
    board: Board, center: np.ndarray, facing: np.ndarray, image_down: np.ndarray, spin: float
) -> np.ndarray:
    """Board->world (4, 4) with its centre at ``center`` and printed face looking along ``facing``.

    The board's y axis is the world ``image_down`` direction projected into the board plane and then
    turned by ``spin`` about the normal, so the board appears roughly upright in the cameras.
    """
    z_axis = -facing
    y_axis = image_down - (image_down @ z_axis) * z_axis
    if np.linalg.norm(y_axis) < 1e-6:
        y_axis = np.cross(z_axis, [1.0, 0.0, 0.0] if abs(z_axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    y_axis = _rotate(_unit(y_axis), z_axis, spin)
    x_axis = np.cross(y_axis, z_axis)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x_axis, y_axis, z_axis])
    pose[:3, 3] = center - pose[:3, :3] @ np.array([board.size[0] / 2, board.size[1] / 2, 0.0])
    return pose


def _sees(camera: Camera, board: Board, pose: np.ndarray, fraction: float, max_view_angle_deg: float) -> bool:
    visible = visible_corners(camera, board, pose, max_view_angle_deg=max_view_angle_deg)
    return bool(visible.any() and visible.mean() >= fraction)


def sample_board_poses(
    rig: Rig,
    board: Board,
    n_poses: int,
    rng: np.random.Generator,
    *,
    max_tilt_deg: float = 50.0,
    max_spin_deg: float = 45.0,
    min_visible_fraction: float | None = None,
) -> np.ndarray:
    """Board poses spread over the volume the cameras share, each seen by one or two chosen cameras.

    Pose by pose, the camera with the fewest views so far (the lead) is chosen together with the
    partner it has shared fewest views with. A candidate pose puts the board centre on the lead
    camera's ray through a random spot of its image (preferring the grid cells its corners have
    covered least, so the corners spread over the whole field of view where distortion is best
    determined), at 0.7-1.25 times the lead's distance to the point nearest all optical axes and
    within 0.7 times the mean camera distance of that point; it faces the board toward both
    cameras (the bisector of the directions to them), tilts it by up to ``max_tilt_deg`` about a
    random axis and spins it within ``max_spin_deg`` of upright (the cameras' mean image-down
    direction). It is accepted when both cameras see at least ``min_visible_fraction`` of the
    corners at a view angle of at most ``max_tilt_deg``. Other cameras may see the pose too (up to
    :data:`MAX_VIEW_ANGLE_DEG`). A pair that cannot share a view (cameras facing each other across
    the board, more than about ``2 * max_tilt_deg`` apart) is dropped with a warning after a few
    hundred candidates; a camera left without partners gets single-camera poses.

    Parameters
    ----------
    rig : Rig
        The cameras.
    board : Board
        The board.
    n_poses : int
        Number of poses, at least 1.
    rng : numpy.random.Generator
        Source of all randomness.
    max_tilt_deg : float
        Largest angle between the board normal and the direction to a chosen camera.
    max_spin_deg : float
        Largest in-plane rotation away from upright.
    min_visible_fraction : float, optional
        Share of the corners the chosen cameras must see; default :func:`default_min_visible_fraction`.

    Returns
    -------
    poses : array, shape (P, 4, 4)
        Board->world transforms, metres, ``P = n_poses``.

    Raises
    ------
    BoardError
        A camera cannot see the board anywhere near the shared volume.
    """
    fraction = _checked_options(board, n_poses, max_tilt_deg, min_visible_fraction)
    cameras = rig.cameras
    workspace = _workspace_center(rig, board)
    radius = _VOLUME_RADIUS * float(np.mean(np.linalg.norm(rig.centers - workspace, axis=1)))
    image_down = _unit(np.mean([camera.R[1] for camera in cameras], axis=0))
    max_tilt, max_spin = np.radians(max_tilt_deg), np.radians(max_spin_deg)
    space = _PoseSpace(workspace, radius, image_down, max_tilt, max_spin, fraction)

    tally = _ViewTally.empty(len(cameras))
    poses = []
    for _ in range(n_poses):
        pose = _next_pose(rig, board, space, tally, max_tilt_deg, rng)
        tally.record(cameras, board, pose, fraction)
        poses.append(pose)
    return np.stack(poses)


def _checked_options(
    board: Board, n_poses: int, max_tilt_deg: float, min_visible_fraction: float | None
) -> float:
    """Check the options of :func:`sample_board_poses`; the share of corners a chosen camera must see."""
    if isinstance(n_poses, bool) or not isinstance(n_poses, int) or n_poses < 1:
        raise BoardError(f"n_poses must be a positive integer, got {n_poses!r}")
    if not 0 < max_tilt_deg <= MAX_VIEW_ANGLE_DEG:
        raise BoardError(f"max_tilt_deg must be in (0, {MAX_VIEW_ANGLE_DEG:g}], got {max_tilt_deg!r}")
    fraction = default_min_visible_fraction(board) if min_visible_fraction is None else min_visible_fraction
    if not 0 < fraction <= 1:
        raise BoardError(f"min_visible_fraction must be in (0, 1], got {fraction!r}")
    return fraction


@dataclass(frozen=True, eq=False)
class _PoseSpace:
    """Where and how boards are placed: the shared volume and the limits of a pose.

    Attributes
    ----------
    workspace : array, shape (3,)
        Centre of the volume (the point nearest all optical axes).
    radius : float
        Radius of the volume (m).
    image_down : array, shape (3,)
        The cameras' mean image-down direction in the world (upright boards).
    max_tilt, max_spin : float
        Largest tilt towards the chosen cameras and in-plane spin (radians).
    fraction : float
        Share of the corners the chosen cameras must see.
    """

    workspace: np.ndarray
    radius: float
    image_down: np.ndarray
    max_tilt: float
    max_spin: float
    fraction: float


@dataclass(eq=False)
class _ViewTally:
    """The views of the poses so far, which steer the choice of the next target.

    Attributes
    ----------
    view_counts : array of int, shape (C,)
        Poses each camera sees.
    pair_counts : array of int, shape (C, C)
        Poses each pair of cameras shares.
    coverage : array of int, shape (C, rows, cols)
        Visible corners per cell of each camera's image grid (``_COVERAGE_GRID``).
    infeasible : set of tuple of int
        Targets (a camera or a pair) no pose can serve.
    """

    view_counts: np.ndarray
    pair_counts: np.ndarray
    coverage: np.ndarray
    infeasible: set[tuple[int, ...]]

    @classmethod
    def empty(cls, n_cameras: int) -> _ViewTally:
        return cls(
            np.zeros(n_cameras, dtype=int),
            np.zeros((n_cameras, n_cameras), dtype=int),
            np.zeros((n_cameras, *_COVERAGE_GRID), dtype=int),
            set(),
        )

    def record(self, cameras: list[Camera], board: Board, pose: np.ndarray, fraction: float) -> None:
        """Count the views of ``pose`` by every camera that sees it (up to :data:`MAX_VIEW_ANGLE_DEG`)."""
        seen = np.array([_sees(camera, board, pose, fraction, MAX_VIEW_ANGLE_DEG) for camera in cameras])
        self.view_counts += seen
        self.pair_counts += seen[:, None] & seen[None, :]
        for index in np.flatnonzero(seen):
            self.coverage[index] += _coverage_histogram(cameras[index], board, pose)


def _next_pose(
    rig: Rig, board: Board, space: _PoseSpace, tally: _ViewTally, max_tilt_deg: float, rng: np.random.Generator
) -> np.ndarray:
    """A pose for the neediest feasible target; targets that no pose can serve are marked infeasible."""
    cameras = rig.cameras
    pose = None
    while pose is None:
        target = _next_target(tally.view_counts, tally.pair_counts, tally.infeasible, rng)
        pose = _sample_pose(rig, board, target, tally.coverage[target[0]], space, rng)
        if pose is None:
            tally.infeasible.add(target)
            names = " and ".join(cameras[index].name for index in target)
            if len(target) == 1:
                raise BoardError(f"camera {names} cannot see the board near the cameras' shared volume")
            log.warning(
                "cameras %s are too far apart to both see the board within %g deg of its normal; "
                "no pose targets them together (they may still share more oblique views)",
                names,
                max_tilt_deg,
            )
    return pose


def _next_target(
    view_counts: np.ndarray,
    pair_counts: np.ndarray,
    infeasible: set[tuple[int, ...]],
    rng: np.random.Generator,
) -> tuple[int, ...]:
    """The least-seen camera (ties at random) and its least-shared feasible partner, if any."""
    neediest = np.flatnonzero(view_counts == view_counts.min())
    camera = int(rng.choice(neediest))
    partners = [
        other
        for other in range(len(view_counts))
        if other != camera and (camera, other) not in infeasible and (other, camera) not in infeasible
    ]
    if not partners:
        return (camera,)
    shared = pair_counts[camera, partners]
    least = [partner for partner, count in zip(partners, shared, strict=True) if count == shared.min()]
    return (camera, int(rng.choice(least)))


def _coverage_histogram(camera: Camera, board: Board, pose: np.ndarray) -> np.ndarray:
    """Visible corners per cell of a coarse grid over the image, shape ``_COVERAGE_GRID`` (rows, cols)."""
    pixels = true_corner_pixels(camera, board, pose)[visible_corners(camera, board, pose)]
    rows, cols = _COVERAGE_GRID
    histogram, _, _ = np.histogram2d(
        pixels[:, 1],
        pixels[:, 0],
        bins=(rows, cols),
        range=((-0.5, camera.height - 0.5), (-0.5, camera.width - 0.5)),
    )
    return histogram.astype(int)


def _sample_pose(
    rig: Rig,
    board: Board,
    target: tuple[int, ...],
    lead_coverage: np.ndarray,
    space: _PoseSpace,
    rng: np.random.Generator,
) -> np.ndarray | None:
    """A pose seen by every camera of ``target`` (the lead first), or None after :data:`_POSE_ATTEMPTS` tries."""
    workspace, radius, image_down = space.workspace, space.radius, space.image_down
    max_tilt, max_spin, fraction = space.max_tilt, space.max_spin, space.fraction
    cameras = [rig.cameras[index] for index in target]
    lead = cameras[0]
    lead_distance = float(np.linalg.norm(lead.center - workspace))
    rows, cols = lead_coverage.shape
    # Aim at a spot of the lead camera's image, preferring cells few corners have covered yet, so
    # the corners spread over the whole field of view (where the distortion is best determined).
    cell_weights = 1.0 / (1.0 + lead_coverage.ravel()) ** 2
    cell_weights /= cell_weights.sum()
    cell_size = np.array([lead.width / cols, lead.height / rows])
    for _ in range(_POSE_ATTEMPTS):
        row, col = divmod(int(rng.choice(rows * cols, p=cell_weights)), cols)
        pixel = (np.array([col, row]) + rng.uniform(size=2)) * cell_size - 0.5
        ray = np.append(lead.undistort_points(pixel), 1.0)
        depth = lead_distance * rng.uniform(*_DEPTH_RANGE)
        center = lead.R.T @ (depth * ray - lead.t)
        if np.linalg.norm(center - workspace) > radius:
            continue
        facing = _unit(np.sum(_unit(np.stack([camera.center for camera in cameras]) - center), axis=0))
        tilt_axis = _unit(np.cross(facing, _unit(rng.normal(size=3))))
        facing = _rotate(facing, tilt_axis, rng.uniform(0.0, max_tilt))
        pose = _board_pose(board, center, facing, image_down, rng.uniform(-max_spin, max_spin))
        if all(_sees(camera, board, pose, fraction, np.degrees(max_tilt)) for camera in cameras):
            return pose
    return None


