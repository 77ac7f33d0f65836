"""Tests of mvcap.formats.ros2: ROS 2 bags (MCAP storage) as image sources and their conversion to sessions."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.writer import Writer as PlainMcapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from mvcap.formats.ros2 import (
    CAMERA_INFO_SCHEMA,
    COMPRESSED_IMAGE_SCHEMA,
    IMAGE_SCHEMA,
    ROS2_MSGDEFS,
    Ros2BagError,
    UnsupportedImageError,
    camera_info_candidates,
    camera_name_for_topic,
    convert_ros2_bag,
    encode_png,
    image_format,
    is_ros2_bag,
    open_ros2_bag,
    parse_camera_topics,
    raw_image_to_array,
)
from mvcap.formats.session import Session, SessionWriter
from mvcap.geometry.camera import Camera, Rig

PERIOD_NS = 33_333_333  # 30 fps
START_NS = 1_700_000_000 * 10**9  # Unix-epoch-like stamps
TRANSPORT_DELAY_NS = 4_000_000  # the recorder receives each image 4 ms after its capture
SIZE = (64, 48)  # width, height: small images keep the tests fast
FRAMES = 5


def rotation(rvec: list[float]) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def make_rig() -> Rig:
    """Three cameras, not in name order, with 5- and 8-coefficient distortion."""
    K = np.array([[52.5, 0.0, 31.7], [0.0, 51.9, 24.2], [0.0, 0.0, 1.0]])
    return Rig(
        [
            Camera("cam1", SIZE, K, [-0.21, 0.05, 1e-3, -2e-3, -0.01], rotation([0.1, -1.4, 0.2]), [0.31, -0.12, 1.4]),
            Camera("cam0", SIZE, K * [[1.1], [1.1], [1]], [0.5, -0.1, 2e-4, 1e-4, 0.03, 0.45, -0.08, 0.02],
                   rotation([0.05, 0.02, 3.1]), [-0.05, 0.21, 1.13]),
            Camera("cam2", SIZE, K * [[0.9], [0.9], [1]], [-0.3, 0.09, 0.0, 1e-3, 0.0], rotation([2.9, 0.3, -0.4]),
                   [0.01, 0.02, 0.97]),
        ]
    )  # fmt: skip


def stamp(time_ns: int) -> dict:
    return {"sec": time_ns // 10**9, "nanosec": time_ns % 10**9}


def header(time_ns: int, frame_id: str) -> dict:
    return {"stamp": stamp(time_ns), "frame_id": frame_id}


def camera_info(camera: Camera, time_ns: int, **changes: object) -> dict:
    """A sensor_msgs/CameraInfo of a camera (plumb_bob or rational_polynomial, as ROS drivers write)."""
    model = "rational_polynomial" if camera.dist.size == 8 else "plumb_bob"
    message = {
        "header": header(time_ns, camera.name),
        "height": camera.height,
        "width": camera.width,
        "distortion_model": model,
        "d": camera.dist.tolist() if camera.dist.size == 8 else camera.dist8[:5].tolist(),
        "k": camera.K.ravel().tolist(),
        "r": np.eye(3).ravel().tolist(),
        "p": np.hstack([camera.K, np.zeros((3, 1))]).ravel().tolist(),
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }
    message.update(changes)
    return message


def jpeg(frame: int, camera: int) -> bytes:
    """A small JPEG whose content depends on the frame and camera."""
    y, x = np.mgrid[0 : SIZE[1], 0 : SIZE[0]]
    image = np.stack([(x * 4 + frame * 20) % 256, (y * 5 + camera * 60) % 256, np.full_like(x, 40 * frame)], -1)
    ok, buffer = cv2.imencode(".jpg", image.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buffer.tobytes()


class BagWriter:
    """A ROS 2 bag written with mcap_ros2's writer and the message definitions of mvcap.formats.ros2."""

    def __init__(self, writer: Ros2Writer) -> None:
        self.writer = writer
        self.schemas = {name: writer.register_msgdef(name, text) for name, text in ROS2_MSGDEFS.items()}

    def compressed(self, topic: str, time_ns: int, data: bytes, log_time_ns: int | None = None, fmt: str = "jpeg"):
        message = {"header": header(time_ns, topic), "format": fmt, "data": data}
        self._write(topic, COMPRESSED_IMAGE_SCHEMA, message, time_ns, log_time_ns)

    def raw(
        self, topic: str, time_ns: int, data: bytes, width: int, height: int, encoding: str, step: int,
        bigendian: bool = False,
    ) -> None:  # fmt: skip
        message = {
            "header": header(time_ns, topic),
            "height": height,
            "width": width,
            "encoding": encoding,
            "is_bigendian": int(bigendian),
            "step": step,
            "data": data,
        }
        self._write(topic, IMAGE_SCHEMA, message, time_ns, None)

    def info(self, topic: str, message: dict, time_ns: int) -> None:
        self._write(topic, CAMERA_INFO_SCHEMA, message, time_ns, None)

    def _write(self, topic: str, schema: str, message: dict, time_ns: int, log_time_ns: int | None) -> None:
        log_time = time_ns + TRANSPORT_DELAY_NS if log_time_ns is None else log_time_ns
        self.writer.write_message(topic, self.schemas[schema], message, log_time=log_time)


