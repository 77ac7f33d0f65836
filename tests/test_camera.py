"""Camera model: projection against OpenCV, undistortion, calibration files (YAML, anipose TOML)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.formats.rig_io import load_anipose, load_rig, rig_from_dict, save_anipose, save_rig
from mvcap.geometry.camera import CalibrationError, Camera, Rig


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def make_camera(name: str = "cam0", dist=(-0.21, 0.07, 0.0012, -0.0008, -0.01), center=(0.8, -0.3, 0.5)) -> Camera:
    R, t = look_at(np.array(center, dtype=float), np.zeros(3))
    K = np.array([[910.0, 0.0, 641.2], [0.0, 905.5, 358.7], [0.0, 0.0, 1.0]])
    return Camera(name=name, image_size=(1280, 720), K=K, dist=np.array(dist), R=R, t=t, rms_px=0.42)


def random_points(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.15, 0.15, size=(n, 3))


@pytest.mark.parametrize(
    "dist",
    [
        (),
        (-0.21, 0.07, 0.0012, -0.0008),
        (-0.21, 0.07, 0.0012, -0.0008, -0.01),
        (0.4, -0.2, 0.001, 0.002, 0.05, 0.6, -0.1, 0.08),  # rational model
    ],
)
def test_project_matches_opencv(dist):
    camera = make_camera(dist=dist)
    points = random_points(500)
    ours = camera.project(points)
    rvec = cv2.Rodrigues(camera.R)[0]
    theirs = cv2.projectPoints(points, rvec, camera.t, camera.K, np.asarray(dist, float))[0].reshape(-1, 2)
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_project_is_vectorised_over_leading_axes():
    camera = make_camera()
    points = random_points(24).reshape(2, 3, 4, 3)
    np.testing.assert_array_equal(camera.project(points), camera.project(points.reshape(-1, 3)).reshape(2, 3, 4, 2))


def test_points_behind_camera_project_to_nan():
    camera = make_camera()
    behind = camera.center + 2 * (camera.center - np.zeros(3))  # further out along the optical axis, behind
    assert np.all(np.isnan(camera.project(behind[None])))


def test_projection_matrix_and_center():
    camera = make_camera()
    points = random_points(50)
    homogeneous = np.hstack([points, np.ones((50, 1))]) @ camera.projection_matrix.T
    np.testing.assert_allclose(homogeneous[:, :2] / homogeneous[:, 2:], camera.project(points, distort=False))
    np.testing.assert_allclose(camera.world_to_camera(camera.center), np.zeros(3), atol=1e-12)


@pytest.mark.parametrize(
    "dist", [(-0.21, 0.07, 0.0012, -0.0008, -0.01), (0.4, -0.2, 0.001, 0.002, 0.05, 0.6, -0.1, 0.08)]
)
def test_undistort_inverts_distortion_to_a_micro_pixel(dist):
    camera = make_camera(dist=dist)
    points = random_points(400)
    pixels = camera.project(points)
    pixels[3] = np.nan
    normalized = camera.undistort_points(pixels)
    assert np.all(np.isnan(normalized[3]))
    expected = camera.world_to_camera(points)
    expected = expected[:, :2] / expected[:, 2:]
    ok = np.arange(400) != 3
    # Compare in pixels: the error budget of every later stage is measured in pixels.
    err_px = np.abs(camera.normalized_to_pixels(normalized[ok], distort=False)
                    - camera.normalized_to_pixels(expected[ok], distort=False))
    assert err_px.max() < 1e-6


@pytest.mark.parametrize(
    "change, message",
    [
        ({"K": np.eye(2)}, "K must have shape"),
        ({"dist": np.zeros(6)}, "4, 5 or 8"),
        ({"R": np.diag([1.0, 1.0, -1.0])}, "not a rotation"),
        ({"t": [0.0, 1.0]}, "t must have shape"),
        ({"image_size": (0, 720)}, "image_size"),
        ({"K": [[900, 0, 640], [0, -900, 360], [0, 0, 1]]}, "fx, fy > 0"),
        ({"t": [0.0, np.nan, 1.0]}, "non-finite"),
    ],
)
def test_invalid_camera_values_are_rejected(change, message):
    with pytest.raises(CalibrationError, match=message):
        make_camera().replace(**change)


def make_rig() -> Rig:
    return Rig(
        [
            make_camera("cam0"),
            make_camera("cam1", dist=(0.4, -0.2, 0.001, 0.002, 0.05, 0.6, -0.1, 0.08), center=(-0.7, -0.5, 0.6)),
            make_camera("cam2", dist=(-0.1, 0.01, 0.0, 0.0), center=(0.1, 0.9, 0.4)).replace(rms_px=None),
        ]
    )


def test_yaml_round_trip_is_exact(tmp_path: Path):
    rig = make_rig()
    path = tmp_path / "rig.yaml"
    save_rig(rig, path)
    loaded = load_rig(path)
    assert loaded == rig  # bit-exact arrays, names, sizes, rms
    assert loaded.names == ["cam0", "cam1", "cam2"]
    save_rig(loaded, tmp_path / "again.yaml")
    assert (tmp_path / "again.yaml").read_bytes() == path.read_bytes()


def test_yaml_errors_name_the_file(tmp_path: Path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(CalibrationError, match=r"nope\.yaml"):
        load_rig(missing)
    bad = tmp_path / "bad.yaml"
    bad.write_text("cameras: [unclosed\n")
    with pytest.raises(CalibrationError, match=r"bad.yaml: not valid YAML"):
        load_rig(bad)
    bad.write_text("units: mm\ncameras: {}\n")
    with pytest.raises(CalibrationError, match="units must be 'm'"):
        load_rig(bad)
    bad.write_text("cameras: {cam0: {K: [[1,0,0],[0,1,0],[0,0,1]]}}\n")
    with pytest.raises(CalibrationError, match=r"bad.yaml: camera 'cam0' lacks image_size, dist, R, t"):
        load_rig(bad)
    with pytest.raises(CalibrationError, match=r"python/object"):
        rig_from_dict(None, source="!!python/object")  # never reached by safe_load, but a bad document


def test_yaml_is_safe_loaded(tmp_path: Path):
    evil = tmp_path / "evil.yaml"
    evil.write_text("cameras: !!python/object/apply:os.system ['echo pwned']\n")
    with pytest.raises(CalibrationError, match="not valid YAML"):
        load_rig(evil)


@pytest.mark.parametrize("unit, scale", [("m", 1.0), ("mm", 1000.0), ("cm", 100.0)])
def test_anipose_round_trip(tmp_path: Path, unit, scale):
    rig = make_rig()
    path = tmp_path / "calibration.toml"
    save_anipose(rig, path, unit=unit)
    text = path.read_text()
    assert "[cam_0]" in text and 'name = "cam1"' in text and "[metadata]" in text
    loaded = load_anipose(path, unit=unit)
    assert loaded.names == rig.names
    for ours, theirs in zip(rig.cameras, loaded.cameras, strict=True):
        assert theirs.image_size == ours.image_size
        np.testing.assert_array_equal(theirs.K, ours.K)
        np.testing.assert_array_equal(theirs.dist, ours.dist)
        np.testing.assert_allclose(theirs.R, ours.R, atol=1e-14)  # through a Rodrigues vector
        np.testing.assert_allclose(theirs.t, ours.t, rtol=1e-14, atol=1e-15)
    import tomllib

    raw = tomllib.loads(text)
    np.testing.assert_allclose(raw["cam_0"]["translation"], rig["cam0"].t * scale, rtol=1e-14)


def test_anipose_reads_files_written_by_anipose(tmp_path: Path):
    # The layout aniposelib's CameraGroup.dump writes (toml.dump: trailing commas, mm translation).
    path = tmp_path / "calibration.toml"
    path.write_text(
        "[cam_0]\nname = \"A\"\nsize = [ 1280, 720,]\n"
        "matrix = [ [ 900.0, 0.0, 640.0,], [ 0.0, 900.0, 360.0,], [ 0.0, 0.0, 1.0,],]\n"
        "distortions = [ -0.2, 0.05, 0.0, 0.0, 0.0,]\nrotation = [ 0.0, 0.0, 0.0,]\n"
        "translation = [ 0.0, 0.0, 0.0,]\n\n"
        "[cam_1]\nname = \"B\"\nsize = [ 1280, 720,]\n"
        "matrix = [ [ 900.0, 0.0, 640.0,], [ 0.0, 900.0, 360.0,], [ 0.0, 0.0, 1.0,],]\n"
        "distortions = [ -0.2, 0.05, 0.0, 0.0, 0.0,]\nrotation = [ 0.0, 0.5235987755982988, 0.0,]\n"
        "translation = [ -250.0, 0.0, 40.0,]\n\n[metadata]\nadjusted = false\nerror = 0.5\n"
    )
    rig = load_anipose(path, unit="mm")
    assert rig.names == ["A", "B"]
    np.testing.assert_allclose(rig["B"].t, [-0.25, 0.0, 0.04])
    np.testing.assert_allclose(np.rad2deg(np.arccos((np.trace(rig["B"].R) - 1) / 2)), 30.0)


def test_anipose_errors(tmp_path: Path):
    path = tmp_path / "calibration.toml"
    path.write_text("[cam_0]\nname = 'A'\nsize = [10, 10]\n")
    with pytest.raises(CalibrationError, match=r"calibration.toml: \[cam_0\] lacks matrix"):
        load_anipose(path, unit="mm")
    path.write_text("not toml = = =\n")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        load_anipose(path, unit="mm")
    with pytest.raises(CalibrationError, match="unknown unit 'inch'"):
        load_anipose(path, unit="inch")


def test_rig_helpers():
    rig = make_rig()
    assert rig.projection_matrices.shape == (3, 3, 4)
    assert rig.centers.shape == (3, 3)
    assert rig.project(random_points(7)).shape == (3, 7, 2)
    assert rig.subset(["cam2", "cam0"]).names == ["cam2", "cam0"]
    with pytest.raises(CalibrationError, match="unique"):
        Rig([make_camera("a"), make_camera("a")])


def test_skew_is_part_of_the_model():
    # OpenCV's projectPoints ignores K[0, 1]; mvcap keeps it, consistently in projection and undistortion.
    camera = make_camera().replace(K=[[910.0, 2.5, 641.2], [0.0, 905.5, 358.7], [0.0, 0.0, 1.0]])
    points = random_points(100)
    homogeneous = np.hstack([points, np.ones((100, 1))]) @ camera.projection_matrix.T
    np.testing.assert_allclose(camera.project(points, distort=False), homogeneous[:, :2] / homogeneous[:, 2:])
    xc = camera.world_to_camera(points)
    np.testing.assert_allclose(camera.undistort_points(camera.project(points)), xc[:, :2] / xc[:, 2:], atol=1e-12)
