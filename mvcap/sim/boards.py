"""Synthetic calibration-board images as the cameras of a rig see them, with ground truth.

Every output pixel is traced through the camera model: its area is sampled on a regular
``supersample x supersample`` grid, each sample is turned into an undistorted ray
(:meth:`mvcap.geometry.camera.Camera.undistort_points`), the ray is intersected with the board plane, and the
board-frame point looks up the board texture (:func:`board_texture`, at a resolution whose texels
span one sample, :func:`matched_pixels_per_square`) with bilinear interpolation. Averaging the
samples integrates the irradiance over the pixel (a box filter, which also removes aliasing), so
perspective and lens distortion are exactly those of the camera model
and the true corner positions are ``Camera.project`` of the board corners. Optical blur (Gaussian),
a background (smooth gradient), and sensor noise (Gaussian, in grey levels) follow, all drawn from
the caller's random generator.

:func:`render_boards` writes the input layout of ``mvcap calibrate``::

    OUT_DIR/board.yaml
    OUT_DIR/<camera>/000000.jpg      # the number is the pose index: one instant across cameras
    OUT_DIR/truth.yaml               # rig, seed, render parameters, board->world of every pose, and
                                     # the measured corner detection error (corner_noise_rms_px)

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000: tilted
views of a planar target (fronto-parallel views alone leave the focal length undetermined).
M. Pharr, W. Jakob, G. Humphreys, "Physically Based Rendering", 3rd ed., ch. 7 (sampling and
reconstruction: supersampled box-filter pixel integration).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from mvcap.calibration.board import Board, BoardError, detect_corners, save_board
from mvcap.files import atomic_write_bytes, atomic_write_text
from mvcap.geometry.camera import Camera, Rig
from mvcap.progress import progress

__all__ = [
    "MAX_VIEW_ANGLE_DEG",
    "BoardTexture",
    "RenderSummary",
    "board_texture",
    "default_min_visible_fraction",
    "matched_pixels_per_square",
    "pixel_corner_rays",
    "render_boards",
    "render_view",
    "sample_board_poses",
    "true_corner_pixels",
    "view_angle_deg",
    "visible_corners",
]

log = logging.getLogger("mvcap.sim.boards")

#: Views more oblique than this (angle between the board normal and the direction to the camera)
#: are not rendered: the markers become unreadable and no calibration would use them.
MAX_VIEW_ANGLE_DEG = 70.0

#: A corner counts as visible when its projection lies at least this far inside the image.
EDGE_MARGIN_PX = 8.0

_FRAME_FILE = re.compile(r"^\d{6}\.(jpg|png)$")
_IMAGE_FORMATS = ("jpg", "png")
# Subsamples processed per block: bounds the temporary memory of one render (~40 bytes a sample).
_BLOCK_SAMPLES = 1 << 21
# Board-centre depth along the lead camera's ray, relative to its distance to the workspace centre.
_DEPTH_RANGE = (0.7, 1.25)
# Radius of the sampled volume around the workspace centre, relative to the mean camera distance.
_VOLUME_RADIUS = 0.7
# Rows and columns of the image grid over which the pose sampler spreads the corners.
_COVERAGE_GRID = (4, 6)
# Candidate poses tried per target before that target (camera or pair) is declared infeasible.
_POSE_ATTEMPTS = 400


# --------------------------------------------------------------------------------------------------
# Texture and rays


@dataclass(frozen=True, eq=False)
class BoardTexture:
    """A high-resolution board texture and the map from board-frame metres to texture pixels.

    Attributes
    ----------
    premultiplied : array of float32, shape (Ht, Wt, 2)
        Channel 0: reflectance (0 ink, 1 paper) times coverage; channel 1: coverage (1 on the sheet).
        Premultiplying lets bilinear interpolation blend the sheet's edge with the background.
    board_to_texture : array, shape (3, 3)
        Affine map of homogeneous board points ``(x, y, 1)`` (metres) to texture pixel coordinates
        (OpenCV convention: the centre of the top-left texel is (0, 0)).
    """

    premultiplied: np.ndarray
    board_to_texture: np.ndarray


# Up to ~25 MB a texture (256 px a square); rebuilding one costs only milliseconds.
@functools.lru_cache(maxsize=4)
def board_texture(board: Board, pixels_per_square: int = 128, margin_squares: float = 0.5) -> BoardTexture:
    """The texture :func:`render_view` samples: :meth:`Board.image` plus its metric placement (cached).

    Parameters
    ----------
    board : Board
        The board.
    pixels_per_square : int
        Texture resolution. :func:`render_view` picks it per view with
        :func:`matched_pixels_per_square` so that one texel spans one sub-pixel sample.
    margin_squares : float
        White paper around the square grid, in squares.

    Returns
    -------
    BoardTexture
        Read-only arrays.
    """
    image = board.image(pixels_per_square, margin_squares)
    margin = board.margin_pixels(pixels_per_square, margin_squares)
    scale = pixels_per_square / board.square_length
    premultiplied = np.stack([image.astype(np.float32) / 255.0, np.ones(image.shape, np.float32)], axis=-1)
    board_to_texture = np.array([[scale, 0.0, margin - 0.5], [0.0, scale, margin - 0.5], [0.0, 0.0, 1.0]])
    premultiplied.setflags(write=False)
    board_to_texture.setflags(write=False)
    return BoardTexture(premultiplied, board_to_texture)


def pixel_corner_rays(camera: Camera) -> np.ndarray:
    """Undistorted rays through the corners of every pixel, cached per camera intrinsics.

    Parameters
    ----------
    camera : Camera
        Only its image size, ``K`` and ``dist`` matter.

    Returns
    -------
    rays : array, shape (H + 1, W + 1, 2), read-only
        Normalised image coordinates ``(x/z, y/z)`` of the pixel corner points
        ``(col - 0.5, row - 0.5)``; NaN where the distortion model does not map the ray back onto
        the pixel to 1e-4 px.

    Notes
    -----
    Rays for sub-pixel samples are interpolated bilinearly between these corners; the distortion
    varies so slowly over one pixel that the interpolation error is far below 1e-4 px.
    """
    return _pixel_corner_rays(camera.image_size, camera.K.tobytes(), camera.dist.tobytes())


@functools.lru_cache(maxsize=8)
def _pixel_corner_rays(image_size: tuple[int, int], k_bytes: bytes, dist_bytes: bytes) -> np.ndarray:
    width, height = image_size
    camera = Camera("rays", image_size, np.frombuffer(k_bytes).reshape(3, 3), np.frombuffer(dist_bytes))
    rows, cols = np.mgrid[0 : height + 1, 0 : width + 1].astype(np.float64) - 0.5
    pixels = np.stack([cols, rows], axis=-1)
    rays = camera.undistort_points(pixels)
    with np.errstate(invalid="ignore"):
        round_trip = np.max(np.abs(camera.normalized_to_pixels(rays) - pixels), axis=-1)
    rays[~(round_trip < 1e-4)] = np.nan
    rays.setflags(write=False)
    return rays


# --------------------------------------------------------------------------------------------------
# Geometry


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


def matched_pixels_per_square(
    camera: Camera, board: Board, board_to_world: np.ndarray, supersample: int
) -> int:
    """Texture resolution whose texels are as large as the view's sub-pixel sample spacing.

    Bilinear lookup filters the texture with a tent one texel wide on each side; when a texel spans
    one sample spacing, the mean of the ``supersample x supersample`` samples is the exact box
    integral of the pixel for an edge at any sub-pixel position (to ~0.3 % of the contrast). Finer
    texels would leave point-sampling steps that move edges by up to 1/(2 supersample) px, coarser
    ones only blur a little. The spacing is taken where the board is most compressed (the shortest
    projected square side), so nowhere is the texture under-filtered; the result is rounded down to
    a ladder of four steps per octave from 16 to 256 so that few textures are built.

    Returns
    -------
    pixels_per_square : int
    """
    pose = _check_pose(board_to_world)
    squares_x, squares_y = board.grid_squares
    column, row = np.meshgrid(np.arange(squares_x + 1), np.arange(squares_y + 1))
    grid = np.stack([column, row, np.zeros_like(column)], axis=-1) * board.square_length
    pixels = camera.project(grid @ pose[:3, :3].T + pose[:3, 3])
    sides = np.concatenate(
        [
            np.linalg.norm(np.diff(pixels, axis=0), axis=-1).ravel(),
            np.linalg.norm(np.diff(pixels, axis=1), axis=-1).ravel(),
        ]
    )
    sides = sides[np.isfinite(sides)]
    if sides.size == 0:
        return 128
    target = max(float(sides.min()) * supersample, 16.0)
    return int(np.rint(2 ** (np.floor(4 * np.log2(min(target, 256.0))) / 4)))


def default_min_visible_fraction(board: Board) -> float:
    """Share of the corners a view needs: all for a chessboard (found all or none), half for ChArUco."""
    return 1.0 if board.type == "chessboard" else 0.5


def _sheet_outline(texture: BoardTexture, samples_per_edge: int = 64) -> np.ndarray:
    """Board-frame points along the edge of the texture's sheet, shape (4 * samples_per_edge, 3)."""
    texture_to_board = np.linalg.inv(texture.board_to_texture)
    height, width = texture.premultiplied.shape[:2]
    steps = np.linspace(0.0, 1.0, samples_per_edge, endpoint=False)
    left, top, right, bottom = -0.5, -0.5, width - 0.5, height - 0.5
    u = np.concatenate(
        [
            left + steps * (right - left),
            np.full_like(steps, right),
            right - steps * (right - left),
            np.full_like(steps, left),
        ]
    )
    v = np.concatenate(
        [
            np.full_like(steps, top),
            top + steps * (bottom - top),
            np.full_like(steps, bottom),
            bottom - steps * (bottom - top),
        ]
    )
    board_xy = np.stack([u, v, np.ones_like(u)], axis=-1) @ texture_to_board.T
    return np.concatenate([board_xy[:, :2], np.zeros((u.size, 1))], axis=1)


