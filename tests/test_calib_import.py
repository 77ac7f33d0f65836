"""Foreign calibration import: round trips through each format, the real handpose3d files, bad inputs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.errors import MvcapError
from mvcap.formats.calib_import import (
    CalibrationImportError,
    ForeignCalibration,
    detect_format,
    import_calibration,
    orthonormalize_rotation,
    parse_image_size,
    parse_unit,
)
from mvcap.formats.rig_io import load_rig, save_anipose, save_rig
from mvcap.geometry.camera import Camera, Rig

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
HANDPOSE3D = SHARED_DATA / "handpose3d_stereo_hands" / "camera_parameters"
CHARUCO_YML = SHARED_DATA / "opencv_charuco_photo" / "tutorial_camera_charuco.yml"


def _look_at(center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    forward = -center / np.linalg.norm(center)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    R = np.stack([right, np.cross(forward, right), forward])
    return R, -R @ center


def _rig() -> Rig:
    """Three cameras around the origin (metres), 5- and 8-coefficient distortion, one without rms."""
    cameras = []
    for index, (center, dist) in enumerate(
        [
            ((0.9, -0.4, 0.6), (-0.21, 0.07, 0.0012, -0.0008, -0.01)),
            ((-0.7, -0.8, 0.5), (0.3, -0.1, 0.001, 0.002, 0.01, 0.6, -0.05, 0.02)),
            ((0.1, 1.1, 0.7), (0.05, -0.02, 0.0, 0.0, 0.0)),
        ]
    ):
        R, t = _look_at(np.array(center))
        K = np.array([[910.0 + 7 * index, 0.0, 641.2 - index], [0.0, 905.5 + 3 * index, 358.7 + index], [0, 0, 1]])
        cameras.append(
            Camera(f"cam{index}", (1280, 720), K, np.array(dist), R, t, rms_px=None if index == 2 else 0.3 + index)
        )
    return Rig(cameras)


def _assert_same(actual: Rig, expected: Rig, *, sizes: bool = True, rms: bool = False, tol: float = 1e-12) -> None:
    assert actual.names == expected.names
    for name in expected:
        a, e = actual[name], expected[name]
        if sizes:
            assert a.image_size == e.image_size
        np.testing.assert_allclose(a.K, e.K, rtol=0, atol=tol * 1e3)
        np.testing.assert_allclose(a.dist, e.dist, rtol=0, atol=tol)
        np.testing.assert_allclose(a.R, e.R, rtol=0, atol=tol)
        np.testing.assert_allclose(a.t, e.t, rtol=0, atol=tol)
        if rms:
            assert a.rms_px == e.rms_px


def _one_line(excinfo: pytest.ExceptionInfo, *needles: str) -> str:
    message = str(excinfo.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message
    return message


def _write_filestorage(path: Path, entries: dict) -> None:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        if isinstance(value, dict):
            storage.startWriteStruct(key, cv2.FileNode_MAP)
            for sub_key, sub_value in value.items():
                storage.write(sub_key, sub_value)
            storage.endWriteStruct()
        elif isinstance(value, list):
            storage.startWriteStruct(key, cv2.FileNode_SEQ)
            for item in value:
                storage.write("", item)
            storage.endWriteStruct()
        else:
            storage.write(key, value)
    storage.release()


# --------------------------------------------------------------------------------------------------
# anipose / FreeMoCap / Pose2Sim


def test_anipose_round_trip_in_millimetres(tmp_path: Path) -> None:
    rig = _rig()
    path = tmp_path / "calibration.toml"
    save_anipose(rig, path, unit="mm")
    imported = import_calibration([path], unit=0.001)
    # Rodrigues vector -> matrix and the mm -> m scale each lose a few ulps.
    _assert_same(imported, rig, tol=1e-12)
    assert detect_format([path]) == "anipose"


def test_pose2sim_toml_with_metadata_and_float_sizes(tmp_path: Path) -> None:
    R, t = _look_at(np.array([1.0, 0.5, 0.8]))
    rvec = cv2.Rodrigues(R)[0].ravel().tolist()
    text = (
        '[cam_01]\nname = "cam_01"\nsize = [ 1920.0, 1080.0,]\n'
        "matrix = [ [ 1500.0, 0.0, 960.0,], [ 0.0, 1500.0, 540.0,], [ 0.0, 0.0, 1.0,],]\n"
        "distortions = [ -0.05, 0.01, 0.0, 0.0,]\n"
        f"rotation = {rvec}\ntranslation = {t.tolist()}\nfisheye = false\n\n"
        "[metadata]\nadjusted = false\nerror = 0.0\n"
    )
    path = tmp_path / "Calib_scene.toml"
    path.write_text(text)
    rig = import_calibration([path], fmt="pose2sim", unit=1.0)
    camera = rig["cam_01"]
    assert rig.names == ["cam_01"] and camera.image_size == (1920, 1080) and camera.dist.size == 4
    np.testing.assert_allclose(camera.R, R, atol=1e-12)
    np.testing.assert_allclose(camera.t, t, atol=1e-15)


def test_fisheye_toml_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "calibration.toml"
    save_anipose(_rig().subset(["cam0"]), path)
    path.write_text(path.read_text().replace('name = "cam0"', 'name = "cam0"\nfisheye = true'))
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([path], unit=1.0)
    _one_line(excinfo, str(path), "fisheye")


# --------------------------------------------------------------------------------------------------
# OpenCV FileStorage


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
def test_filestorage_one_file_per_camera(tmp_path: Path, suffix: str) -> None:
    rig = _rig()
    paths = []
    for index, camera in enumerate(rig.cameras):
        entries = {
            "image_width": camera.width,
            "image_height": camera.height,
            "camera_matrix": camera.K,
            "distortion_coefficients": camera.dist.reshape(1, -1),
            # camera 1 stores a Rodrigues vector, the others a matrix
            ("rvec" if index == 1 else "R"): cv2.Rodrigues(camera.R)[0] if index == 1 else camera.R,
            "T": (camera.t * 1000).reshape(3, 1),
        }
        if camera.rms_px is not None:
            entries["avg_reprojection_error"] = camera.rms_px
        path = tmp_path / f"{camera.name}{suffix}"
        _write_filestorage(path, entries)
        paths.append(path)
    imported = import_calibration(paths, unit=0.001)
    _assert_same(imported, rig, rms=True, tol=1e-12)
    assert detect_format(paths) == "opencv"


def test_filestorage_nodes_per_camera(tmp_path: Path) -> None:
    rig = _rig()
    path = tmp_path / "rig.yaml"
    _write_filestorage(
        path,
        {
            camera.name: {
                "K": camera.K,
                "D": camera.dist,
                "R": camera.R,
                "t": camera.t,
                "image_size": np.array([[camera.width, camera.height]], dtype=np.int32),
            }
            for camera in rig.cameras
        },
    )
    assert path.read_text().startswith("%YAML")
    assert detect_format([path]) == "opencv"
    _assert_same(import_calibration([path], unit=1.0), rig)


def test_easymocap_intri_extri_with_camera_suffixes(tmp_path: Path) -> None:
    rig = _rig()
    names = rig.names[::-1]  # 'names' gives the order
    intri, extri = tmp_path / "intri.yml", tmp_path / "extri.yml"
    entries: dict = {"names": names}
    for camera in rig.cameras:
        entries[f"K_{camera.name}"] = camera.K
        entries[f"dist_{camera.name}"] = camera.dist.reshape(1, -1)
        entries[f"H_{camera.name}"] = camera.height
        entries[f"W_{camera.name}"] = camera.width
    _write_filestorage(intri, entries)
    entries = {"names": names}
    for camera in rig.cameras:
        # EasyMocap writes both: R_ the Rodrigues vector, Rot_ the matrix (which wins), plus a time offset t_.
        entries[f"R_{camera.name}"] = cv2.Rodrigues(camera.R)[0]
        entries[f"Rot_{camera.name}"] = camera.R
        entries[f"T_{camera.name}"] = camera.t.reshape(3, 1)
        entries[f"t_{camera.name}"] = 0.0
    _write_filestorage(extri, entries)
    imported = import_calibration([intri, extri], fmt="easymocap", unit=1.0)
    _assert_same(imported, rig.subset(names))
    # An error in a merged field names the file it came from.
    entries[f"Rot_{names[1]}"] = 1.01 * rig[names[1]].R
    _write_filestorage(extri, entries)
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([intri, extri], unit=1.0)
    _one_line(excinfo, str(extri), f"camera {names[1]!r}: rotation is not a rotation matrix")


def test_opencv_stereo_calib_output(tmp_path: Path) -> None:
    """stereo_calib.cpp: intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml (R T R1 R2 P1 P2 Q); cam1 = world."""
    rig = _rig()
    left, right = rig["cam0"], rig["cam1"]
    R = right.R @ left.R.T
    T = right.t - R @ left.t
    intrinsics, extrinsics = tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml"
    _write_filestorage(intrinsics, {"M1": left.K, "D1": left.dist, "M2": right.K, "D2": right.dist})
    _write_filestorage(extrinsics, {"R": R, "T": T * 100, "R1": np.eye(3), "R2": np.eye(3), "P1": np.eye(3, 4)})
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([intrinsics, extrinsics], unit=0.01)
    _one_line(excinfo, "--image-size", "cam1")
    imported = import_calibration([intrinsics, extrinsics], unit=0.01, image_size=(1280, 720))
    assert imported.names == ["cam1", "cam2"]
    np.testing.assert_array_equal(imported["cam1"].R, np.eye(3))
    np.testing.assert_array_equal(imported["cam1"].t, np.zeros(3))
    np.testing.assert_allclose(imported["cam2"].R, R, atol=1e-12)
    np.testing.assert_allclose(imported["cam2"].t, T, atol=1e-12)
    # Relative geometry is preserved: the baseline equals the original rig's.
    baseline = np.linalg.norm(imported["cam2"].center - imported["cam1"].center)
    assert baseline == pytest.approx(np.linalg.norm(right.center - left.center), abs=1e-12)


def test_plain_yaml_intrinsics_need_no_unit(tmp_path: Path) -> None:
    """A ROS camera_info YAML (no %YAML directive, {rows, cols, data} matrices): one camera at the origin."""
    path = tmp_path / "left.yaml"
    path.write_text(
        "image_width: 800\nimage_height: 600\ncamera_name: left\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1454.03, 0, 469.791, 0, 1458.92, 180.359, 0, 0, 1]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.0118792, -1.61905, -0.0128177, -0.00135465, 0]\n"
    )
    rig = import_calibration([path])
    camera = rig["left"]
    assert camera.image_size == (800, 600)
    assert camera.K[0, 0] == 1454.03 and camera.K[1, 2] == 180.359
    np.testing.assert_array_equal(camera.R, np.eye(3))


@pytest.mark.skipif(not CHARUCO_YML.is_file(), reason=f"real OpenCV calibration file absent: {CHARUCO_YML}")
def test_real_opencv_calibration_sample_file() -> None:
    rig = import_calibration([CHARUCO_YML])
    camera = rig["tutorial_camera_charuco"]
    assert camera.image_size == (640, 480)
    assert camera.K[0, 0] == pytest.approx(452.51072219637672, rel=1e-15)
    assert camera.dist.size == 5 and camera.rms_px == pytest.approx(0.18234905535936044, rel=1e-15)


# --------------------------------------------------------------------------------------------------
# handpose3d plain text


def _five_coefficient_rig() -> Rig:
    """The cameras of :func:`_rig` with 5 distortion coefficients (the handpose3d files' model), as cam0, cam1."""
    cameras = [camera for camera in _rig().cameras if camera.dist.size == 5]
    return Rig([camera.replace(name=f"cam{index}") for index, camera in enumerate(cameras)])


def _write_handpose3d(directory: Path, rig: Rig, scale: float, digits: int = 17) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for index, camera in enumerate(rig.cameras):
        rows = "\n".join(" ".join(f"{v:.{digits}g}" for v in row) + " " for row in camera.K)
        (directory / f"c{index}.dat").write_text(
            f"intrinsic:\n{rows}\ndistortion:\n" + " ".join(repr(v) for v in camera.dist.tolist()) + " \n"
        )
        rotation = "\n".join(" ".join(f"{v:.{digits}g}" for v in row) for row in camera.R)
        translation = "\n".join(f"{v:.{digits}g}" for v in camera.t / scale)
        (directory / f"rot_trans_c{index}.dat").write_text(
            f"R:\n{rotation}\nT:\n{translation}\n\n#below is another transform, ignored\nR:\n1 0 0\n0 1 0\n0 0 1\n"
            "T:\n0\n0\n0\n"
        )


def test_handpose3d_round_trip_reorthonormalises_rounded_rotations(tmp_path: Path) -> None:
    rig = _five_coefficient_rig()
    _write_handpose3d(tmp_path / "camera_parameters", rig, scale=0.01, digits=8)
    imported = import_calibration([tmp_path / "camera_parameters"], unit=0.01, image_size=(1280, 720))
    assert imported.names == ["cam0", "cam1"]
    for name in rig:
        R = imported[name].R
        # 8 significant digits: entries off by up to 5e-9; the nearest rotation stays within that.
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        np.testing.assert_allclose(R, rig[name].R, atol=1e-8)
        np.testing.assert_allclose(imported[name].t, rig[name].t, atol=1e-9)
        np.testing.assert_allclose(imported[name].K, rig[name].K, rtol=1e-8)
    # The second R/T block (after the comment) is not taken: cam0 is not at the identity.
    assert not np.allclose(imported["cam0"].R, np.eye(3))


def test_handpose3d_image_size_from_videos_when_unknown(tmp_path: Path) -> None:
    rig = _five_coefficient_rig()
    _write_handpose3d(tmp_path, rig, scale=1.0)
    calibration = ForeignCalibration((tmp_path,), unit=1.0)
    assert calibration.format == "handpose3d" and calibration.unsized_cameras == ["cam0", "cam1"]
    with pytest.raises(CalibrationImportError) as excinfo:
        calibration.to_rig()
    _one_line(excinfo, "c0.dat", "--image-size")
    imported = calibration.to_rig({"cam0": (1280, 720), "cam1": (1280, 720)})
    _assert_same(imported, rig, tol=1e-15)


@pytest.mark.skipif(not HANDPOSE3D.is_dir(), reason=f"real handpose3d calibration absent: {HANDPOSE3D}")
def test_real_handpose3d_calibration() -> None:
    rig = import_calibration([HANDPOSE3D], unit=0.01, image_size=(720, 720))
    assert rig.names == ["cam0", "cam1"]
    cam0, cam1 = rig["cam0"], rig["cam1"]
    assert cam0.image_size == cam1.image_size == (720, 720)
    assert cam0.K[0, 0] == 926.0774422800577 and cam0.K[0, 2] == 356.0891925607645
    assert cam1.dist.tolist()[4] == -6.044993682556749
    np.testing.assert_allclose(cam0.t, [-0.02737788430243877, 0.010294288085275956, 0.1678699719310363], rtol=1e-15)
    # rot_trans_c1.dat is printed with 8 decimals: orthonormal only to ~1e-8, re-orthonormalised on import.
    np.testing.assert_allclose(cam1.R @ cam1.R.T, np.eye(3), atol=1e-15)
    # The file's second block, cam0 -> cam1, must agree with the two world -> camera poses (to its rounding).
    R01 = np.array(
        [
            [0.29887999547973493, 0.8349811330288351, -0.4620359897106675],
            [-0.6732857877838804, 0.527623336167909, 0.5179767013093204],
            [0.6762817432625791, 0.15626939117091385, 0.7198769902648636],
        ]
    )
    T01 = np.array([9.096032259574832, -5.883682166371044, 6.275524099933175]) * 0.01
    np.testing.assert_allclose(R01 @ cam0.R, cam1.R, atol=2e-8)
    np.testing.assert_allclose(R01 @ cam0.t + T01, cam1.t, atol=2e-10)
    # 12.5 cm between the webcams (if the file unit is cm, as --unit 0.01 says).
    assert np.linalg.norm(cam0.center - cam1.center) == pytest.approx(0.12519, abs=1e-4)


# --------------------------------------------------------------------------------------------------
# mvcap YAML, output, helpers


def test_mvcap_yaml_is_detected_and_metric(tmp_path: Path) -> None:
    rig = _rig()
    path = tmp_path / "rig.yaml"
    save_rig(rig, path)
    assert detect_format([path]) == "mvcap"
    assert import_calibration([path]) == rig
    assert import_calibration([path], unit=1.0) == rig
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([path], unit=0.001)
    _one_line(excinfo, str(path), "metres", "--unit")


def test_imported_rig_saves_and_loads_identically(tmp_path: Path) -> None:
    source = tmp_path / "calibration.toml"
    save_anipose(_rig(), source, unit="mm")
    imported = import_calibration([source], unit=0.001)
    save_rig(imported, tmp_path / "rig.yaml")
    assert load_rig(tmp_path / "rig.yaml") == imported


def test_parse_unit_and_image_size() -> None:
    assert parse_unit("0.001") == 0.001 and parse_unit("mm") == 0.001 and parse_unit("m") == 1.0
    assert parse_image_size("720x720") == (720, 720) and parse_image_size(" 1280 X 720 ") == (1280, 720)
    for bad in ("0", "-1", "nan", "inf", "metres", ""):
        with pytest.raises(CalibrationImportError, match="--unit"):
            parse_unit(bad)
    for bad in ("720", "0x720", "720x", "1.5x2", "axb"):
        with pytest.raises(CalibrationImportError, match="--image-size"):
            parse_image_size(bad)


def test_orthonormalize_rotation_limits() -> None:
    R, _ = _look_at(np.array([0.3, 0.4, 1.0]))
    nudged = R + 1e-8 * np.random.default_rng(0).standard_normal((3, 3))
    fixed = orthonormalize_rotation(nudged, "x")
    np.testing.assert_allclose(fixed @ fixed.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(fixed, R, atol=3e-8)
    with pytest.raises(CalibrationImportError, match="not a rotation matrix"):
        orthonormalize_rotation(R + 1e-4, "x")
    with pytest.raises(CalibrationImportError, match="reflection"):
        orthonormalize_rotation(-R, "x")


# --------------------------------------------------------------------------------------------------
# Bad inputs


def test_missing_unit_is_an_error_for_every_foreign_format(tmp_path: Path) -> None:
    rig = _rig()
    toml = tmp_path / "calibration.toml"
    save_anipose(rig, toml)
    yml = tmp_path / "cam0.yml"
    _write_filestorage(yml, {"K": rig["cam0"].K, "D": rig["cam0"].dist, "R": rig["cam0"].R, "T": rig["cam0"].t})
    text = tmp_path / "hp"
    _write_handpose3d(text, rig.subset(["cam0"]), scale=1.0)
    for paths in ([toml], [yml], [text]):
        with pytest.raises(CalibrationImportError) as excinfo:
            import_calibration(paths, image_size=(1280, 720))
        _one_line(excinfo, str(paths[0]), "--unit", "0.001")


def _broken_handpose3d(tmp_path: Path, intrinsic: str, rotation: str, translation: str = "1\n2\n3\n") -> Path:
    directory = tmp_path / "broken"
    directory.mkdir()
    (directory / "c0.dat").write_text(f"intrinsic:\n{intrinsic}\ndistortion:\n0 0 0 0 0\n")
    (directory / "rot_trans_c0.dat").write_text(f"R:\n{rotation}\nT:\n{translation}")
    return directory


GOOD_K = "900 0 640\n0 900 360\n0 0 1"
IDENTITY = "1 0 0\n0 1 0\n0 0 1"


@pytest.mark.parametrize(
    ("intrinsic", "rotation", "translation", "needles"),
    [
        ("900 0 nan\n0 900 360\n0 0 1", IDENTITY, "1\n2\n3\n", ("c0.dat", "non-finite")),
        ("900 0 640\n0 900 360", IDENTITY, "1\n2\n3\n", ("c0.dat", "'intrinsic:'", "9 values, got 6")),
        (GOOD_K, "1 0 0\n0 1 0\n0 0 1.001", "1\n2\n3\n", ("rot_trans_c0.dat", "not a rotation matrix", "0.002")),
        (GOOD_K, "1 0 0\n0 1 0\n0 0 -1", "1\n2\n3\n", ("rot_trans_c0.dat", "reflection")),
        (GOOD_K, IDENTITY, "1\n2\n", ("rot_trans_c0.dat", "'T:'", "3 values, got 2")),
        (GOOD_K, IDENTITY, "1\ntwo\n3\n", ("rot_trans_c0.dat", "line 7", "expected numbers")),
        ("900 0 640\n0 -900 360\n0 0 1", IDENTITY, "1\n2\n3\n", ("c0.dat", "fx, fy > 0")),
    ],
)
def test_malformed_handpose3d_files(
    tmp_path: Path, intrinsic: str, rotation: str, translation: str, needles: tuple[str, ...]
) -> None:
    directory = _broken_handpose3d(tmp_path, intrinsic, rotation, translation)
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([directory], unit=1.0, image_size=(1280, 720))
    _one_line(excinfo, *needles)


def test_handpose3d_missing_partner_file(tmp_path: Path) -> None:
    (tmp_path / "c0.dat").write_text(f"intrinsic:\n{GOOD_K}\ndistortion:\n0 0 0 0 0\n")
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([tmp_path], unit=1.0, image_size=(1280, 720))
    _one_line(excinfo, "c0.dat", "rot_trans_c0.dat")


def test_malformed_filestorage_and_toml(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.yml"
    garbage.write_text("%YAML:1.0\nK: : [\n")
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([garbage], unit=1.0)
    _one_line(excinfo, str(garbage), "not a valid OpenCV FileStorage")

    no_camera = tmp_path / "other.yml"
    _write_filestorage(no_camera, {"board_width": 9, "square_size": 0.025})
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([no_camera], unit=1.0)
    _one_line(excinfo, str(no_camera), "no camera found")

    bad_shape = tmp_path / "cam0.yml"
    _write_filestorage(bad_shape, {"K": np.eye(2), "D": np.zeros(5), "R": np.eye(3), "T": np.zeros(3)})
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([bad_shape], unit=1.0, image_size=(640, 480))
    _one_line(excinfo, str(bad_shape), "camera matrix", "9 values, got 4")

    half_pose = tmp_path / "cam1.yml"
    _write_filestorage(half_pose, {"K": np.eye(3), "D": np.zeros(5), "R": np.eye(3), "image_size": np.array([4, 3])})
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([half_pose], unit=1.0)
    _one_line(excinfo, str(half_pose), "rotation but no translation")

    toml = tmp_path / "calibration.toml"
    toml.write_text("[cam_0]\nname = 'a'\nsize = [10, 10\n")
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([toml], unit=1.0)
    _one_line(excinfo, str(toml), "TOML")


def test_two_cameras_without_extrinsics_are_refused(tmp_path: Path) -> None:
    paths = []
    for name in ("left", "right"):
        path = tmp_path / f"{name}.json"
        _write_filestorage(path, {"camera_matrix": np.eye(3), "dist_coeffs": np.zeros(5), "image_size": [4, 3]})
        paths.append(path)
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration(paths)
    _one_line(excinfo, "left, right", "no extrinsics")
    assert import_calibration(paths[:1])["left"].image_size == (4, 3)


def test_image_size_conflicts_and_format_problems(tmp_path: Path) -> None:
    toml = tmp_path / "calibration.toml"
    save_anipose(_rig(), toml)
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([toml], unit=1.0, image_size=(720, 720))
    _one_line(excinfo, str(toml), "1280x720", "720x720")
    unknown = tmp_path / "rig.cal"
    unknown.write_text("x")
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([unknown], unit=1.0)
    _one_line(excinfo, str(unknown), "--format")
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([toml], fmt="vicon", unit=1.0)
    _one_line(excinfo, "--format", "vicon")
    yml = tmp_path / "a.xml"
    yml.write_text("<?xml version='1.0'?><opencv_storage><K>1</K></opencv_storage>")
    with pytest.raises(CalibrationImportError) as excinfo:
        import_calibration([toml, yml], unit=1.0)
    _one_line(excinfo, "different formats")


def test_missing_files_are_mvcap_errors_naming_the_file(tmp_path: Path) -> None:
    assert issubclass(CalibrationImportError, MvcapError)
    for missing in (tmp_path / "missing.toml", tmp_path / "missing.yml", tmp_path / "c0.dat"):
        with pytest.raises(MvcapError) as excinfo:
            import_calibration([missing], unit=1.0)
        _one_line(excinfo, str(missing))
