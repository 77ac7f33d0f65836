"""Simulated hand motion: palm pose and joint angles frame by frame (:func:`simulate_motion`).

Smooth natural finger motion, a power grasp, thumb-finger pinches and the large inter-frame motion of
Wu & Huang's hard case, scheduled by a motion programme (:func:`motion_phases`); :func:`motion_continuity`
says where the motion between two frames is physical.

References
----------
Y. Wu and T. S. Huang, "Capturing articulated human hand motion: a divide-and-conquer approach",
Proc. IEEE ICCV 1999, pp. 606-611 (the hand model, its constraints, and the hard case of large
finger motion between consecutive frames starting from the all-zero hand state).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial.transform import Rotation

from mvcap.hand.model import FREE_JOINTS, JOINT_LIMITS, HandModel, forward_kinematics
from mvcap.sim.config import MOTION_KINDS, SimulationError, _check_integer, _check_real
from mvcap.sim.rig import WORKSPACE_CENTER

__all__ = ["HARD_STRETCH_FRAMES", "motion_continuity", "motion_phases", "simulate_motion"]

log = logging.getLogger("mvcap.sim.motion")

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


