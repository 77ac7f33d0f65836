"""Simulated multi-camera hand-capture sessions with ground truth (``mvcap simulate``).

A session is simulated in four steps, each a pure function of numpy arrays and a seeded
``numpy.random.Generator``:

1. :func:`make_rig` - a calibrated rig of cameras on an arc around the hand workspace.
2. :func:`simulate_motion` - palm pose and the 20 joint angles per frame (smooth natural motion,
   grasps, pinches and the large inter-frame motion of Wu & Huang's hard case).
3. :func:`simulate_detections` - per-camera 2D keypoints as a 21-point hand detector would report
   them: distorted projections at each camera's own capture time, Gaussian noise, three kinds of
   gross outlier, self-occlusion by the palm, out-of-view points, random dropout and scores.
4. :func:`simulate_session` - writes everything (rig, keypoints, optional JPEG images, ground truth,
   detection truth, metadata) to an MCAP session file, frame by frame.

See ``docs/simulator.md`` for the models, the motion schedule and the sample-session command.

Time base: frame ``f`` is nominally captured at ``EPOCH_NS + (f + 1/2) / fps`` seconds (so no capture
time precedes the rig message at ``EPOCH_NS``); each camera adds a fixed offset and Gaussian jitter.

References
----------
Y. Wu and T. S. Huang, "Capturing articulated human hand motion: a divide-and-conquer approach",
Proc. IEEE ICCV 1999, pp. 606-611 (the hand model, its constraints, and the hard case of large
finger motion between consecutive frames starting from the all-zero hand state).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mvcap.errors import MvcapError
from mvcap.geometry.camera import Camera, Rig
from mvcap.hand.model import (
    FREE_JOINTS,
    JOINT_LIMITS,
    N_KEYPOINTS,
    HandModel,
    forward_kinematics,
)
from mvcap.progress import progress
from mvcap.sim.render import encode_jpeg, make_background, render_image

__all__ = [
    "EPOCH_NS",
    "HARD_STRETCH_FRAMES",
    "MOTION_KINDS",
    "WORKSPACE_CENTER",
    "Detections",
    "SimulationConfig",
    "SimulationError",
    "SimulationSummary",
    "capture_keypoints",
    "encode_jpeg",
    "make_rig",
    "motion_continuity",
    "motion_phases",
    "nominal_times_ns",
    "palm_occlusion",
    "render_image",
    "simulate_detections",
    "simulate_motion",
    "simulate_session",
]

log = logging.getLogger("mvcap.sim.simulate")

#: Session clock origin (ns since the Unix epoch): 2023-11-14T22:13:20Z. The rig is logged at this time.
EPOCH_NS = 1_700_000_000 * 1_000_000_000
#: Centre of the hand workspace in world coordinates (m): 25 cm above the table plane z = 0.
WORKSPACE_CENTER = np.array([0.0, 0.0, 0.25])
MOTION_KINDS = ("mixed", "smooth", "hard")
#: Frames of large inter-frame motion in each cycle of the "mixed" schedule (after the all-zero frame).
HARD_STRETCH_FRAMES = 20

# Limits of the 16 free joint angles (DIP coupled to PIP), radians, shape (16, 2).
_FREE_LIMITS = JOINT_LIMITS[FREE_JOINTS]
# Positions in the 16 free angles (thumb CMC flex, CMC abd, MCP, IP; then MCP flex, MCP abd, PIP of
# index..pinky): the MCP and PIP flexions of index..pinky, the abductions, and each angle's finger.
_FINGER_FLEXIONS = np.array([[4, 6], [7, 9], [10, 12], [13, 15]])
_ABDUCTIONS = np.array([1, 5, 8, 11, 14])
_FREE_OF_FINGER = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4])

# Palm orientation at rest: fingers up, the back of the hand towards +x. Palm-frame x -> world +z,
# y -> world -y, the dorsal normal z -> world +x (columns are the palm axes). Of the default 4-camera
# arc (azimuths about -202, -127, -53 and 22 deg), cam3 and cam2 then look at the back of the hand
# and cam0 and cam1 at the palm, so the rig sees both sides and the palm hides flexed fingers from some
# cameras.
_REST_PALM_ROTATION = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
# Palm motion bounds: rotation about the palm's own x (pronation/supination), y (wrist flexion) and z
# (radial/ulnar deviation) axes, and translation of the hand's centroid about the workspace centre.
_PALM_ROTATION_BOUNDS = np.deg2rad([75.0, 50.0, 40.0])
_PALM_TRANSLATION_BOUNDS = np.array([0.08, 0.06, 0.06])
_PALM_FREQUENCIES_HZ = (0.06, 0.25)
_FINGER_FREQUENCIES_HZ = (0.15, 0.6)

# Hard case: flexion steps between consecutive frames (index..pinky MCP and PIP always reach 40 deg;
# the thumb's shorter ranges cap its steps at what the joint's range allows).
_HARD_STEP_RANGE = np.deg2rad([40.0, 70.0])

# Detection model.
_GROSS_MIN_PX = 10.0  # an outlier lands at least this far (and at least 5 sigma) from the true point
_BOX_MARGIN = 0.15  # wrong-location outliers: the hand's image bounding box grown by 15 % each side
_OCCLUSION_MARGIN_M = 0.005  # a palm crossing within 5 mm of the keypoint itself does not hide it
_NEAR_OCCLUSION_M = 0.01  # scores drop for rays passing within ~1 cm of the palm's edge
_JITTER_CLIP_SIGMAS = 3.0

# Per keypoint, the same keypoint of the two neighbouring fingers (thumb and pinky have only one, so
# it appears twice); -1 for the wrist, which has no neighbour to be confused with. Shape (21, 2).
_NEIGHBOUR_FINGERS = np.array([[1, 1], [0, 2], [1, 3], [2, 4], [3, 3]])
_NEIGHBOURS = np.full((N_KEYPOINTS, 2), -1)
_NEIGHBOURS[1:] = (1 + 4 * _NEIGHBOUR_FINGERS[:, None, :] + np.arange(4)[None, :, None]).reshape(20, 2)
_PALM_FAN = np.array([[0, 1, 5], [0, 5, 9], [0, 9, 13], [0, 13, 17]])


class SimulationError(MvcapError, ValueError):
    """A simulation option is invalid; the message names the option and the problem."""


# --------------------------------------------------------------------------------------------------
# Configuration


def _flag(name: str) -> str:
    """The ``mvcap simulate`` command-line flag of a configuration field."""
    special = {"n_cameras": "--cameras", "n_frames": "--frames", "occlusion": "--no-occlusion"}
    return special.get(name, "--" + name.replace("_", "-"))


def _check_integer(name: str, value: object, minimum: int, maximum: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise SimulationError(f"{name} ({_flag(name)}) must be an integer, got {value!r}")
    if value < minimum or (maximum is not None and value > maximum):
        bound = f">= {minimum}" if maximum is None else f"in {minimum}..{maximum}"
        raise SimulationError(f"{name} ({_flag(name)}) must be {bound}, got {value}")


def _check_real(
    name: str, value: object, low: float, high: float, *, low_open: bool, high_open: bool
) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise SimulationError(f"{name} ({_flag(name)}) must be a number, got {value!r}")
    value = float(value)
    below = value <= low if low_open else value < low
    above = value >= high if high_open else value > high
    if not math.isfinite(value) or below or above:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise SimulationError(f"{name} ({_flag(name)}) must be in {interval}, got {value!r}")


@dataclass(frozen=True)
class SimulationConfig:
    """Options of a simulated session; validated on construction (bad values raise SimulationError).

    Parameters
    ----------
    n_cameras : int
        Cameras of the generated rig (ignored in favour of the rig's own when one is given, but must
        then match it), at least 2.
    n_frames : int
        Frames to simulate, at least 1.
    fps : float
        Nominal frame rate (Hz), in (0, 1000].
    seed : int
        Seed of every random draw (rig, motion, detections, image backgrounds), >= 0.
    noise_px : float
        Standard deviation (pixels) of the Gaussian noise on every detected keypoint, in [0, 50].
    outlier_fraction : float
        Probability that a detected keypoint is a gross outlier, in [0, 1).
    dropout : float
        Probability that a keypoint is missing at random (besides occlusion and leaving the image), in
        [0, 1).
    occlusion : bool
        Remove keypoints hidden behind the palm from each camera.
    jitter_ms : float
        Standard deviation (ms) of each capture's timing jitter (clipped at 3 sigma); each camera also
        has a fixed offset drawn uniformly within +-jitter_ms. Offset plus jitter must stay below a
        quarter frame period: ``4 jitter_ms < 250 / fps``.
    motion : {"mixed", "smooth", "hard"}
        Finger-motion programme (see :func:`simulate_motion`).
    images : bool
        Also render and store a JPEG image per camera and frame.
    image_quality : int
        JPEG quality, 1..100.
    hand_scale : float
        Size of the hand relative to the generic adult hand, in [0.5, 1.2] (larger hands can leave the
        view of the nearest camera of the generated rig).
    side : {"right", "left"}
        Which hand.
    """

    n_cameras: int = 4
    n_frames: int = 300
    fps: float = 30.0
    seed: int = 0
    noise_px: float = 1.0
    outlier_fraction: float = 0.05
    dropout: float = 0.02
    occlusion: bool = True
    jitter_ms: float = 2.0
    motion: str = "mixed"
    images: bool = False
    image_quality: int = 60
    hand_scale: float = 1.0
    side: str = "right"

    def __post_init__(self) -> None:
        _check_integer("n_cameras", self.n_cameras, 2)
        _check_integer("n_frames", self.n_frames, 1)
        _check_real("fps", self.fps, 0.0, 1000.0, low_open=True, high_open=False)
        _check_integer("seed", self.seed, 0)
        _check_real("noise_px", self.noise_px, 0.0, 50.0, low_open=False, high_open=False)
        _check_real("outlier_fraction", self.outlier_fraction, 0.0, 1.0, low_open=False, high_open=True)
        _check_real("dropout", self.dropout, 0.0, 1.0, low_open=False, high_open=True)
        _check_real("jitter_ms", self.jitter_ms, 0.0, 1000.0, low_open=False, high_open=False)
        _check_integer("image_quality", self.image_quality, 1, 100)
        _check_real("hand_scale", self.hand_scale, 0.5, 1.2, low_open=False, high_open=False)
        for name in ("occlusion", "images"):
            if not isinstance(getattr(self, name), bool):
                raise SimulationError(
                    f"{name} ({_flag(name)}) must be true or false, got {getattr(self, name)!r}"
                )
        if self.motion not in MOTION_KINDS:
            raise SimulationError(
                f"motion (--motion) must be one of {', '.join(MOTION_KINDS)}, got {self.motion!r}"
            )
        if self.side not in ("right", "left"):
            raise SimulationError(f"side (--side) must be 'right' or 'left', got {self.side!r}")
        # Canonical types, so equal configurations give equal JSON (30 and 30.0 fps alike).
        for name in ("n_cameras", "n_frames", "seed", "image_quality"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("fps", "noise_px", "outlier_fraction", "dropout", "jitter_ms", "hand_scale"):
            object.__setattr__(self, name, float(getattr(self, name)))
        quarter_period_ms = 250.0 / self.fps
        if (1.0 + _JITTER_CLIP_SIGMAS) * self.jitter_ms >= quarter_period_ms:
            raise SimulationError(
                f"jitter_ms (--jitter-ms) {self.jitter_ms:g} is too large for fps {self.fps:g}: offset plus"
                " 3-sigma jitter (4 x jitter_ms) must stay below a quarter frame period"
                f" ({quarter_period_ms:.3g} ms)"
            )

    @property
    def period_s(self) -> float:
        """Nominal frame period in seconds."""
        return 1.0 / self.fps

    def to_json(self) -> str:
        """The configuration as a JSON object with sorted keys (stored in the session metadata)."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


