"""Each limit of docs/limits.md: a small crafted file that would cost gigabytes gets one line, exit 2, little memory.

Every case runs the real ``mvcap`` command in a subprocess under ``/usr/bin/time`` (or ``resource`` when that
is missing) and checks its peak resident memory, so a limit that is checked only after the allocation fails.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

from mvcap.files import MAX_IMAGE_PIXELS, MAX_YAML_BYTES, check_image, image_header, parse_yaml, read_text
from mvcap.formats.mcap_records import MAX_MESSAGE_BYTES
from mvcap.formats.rig_io import MAX_CAMERAS, rig_from_dict
from mvcap.formats.session_schema import JSON_SCHEMAS, KEYPOINTS2D_SCHEMA
from mvcap.geometry.camera import CalibrationError

#: Peak memory a refused hostile input may cost (the process with numpy, OpenCV and MCAP loaded is ~150 MB).
BUDGET_BYTES = 400 * 2**20

BOARD_YAML = "type: chessboard\ninner_corners: [9, 6]\nsquare_length: 0.025\n"


def _mvcap(*args: object, cwd: Path) -> tuple[subprocess.CompletedProcess[str], int]:
    """Run ``mvcap ARGS``; the result and the child's peak resident memory in bytes."""
    command = [sys.executable, "-c", "from mvcap.cli import main; raise SystemExit(main())", *map(str, args)]
    time = shutil.which("time") or ("/usr/bin/time" if Path("/usr/bin/time").exists() else None)
    if time is not None:
        report = cwd / ".time"
        result = subprocess.run([time, "-f", "%M", "-o", str(report), *command], cwd=cwd, capture_output=True,
                                text=True, timeout=120)
        peak_kb = int(report.read_text().strip().splitlines()[-1])
    else:  # RUSAGE_CHILDREN is the largest child so far: fine for one child per test
        result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=120)
        peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return result, peak_kb * 1024


def _refused(result: subprocess.CompletedProcess[str], peak: int, *fragments: str) -> None:
    # Progress lines ("calibrating ...") may come first; the error is one line, the last.
    errors = [line for line in result.stderr.splitlines() if line.startswith("mvcap: error: ")]
    assert result.returncode == 2, result.stderr
    assert len(errors) == 1 and result.stderr.strip().splitlines()[-1] == errors[0], result.stderr
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    assert len(errors[0]) < 1000
    assert peak < BUDGET_BYTES, f"peak memory {peak / 2**20:.0f} MiB"


def _jpeg_header(width: int, height: int) -> bytes:
    """A JPEG that is only a header: SOI, a baseline frame header declaring width x height, EOI."""
    sof = struct.pack(">BHHB", 8, height, width, 1) + bytes([1, 0x11, 0])
    return b"\xff\xd8" + b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00" + bytes(9) + \
        b"\xff\xc0" + struct.pack(">H", 2 + len(sof)) + sof + b"\xff\xd9"


