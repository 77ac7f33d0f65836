"""Synthetic camera images of a hand: shaded capsules and spheres over a smooth background.

The images exist for looking at a simulated session (Foxglove, video export) and for exercising the
image path of the pipeline; the simulated 2D keypoints come from the detection model in
:mod:`mvcap.sim.detections`, not from these pixels. Everything is projected with :meth:`Camera.project`,
lens distortion included, so the drawing agrees with the keypoints to within the drawing's
sub-pixel rounding: each bone is drawn as a polyline through distorted projections of points along it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mvcap.geometry.camera import Camera

__all__ = ["SKIN_BGR", "encode_jpeg", "make_background", "render_image"]

#: Base skin colour (OpenCV channel order blue, green, red).
SKIN_BGR = np.array([150.0, 178.0, 224.0])

# Capsule radii (m) of each finger's three segments for the default adult hand, thumb first: about
# half the finger widths at the proximal, middle and distal phalanx.
_SEGMENT_RADII = np.array(
    [
        [0.0110, 0.0095, 0.0085],
        [0.0090, 0.0082, 0.0075],
        [0.0092, 0.0084, 0.0076],
        [0.0088, 0.0080, 0.0072],
        [0.0078, 0.0070, 0.0064],
    ]
)
_PALM_EDGE_RADIUS = 0.010
_FOREARM_RADIUS = 0.026
_FOREARM_LENGTH = 0.07
_PALM_FAN = np.array([[0, 1, 5], [0, 5, 9], [0, 9, 13], [0, 13, 17]])
_PALM_OUTLINE = np.array([0, 1, 5, 9, 13, 17])
_SAMPLES_PER_BONE = 5
_SHIFT = 4  # cv2 drawing with 4 fractional bits: coordinates in 1/16 pixel
_LIGHT_DIRECTION_PX = np.array([-0.45, -0.89])  # highlights towards the upper left of the image


def make_background(camera: Camera, rng: np.random.Generator) -> np.ndarray:
    """A smooth, lightly textured backdrop: a wall-to-table gradient with a soft vignette.

    Parameters
    ----------
    camera : Camera
        Gives the image size.
    rng : numpy.random.Generator
        Draws the tint and the low-frequency texture.

    Returns
    -------
    image : array, shape (H, W, 3), uint8
        BGR image. Only low spatial frequencies, so JPEG spends few bytes on it.
    """
    width, height = camera.image_size
    rows = np.linspace(0.0, 1.0, height)[:, None, None]
    # Darker than the skin, as in rigs that light the hand (a near, lit hand against a far backdrop).
    top = np.array([118.0, 114.0, 108.0]) + rng.uniform(-10.0, 10.0, size=3)
    bottom = np.array([66.0, 74.0, 84.0]) + rng.uniform(-10.0, 10.0, size=3)
    image = top + (bottom - top) * rows**1.5
    # Texture: a coarse random grid blown up with bicubic interpolation (features ~1/8 of the width).
    coarse = rng.normal(0.0, 1.0, size=(6, 10)).astype(np.float32)
    texture = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:height, 0:width]
    radius2 = ((xx - width / 2) / (width / 2)) ** 2 + ((yy - height / 2) / (height / 2)) ** 2
    vignette = 1.0 - 0.12 * radius2
    image = (image + 4.0 * texture[..., None]) * vignette[..., None]
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _bone_table(keypoints3d: np.ndarray, radius_scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsules of the hand as (start points, end points, radii): shapes (B, 3), (B, 3), (B,)."""
    chains = np.concatenate([[1], [5, 9, 13, 17]])  # first keypoint of each finger's moving chain
    starts, ends, radii = [], [], []
    for finger, base in enumerate(chains):
        joints = [base, base + 1, base + 2, base + 3]
        for segment in range(3):
            starts.append(keypoints3d[joints[segment]])
            ends.append(keypoints3d[joints[segment + 1]])
            radii.append(_SEGMENT_RADII[finger, segment] * radius_scale)
    outline = _PALM_OUTLINE
    for a, b in zip(outline, np.roll(outline, -1), strict=True):
        starts.append(keypoints3d[a])
        ends.append(keypoints3d[b])
        radii.append(_PALM_EDGE_RADIUS * radius_scale)
    axis = keypoints3d[9] - keypoints3d[0]
    axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
    starts.append(keypoints3d[0] - _FOREARM_LENGTH * radius_scale * axis)
    ends.append(keypoints3d[0] + 0.01 * radius_scale * axis)
    radii.append(_FOREARM_RADIUS * radius_scale)
    return np.array(starts), np.array(ends), np.array(radii)


