"""Simulated 2D detections: what a 21-keypoint hand detector on each camera reports (:func:`simulate_detections`).

Per camera and frame: a capture time (nominal frame time, a fixed per-camera offset and Gaussian jitter,
:func:`nominal_times_ns`), the hand at that time (:func:`capture_keypoints`), distorted projections,
Gaussian noise, three kinds of gross outlier, self-occlusion by the palm (:func:`palm_occlusion`),
out-of-view points, random dropout and scores; with the truth behind every reported point
(:class:`Detections`).

Time base: frame ``f`` is nominally captured at ``EPOCH_NS + (f + 1/2) / fps`` seconds (so no capture
time precedes the rig message at ``EPOCH_NS``); each camera adds a fixed offset and Gaussian jitter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvcap.geometry.camera import Rig
from mvcap.hand.model import N_KEYPOINTS
from mvcap.sim.config import _JITTER_CLIP_SIGMAS, SimulationConfig, SimulationError

__all__ = [
    "EPOCH_NS",
    "Detections",
    "capture_keypoints",
    "nominal_times_ns",
    "palm_occlusion",
    "simulate_detections",
]

#: Session clock origin (ns since the Unix epoch): 2023-11-14T22:13:20Z. The rig is logged at this time.
EPOCH_NS = 1_700_000_000 * 1_000_000_000

# Detection model.
_GROSS_MIN_PX = 10.0  # an outlier lands at least this far (and at least 5 sigma) from the true point
_BOX_MARGIN = 0.15  # wrong-location outliers: the hand's image bounding box grown by 15 % each side
_OCCLUSION_MARGIN_M = 0.005  # a palm crossing within 5 mm of the keypoint itself does not hide it
_NEAR_OCCLUSION_M = 0.01  # scores drop for rays passing within ~1 cm of the palm's edge

# Per keypoint, the same keypoint of the two neighbouring fingers (thumb and pinky have only one, so
# it appears twice); -1 for the wrist, which has no neighbour to be confused with. Shape (21, 2).
_NEIGHBOUR_FINGERS = np.array([[1, 1], [0, 2], [1, 3], [2, 4], [3, 3]])
_NEIGHBOURS = np.full((N_KEYPOINTS, 2), -1)
_NEIGHBOURS[1:] = (1 + 4 * _NEIGHBOUR_FINGERS[:, None, :] + np.arange(4)[None, :, None]).reshape(20, 2)
_PALM_FAN = np.array([[0, 1, 5], [0, 5, 9], [0, 9, 13], [0, 13, 17]])


@dataclass(frozen=True, eq=False)
class Detections:
    """Simulated 2D detections of every camera and frame, with their truth.

    Attributes
    ----------
    points : array, shape (C, F, 21, 2)
        Reported keypoints, pixels of the distorted image; NaN where not detected.
    scores : array, shape (C, F, 21)
        Detector confidence in (0, 1]; NaN where not detected.
    true_points : array, shape (C, F, 21, 2)
        Noise-free projections of the hand at each camera's capture time; NaN behind the camera.
    outlier : array of bool, shape (C, F, 21)
        Detected keypoints that are gross outliers.
    occluded : array of bool, shape (C, F, 21)
        Keypoints hidden behind the palm from that camera (geometric truth; removed from ``points``
        only when the configuration enables occlusion).
    times_ns : array of int64, shape (C, F)
        Capture time of each camera's frame, ns since the Unix epoch.
    """

    points: np.ndarray
    scores: np.ndarray
    true_points: np.ndarray
    outlier: np.ndarray
    occluded: np.ndarray
    times_ns: np.ndarray

    @property
    def detected(self) -> np.ndarray:
        """Whether each keypoint was reported, shape (C, F, 21)."""
        return np.isfinite(self.points[..., 0])


def nominal_times_ns(n_frames: int, fps: float) -> np.ndarray:
    """Nominal capture time of each frame, ``EPOCH_NS + (f + 1/2) / fps`` in ns: shape (F,) int64."""
    return EPOCH_NS + np.rint((np.arange(n_frames) + 0.5) * (1e9 / fps)).astype(np.int64)


def capture_keypoints(
    keypoints3d: np.ndarray, times_ns: np.ndarray, fps: float, continuous: np.ndarray | None = None
) -> np.ndarray:
    """Where the keypoints were when each camera captured each frame.

    Parameters
    ----------
    keypoints3d : array, shape (F, 21, 3)
        World keypoints at the nominal frame times.
    times_ns : array of int64, shape (C, F)
        Capture times, within a quarter period of :func:`nominal_times_ns`.
    fps : float
        Nominal frame rate.
    continuous : array of bool, shape (F - 1,), optional
        Whether the motion from frame f to f + 1 is physical (see :func:`~mvcap.sim.motion.motion_continuity`); all
        True by default.

    Returns
    -------
    keypoints : array, shape (C, F, 21, 3)
        Keypoints linearly interpolated towards the next frame (capture after the nominal time) or the
        previous one (before); held at the ends of the sequence and across discontinuous steps, where
        the capture shows the frame's own pose (the hard case jumps between frames, it does not move).
        Over a few milliseconds of smooth motion the linear interpolation is exact to well below a
        micrometre.
    """
    keypoints3d = np.asarray(keypoints3d, dtype=np.float64)
    n_frames = keypoints3d.shape[0]
    offsets = (np.asarray(times_ns, dtype=np.int64) - nominal_times_ns(n_frames, fps)[None]) * (fps / 1e9)
    step = np.diff(keypoints3d, axis=0)  # (F - 1, 21, 3)
    if continuous is not None:
        continuous = np.asarray(continuous, dtype=bool)
        if continuous.shape != (max(n_frames - 1, 0),):
            raise ValueError(f"continuous must have shape ({n_frames - 1},), got {continuous.shape}")
        step = np.where(continuous[:, None, None], step, 0.0)
    zero = np.zeros((1, *keypoints3d.shape[1:]))
    forward = np.concatenate([step, zero])
    backward = np.concatenate([zero, step])
    velocity = np.where((offsets >= 0)[..., None, None], forward[None], backward[None])
    return keypoints3d[None] + offsets[..., None, None] * velocity


def _distance_to_triangle(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance from points in a triangle's plane to the triangle (0 inside): shapes (..., 3) -> (...)."""
    e1, e2, w = b - a, c - a, points - a
    d11, d12, d22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    w1, w2 = (w * e1).sum(-1), (w * e2).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        determinant = d11 * d22 - d12 * d12
        u = (d22 * w1 - d12 * w2) / determinant
        v = (d11 * w2 - d12 * w1) / determinant
    inside = (u >= 0) & (v >= 0) & (u + v <= 1)
    edge_distances = []
    for start, end in ((a, b), (b, c), (c, a)):
        edge = end - start
        with np.errstate(divide="ignore", invalid="ignore"):
            along = np.clip(((points - start) * edge).sum(-1) / (edge * edge).sum(-1), 0.0, 1.0)
        edge_distances.append(np.linalg.norm(points - (start + along[..., None] * edge), axis=-1))
    return np.where(inside, 0.0, np.minimum.reduce(edge_distances))


