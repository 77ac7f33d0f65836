"""Hand model: names and layout, forward kinematics against hand-computed poses, limits, coupling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvcap.hand.errors import HandError
from mvcap.hand.model import (
    BONES,
    DIP_PIP_RATIO,
    FINGER_KEYPOINTS,
    FREE_JOINTS,
    JOINT_LIMITS,
    JOINT_LIMITS_DEG,
    JOINT_NAMES,
    KEYPOINT_NAMES,
    PALM_KEYPOINTS,
    HandModel,
    clip_to_limits,
    finger_forward_kinematics,
    forward_kinematics,
    within_limits,
)
from mvcap.hand.objective import hand_error

MODEL = HandModel.default()


def joints(**degrees: float) -> np.ndarray:
    angles = np.zeros(20)
    for name, value in degrees.items():
        angles[JOINT_NAMES.index(name)] = np.deg2rad(value)
    return angles


def test_names_follow_mediapipe_order():
    assert len(KEYPOINT_NAMES) == 21 and len(JOINT_NAMES) == 20
    assert KEYPOINT_NAMES[:5] == ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip")
    assert KEYPOINT_NAMES[5:9] == ("index_mcp", "index_pip", "index_dip", "index_tip")
    assert KEYPOINT_NAMES[17] == "pinky_mcp" and KEYPOINT_NAMES[20] == "pinky_tip"
    assert JOINT_NAMES[:4] == ("thumb_cmc_flex", "thumb_cmc_abd", "thumb_mcp_flex", "thumb_ip_flex")
    assert JOINT_NAMES[4:8] == ("index_mcp_flex", "index_mcp_abd", "index_pip_flex", "index_dip_flex")
    assert [KEYPOINT_NAMES[i] for i in PALM_KEYPOINTS] == [
        "wrist", "thumb_cmc", "index_mcp", "middle_mcp", "ring_mcp", "pinky_mcp"
    ]
    # 16 rigid parts: the palm and three segments per finger; every keypoint is on the skeleton.
    assert FINGER_KEYPOINTS.shape == (5, 4)
    assert {i for bone in BONES for i in bone} == set(range(21))


def test_paper_constraints():
    limits = dict(zip(JOINT_NAMES, JOINT_LIMITS_DEG, strict=True))
    for finger in ("index", "middle", "ring", "pinky"):
        assert tuple(limits[f"{finger}_mcp_flex"]) == (0.0, 90.0)
        assert tuple(limits[f"{finger}_mcp_abd"]) == (-15.0, 15.0)
    assert len(FREE_JOINTS) == 16
    free = np.deg2rad(np.arange(16.0))
    angles = MODEL.expand(free)
    for finger in ("index", "middle", "ring", "pinky"):
        pip, dip = (angles[JOINT_NAMES.index(f"{finger}_{j}_flex")] for j in ("pip", "dip"))
        assert dip == pytest.approx(DIP_PIP_RATIO * pip)
    np.testing.assert_array_equal(MODEL.free(angles), free)
    uncoupled = MODEL.replace(couple_dip=False)
    np.testing.assert_array_equal(uncoupled.expand(np.arange(20.0)), np.arange(20.0))
    assert MODEL.free_limits.shape == (16, 2) and uncoupled.free_limits.shape == (20, 2)


def test_rest_pose_geometry():
    rest = MODEL.rest_keypoints()
    np.testing.assert_array_equal(rest[0], 0.0)
    # Palm frame: +x from the wrist to the middle MCP; a right hand's thumb on +y.
    assert rest[9, 1] == 0 and rest[9, 2] == 0 and rest[9, 0] > 0
    assert rest[4, 1] > 0 and rest[20, 1] < 0
    # Segment lengths are distances between consecutive keypoints at any pose.
    chain = np.linalg.norm(np.diff(rest[FINGER_KEYPOINTS], axis=1), axis=-1)
    np.testing.assert_allclose(chain, MODEL.segments)
    # Straight fingers: the middle finger lies on the x axis, the tip at the summed lengths.
    np.testing.assert_allclose(rest[12], [0.090 + MODEL.segments[2].sum(), 0, 0], atol=1e-15)


def test_mcp_flexion_by_hand():
    # 90 deg MCP flexion of the middle finger points its phalanges straight to the palm side (-z).
    points = forward_kinematics(MODEL, joints(middle_mcp_flex=90))
    mcp = points[9]
    proximal, middle, distal = MODEL.segments[2]
    np.testing.assert_allclose(points[10], mcp + [0, 0, -proximal], atol=1e-15)
    np.testing.assert_allclose(points[12], mcp + [0, 0, -(proximal + middle + distal)], atol=1e-15)


def test_pip_dip_flexion_by_hand():
    # MCP 30, PIP 60, DIP 40: directions at cumulative angles 30, 90 and 130 deg from the x axis.
    points = forward_kinematics(MODEL, joints(middle_mcp_flex=30, middle_pip_flex=60, middle_dip_flex=40))
    lengths = MODEL.segments[2]
    expected = np.array([0.090, 0.0, 0.0])
    for length, angle, index in zip(lengths, (30, 90, 130), (10, 11, 12), strict=True):
        expected = expected + length * np.array([np.cos(np.deg2rad(angle)), 0, -np.sin(np.deg2rad(angle))])
        np.testing.assert_allclose(points[index], expected, atol=1e-15)


def test_abduction_spreads_away_from_the_middle_finger():
    spread = forward_kinematics(MODEL, joints(index_mcp_abd=15, ring_mcp_abd=15, pinky_mcp_abd=15, middle_mcp_abd=15))
    rest = MODEL.rest_keypoints()
    assert spread[8, 1] > rest[8, 1]  # index tip moves radially (+y)
    assert spread[16, 1] < rest[16, 1] and spread[20, 1] < rest[20, 1]  # ring, pinky ulnar
    assert spread[12, 1] > 0  # middle: radial
    # The abduction turns the whole finger about the palm normal at the MCP by exactly 15 deg.
    before, after = rest[8] - rest[5], spread[8] - spread[5]
    angle = np.degrees(np.arctan2(np.cross(before, after)[2], before @ after))
    assert angle == pytest.approx(15.0)


def test_pinch_is_reachable_within_limits():
    from scipy.optimize import minimize

    lo, hi = JOINT_LIMITS[FREE_JOINTS[:7]].T  # thumb (4) and index (3 free) angles

    def gap(x: np.ndarray) -> float:
        free = np.zeros(16)
        free[:7] = x
        points = forward_kinematics(MODEL, MODEL.expand(free))
        return float(np.sum((points[4] - points[8]) ** 2))

    result = minimize(gap, (lo + hi) / 2, bounds=list(zip(lo, hi, strict=True)))
    assert np.sqrt(result.fun) < 0.005


def test_left_hand_is_the_mirror_image():
    left = HandModel.default(side="left")
    angles = np.random.default_rng(1).uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], size=(10, 20))
    right_points = forward_kinematics(MODEL, angles)
    np.testing.assert_allclose(forward_kinematics(left, angles), right_points * [1, -1, 1])


def test_world_pose_and_batching():
    rng = np.random.default_rng(2)
    angles = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], size=(4, 3, 20))
    rotation = Rotation.random(12, random_state=3).as_matrix().reshape(4, 3, 3, 3)
    translation = rng.normal(size=(4, 3, 3))
    world = forward_kinematics(MODEL, angles, rotation, translation)
    assert world.shape == (4, 3, 21, 3)
    palm = forward_kinematics(MODEL, angles[1, 2])
    np.testing.assert_allclose(world[1, 2], palm @ rotation[1, 2].T + translation[1, 2], atol=1e-14)


def test_finger_fk_matches_full_fk_for_a_population():
    rng = np.random.default_rng(4)
    population = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], size=(1000, 20))
    full = forward_kinematics(MODEL, population)
    ring = finger_forward_kinematics(MODEL, population[:, None, 12:16], fingers=np.array([3]))
    np.testing.assert_allclose(ring[:, 0], full[:, 14:17], atol=1e-15)


def test_scaling_and_serialisation():
    small = HandModel.default(scale=0.8)
    np.testing.assert_allclose(small.rest_keypoints(), 0.8 * MODEL.rest_keypoints(), atol=1e-15)
    again = HandModel.from_dict(small.to_dict())
    np.testing.assert_array_equal(again.rest_keypoints(), small.rest_keypoints())
    with pytest.raises(ValueError, match="positive"):
        MODEL.scaled(0)
    with pytest.raises(ValueError, match="segments"):
        MODEL.replace(segments=np.zeros((5, 2)))


def test_invalid_arguments_raise_hand_errors():
    with pytest.raises(HandError, match="side must be 'right' or 'left'"):
        HandModel(side="middle")
    with pytest.raises(HandError, match="20 values on the last axis"):
        forward_kinematics(MODEL, np.zeros(19))
    with pytest.raises(HandError, match=r"observed keypoints must have shape \(\.\.\., 21, 3\)"):
        hand_error(MODEL, np.eye(3), np.zeros(3), np.zeros(20), np.zeros((20, 3)))


def test_limits_helpers():
    angles = np.deg2rad(np.full(20, 200.0))
    assert not within_limits(angles)
    clipped = clip_to_limits(angles)
    assert within_limits(clipped)
    np.testing.assert_array_equal(clipped, JOINT_LIMITS[:, 1])


def test_float32_fk_is_within_nanometres_of_float64():
    lo, hi = JOINT_LIMITS[:, 0].reshape(5, 4), JOINT_LIMITS[:, 1].reshape(5, 4)
    population = np.random.default_rng(5).uniform(lo, hi, size=(2000, 5, 4))
    exact = finger_forward_kinematics(MODEL, population)
    fast = finger_forward_kinematics(MODEL, population.astype(np.float32), dtype=np.float32)
    assert fast.dtype == np.float32
    assert np.abs(fast - exact).max() < 5e-8  # 50 nm: far below any detector's noise