def _image_region(camera: Camera, texture: BoardTexture, pose: np.ndarray) -> tuple[int, int, int, int]:
    """Rows ``[r0, r1)`` and columns ``[c0, c1)`` that can contain the sheet; the whole image if unsure."""
    outline = _sheet_outline(texture) @ pose[:3, :3].T + pose[:3, 3]
    pixels = camera.project(outline)
    if not np.all(np.isfinite(pixels)):
        return 0, camera.height, 0, camera.width
    # The sheet's projection is bounded by that of its outline; 3 px covers the gaps between samples.
    c0, r0 = np.floor(pixels.min(axis=0) - 3).astype(int)
    c1, r1 = np.ceil(pixels.max(axis=0) + 3).astype(int)
    return max(r0, 0), min(r1, camera.height), max(c0, 0), min(c1, camera.width)


# --------------------------------------------------------------------------------------------------
# Rendering


def _render_coverage(
    camera: Camera, texture: BoardTexture, pose: np.ndarray, supersample: int
) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """Pixel-averaged reflectance*coverage and coverage over the sheet's image region, each (h, w)."""
    r0, r1, c0, c1 = _image_region(camera, texture, pose)
    if r1 <= r0 or c1 <= c0:
        return np.zeros((0, 0), np.float32), np.zeros((0, 0), np.float32), (r0, r0, c0, c0)
    rotation, translation = _board_to_camera(camera, pose)
    # A ray (x, y, 1) meets the board at (bx, by) with (bx, by, 1) ~ inv([r1 r2 t]) (x, y, 1), whose
    # third component is 1 / depth: positive exactly when the hit is in front of the camera.
    homography = np.column_stack([rotation[:, 0], rotation[:, 1], translation])
    ray_to_texture = (texture.board_to_texture @ np.linalg.inv(homography)).astype(np.float32)
    rays = pixel_corner_rays(camera)
    offsets = (np.arange(supersample, dtype=np.float32) + 0.5) / supersample
    column_weights, row_weights = offsets.reshape(1, 1, -1, 1), offsets.reshape(1, -1, 1, 1, 1)
    texture_height, texture_width = texture.premultiplied.shape[:2]
    width = c1 - c0
    block_rows = max(1, _BLOCK_SAMPLES // (width * supersample * supersample))
    reflectance = np.empty((r1 - r0, width), np.float32)
    coverage = np.empty((r1 - r0, width), np.float32)
    for start in range(r0, r1, block_rows):
        stop = min(start + block_rows, r1)
        corners = rays[start : stop + 1, c0 : c1 + 1].astype(np.float32)
        # Bilinear interpolation of the corner rays: first along columns, then along rows.
        across = corners[:, :-1, None, :] * (1 - column_weights) + corners[:, 1:, None, :] * column_weights
        samples = (across[:-1, None] * (1 - row_weights) + across[1:, None] * row_weights).reshape(
            (stop - start) * supersample, width * supersample, 2
        )
        x, y = samples[..., 0], samples[..., 1]
        m = ray_to_texture
        depth_inverse = m[2, 0] * x + m[2, 1] * y + m[2, 2]
        valid = np.isfinite(depth_inverse) & (depth_inverse > 0)
        safe = np.where(valid, depth_inverse, np.float32(1.0))
        # Clipped just outside the texture: everything beyond reads the zero border anyway.
        map_u = np.where(valid, (m[0, 0] * x + m[0, 1] * y + m[0, 2]) / safe, np.float32(-2.0))
        map_v = np.where(valid, (m[1, 0] * x + m[1, 1] * y + m[1, 2]) / safe, np.float32(-2.0))
        np.clip(map_u, -2.0, texture_width + 1.0, out=map_u)
        np.clip(map_v, -2.0, texture_height + 1.0, out=map_v)
        sampled = cv2.remap(
            texture.premultiplied,
            map_u,
            map_v,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        pixel_means = sampled.reshape(stop - start, supersample, width, supersample, 2).mean(axis=(1, 3))
        reflectance[start - r0 : stop - r0] = pixel_means[..., 0]
        coverage[start - r0 : stop - r0] = pixel_means[..., 1]
    return reflectance, coverage, (r0, r1, c0, c1)


def render_view(
    camera: Camera,
    board: Board,
    board_to_world: np.ndarray,
    rng: np.random.Generator,
    *,
    texture: BoardTexture | None = None,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.8,
    invert: bool = False,
    mirror: bool = False,
    supersample: int = 4,
    min_visible_fraction: float | None = None,
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG,
) -> np.ndarray | None:
    """Render the board as ``camera`` sees it at ``board_to_world``.

    Parameters
    ----------
    camera : Camera
        The camera (its distortion is applied exactly, see the module notes).
    board : Board
        The board.
    board_to_world : array, shape (4, 4)
        Board pose (board frame -> world), metres.
    rng : numpy.random.Generator
        Draws the lighting, background and noise.
    texture : BoardTexture, optional
        A fixed texture; by default ``board_texture(board, matched_pixels_per_square(...))``, whose
        texels match the sample spacing (a much finer texture aliases, see
        :func:`matched_pixels_per_square`).
    noise_sigma : float
        Standard deviation of the additive Gaussian sensor noise, grey levels.
    blur_sigma : float
        Standard deviation of the Gaussian optical blur, output pixels.
    invert : bool
        Render a white-on-black board (reflectances inverted, the paper margin too).
    mirror : bool
        Mirror the image left-right (as a selfie webcam does); see ``true_corner_pixels(mirror=True)``.
    supersample : int
        Samples per pixel along each axis (the pixel integral is their mean).
    min_visible_fraction : float, optional
        Render only when at least this share of the inner corners is visible
        (:func:`visible_corners`); default :func:`default_min_visible_fraction`.
    max_view_angle_deg : float
        Render only when the view is at most this oblique (:func:`view_angle_deg`).

    Returns
    -------
    image : array of uint8, shape (H, W), or None
        None when the board is not visible enough.
    """
    pose = _check_pose(board_to_world)
    _check_render_options(noise_sigma, blur_sigma, supersample)
    fraction = default_min_visible_fraction(board) if min_visible_fraction is None else min_visible_fraction
    visible = visible_corners(camera, board, pose, max_view_angle_deg=max_view_angle_deg)
    if not visible.any() or visible.mean() < fraction:
        return None
    if texture is None:
        texture = board_texture(board, matched_pixels_per_square(camera, board, pose, supersample))

    paper, ink = rng.uniform(185.0, 230.0), rng.uniform(15.0, 45.0)
    background = _background(camera.image_size, rng)
    reflectance, coverage, (r0, r1, c0, c1) = _render_coverage(camera, texture, pose, supersample)
    if invert:
        reflectance = coverage - reflectance
    radiance = background
    region = radiance[r0:r1, c0:c1]
    region += coverage * (ink - region) + reflectance * (paper - ink)
    if blur_sigma > 0:
        radiance = cv2.GaussianBlur(radiance, (0, 0), blur_sigma, borderType=cv2.BORDER_REFLECT)
    if mirror:
        radiance = np.ascontiguousarray(radiance[:, ::-1])
    if noise_sigma > 0:
        radiance = radiance + rng.normal(0.0, noise_sigma, radiance.shape).astype(np.float32)
    return np.clip(np.rint(radiance), 0, 255).astype(np.uint8)


def _check_render_options(noise_sigma: float, blur_sigma: float, supersample: int) -> None:
    for name, value in (("noise_sigma", noise_sigma), ("blur_sigma", blur_sigma)):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not (math.isfinite(value) and value >= 0)
        ):
            raise BoardError(f"{name} must be a number >= 0, got {value!r}")
    if isinstance(supersample, bool) or not isinstance(supersample, int) or not 1 <= supersample <= 16:
        raise BoardError(f"supersample must be an integer from 1 to 16, got {supersample!r}")


def _background(image_size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A smooth linear-gradient background, grey levels 30-200, shape (H, W) float32."""
    width, height = image_size
    level = rng.uniform(60.0, 160.0)
    amplitude = rng.uniform(0.0, 60.0)
    direction = rng.uniform(0.0, 2 * np.pi)
    cols = (np.arange(width, dtype=np.float32) - width / 2) / max(width, height)
    rows = (np.arange(height, dtype=np.float32) - height / 2) / max(width, height)
    gradient = np.cos(direction) * cols[None, :] + np.sin(direction) * rows[:, None]
    return (level + amplitude * gradient).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Poses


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
    if isinstance(n_poses, bool) or not isinstance(n_poses, int) or n_poses < 1:
        raise BoardError(f"n_poses must be a positive integer, got {n_poses!r}")
    if not 0 < max_tilt_deg <= MAX_VIEW_ANGLE_DEG:
        raise BoardError(f"max_tilt_deg must be in (0, {MAX_VIEW_ANGLE_DEG:g}], got {max_tilt_deg!r}")
    fraction = default_min_visible_fraction(board) if min_visible_fraction is None else min_visible_fraction
    if not 0 < fraction <= 1:
        raise BoardError(f"min_visible_fraction must be in (0, 1], got {fraction!r}")
    cameras = rig.cameras
    workspace = _workspace_center(rig, board)
    radius = _VOLUME_RADIUS * float(np.mean(np.linalg.norm(rig.centers - workspace, axis=1)))
    image_down = _unit(np.mean([camera.R[1] for camera in cameras], axis=0))
    max_tilt, max_spin = np.radians(max_tilt_deg), np.radians(max_spin_deg)

    view_counts = np.zeros(len(cameras), dtype=int)
    pair_counts = np.zeros((len(cameras), len(cameras)), dtype=int)
    coverage = np.zeros((len(cameras), *_COVERAGE_GRID), dtype=int)
    infeasible: set[tuple[int, ...]] = set()
    poses = []
    for _ in range(n_poses):
        pose = None
        while pose is None:
            target = _next_target(view_counts, pair_counts, infeasible, rng)
            pose = _sample_pose(
                rig,
                board,
                target,
                coverage[target[0]],
                workspace,
                radius,
                image_down,
                max_tilt,
                max_spin,
                fraction,
                rng,
            )
            if pose is None:
                infeasible.add(target)
                names = " and ".join(cameras[index].name for index in target)
                if len(target) == 1:
                    raise BoardError(f"camera {names} cannot see the board near the cameras' shared volume")
                log.warning(
                    "cameras %s are too far apart to both see the board within %g deg of its normal; "
                    "no pose targets them together (they may still share more oblique views)",
                    names,
                    max_tilt_deg,
                )
        seen = np.array([_sees(camera, board, pose, fraction, MAX_VIEW_ANGLE_DEG) for camera in cameras])
        view_counts += seen
        pair_counts += seen[:, None] & seen[None, :]
        for index in np.flatnonzero(seen):
            coverage[index] += _coverage_histogram(cameras[index], board, pose)
        poses.append(pose)
    return np.stack(poses)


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
    workspace: np.ndarray,
    radius: float,
    image_down: np.ndarray,
    max_tilt: float,
    max_spin: float,
    fraction: float,
    rng: np.random.Generator,
) -> np.ndarray | None:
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


# --------------------------------------------------------------------------------------------------
# Whole data sets


@dataclass(frozen=True)
class RenderSummary:
    """What :func:`render_boards` wrote and how well the corners can be detected in it.

    Attributes
    ----------
    out_dir : Path
        The output folder.
    n_poses : int
        Number of board poses.
    views : dict
        Camera name -> pose indices rendered for it (ascending).
    detected_views : dict
        Camera name -> number of its images in which the corners were found.
    corner_noise_rms_px : float
        RMS over all detected corners of the distance between the detected and the true corner
        position (``sqrt(mean(dx^2 + dy^2))``, OpenCV's reprojection-RMS convention), pixels;
        NaN when nothing was detected.
    corner_error_median_px : float
        Median of that distance.
    corner_count : int
        Number of detected corners behind the statistics.
    per_camera_rms_px : dict
        Camera name -> the RMS over its detected corners.
    bytes_written : int
        Total size of the files written.
    """

    out_dir: Path
    n_poses: int
    views: dict[str, list[int]]
    detected_views: dict[str, int]
    corner_noise_rms_px: float
    corner_error_median_px: float
    corner_count: int
    per_camera_rms_px: dict[str, float] = field(default_factory=dict)
    bytes_written: int = 0

    def __str__(self) -> str:
        per_camera = ", ".join(f"{name} {len(indices)}" for name, indices in self.views.items())
        return (
            f"{sum(len(v) for v in self.views.values())} views of {self.n_poses} poses in {self.out_dir} "
            f"({per_camera}); corners found in {sum(self.detected_views.values())} views, "
            f"{self.corner_count} corners, detection error RMS {self.corner_noise_rms_px:.4f} px "
            f"(median {self.corner_error_median_px:.4f}); {self.bytes_written / 1e6:.1f} MB"
        )


def _encode(image: np.ndarray, image_format: str, quality: int) -> bytes:
    if image_format == "jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_OPTIMIZE, 1]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 6]
    ok, encoded = cv2.imencode(f".{image_format}", image, params)
    if not ok:
        raise BoardError(f"OpenCV could not encode a {image_format} image")
    return encoded.tobytes()


def _corner_errors(
    board: Board, camera: Camera, pose: np.ndarray, encoded: bytes, invert: bool, mirror: bool
) -> np.ndarray:
    """Detected minus true corner positions in the image as written, shape (M, 2); (0, 2) if not found.

    Inverted or mirrored images are turned back first, so the numbers describe the rendered noise
    that a calibration which undoes the inversion/mirroring sees.
    """
    image = cv2.imdecode(np.frombuffer(encoded, np.uint8), cv2.IMREAD_GRAYSCALE)
    if invert:
        image = 255 - image
    if mirror:
        image = np.ascontiguousarray(image[:, ::-1])
    ids, pixels = detect_corners(board, image)
    if ids.size == 0:
        return np.zeros((0, 2))
    truth = true_corner_pixels(camera, board, pose)
    errors = pixels - truth[ids]
    if board.type == "chessboard":
        # The chessboard detector's order is defined only up to a half turn of the board.
        reversed_errors = pixels[::-1] - truth[ids]
        if np.sum(reversed_errors**2) < np.sum(errors**2):
            errors = reversed_errors
    return errors


def _prepare_out_dir(out_dir: Path, rig: Rig, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise BoardError(f"{out_dir}: exists and is not a folder")
    # A run log (``*.log``, e.g. the CLI's mvcap.log) may already be there: it is not a previous rendering.
    if out_dir.is_dir() and any(not path.name.endswith(".log") for path in out_dir.iterdir()):
        if not overwrite:
            raise BoardError(
                f"{out_dir}: folder is not empty (use --overwrite to replace a previous rendering)"
            )
        # Only what a previous rendering wrote: frames of this rig's cameras and the two YAML files.
        for name in rig.names:
            folder = out_dir / name
            if folder.is_dir():
                for path in folder.iterdir():
                    if _FRAME_FILE.match(path.name):
                        path.unlink()
        for name in ("truth.yaml", "board.yaml"):
            (out_dir / name).unlink(missing_ok=True)


def render_boards(
    out_dir: str | Path,
    rig: Rig,
    board: Board,
    n_poses: int = 30,
    seed: int = 0,
    noise_sigma: float = 2.0,
    blur_sigma: float = 0.8,
    image_format: str = "jpg",
    quality: int = 90,
    *,
    invert: bool = False,
    mirror: bool = False,
    supersample: int = 4,
    min_visible_fraction: float | None = None,
    max_tilt_deg: float = 50.0,
    rig_source: str | None = None,
    overwrite: bool = False,
) -> RenderSummary:
    """Render a calibration data set: the board in ``n_poses`` poses, as every camera of ``rig`` sees it.

    Parameters
    ----------
    out_dir : path
        Output folder (created; must be empty unless ``overwrite``).
    rig : Rig
        The cameras (the ground truth the calibration should recover).
    board : Board
        The board.
    n_poses : int
        Number of poses (instants).
    seed : int
        Seeds everything: the same arguments give byte-identical files.
    noise_sigma, blur_sigma : float
        Sensor noise (grey levels) and optical blur (pixels), see :func:`render_view`.
    image_format : {"jpg", "png"}
        Grey JPEG (``quality`` 1-100) or lossless PNG.
    quality : int
        JPEG quality.
    invert, mirror : bool
        White-on-black board / left-right mirrored images, see :func:`render_view`.
    supersample : int
        Samples per pixel along each axis.
    min_visible_fraction : float, optional
        Share of the corners a camera must see for its image to be written; default
        :func:`default_min_visible_fraction`.
    max_tilt_deg : float
        See :func:`sample_board_poses`.
    rig_source : str, optional
        The rig's file name, recorded in ``truth.yaml``.
    overwrite : bool
        Replace the frames, ``board.yaml`` and ``truth.yaml`` of a previous rendering in ``out_dir``.

    Returns
    -------
    RenderSummary
        Views written and the measured corner detection error (also in ``truth.yaml``).

    Notes
    -----
    ``truth.yaml`` is written last, so its presence marks a complete data set.
    """
    out_dir = Path(out_dir)
    if image_format not in _IMAGE_FORMATS:
        raise BoardError(f"image_format must be one of {', '.join(_IMAGE_FORMATS)}, got {image_format!r}")
    if isinstance(quality, bool) or not isinstance(quality, int) or not 1 <= quality <= 100:
        raise BoardError(f"quality must be an integer from 1 to 100, got {quality!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BoardError(f"seed must be a non-negative integer, got {seed!r}")
    _check_render_options(noise_sigma, blur_sigma, supersample)
    fraction = (
        default_min_visible_fraction(board) if min_visible_fraction is None else float(min_visible_fraction)
    )
    poses = sample_board_poses(
        rig,
        board,
        n_poses,
        np.random.default_rng([seed, 0]),
        max_tilt_deg=max_tilt_deg,
        min_visible_fraction=fraction,
    )
    _prepare_out_dir(out_dir, rig, overwrite)
    save_board(board, out_dir / "board.yaml")

    views: dict[str, list[int]] = {name: [] for name in rig.names}
    errors: dict[str, list[np.ndarray]] = {name: [] for name in rig.names}
    detected_views = dict.fromkeys(rig.names, 0)
    bytes_written = (out_dir / "board.yaml").stat().st_size
    jobs = list(itertools.product(range(len(rig)), range(n_poses)))
    for camera_index, pose_index in progress(jobs, total=len(jobs), description="rendering board views"):
        camera = rig.cameras[camera_index]
        image = render_view(
            camera,
            board,
            poses[pose_index],
            np.random.default_rng([seed, 1, camera_index, pose_index]),
            noise_sigma=noise_sigma,
            blur_sigma=blur_sigma,
            invert=invert,
            mirror=mirror,
            supersample=supersample,
            min_visible_fraction=fraction,
        )
        if image is None:
            continue
        encoded = _encode(image, image_format, quality)
        atomic_write_bytes(out_dir / camera.name / f"{pose_index:06d}.{image_format}", encoded)
        bytes_written += len(encoded)
        views[camera.name].append(pose_index)
        view_errors = _corner_errors(board, camera, poses[pose_index], encoded, invert, mirror)
        if view_errors.size:
            detected_views[camera.name] += 1
            errors[camera.name].append(view_errors)

    distances = {
        name: np.linalg.norm(np.concatenate(e or [np.zeros((0, 2))]), axis=1) for name, e in errors.items()
    }
    everything = np.concatenate(list(distances.values()))
    summary = RenderSummary(
        out_dir=out_dir,
        n_poses=n_poses,
        views=views,
        detected_views=detected_views,
        corner_noise_rms_px=_rms(everything),
        corner_error_median_px=float(np.median(everything)) if everything.size else math.nan,
        corner_count=int(everything.size),
        per_camera_rms_px={name: _rms(values) for name, values in distances.items()},
    )
    truth = _truth_document(
        summary,
        rig,
        poses,
        everything,
        distances,
        rig_source,
        seed,
        render={
            "noise_sigma": float(noise_sigma),
            "blur_sigma": float(blur_sigma),
            "image_format": image_format,
            "quality": quality if image_format == "jpg" else None,
            "supersample": supersample,
            "invert": invert,
            "mirror": mirror,
            "min_visible_fraction": fraction,
            "max_tilt_deg": float(max_tilt_deg),
            "max_view_angle_deg": MAX_VIEW_ANGLE_DEG,
        },
    )
    text = yaml.safe_dump(truth, sort_keys=False, default_flow_style=None, width=120)
    atomic_write_text(out_dir / "truth.yaml", text)
    bytes_written += len(text.encode("utf-8"))
    total_views = sum(len(indices) for indices in views.values())
    log.info(
        "rendered %d views of %d poses into %s; corners found in %d views, detection error RMS %.3f px",
        total_views,
        n_poses,
        out_dir,
        sum(detected_views.values()),
        summary.corner_noise_rms_px,
    )
    return dataclasses.replace(summary, bytes_written=bytes_written)


def _rms(distances: np.ndarray) -> float:
    return float(np.sqrt(np.mean(distances**2))) if distances.size else math.nan


def _truth_document(
    summary: RenderSummary,
    rig: Rig,
    poses: np.ndarray,
    everything: np.ndarray,
    distances: dict[str, np.ndarray],
    rig_source: str | None,
    seed: int,
    render: dict,
) -> dict:
    def rounded(value: float) -> float | None:
        return None if math.isnan(value) else round(value, 4)

    seen_by = {
        index: [name for name in rig.names if index in summary.views[name]] for index in range(len(poses))
    }
    return {
        "rig": rig_source,
        "board": "board.yaml",
        "seed": seed,
        "units": "m",
        "render": render,
        "corner_noise_rms_px": rounded(summary.corner_noise_rms_px),
        "corner_detection": {
            "definition": "detected (mvcap.calibration.board.detect_corners on the written image) minus true corner "
            "(Camera.project of the board->world corners): RMS and quantiles of the 2D distance, px",
            "corners": summary.corner_count,
            "rms_px": rounded(summary.corner_noise_rms_px),
            "median_px": rounded(summary.corner_error_median_px),
            "p95_px": rounded(float(np.quantile(everything, 0.95))) if everything.size else None,
            "max_px": rounded(float(everything.max())) if everything.size else None,
            "per_camera": {
                name: {
                    "views": len(summary.views[name]),
                    "views_detected": summary.detected_views[name],
                    "corners": int(distances[name].size),
                    "rms_px": rounded(summary.per_camera_rms_px[name]),
                }
                for name in rig.names
            },
        },
        "poses": [
            {"index": index, "cameras": seen_by[index], "board_to_world": poses[index].tolist()}
            for index in range(len(poses))
        ],
    }