def palm_occlusion(
    camera_centers: np.ndarray, keypoints3d: np.ndarray, block_frames: int = 1024
) -> tuple[np.ndarray, np.ndarray]:
    """Which keypoints each camera sees through the palm, and by how much the view ray clears it.

    The palm is the fan of triangles wrist-thumb_cmc-index_mcp, wrist-index_mcp-middle_mcp,
    wrist-middle_mcp-ring_mcp and wrist-ring_mcp-pinky_mcp (the polygon of the palm keypoints). A
    keypoint is occluded when the segment from the camera centre to it crosses a palm triangle more
    than 5 mm before the keypoint (keypoints on the palm's own outline never hide themselves).

    Parameters
    ----------
    camera_centers : array, shape (C, 3)
        Camera centres, world frame (m).
    keypoints3d : array, shape (F, 21, 3) or (C, F, 21, 3)
        World keypoints, shared by the cameras or per camera (capture times differ).
    block_frames : int
        Frames processed at once (bounds the memory of the vectorised test).

    Returns
    -------
    occluded : array of bool, shape (C, F, 21)
    clearance : array, shape (C, F, 21)
        Distance (m) between the palm and the point where the view ray crosses the plane of the nearest
        palm triangle before the keypoint: 0 when occluded, ``inf`` when the ray crosses no palm plane
        in front of the keypoint.

    References
    ----------
    T. Moeller and B. Trumbore, "Fast, minimum storage ray-triangle intersection", J. Graphics Tools
    2(1), 1997 (the ray-plane parameter); here extended to the in-plane distance to the triangle.
    """
    centers = np.asarray(camera_centers, dtype=np.float64)
    keypoints3d = np.asarray(keypoints3d, dtype=np.float64)
    n_cameras = centers.shape[0]
    if keypoints3d.ndim == 3:
        keypoints3d = np.broadcast_to(keypoints3d, (n_cameras, *keypoints3d.shape))
    n_frames = keypoints3d.shape[1]
    clearance = np.empty(keypoints3d.shape[:3])
    origin = centers[:, None, None, :]  # (C, 1, 1, 3)
    for first in range(0, n_frames, block_frames):
        block = keypoints3d[:, first : first + block_frames]  # (C, B, 21, 3)
        rays = block - origin
        lengths = np.linalg.norm(rays, axis=-1)  # (C, B, 21)
        triangles = block[:, :, _PALM_FAN]  # (C, B, 4, 3 vertices, 3)
        a, b, c = triangles[..., 0, :], triangles[..., 1, :], triangles[..., 2, :]  # (C, B, 4, 3)
        normals = np.cross(b - a, c - a)
        numerator = np.einsum("cbtk,cbtk->cbt", normals, a - origin)  # (C, B, 4)
        denominator = np.einsum("cbtk,cbjk->cbjt", normals, rays)  # (C, B, 21, 4)
        with np.errstate(divide="ignore", invalid="ignore"):
            along = numerator[:, :, None, :] / denominator  # ray parameter of the plane crossing
        before_keypoint = along * lengths[..., None] < lengths[..., None] - _OCCLUSION_MARGIN_M
        in_front = np.isfinite(along) & (along > 0) & before_keypoint
        crossings = origin[..., None, :] + np.where(in_front, along, 0.0)[..., None] * rays[..., None, :]
        distances = _distance_to_triangle(crossings, a[:, :, None], b[:, :, None], c[:, :, None])
        clearance[:, first : first + block_frames] = np.where(in_front, distances, np.inf).min(axis=-1)
    return clearance <= 0.0, clearance


