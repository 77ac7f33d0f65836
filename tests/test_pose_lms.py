"""Least-median-of-squares palm pose (Wu & Huang 1999, Sec. 3.2): breakdown, out-of-date model, 2D-3D, Haralick."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvcap.geometry.pose import PoseError, haralick_pose, lms_pose_2d, lms_rigid, required_subsets
from mvcap.hand.model import JOINT_LIMITS, PALM_KEYPOINTS, HandModel, forward_kinematics
from mvcap.hand.palm_pose import lms_palm_pose, ls_palm_pose
from mvcap.sim.rig import WORKSPACE_CENTER, make_rig

HAND = HandModel.default()
#: 1 px at 0.8 m with a ~800 px focal length is ~1 mm; per axis 1 mm / sqrt(3).
NOISE_M = 1e-3 / np.sqrt(3.0)


def rotation_error_deg(estimated: np.ndarray, truth: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(estimated @ truth.T).magnitude()))


def random_hand(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Moderate random joint angles (so the hand is not a flat, nearly degenerate set) and a random pose."""
    angles = HAND.expand(HAND.free(rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]) * 0.5))
    rotation = Rotation.random(random_state=rng).as_matrix()
    translation = WORKSPACE_CENTER + rng.uniform(-0.1, 0.1, 3)
    return angles, rotation, translation


