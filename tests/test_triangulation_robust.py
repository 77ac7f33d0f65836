"""Robust triangulation: outlier rejection, exactness, covariance calibration, rig sizes, score weights."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from mvcap.geometry.camera import Camera, Rig
from mvcap.geometry.triangulation import (
    DEFAULT_THRESHOLD_SIGMAS,
    TriangulationError,
    _project_with_jacobian,
    camera_pairs,
    triangulate_rig,
    triangulate_robust,
)
from mvcap.hand.model import HandModel, forward_kinematics
from mvcap.sim.config import SimulationConfig
from mvcap.sim.detections import simulate_detections
from mvcap.sim.rig import WORKSPACE_CENTER, make_rig

RIG = make_rig(4)


def hand_frames(n_frames: int, seed: int) -> np.ndarray:
    """World keypoints of random hands near the workspace centre, shape (F, 21, 3)."""
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(n_frames, random_state=seed).as_matrix()
    translation = WORKSPACE_CENTER + rng.uniform(-0.05, 0.05, (n_frames, 3))
    angles = rng.uniform(0.0, 0.8, (n_frames, 20))
    return forward_kinematics(HandModel.default(), angles, rotation, translation)


def pixels_of(points: np.ndarray, rig: Rig = RIG) -> np.ndarray:
    """Distorted pixels of world points (..., 3) in every camera, shape (..., C, 2)."""
    return np.moveaxis(rig.project(points), 0, -2)


def with_gross_outliers(
    pixels: np.ndarray, fraction: float, rng: np.random.Generator, low_px: float = 30.0, high_px: float = 200.0
) -> tuple[np.ndarray, np.ndarray]:
    """Move a random ``fraction`` of the detections ``low_px``-``high_px`` away in a random direction."""
    outlier = rng.random(pixels.shape[:-1]) < fraction
    angle = rng.uniform(0.0, 2 * np.pi, outlier.shape)
    radius = rng.uniform(low_px, high_px, outlier.shape)
    offset = radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    return np.where(outlier[..., None], pixels + offset, pixels), outlier


def errors_mm(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return 1e3 * np.linalg.norm(points - truth, axis=-1)


def test_twenty_percent_gross_outliers_with_one_pixel_noise():
    rng = np.random.default_rng(10)
    truth = hand_frames(150, seed=10)  # 3150 points
    pixels, outlier = with_gross_outliers(pixels_of(truth) + rng.normal(0.0, 1.0, (150, 21, 4, 2)), 0.2, rng)

    result = triangulate_robust(RIG, pixels)
    assert result.points.shape == (150, 21, 3) and result.inliers.shape == (150, 21, 4)
    assert result.covariance.shape == (150, 21, 3, 3) and result.n_views.shape == (150, 21)
    found = np.all(np.isfinite(result.points), axis=-1)
    robust = errors_mm(result.points[found], truth[found])
    plain = errors_mm(triangulate_rig(RIG, pixels), truth)
    # The Cramer-Rao RMS of this rig at 1 px is 0.9 mm (tests/test_triangulation.py); with 4 clean views
    # the median error is ~0.8 of it, and with 3 clean views ~20 % more.
    assert np.median(robust) <= 2.0 and np.percentile(robust, 95) <= 5.0
    assert np.percentile(plain, 95) > 20.0
    # Only points with >= 3 of 4 views wrong have no correct pair: 4 * 0.2^3 * 0.8 + 0.2^4 = 2.7 %.
    assert 0.95 <= found.mean() <= 0.995
    # Outliers are recognised; true views are used.
    assert np.mean(~result.inliers[outlier]) > 0.95
    assert np.mean(result.inliers[~outlier & found[..., None]]) > 0.99
    np.testing.assert_array_equal(result.n_views, result.inliers.sum(axis=-1))
    assert np.all(result.n_views[~found] == 0) and np.all(result.n_views[found] >= 2)


def test_simulator_outliers_swaps_and_mirrors():
    # The simulator's three kinds of gross error (box, neighbouring finger, mirrored), 20 % of detections.
    truth = hand_frames(100, seed=11)
    config = SimulationConfig(noise_px=1.0, outlier_fraction=0.2, dropout=0.0, occlusion=False, jitter_ms=0.0)
    detections = simulate_detections(RIG, truth, config, np.random.default_rng(11))
    pixels = np.moveaxis(detections.points, 0, -2)  # (F, 21, C, 2)
    result = triangulate_robust(RIG, pixels, np.moveaxis(detections.scores, 0, -1))
    found = np.all(np.isfinite(result.points), axis=-1)
    robust = errors_mm(result.points[found], truth[found])
    plain = errors_mm(triangulate_rig(RIG, pixels), truth)
    plain = plain[np.isfinite(plain)]
    assert found.mean() > 0.9
    assert np.median(robust) <= 2.0 and np.percentile(robust, 95) <= 5.0
    assert np.percentile(plain, 95) > 4 * np.percentile(robust, 95)


def test_noise_free_exact_outlier_flagged_and_inconsistent_views_nan():
    truth = hand_frames(20, seed=12)
    pixels = pixels_of(truth)
    corrupted = pixels.copy()
    corrupted[:, ::2, 1] += [60.0, -45.0]  # camera 1 wrong at every second keypoint
    result = triangulate_robust(RIG, corrupted)
    np.testing.assert_allclose(result.points, truth, atol=1e-9)
    assert not result.inliers[:, ::2, 1].any() and result.inliers[:, 1::2].all()
    assert result.inliers[:, ::2, [0, 2, 3]].all()
    np.testing.assert_allclose(result.reprojection_error_px[:, ::2, 1], 75.0, atol=1e-6)
    np.testing.assert_allclose(result.reprojection_error_px[:, 1::2], 0.0, atol=1e-6)
    assert np.all(result.n_views[:, ::2] == 3) and np.all(result.n_views[:, 1::2] == 4)
    assert np.all(np.isfinite(result.covariance))

    # Two views that contradict each other: camera 2 sees a point 5 cm off the epipolar plane of (0, 2).
    a, b = 0, 2
    point = truth[0, 5]
    normal = np.cross(RIG.centers[a] - point, RIG.centers[b] - point)
    normal /= np.linalg.norm(normal)
    two = np.full((3, 4, 2), np.nan)
    two[0, a], two[0, b] = pixels[0, 5, a], pixels_of(point + 0.05 * normal)[b]
    two[1, a], two[1, b] = pixels[0, 5, a], pixels[0, 5, b]  # two consistent views: exact
    two[2, 3] = pixels[0, 5, 3]  # one view
    result = triangulate_robust(RIG, two)
    assert np.all(np.isnan(result.points[[0, 2]])) and np.all(np.isnan(result.covariance[[0, 2]]))
    assert not result.inliers[[0, 2]].any() and np.all(result.n_views[[0, 2]] == 0)
    assert np.all(np.isnan(result.reprojection_error_px[[0, 2]]))  # no point, no reprojection
    np.testing.assert_allclose(result.points[1], point, atol=1e-9)
    assert np.all(np.isnan(triangulate_robust(RIG, two, min_views=3).points))


def test_covariance_predicts_the_error_distribution():
    # Mahalanobis distances d^2 = e^T Cov^-1 e of a correctly calibrated covariance are chi2(3): mean 3,
    # variance 6. Over n points the sample mean is within 4 sqrt(6 / n) of 3 and the fraction below the
    # 90 % quantile within 4 sqrt(0.09 / n) of 0.9, except with probability ~1e-4.
    rng = np.random.default_rng(13)
    n = 4000
    truth = WORKSPACE_CENTER + rng.uniform(-0.08, 0.08, (n, 3))
    pixels = pixels_of(truth)
    pixels[: n // 4, 2] = np.nan  # a quarter of the points seen by three cameras only
    sigma = 1.5
    # Scores as inverse-variance factors: a view of score s has noise sigma / sqrt(s).
    scores = rng.uniform(0.3, 1.0, (n, 4))
    noisy = pixels + rng.normal(0.0, 1.0, pixels.shape) * (sigma / np.sqrt(scores))[..., None]
    for weights in (None, scores):
        observed = noisy if weights is not None else pixels + rng.normal(0.0, sigma, pixels.shape)
        result = triangulate_robust(RIG, observed, weights, noise_px=sigma)
        assert np.all(np.isfinite(result.points))
        error = result.points - truth
        distance2 = np.einsum("ni,nij,nj->n", error, np.linalg.inv(result.covariance), error)
        assert abs(distance2.mean() - 3.0) < 4 * np.sqrt(6.0 / n)
        assert abs(np.mean(distance2 < chi2.ppf(0.9, 3)) - 0.9) < 4 * np.sqrt(0.09 / n)
    # Scale: with the same gate (the default one grows with noise_px) the covariance scales with sigma^2.
    gate = DEFAULT_THRESHOLD_SIGMAS * sigma
    doubled = triangulate_robust(RIG, noisy, scores, noise_px=2 * sigma, threshold_px=gate)
    np.testing.assert_allclose(doubled.covariance, 4 * result.covariance, rtol=1e-9)


@pytest.mark.parametrize("n_cameras", [2, 4, 8, 16])
def test_rig_sizes(n_cameras):
    rig = make_rig(n_cameras, seed=3)
    rng = np.random.default_rng(n_cameras)
    truth = WORKSPACE_CENTER + rng.uniform(-0.06, 0.06, (1000, 3))
    pixels = pixels_of(truth, rig)
    exact = triangulate_robust(rig, pixels)
    np.testing.assert_allclose(exact.points, truth, atol=1e-9)
    assert np.all(exact.n_views == n_cameras)
    noisy = pixels + rng.normal(0.0, 1.0, pixels.shape)
    if n_cameras > 2:
        noisy, outlier = with_gross_outliers(noisy, 0.2, rng)
    result = triangulate_robust(rig, noisy)
    found = np.all(np.isfinite(result.points), axis=-1)
    error = errors_mm(result.points[found], truth[found])
    # Per view a ray pins the point to ~ distance / focal * sigma ~ 1 mm; more views average it down.
    assert np.median(error) < 2.0 and np.percentile(error, 95) < (10.0 if n_cameras == 2 else 5.0)
    if n_cameras > 2:
        assert np.mean(~result.inliers[outlier]) > 0.95
    if n_cameras >= 8:
        # With 8 cameras all 28 pairs are tried; with 16, 28 of 120. A point has a correct pair within
        # the budget unless nearly all its views are wrong.
        assert found.mean() > 0.99
        assert result.n_views[found].mean() > 0.75 * n_cameras


def test_cost_grows_at_most_linearly_with_cameras():
    def seconds(n_cameras: int) -> float:
        rig = make_rig(n_cameras, seed=4)
        truth = WORKSPACE_CENTER + np.random.default_rng(0).uniform(-0.06, 0.06, (3000, 3))
        pixels = pixels_of(truth, rig)
        best = np.inf
        for _ in range(3):
            start = time.perf_counter()
            triangulate_robust(rig, pixels, max_pairs=6)
            best = min(best, time.perf_counter() - start)
        return best

    # Linear cost in C would be 4x; allow scheduling noise and the (cheap) quadratic pair bookkeeping.
    assert seconds(16) < 8.0 * seconds(4)


def test_scores_weight_the_views():
    rng = np.random.default_rng(14)
    truth = hand_frames(30, seed=14)
    pixels = pixels_of(truth)
    # Camera 3 is noisy (2.5 px); a wide gate keeps it an inlier, so only its weight decides its pull.
    pixels[..., 3, :] += rng.normal(0.0, 2.5, pixels[..., 3, :].shape)
    scores = np.ones(pixels.shape[:-1])
    equal = triangulate_robust(RIG, pixels, scores, threshold_px=25.0)
    scores[..., 3] = 0.05
    damped = triangulate_robust(RIG, pixels, scores, threshold_px=25.0)
    assert equal.inliers.all() and damped.inliers.all()
    moved_equal = np.sqrt(np.mean(errors_mm(equal.points, truth) ** 2))
    moved_damped = np.sqrt(np.mean(errors_mm(damped.points, truth) ** 2))
    assert moved_damped < 0.3 * moved_equal
    # The down-weighted view also counts less in the covariance.
    assert np.all(np.trace(damped.covariance, axis1=-2, axis2=-1) > np.trace(equal.covariance, axis1=-2, axis2=-1))
    # A score of 0 or NaN drops the view.
    scores[..., 3] = np.nan
    dropped = triangulate_robust(RIG, pixels, scores)
    assert not dropped.inliers[..., 3].any() and np.isnan(dropped.reprojection_error_px[..., 3]).all()


def test_deterministic_and_refine_option():
    rng = np.random.default_rng(15)
    rig = make_rig(8, seed=5)
    truth = WORKSPACE_CENTER + rng.uniform(-0.06, 0.06, (500, 3))
    pixels, _ = with_gross_outliers(pixels_of(truth, rig) + rng.normal(0.0, 1.0, (500, 8, 2)), 0.3, rng)
    first = triangulate_robust(rig, pixels, max_pairs=6, seed=1)  # random part of the pair sample active
    again = triangulate_robust(rig, pixels.copy(), max_pairs=6, seed=1)
    for name in ("points", "inliers", "reprojection_error_px", "n_views", "covariance"):
        assert getattr(first, name).tobytes() == getattr(again, name).tobytes()
    linear = triangulate_robust(rig, pixels, max_pairs=6, seed=1, refine=False)
    both = np.all(np.isfinite(first.points), -1) & np.all(np.isfinite(linear.points), -1)
    assert both.mean() > 0.9
    # Linear and refined solutions differ by a fraction of their own error (DLT is near-optimal).
    np.testing.assert_array_less(np.median(errors_mm(linear.points[both], first.points[both])), 0.5)
    # The refined point has the lower reprojection cost on its inliers.
    def cost(result):
        return np.nansum(np.where(result.inliers, result.reprojection_error_px, 0.0) ** 2, axis=-1)

    same = both & np.all(first.inliers == linear.inliers, axis=-1)
    assert np.all(cost(first)[same] <= cost(linear)[same] + 1e-9)


def test_projection_jacobian_matches_finite_differences():
    rational = Camera(
        name="r",
        image_size=(1280, 720),
        K=np.array([[900.0, 0.4, 650.0], [0.0, 905.0, 355.0], [0.0, 0.0, 1.0]]),
        dist=np.array([0.2, -0.05, 0.001, -0.002, 0.01, 0.3, -0.02, 0.005]),
        R=Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix(),
        t=np.array([0.02, -0.01, 0.8]),
    )
    points = np.random.default_rng(16).uniform(-0.2, 0.2, (50, 3))
    for camera in (RIG.cameras[0], rational):
        pixels, jacobian = _project_with_jacobian(camera, points)
        np.testing.assert_allclose(pixels, camera.project(points), atol=1e-9)
        step = 1e-6
        numeric = np.stack(
            [(camera.project(points + step * e) - camera.project(points - step * e)) / (2 * step) for e in np.eye(3)],
            axis=-1,
        )
        np.testing.assert_allclose(jacobian, numeric, rtol=1e-6, atol=1e-4)
    behind = _project_with_jacobian(rational, np.array([[0.0, 0.0, -5.0]]))
    assert np.all(np.isnan(behind[0])) and np.all(np.isnan(behind[1]))


def test_camera_pairs_and_argument_checks():
    pairs = camera_pairs(make_rig(6))
    assert pairs.shape == (15, 2) and np.all(pairs[:, 0] < pairs[:, 1])
    assert len({tuple(p) for p in pairs.tolist()}) == 15
    assert DEFAULT_THRESHOLD_SIGMAS == pytest.approx(2 * np.sqrt(chi2.ppf(0.99, 2)))

    truth = hand_frames(1, seed=17)[0, 3]
    single = triangulate_robust(RIG, pixels_of(truth))
    assert single.points.shape == (3,) and single.inliers.shape == (4,) and single.n_views.shape == ()
    np.testing.assert_allclose(single.points, truth, atol=1e-9)
    pixels = pixels_of(truth)
    with pytest.raises(TriangulationError, match="pixels must have shape"):
        triangulate_robust(RIG, pixels[:3])
    with pytest.raises(TriangulationError, match="scores"):
        triangulate_robust(RIG, pixels, -np.ones(4))
    with pytest.raises(TriangulationError, match="scores must have shape"):
        triangulate_robust(RIG, pixels, np.ones(3))
    with pytest.raises(TriangulationError, match="threshold_px"):
        triangulate_robust(RIG, pixels, threshold_px=0.0)
    with pytest.raises(TriangulationError, match="noise_px"):
        triangulate_robust(RIG, pixels, noise_px=float("nan"))
    with pytest.raises(TriangulationError, match="min_views"):
        triangulate_robust(RIG, pixels, min_views=1)
    with pytest.raises(TriangulationError, match="max_pairs"):
        triangulate_robust(RIG, pixels, max_pairs=0)
    with pytest.raises(TriangulationError, match="seed"):
        triangulate_robust(RIG, pixels, seed=-1)
