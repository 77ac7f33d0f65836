"""Video import: synthetic MJPEG/MPEG-4 videos to session MCAPs, timestamps, passthrough, bad inputs, real video."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.errors import MvcapError
from mvcap.formats.calib_import import ForeignCalibration
from mvcap.formats.mcap_io import McapReader
from mvcap.formats.session import Session
from mvcap.formats.video_import import (
    STANDARD_DHT_SEGMENT,
    VideoImportError,
    find_videos,
    frame_count_tolerance,
    import_videos,
    jpeg_with_huffman_tables,
    match_videos,
    read_timestamps_csv,
)
from mvcap.geometry.camera import Camera, Rig

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
HANDPOSE3D = SHARED_DATA / "handpose3d_stereo_hands"
WIDTH, HEIGHT = 64, 48
FPS = 25.0
FRAMES = 12


def _level(camera: int, frame: int) -> int:
    """Grey level of a synthetic frame: distinct per camera and frame, far from 0 and 255."""
    return 20 + (7 * frame) % 98 + 100 * camera


def _write_video(
    path: Path, camera: int, frames: int = FRAMES, fps: float = FPS, size=(WIDTH, HEIGHT), fourcc: str = "MJPG"
) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    assert writer.isOpened(), f"this OpenCV cannot write {fourcc} to {path.suffix}"
    for frame in range(frames):
        writer.write(np.full((size[1], size[0], 3), _level(camera, frame), np.uint8))
    writer.release()
    return path


def _rig(names=("cam0", "cam1"), size=(WIDTH, HEIGHT)) -> Rig:
    cameras = []
    for index, name in enumerate(names):
        center = np.array([0.5 * (index - 0.5), -0.6, 0.4])
        forward = -center / np.linalg.norm(center)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])
        K = np.array([[60.0, 0.0, size[0] / 2], [0.0, 60.0, size[1] / 2], [0.0, 0.0, 1.0]])
        cameras.append(Camera(name, size, K, np.array([0.01, -0.002, 0.0, 0.0, 0.0]), R, -R @ center))
    return Rig(cameras)


@pytest.fixture()
def videos(tmp_path: Path) -> Path:
    """``media/cam0_test.avi``, ``media/cam1_test.avi``: 12 MJPEG frames at 25 fps, 64x48."""
    media = tmp_path / "media"
    media.mkdir()
    for camera in range(2):
        _write_video(media / f"cam{camera}_test.avi", camera)
    return media


def _decoded_levels(session: Session, camera: str) -> tuple[list[int], list[float]]:
    times, levels = [], []
    for time, data, image_format in session.iter_images(camera):
        assert image_format == "jpeg"
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (HEIGHT, WIDTH, 3)
        times.append(time)
        levels.append(float(image.mean()))
    return times, levels


def _one_line(excinfo: pytest.ExceptionInfo, *needles: str) -> None:
    message = str(excinfo.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message


# --------------------------------------------------------------------------------------------------
# Import


def test_import_two_cameras_with_container_timestamps(videos: Path, tmp_path: Path) -> None:
    rig = _rig()
    out = tmp_path / "session.mcap"
    summary = import_videos([videos], rig, out, show_progress=False)
    assert [camera.frames for camera in summary.cameras] == [FRAMES, FRAMES]
    assert summary.timestamps == "container" and summary.images == 2 * FRAMES

    session = Session.open(out)
    assert session.cameras == ["cam0", "cam1"]
    for name in rig:
        imported, original = session.rig[name], rig[name]
        assert imported.image_size == (WIDTH, HEIGHT)
        np.testing.assert_array_equal(imported.K, original.K)
        np.testing.assert_allclose(imported.R, original.R, atol=1e-12)
        np.testing.assert_allclose(imported.t, original.t, atol=1e-12)
    period_ns = round(1e9 / FPS)
    for index, name in enumerate(rig):
        times, levels = _decoded_levels(session, name)
        assert times == [frame * period_ns for frame in range(FRAMES)]
        # Uniform frames survive MJPEG + JPEG re-encoding to within a grey level or two.
        np.testing.assert_allclose(levels, [_level(index, frame) for frame in range(FRAMES)], atol=2.0)

    # Messages are interleaved in capture-time order: cam0, cam1, cam0, cam1, ...
    images = [(topic, time) for topic, time, _ in McapReader(out).iter_messages() if topic.endswith("/image")]
    assert [time for _, time in images] == sorted(time for _, time in images)
    assert [topic for topic, _ in images[:4]] == ["/cam0/image", "/cam1/image"] * 2
    assert session.metadata["mvcap.session"]["generator"] == "mvcap import videos"
    assert session.metadata["mvcap.session"]["fps"] == "25.0"


def test_output_bytes_are_deterministic(videos: Path, tmp_path: Path) -> None:
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    import_videos([videos], _rig(), first, quality=75, show_progress=False)
    import_videos(
        {"cam1": videos / "cam1_test.avi", "cam0": videos / "cam0_test.avi"},
        _rig(),
        second,
        quality=75,
        show_progress=False,
    )
    assert first.read_bytes() == second.read_bytes()


def test_quality_changes_the_jpeg_size(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    media = tmp_path / "media"
    media.mkdir()
    for camera in range(2):
        writer = cv2.VideoWriter(str(media / f"cam{camera}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (64, 48))
        for _ in range(3):
            writer.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
        writer.release()
    sizes = {}
    for quality in (30, 95):
        out = tmp_path / f"q{quality}.mcap"
        import_videos([media], _rig(), out, quality=quality, show_progress=False)
        sizes[quality] = sum(len(data) for _, data, _ in Session.open(out).iter_images("cam0"))
    assert sizes[95] > 1.5 * sizes[30]


def test_fps_override_and_max_frames(videos: Path, tmp_path: Path) -> None:
    out = tmp_path / "session.mcap"
    summary = import_videos([videos], _rig(), out, fps=30.0, max_frames=5, show_progress=False)
    assert summary.timestamps == "fps" and [camera.frames for camera in summary.cameras] == [5, 5]
    times, levels = _decoded_levels(Session.open(out), "cam1")
    assert times == [round(frame * 1e9 / 30) for frame in range(5)]
    np.testing.assert_allclose(levels, [_level(1, frame) for frame in range(5)], atol=2.0)


def test_timestamps_csv_beside_the_videos(videos: Path, tmp_path: Path) -> None:
    # Unsynchronised cameras: cam1 lags cam0 by 7 ms and has jitter; Unix-epoch nanoseconds.
    start = 1_700_000_000_000_000_000
    jitter = [0, 900_000, -400_000, 1_200_000, 0, -800_000, 300_000, 0, 500_000, -200_000, 0, 100_000]
    expected = {
        "cam0": [start + frame * 40_000_000 for frame in range(FRAMES)],
        "cam1": [start + 7_000_000 + frame * 40_000_000 + jitter[frame] for frame in range(FRAMES)],
    }
    for name, times in expected.items():
        lines = ["frame,timestamp_ns"] + [f"{frame},{time}" for frame, time in enumerate(times)]
        (videos / f"{name}_test.timestamps.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "session.mcap"
    summary = import_videos([videos], _rig(), out, show_progress=False)
    assert summary.timestamps == "csv"
    session = Session.open(out)
    for name, times in expected.items():
        assert _decoded_levels(session, name)[0] == times
    images = [time for topic, time, _ in McapReader(out).iter_messages() if topic.endswith("/image")]
    assert images == sorted(images)

    # An explicit mapping, and a --fps on top of it, which is refused.
    explicit = {name: videos / f"{name}_test.timestamps.csv" for name in expected}
    second = tmp_path / "explicit.mcap"
    import_videos([videos], _rig(), second, timestamps=explicit, show_progress=False)
    assert second.read_bytes() == out.read_bytes()
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([videos], _rig(), tmp_path / "x.mcap", fps=25.0, timestamps=explicit, show_progress=False)
    _one_line(excinfo, "--fps")


def test_foreign_calibration_without_image_size_takes_the_video_size(videos: Path, tmp_path: Path) -> None:
    calibration_dir = tmp_path / "camera_parameters"
    calibration_dir.mkdir()
    for index, camera in enumerate(_rig().cameras):
        rows = "\n".join(" ".join(repr(v) for v in row) for row in camera.K.tolist())
        (calibration_dir / f"c{index}.dat").write_text(f"intrinsic:\n{rows}\ndistortion:\n0.01 -0.002 0 0 0\n")
        rotation = "\n".join(" ".join(repr(v) for v in row) for row in camera.R.tolist())
        translation = "\n".join(repr(v) for v in (camera.t * 100).tolist())
        (calibration_dir / f"rot_trans_c{index}.dat").write_text(f"R:\n{rotation}\nT:\n{translation}\n")
    calibration = ForeignCalibration((calibration_dir,), unit=0.01)
    out = tmp_path / "session.mcap"
    summary = import_videos([videos], calibration, out, show_progress=False)
    assert summary.image_size_from_video == ("cam0", "cam1")
    rig = Session.open(out).rig
    assert rig["cam1"].image_size == (WIDTH, HEIGHT)
    np.testing.assert_allclose(rig["cam1"].t, _rig()["cam1"].t, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Passthrough


def _raw_packets(path: Path) -> list[bytes]:
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    assert capture.set(cv2.CAP_PROP_FORMAT, -1)
    packets = []
    while True:
        ok, packet = capture.read()
        if not ok:
            return packets
        packets.append(packet.tobytes())


def test_passthrough_stores_the_mjpeg_packets_unchanged(videos: Path, tmp_path: Path) -> None:
    out = tmp_path / "session.mcap"
    summary = import_videos([videos], _rig(), out, passthrough=True, show_progress=False)
    assert summary.passthrough and summary.cameras[0].codec == "MJPG"
    session = Session.open(out)
    for index, name in enumerate(_rig()):
        stored = [data for _, data, _ in session.iter_images(name)]
        assert stored == _raw_packets(videos / f"{name}_test.avi")
        times, levels = _decoded_levels(session, name)
        assert times == [frame * 40_000_000 for frame in range(FRAMES)]
        np.testing.assert_allclose(levels, [_level(index, frame) for frame in range(FRAMES)], atol=2.0)


def test_passthrough_refuses_non_mjpeg_video(tmp_path: Path) -> None:
    media = tmp_path / "media"
    media.mkdir()
    for camera in range(2):
        _write_video(media / f"cam{camera}.mp4", camera, fourcc="mp4v")
    import_videos([media], _rig(), tmp_path / "ok.mcap", show_progress=False)  # re-encoding works
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([media], _rig(), tmp_path / "session.mcap", passthrough=True, show_progress=False)
    _one_line(excinfo, "cam0.mp4", "Motion-JPEG", "drop --passthrough")
    assert not (tmp_path / "session.mcap").exists()


def _segments(jpeg: bytes) -> list[tuple[int, bytes]]:
    segments, position = [], 2
    while jpeg[position + 1] != 0xDA:
        length = int.from_bytes(jpeg[position + 2 : position + 4], "big")
        segments.append((jpeg[position + 1], jpeg[position + 4 : position + 2 + length]))
        position += 2 + length
    return segments


def _huffman_tables(bodies: list[bytes]) -> dict[int, bytes]:
    tables = {}
    for body in bodies:
        position = 0
        while position < len(body):
            count = sum(body[position + 1 : position + 17])
            tables[body[position]] = body[position + 1 : position + 17 + count]
            position += 17 + count
    return tables


def test_standard_huffman_tables_repair_mjpeg_packets() -> None:
    image = np.random.default_rng(1).integers(0, 256, (32, 48, 3), dtype=np.uint8)
    jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    # libjpeg without optimised coding uses the tables of T.81 Annex K.3: ours must be the same.
    ours = _huffman_tables(
        [body for marker, body in _segments(b"\xff\xd8" + STANDARD_DHT_SEGMENT + b"\xff\xda") if marker == 0xC4]
    )
    libjpeg = _huffman_tables([body for marker, body in _segments(jpeg) if marker == 0xC4])
    assert ours == libjpeg and sorted(ours) == [0x00, 0x01, 0x10, 0x11]

    # An AVI1-style packet without DHT decodes to the very same pixels once repaired.
    stripped, position = bytearray(jpeg[:2]), 2
    while jpeg[position + 1] != 0xDA:
        length = int.from_bytes(jpeg[position + 2 : position + 4], "big")
        if jpeg[position + 1] != 0xC4:
            stripped += jpeg[position : position + 2 + length]
        position += 2 + length
    stripped += jpeg[position:]
    repaired, size = jpeg_with_huffman_tables(bytes(stripped))
    assert size == (48, 32) and len(repaired) == len(stripped) + len(STANDARD_DHT_SEGMENT)
    original = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(repaired, np.uint8), cv2.IMREAD_COLOR), original)
    assert jpeg_with_huffman_tables(jpeg) == (jpeg, (48, 32))
    for bad in (b"", b"\x00\x00\x00\x01", jpeg[:20]):
        with pytest.raises(ValueError):
            jpeg_with_huffman_tables(bad)


# --------------------------------------------------------------------------------------------------
# Matching videos to cameras


def test_match_videos_by_stem_and_prefix() -> None:
    names = ["cam0", "cam1", "cam10"]
    videos = [Path("x/cam10.avi"), Path("x/cam1-left.mp4"), Path("x/cam0_test.mp4")]
    assert match_videos(videos, names) == {"cam0": videos[2], "cam1": videos[1], "cam10": videos[0]}
    with pytest.raises(VideoImportError) as excinfo:
        match_videos([Path("cam01.mp4"), Path("cam1.mp4")], ["cam0", "cam1"])
    _one_line(excinfo, "cam01.mp4", "matches no camera", "cameras: cam0, cam1", "videos: cam01.mp4, cam1.mp4")
    with pytest.raises(VideoImportError) as excinfo:
        match_videos([Path("cam0.mp4")], ["cam0", "cam1"])
    _one_line(excinfo, "no video for camera(s) cam1")
    with pytest.raises(VideoImportError) as excinfo:
        match_videos([Path("cam_a_1.mp4")], ["cam", "cam_a"])
    _one_line(excinfo, "several cameras (cam, cam_a)")
    with pytest.raises(VideoImportError) as excinfo:
        match_videos([Path("cam0.mp4"), Path("cam0_b.mp4")], ["cam0"])
    _one_line(excinfo, "cam0_b.mp4", "already has video cam0.mp4")


def test_rig_and_videos_must_correspond(videos: Path, tmp_path: Path) -> None:
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([videos], _rig(("cam0", "cam1", "cam2")), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "no video for camera(s) cam2")
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([videos], _rig(("cam0",)), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam1_test.avi", "matches no camera")
    with pytest.raises(VideoImportError) as excinfo:
        import_videos({"cam0": videos / "cam0_test.avi"}, _rig(), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam0", "cam1")
    spaced = tmp_path / "spaced"
    spaced.mkdir()
    _write_video(spaced / "left cam.avi", 0)
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([spaced], _rig(("left cam",)), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "'left cam'", "topic segment")
    with pytest.raises(VideoImportError) as excinfo:
        find_videos([tmp_path / "nothing_here"])
    _one_line(excinfo, "nothing_here", "no such file")
    assert not (tmp_path / "s.mcap").exists()


# --------------------------------------------------------------------------------------------------
# Bad videos


def test_unreadable_and_truncated_videos(videos: Path, tmp_path: Path) -> None:
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "cam0.mp4").write_text("this is not a video\n")
    _write_video(fake / "cam1.avi", 1)
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([fake], _rig(), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam0.mp4", "cannot open")

    truncated = tmp_path / "truncated"
    truncated.mkdir()
    for camera in range(2):
        _write_video(truncated / f"cam{camera}.avi", camera, frames=30)
    data = (truncated / "cam1.avi").read_bytes()
    (truncated / "cam1.avi").write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([truncated], _rig(), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam1.avi", "of the 30 frames", "truncated")

    mp4 = tmp_path / "mp4"
    mp4.mkdir()
    for camera in range(2):
        _write_video(mp4 / f"cam{camera}.mp4", camera, fourcc="mp4v")
    data = (mp4 / "cam0.mp4").read_bytes()
    (mp4 / "cam0.mp4").write_bytes(data[: len(data) // 2])  # no moov atom: not openable
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([mp4], _rig(), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam0.mp4", "cannot open")
    assert not (tmp_path / "s.mcap").exists()


def test_frame_counts_and_rates_must_agree(tmp_path: Path) -> None:
    assert frame_count_tolerance(100) == 5 and frame_count_tolerance(1000) == 20
    counts = tmp_path / "counts"
    counts.mkdir()
    _write_video(counts / "cam0.avi", 0, frames=FRAMES)
    _write_video(counts / "cam1.avi", 1, frames=FRAMES + 6)
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([counts], _rig(), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam0.avi", "12 frames", "cam1.avi has 18")
    # Within the tolerance (5 frames): imported, each camera with its own count.
    _write_video(counts / "cam1.avi", 1, frames=FRAMES + 5)
    summary = import_videos([counts], _rig(), tmp_path / "s.mcap", show_progress=False)
    assert [camera.frames for camera in summary.cameras] == [FRAMES, FRAMES + 5]

    rates = tmp_path / "rates"
    rates.mkdir()
    _write_video(rates / "cam0.avi", 0, fps=25.0)
    _write_video(rates / "cam1.avi", 1, fps=30.0)
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([rates], _rig(), tmp_path / "r.mcap", show_progress=False)
    _one_line(excinfo, "cam1.avi", "30.000 fps", "25.000 fps")
    assert not (tmp_path / "r.mcap").exists()


def test_calibration_image_size_must_match_the_frames(videos: Path, tmp_path: Path) -> None:
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([videos], _rig(size=(128, 96)), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam0_test.avi", "64x48", "128x96", "crop")


def test_bad_timestamps_files(videos: Path, tmp_path: Path) -> None:
    def write(name: str, text: str) -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    good = "frame,timestamp_ns\n" + "".join(f"{i},{1000 + 40 * i}\n" for i in range(FRAMES))
    assert read_timestamps_csv(write("good.csv", good)).tolist() == [1000 + 40 * i for i in range(FRAMES)]
    cases = {
        "index,time\n0,1\n": "header frame,timestamp_ns",
        "frame,timestamp_ns\n0,5\n1,5\n": "line 3: timestamp_ns 5 is not after 5",
        "frame,timestamp_ns\n0,5\n2,9\n": "line 3: frame 2, expected 1",
        "frame,timestamp_ns\n0,1.5e9\n": "line 2: expected two integers",
        "frame,timestamp_ns\n0,-3\n": "outside [0, 2^63)",
        "frame,timestamp_ns\n": "no timestamps",
    }
    for index, (text, needle) in enumerate(cases.items()):
        path = write(f"bad{index}.csv", text)
        with pytest.raises(VideoImportError) as excinfo:
            read_timestamps_csv(path)
        _one_line(excinfo, str(path), needle)

    short = write("short.csv", "frame,timestamp_ns\n" + "".join(f"{i},{40 * i}\n" for i in range(FRAMES - 1)))
    long = write("long.csv", good + f"{FRAMES},{1000 + 40 * FRAMES}\n")
    for path, needle in ((short, "has more"), (long, f"has {FRAMES}")):
        with pytest.raises(VideoImportError) as excinfo:
            import_videos(
                [videos],
                _rig(),
                tmp_path / "s.mcap",
                timestamps={"cam0": write("c0.csv", good), "cam1": path},
                show_progress=False,
            )
        _one_line(excinfo, str(path), needle)
    # A timestamps file for one camera only is ambiguous: refused.
    write("unused.csv", good).rename(videos / "cam0.timestamps.csv")
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([videos], _rig(), tmp_path / "s.mcap", show_progress=False)
    _one_line(excinfo, "cam0.timestamps.csv", "not for cam1")
    assert not (tmp_path / "s.mcap").exists()


def test_bad_options(videos: Path, tmp_path: Path) -> None:
    for options, needle in (({"quality": 0}, "--quality"), ({"fps": -1.0}, "--fps"), ({"max_frames": 0}, "max_frames")):
        with pytest.raises(MvcapError) as excinfo:
            import_videos([videos], _rig(), tmp_path / "s.mcap", show_progress=False, **options)
        _one_line(excinfo, needle)


# --------------------------------------------------------------------------------------------------
# Real video


@pytest.mark.skipif(not HANDPOSE3D.is_dir(), reason=f"real handpose3d videos absent: {HANDPOSE3D}")
def test_real_handpose3d_videos_with_their_calibration(tmp_path: Path) -> None:
    calibration = ForeignCalibration((HANDPOSE3D / "camera_parameters",), fmt="handpose3d", unit=0.01)
    out = tmp_path / "handpose3d.mcap"
    summary = import_videos([HANDPOSE3D / "media"], calibration, out, max_frames=10, show_progress=False)
    assert [(camera.name, camera.video.name) for camera in summary.cameras] == [
        ("cam0", "cam0_test.mp4"),
        ("cam1", "cam1_test.mp4"),
    ]
    assert [camera.declared_frames for camera in summary.cameras] == [378, 378]
    session = Session.open(out)
    assert session.cameras == ["cam0", "cam1"]
    assert session.rig["cam0"].image_size == (720, 720)
    for name in session.cameras:
        images = list(session.iter_images(name))
        assert [time for time, _, _ in images] == [round(frame * 1e9 / 30) for frame in range(10)]
        for _, data, _ in images:
            assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (720, 720, 3)
    # The calibration is for the 720x720 crop: claiming the webcam's 1280x720 is caught.
    wrong = ForeignCalibration((HANDPOSE3D / "camera_parameters",), unit=0.01, image_size=(1280, 720))
    with pytest.raises(VideoImportError) as excinfo:
        import_videos([HANDPOSE3D / "media"], wrong, tmp_path / "wrong.mcap", max_frames=2, show_progress=False)
    _one_line(excinfo, "cam0_test.mp4", "720x720", "1280x720")