def with_gross_outliers(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Replace round(fraction * N) points by ones 3-10 cm away in random directions (wrong detections)."""
    corrupted = points.copy()
    chosen = rng.choice(points.shape[0], round(fraction * points.shape[0]), replace=False)
    directions = rng.normal(size=(chosen.size, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    corrupted[chosen] += directions * rng.uniform(0.03, 0.10, (chosen.size, 1))
    return corrupted


def test_subset_count_formula_and_exhaustive_cap():
    assert required_subsets(0.5, 0.99, 3) == 35  # log(0.01) / log(1 - 1/8) = 34.5
    assert required_subsets(0.5, 0.99, 4) == 72
    assert required_subsets(0.0, 0.99, 3) == 1
    rng = np.random.default_rng(1)
    model = rng.normal(size=(6, 3))
    result = lms_rigid(model, model + 1.0)
    assert result.n_subsets == 20  # C(6, 3) = 20 < 35: all of them
    assert lms_rigid(model, model + 1.0, n_subsets=7).n_subsets == 7


def test_noise_free_data_with_40_percent_outliers_is_exact():
    rng = np.random.default_rng(2)
    angles, rotation, translation = random_hand(rng)
    model = forward_kinematics(HAND, angles)
    clean = model @ rotation.T + translation
    observed = with_gross_outliers(clean, 0.4, rng)
    result = lms_rigid(model, observed)
    np.testing.assert_allclose(result.rotation, rotation, atol=1e-9)
    np.testing.assert_allclose(result.translation, translation, atol=1e-9)
    np.testing.assert_array_equal(result.inliers, np.all(observed == clean, axis=1))


def breakdown_errors(fraction: float, trials: int, seed: int) -> np.ndarray:
    """Median (over trials) rotation error (deg) and translation error (mm) of LS and LMS: shape (2, 2)."""
    rng = np.random.default_rng(seed)
    errors = []
    for trial in range(trials):
        angles, rotation, translation = random_hand(rng)
        truth = forward_kinematics(HAND, angles, rotation, translation)
        observed = with_gross_outliers(truth + rng.normal(0.0, NOISE_M, truth.shape), fraction, rng)
        ls_rotation, ls_translation = ls_palm_pose(HAND, angles, observed)
        lms = lms_palm_pose(HAND, angles, observed, seed=trial)
        errors.append(
            [
                [rotation_error_deg(ls_rotation, rotation), 1e3 * np.linalg.norm(ls_translation - translation)],
                [rotation_error_deg(lms.rotation, rotation), 1e3 * np.linalg.norm(lms.translation - translation)],
            ]
        )
    return np.median(np.array(errors), axis=0)


def test_breakdown_sweep_ls_breaks_early_lms_holds_to_40_percent():
    # The LS error grows with the outliers' pull (k outliers of ~6 cm among 21 points shift the centroid by
    # ~k * 6 cm / 21 in random directions); LMS stays at the noise level (~0.3 mm, ~0.3 deg) while fewer than
    # half of the points are outliers. 50 % is 10 of 21 points (11 inliers: LMS still holds); at 60 %
    # (13 outliers) the median residual is an outlier's and LMS breaks down like LS.
    fractions = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    results = {fraction: breakdown_errors(fraction, 40, seed=10 + index) for index, fraction in enumerate(fractions)}
    for fraction in fractions[:-1]:
        lms_rotation, lms_translation = results[fraction][1]
        assert lms_rotation <= 1.0 and lms_translation <= 2.0, (fraction, results[fraction])
    assert results[0.0][0][0] <= 1.0 and results[0.0][0][1] <= 1.0  # LS is fine without outliers
    assert results[0.1][0][0] >= 2.0 and results[0.1][0][1] >= 3.0  # LS already clearly worse at 10 %
    assert results[0.2][0][0] >= 3.0 and results[0.2][0][1] >= 5.0
    assert results[0.6][1][0] >= 5.0 and results[0.6][1][1] >= 10.0


def test_out_of_date_model_the_papers_experiment():
    # The hand flexes and abducts three fingers strongly while the model still has all joint angles 0: the
    # 9 moved finger keypoints become outliers of the LMS fit, the 12 others (palm, thumb, pinky) still fit.
    rng = np.random.default_rng(3)
    rotation_errors = []
    for _ in range(20):
        truth_angles = np.zeros((5, 4))
        truth_angles[1:4, 0] = np.deg2rad(rng.uniform(50.0, 80.0, 3))  # MCP flexion of index, middle, ring
        truth_angles[1:4, 1] = np.deg2rad(rng.choice([-1.0, 1.0], 3) * rng.uniform(8.0, 15.0, 3))  # abduction
        truth_angles[1:4, 2] = np.deg2rad(rng.uniform(60.0, 100.0, 3))  # PIP
        truth_angles = HAND.expand(HAND.free(truth_angles.ravel()))
        rotation = Rotation.random(random_state=rng).as_matrix()
        translation = WORKSPACE_CENTER + rng.uniform(-0.1, 0.1, 3)
        truth = forward_kinematics(HAND, truth_angles, rotation, translation)
        observed = truth + rng.normal(0.0, NOISE_M, truth.shape)
        stale = np.zeros(20)
        ls_rotation, _ = ls_palm_pose(HAND, stale, observed)
        lms = lms_palm_pose(HAND, stale, observed)
        assert np.all(lms.inliers[PALM_KEYPOINTS])
        assert not np.any(lms.inliers[[7, 8, 11, 12, 15, 16]])  # flexed fingertips and DIPs
        rotation_errors.append([rotation_error_deg(ls_rotation, rotation), rotation_error_deg(lms.rotation, rotation)])
    rotation_errors = np.array(rotation_errors)
    assert np.max(rotation_errors[:, 1]) <= 2.0
    assert np.min(rotation_errors[:, 0]) > 5.0


def test_weights_zero_excludes_points_and_determinism():
    rng = np.random.default_rng(4)
    angles, rotation, translation = random_hand(rng)
    truth = forward_kinematics(HAND, angles, rotation, translation) + rng.normal(0.0, NOISE_M, (21, 3))
    observed = with_gross_outliers(truth, 0.3, rng)
    first = lms_palm_pose(HAND, angles, observed, seed=5)
    again = lms_palm_pose(HAND, angles, observed, seed=5)
    assert first.rotation.tobytes() == again.rotation.tobytes()
    assert first.translation.tobytes() == again.translation.tobytes()
    np.testing.assert_array_equal(first.inliers, again.inliers)
    weights = np.ones(21)
    weights[[0, 5]] = 0.0
    observed_missing = observed.copy()
    observed_missing[9] = np.nan
    weighted = lms_palm_pose(HAND, angles, observed_missing, weights, seed=5)
    assert not weighted.inliers[[0, 5, 9]].any()
    assert rotation_error_deg(weighted.rotation, rotation) <= 1.0


def test_degenerate_inputs_give_nan_not_exceptions():
    rng = np.random.default_rng(6)
    for model, observed in [
        (rng.normal(size=(2, 3)), rng.normal(size=(2, 3))),  # too few points
        (np.outer(np.arange(6.0), [1.0, 2.0, 3.0]), rng.normal(size=(6, 3))),  # collinear model
        (rng.normal(size=(5, 3)), np.full((5, 3), np.nan)),  # nothing observed
    ]:
        result = lms_rigid(model, observed)
        assert np.all(np.isnan(result.rotation)) and np.all(np.isnan(result.translation))
        assert not result.inliers.any()
    with pytest.raises(PoseError, match="shape"):
        lms_rigid(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(PoseError, match="outlier_fraction"):
        lms_rigid(np.zeros((4, 3)), np.zeros((4, 3)), outlier_fraction=1.0)
    with pytest.raises(PoseError, match="non-negative"):
        lms_rigid(np.zeros((4, 3)), np.zeros((4, 3)), -np.ones(4))


def hand_in_rig(rng: np.random.Generator):
    rig = make_rig(4, seed=0)
    angles, rotation, translation = random_hand(rng)
    model = forward_kinematics(HAND, angles)
    return rig, model, rotation, translation, model @ rotation.T + translation


def test_haralick_exact_from_default_depths_single_and_multi_view():
    rng = np.random.default_rng(7)
    rig, model, rotation, translation, world = hand_in_rig(rng)
    camera = rig.cameras[0]
    in_camera = camera.world_to_camera(world)
    rays = in_camera / in_camera[:, 2:3]
    fitted_rotation, fitted_translation, iterations = haralick_pose(model, rays)
    np.testing.assert_allclose(fitted_rotation, camera.R @ rotation, atol=1e-9)
    np.testing.assert_allclose(fitted_translation, camera.R @ translation + camera.t, atol=1e-9)
    assert iterations < 100
    # Multi-view form: every camera's rays in the world, from its centre.
    origins = np.concatenate([np.broadcast_to(cam.center, (21, 3)) for cam in rig.cameras])
    world_rays = np.concatenate(
        [(cam.world_to_camera(world) / cam.world_to_camera(world)[:, 2:3]) @ cam.R for cam in rig.cameras]
    )
    fitted_rotation, fitted_translation, _ = haralick_pose(np.tile(model, (4, 1)), world_rays, origins=origins)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-9)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-9)
    # Batched and degenerate (collinear) inputs.
    batch_rotation, _, batch_iterations = haralick_pose(np.stack([model, model]), np.stack([rays, rays]))
    np.testing.assert_allclose(batch_rotation[1], camera.R @ rotation, atol=1e-9)
    assert batch_iterations.shape == (2,)
    line = np.outer(np.arange(5.0), [0.01, 0.0, 0.0])
    assert np.all(np.isnan(haralick_pose(line, rays[:5])[0]))


def test_lms_pose_2d_single_and_multi_view_with_30_percent_outliers():
    rng = np.random.default_rng(8)
    rig, model, rotation, translation, world = hand_in_rig(rng)
    pixels = rig.project(world) + rng.normal(0.0, 1.0, (4, 21, 2))
    corrupted = pixels.copy()
    wrong = rng.choice(21, 6, replace=False)  # 29 %
    corrupted[0, wrong] += rng.uniform(40.0, 150.0, (6, 2)) * rng.choice([-1.0, 1.0], (6, 2))

    single = lms_pose_2d(model, rig.cameras[0], corrupted[0])
    assert single.inliers.shape == (21,) and not single.inliers[wrong].any()
    # One view with 1 px noise: ~1 deg and a few mm along the line of sight (the hand spans ~150 px).
    assert rotation_error_deg(single.rotation, rotation) <= 2.0
    assert np.linalg.norm(single.translation - translation) <= 0.008
    assert 0.5 <= single.scale <= 5.0  # ~1.4826 (1 + 5/17) * 1.18 px for 2D unit-sigma noise

    multi = lms_pose_2d(model, rig, corrupted)
    assert multi.inliers.shape == (4, 21) and not multi.inliers[0, wrong].any()
    assert multi.inliers[1:].sum() >= 60
    assert rotation_error_deg(multi.rotation, rotation) <= 1.0
    assert np.linalg.norm(multi.translation - translation) <= 0.002
    # Least squares on all observations is pulled away by the same outliers.
    usable = np.ones((4, 21), dtype=bool)
    ls = lms_pose_2d(model, rig, corrupted, cutoff=1e9)  # every observation an inlier: the plain LS refit
    assert ls.inliers.all() and usable.all()
    assert rotation_error_deg(ls.rotation, rotation) > rotation_error_deg(multi.rotation, rotation)
    # Deterministic; missing views and too few observations.
    again = lms_pose_2d(model, rig, corrupted)
    assert again.rotation.tobytes() == multi.rotation.tobytes()
    sparse = np.full((4, 21, 2), np.nan)
    sparse[1, :3] = pixels[1, :3]
    assert np.all(np.isnan(lms_pose_2d(model, rig, sparse).rotation))
    with pytest.raises(PoseError, match="pixels"):
        lms_pose_2d(model, rig, pixels[0])


def test_a_failed_fit_is_falsy_and_says_why() -> None:
    rng = np.random.default_rng(3)
    model = rng.normal(size=(8, 3))
    found = lms_rigid(model, model + 0.1, seed=0)
    assert found and found.failure is None
    too_few = lms_rigid(model[:2], model[:2], seed=0)
    assert not too_few and too_few.failure == "2 usable correspondences (need 3)"
    assert np.isnan(too_few.rotation).all()
    line = np.outer(np.arange(6.0), [1.0, 2.0, 3.0])
    collinear = lms_rigid(line, line + 1.0, seed=0)
    assert not collinear and "collinear" in collinear.failure
