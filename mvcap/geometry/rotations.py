"""Rotations: conversions between rotation matrices and unit quaternions.

Quaternions are ``[x, y, z, w]`` (scalar last, as Foxglove's ``Quaternion`` and ROS store them), with ``w >= 0``
on output. Names say the direction and the order, as in pytransform3d's ``rotations`` package.

May import: numpy.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "matrices_from_quaternions_xyzw",
    "matrix_from_quaternion_xyzw",
    "quaternion_xyzw_from_matrix",
    "quaternion_xyzw_from_one_matrix",
]


def quaternion_xyzw_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[x, y, z, w]`` (``w >= 0``) of rotation matrices.

    Parameters
    ----------
    rotation : array, shape (..., 3, 3)

    Returns
    -------
    quaternion : array, shape (..., 4)

    References
    ----------
    S. W. Shepperd, "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978: use
    the largest of the four squared components, so the division is always well conditioned.

    Examples
    --------
    >>> quaternion_xyzw_from_matrix(np.eye(3))
    array([0., 0., 0., 1.])
    >>> turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    >>> np.round(quaternion_xyzw_from_matrix(np.stack([np.eye(3), turn])), 6)
    array([[0.      , 0.      , 0.      , 1.      ],
           [0.      , 0.      , 0.707107, 0.707107]])
    """
    m = np.asarray(rotation, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    sum_01, sum_02, sum_12 = (
        m[..., 0, 1] + m[..., 1, 0],
        m[..., 0, 2] + m[..., 2, 0],
        m[..., 1, 2] + m[..., 2, 1],
    )
    diff_x, diff_y, diff_z = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )
    # Each row is the quaternion scaled by 4 times one of its components.
    candidates = np.stack(
        [
            np.stack([diff_x, diff_y, diff_z, 1 + trace], axis=-1),
            np.stack([1 + m00 - m11 - m22, sum_01, sum_02, diff_x], axis=-1),
            np.stack([sum_01, 1 - m00 + m11 - m22, sum_12, diff_y], axis=-1),
            np.stack([sum_02, sum_12, 1 - m00 - m11 + m22, diff_z], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(np.stack([trace, m00, m11, m22], axis=-1), axis=-1)
    quaternion = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    quaternion = quaternion / np.linalg.norm(quaternion, axis=-1, keepdims=True)
    return np.where(quaternion[..., 3:] < 0, -quaternion, quaternion)


def matrix_from_quaternion_xyzw(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions ``[x, y, z, w]`` (normalised first).

    Parameters
    ----------
    quaternion : array, shape (..., 4)

    Returns
    -------
    rotation : array, shape (..., 3, 3)

    Examples
    --------
    >>> np.round(matrix_from_quaternion_xyzw([0.0, 0.0, 1.0, 1.0]), 6) + 0.0  # 90 degrees about z (+ 0.0: no -0)
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    q = np.asarray(quaternion, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def quaternion_xyzw_from_one_matrix(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)``, ``w >= 0``, of one rotation matrix, shape (3, 3).

    The scalar twin of :func:`quaternion_xyzw_from_matrix` (Shepperd's method: divide by the
    largest of the four squared components), about ten times faster for a single matrix.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = rotation.tolist()
    trace = m00 + m11 + m22
    largest = max(trace, m00, m11, m22)
    if largest == trace:
        q = (m21 - m12, m02 - m20, m10 - m01, 1.0 + trace)
    elif largest == m00:
        q = (1.0 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12)
    elif largest == m11:
        q = (m01 + m10, 1.0 - m00 + m11 - m22, m12 + m21, m02 - m20)
    else:
        q = (m02 + m20, m12 + m21, 1.0 - m00 - m11 + m22, m10 - m01)
    scale = (1.0 if q[3] >= 0 else -1.0) / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] * scale, q[1] * scale, q[2] * scale, q[3] * scale


def matrices_from_quaternions_xyzw(quaternions: np.ndarray) -> np.ndarray:
    """(…, 4) quaternions with NaN rows -> (…, 3, 3) rotations with NaN rows."""
    out = np.full(quaternions.shape[:-1] + (3, 3), np.nan)
    ok = np.all(np.isfinite(quaternions), axis=-1)
    out[ok] = matrix_from_quaternion_xyzw(quaternions[ok])
    return out


