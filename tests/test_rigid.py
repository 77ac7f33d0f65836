"""The similarity fit of mvcap.geometry.rigid (Umeyama 1991): exact recovery, reflections, noise, residuals."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mvcap.geometry.rigid import fit_rigid, fit_similarity


def _points(rng: np.random.Generator, n: int = 12) -> np.ndarray:
    return rng.normal(size=(n, 3))


def test_fit_similarity_recovers_scale_rotation_and_translation() -> None:
    rng = np.random.default_rng(0)
    source = _points(rng)
    rotation = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    translation = np.array([0.5, -2.0, 3.0])
    target = 2.5 * source @ rotation.T + translation
    scale, fitted_rotation, fitted_translation, residuals = fit_similarity(source, target)
    assert np.isclose(scale, 2.5, rtol=1e-12)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(fitted_translation, translation, atol=1e-12)
    assert residuals.shape == (len(source),)
    np.testing.assert_allclose(residuals, 0.0, atol=1e-12)


def test_fit_similarity_with_unit_scale_is_the_rigid_fit() -> None:
    rng = np.random.default_rng(1)
    source = _points(rng)
    rotation = Rotation.from_rotvec([-0.4, 0.2, 2.0]).as_matrix()
    target = source @ rotation.T + np.array([1.0, 0.0, -1.0]) + rng.normal(scale=0.01, size=source.shape)
    _, similarity_rotation, _, _ = fit_similarity(source, target)
    rigid_rotation, _ = fit_rigid(source, target)
    # With noise the scale is not exactly 1, but the rotation of both fits is the same (Umeyama's R does not
    # depend on the scale).
    np.testing.assert_allclose(similarity_rotation, rigid_rotation, atol=1e-10)


def test_fit_similarity_returns_a_rotation_for_a_mirrored_target() -> None:
    rng = np.random.default_rng(2)
    source = _points(rng)
    target = source * np.array([1.0, 1.0, -1.0])  # a reflection: no rotation maps source onto it
    scale, rotation, translation, residuals = fit_similarity(source, target)
    assert np.isclose(np.linalg.det(rotation), 1.0)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert residuals.max() > 0.1
    # The residuals are those of the returned transform.
    np.testing.assert_allclose(np.linalg.norm(scale * source @ rotation.T + translation - target, axis=1), residuals,
                               atol=1e-12)


def test_fit_similarity_of_a_planar_board_scale_is_the_square_length_ratio() -> None:
    # The metric check's use: a 5 x 4 grid of unit squares against the same grid of 40 mm squares, turned.
    grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0)), axis=-1).reshape(-1, 2)
    board = np.column_stack([grid, np.zeros(len(grid))])
    rotation = Rotation.from_rotvec([1.2, 0.1, -0.3]).as_matrix()
    target = 0.04 * board @ rotation.T + np.array([0.1, 0.2, 1.0])
    scale, _, _, residuals = fit_similarity(board, target)
    assert np.isclose(scale, 0.04, rtol=1e-12)
    assert residuals.max() < 1e-12
