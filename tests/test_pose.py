"""Rigid fits: exact recovery, proper rotations, weights, degenerate sets; the LS palm pose."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvcap.geometry.rigid import fit_rigid
from mvcap.hand.model import JOINT_LIMITS, PALM_KEYPOINTS, HandModel, forward_kinematics
from mvcap.hand.objective import hand_error
from mvcap.hand.palm_pose import ls_palm_pose

MODEL = HandModel.default()


def weighted_error(
    rotation: np.ndarray, translation: np.ndarray, model: np.ndarray, observed: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    moved = np.einsum("...ij,...nj->...ni", rotation, model) + translation[..., None, :]
    return np.sum(weights * np.sum((moved - observed) ** 2, axis=-1), axis=-1)


def small_perturbations(rotation: np.ndarray, translation: np.ndarray, n: int, seed: int):
    rng = np.random.default_rng(seed)
    turns = Rotation.from_rotvec(rng.normal(0.0, 0.01, (n, 3))).as_matrix()
    return turns @ rotation, translation + rng.normal(0.0, 0.002, (n, 3))


def test_recovers_random_poses_exactly():
    rng = np.random.default_rng(1)
    rotation = Rotation.random(200, random_state=1).as_matrix()
    translation = rng.uniform(-1.0, 1.0, (200, 3))
    model = rng.uniform(-0.1, 0.1, (200, 10, 3))
    observed = np.einsum("fij,fnj->fni", rotation, model) + translation[:, None, :]
    fitted_rotation, fitted_translation = fit_rigid(model, observed)
    assert fitted_rotation.shape == (200, 3, 3) and fitted_translation.shape == (200, 3)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)
    # One model set broadcast against many observed sets.
    shared_rotation, shared_translation = fit_rigid(model[0], np.broadcast_to(observed[0], (200, 10, 3)))
    np.testing.assert_allclose(shared_rotation, np.broadcast_to(rotation[0], (200, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(shared_translation, np.broadcast_to(translation[0], (200, 3)), atol=1e-12)


def test_planar_sets_give_proper_rotations():
    # For coplanar points the cross-covariance has rank 2 and an SVD without the sign correction
    # returns the reflection about the plane half of the time.
    rng = np.random.default_rng(2)
    rotation = Rotation.random(100, random_state=2).as_matrix()
    translation = rng.uniform(-1.0, 1.0, (100, 3))
    model = np.concatenate([rng.uniform(-0.1, 0.1, (100, 6, 2)), np.zeros((100, 6, 1))], axis=-1)
    observed = np.einsum("fij,fnj->fni", rotation, model) + translation[:, None, :]
    fitted_rotation, fitted_translation = fit_rigid(model, observed)
    np.testing.assert_allclose(np.linalg.det(fitted_rotation), 1.0, atol=1e-12)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)


def test_mirror_image_gets_the_best_proper_rotation():
    rng = np.random.default_rng(3)
    model = rng.uniform(-0.1, 0.1, (50, 8, 3))
    observed = model * np.array([1.0, 1.0, -1.0])  # a reflection: no rotation fits exactly
    weights = np.ones((50, 8))
    rotation, translation = fit_rigid(model, observed)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        rotation @ np.swapaxes(rotation, -1, -2), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12
    )
    best = weighted_error(rotation, translation, model, observed, weights)
    for seed in range(5):
        other_rotation, other_translation = small_perturbations(rotation, translation, 50, seed)
        assert np.all(best <= weighted_error(other_rotation, other_translation, model, observed, weights))


def test_weights_outliers_and_missing_points():
    rng = np.random.default_rng(4)
    rotation = Rotation.random(random_state=4).as_matrix()
    translation = np.array([0.1, -0.2, 0.3])
    model = rng.uniform(-0.1, 0.1, (12, 3))
    observed = model @ rotation.T + translation
    observed[3] += [0.5, 0.0, 0.0]  # gross outlier, weight 0
    observed[7] = np.nan  # unobserved
    weights = np.ones(12)
    weights[3] = 0.0
    fitted_rotation, fitted_translation = fit_rigid(model, observed, weights)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)
    weights[3] = np.nan  # NaN weights count as 0
    np.testing.assert_allclose(fit_rigid(model, observed, weights)[0], rotation, atol=1e-12)
    # With noise, the weighted fit is the minimum of the weighted error.
    noisy = model @ rotation.T + translation + rng.normal(0.0, 0.003, model.shape)
    weights = rng.uniform(0.1, 3.0, 12)
    fitted_rotation, fitted_translation = fit_rigid(model, noisy, weights)
    best = weighted_error(fitted_rotation, fitted_translation, model, noisy, weights)
    other_rotation, other_translation = small_perturbations(fitted_rotation, fitted_translation, 500, seed=5)
    assert np.all(best < weighted_error(other_rotation, other_translation, model, noisy, weights))
    unweighted = fit_rigid(model, noisy)[0]
    assert np.max(np.abs(unweighted - fitted_rotation)) > 1e-5  # the weights mattered


def test_degenerate_sets_give_nan():
    rng = np.random.default_rng(6)
    rotation = Rotation.random(random_state=6).as_matrix()
    model = rng.uniform(-0.1, 0.1, (5, 6, 3))
    model[1] = np.linspace(0.0, 1.0, 6)[:, None] * [0.03, -0.02, 0.01] + 0.05  # collinear
    observed = model @ rotation.T + 0.2
    weights = np.ones((5, 6))
    weights[2, 2:] = 0.0  # two points left
    weights[3, :] = 0.0  # none left
    observed[4, 3:] = np.nan  # three non-collinear points left: still exact
    fitted_rotation, fitted_translation = fit_rigid(model, observed, weights)
    for frame in (1, 2, 3):
        assert np.all(np.isnan(fitted_rotation[frame])) and np.all(np.isnan(fitted_translation[frame]))
    for frame in (0, 4):
        np.testing.assert_allclose(fitted_rotation[frame], rotation, atol=1e-12)
        np.testing.assert_allclose(fitted_translation[frame], [0.2, 0.2, 0.2], atol=1e-12)
    with pytest.raises(ValueError, match="non-negative"):
        fit_rigid(model, observed, -np.ones((5, 6)))
    with pytest.raises(ValueError, match="do not match"):
        fit_rigid(model, observed[:, :4])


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


def test_single_set_path_equals_the_vectorised_one():
    rng = np.random.default_rng(12)
    for case in range(20):
        model = rng.normal(0, 0.05, (21, 3))
        observed = model @ Rotation.random(random_state=case).as_matrix().T + rng.normal(0, 0.01, 3)
        observed += rng.normal(0, 0.001, observed.shape)
        weights = rng.uniform(0, 1, 21) * (rng.uniform(0, 1, 21) > 0.3)
        observed[rng.integers(0, 21)] = np.nan
        if case == 0:
            weights[3:] = 0.0  # three points
        if case == 1:
            model[:] = np.outer(np.linspace(0, 1, 21), [1.0, 2.0, 3.0])  # collinear: NaN on both paths
        single = fit_rigid(model, observed, weights)
        batched = fit_rigid(model[None], observed[None], weights[None])
        for a, b in zip(single, batched, strict=True):
            np.testing.assert_allclose(a, b[0], rtol=0, atol=1e-12)
