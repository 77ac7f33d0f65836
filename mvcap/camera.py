"""Pinhole cameras with OpenCV distortion, rigs of named cameras, and their calibration files.

Convention (OpenCV): a world point ``x_world`` (metres) maps to camera coordinates
``x_cam = R @ x_world + t``; the camera looks along +z, x right, y down (the optical frame).

Distortion coefficients follow OpenCV's order ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``: 4 or 5 values
("plumb_bob") or 8 (the rational model).

Calibration files
-----------------
mvcap's own YAML (``calib/*.yaml``)::

    units: m
    cameras:
      cam0:
        image_size: [1280, 720]      # width, height in pixels
        K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
        dist: [k1, k2, p1, p2, k3]   # or 8 rational coefficients
        R: [[...], [...], [...]]     # world -> camera rotation
        t: [tx, ty, tz]              # world -> camera translation, metres
        rms_px: 0.31                 # optional

Floats are written with Python's shortest round-trip representation, so reading a written file gives
back the identical numbers.

anipose ``calibration.toml`` (also used by FreeMoCap and Pose2Sim): one ``[cam_N]`` table per camera
with ``name``, ``size`` (width, height), ``matrix``, ``distortions``, ``rotation`` (a Rodrigues vector)
and ``translation``. anipose stores the translation in whatever unit the calibration board was
measured in (millimetres for most anipose and FreeMoCap projects, metres for Pose2Sim), and the file
does not say which; :func:`load_anipose` therefore takes the unit explicitly.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from mvcap.errors import MvcapError
from mvcap.files import atomic_write_text, read_yaml

__all__ = [
    "UNIT_SCALES",
    "CalibrationError",
    "Camera",
    "Rig",
    "load_anipose",
    "load_rig",
    "rig_from_dict",
    "rig_to_dict",
    "save_anipose",
    "save_rig",
]

#: Metres per unit for the translation units accepted by :func:`load_anipose` / :func:`save_anipose`.
UNIT_SCALES: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class CalibrationError(MvcapError, ValueError):
    """A calibration file or value is invalid; the message names the file and the problem."""


def _as_float_array(value: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what} must be numeric, got {value!r}") from exc
    if array.shape != shape:
        raise CalibrationError(f"{what} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise CalibrationError(f"{what} contains non-finite values")
    return array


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
        K = _as_float_array(self.K, (3, 3), f"{what}: K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise CalibrationError(f"{what}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5, 8):
            raise CalibrationError(f"{what}: dist must have 4, 5 or 8 coefficients, got {dist.size}")
        dist = _as_float_array(dist, dist.shape, f"{what}: dist")
        R = _as_float_array(self.R, (3, 3), f"{what}: R")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise CalibrationError(f"{what}: R is not a rotation matrix (orthonormal, det +1)")
        t = _as_float_array(self.t, (3,), f"{what}: t")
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


# --------------------------------------------------------------------------------------------------
# mvcap YAML


def rig_to_dict(rig: Rig) -> dict:
    """The calibration YAML document of a rig, as plain Python types."""
    cameras = {}
    for camera in rig.cameras:
        entry: dict = {
            "image_size": [int(v) for v in camera.image_size],
            "K": camera.K.tolist(),
            "dist": camera.dist.tolist(),
            "R": camera.R.tolist(),
            "t": camera.t.tolist(),
        }
        if camera.rms_px is not None:
            entry["rms_px"] = float(camera.rms_px)
        cameras[camera.name] = entry
    return {"units": "m", "cameras": cameras}


def rig_from_dict(document: object, source: str = "calibration") -> Rig:
    """Build a rig from a calibration YAML document; errors name ``source``."""
    if not isinstance(document, dict) or not isinstance(document.get("cameras"), dict):
        raise CalibrationError(f"{source}: expected a mapping with a 'cameras' mapping")
    units = document.get("units", "m")
    if units != "m":
        raise CalibrationError(f"{source}: units must be 'm' (metres), got {units!r}")
    if not document["cameras"]:
        raise CalibrationError(f"{source}: no cameras")
    cameras = []
    for name, entry in document["cameras"].items():
        if not isinstance(entry, dict):
            raise CalibrationError(f"{source}: camera {name!r} must be a mapping")
        missing = [key for key in ("image_size", "K", "dist", "R", "t") if key not in entry]
        if missing:
            raise CalibrationError(f"{source}: camera {name!r} lacks {', '.join(missing)}")
        try:
            cameras.append(
                Camera(
                    name=str(name),
                    image_size=tuple(entry["image_size"]),
                    K=entry["K"],
                    dist=entry["dist"],
                    R=entry["R"],
                    t=entry["t"],
                    rms_px=None if entry.get("rms_px") is None else float(entry["rms_px"]),
                )
            )
        except (CalibrationError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: {exc}") from exc
    return Rig(cameras)


def load_rig(path: str | Path) -> Rig:
    """Read an mvcap calibration YAML file.

    Raises
    ------
    CalibrationError
        The file is missing, not YAML, or describes invalid cameras (the message names the file).
    """
    document = read_yaml(path, "calibration", CalibrationError)
    return rig_from_dict(document, source=str(path))


def save_rig(rig: Rig, path: str | Path) -> None:
    """Write a rig as mvcap calibration YAML, atomically."""
    text = yaml.safe_dump(rig_to_dict(rig), sort_keys=False, default_flow_style=None, width=120)
    atomic_write_text(Path(path), text)


# --------------------------------------------------------------------------------------------------
# anipose calibration.toml


def _unit_scale(unit: str | float) -> float:
    if isinstance(unit, str):
        if unit not in UNIT_SCALES:
            raise CalibrationError(f"unknown unit {unit!r}: use one of {', '.join(UNIT_SCALES)} or a number")
        return UNIT_SCALES[unit]
    scale = float(unit)
    if not math.isfinite(scale) or scale <= 0:
        raise CalibrationError(f"unit scale must be a positive number of metres, got {unit!r}")
    return scale


def load_anipose(path: str | Path, unit: str | float) -> Rig:
    """Read an anipose / FreeMoCap / Pose2Sim ``calibration.toml``.

    Parameters
    ----------
    path : path
        The TOML file.
    unit : {"m", "cm", "mm"} or float
        Unit of the file's translations (metres per unit when a number): anipose stores the
        unit of the board's square length, which the file does not record.
    """
    path = Path(path)
    scale = _unit_scale(unit)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read calibration ({exc.strerror or exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML ({exc})") from exc
    cameras = []
    for key, table in document.items():
        if key == "metadata" or not isinstance(table, dict):
            continue
        missing = [k for k in ("size", "matrix", "distortions", "rotation", "translation") if k not in table]
        if missing:
            raise CalibrationError(f"{path}: [{key}] lacks {', '.join(missing)}")
        try:
            rvec = _as_float_array(table["rotation"], (3,), f"[{key}] rotation")
            cameras.append(
                Camera(
                    name=str(table.get("name", key)),
                    image_size=tuple(int(v) for v in table["size"]),
                    K=table["matrix"],
                    dist=table["distortions"],
                    R=cv2.Rodrigues(rvec)[0],
                    t=_as_float_array(table["translation"], (3,), f"[{key}] translation") * scale,
                )
            )
        except (CalibrationError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{path}: {exc}") from exc
    if not cameras:
        raise CalibrationError(f"{path}: no camera tables found")
    return Rig(cameras)


def _toml_value(value: object) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def save_anipose(rig: Rig, path: str | Path, unit: str | float = "m") -> None:
    """Write a rig as anipose ``calibration.toml``, translations in ``unit``, atomically."""
    scale = _unit_scale(unit)
    lines: list[str] = []
    for index, camera in enumerate(rig.cameras):
        rvec = cv2.Rodrigues(camera.R)[0].ravel()
        lines += [
            f"[cam_{index}]",
            f"name = {_toml_value(camera.name)}",
            f"size = {_toml_value([int(v) for v in camera.image_size])}",
            f"matrix = {_toml_value(camera.K.tolist())}",
            f"distortions = {_toml_value(camera.dist.tolist())}",
            f"rotation = {_toml_value(rvec.tolist())}",
            f"translation = {_toml_value((camera.t / scale).tolist())}",
            "",
        ]
    errors = [camera.rms_px for camera in rig.cameras if camera.rms_px is not None]
    lines += ["[metadata]", "adjusted = false", f"error = {_toml_value(float(np.mean(errors)) if errors else 0.0)}"]
    atomic_write_text(Path(path), "\n".join(lines) + "\n")