def _gross_outliers(
    true_points: np.ndarray,
    in_view: np.ndarray,
    kind: np.ndarray,
    neighbour_choice: np.ndarray,
    uniform: np.ndarray,
    fallback: np.ndarray,
    min_distance_px: float,
) -> np.ndarray:
    """Where each keypoint would land if it were a gross outlier: shape (C, F, 21, 2).

    Three kinds, by ``kind`` (C, F, 21) in {0, 1, 2}: 0 a random point in the hand's image bounding box
    grown by 15 % on each side; 1 the same keypoint of a neighbouring finger (``neighbour_choice``
    picks which neighbour; the wrist has none); 2 the keypoint mirrored across the hand's image axis
    (the line through the wrist and middle-finger MCP projections), i.e. the detector jumped to the
    other side of the hand. A candidate closer than ``min_distance_px`` to the true point (a mirrored
    point near the axis, a wrist "swap") is replaced by a point ``min_distance_px`` plus up to half the
    box diagonal away, in a direction within 60 deg of the way to the box centre (so it stays near
    the hand and mostly inside the image). ``uniform`` and ``fallback`` are uniform draws, shapes
    (C, F, 21, 2).
    """
    masked = np.where(in_view[..., None], true_points, np.nan)
    low = np.where(in_view[..., None], true_points, np.inf).min(axis=2)  # (C, F, 2)
    high = np.where(in_view[..., None], true_points, -np.inf).max(axis=2)
    seen = in_view.any(axis=2)[..., None]
    low, high = np.where(seen, low, 0.0), np.where(seen, high, 0.0)
    size = high - low
    box_low, box_size = low - _BOX_MARGIN * size, (1 + 2 * _BOX_MARGIN) * size
    wrong_location = box_low[:, :, None] + uniform * box_size[:, :, None]

    neighbours = _NEIGHBOURS[np.arange(N_KEYPOINTS), neighbour_choice]  # (C, F, 21)
    swapped = np.take_along_axis(masked, np.maximum(neighbours, 0)[..., None], axis=2)
    swapped = np.where((neighbours >= 0)[..., None], swapped, np.nan)

    wrist, middle_mcp = masked[:, :, 0:1], masked[:, :, 9:10]
    axis = middle_mcp - wrist
    with np.errstate(divide="ignore", invalid="ignore"):
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    relative = masked - wrist
    mirrored = wrist + 2 * (relative * axis).sum(-1, keepdims=True) * axis - relative

    candidates = np.select([kind[..., None] == 0, kind[..., None] == 1], [wrong_location, swapped], mirrored)
    too_close = ~(np.linalg.norm(candidates - true_points, axis=-1) >= min_distance_px)  # NaN counts as close
    centre = (low + size / 2)[:, :, None]
    towards = centre - true_points
    heading = np.arctan2(towards[..., 1], towards[..., 0]) + np.deg2rad(120.0) * (fallback[..., 0] - 0.5)
    radius = min_distance_px + fallback[..., 1] * 0.5 * np.linalg.norm(size, axis=-1)[:, :, None]
    pushed = true_points + radius[..., None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return np.where(too_close[..., None], pushed, candidates)


def simulate_detections(
    rig: Rig,
    keypoints3d: np.ndarray,
    config: SimulationConfig,
    rng: np.random.Generator,
    *,
    continuous: np.ndarray | None = None,
) -> Detections:
    """What a 21-keypoint hand detector on each camera would report, with the truth behind it.

    Per camera and frame: the capture time is the nominal frame time plus a fixed per-camera offset
    (uniform within +-``jitter_ms``) plus Gaussian jitter (sigma ``jitter_ms``, clipped at 3 sigma);
    the hand is interpolated to that time (:func:`capture_keypoints`) and projected with lens
    distortion. A keypoint is missing when it projects outside the image or behind the camera, when
    it is hidden behind the palm (:func:`palm_occlusion`, if ``config.occlusion``), or at random with
    probability ``config.dropout``. A detected keypoint is a gross outlier with probability
    ``config.outlier_fraction`` (one of three kinds, equally likely: see :func:`_gross_outliers`;
    at least ``max(10 px, 5 noise_px)`` from the truth before clipping to the image); every detected
    keypoint gets Gaussian noise of sigma ``config.noise_px`` on each axis and is clipped to the image.
    Scores: inliers ``1 - 0.35 Beta(2, 5)`` (mean 0.90), outliers ``1 - 0.6 Beta(2, 3)`` (mean 0.76;
    about one in eight scores above the inliers' median), both multiplied by
    ``1 - 0.5 exp(-clearance / 1 cm)`` so keypoints whose view ray grazes the palm score lower.

    Parameters
    ----------
    rig : Rig
        C cameras.
    keypoints3d : array, shape (F, 21, 3)
        World keypoints (m) at the nominal frame times.
    config : SimulationConfig
        Noise, outlier, dropout, occlusion, timing and frame-rate settings.
    rng : numpy.random.Generator
        Every draw has a fixed size given (C, F), so the result is a deterministic function of the
        generator state.
    continuous : array of bool, shape (F - 1,), optional
        Where the motion between consecutive frames is physical
        (:func:`~mvcap.sim.motion.motion_continuity`); the hand is interpolated to the capture time only
        there. All True by default.

    Returns
    -------
    Detections
    """
    keypoints3d = np.asarray(keypoints3d, dtype=np.float64)
    if keypoints3d.ndim != 3 or keypoints3d.shape[1:] != (N_KEYPOINTS, 3):
        raise SimulationError(f"keypoints3d must have shape (F, {N_KEYPOINTS}, 3), got {keypoints3d.shape}")
    n_frames = keypoints3d.shape[0]
    draws = _DetectorDraws.draw(rng, (len(rig), n_frames, N_KEYPOINTS), config)
    times_ns = nominal_times_ns(n_frames, config.fps)[None] + draws.time_errors_ns(config)
    capture = capture_keypoints(keypoints3d, times_ns, config.fps, continuous)
    true_points, limits, in_view = _project(rig, capture)
    occluded, clearance = palm_occlusion(rig.centers, capture)

    detected = in_view & ~draws.dropped
    if config.occlusion:
        detected &= ~occluded
    outlier = draws.outlier & detected
    points, scores = _reports(draws, true_points, limits, in_view, detected, outlier, clearance, config)
    return Detections(
        points=points,
        scores=scores,
        true_points=true_points,
        outlier=outlier,
        occluded=occluded,
        times_ns=times_ns,
    )


@dataclass(frozen=True, eq=False)
class _DetectorDraws:
    """Every random draw of :func:`simulate_detections`, C cameras x F frames x 21 keypoints.

    Attributes
    ----------
    offsets : array, shape (C,)
        Fixed capture-time offset of each camera (s), uniform within +-``jitter_ms``.
    jitter : array, shape (C, F)
        Capture-time jitter in standard deviations, clipped at 3.
    noise : array, shape (C, F, 21, 2)
        Gaussian pixel noise, already scaled by ``noise_px``.
    dropped, outlier : array of bool, shape (C, F, 21)
        Random dropout; gross outliers (before restricting them to detected keypoints).
    kind, neighbour_choice : array of int, shape (C, F, 21)
        Outlier kind in {0, 1, 2} and which neighbouring finger a swap takes (see :func:`_gross_outliers`).
    uniform, fallback : array, shape (C, F, 21, 2)
        Uniform draws placing the outliers.
    inlier_scores, outlier_scores : array, shape (C, F, 21)
        Scores before the grazing factor.
    """

    offsets: np.ndarray
    jitter: np.ndarray
    noise: np.ndarray
    dropped: np.ndarray
    outlier: np.ndarray
    kind: np.ndarray
    neighbour_choice: np.ndarray
    uniform: np.ndarray
    fallback: np.ndarray
    inlier_scores: np.ndarray
    outlier_scores: np.ndarray

    @classmethod
    def draw(
        cls, rng: np.random.Generator, shape: tuple[int, int, int], config: SimulationConfig
    ) -> _DetectorDraws:
        """Draw everything from ``rng`` in a fixed order and fixed sizes given ``shape`` = (C, F, 21)."""
        n_cameras, n_frames = shape[0], shape[1]
        jitter_s = config.jitter_ms * 1e-3
        offsets = rng.uniform(-1.0, 1.0, size=n_cameras) * jitter_s
        jitter = np.clip(rng.standard_normal((n_cameras, n_frames)), -_JITTER_CLIP_SIGMAS, _JITTER_CLIP_SIGMAS)
        noise = rng.standard_normal((*shape, 2)) * config.noise_px
        dropped = rng.random(shape) < config.dropout
        outlier = rng.random(shape) < config.outlier_fraction
        kind = rng.integers(0, 3, size=shape)
        neighbour_choice = rng.integers(0, 2, size=shape)
        uniform = rng.random((*shape, 2))
        fallback = rng.random((*shape, 2))
        inlier_scores = 1.0 - 0.35 * rng.beta(2.0, 5.0, size=shape)
        outlier_scores = 1.0 - 0.6 * rng.beta(2.0, 3.0, size=shape)
        return cls(
            offsets, jitter, noise, dropped, outlier, kind, neighbour_choice, uniform, fallback,
            inlier_scores, outlier_scores,
        )  # fmt: skip

    def time_errors_ns(self, config: SimulationConfig) -> np.ndarray:
        """Capture time minus nominal frame time (offset plus jitter), ns: shape (C, F) int64."""
        jitter_s = config.jitter_ms * 1e-3
        return np.rint((self.offsets[:, None] + self.jitter * jitter_s) * 1e9).astype(np.int64)


def _project(rig: Rig, capture: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distorted projections of the captured keypoints (C, F, 21, 3) in their cameras.

    Returns
    -------
    true_points : array, shape (C, F, 21, 2)
        Pixels; NaN behind the camera.
    limits : array, shape (C, 1, 1, 2)
        Largest pixel coordinates ``(W - 1, H - 1)`` of each camera.
    in_view : array of bool, shape (C, F, 21)
        Inside the image.
    """
    true_points = np.stack([camera.project(capture[index]) for index, camera in enumerate(rig.cameras)])
    limits = np.array([camera.image_size for camera in rig.cameras], dtype=np.float64)[:, None, None, :] - 1.0
    with np.errstate(invalid="ignore"):
        in_view = np.all((true_points >= 0.0) & (true_points <= limits), axis=-1)
    return true_points, limits, in_view


def _reports(
    draws: _DetectorDraws,
    true_points: np.ndarray,
    limits: np.ndarray,
    in_view: np.ndarray,
    detected: np.ndarray,
    outlier: np.ndarray,
    clearance: np.ndarray,
    config: SimulationConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The reported points (C, F, 21, 2) and scores (C, F, 21): outliers placed, noise added; NaN if missing."""
    min_distance_px = max(_GROSS_MIN_PX, 5.0 * config.noise_px)
    displaced = _gross_outliers(
        true_points, in_view, draws.kind, draws.neighbour_choice, draws.uniform, draws.fallback, min_distance_px
    )
    points = np.where(outlier[..., None], displaced, true_points) + draws.noise
    points = np.clip(points, 0.0, limits)
    points[~detected] = np.nan

    grazing = 1.0 - 0.5 * np.exp(-clearance / _NEAR_OCCLUSION_M)
    scores = np.where(outlier, draws.outlier_scores, draws.inlier_scores) * grazing
    scores = np.where(detected, np.clip(scores, 1e-3, 1.0), np.nan)
    return points, scores