def _fixed(points: np.ndarray) -> np.ndarray:
    """Pixel coordinates, shape (N, 2), as cv2 fixed-point integers, shape (N, 1, 2)."""
    return np.rint(points * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def _shade(factor: float) -> tuple[float, float, float]:
    colour = np.clip(SKIN_BGR * factor, 0, 255)
    return (float(colour[0]), float(colour[1]), float(colour[2]))


def render_image(
    camera: Camera,
    keypoints3d: np.ndarray,
    *,
    background: np.ndarray | None = None,
    radius_scale: float = 1.0,
) -> np.ndarray:
    """Draw the hand as seen by ``camera``: shaded capsules in painter's order over a background.

    Parameters
    ----------
    camera : Camera
        The recording camera; the image has its size and its lens distortion.
    keypoints3d : array, shape (21, 3)
        World keypoints (m) in :data:`mvcap.hand.model.KEYPOINT_NAMES` order, at this camera's capture time.
    background : array, shape (H, W, 3), uint8, optional
        Backdrop (see :func:`make_background`); plain mid grey when omitted. Not modified.
    radius_scale : float
        Multiplies the capsule radii (use the hand's scale).

    Returns
    -------
    image : array, shape (H, W, 3), uint8
        BGR image.

    Notes
    -----
    Primitives (palm polygon, phalanx capsules, palm-edge capsules, a forearm stub) are sorted by
    their mean depth and drawn far to near. Brightness falls with depth across the hand's depth
    range, the palm polygon is Lambert-shaded by its normal, and each capsule gets a narrower,
    lighter core offset towards the light for a cylindrical look.
    """
    image = _canvas(camera, background)
    keypoints3d = np.asarray(keypoints3d, dtype=np.float64)
    bones = _project_bones(camera, keypoints3d, radius_scale)
    palm = _project_palm(camera, keypoints3d)
    all_depths = np.concatenate([bones.sample_depths.ravel(), [palm.depth]])
    valid_depths = all_depths[all_depths > 0]
    if valid_depths.size == 0:
        return image
    near, far = float(valid_depths.min()), float(valid_depths.max())
    span = max(far - near, 1e-6)

    def depth_factor(depth: float) -> float:
        return 1.05 - 0.35 * (depth - near) / span

    # Index -1 is the palm polygon; drawn far to near.
    order = sorted([*range(len(bones.radii)), -1], key=lambda i: -(palm.depth if i < 0 else bones.depths[i]))
    for index in order:
        if index < 0:
            if palm.depth <= 0 or not np.all(np.isfinite(palm.pixels)):
                continue
            colour = _shade(depth_factor(palm.depth) * (0.55 + 0.45 * palm.cosine) * 0.97)
            cv2.fillPoly(image, [_fixed(palm.pixels)], colour, cv2.LINE_AA, _SHIFT)
            continue
        pixels = bones.sample_pixels[index]
        depths = bones.sample_depths[index]
        if np.any(depths <= 0.01) or not np.all(np.isfinite(pixels)):
            continue
        depth = float(bones.depths[index])
        _draw_capsule(image, pixels, float(camera.K[0, 0]) * bones.radii[index] / depth, depth_factor(depth))
    return image


def _canvas(camera: Camera, background: np.ndarray | None) -> np.ndarray:
    """A copy of ``background`` (checked against the camera's image size), or plain mid grey: (H, W, 3) uint8."""
    width, height = camera.image_size
    if background is None:
        return np.full((height, width, 3), 128, dtype=np.uint8)
    if background.shape != (height, width, 3):
        raise ValueError(f"background must have shape {(height, width, 3)}, got {background.shape}")
    return background.copy()


@dataclass(frozen=True, eq=False)
class _Bones:
    """The hand's capsules as a camera sees them, B capsules sampled at S points along each.

    Attributes
    ----------
    radii : array, shape (B,)
        Capsule radii (m).
    sample_depths : array, shape (B, S)
        Camera-frame depth of each sample point (m).
    sample_pixels : array, shape (B, S, 2)
        Distorted projections of the sample points; NaN behind the camera.
    depths : array, shape (B,)
        Mean sample depth of each capsule (the painter's order).
    """

    radii: np.ndarray
    sample_depths: np.ndarray
    sample_pixels: np.ndarray
    depths: np.ndarray


def _project_bones(camera: Camera, keypoints3d: np.ndarray, radius_scale: float) -> _Bones:
    starts, ends, radii = _bone_table(keypoints3d, radius_scale)
    fractions = np.linspace(0.0, 1.0, _SAMPLES_PER_BONE)[None, :, None]
    samples = starts[:, None, :] + fractions * (ends - starts)[:, None, :]  # (B, S, 3)
    sample_depths = camera.world_to_camera(samples)[..., 2]
    sample_pixels = camera.project(samples)  # (B, S, 2), NaN behind the camera
    return _Bones(radii, sample_depths, sample_pixels, sample_depths.mean(axis=1))


@dataclass(frozen=True, eq=False)
class _Palm:
    """The palm polygon as a camera sees it.

    Attributes
    ----------
    pixels : array, shape (N, 2)
        Distorted projection of the densely sampled palm outline.
    depth : float
        Mean camera-frame depth of the palm keypoints (m).
    cosine : float
        ``|cos|`` of the angle between the palm normal and the direction to the camera (Lambert shading).
    """

    pixels: np.ndarray
    depth: float
    cosine: float


def _project_palm(camera: Camera, keypoints3d: np.ndarray) -> _Palm:
    fractions = np.linspace(0.0, 1.0, _SAMPLES_PER_BONE)[None, :, None]
    palm = keypoints3d[_PALM_OUTLINE]
    palm_ring = palm[:, None, :] + fractions * (np.roll(palm, -1, axis=0) - palm)[:, None, :]
    palm_ring = palm_ring[:, :-1].reshape(-1, 3)  # outline sampled densely, to follow the distortion
    palm_pixels = camera.project(palm_ring)
    palm_depth = float(camera.world_to_camera(palm).mean(axis=0)[2])
    triangles = keypoints3d[_PALM_FAN]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]).sum(axis=0)
    view = camera.center - palm.mean(axis=0)
    cosine = abs(float(normals @ view)) / max(float(np.linalg.norm(normals) * np.linalg.norm(view)), 1e-12)
    return _Palm(palm_pixels, palm_depth, cosine)