def _png(width: int, height: int, rows_of_zeros: bool = True) -> bytes:
    """A grey 8-bit PNG whose every row is zeros: zlib squeezes width*height bytes ~1000 times."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    compressor = zlib.compressobj(9)
    row = bytes(width + 1)
    data = b"".join(compressor.compress(row) for _ in range(height)) + compressor.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", data) + chunk(b"IEND", b""))


def _board_folder(tmp_path: Path, name: str, data: bytes) -> Path:
    boards = tmp_path / "boards"
    (boards / "cam0").mkdir(parents=True)
    (boards / "board.yaml").write_text(BOARD_YAML)
    (boards / "cam0" / name).write_bytes(data)
    return boards


def test_opencv_pixel_limit_matches_mvcap() -> None:
    import mvcap  # noqa: F401  (sets the variable)

    assert os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] == str(MAX_IMAGE_PIXELS)


def test_image_header_reads_jpeg_and_png_sizes() -> None:
    assert image_header(_jpeg_header(640, 480)) == ("jpeg", (640, 480))
    assert image_header(_png(64, 48)) == ("png", (64, 48))
    assert image_header(b"GIF89a") is None
    with pytest.raises(CalibrationError, match="declares 32000x32000"):
        check_image(_jpeg_header(32000, 32000), "x.jpg", CalibrationError)
    with pytest.raises(CalibrationError, match="camera's images are 640x480"):
        check_image(_png(64, 48), "x.png", CalibrationError, expected_size=(640, 480))
    with pytest.raises(CalibrationError, match="cut off"):
        check_image(_jpeg_header(640, 480)[:12], "x.jpg", CalibrationError)


def test_jpeg_declaring_32000x32000_in_a_board_folder(tmp_path: Path) -> None:
    data = _jpeg_header(32000, 32000)
    assert len(data) < 100
    boards = _board_folder(tmp_path, "000000.jpg", data)
    result, peak = _mvcap("calibrate", boards, "-o", tmp_path / "rig.yaml", cwd=tmp_path)
    _refused(result, peak, "000000.jpg", "32000x32000", "limit")
    assert not (tmp_path / "rig.yaml").exists()


def test_png_zlib_bomb_in_a_board_folder(tmp_path: Path) -> None:
    data = _png(20000, 20000)  # 400 MB of pixels
    assert len(data) < 1_000_000
    boards = _board_folder(tmp_path, "000000.png", data)
    result, peak = _mvcap("calibrate", boards, "-o", tmp_path / "rig.yaml", cwd=tmp_path)
    _refused(result, peak, "000000.png", "20000x20000")


def _camera(image_size: object = (640, 480)) -> dict:
    return {"image_size": list(image_size) if isinstance(image_size, tuple) else image_size,
            "K": [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]],
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0], "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "t": [0.0, 0.0, 1.0]}


def _alias_bomb(levels: int = 9, width: int = 9) -> str:
    """Each level lists the previous one ``width`` times: ``width ** levels`` values from a few hundred bytes."""
    lines = ["a0: &a0 [0, 0, 0, 0, 0, 0, 0, 0, 0]"]
    for level in range(1, levels):
        lines.append(f"a{level}: &a{level} [{', '.join([f'*a{level - 1}'] * width)}]")
    return "\n".join(lines) + "\n"


def test_yaml_alias_bomb_calibration(tmp_path: Path) -> None:
    # 60,000 cameras from one shared camera mapping, the audit's case.
    text = "units: m\nc: &c " + repr(_camera()).replace("'", '"') + "\ncameras:\n"
    text += "".join(f"  cam{index}: *c\n" for index in range(60_000))
    path = tmp_path / "bomb.yaml"
    path.write_text(text)
    assert path.stat().st_size < 1_500_000
    result, peak = _mvcap("simulate", "--rig", path, "-o", tmp_path / "s.mcap", cwd=tmp_path)
    _refused(result, peak, "bomb.yaml")
    # A 9 ** 9 alias list (the recorded-pipeline case) in a calibration.
    path.write_text(_alias_bomb() + "units: m\ncameras: {}\n")
    result, peak = _mvcap("simulate", "--rig", path, "-o", tmp_path / "s.mcap", cwd=tmp_path)
    _refused(result, peak, "bomb.yaml", "aliases")


def test_yaml_size_limit(tmp_path: Path) -> None:
    path = tmp_path / "big.yaml"
    path.write_bytes(b"#" * (MAX_YAML_BYTES + 1))
    result, peak = _mvcap("simulate", "--rig", path, "-o", tmp_path / "s.mcap", cwd=tmp_path)
    _refused(result, peak, "big.yaml", "limit")


def test_parse_yaml_limits_in_process() -> None:
    with pytest.raises(CalibrationError, match="aliases"):
        parse_yaml(_alias_bomb(), "x", CalibrationError)
    with pytest.raises(CalibrationError, match="recursive"):
        parse_yaml("a: &a [*a]\n", "x", CalibrationError)
    with pytest.raises(CalibrationError, match=r"nested too deeply|not valid YAML"):
        parse_yaml("[" * 100_000, "x", CalibrationError)
    assert parse_yaml("a: &x [1, 2]\nb: *x\n", "x") == {"a": [1, 2], "b": [1, 2]}  # a benign alias still reads


def _mcap_with_message(path: Path, topic: str, size: int) -> None:
    """A zstd-chunked MCAP whose one message is ``size`` zero bytes (the file stays small)."""
    with open(path, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD)
        writer.start(profile="", library="test")
        schema = writer.register_schema(name=KEYPOINTS2D_SCHEMA, encoding="jsonschema",
                                        data=json.dumps(JSON_SCHEMAS[KEYPOINTS2D_SCHEMA]).encode())
        channel = writer.register_channel(topic=topic, message_encoding="json", schema_id=schema)
        writer.add_message(channel, log_time=0, publish_time=0, data=bytes(size))
        writer.finish()


def test_oversized_message(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    _mcap_with_message(path, "/cam0/keypoints2d", MAX_MESSAGE_BYTES + 1)
    assert path.stat().st_size < 1_000_000
    result, peak = _mvcap("info", path, cwd=tmp_path)
    _refused(result, peak, "big.mcap", "limit")


def _empty_entities(path: Path, count: int) -> None:
    """A SceneUpdate of ``count`` empty entities: 2 bytes of wire each, zstd-compressed to a few KB in all."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from mvcap.formats.mcap_io import McapWriter

    update = SceneUpdate()
    for _ in range(count):
        update.entities.add()
    with McapWriter(path) as writer:
        writer.write_protobuf("/hand/scene", update, 1)


