"""The fit error e(R, T, theta): definition, shapes, weights and unobserved keypoints."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvcap.geometry.rigid import observation_weights
from mvcap.hand.model import FINGER_KEYPOINTS, JOINT_LIMITS, HandModel, forward_kinematics
from mvcap.hand.objective import FitProblem, hand_error, hand_residuals, unobserved_joints

MODEL = HandModel.default()


def random_states(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(n, random_state=seed).as_matrix()
    translation = rng.uniform(-0.3, 0.3, (n, 3))
    angles = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (n, 20))
    return rotation, translation, angles


def state(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One hand state and its exact keypoints."""
    rotation, translation, angles = (a[0] for a in random_states(1, seed))
    return rotation, translation, angles, forward_kinematics(MODEL, angles, rotation, translation)


def test_zero_at_the_truth_and_vectorised_shapes():
    rotation, translation, angles = random_states(6, seed=1)
    observed = forward_kinematics(MODEL, angles, rotation, translation)
    residuals = hand_residuals(MODEL, rotation, translation, angles, observed)
    assert residuals.shape == (6, 21, 3)
    error = hand_error(MODEL, rotation, translation, angles, observed)
    assert error.shape == (6,)
    np.testing.assert_allclose(error, 0.0, atol=1e-30)
    # Extra leading axes broadcast: one hand state against (2, 6) observations.
    observed2 = np.stack([observed, observed + 0.001])
    error2 = hand_error(MODEL, rotation, translation, angles, observed2, np.ones(21))
    assert error2.shape == (2, 6)
    np.testing.assert_allclose(error2[1], 21 * 3 * 0.001**2, rtol=1e-9)


def test_error_is_the_weighted_sum_of_squared_distances():
    rng = np.random.default_rng(2)
    rotation, translation, angles = random_states(4, seed=2)
    truth = forward_kinematics(MODEL, angles, rotation, translation)
    observed = truth + rng.normal(0.0, 0.002, truth.shape)
    weights = rng.uniform(0.0, 2.0, (4, 21))
    residuals = hand_residuals(MODEL, rotation, translation, angles, observed, weights)
    np.testing.assert_allclose(residuals, truth - observed, atol=1e-15)
    expected = np.sum(weights * np.sum((truth - observed) ** 2, axis=-1), axis=-1)
    np.testing.assert_allclose(
        hand_error(MODEL, rotation, translation, angles, observed, weights), expected, rtol=1e-12
    )


def test_single_displaced_keypoint():
    rotation, translation, angles = random_states(1, seed=3)
    observed = forward_kinematics(MODEL, angles[0], rotation[0], translation[0])
    observed[8] += [0.003, -0.004, 0.0]  # index tip 5 mm off
    weights = np.ones(21)
    weights[8] = 0.25
    error = hand_error(MODEL, rotation[0], translation[0], angles[0], observed, weights)
    assert error == pytest.approx(0.25 * 0.005**2, rel=1e-9)
    weights[8] = 0.0
    assert hand_error(MODEL, rotation[0], translation[0], angles[0], observed, weights) == pytest.approx(0.0, abs=1e-30)


def test_unobserved_keypoints_get_zero_weight():
    rotation, translation, angles = random_states(3, seed=4)
    observed = forward_kinematics(MODEL, angles, rotation, translation)
    observed[0, 4] = np.nan  # thumb tip not triangulated
    observed[1, 12, 2] = np.nan  # one NaN coordinate is enough
    observed[2] += 0.001
    observed[2, 0:6] = 100.0  # gross outliers on the wrist and thumb, weighted out below
    weights = np.ones((3, 21))
    weights[2, 0:6] = 0.0
    np.testing.assert_array_equal(observation_weights(observed)[0], np.arange(21) != 4)
    residuals = hand_residuals(MODEL, rotation, translation, angles, observed, weights)
    assert np.all(np.isfinite(residuals))
    np.testing.assert_array_equal(residuals[0, 4], 0.0)
    np.testing.assert_array_equal(residuals[1, 12], 0.0)
    np.testing.assert_array_equal(residuals[2, 0:6], 0.0)
    error = hand_error(MODEL, rotation, translation, angles, observed, weights)
    np.testing.assert_allclose(error, [0.0, 0.0, 15 * 3 * 0.001**2], atol=1e-20, rtol=1e-9)