def _draw_capsule(image: np.ndarray, pixels: np.ndarray, radius_px: float, factor: float) -> None:
    """Draw one capsule through ``pixels`` (S, 2) into ``image``: a shaded body and a lighter core."""
    thickness = max(1, round(2 * radius_px))
    cv2.polylines(image, [_fixed(pixels)], False, _shade(0.82 * factor), thickness, cv2.LINE_AA, _SHIFT)
    for end in (0, -1):
        cv2.circle(
            image,
            tuple(_fixed(pixels[end])[0, 0]),
            round(radius_px * (1 << _SHIFT)),
            _shade(0.82 * factor),
            -1,
            cv2.LINE_AA,
            _SHIFT,
        )
    core = max(1, round(0.9 * radius_px))
    core_pixels = pixels + 0.35 * radius_px * _LIGHT_DIRECTION_PX
    cv2.polylines(image, [_fixed(core_pixels)], False, _shade(1.0 * factor), core, cv2.LINE_AA, _SHIFT)


def encode_jpeg(image: np.ndarray, quality: int = 60) -> bytes:
    """Compress an image to JPEG bytes (baseline, 4:2:0 chroma, optimised Huffman tables).

    Parameters
    ----------
    image : array, shape (H, W, 3) BGR or (H, W) grey, uint8
    quality : int
        JPEG quality, 1..100.

    Returns
    -------
    bytes
        The JPEG file; the encoder is deterministic (same image and quality, same bytes).

    Notes
    -----
    Baseline JPEG spends at least 2 bits on every 8 x 8 block of every channel, so a blank 1280 x 720
    colour image already costs about 5.4 kB; the smooth backdrop adds little to that floor. Those
    near-constant bit patterns compress well again in the session file's zstd chunks (the 1440
    images of the sample session, 9.2 kB each as JPEG, take about 5.6 MB in the file).
    """
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    ok, buffer = cv2.imencode(
        ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_OPTIMIZE, 1]
    )
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return buffer.tobytes()
