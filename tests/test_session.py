"""Tests of mvcap.formats.session: the session format round trip, frame grouping, --calib, errors, info."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.formats.mcap_io import McapReader, McapWriter, decode_all
from mvcap.formats.session import (
    JSON_SCHEMAS,
    KEYPOINTS2D_SCHEMA,
    METADATA_NAME,
    Session,
    SessionError,
    SessionWriter,
    group_frames,
    iter_groups,
    matrix_from_quaternion_xyzw,
)
from mvcap.formats.session_summary import format_info, session_info
from mvcap.geometry.camera import Camera, Rig
from mvcap.hand.model import JOINT_LIMITS, KEYPOINT_NAMES

PERIOD_NS = 33_333_333  # 30 fps
START_NS = 1_700_000_000 * 10**9  # a Unix-epoch-like start, so float64 seconds would lose precision


def rotation(rvec: list[float]) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def make_rig() -> Rig:
    """Three cameras, deliberately not in name order, with 5-, 8- and 4-coefficient distortion."""
    K = np.array([[910.5, 0.25, 641.2], [0.0, 905.25, 359.8], [0.0, 0.0, 1.0]])
    return Rig(
        [
            Camera("side", (1280, 720), K, [-0.21, 0.05, 1e-3, -2e-3, -0.01], rotation([0.1, -1.4, 0.2]),
                   [0.31, -0.12, 1.42], rms_px=0.27),
            Camera("front", (1920, 1080), K * [[1.5], [1.5], [1]],
                   [0.5, -0.1, 2e-4, 1e-4, 0.03, 0.45, -0.08, 0.02], rotation([0.05, 0.02, 3.1]),
                   [-0.05, 0.21, 1.13]),
            Camera("top", (640, 480), K * [[0.5], [0.5], [1]], [-0.3, 0.09, 0.0, 1e-3],
                   rotation([2.9, 0.3, -0.4]), [0.01, 0.02, 0.97], rms_px=0.41),
        ]
    )  # fmt: skip


def detections(rng: np.random.Generator, frame: int, camera: int) -> tuple[np.ndarray, np.ndarray]:
    points = rng.uniform(0, 600, (21, 2))
    scores = rng.uniform(0.2, 1.0, 21)
    missing = (np.arange(21) + frame + camera) % 5 == 0  # 20 % of the keypoints, varying
    points[missing] = np.nan
    scores[missing] = np.nan
    return points, scores


def write_session(
    path: Path,
    rig: Rig | None,
    frames: int = 30,
    jitter_ns: int = 0,
    offsets_ns: tuple[int, ...] = (0, 0, 0),
    dropped: dict[int, set[int]] | None = None,
    first_frame: dict[int, int] | None = None,
    seed: int = 3,
    names: tuple[str, ...] = ("side", "front", "top"),
    images: bool = False,
    truth: bool = False,
) -> dict[tuple[int, int], tuple[int, np.ndarray, np.ndarray]]:
    """Write a session; return what was written per (frame, camera): (time, points, scores)."""
    rng = np.random.default_rng(seed)
    written = {}
    with SessionWriter(
        path, metadata={"generator": "test_session", "seed": str(seed), "fps": "30"}
    ) as writer:
        if rig is not None:
            writer.write_rig(rig, log_time_ns=START_NS)
        for frame in range(frames):
            frame_time = START_NS + frame * PERIOD_NS
            for camera, name in enumerate(names):
                if frame in (dropped or {}).get(camera, set()) or frame < (first_frame or {}).get(camera, 0):
                    continue
                time = frame_time + offsets_ns[camera] + int(rng.integers(-jitter_ns, jitter_ns + 1))
                points, scores = detections(rng, frame, camera)
                writer.write_keypoints2d(name, frame, time, points, scores)
                written[frame, camera] = (time, points, scores)
                if images:
                    writer.write_image(name, time, bytes([frame, camera]) * 10, "png" if camera else "jpeg")
            if truth:
                write_truth_frame(writer, rng, frame, frame_time)
    return written


def write_truth_frame(writer: SessionWriter, rng: np.random.Generator, frame: int, time: int) -> None:
    writer.write_truth(
        frame,
        time,
        keypoints3d=rng.normal(0, 0.1, (21, 3)),
        palm_rotation=rotation(list(rng.normal(0, 1, 3))),
        palm_translation=rng.normal(0, 0.2, 3),
        joints=rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]),
    )


# --------------------------------------------------------------------------------------------------
# Round trip


def test_rig_round_trip(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "s.mcap"
    write_session(path, rig, frames=2)
    session = Session.open(path)
    assert session.cameras == ["side", "front", "top"]  # /tf order, not name order
    assert session.calibration_source == "session"
    assert session.rig is not None and session.rig.names == rig.names
    for name in rig.names:
        expected, got = rig[name], session.rig[name]
        assert got.image_size == expected.image_size
        np.testing.assert_array_equal(got.K, expected.K)
        np.testing.assert_array_equal(got.dist8, expected.dist8)
        np.testing.assert_allclose(got.R, expected.R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.t, expected.t, rtol=0, atol=1e-12)
        assert got.rms_px == expected.rms_px
    assert session.rig["front"].dist.size == 8
    assert session.rig["top"].dist.size == 5  # plumb_bob always carries 5 coefficients
    assert session.rig["top"].dist[4] == 0.0


def test_calibration_messages_follow_foxglove_conventions(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "s.mcap"
    write_session(path, rig, frames=1)
    messages = {m.topic: m.message for m in McapReader(path).iter_messages(["/front/calibration", "/tf"])}
    calibration = messages["/front/calibration"]
    assert calibration.frame_id == "front" and (calibration.width, calibration.height) == (1920, 1080)
    assert calibration.distortion_model == "rational_polynomial" and len(calibration.D) == 8
    assert list(calibration.R) == np.eye(3).ravel().tolist()
    np.testing.assert_array_equal(
        np.reshape(calibration.P, (3, 4)), np.hstack([rig["front"].K, np.zeros((3, 1))])
    )
    assert calibration.timestamp.seconds == START_NS // 10**9
    transforms = {t.child_frame_id: t for t in messages["/tf"].transforms}
    assert list(transforms) == ["side", "front", "top"]
    transform = transforms["side"]
    assert transform.parent_frame_id == "world"
    # p_world = R_wc p_cam + centre: the camera's optical axis (0, 0, 1) in world coordinates is R^T e_z.
    q = [transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w]
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(q) @ [0, 0, 1], rig["side"].R.T @ [0, 0, 1], atol=1e-12)
    centre = [transform.translation.x, transform.translation.y, transform.translation.z]
    np.testing.assert_allclose(centre, rig["side"].center, atol=1e-12)


def test_keypoints_round_trip_with_missing_points(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    written = write_session(path, make_rig(), frames=12)
    session = Session.open(path)
    frames = list(session.iter_frames())
    assert len(frames) == 12
    for frame in frames:
        assert frame.cameras == ("side", "front", "top") and frame.complete
        for camera in range(3):
            time, points, scores = written[frame.index, camera]
            np.testing.assert_array_equal(frame.points[camera], points)  # NaN where missing, exact elsewhere
            np.testing.assert_array_equal(frame.scores[camera], scores)
            assert frame.camera_times_ns[camera] == time
            assert frame.source_frames[camera] == frame.index
        assert frame.timestamp_ns == START_NS + frame.index * PERIOD_NS
    assert np.isnan(frames[0].points[0, 0]).all()  # keypoint 0 of camera 0 is missing in frame 0


def test_images_truth_detection_truth_and_metadata(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    rng = np.random.default_rng(11)
    keypoints = rng.normal(0, 0.1, (3, 21, 3))
    rotations = np.stack([rotation(list(rng.normal(0, 1, 3))) for _ in range(3)])
    translations = rng.normal(0, 0.2, (3, 3))
    joints = rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1], (3, 20))
    projections = rng.uniform(0, 500, (21, 2))
    projections[4] = np.nan
    outlier = np.arange(21) % 7 == 0
    occluded = np.arange(21) % 3 == 0
    with SessionWriter(path, metadata={"generator": "g", "command": "mvcap simulate --seed 1"}) as writer:
        writer.write_rig(make_rig())
        for frame in range(3):
            time = START_NS + frame * PERIOD_NS
            writer.write_image("front", time, b"\xff\xd8" + bytes([frame]) * 100, "jpeg")
            writer.write_image("top", time, b"\x89PNG" + bytes([frame]), "png")
            writer.write_truth(
                frame, time, keypoints[frame], rotations[frame], translations[frame], joints[frame]
            )
            writer.write_detection_truth("side", frame, time, projections, outlier, occluded)
    session = Session.open(path)
    assert session.has_truth
    assert session.metadata[METADATA_NAME] == {
        "format": "mvcap.session/1",
        "generator": "g",
        "command": "mvcap simulate --seed 1",
    }
    front = list(session.iter_images("front"))
    assert [(t, d, f) for t, d, f in front] == [
        (START_NS + i * PERIOD_NS, b"\xff\xd8" + bytes([i]) * 100, "jpeg") for i in range(3)
    ]
    assert [f for _, _, f in session.iter_images("top")] == ["png"] * 3
    assert list(session.iter_images("side")) == []
    with pytest.raises(SessionError, match="no camera 'back'"):
        list(session.iter_images("back"))
    truth = list(session.iter_truth())
    assert [t.frame for t in truth] == [0, 1, 2]
    for t in truth:
        assert t.timestamp_ns == START_NS + t.frame * PERIOD_NS
        np.testing.assert_array_equal(t.keypoints3d, keypoints[t.frame])
        np.testing.assert_allclose(t.palm_rotation, rotations[t.frame], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(t.palm_translation, translations[t.frame])
        np.testing.assert_array_equal(t.joints, joints[t.frame])
    detection_truth = list(session.iter_detection_truth())
    assert [(d.camera, d.frame) for d in detection_truth] == [("side", 0), ("side", 1), ("side", 2)]
    np.testing.assert_array_equal(detection_truth[1].points, projections)
    np.testing.assert_array_equal(detection_truth[1].outlier, outlier)
    np.testing.assert_array_equal(detection_truth[1].occluded, occluded)
    # No keypoint messages: no keypoint frames; the period comes from the images, which group into frames.
    assert list(session.iter_frames()) == []
    assert session.frame_period_ns() == PERIOD_NS
    image_frames = list(session.iter_frames(source="images"))
    assert len(image_frames) == 3 and image_frames[1].images[session.cameras.index("front")][1] == "jpeg"
    assert [f.timestamp_ns for f in image_frames] == [START_NS + i * PERIOD_NS for i in range(3)]
    assert np.all(np.isnan(image_frames[0].points)) and image_frames[2].source_frames.max() == 2
    info = session_info(session.path)
    assert info.frame_source == "images" and info.frame_count == 3
    assert "of images" in format_info(info)


def test_identical_writes_are_byte_identical(tmp_path: Path) -> None:
    for name in ("a.mcap", "b.mcap"):
        write_session(tmp_path / name, make_rig(), frames=20, jitter_ns=3_000_000, images=True, truth=True)
    digests = {hashlib.sha256((tmp_path / name).read_bytes()).hexdigest() for name in ("a.mcap", "b.mcap")}
    assert len(digests) == 1


def test_decode_all_on_a_session(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path, make_rig(), frames=10, images=True, truth=True)
    # 3 calibrations + 1 tf + per frame 3 keypoints + 3 images + 2 truth
    assert decode_all(path) == 4 + 10 * 8


def test_json_schemas_are_titled_and_required_keys_exist() -> None:
    for name, schema in JSON_SCHEMAS.items():
        assert schema["title"] == name
        assert set(schema["required"]) <= set(schema["properties"])
    points = JSON_SCHEMAS[KEYPOINTS2D_SCHEMA]["properties"]["points"]
    assert points["minItems"] == points["maxItems"] == len(KEYPOINT_NAMES)


def test_writer_validates_input(tmp_path: Path) -> None:
    with SessionWriter(tmp_path / "s.mcap") as writer:
        with pytest.raises(ValueError, match="shape"):
            writer.write_keypoints2d("cam0", 0, 0, np.zeros((20, 2)), np.zeros(21))
        with pytest.raises(ValueError, match="infinite"):
            writer.write_keypoints2d("cam0", 0, 0, np.full((21, 2), np.inf), np.zeros(21))
        with pytest.raises(ValueError, match="topic segment"):
            writer.write_keypoints2d("cam/0", 0, 0, np.zeros((21, 2)), np.zeros(21))
        with pytest.raises(ValueError, match="topic segment"):
            writer.write_keypoints2d("truth", 0, 0, np.zeros((21, 2)), np.zeros(21))
        with pytest.raises(ValueError, match="image format"):
            writer.write_image("cam0", 0, b"", "bmp")
        with pytest.raises(ValueError, match="frame must be a non-negative integer"):
            writer.write_keypoints2d("cam0", -1, 0, np.zeros((21, 2)), np.zeros(21))
    with SessionWriter(tmp_path / "t.mcap", metadata={"format": "mine", "fps": "30"}):
        pass
    assert McapReader(tmp_path / "t.mcap").metadata()[METADATA_NAME] == {
        "format": "mvcap.session/1",
        "fps": "30",
    }


def test_exception_inside_session_writer_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with pytest.raises(ZeroDivisionError), SessionWriter(path) as writer:
        writer.write_rig(make_rig())
        writer.write_keypoints2d("side", 0, 0, np.zeros((21, 2)), np.ones(21))
        _ = 1 / 0
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# Frame grouping


def camera_times(
    frames: int, jitter_ns: int, offsets_ns: list[int], rng: np.random.Generator
) -> list[np.ndarray]:
    base = np.arange(frames, dtype=np.int64) * PERIOD_NS
    return [base + offset + rng.integers(-jitter_ns, jitter_ns + 1, frames) for offset in offsets_ns]


def test_grouping_under_jitter_and_offset() -> None:
    """+-3 ms jitter and a camera 8 ms late stay inside half a frame period (16.7 ms) of the anchor."""
    rng = np.random.default_rng(0)
    times = camera_times(300, 3_000_000, [0, 0, 8_000_000, -2_000_000], rng)
    groups = group_frames(times, PERIOD_NS // 2)
    np.testing.assert_array_equal(groups, np.repeat(np.arange(300)[:, None], 4, axis=1))


def test_grouping_with_dropped_frames_and_a_late_camera() -> None:
    rng = np.random.default_rng(1)
    times = camera_times(200, 3_000_000, [0, 5_000_000, 0], rng)
    dropped = np.array([3, 4, 50, 51, 52, 199])
    times[1] = np.delete(times[1], dropped)
    times[2] = times[2][40:]  # starts 40 frames late
    groups = group_frames(times, PERIOD_NS // 2)
    assert groups.shape == (200, 3)
    np.testing.assert_array_equal(groups[:, 0], np.arange(200))
    expected_1 = np.full(200, -1)
    kept = np.setdiff1d(np.arange(200), dropped)
    expected_1[kept] = np.arange(kept.size)
    np.testing.assert_array_equal(groups[:, 1], expected_1)
    np.testing.assert_array_equal(groups[:, 2], np.r_[np.full(40, -1), np.arange(160)])


def test_grouping_rule_details() -> None:
    # Two messages of camera 0 inside one window: the second one starts the next group.
    assert group_frames([[0, 5], [3]], tolerance_ns=10).tolist() == [[0, 0], [1, -1]]
    # The window is measured from the group's first message, not chained.
    assert group_frames([[0], [10], [20]], tolerance_ns=10).tolist() == [[0, 0, -1], [-1, -1, 0]]
    # Input order does not matter; empty cameras are allowed.
    assert group_frames([[40, 0], [], [1, 41]], tolerance_ns=5).tolist() == [[1, -1, 0], [0, -1, 1]]
    assert group_frames([[], []], tolerance_ns=5).shape == (0, 2)
    with pytest.raises(ValueError, match="time order"):
        list(iter_groups(iter([(5, 0, None), (4, 1, None)]), 2, 10))
    with pytest.raises(ValueError, match="camera index"):
        list(iter_groups(iter([(5, 2, None)]), 2, 10))


def test_grouping_streams() -> None:
    """The grouper consumes only one window ahead of what it has yielded."""
    consumed = []

    def events():
        for i in range(10**9):
            consumed.append(i)
            yield i * PERIOD_NS, i % 2, i

    groups = iter_groups(events(), 2, PERIOD_NS // 2)
    first = [next(groups) for _ in range(5)]
    assert [g[0] and g[0][1] for g in first] == [0, None, 2, None, 4]
    assert len(consumed) <= 7


def test_iter_frames_on_an_unsynchronised_session(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    dropped = {1: {5, 6, 20}}
    written = write_session(
        path,
        make_rig(),
        frames=40,
        jitter_ns=3_000_000,
        offsets_ns=(0, 6_000_000, -4_000_000),
        dropped=dropped,
        first_frame={2: 10},
    )
    session = Session.open(path)
    # Within each run of consecutive frames the jitter telescopes: the error is at most
    # 2 * jitter * runs / intervals = 2 * 3 ms * 5 / 102 (runs: 1 + 3 + 1; intervals: 39 + 34 + 29).
    assert abs(session.frame_period_ns() - PERIOD_NS) < 2 * 3_000_000 * 5 / 102
    frames = list(session.iter_frames())
    assert len(frames) == 40
    for frame in frames:
        expected_present = [(frame.index, c) in written for c in range(3)]
        assert frame.present.tolist() == expected_present
        times = sorted(written[frame.index, c][0] for c in range(3) if expected_present[c])
        middle = len(times) // 2
        median = times[middle] if len(times) % 2 else (times[middle - 1] + times[middle]) // 2
        assert frame.timestamp_ns == median  # exact: float64 would round epoch nanoseconds
        for c in range(3):
            if expected_present[c]:
                assert frame.source_frames[c] == frame.index
                np.testing.assert_array_equal(frame.points[c], written[frame.index, c][1])
            else:
                assert frame.source_frames[c] == -1 and frame.camera_times_ns[c] == -1
                assert np.isnan(frame.points[c]).all() and np.isnan(frame.scores[c]).all()
    assert sum(not f.complete for f in frames) == 10 + 1  # frames 0-9 (late camera) and 20; 5, 6 are in 0-9
    # A zero tolerance cannot group cameras that are not exactly simultaneous.
    assert sum(1 for _ in session.iter_frames(tolerance_ns=0)) == len(written)


# --------------------------------------------------------------------------------------------------
# --calib override and uncalibrated sessions


def test_calib_override(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path, make_rig(), frames=3)
    rig = make_rig()
    moved = Rig(
        [
            rig["top"].replace(t=rig["top"].t + 0.5),
            rig["side"],
            rig["front"],
            rig["top"].replace(name="extra"),
        ]
    )
    session = Session.open(path, calib=moved)
    assert session.calibration_source == "override"
    assert session.rig is not None and session.rig.names == ["side", "front", "top"]  # session order
    np.testing.assert_array_equal(session.rig["top"].t, rig["top"].t + 0.5)

    with pytest.raises(SessionError, match="--calib: no camera front"):
        Session.open(path, calib=Rig([rig["side"], rig["top"]]))
    resized = Rig([rig["side"], rig["front"].replace(image_size=(1280, 720)), rig["top"]])
    with pytest.raises(
        SessionError, match=r"--calib: camera front is 1280x720 but session s\.mcap records 1920x1080"
    ):
        Session.open(path, calib=resized)


def test_uncalibrated_session(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path, None, frames=3, names=("b", "a", "c"))
    session = Session.open(path)
    assert session.cameras == ["a", "b", "c"]  # no /tf: sorted
    assert session.rig is None and session.calibration_source is None
    assert session.image_size("a") is None
    rig = Rig([make_rig()["side"].replace(name=name) for name in ("c", "b", "a")])
    calibrated = Session.open(path, calib=rig)
    assert calibrated.rig is not None and calibrated.rig.names == ["a", "b", "c"]


# --------------------------------------------------------------------------------------------------
# Errors


def assert_session_error(path: Path, pattern: str) -> None:
    with pytest.raises(SessionError, match=pattern) as caught:
        Session.open(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_open_errors(tmp_path: Path) -> None:
    (tmp_path / "notes.mcap").write_text("this is not a recording\n")
    assert_session_error(tmp_path / "notes.mcap", "not an MCAP file")
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert_session_error(tmp_path / "empty.mcap", "empty file")
    assert_session_error(tmp_path / "missing.mcap", "no such file")

    good = tmp_path / "good.mcap"
    write_session(good, make_rig(), frames=5)
    data = good.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    assert_session_error(tmp_path / "cut.mcap", "truncated")

    with McapWriter(tmp_path / "other.mcap") as writer:
        writer.write_json("/imu", "Imu", {"type": "object"}, {"ax": 0.0}, 0)
        writer.write_json("/truth/keypoints3d", "mvcap.Keypoints3D", {}, {"frame": 0}, 0)
    assert_session_error(tmp_path / "other.mcap", r"no camera topics \(/<cam>/keypoints2d")


def test_malformed_messages(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with McapWriter(path) as writer:
        writer.write_json("/cam0/keypoints2d", "wrong.Schema", {}, {}, 0)
    assert_session_error(path, "topic /cam0/keypoints2d has schema 'wrong.Schema'")

    schema = JSON_SCHEMAS[KEYPOINTS2D_SCHEMA]
    with McapWriter(path) as writer:
        message = {"frame": 0, "camera": "cam0", "points": [[1.0, 2.0]] * 20, "scores": [1.0] * 21}
        writer.write_json("/cam0/keypoints2d", KEYPOINTS2D_SCHEMA, schema, message, 0)
        writer.write_json(
            "/cam0/keypoints2d", KEYPOINTS2D_SCHEMA, schema, {**message, "points": ["a"] * 21}, 1
        )
    session = Session.open(path)
    with pytest.raises(SessionError, match=r"/cam0/keypoints2d at log time 0: 'points' must be a list of 21"):
        next(session.iter_frames())
    frames = session.iter_frames(tolerance_ns=0)
    with pytest.raises(SessionError, match="'points'"):
        list(frames)


# --------------------------------------------------------------------------------------------------
# mvcap info


def test_session_info_and_format(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    written = write_session(
        path,
        make_rig(),
        frames=30,
        jitter_ns=2_000_000,
        dropped={2: {7, 8, 9}},
        first_frame={1: 3},
        images=True,
        truth=True,
    )
    info = session_info(path)
    assert info.frame_count == 30
    assert info.incomplete_frames == 3 + 3
    assert info.has_truth and info.calibration == "session"
    assert [c.name for c in info.cameras] == ["side", "front", "top"]
    assert [c.frames_present for c in info.cameras] == [30, 27, 27]
    assert [c.keypoint_messages for c in info.cameras] == [30, 27, 27]
    assert [c.image_messages for c in info.cameras] == [30, 27, 27]
    assert info.cameras[1].image_size == (1920, 1080) and info.cameras[0].rms_px == 0.27
    for c, camera in enumerate(info.cameras):
        detected = np.zeros(21)
        for (_, cam), (_, points, _) in written.items():
            if cam == c:
                detected += np.isfinite(points).all(axis=1)
        np.testing.assert_allclose(camera.coverage, detected / 30)
    # Period error <= 2 * 2 ms * runs / intervals = 4 ms * 4 / 80 = 0.2 ms, i.e. 0.18 fps at 30 fps.
    assert info.rate_fps is not None and abs(info.rate_fps - 1e9 / PERIOD_NS) < 0.18
    assert abs(info.duration_s - 1.0) < 0.01
    assert info.metadata[METADATA_NAME]["generator"] == "test_session"

    text = format_info(info)
    assert "30 multi-view frames, 6 incomplete" in text
    assert re.search(r"^  front +1920x1080  calibrated +27 keypoint messages, 27 images$", text, re.MULTILINE)
    assert "rms 0.27 px" in text
    assert "Ground truth yes" in text
    assert "/front/keypoints2d" in text and "mvcap.Keypoints2D" in text
    wrist = next(line for line in text.splitlines() if line.strip().startswith("wrist"))
    assert wrist.split()[1:] == [f"{value:.2f}" for value in (c.coverage[0] for c in info.cameras)]
    assert "generator  test_session" in text
    long_value = format_info(dataclasses.replace(info, metadata={METADATA_NAME: {"hand": "x" * 500}}))
    assert "  hand  " + "x" * 90 + "... (500 characters; see --json)" in long_value

    document = json.loads(json.dumps(info.to_dict(), allow_nan=False))
    assert document["frame_count"] == 30 and document["incomplete_frames"] == 6
    assert document["cameras"][1]["image_size"] == [1920, 1080]
    assert document["cameras"][2]["coverage"]["wrist"] == info.cameras[2].coverage[0]
    assert document["topics"][0] == {
        "topic": "/side/calibration",
        "schema_name": "foxglove.CameraCalibration",
        "schema_encoding": "protobuf",
        "message_encoding": "protobuf",
        "message_count": 1,
    }


def test_session_info_of_an_uncalibrated_session(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    write_session(path, None, frames=4)
    text = format_info(session_info(path))
    assert "not calibrated" in text and "calibration incomplete" in text and "Ground truth no" in text
    overridden = session_info(path, calib=make_rig())
    assert overridden.calibration == "override" and all(c.calibrated for c in overridden.cameras)
