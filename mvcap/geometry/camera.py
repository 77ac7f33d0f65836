"""Pinhole cameras with OpenCV distortion, and rigs of named cameras.

Convention (OpenCV): a world point ``x_world`` (metres) maps to camera coordinates
``x_cam = R @ x_world + t``; the camera looks along +z, x right, y down (the optical frame).

Distortion coefficients follow OpenCV's order ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``: 4 or 5 values
("plumb_bob") or 8 (the rational model). The calibration files that hold them are read and written by
:mod:`mvcap.formats.rig_io`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np

from mvcap.files import MAX_IMAGE_PIXELS
from mvcap.geometry.errors import CalibrationError
from mvcap.validate import as_float_array

__all__ = [
    "MAX_IMAGE_SIDE",
    "CalibrationError",
    "Camera",
    "Rig",
]


#: Largest image width or height of a camera, pixels (JPEG's own limit; PNG allows more, no camera has it).
MAX_IMAGE_SIDE = 65535


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera with OpenCV lens distortion.

    Parameters
    ----------
    name : str
        Camera name, unique within a rig.
    image_size : tuple of int
        ``(width, height)`` in pixels.
    K : array, shape (3, 3)
        Intrinsic matrix.
    dist : array, shape (4,), (5,) or (8,)
        OpenCV distortion coefficients ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``.
    R : array, shape (3, 3)
        World-to-camera rotation.
    t : array, shape (3,)
        World-to-camera translation in metres.
    rms_px : float, optional
        Reprojection RMS of the calibration that produced this camera.
    """

    name: str
    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rms_px: float | None = None

    def __post_init__(self) -> None:
        what = f"camera {self.name!r}"
        size = tuple(int(v) for v in self.image_size)
        if len(size) != 2 or min(size) <= 0 or list(size) != list(self.image_size):
            raise CalibrationError(f"{what}: image_size must be two positive integers, got {self.image_size!r}")
        if max(size) > MAX_IMAGE_SIDE or size[0] * size[1] > MAX_IMAGE_PIXELS:
            # No image of that size could be decoded (docs/limits.md), and sizes drive allocations downstream.
            raise CalibrationError(
                f"{what}: image_size {size[0]}x{size[1]} is over the limit ({MAX_IMAGE_SIDE} pixels a side, "
                f"{MAX_IMAGE_PIXELS} pixels in all; docs/limits.md)"
            )
        K = as_float_array(self.K, (3, 3), f"{what}: K", CalibrationError)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise CalibrationError(f"{what}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5, 8):
            raise CalibrationError(f"{what}: dist must have 4, 5 or 8 coefficients, got {dist.size}")
        dist = as_float_array(dist, dist.shape, f"{what}: dist", CalibrationError)
        R = as_float_array(self.R, (3, 3), f"{what}: R", CalibrationError)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CalibrationError(f"{what}: R is not a rotation matrix (orthonormal, det +1)")
        t = as_float_array(self.t, (3,), f"{what}: t", CalibrationError)
        for name, value in (("image_size", size), ("K", K), ("dist", dist), ("R", R), ("t", t)):
            if isinstance(value, np.ndarray):
                # Own C-contiguous copies: BLAS rounds differently for other layouts, and the same camera
                # must give the same bits however it was built (replay compares bytes).
                value = np.array(value, dtype=np.float64, order="C")
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def dist8(self) -> np.ndarray:
        """Distortion coefficients padded to the 8 of the rational model, shape (8,)."""
        padded = np.zeros(8)
        padded[: self.dist.size] = self.dist
        return padded

    @property
    def projection_matrix(self) -> np.ndarray:
        """``P = K [R | t]``, shape (3, 4): maps homogeneous world points to undistorted pixels."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R.T @ t``, shape (3,)."""
        return -self.R.T @ self.t

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """Transform world points, shape (..., 3), into the camera frame, shape (..., 3)."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply lens distortion to normalised image coordinates, shape (..., 2) -> (..., 2)."""
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist8
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def normalized_to_pixels(self, xy: np.ndarray, distort: bool = True) -> np.ndarray:
        """Map normalised coordinates, shape (..., 2), to pixels, shape (..., 2)."""
        xy = self.distort_normalized(xy) if distort else np.asarray(xy, dtype=np.float64)
        K = self.K
        u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
        v = K[1, 1] * xy[..., 1] + K[1, 2]
        return np.stack([u, v], axis=-1)

    def project(self, points: np.ndarray, distort: bool = True) -> np.ndarray:
        """Project world points to pixels of the (distorted) image.

        Parameters
        ----------
        points : array, shape (..., 3)
            World points in metres.
        distort : bool
            Apply lens distortion (True: pixels of the recorded image).

        Returns
        -------
        pixels : array, shape (..., 2)
            Pixel coordinates; NaN for points at or behind the camera plane.

        References
        ----------
        OpenCV, "Camera Calibration and 3D Reconstruction", ``cv::projectPoints`` model.

        Examples
        --------
        >>> camera = Camera("cam0", (640, 480), K=[[500, 0, 320], [0, 500, 240], [0, 0, 1]], dist=[0, 0, 0, 0])
        >>> camera.project(np.array([[0.1, -0.05, 1.0], [0.0, 0.0, -1.0]]))  # the second point is behind
        array([[370., 215.],
               [ nan,  nan]])
        """
        xc = self.world_to_camera(points)
        z = xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = xc[..., :2] / np.where(z > 0, z, np.nan)[..., None]
        return self.normalized_to_pixels(xy, distort=distort)

    def pixels_to_normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Apply ``K^-1`` (no undistortion): pixels, shape (..., 2) -> distorted normalised, shape (..., 2)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        K = self.K
        y = (pixels[..., 1] - K[1, 2]) / K[1, 1]
        x = (pixels[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], axis=-1)

    def undistort_points(self, pixels: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Remove lens distortion: pixels of the recorded image -> normalised coordinates.

        Parameters
        ----------
        pixels : array, shape (..., 2)
            Pixel coordinates in the distorted image; NaN rows stay NaN.
        iterations : int
            Maximum Newton iterations (it stops earlier once converged).

        Returns
        -------
        xy : array, shape (..., 2)
            Normalised image coordinates ``(x/z, y/z)`` in the camera frame.

        Notes
        -----
        Newton's method on ``distort(xy) = observed`` with a finite-difference 2x2 Jacobian, vectorised
        over all points. OpenCV's ``undistortPoints`` uses a fixed-point iteration that leaves errors of
        a pixel and more near the corners of strongly distorted lenses; this converges to ~1e-12 px.
        """
        target = self.pixels_to_normalized(pixels)
        xy = target.copy()
        step = 1e-7
        dx, dy = np.array([step, 0.0]), np.array([0.0, step])
        active = np.all(np.isfinite(xy), axis=-1)
        for _ in range(iterations):
            residual = self.distort_normalized(xy) - target
            active &= np.max(np.abs(residual), axis=-1) > 1e-15
            if not active.any():
                break
            jx = (self.distort_normalized(xy + dx) - self.distort_normalized(xy - dx)) / (2 * step)
            jy = (self.distort_normalized(xy + dy) - self.distort_normalized(xy - dy)) / (2 * step)
            det = jx[..., 0] * jy[..., 1] - jy[..., 0] * jx[..., 1]
            with np.errstate(divide="ignore", invalid="ignore"):
                ux = (jy[..., 1] * residual[..., 0] - jy[..., 0] * residual[..., 1]) / det
                uy = (jx[..., 0] * residual[..., 1] - jx[..., 1] * residual[..., 0]) / det
            update = np.stack([ux, uy], axis=-1)
            xy = np.where(active[..., None] & np.isfinite(update), xy - update, xy)
        return xy

    def replace(self, **changes: object) -> Camera:
        """A copy with some fields changed (e.g. ``camera.replace(R=R2, t=t2)``)."""
        fields = {
            "name": self.name,
            "image_size": self.image_size,
            "K": self.K,
            "dist": self.dist,
            "R": self.R,
            "t": self.t,
            "rms_px": self.rms_px,
        }
        fields.update(changes)
        return Camera(**fields)  # type: ignore[arg-type]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.name == other.name
            and self.image_size == other.image_size
            and self.rms_px == other.rms_px
            and all(
                np.array_equal(a, b)
                for a, b in ((self.K, other.K), (self.dist, other.dist), (self.R, other.R), (self.t, other.t))
            )
        )

    __hash__ = None  # type: ignore[assignment]


class Rig(Mapping[str, Camera]):
    """An ordered set of named cameras sharing one world frame.

    Behaves as a read-only mapping ``name -> Camera`` in a fixed order.
    """

    def __init__(self, cameras: list[Camera] | tuple[Camera, ...]) -> None:
        names = [camera.name for camera in cameras]
        if len(set(names)) != len(names):
            raise CalibrationError(f"camera names must be unique, got {names}")
        self._cameras = {camera.name: camera for camera in cameras}

    def __getitem__(self, name: str) -> Camera:
        return self._cameras[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._cameras)

    def __len__(self) -> int:
        return len(self._cameras)

    def __repr__(self) -> str:
        return f"Rig({list(self._cameras)})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Rig):
            return NotImplemented
        return list(self.items()) == list(other.items())

    __hash__ = None  # type: ignore[assignment]

    @property
    def names(self) -> list[str]:
        return list(self._cameras)

    @property
    def cameras(self) -> list[Camera]:
        return list(self._cameras.values())

    @property
    def projection_matrices(self) -> np.ndarray:
        """``K [R | t]`` of every camera, shape (C, 3, 4)."""
        return np.stack([camera.projection_matrix for camera in self.cameras])

    @property
    def centers(self) -> np.ndarray:
        """Camera centres in world coordinates, shape (C, 3)."""
        return np.stack([camera.center for camera in self.cameras])

    def project(self, points: np.ndarray, distort: bool = True) -> np.ndarray:
        """Project world points, shape (..., 3), into every camera: shape (C, ..., 2)."""
        return np.stack([camera.project(points, distort=distort) for camera in self.cameras])

    def subset(self, names: list[str]) -> Rig:
        """The rig restricted to ``names``, in that order."""
        return Rig([self[name] for name in names])
