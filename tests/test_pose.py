"""The least-squares palm pose: exact for the true angles, the minimum of the hand error, left hands."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mvcap.hand.model import JOINT_LIMITS, PALM_KEYPOINTS, HandModel, forward_kinematics
from mvcap.hand.objective import hand_error
from mvcap.hand.palm_pose import ls_palm_pose

MODEL = HandModel.default()


def small_perturbations(rotation: np.ndarray, translation: np.ndarray, n: int, seed: int):
    rng = np.random.default_rng(seed)
    turns = Rotation.from_rotvec(rng.normal(0.0, 0.01, (n, 3))).as_matrix()
    return turns @ rotation, translation + rng.normal(0.0, 0.002, (n, 3))


def random_hands(n: int, seed: int):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(n, random_state=seed).as_matrix()
    translation = rng.uniform(-0.3, 0.3, (n, 3))
    angles = MODEL.expand(MODEL.free(rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (n, 20))))
    return rotation, translation, angles


def test_ls_palm_pose_is_exact_for_the_true_angles():
    rotation, translation, angles = random_hands(50, seed=7)
    observed = forward_kinematics(MODEL, angles, rotation, translation)
    fitted_rotation, fitted_translation = ls_palm_pose(MODEL, angles, observed)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)
    # Fingers not observed at all: the palm keypoints alone still fix the pose.
    weights = np.zeros(21)
    weights[PALM_KEYPOINTS] = 1.0
    fitted_rotation, _ = ls_palm_pose(MODEL, np.zeros(20), observed, weights)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)


def test_ls_palm_pose_minimises_the_hand_error():
    rng = np.random.default_rng(8)
    rotation, translation, angles = random_hands(20, seed=8)
    observed = forward_kinematics(MODEL, angles, rotation, translation) + rng.normal(0.0, 0.004, (20, 21, 3))
    observed[:, 12] = np.nan  # a missing tip
    weights = rng.uniform(0.0, 1.0, (20, 21))
    guess = np.clip(angles + rng.normal(0.0, 0.2, angles.shape), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
    fitted_rotation, fitted_translation = ls_palm_pose(MODEL, guess, observed, weights)
    best = hand_error(MODEL, fitted_rotation, fitted_translation, guess, observed, weights)
    assert np.all(np.isfinite(best))
    assert np.all(best <= hand_error(MODEL, rotation, translation, guess, observed, weights))
    for seed in range(10):
        other_rotation, other_translation = small_perturbations(fitted_rotation, fitted_translation, 20, seed)
        assert np.all(best <= hand_error(MODEL, other_rotation, other_translation, guess, observed, weights))


def test_ls_palm_pose_of_a_left_hand():
    model = HandModel.default("left")
    rotation, translation, angles = random_hands(10, seed=9)
    observed = forward_kinematics(model, angles, rotation, translation)
    fitted_rotation, fitted_translation = ls_palm_pose(model, angles, observed)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)