@contextlib.contextmanager
def ros2_bag(path: Path) -> Iterator[BagWriter]:
    with open(path, "wb") as handle:
        writer = Ros2Writer(handle)
        yield BagWriter(writer)
        writer.finish()


def camera_time(frame: int, camera: int) -> int:
    return START_NS + frame * PERIOD_NS + camera * 1_000_000  # cameras 1 ms apart


def write_two_camera_bag(path: Path, rig: Rig, with_info: bool = True) -> dict[str, list[tuple[int, bytes]]]:
    """cam0 and cam1 of ``rig`` as image_transport would record them; returns (stamp, jpeg) per camera."""
    topics = {"cam0": "/rig/cam0/image_raw/compressed", "cam1": "/cam1/image/compressed"}
    infos = {"cam0": "/rig/cam0/camera_info", "cam1": "/cam1/camera_info"}
    written: dict[str, list[tuple[int, bytes]]] = {"cam0": [], "cam1": []}
    with ros2_bag(path) as bag:
        for frame in range(FRAMES):
            for index, name in enumerate(("cam0", "cam1")):
                time = camera_time(frame, index)
                if frame == 0 and with_info:
                    bag.info(infos[name], camera_info(rig[name], time), time)
                data = jpeg(frame, index)
                bag.compressed(topics[name], time, data)
                written[name].append((time, data))
    return written


def one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message
    return message


# --------------------------------------------------------------------------------------------------
# Names


@pytest.mark.parametrize(
    ("topic", "camera"),
    [
        ("/rig/cam0/image_raw/compressed", "cam0"),
        ("/cam0/image_raw", "cam0"),
        ("/cam1/image/compressed", "cam1"),
        ("/cam1/color/image_raw", "cam1"),
        ("/stereo/left/image_rect_color", "left"),
        ("/usb_cam/image_raw/compressed", "usb_cam"),
        ("/image_raw", "camera"),
        ("/oak/rgb/image_raw", "oak"),
    ],
)
def test_camera_name_for_topic(topic: str, camera: str) -> None:
    assert camera_name_for_topic(topic) == camera


def test_camera_info_candidates() -> None:
    assert camera_info_candidates("/rig/cam0/image_raw/compressed") == [
        "/rig/cam0/image_raw/camera_info",
        "/rig/cam0/camera_info",
    ]
    assert camera_info_candidates("/cam1/color/image_raw") == ["/cam1/color/camera_info", "/cam1/camera_info"]
    assert camera_info_candidates("/left/image_raw") == ["/left/camera_info"]
    assert camera_info_candidates("/image_raw") == ["/camera_info"]


def test_parse_camera_topics() -> None:
    parsed = parse_camera_topics(["cam1=/right/image_raw/compressed", " cam0 = /left/image_raw "])
    assert parsed == {"cam1": "/right/image_raw/compressed", "cam0": "/left/image_raw"}
    assert list(parsed) == ["cam1", "cam0"]  # the given order
    assert parse_camera_topics({"a": "/x/image"}) == {"a": "/x/image"}  # a YAML mapping


