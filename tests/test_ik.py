"""Finger inverse kinematics (LS baseline): Jacobian, recovery, limits, accept-if-better, missing data."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from scipy.optimize import OptimizeResult
from scipy.spatial.transform import Rotation

from mvcap.hand.ik_lm import FINGERTIP_KEYPOINTS, finger_jacobian, ik_lm
from mvcap.hand.model import (
    DIP_PIP_RATIO,
    FINGER_KEYPOINTS,
    JOINT_LIMITS,
    JOINT_NAMES,
    HandModel,
    finger_forward_kinematics,
    forward_kinematics,
    within_limits,
)
from mvcap.hand.objective import hand_error
from mvcap.hand.palm_pose import ls_palm_pose

MODEL = HandModel.default()


def random_case(model: HandModel, seed: int, margin: float = 0.05, start_offset: float = 0.1):
    """A random palm pose, true free angles inside the limits and a start near them."""
    rng = np.random.default_rng(seed)
    lower, upper = model.free_limits.T
    truth = rng.uniform(lower + margin, upper - margin)
    rotation = Rotation.random(random_state=seed).as_matrix()
    translation = rng.uniform(-0.3, 0.3, 3)
    start = np.clip(truth + rng.uniform(-start_offset, start_offset, truth.shape), lower, upper)
    return rotation, translation, truth, start


@pytest.mark.parametrize("side", ["right", "left"])
def test_analytic_jacobian(side):
    model = HandModel.default(side)
    rng = np.random.default_rng(1)
    angles = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (6, 20)).reshape(6, 5, 4)
    positions, jacobian = finger_jacobian(model, angles)
    assert positions.shape == (6, 5, 3, 3) and jacobian.shape == (6, 5, 3, 3, 4)
    np.testing.assert_allclose(positions, finger_forward_kinematics(model, angles), atol=1e-15)
    step = 1e-6
    numeric = np.stack(
        [
            (
                finger_forward_kinematics(model, angles + step * axis)
                - finger_forward_kinematics(model, angles - step * axis)
            )
            / (2 * step)
            for axis in np.eye(4)
        ],
        axis=-1,
    )
    # Central differences err by ~L step^2 / 6 ~ 1e-14 plus rounding ~1e-17 / step.
    np.testing.assert_allclose(jacobian, numeric, atol=1e-9)


@pytest.mark.parametrize("couple_dip", [True, False])
def test_recovers_joint_angles_from_noise_free_observations(couple_dip):
    model = MODEL.replace(couple_dip=couple_dip)
    for seed in range(15):
        rotation, translation, truth, start = random_case(model, seed)
        observed = forward_kinematics(model, model.expand(truth), rotation, translation)
        result = ik_lm(model, rotation, translation, observed, None, start)
        np.testing.assert_allclose(result.free, truth, atol=1e-4)
        assert result.free.shape == truth.shape and result.angles.shape == (20,)
        np.testing.assert_allclose(result.angles, model.expand(result.free))
        assert result.success and 0 < result.nfev <= 100
        assert result.error < 1e-14 and result.error <= result.initial_error
        assert result.initial_error == pytest.approx(
            float(hand_error(model, rotation, translation, model.expand(start), observed))
        )


def test_respects_the_joint_limits():
    rotation, translation, truth, _ = random_case(MODEL, seed=20)
    beyond = truth.copy()
    index_mcp = list(model_free_names()).index("index_mcp_flex")
    middle_abd = list(model_free_names()).index("middle_mcp_abd")
    beyond[index_mcp] = np.deg2rad(110.0)  # limit 90
    beyond[middle_abd] = np.deg2rad(-25.0)  # limit -15
    observed = forward_kinematics(MODEL, MODEL.expand(beyond), rotation, translation)
    start = np.clip(beyond, *MODEL.free_limits.T)
    start[index_mcp] = 0.5
    result = ik_lm(MODEL, rotation, translation, observed, None, start)
    assert within_limits(result.angles)
    assert result.free[index_mcp] == pytest.approx(np.deg2rad(90.0), abs=1e-6)
    assert result.free[middle_abd] == pytest.approx(np.deg2rad(-15.0), abs=1e-6)
    # An initial guess outside the limits is clipped into them first.
    outside = truth + 1.0
    assert within_limits(ik_lm(MODEL, rotation, translation, observed, None, outside).angles)


def model_free_names() -> list[str]:
    return [JOINT_NAMES[j] for j in range(20) if MODEL.free(np.eye(20)[j]).any()]


def test_never_increases_the_error():
    rng = np.random.default_rng(30)
    for seed in range(20):
        rotation, translation, truth, start = random_case(MODEL, seed + 100, start_offset=0.8)
        observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
        observed += rng.normal(0.0, 0.003, observed.shape)
        result = ik_lm(MODEL, rotation, translation, observed, None, start, max_nfev=3)
        assert result.error <= result.initial_error
        assert result.error == pytest.approx(
            float(hand_error(MODEL, rotation, translation, result.angles, observed)), rel=1e-12
        )
    # Start at the exact answer on the lower limits: the optimiser moves x0 strictly inside the bounds,
    # which cannot improve on e = 0, so the start itself must come back.
    rotation, translation = np.eye(3), np.zeros(3)
    observed = forward_kinematics(MODEL, np.zeros(20), rotation, translation)
    result = ik_lm(MODEL, rotation, translation, observed, None, np.zeros(16))
    assert result.error == result.initial_error == 0.0 and result.success
    np.testing.assert_array_equal(result.free, np.zeros(16))


def test_returns_the_start_if_the_optimiser_ends_worse(monkeypatch):
    rotation, translation, truth, start = random_case(MODEL, seed=40)
    observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)

    def worse(fun, x0, **kwargs):
        return OptimizeResult(x=np.clip(x0 + 0.5, *kwargs["bounds"]), nfev=7, status=0, success=False)

    monkeypatch.setattr(scipy.optimize, "least_squares", worse)  # ik_lm imports it when called
    result = ik_lm(MODEL, rotation, translation, observed, None, start)
    np.testing.assert_array_equal(result.free, start)
    assert result.error == result.initial_error and result.nfev == 7 and not result.success


def test_missing_fingertips():
    rotation, translation, truth, start = random_case(MODEL, seed=50)
    observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
    observed[FINGERTIP_KEYPOINTS] = np.nan
    result = ik_lm(MODEL, rotation, translation, observed, None, start)
    # The DIP keypoint fixes a coupled finger; the thumb's IP angle only moves its tip.
    thumb_ip = model_free_names().index("thumb_ip_flex")
    recovered = np.arange(16) != thumb_ip
    np.testing.assert_allclose(result.free[recovered], truth[recovered], atol=1e-4)
    assert result.free[thumb_ip] == start[thumb_ip]
    # Weight 0 is the same as a NaN observation.
    clean = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
    weights = np.ones(21)
    weights[FINGERTIP_KEYPOINTS] = 0.0
    np.testing.assert_allclose(ik_lm(MODEL, rotation, translation, clean, weights, start).free, result.free, atol=1e-12)


def test_unobserved_finger_keeps_its_initial_angles():
    rotation, translation, truth, start = random_case(MODEL, seed=60)
    observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
    observed[FINGER_KEYPOINTS[3, 1:]] = np.nan  # the ring finger's PIP, DIP and tip
    result = ik_lm(MODEL, rotation, translation, observed, None, start)
    ring = np.array([name.startswith("ring") for name in model_free_names()])
    np.testing.assert_array_equal(result.free[ring], start[ring])
    np.testing.assert_allclose(result.free[~ring], truth[~ring], atol=1e-4)
    # Nothing observed on any finger: nothing to do.
    observed[FINGER_KEYPOINTS[:, 1:].ravel()] = np.nan
    result = ik_lm(MODEL, rotation, translation, observed, None, start)
    np.testing.assert_array_equal(result.free, start)
    assert result.nfev == 0 and result.error == result.initial_error


def test_fingertips_only():
    for seed in range(70, 76):
        rotation, translation, truth, start = random_case(MODEL, seed=seed)
        observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
        corrupted = observed.copy()
        not_tips = FINGER_KEYPOINTS[:, 1:-1].ravel()
        corrupted[not_tips] += 0.05  # ignored by the tip-only fit
        result = ik_lm(MODEL, rotation, translation, corrupted, None, start, fingertips_only=True)
        clean = ik_lm(MODEL, rotation, translation, observed, None, start, fingertips_only=True)
        np.testing.assert_array_equal(result.free, clean.free)
        # Each tip has 3 coordinates for 3 angles (4 on the thumb): the tips are matched exactly, though
        # the angles need not be the true ones. 15 residuals for 16 unknowns must still converge fast. "Exactly":
        # within 1 um, a thousandth of the triangulation noise (where the optimiser stops below that depends on
        # the CPU's rounding: 1e-10 m here, 1.2e-7 m with older SIMD kernels).
        tips = forward_kinematics(MODEL, result.angles, rotation, translation)[FINGERTIP_KEYPOINTS]
        np.testing.assert_allclose(tips, observed[FINGERTIP_KEYPOINTS], rtol=0, atol=1e-6)
        # With one more unknown than residuals the optimiser drifts along the null space once the tips fit, and
        # whether its step test ends it within 20 evaluations depends on rounding (here it does; with older SIMD
        # kernels some cases run to the 100-evaluation cap at 1e-14 m^2): the fit above is what must hold.
        assert result.nfev <= 100
        assert result.error <= result.initial_error and result.error < len(FINGERTIP_KEYPOINTS) * 1e-12
        assert within_limits(result.angles)


def test_accepts_all_twenty_angles_as_start():
    rotation, translation, truth, start = random_case(MODEL, seed=80)
    observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
    full = MODEL.expand(start)
    full[7] = 1.3  # a coupled DIP: ignored
    result = ik_lm(MODEL, rotation, translation, observed, None, full)
    np.testing.assert_allclose(result.free, ik_lm(MODEL, rotation, translation, observed, None, start).free, atol=0)
    assert result.angles[7] == pytest.approx(DIP_PIP_RATIO * result.angles[6])
    with pytest.raises(ValueError, match="initial angles"):
        ik_lm(MODEL, rotation, translation, observed, None, np.zeros(12))


def test_noisy_observations_fit_at_least_as_well_as_the_truth():
    # Least squares from near the truth converges to the local minimum next to it, whose error is at
    # most the error of the true angles (which fit the noise worse by the ~16 absorbed degrees of freedom).
    rng = np.random.default_rng(90)
    for seed in range(10):
        rotation, translation, truth, start = random_case(MODEL, seed + 200)
        observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
        observed += rng.normal(0.0, 0.002, observed.shape)
        result = ik_lm(MODEL, rotation, translation, observed, None, start)
        truth_error = float(hand_error(MODEL, rotation, translation, MODEL.expand(truth), observed))
        assert result.error <= truth_error
        # Expected e at the truth: 63 squared N(0, sigma^2) terms; the fit absorbs at most 16 of them.
        assert result.error > 0.2 * 63 * 0.002**2


def test_two_step_iteration_decreases_the_error():
    rng = np.random.default_rng(100)
    rotation, translation, truth, _ = random_case(MODEL, seed=100)
    observed = forward_kinematics(MODEL, MODEL.expand(truth), rotation, translation)
    observed += rng.normal(0.0, 0.002, observed.shape)
    free = np.clip(truth + rng.normal(0.0, 0.2, 16), *MODEL.free_limits.T)
    errors = []
    for _ in range(4):
        rotation_fit, translation_fit = ls_palm_pose(MODEL, MODEL.expand(free), observed)
        errors.append(float(hand_error(MODEL, rotation_fit, translation_fit, MODEL.expand(free), observed)))
        result = ik_lm(MODEL, rotation_fit, translation_fit, observed, None, free)
        errors.append(result.error)
        free = result.free
    assert np.all(np.diff(errors) <= 1e-18)
    assert errors[-1] < 0.5 * errors[0]
