"""Synthetic calibration-board images as a camera sees them (:func:`render_view`).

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

References
----------
M. Pharr, W. Jakob, G. Humphreys, "Physically Based Rendering", 3rd ed., ch. 7 (sampling and
reconstruction: supersampled box-filter pixel integration).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from mvcap.calibration.board import Board, BoardError
from mvcap.geometry.camera import Camera
from mvcap.sim.board_views import (
    MAX_VIEW_ANGLE_DEG,
    _board_to_camera,
    _check_pose,
    default_min_visible_fraction,
    visible_corners,
)

__all__ = ["BoardTexture", "board_texture", "matched_pixels_per_square", "pixel_corner_rays", "render_view"]

# Subsamples processed per block: bounds the temporary memory of one render (~40 bytes a sample).
_BLOCK_SAMPLES = 1 << 21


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