@pytest.mark.parametrize("count", [400_000, 3_000_000])
def test_protobuf_sub_message_bomb(tmp_path: Path, count: int) -> None:
    """Empty sub-messages cost ~2.7 KB each as a comparable tree: 400,000 in a 7 KB file took 1.1 GB in a diff."""
    path = tmp_path / "bomb.mcap"
    _empty_entities(path, count)
    assert path.stat().st_size < 1_000_000
    result, peak = _mvcap("diff", path, path, cwd=tmp_path)
    _refused(result, peak, "sub-messages" if count < 2_000_000 else "limit")


def test_calibration_values_checked_at_read() -> None:
    def rig(**changes: object) -> dict:
        camera = {**_camera(), **changes}
        return {"units": "m", "cameras": {"cam0": camera, "cam1": {**camera, "t": [0.5, 0.0, 1.0]}}}

    for document, message in [
        (rig(fisheye=True), "unknown key 'fisheye'"),
        (rig(rms_px=-3), "rms_px"),
        (rig(rms_px=float("nan")), "rms_px"),
        (rig(image_size=[10**12, 1]), "over the limit"),
        ({"units": "m", "cameras": {"cam/../x": _camera()}}, "camera name 'cam/../x'"),
        ({"units": "m", "cameras": {f"c{i}": _camera() for i in range(MAX_CAMERAS + 1)}}, "camera limit"),
        ({"units": "m", "cameras": {"cam0": _camera()}, "extra": 1}, "unknown key 'extra'"),
    ]:
        with pytest.raises(CalibrationError, match=message):
            rig_from_dict(document, "rig.yaml")
    assert len(rig_from_dict({"units": "m", "cameras": {0: _camera()}})) == 1  # YAML's unquoted 0 names "0"


def test_binary_toml_and_import_of_unusable_rigs(tmp_path: Path) -> None:
    (tmp_path / "calibration.toml").write_bytes(bytes(range(256)) * 4)
    result, peak = _mvcap("import", "calib", tmp_path / "calibration.toml", "--unit", "m", "-o",
                          tmp_path / "rig.yaml", cwd=tmp_path)
    _refused(result, peak, "calibration.toml", "UTF-8")
    (tmp_path / "calibration.toml").write_text(
        '[cam_0]\nname = "cam/../x"\nsize = [640, 480]\nmatrix = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], '
        "[0.0, 0.0, 1.0]]\ndistortions = [0.0, 0.0, 0.0, 0.0, 0.0]\nrotation = [0.0, 0.0, 0.0]\n"
        "translation = [0.0, 0.0, 0.0]\n"
    )
    result, peak = _mvcap("import", "calib", tmp_path / "calibration.toml", "--unit", "m", "-o",
                          tmp_path / "rig.yaml", cwd=tmp_path)
    _refused(result, peak, "cam/../x")
    assert not (tmp_path / "rig.yaml").exists()


def test_simulate_zero_cameras_refused(tmp_path: Path) -> None:
    result, peak = _mvcap("simulate", "--cameras", "0", "-o", tmp_path / "s.mcap", cwd=tmp_path)
    _refused(result, peak, "--cameras")
    assert not (tmp_path / "s.mcap").exists()


def test_text_size_limit(tmp_path: Path) -> None:
    path = tmp_path / "t.txt"
    path.write_bytes(b"0\n" * 100)
    with pytest.raises(CalibrationError, match="limit"):
        read_text(path, "timestamps", CalibrationError, max_bytes=100)
    assert read_text(path, "timestamps", CalibrationError, max_bytes=200) == "0\n" * 100

