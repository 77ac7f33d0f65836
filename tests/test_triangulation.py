"""Linear triangulation: exactness, accuracy against the Cramer-Rao bound, missing views, weights."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mvcap.geometry.triangulation import (
    count_views,
    extrinsic_matrices,
    normalized_observations,
    reprojection_errors,
    triangulate_dlt,
    triangulate_rig,
)
from mvcap.hand.model import HandModel, forward_kinematics
from mvcap.sim.rig import WORKSPACE_CENTER, make_rig

RIG = make_rig(4)
PROJECTIONS = extrinsic_matrices(RIG)


def hand_frames(n_frames: int, seed: int) -> np.ndarray:
    """World keypoints of random hands near the workspace centre, shape (F, 21, 3)."""
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(n_frames, random_state=seed).as_matrix()
    translation = WORKSPACE_CENTER + rng.uniform(-0.05, 0.05, (n_frames, 3))
    angles = rng.uniform(0.0, 0.8, (n_frames, 20))
    return forward_kinematics(HandModel.default(), angles, rotation, translation)


def pixels_of(points: np.ndarray) -> np.ndarray:
    """Distorted pixels of world points (..., 3) in every camera, shape (..., C, 2)."""
    return np.moveaxis(RIG.project(points), 0, -2)


def test_exact_on_noise_free_data_vectorised():
    truth = hand_frames(30, seed=1)  # (30, 21, 3)
    pixels = pixels_of(truth)  # (30, 21, 4, 2)
    assert pixels.shape == (30, 21, 4, 2) and np.all(np.isfinite(pixels))
    points = triangulate_rig(RIG, pixels)
    assert points.shape == (30, 21, 3)
    np.testing.assert_allclose(points, truth, atol=1e-9)
    # The same through undistorted pixels and K [R | t]: the row scaling makes it scale-free.
    normalized = normalized_observations(RIG, pixels)
    undistorted = np.stack(
        [cam.normalized_to_pixels(normalized[..., c, :], distort=False) for c, cam in enumerate(RIG.cameras)], axis=-2
    )
    np.testing.assert_allclose(triangulate_dlt(RIG.projection_matrices, undistorted), truth, atol=1e-9)
    scaled = PROJECTIONS * np.array([3.0, -0.01, 250.0, 1.0])[:, None, None]
    np.testing.assert_allclose(triangulate_dlt(scaled, normalized), points, atol=1e-12)


def test_noise_matches_the_cramer_rao_bound_of_the_rig():
    # With Gaussian pixel noise sigma, the best unbiased estimate of a point has covariance
    # sigma^2 (J^T J)^-1, J the (2C x 3) Jacobian of its projections. Linear triangulation with
    # normalised coordinates is close to that optimum (~1 % above on this geometry) but cannot beat it.
    rng = np.random.default_rng(2)
    sigma = 1.0
    truth = WORKSPACE_CENTER + rng.uniform(-0.08, 0.08, (3000, 3))
    pixels = pixels_of(truth)
    step = 1e-6
    jacobian = np.stack(
        [(pixels_of(truth + step * axis) - pixels_of(truth - step * axis)) / (2 * step) for axis in np.eye(3)], axis=-1
    ).reshape(len(truth), -1, 3)
    covariance = sigma**2 * np.linalg.inv(np.einsum("nki,nkj->nij", jacobian, jacobian))
    bound_rms = np.sqrt(np.mean(np.trace(covariance, axis1=1, axis2=2)))
    distance = np.linalg.norm(RIG.centers - WORKSPACE_CENTER, axis=1)
    focal = np.array([camera.K[0, 0] for camera in RIG.cameras])
    # Sanity of the bound itself: per view a ray pins two directions to ~distance / focal * sigma.
    per_view = np.mean(distance / focal) * sigma
    assert 0.5 * per_view < bound_rms < 1.5 * per_view

    points = triangulate_rig(RIG, pixels + rng.normal(0.0, sigma, pixels.shape))
    errors = np.linalg.norm(points - truth, axis=-1)
    rms = np.sqrt(np.mean(errors**2))
    # The sample RMS of 3000 points is within ~1.3 % (one sigma) of its expectation.
    assert 0.95 * bound_rms < rms < 1.10 * bound_rms
    # A Gaussian error's median length is 0.67 (1D) to 0.89 (isotropic 3D) of its RMS length.
    assert 0.6 * bound_rms < np.median(errors) < bound_rms < 1.2e-3


def test_fewer_than_two_views_give_nan():
    truth = hand_frames(2, seed=3)
    pixels = pixels_of(truth)
    pixels[0, 3, 1:] = np.nan  # one view left
    pixels[0, 4, :] = np.nan  # none
    pixels[0, 5, 2:] = np.nan  # two views: still exact
    valid = np.ones(pixels.shape[:-1], dtype=bool)
    valid[1, 7, :3] = False  # one valid view
    points = triangulate_rig(RIG, pixels, valid)
    assert np.all(np.isnan(points[0, 3])) and np.all(np.isnan(points[0, 4])) and np.all(np.isnan(points[1, 7]))
    np.testing.assert_allclose(points[0, 5], truth[0, 5], atol=1e-9)
    finite = np.all(np.isfinite(points), axis=-1)
    assert np.count_nonzero(~finite) == 3
    np.testing.assert_allclose(points[finite], truth[finite], atol=1e-9)
    np.testing.assert_array_equal(count_views(np.all(np.isfinite(pixels), axis=-1) & valid)[0, 3:6], [1, 0, 2])


def test_invalid_and_zero_weight_views_are_ignored():
    truth = hand_frames(5, seed=4)
    pixels = pixels_of(truth)
    corrupted = pixels.copy()
    corrupted[:, :, 1] += 80.0  # camera 1 is a gross outlier everywhere
    valid = np.ones(pixels.shape[:-1], dtype=bool)
    valid[:, :, 1] = False
    np.testing.assert_allclose(triangulate_rig(RIG, corrupted, valid), truth, atol=1e-9)
    weights = np.ones(pixels.shape[:-1])
    weights[:, :, 1] = 0.0
    np.testing.assert_allclose(triangulate_rig(RIG, corrupted, weights=weights), truth, atol=1e-9)
    weights[:, :, 1] = np.nan
    np.testing.assert_allclose(triangulate_rig(RIG, corrupted, weights=weights), truth, atol=1e-9)
    # Unweighted, the outlier pulls every point by millimetres; down-weighting it shrinks the pull.
    pulled = np.linalg.norm(triangulate_rig(RIG, corrupted) - truth, axis=-1)
    weights[:, :, 1] = 1e-4
    damped = np.linalg.norm(triangulate_rig(RIG, corrupted, weights=weights) - truth, axis=-1)
    assert np.min(pulled) > 1e-3 and np.max(damped) < 0.05 * np.min(pulled)


def test_weights_are_relative():
    rng = np.random.default_rng(5)
    truth = hand_frames(4, seed=5)
    pixels = pixels_of(truth) + rng.normal(0.0, 1.0, (4, 21, 4, 2))
    weights = rng.uniform(0.2, 1.0, (4, 21, 4))
    points = triangulate_rig(RIG, pixels, weights=weights)
    np.testing.assert_allclose(triangulate_rig(RIG, pixels, weights=7.5 * weights), points, atol=1e-12)
    assert np.max(np.abs(points - triangulate_rig(RIG, pixels))) > 1e-6  # weights do change the answer
    with pytest.raises(ValueError, match="non-negative"):
        triangulate_rig(RIG, pixels, weights=-weights)


def test_single_point_and_shape_checks():
    truth = hand_frames(1, seed=6)[0, 8]
    normalized = normalized_observations(RIG, pixels_of(truth))
    assert triangulate_dlt(PROJECTIONS, normalized).shape == (3,)
    np.testing.assert_allclose(triangulate_dlt(PROJECTIONS, normalized), truth, atol=1e-9)
    with pytest.raises(ValueError, match="4 cameras"):
        triangulate_dlt(PROJECTIONS, normalized[:3])
    with pytest.raises(ValueError, match=r"\(C, 3, 4\)"):
        triangulate_dlt(PROJECTIONS[:, :2], normalized)


def test_reprojection_errors():
    truth = hand_frames(3, seed=7)
    pixels = pixels_of(truth)
    errors = reprojection_errors(RIG, truth, pixels)
    assert errors.shape == (3, 21, 4)
    np.testing.assert_allclose(errors, 0.0, atol=1e-6)
    shifted = pixels.copy()
    shifted[1, 2, 3] += [3.0, -4.0]
    shifted[0, 0, 0] = np.nan
    points = truth.copy()
    points[2, 5] = np.nan
    points[2, 6] = RIG.centers[1] - 0.1 * (WORKSPACE_CENTER - RIG.centers[1])  # behind camera 1
    errors = reprojection_errors(RIG, points, shifted)
    assert errors[1, 2, 3] == pytest.approx(5.0, abs=1e-6)
    assert np.isnan(errors[0, 0, 0]) and np.all(np.isnan(errors[2, 5]))
    assert errors[2, 6, 1] == np.inf
    others = np.ones(errors.shape, dtype=bool)
    others[1, 2, 3] = others[0, 0, 0] = False
    others[2, 5:7] = False
    np.testing.assert_allclose(errors[others], 0.0, atol=1e-6)
