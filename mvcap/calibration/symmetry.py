"""Symmetric chessboard numberings: the renumberings a chessboard detector cannot tell apart, made consistent.

``findChessboardCornersSB`` numbers the corners only up to the board's symmetry (a half turn; quarter turns for a
square grid of corners): :func:`board_symmetries`. :func:`resolve_symmetric_orderings` makes every camera's
numbering of a frame agree with the cameras before it, through the camera-to-camera rotation most shared frames
support.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from mvcap.calibration.board import Board
from mvcap.calibration.views import ViewDetection, corners_fix_no_pose
from mvcap.geometry.camera import Camera
from mvcap.geometry.rigid import fit_rigid

__all__ = [
    "board_symmetries",
    "resolve_symmetric_orderings",
]

# Symmetric chessboard numbering: a frame agrees with the consensus rotation within this angle.
_ORDERING_TOLERANCE_DEG = 10.0


def board_symmetries(board: Board) -> list[tuple[np.ndarray, np.ndarray]]:
    """The renumberings of a chessboard's corners that its detector cannot tell apart.

    Parameters
    ----------
    board : Board

    Returns
    -------
    symmetries : list of (permutation, rotation)
        ``permutation`` (N,) int: the corner detected as id ``i`` may truly be corner ``permutation[i]``;
        ``rotation`` (3, 3): the board-frame rotation ``G`` with ``object_points[permutation] ≈
        object_points @ G.T + g``. The identity comes first. ChArUco boards have only the identity; a
        chessboard adds the half turn, and a square grid of corners also both quarter turns.
    """
    points = board.object_points()
    identity = (np.arange(len(points)), np.eye(3))
    if board.type != "chessboard":
        return [identity]
    assert board.inner_corners is not None
    columns, rows = board.inner_corners
    grid = np.arange(len(points)).reshape(rows, columns)
    turns = [np.rot90(grid, 2)]
    if rows == columns:
        turns += [np.rot90(grid, 1), np.rot90(grid, 3)]
    symmetries = [identity]
    for turned in turns:
        permutation = turned.ravel()
        rotation, _ = fit_rigid(points, points[permutation])
        symmetries.append((permutation, rotation))
    return symmetries


def _angle_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    cosine = (np.trace(rotation_a @ rotation_b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _view_rotation(board: Board, view: ViewDetection, camera: Camera) -> np.ndarray | None:
    """Board -> camera rotation of one view by PnP, (3, 3); None when PnP fails."""
    objects = board.object_points()[view.ids].astype(np.float64)
    if corners_fix_no_pose(view.pixels):
        return None
    try:
        ok, rvec, _ = cv2.solvePnP(objects, view.pixels.astype(np.float64), camera.K, camera.dist,
                                   flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:  # degenerate corners (one pixel, one line): no pose, like ok=False
        return None
    if not ok or not np.isfinite(rvec).all():
        return None
    return cv2.Rodrigues(rvec)[0]


def resolve_symmetric_orderings(
    board: Board,
    views: Mapping[str, Sequence[ViewDetection]],
    cameras: Mapping[str, Camera],
    order: Sequence[str],
) -> tuple[dict[str, list[ViewDetection]], dict[str, list[int]]]:
    """Renumber symmetric chessboard detections so that all cameras of a frame agree on the numbering.

    Parameters
    ----------
    board : Board
        Anything but a chessboard is returned unchanged.
    views : dict of str to list of ViewDetection
        Usable views per camera (found, checked).
    cameras : dict of str to Camera
        Intrinsics per camera (for the board pose of each view).
    order : sequence of str
        Cameras in the order to resolve them; each is resolved against the cameras before it.

    Returns
    -------
    views : dict of str to list of ViewDetection
        The views, renumbered where needed.
    inconsistent : dict of str to list of int
        Per camera, frames whose numbering agrees with no symmetry (within 10 deg); such views are
        kept as detected.

    Notes
    -----
    A view numbered with symmetry ``(p, G)`` has the board -> camera rotation ``R G^T`` instead of ``R``.
    The rotation from camera ``r`` to camera ``c`` is the same in every frame both see, so, taking the
    cameras in ``order``, the consensus rotation from each earlier camera ``r`` is the candidate
    ``R_c G^T R_r^T`` (over all shared frames and symmetries) that the most frames match within 10 deg,
    and in each frame camera ``c`` takes the symmetry closest to the consensus of all earlier cameras
    there. Frames no earlier camera sees keep the detected numbering. Within each frame the numbering is
    then consistent across cameras, which is all the bundle adjustment needs (a frame whose board is
    numbered the other way round just has its board pose turned).
    """
    symmetries = board_symmetries(board)
    resolved = {name: list(views.get(name, [])) for name in order}
    inconsistent: dict[str, list[int]] = {name: [] for name in order}
    if len(symmetries) == 1:
        return resolved, inconsistent
    rotations = {name: _view_rotations(board, resolved[name], cameras[name]) for name in order}
    done: list[str] = []
    for name in order:
        own = rotations[name]
        consensus = {
            earlier: rotation for earlier in done
            if (rotation := _consensus_rotation(own, rotations[earlier], symmetries)) is not None
        }
        renumbered = []
        for view in resolved[name]:
            frame = view.frame
            references = [earlier for earlier in consensus if frame in rotations[earlier]]
            if frame not in own or not references:
                renumbered.append(view)
                continue
            view, agrees = _renumber(view, own, rotations, consensus, references, symmetries)
            if not agrees:
                inconsistent[name].append(frame)
            renumbered.append(view)
        resolved[name] = renumbered
        done.append(name)
    return resolved, inconsistent


def _view_rotations(board: Board, views: Sequence[ViewDetection], camera: Camera) -> dict[int, np.ndarray]:
    """Frame -> board -> camera rotation (3, 3) of each view whose PnP succeeds."""
    rotations: dict[int, np.ndarray] = {}
    for view in views:
        rotation = _view_rotation(board, view, camera)
        if rotation is not None:
            rotations[view.frame] = rotation
    return rotations


def _consensus_rotation(
    own: Mapping[int, np.ndarray],
    earlier: Mapping[int, np.ndarray],
    symmetries: Sequence[tuple[np.ndarray, np.ndarray]],
) -> np.ndarray | None:
    """The camera-to-camera rotation (3, 3) most shared frames support, over all symmetries; None when none shared.

    ``own`` and ``earlier`` map frames to the board -> camera rotations of this camera and an earlier one.
    """
    shared = sorted(set(own) & set(earlier))
    if not shared:
        return None
    # hypotheses[f, s]: the camera-to-camera rotation if this camera's view of frame f has symmetry s.
    hypotheses = np.stack([np.stack([own[f] @ g.T @ earlier[f].T for _, g in symmetries]) for f in shared])
    candidates = hypotheses.reshape(-1, 3, 3)
    cosines = (np.einsum("cij,fsij->cfs", candidates, hypotheses) - 1.0) / 2.0
    angles = np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0))).min(axis=2)  # (candidates, frames)
    support = np.count_nonzero(angles < _ORDERING_TOLERANCE_DEG, axis=1)
    return candidates[int(np.argmax(support))]


def _renumber(
    view: ViewDetection,
    own: dict[int, np.ndarray],
    rotations: Mapping[str, Mapping[int, np.ndarray]],
    consensus: Mapping[str, np.ndarray],
    references: Sequence[str],
    symmetries: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[ViewDetection, bool]:
    """The view in the symmetry closest to the consensus of the earlier cameras ``references`` in its frame.

    Returns the (renumbered) view and whether that symmetry agrees within the tolerance; ``own[frame]`` (this
    camera's rotations) is turned with the view, for the cameras resolved after it.
    """
    frame = view.frame
    costs = [
        sum(_angle_deg(consensus[r], own[frame] @ g.T @ rotations[r][frame].T) for r in references)
        for _, g in symmetries
    ]
    best = int(np.argmin(costs))
    agrees = not costs[best] >= _ORDERING_TOLERANCE_DEG * len(references)
    permutation, rotation = symmetries[best]
    if best:
        # ids map through the permutation; keep them ascending, as detections are.
        new_ids = permutation[view.ids]
        order_ids = np.argsort(new_ids, kind="stable")
        view = view.with_corners(new_ids[order_ids], view.pixels[order_ids])
        own[frame] = own[frame] @ rotation.T
    return view, agrees
