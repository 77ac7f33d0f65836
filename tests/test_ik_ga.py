"""Finger inverse kinematics by the genetic algorithm: recovery, elitism, determinism, prior, variants."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvcap.hand.ik_ga import ik_ga
from mvcap.hand.model import FINGER_KEYPOINTS, JOINT_LIMITS, HandModel, forward_kinematics
from mvcap.hand.objective import hand_error, unobserved_joints

MODEL = HandModel.default()


def random_case(model: HandModel, seed: int, noise: float = 0.0):
    """A random palm pose and hand state inside the limits, and its (noisy) keypoints."""
    rng = np.random.default_rng(seed)
    free = rng.uniform(model.free_limits[:, 0] + 0.05, model.free_limits[:, 1] - 0.05)
    truth = model.expand(free)
    rotation = Rotation.random(random_state=seed).as_matrix()
    translation = rng.uniform(-0.3, 0.3, 3)
    observed = forward_kinematics(model, truth, rotation, translation) + rng.normal(0, noise, (21, 3))
    return rotation, translation, truth, observed


def rmse_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.rad2deg(np.sqrt(np.mean((a - b) ** 2))))


@pytest.mark.parametrize("side", ["right", "left"])
def test_recovers_a_random_state_from_the_all_zero_hand(side):
    # The paper's hard case for one frame: the start (all zero) is far from the truth on every joint.
    model = HandModel.default(side)
    for seed in range(5):
        rotation, translation, truth, observed = random_case(model, seed, noise=0.0005)
        result = ik_ga(model, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), seed=seed)
        # The recovery criterion (RMSE <= 5 deg). 0.5 mm noise on 25-45 mm segments moves a joint by
        # ~1 deg and the 8-bit grid adds <= 0.35 deg; the default budget (40 generations, patience 8) leaves
        # the 4-angle thumb a few degrees short from the zero start on some cases (tracking seeds it near).
        assert rmse_deg(result.angles, truth) < 5.0, seed
        assert hand_error(model, rotation, translation, result.angles, observed) <= 2.0 * hand_error(
            model, rotation, translation, truth, observed)
        longer = ik_ga(model, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), seed=seed,
                       generations=100, patience=20)
        assert rmse_deg(longer.angles, truth) < 2.5, seed


def test_best_never_worse_than_the_seeds_and_the_fitness_is_e():
    rotation, translation, truth, observed = random_case(MODEL, 7, noise=0.001)
    result = ik_ga(MODEL, rotation, translation, observed, np.ones(21), truth[None], generations=3, seed=1)
    assert np.all(result.fitness <= result.seed_fitness)
    # The five fingers' fitness plus the palm keypoints (which the angles do not move) is the frame's e.
    palm_only = np.zeros(21)
    palm_only[[0, 1, 5, 9, 13, 17]] = 1.0
    palm_term = hand_error(MODEL, rotation, translation, result.angles, observed, palm_only)
    e = hand_error(MODEL, rotation, translation, result.angles, observed)
    assert result.fitness.sum() + palm_term == pytest.approx(e, rel=1e-9)


def test_same_seed_same_angles_and_different_seeds_still_agree():
    rotation, translation, _, observed = random_case(MODEL, 3, noise=0.001)
    runs = [ik_ga(MODEL, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), seed=s) for s in (4, 4, 5)]
    assert np.array_equal(runs[0].angles, runs[1].angles) and runs[0].evaluations == runs[1].evaluations
    assert not np.array_equal(runs[0].angles, runs[2].angles)
    assert rmse_deg(runs[0].angles, runs[2].angles) < 3.0


def test_truncated_error_ignores_a_gross_outlier():
    rotation, translation, truth, observed = random_case(MODEL, 11, noise=0.0005)
    corrupted = observed.copy()
    corrupted[8] += [0.05, -0.04, 0.03]  # the index tip, 7 cm away
    plain = ik_ga(MODEL, rotation, translation, corrupted, np.ones(21), np.zeros((1, 20)), seed=2)
    robust = ik_ga(MODEL, rotation, translation, corrupted, np.ones(21), np.zeros((1, 20)), radius=0.01, seed=2)
    index = slice(4, 8)
    assert rmse_deg(robust.angles[index], truth[index]) < 3.0
    assert rmse_deg(plain.angles[index], truth[index]) > 2 * rmse_deg(robust.angles[index], truth[index])


def test_unobserved_joints_are_held_at_the_prior():
    rotation, translation, truth, observed = random_case(MODEL, 5, noise=0.0005)
    weights = np.ones(21)
    weights[FINGER_KEYPOINTS[2, 2:]] = 0.0  # middle finger DIP and tip occluded: its PIP flexion is unobserved
    unobserved = unobserved_joints(weights)
    assert np.flatnonzero(unobserved).tolist() == [10, 11]  # middle PIP and (coupled) DIP
    prior = truth + 0.3  # theta(t-1), 17 deg away
    prior = np.clip(prior, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
    result = ik_ga(MODEL, rotation, translation, observed, weights, np.zeros((1, 20)), prior_mean=prior,
                   prior_weights=1e-4 * unobserved, seed=3)
    resolution = np.ptp(JOINT_LIMITS[10]) / 255
    assert abs(result.angles[10] - prior[10]) <= resolution
    observed_joints = ~unobserved
    assert rmse_deg(result.angles[observed_joints], truth[observed_joints]) < 3.0


def test_fingertips_only_uses_only_the_tips():
    rotation, translation, _, observed = random_case(MODEL, 9, noise=0.0)
    corrupted = observed.copy()
    corrupted[FINGER_KEYPOINTS[:, 1:3].ravel()] += 0.05
    a = ik_ga(MODEL, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), fingertips_only=True, seed=1)
    b = ik_ga(MODEL, rotation, translation, corrupted, np.ones(21), np.zeros((1, 20)), fingertips_only=True, seed=1)
    assert np.array_equal(a.angles, b.angles)
    tips = forward_kinematics(MODEL, a.angles, rotation, translation)[FINGER_KEYPOINTS[:, 3]]
    # The tips fit (several joint solutions can), to the grid's resolution: ~0.35 deg over ~90 mm is ~0.6 mm.
    assert np.max(np.linalg.norm(tips - observed[FINGER_KEYPOINTS[:, 3]], axis=1)) < 0.003


def test_uncoupled_model_has_free_dips():
    model = HandModel.default().replace(couple_dip=False)
    rotation, translation, truth, observed = random_case(model, 2, noise=0.0005)
    result = ik_ga(model, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), seed=1)
    assert rmse_deg(result.angles, truth) < 4.0
    assert not np.allclose(result.angles[7], 2 / 3 * result.angles[6])


@pytest.mark.parametrize("bad", [{"bits": 0}, {"bits": 21}, {"population": 2}, {"elite": 0}, {"patience": 0},
                                 {"mutation_rate": 1.5}, {"crossover_rate": -0.1}])
def test_invalid_settings(bad):
    rotation, translation, _, observed = random_case(MODEL, 1)
    with pytest.raises(ValueError):
        ik_ga(MODEL, rotation, translation, observed, np.ones(21), np.zeros((1, 20)), **bad)