def test_nan_weights_count_as_zero_and_negative_weights_are_rejected():
    observed = np.zeros((21, 3))
    weights = np.ones(21)
    weights[3] = np.nan
    assert observation_weights(observed, weights)[3] == 0.0
    weights[3] = -1.0
    with pytest.raises(ValueError, match="non-negative"):
        observation_weights(observed, weights)
    with pytest.raises(ValueError, match="21, 3"):
        hand_error(MODEL, np.eye(3), np.zeros(3), np.zeros(20), np.zeros((20, 3)))


def test_error_is_invariant_to_a_change_of_world_frame():
    rng = np.random.default_rng(5)
    rotation, translation, angles = random_states(5, seed=5)
    observed = forward_kinematics(MODEL, angles, rotation, translation) + rng.normal(0.0, 0.003, (5, 21, 3))
    error = hand_error(MODEL, rotation, translation, angles, observed)
    change = Rotation.random(random_state=6).as_matrix()
    offset = np.array([0.5, -1.0, 2.0])
    moved = observed @ change.T + offset
    error_moved = hand_error(MODEL, change @ rotation, translation @ change.T + offset, angles, moved)
    np.testing.assert_allclose(error_moved, error, rtol=1e-9)
    assert np.all(error > 0)


def test_truncated_error_caps_each_keypoint_at_the_radius():
    rotation, translation, angles, observed = state(4)
    displaced = observed.copy()
    displaced[8] += [0.05, 0.0, 0.0]  # 50 mm
    displaced[12] += [0.0, 0.004, 0.0]  # 4 mm, inside a 10 mm radius
    plain = hand_error(MODEL, rotation, translation, angles, displaced)
    robust = hand_error(MODEL, rotation, translation, angles, displaced, radius=0.01)
    assert plain == pytest.approx(0.05**2 + 0.004**2, rel=1e-9)
    assert robust == pytest.approx(0.01**2 + 0.004**2, rel=1e-9)


def test_prior_term():
    rotation, translation, angles, observed = state(5)
    weights = np.zeros(20)
    weights[3] = 2.0
    mean = angles.copy()
    mean[3] += 0.1
    e = hand_error(MODEL, rotation, translation, angles, observed, prior_mean=mean, prior_weights=weights)
    assert e == pytest.approx(2.0 * 0.01, rel=1e-9)


def test_fit_problem_matches_hand_error_and_finds_inliers():
    rotation, translation, angles, observed = state(6)
    observed = observed.copy()
    observed[3] = np.nan
    observed[16] += [0.0, 0.0, 0.03]
    prior_mean, prior_weights = angles + 0.05, np.full(20, 1e-4)
    problem = FitProblem(MODEL, observed, np.ones(21), 0.01, prior_mean, prior_weights)
    expected = hand_error(MODEL, rotation, translation, angles, observed, radius=0.01, prior_mean=prior_mean,
                          prior_weights=prior_weights)
    assert problem.error(rotation, translation, angles) == pytest.approx(float(expected), rel=1e-12)
    inliers = problem.inliers(rotation, translation, problem.keypoints(angles))
    assert np.flatnonzero(inliers == 0).tolist() == [3, 16]
    assert problem.n_used == 20


def test_unobserved_joints():
    weights = np.ones(21)
    assert not unobserved_joints(weights).any()
    weights[FINGER_KEYPOINTS[4, 1:]] = 0.0  # the whole pinky after its MCP
    weights[FINGER_KEYPOINTS[0, 3]] = 0.0  # the thumb tip: its IP joint moves nothing else
    assert np.flatnonzero(unobserved_joints(weights)).tolist() == [3, 16, 17, 18, 19]
    assert unobserved_joints(np.zeros((2, 21))).shape == (2, 20)
