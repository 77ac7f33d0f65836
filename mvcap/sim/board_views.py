"""What a camera sees of a calibration board in a given pose: view angle, true corner pixels, visible corners."""

from __future__ import annotations

import numpy as np

from mvcap.calibration.board import Board, BoardError
from mvcap.geometry.camera import Camera

__all__ = [
    "EDGE_MARGIN_PX",
    "MAX_VIEW_ANGLE_DEG",
    "default_min_visible_fraction",
    "true_corner_pixels",
    "view_angle_deg",
    "visible_corners",
]

#: Views more oblique than this (angle between the board normal and the direction to the camera)
#: are not rendered: the markers become unreadable and no calibration would use them.
MAX_VIEW_ANGLE_DEG = 70.0

#: A corner counts as visible when its projection lies at least this far inside the image.
EDGE_MARGIN_PX = 8.0


def _check_pose(board_to_world: np.ndarray) -> np.ndarray:
    pose = np.asarray(board_to_world, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise BoardError(f"board_to_world must be a finite 4x4 matrix, got shape {pose.shape}")
    rotation = pose[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
        raise BoardError("board_to_world's rotation is not a rotation matrix")
    return pose


def _board_to_camera(camera: Camera, board_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (3, 3) and translation (3,) of the board frame in the camera frame."""
    return camera.R @ board_to_world[:3, :3], camera.R @ board_to_world[:3, 3] + camera.t


def view_angle_deg(camera: Camera, board: Board, board_to_world: np.ndarray) -> float:
    """Angle between the printed face's normal and the direction from the board centre to the camera.

    0 deg: the camera looks straight at the printed face; above 90 deg it sees the back.
    """
    pose = _check_pose(board_to_world)
    center = pose[:3, :3] @ np.array([board.size[0] / 2, board.size[1] / 2, 0.0]) + pose[:3, 3]
    to_camera = camera.center - center
    # The board's z axis points into the board, so the printed face looks along -z.
    cosine = -pose[:3, 2] @ to_camera / np.linalg.norm(to_camera)
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def true_corner_pixels(
    camera: Camera, board: Board, board_to_world: np.ndarray, mirror: bool = False
) -> np.ndarray:
    """True image positions of the board's inner corners.

    Parameters
    ----------
    camera, board : Camera, Board
    board_to_world : array, shape (4, 4)
        Board pose, metres.
    mirror : bool
        Positions in the left-right mirrored image (``u -> W - 1 - u``), as ``render_view(mirror=True)``.

    Returns
    -------
    pixels : array, shape (N, 2)
        ``Camera.project`` of the world corners (NaN behind the camera), in corner-id order.
    """
    pose = _check_pose(board_to_world)
    pixels = camera.project(board.object_points() @ pose[:3, :3].T + pose[:3, 3])
    if mirror:
        pixels[:, 0] = camera.width - 1 - pixels[:, 0]
    return pixels


def visible_corners(
    camera: Camera,
    board: Board,
    board_to_world: np.ndarray,
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG,
    edge_margin_px: float = EDGE_MARGIN_PX,
) -> np.ndarray:
    """Which inner corners the camera sees: the printed face is toward it and the corner is in the image.

    Returns
    -------
    visible : array of bool, shape (N,)
        All False when the view is more oblique than ``max_view_angle_deg`` (or from behind).
    """
    if view_angle_deg(camera, board, board_to_world) > max_view_angle_deg:
        return np.zeros(board.corner_count, dtype=bool)
    pixels = true_corner_pixels(camera, board, board_to_world)
    with np.errstate(invalid="ignore"):
        inside = (
            (pixels[:, 0] >= edge_margin_px - 0.5)
            & (pixels[:, 0] <= camera.width - 0.5 - edge_margin_px)
            & (pixels[:, 1] >= edge_margin_px - 0.5)
            & (pixels[:, 1] <= camera.height - 0.5 - edge_margin_px)
        )
    return inside


def default_min_visible_fraction(board: Board) -> float:
    """Share of the corners a view needs: all for a chessboard (found all or none), half for ChArUco."""
    return 1.0 if board.type == "chessboard" else 0.5


