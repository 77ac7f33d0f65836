"""The simulated rig: cameras on an arc around the hand workspace (:func:`make_rig`)."""

from __future__ import annotations

import numpy as np

from mvcap.geometry.camera import Camera, Rig
from mvcap.sim.config import SimulationError, _check_integer

__all__ = ["WORKSPACE_CENTER", "make_rig"]

#: Centre of the hand workspace in world coordinates (m): 25 cm above the table plane z = 0.
WORKSPACE_CENTER = np.array([0.0, 0.0, 0.25])


def _look_at(center: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target``, z up, shape (3, 3)."""
    forward = target - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    # Roll about the optical axis: the image x/y axes turn within the image plane.
    return np.stack([c * right + s * down, -s * right + c * down, forward])


def _distortion_is_monotonic(k1: float, k2: float, k3: float, corner_radius: float) -> bool:
    """Whether ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` rises steadily until it passes the image corner.

    A barrel lens whose radial mapping turns back before the image corner would map the corner to
    no ray at all (and make undistortion ill-posed), which no real lens does.
    """
    radius = np.linspace(0.0, 2.0, 2001)
    distorted = radius * (1 + k1 * radius**2 + k2 * radius**4 + k3 * radius**6)
    slope = np.gradient(distorted, radius)
    beyond_corner = np.nonzero(distorted >= 1.05 * corner_radius)[0]
    if beyond_corner.size == 0:
        return False
    return bool(np.all(slope[: beyond_corner[0] + 1] > 0.2))


def make_rig(n_cameras: int = 4, image_size: tuple[int, int] = (1280, 720), seed: int = 0) -> Rig:
    """A plausible calibrated rig of cameras on an arc around the hand workspace.

    Cameras stand 0.65-0.95 m from :data:`WORKSPACE_CENTER`, spread over azimuth on the ``-y`` side
    of the workspace (75 deg apart, or 360/N when more than four cameras would not fit), alternately
    low (about 18 deg elevation) and high (about 38 deg), each aimed at a point within 2 cm of the
    workspace centre with a small roll. Intrinsics: horizontal field of view 62-78 deg, square pixels
    to 0.2 %, principal point within 1.5 % of the image centre, barrel distortion ``k1`` in
    [-0.25, -0.10], ``k2`` in [0.00, 0.08], ``k3`` within 0.01 and tangential ``p1, p2`` within
    0.0015 (redrawn until the radial mapping stays monotonic out to the image corners).

    Parameters
    ----------
    n_cameras : int
        Number of cameras, at least 2; named ``cam0``, ``cam1``, ...
    image_size : tuple of int
        ``(width, height)`` of every camera in pixels.
    seed : int
        Everything is drawn from ``np.random.default_rng(seed)``: the same seed gives the same rig.

    Returns
    -------
    Rig
        World frame: z up, metres; cameras in the OpenCV convention ``x_cam = R x_world + t``.
    """
    _check_integer("n_cameras", n_cameras, 2)
    width, height = (int(v) for v in image_size)
    if width < 16 or height < 16 or not 0.25 <= height / width <= 1.0:
        raise SimulationError(
            f"image_size must be at least 16 x 16 pixels and no taller than wide (or 4:1), got {image_size!r}"
        )
    rng = np.random.default_rng(seed)
    n_cameras = int(n_cameras)
    spacing = min(75.0, 360.0 / n_cameras)
    cameras = []
    for index in range(n_cameras):
        azimuth = np.deg2rad(-90.0 + (index - (n_cameras - 1) / 2) * spacing + rng.uniform(-5.0, 5.0))
        elevation = np.deg2rad((18.0 if index % 2 == 0 else 38.0) + rng.uniform(-5.0, 5.0))
        distance = rng.uniform(0.65, 0.95)
        direction = np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        center = WORKSPACE_CENTER + distance * direction
        target = WORKSPACE_CENTER + rng.uniform(-0.02, 0.02, size=3)
        rotation = _look_at(center, target, roll=np.deg2rad(rng.uniform(-3.0, 3.0)))

        horizontal_fov = np.deg2rad(rng.uniform(62.0, 78.0))
        fx = width / 2 / np.tan(horizontal_fov / 2)
        fy = fx * (1 + rng.uniform(-0.002, 0.002))
        cx = width / 2 + rng.uniform(-0.015, 0.015) * width
        cy = height / 2 + rng.uniform(-0.015, 0.015) * height
        corner_radius = np.hypot(max(cx, width - cx) / fx, max(cy, height - cy) / fy)
        while True:
            k1, k2, k3 = rng.uniform(-0.25, -0.10), rng.uniform(0.0, 0.08), rng.uniform(-0.01, 0.01)
            if _distortion_is_monotonic(k1, k2, k3, corner_radius):
                break
        p1, p2 = rng.uniform(-0.0015, 0.0015, size=2)
        cameras.append(
            Camera(
                name=f"cam{index}",
                image_size=(width, height),
                K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                dist=np.array([k1, k2, p1, p2, k3]),
                R=rotation,
                t=-rotation @ center,
            )
        )
    return Rig(cameras)