# --------------------------------------------------------------------------------------------------
# Rig


def _look_at(center: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target``, z up, shape (3, 3)."""
    forward = target - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    # Roll about the optical axis: the image x/y axes turn within the image plane.
    return np.stack([c * right + s * down, -s * right + c * down, forward])


def _distortion_is_monotonic(k1: float, k2: float, k3: float, corner_radius: float) -> bool:
    """Whether ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` rises steadily until it passes the image corner.

    A barrel lens whose radial mapping turns back before the image corner would map the corner to
    no ray at all (and make undistortion ill-posed), which no real lens does.
    """
    radius = np.linspace(0.0, 2.0, 2001)
    distorted = radius * (1 + k1 * radius**2 + k2 * radius**4 + k3 * radius**6)
    slope = np.gradient(distorted, radius)
    beyond_corner = np.nonzero(distorted >= 1.05 * corner_radius)[0]
    if beyond_corner.size == 0:
        return False
    return bool(np.all(slope[: beyond_corner[0] + 1] > 0.2))


def make_rig(n_cameras: int = 4, image_size: tuple[int, int] = (1280, 720), seed: int = 0) -> Rig:
    """A plausible calibrated rig of cameras on an arc around the hand workspace.

    Cameras stand 0.65-0.95 m from :data:`WORKSPACE_CENTER`, spread over azimuth on the ``-y`` side
    of the workspace (75 deg apart, or 360/N when more than four cameras would not fit), alternately
    low (about 18 deg elevation) and high (about 38 deg), each aimed at a point within 2 cm of the
    workspace centre with a small roll. Intrinsics: horizontal field of view 62-78 deg, square pixels
    to 0.2 %, principal point within 1.5 % of the image centre, barrel distortion ``k1`` in
    [-0.25, -0.10], ``k2`` in [0.00, 0.08], ``k3`` within 0.01 and tangential ``p1, p2`` within
    0.0015 (redrawn until the radial mapping stays monotonic out to the image corners).

    Parameters
    ----------
    n_cameras : int
        Number of cameras, at least 2; named ``cam0``, ``cam1``, ...
    image_size : tuple of int
        ``(width, height)`` of every camera in pixels.
    seed : int
        Everything is drawn from ``np.random.default_rng(seed)``: the same seed gives the same rig.

    Returns
    -------
    Rig
        World frame: z up, metres; cameras in the OpenCV convention ``x_cam = R x_world + t``.
    """
    _check_integer("n_cameras", n_cameras, 2)
    width, height = (int(v) for v in image_size)
    if width < 16 or height < 16 or not 0.25 <= height / width <= 1.0:
        raise SimulationError(
            f"image_size must be at least 16 x 16 pixels and no taller than wide (or 4:1), got {image_size!r}"
        )
    rng = np.random.default_rng(seed)
    n_cameras = int(n_cameras)
    spacing = min(75.0, 360.0 / n_cameras)
    cameras = []
    for index in range(n_cameras):
        azimuth = np.deg2rad(-90.0 + (index - (n_cameras - 1) / 2) * spacing + rng.uniform(-5.0, 5.0))
        elevation = np.deg2rad((18.0 if index % 2 == 0 else 38.0) + rng.uniform(-5.0, 5.0))
        distance = rng.uniform(0.65, 0.95)
        direction = np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        center = WORKSPACE_CENTER + distance * direction
        target = WORKSPACE_CENTER + rng.uniform(-0.02, 0.02, size=3)
        rotation = _look_at(center, target, roll=np.deg2rad(rng.uniform(-3.0, 3.0)))

        horizontal_fov = np.deg2rad(rng.uniform(62.0, 78.0))
        fx = width / 2 / np.tan(horizontal_fov / 2)
        fy = fx * (1 + rng.uniform(-0.002, 0.002))
        cx = width / 2 + rng.uniform(-0.015, 0.015) * width
        cy = height / 2 + rng.uniform(-0.015, 0.015) * height
        corner_radius = np.hypot(max(cx, width - cx) / fx, max(cy, height - cy) / fy)
        while True:
            k1, k2, k3 = rng.uniform(-0.25, -0.10), rng.uniform(0.0, 0.08), rng.uniform(-0.01, 0.01)
            if _distortion_is_monotonic(k1, k2, k3, corner_radius):
                break
        p1, p2 = rng.uniform(-0.0015, 0.0015, size=2)
        cameras.append(
            Camera(
                name=f"cam{index}",
                image_size=(width, height),
                K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                dist=np.array([k1, k2, p1, p2, k3]),
                R=rotation,
                t=-rotation @ center,
            )
        )
    return Rig(cameras)


# --------------------------------------------------------------------------------------------------
# Motion


def _smooth_signals(
    times: np.ndarray,
    n_channels: int,
    rng: np.random.Generator,
    band_hz: tuple[float, float],
    n_components: int = 3,
) -> np.ndarray:
    """Smooth random signals bounded by 1: per channel a weighted sum of sinusoids.

    Parameters
    ----------
    times : array, shape (F,)
        Sample times in seconds.
    n_channels : int
        Independent signals to draw.
    rng : numpy.random.Generator
        Draws frequencies (uniform in ``band_hz``), phases and weights; the number of draws does not
        depend on ``times``, so a longer sequence extends a shorter one.
    band_hz : tuple of float
        Frequency band (Hz).
    n_components : int
        Sinusoids per channel.

    Returns
    -------
    signals : array, shape (F, n_channels)
        Values in [-1, 1] (the weights sum to 1).
    """
    frequencies = rng.uniform(band_hz[0], band_hz[1], size=(n_components, n_channels))
    phases = rng.uniform(0.0, 2 * np.pi, size=(n_components, n_channels))
    weights = rng.uniform(0.5, 1.0, size=(n_components, n_channels))
    weights /= weights.sum(axis=0)
    waves = np.sin(2 * np.pi * frequencies[None] * times[:, None, None] + phases[None])
    return np.einsum("kc,fkc->fc", weights, waves)


def _natural_fingers(times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Natural, smooth finger motion as the 16 free joint angles, shape (F, 16), within the limits.

    Each finger's flexion level mixes a component shared by all fingers (the fingers' coupled
    "synergy") with its own; PIP follows MCP with some independence; fingers spread (abduct) together,
    less when flexed. Every angle is a fraction in [0, 1] of its joint's range, mapped into the limits,
    so no clipping is needed.
    """
    signals = 0.5 + 0.5 * _smooth_signals(times, 17, rng, _FINGER_FREQUENCIES_HZ)  # all in [0, 1]
    common, own, distal, spread, own_spread = (
        signals[:, :1],
        signals[:, 1:6],
        signals[:, 6:11],
        signals[:, 11:12],
        signals[:, 12:17],
    )
    level = 0.55 * common + 0.45 * own  # (F, 5) flexion level per finger
    fraction = np.empty((times.size, 16))
    fraction[:, 0] = 0.25 + 0.45 * level[:, 0]  # thumb CMC flexion
    fraction[:, 1] = 0.35 + 0.40 * own_spread[:, 0]  # thumb CMC abduction
    fraction[:, 2] = 0.10 + 0.50 * level[:, 0]  # thumb MCP
    fraction[:, 3] = 0.15 + 0.45 * (0.75 * level[:, 0] + 0.25 * distal[:, 0])  # thumb IP
    fraction[:, _FINGER_FLEXIONS[:, 0]] = 0.05 + 0.50 * level[:, 1:]
    fraction[:, _FINGER_FLEXIONS[:, 1]] = 0.05 + 0.50 * (0.75 * level[:, 1:] + 0.25 * distal[:, 1:])
    # Abduction in units of the +-15 deg limit: index, ring and pinky spread away from the middle finger
    # by up to 0.6 of the limit (less when flexed), the middle finger wanders by up to +-0.2.
    individual = 0.4 * own_spread[:, 1:] - 0.2
    abduction = 0.6 * spread * (1.0 - 0.6 * level[:, 1:]) * np.array([1.0, 0.0, 1.0, 1.0]) + individual
    fraction[:, _ABDUCTIONS[1:]] = 0.5 + 0.5 * abduction
    low, high = _FREE_LIMITS[:, 0], _FREE_LIMITS[:, 1]
    return low + fraction * (high - low)


def _hard_sequence(n_jumps: int, rng: np.random.Generator) -> np.ndarray:
    """The hard case: large finger motion between consecutive frames, starting after the all-zero state.

    Every frame, 3 to 5 fingers (chosen at random) move: each of their flexion joints steps by
    40-70 deg towards whichever end of its range is farther (an index..pinky MCP or PIP joint always
    has at least 45 deg of room, so its step is always 40-70 deg; the thumb's joints have shorter
    ranges and step by up to their room, at least 27.5 deg), and their abduction jumps to a uniformly
    drawn value within its limits.

    Parameters
    ----------
    n_jumps : int
        Frames after the all-zero frame.
    rng : numpy.random.Generator
        A fixed number of draws per frame.

    Returns
    -------
    free : array, shape (n_jumps, 16)
        Free joint angles (radians) of the frames after the all-zero frame.

    References
    ----------
    Wu & Huang 1999, experiments: the inverse-kinematics test starts from the zero state and moves
    several fingers by large flexion and abduction changes between two frames.
    """
    low, high = _FREE_LIMITS[:, 0], _FREE_LIMITS[:, 1]
    is_abduction = np.isin(np.arange(16), _ABDUCTIONS)
    state = np.zeros(16)
    sequence = np.empty((n_jumps, 16))
    for frame in range(n_jumps):  # each frame's step depends on the previous state
        n_moving = rng.integers(3, 6)
        moving = np.isin(_FREE_OF_FINGER, rng.permutation(5)[:n_moving])
        steps = rng.uniform(_HARD_STEP_RANGE[0], _HARD_STEP_RANGE[1], size=16)
        abductions = rng.uniform(low, high)
        room_up, room_down = high - state, state - low
        upwards = state + np.minimum(steps, room_up)
        flexed = np.where(room_up >= room_down, upwards, state - np.minimum(steps, room_down))
        moved = np.where(is_abduction, abductions, flexed)
        # Stepping by exactly the room left can land an ulp outside the limit; the clip undoes that.
        state = np.clip(np.where(moving, moved, state), low, high)
        sequence[frame] = state
    return sequence


def _pinch_pose(hand: HandModel, finger: int, gap: float = 0.008) -> np.ndarray:
    """Thumb and ``finger`` angles that bring the two fingertips ``gap`` metres apart.

    Parameters
    ----------
    hand : HandModel
    finger : int
        1 (index) .. 4 (pinky).
    gap : float
        Target distance between the thumb tip and the finger tip keypoints (m): the pads touch while
        the tip keypoints, at the ends of the fingers, stay about a fingertip's thickness apart.

    Returns
    -------
    free : array, shape (16,)
        Free joint angles, zero except the thumb's and ``finger``'s (radians).
    """
    joints = np.concatenate([[0, 1, 2, 3], 4 + 3 * (finger - 1) + np.arange(3)])
    coupled = hand.replace(couple_dip=True)
    tip = 4 + 4 * finger
    # Keep a little away from the limits so the pinch looks natural and blends stay inside them.
    span = _FREE_LIMITS[joints, 1] - _FREE_LIMITS[joints, 0]
    bounds = np.stack([_FREE_LIMITS[joints, 0] + 0.05 * span, _FREE_LIMITS[joints, 1] - 0.05 * span], axis=1)

    def tip_gap(values: np.ndarray) -> float:
        free = np.zeros(16)
        free[joints] = values
        keypoints = forward_kinematics(coupled, coupled.expand(free))
        return float(np.linalg.norm(keypoints[4] - keypoints[tip]))

    from scipy.optimize import minimize  # here: importing scipy.optimize costs every CLI command ~0.3 s

    result = minimize(
        lambda v: (tip_gap(v) - gap) ** 2, bounds.mean(axis=1), bounds=bounds, method="L-BFGS-B"
    )
    achieved = tip_gap(result.x)
    if abs(achieved - gap) > 0.002:
        log.warning("pinch of thumb and finger %d reaches a tip gap of %.1f mm only", finger, 1e3 * achieved)
    free = np.zeros(16)
    free[joints] = result.x
    return free


def _fist_pose() -> np.ndarray:
    """A power grasp as the 16 free joint angles (radians): every finger flexed, thumb across."""
    degrees = np.array([30.0, 10.0, 45.0, 50.0] + [80.0, 0.0, 95.0] * 4)
    return np.deg2rad(degrees)


def _mixed_cycle(fps: float) -> list[tuple[str, int]]:
    """One cycle of the "mixed" programme as ``(phase, frames)``; about 10 s long."""
    seconds = [
        ("natural", 1.5),
        ("grasp", 1.5),
        ("natural", 0.5),
        ("pinch_index", 1.8),
        ("zero", 0.8),
        ("hard", None),
        ("release", 0.5),
        ("natural", 0.5),
        ("pinch_middle", 1.5),
    ]
    cycle = [(name, HARD_STRETCH_FRAMES if duration is None else max(3, round(duration * fps)))
             for name, duration in seconds]  # fmt: skip
    cycle.append(("natural", max(1, round(10.0 * fps) - sum(length for _, length in cycle))))
    return cycle


def _phase_plan(n_frames: int, fps: float, kind: str) -> list[tuple[str, int, int, int]]:
    """Phases as ``(name, first frame, end frame, full length)``; the last phase may be cut short."""
    if kind == "smooth":
        return [("natural", 0, n_frames, n_frames)]
    if kind == "hard":
        plan = [("zero", 0, 1, 1)]
        return plan + [("hard", 1, n_frames, n_frames - 1)] if n_frames > 1 else plan
    if kind != "mixed":
        raise SimulationError(f"motion (--motion) must be one of {', '.join(MOTION_KINDS)}, got {kind!r}")
    cycle = _mixed_cycle(fps)
    plan: list[tuple[str, int, int, int]] = []
    start = 0
    while start < n_frames:
        for name, length in cycle:
            if start >= n_frames:
                break
            plan.append((name, start, min(start + length, n_frames), length))
            start += length
    return plan


def motion_phases(n_frames: int, fps: float, kind: str = "mixed") -> list[tuple[str, int, int]]:
    """The finger-motion programme as ``(phase, first frame, end frame)``, end exclusive.

    "mixed" repeats a cycle of about 10 s (table in ``docs/simulator.md``): natural motion, a grasp,
    a thumb-index pinch, a return to the all-zero state, :data:`HARD_STRETCH_FRAMES` frames of the
    hard case (the all-zero state is the last frame of the "zero" phase), a release back to natural
    motion, a thumb-middle pinch and natural motion. Durations are seconds rounded to frames, except
    the hard stretch, which is counted in frames. "smooth" is one natural phase; "hard" is the
    all-zero frame 0 followed by the hard case on every later frame.
    """
    return [(name, start, stop) for name, start, stop, _ in _phase_plan(n_frames, fps, kind)]


def _smoothstep(n: int) -> np.ndarray:
    """Weights rising smoothly from near 0 to exactly 1 over ``n`` frames, shape (n,)."""
    s = np.arange(1, n + 1) / n
    return s * s * (3 - 2 * s)


def _three_part_weights(n: int) -> np.ndarray:
    """Ramp up, hold at 1, ramp down over ``n`` frames in thirds, shape (n,)."""
    n_up = n_hold = n // 3
    return np.concatenate([_smoothstep(n_up), np.ones(n_hold), 1.0 - _smoothstep(n - n_up - n_hold)])


def _mixed_programme(
    natural: np.ndarray, plan: list[tuple[str, int, int, int]], hand: HandModel, rng: np.random.Generator
) -> np.ndarray:
    """Blend natural motion with the scheduled poses of the "mixed" programme: shape (F, 16)."""
    n_frames = natural.shape[0]
    target = np.zeros((n_frames, 16))
    weight = np.zeros((n_frames, 16))
    poses = {"grasp": _fist_pose(), "pinch_index": _pinch_pose(hand, 1), "pinch_middle": _pinch_pose(hand, 2)}
    posed_joints = {"grasp": np.arange(16), "pinch_index": np.arange(7), "pinch_middle": np.r_[0:4, 7:10]}
    last_hard = np.zeros(16)
    for name, start, stop, length in plan:
        # Each phase is laid out over its full length and cut at the end of the sequence, so a shorter
        # session is a prefix of a longer one.
        count = stop - start
        frames = slice(start, stop)
        if name in poses:
            target[frames] = poses[name]
            weight[frames, posed_joints[name]] = _three_part_weights(length)[:count, None]
        elif name == "zero":
            n_ramp = (5 * length) // 8
            ramp = np.concatenate([_smoothstep(n_ramp), np.ones(length - n_ramp)])
            weight[frames] = ramp[:count, None]
        elif name == "hard":
            sequence = _hard_sequence(length, rng)  # drawn in full even when cut, for the prefix property
            target[frames] = sequence[:count]
            weight[frames] = 1.0
            last_hard = sequence[count - 1]
        elif name == "release":
            target[frames] = last_hard
            weight[frames] = (1.0 - _smoothstep(length))[:count, None]
    # A convex combination of two in-limit states stays in the limits; the clip only absorbs rounding.
    free = (1.0 - weight) * natural + weight * target
    return np.clip(free, _FREE_LIMITS[:, 0], _FREE_LIMITS[:, 1])


def simulate_motion(
    n_frames: int, fps: float, kind: str, rng: np.random.Generator, *, hand: HandModel | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Palm pose and joint angles of a moving hand, frame by frame.

    The palm turns smoothly about its own three axes (bounded by +-75 deg about the forearm axis,
    +-50 deg of wrist flexion, +-40 deg of deviation, from a rest pose with the fingers up and the
    back of the hand towards +x) while the hand's centroid wanders within +-8/6/6 cm (x/y/z) of
    :data:`WORKSPACE_CENTER`. Each palm signal is the weighted sum of two sinusoids of 0.06-0.25 Hz,
    so over 10 s it typically reaches 85 % of its bound (+-64 deg about the forearm). Fingers follow
    ``kind`` (see :func:`motion_phases`). All angles are built from the 16 free angles with the DIP =
    2/3 PIP coupling and stay within :data:`mvcap.hand.model.JOINT_LIMITS`.

    Parameters
    ----------
    n_frames : int
        Number of frames, at least 1.
    fps : float
        Frame rate (Hz); natural motion and the phase durations are defined in seconds.
    kind : {"mixed", "smooth", "hard"}
        Finger-motion programme.
    rng : numpy.random.Generator
        Source of every random draw. The draws do not depend on ``n_frames`` (except the hard case of
        ``kind="hard"``, drawn frame by frame), so a shorter sequence is a prefix of a longer one.
    hand : HandModel, optional
        The hand whose geometry the pinch poses and the centring use; the generic right hand by default.

    Returns
    -------
    joints : array, shape (F, 20)
        Joint angles (radians), :data:`mvcap.hand.JOINT_NAMES` order.
    rotations : array, shape (F, 3, 3)
        Palm-to-world rotations.
    translations : array, shape (F, 3)
        Palm-to-world translations (m): ``x_world = R x_palm + T``.

    References
    ----------
    Wu & Huang 1999, Sec. 2 (joint limits and the DIP-PIP coupling) and the experiments (the hard case).
    """
    _check_integer("n_frames", n_frames, 1)
    _check_real("fps", fps, 0.0, 1000.0, low_open=True, high_open=False)
    plan = _phase_plan(int(n_frames), float(fps), kind)
    hand = HandModel.default() if hand is None else hand
    times = np.arange(n_frames) / fps

    palm = _smooth_signals(times, 6, rng, _PALM_FREQUENCIES_HZ, n_components=2)
    relative = Rotation.from_euler("XYZ", palm[:, :3] * _PALM_ROTATION_BOUNDS).as_matrix()
    rotations = _REST_PALM_ROTATION @ relative
    centroid_path = WORKSPACE_CENTER + palm[:, 3:] * _PALM_TRANSLATION_BOUNDS
    centroid_in_palm = hand.rest_keypoints().mean(axis=0)
    translations = centroid_path - rotations @ centroid_in_palm

    natural = _natural_fingers(times, rng)
    if kind == "smooth":
        free = natural
    elif kind == "hard":
        free = np.vstack([np.zeros((1, 16)), _hard_sequence(int(n_frames) - 1, rng)])
    else:
        free = _mixed_programme(natural, plan, hand, rng)
    joints = hand.replace(couple_dip=True).expand(free)
    return joints, rotations, translations


# --------------------------------------------------------------------------------------------------
# Detections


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


def motion_continuity(n_frames: int, fps: float, kind: str = "mixed") -> np.ndarray:
    """Whether the hand moves physically from each frame to the next: shape (F - 1,) bool.

    False between consecutive frames of the hard case (from its all-zero start to its last jump), where
    the programme jumps by tens of degrees per frame and the motion between frames is undefined.
    """
    continuous = np.ones(max(int(n_frames) - 1, 0), dtype=bool)
    for name, start, stop in motion_phases(n_frames, fps, kind):
        if name == "hard":
            continuous[max(start - 1, 0) : stop - 1] = False  # steps start-1 -> start ... stop-2 -> stop-1
    return continuous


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
        Whether the motion from frame f to f + 1 is physical (see :func:`motion_continuity`); all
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
        Where the motion between consecutive frames is physical (:func:`motion_continuity`); the hand is
        interpolated to the capture time only there. All True by default.

    Returns
    -------
    Detections
    """
    keypoints3d = np.asarray(keypoints3d, dtype=np.float64)
    if keypoints3d.ndim != 3 or keypoints3d.shape[1:] != (N_KEYPOINTS, 3):
        raise SimulationError(f"keypoints3d must have shape (F, {N_KEYPOINTS}, 3), got {keypoints3d.shape}")
    n_cameras, n_frames = len(rig), keypoints3d.shape[0]
    shape = (n_cameras, n_frames, N_KEYPOINTS)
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

    error_ns = np.rint((offsets[:, None] + jitter * jitter_s) * 1e9).astype(np.int64)
    times_ns = nominal_times_ns(n_frames, config.fps)[None] + error_ns
    capture = capture_keypoints(keypoints3d, times_ns, config.fps, continuous)
    true_points = np.stack([camera.project(capture[index]) for index, camera in enumerate(rig.cameras)])
    limits = np.array([camera.image_size for camera in rig.cameras], dtype=np.float64)[:, None, None, :] - 1.0
    with np.errstate(invalid="ignore"):
        in_view = np.all((true_points >= 0.0) & (true_points <= limits), axis=-1)
    occluded, clearance = palm_occlusion(rig.centers, capture)

    detected = in_view & ~dropped
    if config.occlusion:
        detected &= ~occluded
    outlier &= detected
    min_distance_px = max(_GROSS_MIN_PX, 5.0 * config.noise_px)
    displaced = _gross_outliers(
        true_points, in_view, kind, neighbour_choice, uniform, fallback, min_distance_px
    )
    points = np.where(outlier[..., None], displaced, true_points) + noise
    points = np.clip(points, 0.0, limits)
    points[~detected] = np.nan

    grazing = 1.0 - 0.5 * np.exp(-clearance / _NEAR_OCCLUSION_M)
    scores = np.where(outlier, outlier_scores, inlier_scores) * grazing
    scores = np.where(detected, np.clip(scores, 1e-3, 1.0), np.nan)
    return Detections(
        points=points,
        scores=scores,
        true_points=true_points,
        outlier=outlier,
        occluded=occluded,
        times_ns=times_ns,
    )


# --------------------------------------------------------------------------------------------------
# Session


@dataclass(frozen=True)
class SimulationSummary:
    """What :func:`simulate_session` wrote.

    Attributes
    ----------
    path : Path
        The session file.
    n_cameras, n_frames : int
    fps : float
    file_bytes : int
        Size of the session file.
    n_images : int
        JPEG images stored (0 without images).
    image_bytes : int
        Total size of the JPEG payloads.
    detected_fraction : float
        Reported keypoints over all camera-frame-keypoint slots.
    outlier_fraction : float
        Gross outliers among the reported keypoints.
    occluded_fraction : float
        Keypoint slots hidden behind the palm (geometric truth).
    max_time_error_ms : float
        Largest distance of a capture time from its nominal frame time.
    """

    path: Path
    n_cameras: int
    n_frames: int
    fps: float
    file_bytes: int
    n_images: int
    image_bytes: int
    detected_fraction: float
    outlier_fraction: float
    occluded_fraction: float
    max_time_error_ms: float

    def __str__(self) -> str:
        images = f", {self.n_images} images ({self.image_bytes / max(self.n_images, 1) / 1e3:.1f} kB each)"
        return (
            f"{self.path}: {self.n_cameras} cameras x {self.n_frames} frames at {self.fps:g} fps"
            f"{images if self.n_images else ''}, {self.file_bytes / 1e6:.2f} MB; detected"
            f" {100 * self.detected_fraction:.1f} %, outliers {100 * self.outlier_fraction:.1f} %,"
            f" occluded {100 * self.occluded_fraction:.1f} %, max time offset {self.max_time_error_ms:.2f} ms"
        )


def simulate_session(
    path: str | Path,
    config: SimulationConfig,
    rig: Rig | None = None,
    hand: HandModel | None = None,
    *,
    extra_metadata: dict[str, str] | None = None,
) -> SimulationSummary:
    """Simulate a recorded session and write it, with ground truth, to an MCAP session file.

    Parameters
    ----------
    path : path
        Output ``.mcap`` file, written atomically (complete or absent).
    config : SimulationConfig
    rig : Rig, optional
        Cameras to record with; ``make_rig(config.n_cameras, seed=config.seed)`` by default. Its
        camera count must equal ``config.n_cameras``.
    hand : HandModel, optional
        The hand; ``HandModel.default(config.side, config.hand_scale)`` by default. Its side must
        equal ``config.side``.
    extra_metadata : dict of str to str, optional
        More ``mvcap.formats.session`` metadata entries (e.g. ``command``, the command line); they cannot
        replace the generator's own entries.

    Returns
    -------
    SimulationSummary

    Notes
    -----
    Written: the rig at :data:`EPOCH_NS`; per frame and camera, in capture-time order per camera,
    the optional JPEG image, the 2D keypoints and their detection truth, all stamped with that
    camera's capture time; per frame the ground truth (keypoints, palm pose, joint angles) stamped
    with the nominal frame time. Metadata ``mvcap.formats.session`` holds the generator, the mvcap version,
    the configuration as JSON, the seed, the epoch, the hand model and the motion phases. Random
    streams: ``np.random.SeedSequence(config.seed).spawn(3)`` for motion, detections and image
    backgrounds, so turning images on or off does not change the keypoints.
    """
    from mvcap import __version__
    from mvcap.formats.session import SessionWriter  # deferred: array simulation does not need the file format

    if rig is None:
        rig = make_rig(config.n_cameras, seed=config.seed)
    if len(rig) != config.n_cameras:
        raise SimulationError(
            f"n_cameras (--cameras) is {config.n_cameras} but the rig has {len(rig)} cameras"
        )
    if hand is None:
        hand = HandModel.default(side=config.side, scale=config.hand_scale)  # type: ignore[arg-type]
    if hand.side != config.side:
        raise SimulationError(f"side (--side) is {config.side!r} but the hand model is a {hand.side} hand")
    motion_seed, detection_seed, image_seed = np.random.SeedSequence(config.seed).spawn(3)

    joints, rotations, translations = simulate_motion(
        config.n_frames, config.fps, config.motion, np.random.default_rng(motion_seed), hand=hand
    )
    keypoints3d = forward_kinematics(hand, joints, rotations, translations)
    continuous = motion_continuity(config.n_frames, config.fps, config.motion)
    detections = simulate_detections(
        rig, keypoints3d, config, np.random.default_rng(detection_seed), continuous=continuous
    )
    frame_times = nominal_times_ns(config.n_frames, config.fps)
    phases = motion_phases(config.n_frames, config.fps, config.motion)
    metadata = {
        "generator": "mvcap.simulate",
        "mvcap_version": __version__,
        "config": config.to_json(),
        "seed": str(config.seed),
        "epoch_ns": str(EPOCH_NS),
        "hand": json.dumps(hand.to_dict(), sort_keys=True),
        "motion_phases": json.dumps([list(phase) for phase in phases]),
        "fps": repr(float(config.fps)),
        "n_frames": str(config.n_frames),
    }
    clashes = sorted(set(extra_metadata or {}) & set(metadata))
    if clashes:
        raise SimulationError(f"extra metadata may not replace {', '.join(clashes)}")
    metadata.update(extra_metadata or {})

    if config.images:
        image_rng = np.random.default_rng(image_seed)
        backgrounds = [make_background(camera, image_rng) for camera in rig.cameras]
        capture = capture_keypoints(keypoints3d, detections.times_ns, config.fps, continuous)
        radius_scale = float(hand.segments.sum() / HandModel.default().segments.sum())
    n_images = image_bytes = 0
    names = rig.names
    with SessionWriter(path, metadata=metadata) as writer:
        writer.write_rig(rig, log_time_ns=EPOCH_NS)
        for frame in progress(range(config.n_frames), config.n_frames, "simulate"):
            for index, name in enumerate(names):
                time_ns = int(detections.times_ns[index, frame])
                if config.images:
                    image = render_image(
                        rig[name],
                        capture[index, frame],
                        background=backgrounds[index],
                        radius_scale=radius_scale,
                    )
                    data = encode_jpeg(image, config.image_quality)
                    writer.write_image(name, time_ns, data, format="jpeg")
                    n_images += 1
                    image_bytes += len(data)
                writer.write_keypoints2d(
                    name, frame, time_ns, detections.points[index, frame], detections.scores[index, frame]
                )
                writer.write_detection_truth(
                    name,
                    frame,
                    time_ns,
                    detections.true_points[index, frame],
                    detections.outlier[index, frame],
                    detections.occluded[index, frame],
                )
            writer.write_truth(
                frame,
                int(frame_times[frame]),
                keypoints3d[frame],
                rotations[frame],
                translations[frame],
                joints[frame],
            )

    detected = detections.detected
    summary = SimulationSummary(
        path=Path(path),
        n_cameras=len(rig),
        n_frames=config.n_frames,
        fps=config.fps,
        file_bytes=Path(path).stat().st_size,
        n_images=n_images,
        image_bytes=image_bytes,
        detected_fraction=float(detected.mean()),
        outlier_fraction=float(detections.outlier.sum() / max(int(detected.sum()), 1)),
        occluded_fraction=float(detections.occluded.mean()),
        max_time_error_ms=float(np.abs(detections.times_ns - frame_times[None]).max() / 1e6),
    )
    log.info("%s", summary)
    return summary