@pytest.mark.parametrize(
    ("items", "expected"),
    [
        (["cam0:/left/image_raw"], "CAMERA=TOPIC"),
        (["cam0=left/image_raw"], "not a ROS topic name"),
        (["_cam=/left/image_raw"], "cannot be an mvcap camera"),
        (["tf=/left/image_raw"], "cannot be an mvcap camera"),
        (["cam0=/a/image", "cam0=/b/image"], "given twice"),
        (["cam0=/a/image", "cam1=/a/image"], "two cameras"),
        ("cam0=/a/image", "list of CAMERA=TOPIC"),
    ],
)
def test_parse_camera_topics_errors(items: object, expected: str) -> None:
    with pytest.raises(Ros2BagError) as exc:
        parse_camera_topics(items)  # type: ignore[arg-type]
    message = one_line(exc)
    assert expected in message and message.startswith("--camera-topic")


# --------------------------------------------------------------------------------------------------
# Raw images


def test_raw_image_conversions() -> None:
    rng = np.random.default_rng(5)
    bgr = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    padded = np.zeros((6, 8 * 3 + 7), np.uint8)  # rows padded to a step of 31 bytes
    padded[:, :24] = bgr.reshape(6, 24)
    np.testing.assert_array_equal(raw_image_to_array("bgr8", 8, 6, 31, padded.tobytes()), bgr)
    np.testing.assert_array_equal(raw_image_to_array("rgb8", 8, 6, 24, bgr[..., ::-1].tobytes()), bgr)
    bgra = np.concatenate([bgr, np.full((6, 8, 1), 255, np.uint8)], axis=-1)
    np.testing.assert_array_equal(raw_image_to_array("bgra8", 8, 6, 32, bgra.tobytes()), bgr)
    rgba = np.concatenate([bgr[..., ::-1], np.zeros((6, 8, 1), np.uint8)], axis=-1)
    np.testing.assert_array_equal(raw_image_to_array("rgba8", 8, 6, 32, rgba.tobytes()), bgr)
    grey = bgr[..., 0]
    for encoding in ("mono8", "8UC1"):
        np.testing.assert_array_equal(raw_image_to_array(encoding, 8, 6, 8, grey.tobytes()), grey)
    deep = rng.integers(0, 65536, (6, 8), dtype=np.uint16)
    for bigendian, dtype in ((False, "<u2"), (True, ">u2")):
        data = deep.astype(dtype).tobytes()
        converted = raw_image_to_array("mono16", 8, 6, 16, data, is_bigendian=bigendian)
        assert converted.dtype == np.uint16
        np.testing.assert_array_equal(converted, deep)


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns(pattern: str) -> None:
    """A mosaic of a uniform colour, sampled in the ROS pattern, demosaics back to that colour."""
    colour = {"r": 200, "g": 110, "b": 30}
    mosaic = np.zeros((8, 10), np.uint8)
    for index, channel in enumerate(pattern):
        mosaic[index // 2 :: 2, index % 2 :: 2] = colour[channel]
    image = raw_image_to_array(f"bayer_{pattern}8", 10, 8, 10, mosaic.tobytes())
    interior = image[2:-2, 2:-2].reshape(-1, 3).astype(int)
    assert np.abs(interior - [colour["b"], colour["g"], colour["r"]]).max() <= 1


def test_yuv422() -> None:
    """Both 4:2:2 byte orders decode one colour to the BGR of ITU-R BT.601 (video range, as OpenCV)."""
    y, u, v = 100, 90, 180
    chroma = np.array([2.018 * (u - 128), -0.391 * (u - 128) - 0.813 * (v - 128), 1.596 * (v - 128)])  # B, G, R
    expected = 1.164 * (y - 16) + chroma
    orders = {"yuv422": [u, y, v, y], "uyvy": [u, y, v, y], "yuv422_yuy2": [y, u, y, v], "yuyv": [y, u, y, v]}
    for encoding, pair in orders.items():
        data = np.tile(np.array(pair, np.uint8), (4, 4))  # 4 rows of 8 pixels
        image = raw_image_to_array(encoding, 8, 4, 16, data.tobytes())
        assert image.shape == (4, 8, 3)
        assert np.abs(image.reshape(-1, 3) - expected).max() <= 2.0  # fixed-point rounding of the coefficients


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("32FC1", 4, 4, 16, bytes(64)), "unsupported Image encoding '32FC1'"),
        (("bgr8", 4, 4, 11, bytes(64)), "step 11 is shorter"),
        (("bgr8", 4, 4, 12, bytes(47)), "47 bytes of data"),
        (("bgr8", 0, 4, 12, bytes(47)), "empty"),
        (("yuv422", 3, 2, 6, bytes(12)), "even width"),
    ],
)
def test_raw_image_errors(args: tuple, expected: str) -> None:
    with pytest.raises(Ros2BagError) as exc:
        raw_image_to_array(*args, where="/cam/image_raw")
    assert expected in one_line(exc)


