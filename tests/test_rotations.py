"""Rotations: quaternion round trips, the scalar and vectorised conversions agree, NaN rows."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from mvcap.geometry.rotations import (
    matrices_from_quaternions_xyzw,
    matrix_from_quaternion_xyzw,
    quaternion_xyzw_from_matrix,
    quaternion_xyzw_from_one_matrix,
)


def rotation(rvec: list[float]) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def random_rotations(n: int, seed: int) -> np.ndarray:
    """Random rotations, shape (n, 3, 3), a quarter of them half turns (trace -1) and some near-identity ones."""
    matrices = Rotation.random(n, random_state=seed).as_matrix()
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n // 4, 3))
    matrices[: n // 4] = Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True)).as_matrix()
    matrices[n // 4 : n // 2] = Rotation.from_rotvec(rng.normal(0.0, 1e-6, (n // 2 - n // 4, 3))).as_matrix()
    return matrices


def test_quaternion_round_trip_including_half_turns() -> None:
    rng = np.random.default_rng(5)
    vectors = rng.normal(size=(200, 3))
    vectors[:50] *= np.pi / np.linalg.norm(vectors[:50], axis=1, keepdims=True)  # half turns: trace = -1
    matrices = np.stack([rotation(list(v)) for v in vectors])
    quaternions = quaternion_xyzw_from_matrix(matrices)
    assert np.all(quaternions[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(quaternions, axis=1), 1, atol=1e-15)
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(quaternions), matrices, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(quaternion_xyzw_from_matrix(np.eye(3)), [0, 0, 0, 1])


def test_quaternion_to_matrix_to_quaternion():
    rng = np.random.default_rng(6)
    quaternions = rng.normal(size=(300, 4))
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    quaternions[quaternions[:, 3] < 0] *= -1.0
    np.testing.assert_allclose(quaternion_xyzw_from_matrix(matrix_from_quaternion_xyzw(quaternions)), quaternions,
                               rtol=0, atol=1e-14)
    # q and -q are the same rotation; the output always has w >= 0.
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(-quaternions), matrix_from_quaternion_xyzw(quaternions),
                               rtol=0, atol=1e-15)
    # Unnormalised quaternions are normalised first.
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(3.0 * quaternions), matrix_from_quaternion_xyzw(quaternions),
                               rtol=0, atol=1e-15)


def test_scalar_and_vectorised_conversions_agree():
    matrices = random_rotations(400, seed=7)
    vectorised = quaternion_xyzw_from_matrix(matrices)
    scalar = np.array([quaternion_xyzw_from_one_matrix(matrix) for matrix in matrices])
    np.testing.assert_allclose(scalar, vectorised, rtol=0, atol=1e-15)
    assert np.all(scalar[:, 3] >= 0)
    assert quaternion_xyzw_from_one_matrix(np.eye(3)) == (0.0, 0.0, 0.0, 1.0)


def test_nan_rows_of_matrices_from_quaternions():
    quaternions = np.array([[0.0, 0.0, 0.0, 1.0], [np.nan, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0], [np.nan] * 4])
    matrices = matrices_from_quaternions_xyzw(quaternions)
    assert matrices.shape == (4, 3, 3)
    assert np.all(np.isnan(matrices[[1, 3]]))
    np.testing.assert_array_equal(matrices[0], np.eye(3))
    np.testing.assert_allclose(matrices[2], matrix_from_quaternion_xyzw(quaternions[2]), rtol=0, atol=0)
    # Leading axes are kept.
    assert matrices_from_quaternions_xyzw(quaternions.reshape(2, 2, 4)).shape == (2, 2, 3, 3)