def test_png_is_lossless_and_deterministic() -> None:
    image = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    data = encode_png(image)
    assert image_format(data) == "png" and encode_png(image) == data
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), image)
    assert image_format(jpeg(0, 0)) == "jpeg"
    assert image_format(b"GIF89a") is None


# --------------------------------------------------------------------------------------------------
# Opening bags


def test_two_cameras_with_rig(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    written = write_two_camera_bag(path, rig)
    bag = open_ros2_bag(path, rig=rig)
    assert bag.cameras == ["cam1", "cam0"]  # the rig's order
    assert bag.rig == rig.subset(["cam1", "cam0"])
    assert bag.calibration_source == "override"
    assert bag.image_topics == {"cam0": "/rig/cam0/image_raw/compressed", "cam1": "/cam1/image/compressed"}
    assert bag.camera_info_topics == {"cam0": "/rig/cam0/camera_info", "cam1": "/cam1/camera_info"}
    assert bag.image_size("cam0") == SIZE
    assert bag.message_count("/cam1/image/compressed") == FRAMES
    assert bag.message_count("/cam1/image") == FRAMES  # the mvcap name of the camera's image topic
    assert {info.topic for info in bag.channels()} >= {"/cam1/camera_info", "/rig/cam0/image_raw/compressed"}
    for name in ("cam0", "cam1"):
        images = list(bag.iter_images(name))
        assert [(time, data) for time, data, _ in images] == written[name]  # header stamps, bytes untouched
        assert {fmt for _, _, fmt in images} == {"jpeg"}
    assert bag.first_time_ns == START_NS
    assert bag.frame_period_ns() == PERIOD_NS  # exactly periodic stamps
    assert bag.default_tolerance_ns() == PERIOD_NS // 2
    everything = list(bag.iter_all_images())
    assert [camera for camera, *_ in everything] == ["cam0", "cam1"] * FRAMES


def test_log_time_source(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    written = write_two_camera_bag(path, rig)
    bag = open_ros2_bag(path, rig=rig, time_source="log")
    times = [time for time, _, _ in bag.iter_images("cam1")]
    assert times == [time + TRANSPORT_DELAY_NS for time, _ in written["cam1"]]
    np.testing.assert_array_equal(bag.image_times_ns()["cam1"], times)
    assert bag.frame_period_ns() == PERIOD_NS
    with pytest.raises(Ros2BagError, match="--ros-time"):
        open_ros2_bag(path, rig=rig, time_source="receive")


def test_one_camera_intrinsics_from_camera_info(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    write_two_camera_bag(path, rig)
    for name, topic in (("cam0", "/rig/cam0/image_raw/compressed"), ("cam1", "/cam1/image/compressed")):
        bag = open_ros2_bag(path, {name: topic})
        camera = bag.rig[name]
        assert bag.cameras == [name] and bag.calibration_source == "camera_info"
        np.testing.assert_array_equal(camera.K, rig[name].K)
        np.testing.assert_array_equal(camera.dist, rig[name].dist)  # 8 rational / 5 plumb_bob coefficients
        np.testing.assert_array_equal(camera.R, np.eye(3))  # the camera defines the world frame
        np.testing.assert_array_equal(camera.t, np.zeros(3))
    renamed = open_ros2_bag(path, {"left": "/cam1/image/compressed"})  # the mapping names the camera
    assert renamed.cameras == ["left"] and renamed.rig["left"].name == "left"


def test_rig_intrinsics_win_and_sizes_must_agree(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    write_two_camera_bag(path, rig)
    other = Rig([camera.replace(K=camera.K * [[1.5], [1.5], [1]]) for camera in rig.cameras])
    bag = open_ros2_bag(path, rig=other)
    np.testing.assert_array_equal(bag.rig["cam0"].K, other["cam0"].K)
    bigger = Rig([camera.replace(image_size=(128, 96)) for camera in rig.cameras])
    with pytest.raises(Ros2BagError) as exc:
        open_ros2_bag(path, rig=bigger)
    message = one_line(exc)
    assert message.startswith("--calib: camera") and "128x96" in message and "64x48" in message
    with pytest.raises(Ros2BagError) as exc:
        open_ros2_bag(path, rig=rig.subset(["cam0"]))
    assert "--calib: no camera cam1" in one_line(exc)


def test_several_cameras_need_a_rig(tmp_path: Path) -> None:
    path = tmp_path / "bag.mcap"
    write_two_camera_bag(path, make_rig())
    with pytest.raises(Ros2BagError) as exc:
        open_ros2_bag(path)
    message = one_line(exc)
    assert "extrinsics" in message and "--calib rig.yaml" in message


def test_one_camera_without_camera_info_needs_a_rig(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    write_two_camera_bag(path, rig, with_info=False)
    with pytest.raises(Ros2BagError, match="has no CameraInfo: give its intrinsics with --calib"):
        open_ros2_bag(path, {"cam0": "/rig/cam0/image_raw/compressed"})
    bag = open_ros2_bag(path, rig=rig)  # the rig alone is enough
    assert bag.camera_info_topics == {"cam0": None, "cam1": None}


def test_camera_info_variants(tmp_path: Path) -> None:
    camera = make_rig()["cam1"]
    path = tmp_path / "bag.mcap"

    def open_with(**changes: object) -> Camera:
        with ros2_bag(path) as bag:
            bag.info("/c/camera_info", camera_info(camera, START_NS, **changes), START_NS)
            bag.compressed("/c/image_raw/compressed", START_NS, jpeg(0, 0))
        return open_ros2_bag(path).rig["c"]

    np.testing.assert_array_equal(open_with(d=[]).dist, np.zeros(5))  # no distortion given
    np.testing.assert_array_equal(open_with(distortion_model="equidistant", d=[0.0] * 4).dist, np.zeros(5))
    for changes, expected in (
        ({"k": [0.0] * 9}, "uncalibrated CameraInfo"),
        ({"distortion_model": "equidistant", "d": [0.1, 0, 0, 0]}, "distortion model 'equidistant'"),
        ({"binning_x": 2}, "binning"),
        ({"width": 640, "height": 480}, "says 640x480 but the images on /c/image_raw/compressed are 64x48"),
    ):
        with pytest.raises(Ros2BagError) as exc:
            open_with(**changes)
        assert expected in one_line(exc)


def test_default_mapping_prefers_compressed_and_skips_depth_and_rectified(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    image = np.random.default_rng(2).integers(0, 256, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
    with ros2_bag(path) as bag:
        for frame in range(3):
            time = camera_time(frame, 0)
            bag.compressed("/cam0/image_raw/compressed", time, jpeg(frame, 0))
            bag.raw("/cam0/image_raw", time, image.tobytes(), *SIZE, "bgr8", SIZE[0] * 3)
            bag.raw("/cam0/image_rect", time, image.tobytes(), *SIZE, "bgr8", SIZE[0] * 3)
            bag.raw("/cam0/depth/image_raw", time, bytes(SIZE[0] * SIZE[1] * 2), *SIZE, "16UC1", SIZE[0] * 2)
            bag.raw("/thermal/image_raw", time, bytes(SIZE[0] * SIZE[1] * 4), *SIZE, "32FC1", SIZE[0] * 4)
            bag.compressed("/cam1/image_raw/compressed", time, b"\x28\xb5\x2f\xfd zstd", fmt="zstd")
            bag.raw("/cam1/image_raw", time, image.tobytes(), *SIZE, "bgr8", SIZE[0] * 3)
    bag = open_ros2_bag(path, rig=rig)
    # thermal: unsupported encoding, skipped; cam1: its compressed stream is zstd, so the raw one is used
    assert bag.image_topics == {"cam0": "/cam0/image_raw/compressed", "cam1": "/cam1/image_raw"}
    raw = open_ros2_bag(path, {"cam0": "/cam0/image_raw"}, rig=rig)
    assert raw.image_schema("cam0") == IMAGE_SCHEMA
    frames = list(raw.iter_images("cam0"))
    assert [fmt for _, _, fmt in frames] == ["png"] * 3
    decoded = cv2.imdecode(np.frombuffer(frames[0][1], np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(decoded, image)  # lossless
    with pytest.raises(UnsupportedImageError) as exc:
        open_ros2_bag(path, {"cam2": "/thermal/image_raw"}, rig=rig)
    assert "/thermal/image_raw" in one_line(exc) and "32FC1" in str(exc.value)


def test_ambiguous_default_mapping(tmp_path: Path) -> None:
    path = tmp_path / "bag.mcap"
    with ros2_bag(path) as bag:
        bag.compressed("/cam0/image_raw/compressed", START_NS, jpeg(0, 0))
        bag.compressed("/cam0/image/compressed", START_NS, jpeg(0, 1))
    with pytest.raises(Ros2BagError) as exc:
        open_ros2_bag(path, rig=make_rig())
    assert "all map to camera 'cam0'" in one_line(exc) and "--camera-topic cam0=TOPIC" in str(exc.value)


def test_rosbag_directory(tmp_path: Path) -> None:
    directory = tmp_path / "rosbag2_2024_01_01"
    directory.mkdir()
    write_two_camera_bag(directory / "rosbag2_2024_01_01_0.mcap", make_rig())
    (directory / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    assert is_ros2_bag(directory)
    assert open_ros2_bag(directory, rig=make_rig()).path.name == "rosbag2_2024_01_01_0.mcap"
    write_two_camera_bag(directory / "rosbag2_2024_01_01_1.mcap", make_rig())
    with pytest.raises(Ros2BagError, match="split bag of 2"):
        open_ros2_bag(directory, rig=make_rig())


# --------------------------------------------------------------------------------------------------
# Conversion


def test_convert_round_trip(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    written = write_two_camera_bag(path, rig)
    out = tmp_path / "session.mcap"
    summary = convert_ros2_bag(path, out, rig=rig, metadata={"command": "mvcap import ros2"})
    assert summary.images == {"cam1": FRAMES, "cam0": FRAMES} and summary.reencoded == 0
    assert summary.first_ns == START_NS and summary.last_ns == camera_time(FRAMES - 1, 1)
    assert "2 cameras" in str(summary) and "\n" not in str(summary)
    session = Session.open(out)
    assert session.cameras == ["cam1", "cam0"]
    assert session.rig is not None
    for name in session.cameras:
        recorded, original = session.rig[name], rig[name]
        np.testing.assert_array_equal(recorded.K, original.K)
        np.testing.assert_array_equal(recorded.dist, original.dist)
        np.testing.assert_allclose(recorded.R, original.R, atol=1e-12)  # /tf round trip precision
        np.testing.assert_allclose(recorded.t, original.t, atol=1e-12)
        assert [(time, data) for time, data, _ in session.iter_images(name)] == written[name]
    metadata = session.metadata["mvcap.session"]
    assert metadata["generator"] == "mvcap.ros2" and metadata["command"] == "mvcap import ros2"
    assert json.loads(metadata["camera_topics"])["cam0"] == "/rig/cam0/image_raw/compressed"
    again = tmp_path / "again.mcap"
    convert_ros2_bag(path, again, rig=rig, metadata={"command": "mvcap import ros2"})
    assert again.read_bytes() == out.read_bytes()  # deterministic


def test_convert_raw_topic(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    rng = np.random.default_rng(4)
    images = [rng.integers(0, 256, (SIZE[1], SIZE[0], 3), dtype=np.uint8) for _ in range(FRAMES)]
    with ros2_bag(path) as bag:
        bag.info("/cam2/camera_info", camera_info(rig["cam2"], START_NS), START_NS)
        for frame, image in enumerate(images):
            bag.raw("/cam2/image_raw", camera_time(frame, 2), image.tobytes(), *SIZE, "bgr8", SIZE[0] * 3)
    out = tmp_path / "session.mcap"
    summary = convert_ros2_bag(path, out)  # one camera: CameraInfo intrinsics suffice
    assert summary.reencoded == FRAMES
    session = Session.open(out)
    stored = list(session.iter_images("cam2"))
    assert [time for time, _, _ in stored] == [camera_time(frame, 2) for frame in range(FRAMES)]
    for (_, data, fmt), image in zip(stored, images, strict=True):
        assert fmt == "png"
        np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), image)


def test_convert_is_atomic(tmp_path: Path) -> None:
    """A bad message late in the bag fails the conversion and leaves no output."""
    rig = make_rig()
    path = tmp_path / "bag.mcap"
    with ros2_bag(path) as bag:
        for frame in range(FRAMES):
            bag.compressed("/cam0/image_raw/compressed", camera_time(frame, 0), jpeg(frame, 0))
        bag.compressed("/cam0/image_raw/compressed", camera_time(FRAMES, 0), b"not an image")
    out = tmp_path / "session.mcap"
    with pytest.raises(UnsupportedImageError) as exc:
        convert_ros2_bag(path, out, rig=rig)
    assert "neither JPEG nor PNG" in one_line(exc) and "/cam0/image_raw/compressed" in str(exc.value)
    assert not out.exists() and list(tmp_path.iterdir()) == [path]


# --------------------------------------------------------------------------------------------------
# Bad input


def write_plain_bag(path: Path, topic: str, schema: str, message_encoding: str, data: bytes) -> None:
    """A bag with one hand-made message (to put malformed CDR or a wrong encoding in it)."""
    with open(path, "wb") as handle:
        writer = PlainMcapWriter(handle)
        writer.start(profile="ros2", library="test")
        schema_id = writer.register_schema(schema, "ros2msg", ROS2_MSGDEFS[schema].encode())
        channel_id = writer.register_channel(topic, message_encoding, schema_id)
        writer.add_message(channel_id, log_time=START_NS, publish_time=START_NS, data=data)
        writer.finish()


def test_bad_inputs(tmp_path: Path) -> None:
    rig = make_rig()
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    sqlite = tmp_path / "bag_0.db3"
    sqlite.write_bytes(b"SQLite format 3\x00" + bytes(100))
    info_only = tmp_path / "info.mcap"
    with ros2_bag(info_only) as bag:
        bag.info("/cam0/camera_info", camera_info(rig["cam0"], START_NS), START_NS)
    good = tmp_path / "good.mcap"
    write_two_camera_bag(good, rig)
    truncated_cdr = tmp_path / "truncated.mcap"
    five_bytes = b"\x00\x01\x00\x00\x05"  # the CDR encapsulation and 1 of header.stamp's 8 bytes
    write_plain_bag(truncated_cdr, "/cam0/image_raw/compressed", COMPRESSED_IMAGE_SCHEMA, "cdr", five_bytes)
    json_encoded = tmp_path / "json.mcap"
    write_plain_bag(json_encoded, "/cam0/image_raw/compressed", COMPRESSED_IMAGE_SCHEMA, "json", b"{}")
    backwards = tmp_path / "backwards.mcap"
    with ros2_bag(backwards) as bag:
        bag.compressed("/cam0/image_raw/compressed", START_NS + PERIOD_NS, jpeg(0, 0), log_time_ns=START_NS)
        bag.compressed("/cam0/image_raw/compressed", START_NS, jpeg(1, 0), log_time_ns=START_NS + PERIOD_NS)
    cases = [
        (text, {}, "not an MCAP file"),
        (sqlite, {}, "SQLite (.db3) bag"),
        (tmp_path / "missing.mcap", {}, "no such file"),
        (info_only, {}, "no usable image topics"),
        (good, {"camera_topics": {"cam0": "/cam0/image_raw"}}, "no such topic in good.mcap (image topics: /cam1/"),
        (good, {"camera_topics": {"cam0": "/cam1/camera_info"}}, "has schema 'sensor_msgs/msg/CameraInfo'"),
        (good, {"camera_info_topics": {"cam0": "/cam1/info"}}, "--camera-info-topic cam0=/cam1/info"),
        (truncated_cdr, {}, "topic /cam0/image_raw/compressed: CDR decode error"),
        (json_encoded, {}, "message encoding 'json', expected 'cdr'"),
    ]
    for path, options, expected in cases:
        with pytest.raises(Ros2BagError) as exc:
            open_ros2_bag(path, rig=rig, **options)  # type: ignore[arg-type]
        message = one_line(exc)
        assert expected in message, (path.name, message)
    bag = open_ros2_bag(backwards, rig=rig)  # the first image is fine; the second goes back in time
    with pytest.raises(Ros2BagError) as exc:
        list(bag.iter_images("cam0"))
    assert "not after the previous image's" in one_line(exc) and "--ros-time log" in str(exc.value)
    assert [time for time, _, _ in open_ros2_bag(backwards, rig=rig, time_source="log").iter_images("cam0")] == [
        START_NS,
        START_NS + PERIOD_NS,
    ]
    with pytest.raises(Ros2BagError, match="the output would overwrite the bag"):
        convert_ros2_bag(good, good, rig=rig)


def test_is_ros2_bag(tmp_path: Path) -> None:
    bag = tmp_path / "bag.mcap"
    write_two_camera_bag(bag, make_rig())
    session = tmp_path / "session.mcap"
    with SessionWriter(session) as writer:
        writer.write_rig(make_rig())
    text = tmp_path / "text.mcap"
    text.write_text("not mcap")
    assert is_ros2_bag(bag)
    assert not is_ros2_bag(session) and not is_ros2_bag(text) and not is_ros2_bag(tmp_path / "absent.mcap")


# --------------------------------------------------------------------------------------------------
# End to end: a simulated session's images, recorded as a ROS 2 bag, converted back


def test_simulated_session_through_a_bag(tmp_path: Path) -> None:
    from mvcap.sim.config import SimulationConfig
    from mvcap.sim.rig import make_rig as make_simulated_rig
    from mvcap.sim.simulate import simulate_session

    rig = make_simulated_rig(2, image_size=(160, 120), seed=3)
    config = SimulationConfig(n_cameras=2, n_frames=6, seed=3, images=True)
    source = tmp_path / "simulated.mcap"
    simulate_session(source, config, rig=rig)
    simulated = Session.open(source)
    path = tmp_path / "bag.mcap"
    with ros2_bag(path) as bag:
        for name in simulated.cameras:
            bag.info(f"/{name}/camera_info", camera_info(rig[name], 0), 0)
        # interleave the cameras in capture-time order, as a recorder would
        images = sorted(
            (time, name, data) for name in simulated.cameras for time, data, _ in simulated.iter_images(name)
        )
        for time, name, data in images:
            bag.compressed(f"/{name}/image_raw/compressed", time, data)
    out = tmp_path / "session.mcap"
    convert_ros2_bag(path, out, rig=simulated.rig)
    converted = Session.open(out)
    assert converted.cameras == simulated.cameras
    for name in simulated.cameras:
        original = list(simulated.iter_images(name))
        assert len(original) == config.n_frames
        assert list(converted.iter_images(name)) == original  # times, bytes and formats
        assert converted.message_count(f"/{name}/image") == simulated.message_count(f"/{name}/image")
    period = open_ros2_bag(path, rig=simulated.rig).frame_period_ns()
    # Within a camera the mean interval is (last - first) / 5 intervals; capture jitter is clipped at
    # 3 sigma of jitter_ms, so the estimate is within 2 * 3 * jitter_ms / 5 of the nominal period.
    assert abs(period - 1e9 / config.fps) <= 2 * 3 * config.jitter_ms * 1e6 / (config.n_frames - 1)
