"""Tests of mvcap.pipeline.diff: pairing rules, exact statistics of constructed differences, bounded memory, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from mvcap.errors import MvcapError
from mvcap.formats.mcap_io import McapWriter
from mvcap.pipeline.diff import (
    MAX_LISTED_KEYS,
    MEDIAN_EXACT_LIMIT,
    MEDIAN_RELATIVE_ERROR,
    AbsDiffStatistics,
    DiffError,
    DiffReport,
    TopicDiff,
    diff_files,
    format_report,
)

FRAMES = 12
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333
POINTS_SCHEMA = {"type": "object", "properties": {"frame": {"type": "integer"}}, "required": ["frame"]}
ANY_SCHEMA: dict[str, Any] = {"type": "object"}

Edit = Callable[[str, int, Any], Any]


def base_points(frame: int) -> np.ndarray:
    """Deterministic 21 x 3 keypoints (metres) of one frame."""
    return np.random.default_rng(frame).normal(0.0, 0.05, (21, 3)) + [0.0, 0.0, 0.5]


def messages_of_frame(frame: int) -> dict[str, Any]:
    """Every topic's message of one frame, as JSON objects or protobuf messages."""
    points = base_points(frame)
    stamp = Timestamp(seconds=frame // 30, nanos=(frame % 30) * PERIOD)
    scene = SceneUpdate(
        entities=[
            SceneEntity(
                timestamp=stamp,
                frame_id="world",
                id="hand",
                spheres=[
                    SpherePrimitive(
                        pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(w=1.0)),
                        size=Vector3(x=0.01, y=0.01, z=0.01),
                        color=Color(r=1.0, a=1.0),
                    )
                    for p in points
                ],
            )
        ]
    )
    transforms = FrameTransforms(
        transforms=[
            FrameTransform(
                timestamp=stamp,
                parent_frame_id="world",
                child_frame_id="palm",
                translation=Vector3(x=float(points[0, 0]), y=float(points[0, 1]), z=float(points[0, 2])),
                rotation=Quaternion(w=1.0),
            )
        ]
    )
    image = CompressedImage(timestamp=stamp, frame_id="cam0", format="jpeg", data=bytes([frame % 256]) * 64)
    pixels = 500.0 + 2_000.0 * points[:, :2]
    annotations = ImageAnnotations(
        points=[
            PointsAnnotation(
                timestamp=stamp,
                type=PointsAnnotation.Type.LINE_STRIP,
                points=[Point2(x=u, y=v) for u, v in pixels],
                outline_color=Color(g=1.0, a=1.0),
                thickness=2.0,
            )
        ]
    )
    return {
        "/hand/keypoints3d": {"frame": frame, "points": points.tolist()},
        "/hand/state": {
            "frame": frame,
            "palm": {"rotation": [0.0, 0.0, 0.0, 1.0], "translation": points[0].tolist()},
            "joints": {"index_pip_flex": 0.1 * (frame % 7), "thumb_cmc_abd": 0.25},
            "method": "lsq",
            "converged": True,
        },
        "/hand/error": {"frame": frame, "rms_px": 0.5 + 0.01 * frame},
        "/viz/scene": scene,
        "/tf": transforms,
        "/cam0/image": image,
        "/cam0/annotations": annotations,
    }


def write_run(
    path: Path,
    frames: range | list[int] = range(FRAMES),
    edit: Edit | None = None,
    log_offset_ns: int = 0,
    metrics: dict | None = None,
    metrics_schema: str = "mvcap.Metrics",
    extra_topic: str | None = None,
) -> Path:
    """A small run file; ``edit(topic, frame, message)`` may change a message or return None to drop it."""
    with McapWriter(path, chunk_size=4096) as writer:
        for frame in frames:
            log_time = T0 + log_offset_ns + frame * PERIOD
            for topic, message in messages_of_frame(frame).items():
                if edit is not None:
                    message = edit(topic, frame, message)
                    if message is None:
                        continue
                if isinstance(message, dict):
                    writer.write_json(topic, "mvcap.Test", POINTS_SCHEMA, message, log_time)
                else:
                    writer.write_protobuf(topic, message, log_time)
            if extra_topic is not None:
                writer.write_json(extra_topic, "mvcap.Extra", ANY_SCHEMA, {"frame": frame, "x": 1.0}, log_time)
        end = T0 + log_offset_ns + FRAMES * PERIOD
        writer.write_json("/metrics", metrics_schema, ANY_SCHEMA, metrics or {"rmse_m": 0.0021, "frames": 12}, end)
    return path


def topic(report: DiffReport, name: str) -> TopicDiff:
    return next(item for item in report.topics if item.topic == name)


@pytest.fixture
def reference(tmp_path: Path) -> Path:
    return write_run(tmp_path / "a.mcap")


# --------------------------------------------------------------------------------------------------
# Identical files


def test_identical_files_are_equal(tmp_path: Path, reference: Path) -> None:
    copy = write_run(tmp_path / "b.mcap")
    report = diff_files(reference, copy)
    assert report.equal
    assert [item.topic for item in report.topics] == sorted(
        ["/hand/keypoints3d", "/hand/state", "/hand/error", "/viz/scene", "/tf", "/cam0/image", "/cam0/annotations",
         "/metrics"]
    )
    modes = {item.topic: item.match for item in report.topics}
    assert modes == {
        "/cam0/annotations": "log_time",
        "/cam0/image": "log_time",
        "/hand/error": "frame",
        "/hand/keypoints3d": "frame",
        "/hand/state": "frame",
        "/metrics": "log_time",
        "/tf": "log_time",
        "/viz/scene": "log_time",
    }
    for item in report.topics:
        assert item.status == "same" and item.count_a == item.count_b == item.matched
        assert item.max_abs_diff == 0.0 and item.median_abs_diff == 0.0
    points = topic(report, "/hand/keypoints3d")
    assert points.leaves_compared == FRAMES * (1 + 21 * 3)
    image = topic(report, "/cam0/image")
    assert image.bytes_compared == FRAMES and image.bytes_differing_messages == 0
    # 21 spheres x (position 3 + orientation 4 + size 3 + colour 4) + entity timestamp (2) per frame.
    assert topic(report, "/viz/scene").leaves_compared == FRAMES * (21 * 14 + 2)
    # timestamp (2) + 21 points x (x, y) + outline colour (4) + thickness
    assert topic(report, "/cam0/annotations").leaves_compared == FRAMES * (2 + 42 + 4 + 1)
    text = format_report(report)
    assert "equal: 8 topics" in text and "DIFFERENT" not in text
    assert json.loads(json.dumps(report.to_dict(), allow_nan=False))["equal"] is True
    assert report.peak_held_messages <= 1


def test_shifted_log_times_pair_by_frame_and_order(tmp_path: Path, reference: Path) -> None:
    """A replay with another time base: JSON topics pair by frame, protobuf topics by position."""
    shifted = write_run(tmp_path / "b.mcap", log_offset_ns=3_600 * 10**9)
    report = diff_files(reference, shifted)
    assert report.equal, format_report(report)
    assert topic(report, "/hand/state").match == "frame"
    assert {topic(report, name).match for name in ("/tf", "/viz/scene", "/cam0/image", "/cam0/annotations",
                                                   "/metrics")} == {"order"}
    assert report.peak_held_messages <= 8  # at most about one frame's messages wait for their partners


def test_output_is_deterministic(tmp_path: Path, reference: Path) -> None:
    other = write_run(tmp_path / "b.mcap", edit=lambda t, f, m: None if (t, f) == ("/tf", 3) else m)
    first, second = diff_files(reference, other), diff_files(reference, other)
    assert format_report(first) == format_report(second)
    assert json.dumps(first.to_dict()) == json.dumps(second.to_dict())


# --------------------------------------------------------------------------------------------------
# Constructed numeric differences


def bump_point(frames: set[int], delta: float = 0.003) -> Edit:
    def edit(topic_name: str, frame: int, message: Any) -> Any:
        if topic_name == "/hand/keypoints3d" and frame in frames:
            message["points"][3][2] += delta
        return message

    return edit


def test_known_difference_gives_exact_max_median_and_frames(tmp_path: Path, reference: Path) -> None:
    other = write_run(tmp_path / "b.mcap", edit=bump_point({5, 7}))
    report = diff_files(reference, other)
    assert not report.equal
    points = topic(report, "/hand/keypoints3d")
    expected = {frame: abs((base_points(frame)[3, 2] + 0.003) - base_points(frame)[3, 2]) for frame in (5, 7)}
    worst = max(expected, key=expected.get)
    assert points.status == "differs"
    assert points.max_abs_diff == max(expected.values())
    assert points.max_abs_diff == pytest.approx(0.003, abs=1e-15)
    assert points.median_abs_diff == 0.0 and points.median_exact
    assert points.differing_messages == 2 and points.differing_keys == [5, 7]
    assert points.leaves_over_atol == 2
    assert points.max_abs_diff_at is not None
    assert (points.max_abs_diff_at.key, points.max_abs_diff_at.path) == (worst, "points[3][2]")
    assert [(e.key, e.path, e.kind) for e in points.examples] == [(5, "points[3][2]", "numeric"),
                                                                (7, "points[3][2]", "numeric")]
    assert points.null_vs_value == points.missing_fields == points.value_mismatches == 0
    assert all(item.equal for item in report.topics if item.topic != "/hand/keypoints3d")
    text = format_report(report)
    assert "DIFFERENT: 1 of 8 topics differ" in text
    assert "differing messages (2 of 12): 5, 7" in text
    assert f"at frame {worst} points[3][2]" in text

    tolerant = diff_files(reference, other, atol=0.01)
    assert tolerant.equal
    points = topic(tolerant, "/hand/keypoints3d")
    assert points.status == "within atol" and points.differing_messages == 0 and points.leaves_over_atol == 0
    assert points.max_abs_diff == max(expected.values())
    # The tolerance is inclusive: |diff| <= atol passes, anything above it fails.
    assert diff_files(reference, other, atol=points.max_abs_diff).equal
    assert not diff_files(reference, other, atol=np.nextafter(points.max_abs_diff, 0.0)).equal


def test_median_of_scalar_differences(tmp_path: Path, reference: Path) -> None:
    """rms_px of frame f changes by f * 1e-3: the median over all leaves (frame fields are 0) is exact."""

    def edit(topic_name: str, frame: int, message: Any) -> Any:
        if topic_name == "/hand/error":
            message["rms_px"] += frame * 1e-3
        return message

    report = diff_files(reference, write_run(tmp_path / "b.mcap", edit=edit))
    error = topic(report, "/hand/error")
    rms = np.array([0.5 + 0.01 * f for f in range(FRAMES)])
    diffs = np.abs((rms + np.arange(FRAMES) * 1e-3) - rms)
    assert error.leaves_compared == 2 * FRAMES
    assert error.median_abs_diff == np.median(np.concatenate([diffs, np.zeros(FRAMES)]))
    assert error.max_abs_diff == diffs.max()
    assert error.differing_keys == list(range(1, FRAMES))  # frame 0 is unchanged


def test_protobuf_and_bytes_differences(tmp_path: Path, reference: Path) -> None:
    def edit(topic_name: str, frame: int, message: Any) -> Any:
        if topic_name == "/tf" and frame == 6:
            message.transforms[0].translation.x += 0.5
        if topic_name == "/cam0/image" and frame == 2:
            message.data = b"\x00" * 63 + b"\x01"
        if topic_name == "/viz/scene" and frame == 9:
            message.entities[0].spheres[4].color.g = 0.25
            message.entities[0].id = "hand2"
        if topic_name == "/cam0/annotations" and frame == 3:
            message.points[0].points[7].y += 0.75
            message.points[0].type = PointsAnnotation.Type.POINTS
        return message

    report = diff_files(reference, write_run(tmp_path / "b.mcap", edit=edit))
    tf = topic(report, "/tf")
    x = base_points(6)[0, 0]
    assert tf.max_abs_diff == abs((x + 0.5) - x)
    assert tf.max_abs_diff_at is not None and tf.max_abs_diff_at.path == "transforms[0].translation.x"
    assert tf.differing_keys == [T0 + 6 * PERIOD]  # matched by log time
    image = topic(report, "/cam0/image")
    assert image.bytes_differing_messages == 1 and image.differing_keys == [T0 + 2 * PERIOD]
    assert image.examples[0].kind == "bytes" and image.examples[0].path == "data"
    assert image.max_abs_diff == 0.0
    scene = topic(report, "/viz/scene")
    assert scene.max_abs_diff == 0.25  # colour g: unset (0) in A
    assert scene.max_abs_diff_at is not None and scene.max_abs_diff_at.path == "entities[0].spheres[4].color.g"
    assert scene.value_mismatches == 1 and scene.differing_messages == 1
    annotations = topic(report, "/cam0/annotations")
    y = 500.0 + 2_000.0 * base_points(3)[7, 1]
    assert annotations.max_abs_diff == abs((y + 0.75) - y)
    assert annotations.max_abs_diff_at is not None and annotations.max_abs_diff_at.path == "points[0].points[7].y"
    assert [(e.path, e.kind, e.a, e.b) for e in annotations.examples] == [
        ("points[0].type", "value", "LINE_STRIP", "POINTS"),  # enums compare by name
        ("points[0].points[7].y", "numeric", y, y + 0.75),
    ]
    assert "bytes differ in 1 messages" in format_report(report)


def test_null_missing_and_value_differences(tmp_path: Path, reference: Path) -> None:
    def edit(topic_name: str, frame: int, message: Any) -> Any:
        if frame == 4 and topic_name == "/hand/keypoints3d":
            message["points"][2] = None  # a whole keypoint lost
            message["points"][0][1] = None
        if frame == 8 and topic_name == "/hand/state":
            del message["converged"]
            message["method"] = "robust"
            message["joints"]["index_pip_flex"] = None
            message["palm"]["translation"].append(0.0)
        return message

    report = diff_files(reference, write_run(tmp_path / "b.mcap", edit=edit))
    points = topic(report, "/hand/keypoints3d")
    assert points.null_vs_value == 2 and points.differing_keys == [4]
    assert {(e.path, e.a, e.b) for e in points.examples} == {
        ("points[2]", "[3 items]", None),
        ("points[0][1]", base_points(4)[0, 1], None),
    }
    assert points.max_abs_diff == 0.0  # the other leaves are untouched
    assert points.leaves_compared == FRAMES * 64 - 4  # the null row (3) and the null leaf are not numbers
    state = topic(report, "/hand/state")
    assert (state.null_vs_value, state.missing_fields, state.value_mismatches) == (1, 2, 1)
    assert state.differing_messages == 1 and state.differing_keys == [8]
    kinds = {e.path: (e.kind, e.a, e.b) for e in state.examples}
    assert kinds["converged"] == ("missing", True, "<absent>")
    assert kinds["palm.translation[3]"] == ("missing", "<absent>", 0.0)
    assert kinds["method"] == ("value", "lsq", "robust")
    assert kinds["joints.index_pip_flex"] == ("null", 0.1, None)
    # Tolerance does not excuse non-numeric differences.
    assert not diff_files(reference, write_run(tmp_path / "c.mcap", edit=edit), atol=1e9).equal


def test_types_are_not_numbers(tmp_path: Path) -> None:
    """true vs 1, "1.5" vs 1.5 and a list vs a dict are value differences, not numeric ones."""
    values_a = {"frame": 0, "flag": True, "text": "1.5", "shape": [1.0, 2.0], "big": 2**62 + 1}
    values_b = {"frame": 0, "flag": 1, "text": 1.5, "shape": {"0": 1.0}, "big": 2**62}
    for name, values in (("a", values_a), ("b", values_b)):
        with McapWriter(tmp_path / f"{name}.mcap") as writer:
            writer.write_json("/x", "mvcap.X", ANY_SCHEMA, values, 0)
            writer.write_json("/ints", "mvcap.I", ANY_SCHEMA, {"frame": 0, "t": [2**62 + i for i in range(20)]}, 0)
    report = diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap")
    x = topic(report, "/x")
    assert x.value_mismatches == 3 and x.null_vs_value == 0
    assert x.max_abs_diff == 1.0  # 2**62 + 1 vs 2**62: exact integer arithmetic
    assert topic(report, "/ints").equal


# --------------------------------------------------------------------------------------------------
# Pairing: missing frames, counts, topics


def test_missing_frame_in_b_is_only_in_a(tmp_path: Path, reference: Path) -> None:
    other = write_run(tmp_path / "b.mcap", edit=lambda t, f, m: None if (t, f) == ("/hand/keypoints3d", 4) else m)
    report = diff_files(reference, other)
    points = topic(report, "/hand/keypoints3d")
    assert (points.count_a, points.count_b, points.matched) == (FRAMES, FRAMES - 1, FRAMES - 1)
    assert (points.only_in_a, points.only_in_a_keys, points.only_in_b) == (1, [4], 0)
    assert points.differing_messages == 0 and points.max_abs_diff == 0.0
    assert points.status == "differs" and not report.equal
    assert "only in A (1): 4" in format_report(report)
    assert sum(not item.equal for item in report.topics) == 1


def test_frames_only_in_b_and_count_differences(tmp_path: Path, reference: Path) -> None:
    """B starts two frames late and runs three frames longer; one /tf message is lost."""
    other = write_run(
        tmp_path / "b.mcap",
        frames=range(2, FRAMES + 3),
        edit=lambda t, f, m: None if (t, f) == ("/tf", 5) else m,
    )
    report = diff_files(reference, other)
    state = topic(report, "/hand/state")
    assert (state.count_a, state.count_b) == (FRAMES, FRAMES + 1)
    assert (state.only_in_a_keys, state.only_in_b_keys) == ([0, 1], [12, 13, 14])
    assert state.differing_messages == 0
    tf = topic(report, "/tf")
    assert tf.match == "log_time"
    assert tf.only_in_a_keys == [T0, T0 + PERIOD, T0 + 5 * PERIOD]
    assert tf.only_in_b_keys == [T0 + f * PERIOD for f in (12, 13, 14)]
    assert tf.matched == FRAMES - 3


def test_order_matching_with_different_counts(tmp_path: Path, reference: Path) -> None:
    """Disjoint log times: pairing by position; the extra messages of B are only in B."""
    other = write_run(tmp_path / "b.mcap", frames=range(FRAMES + 2), log_offset_ns=10**12)
    report = diff_files(reference, other, topics=["/tf", "/cam0/*"])
    for name in ("/tf", "/cam0/image"):
        item = topic(report, name)
        assert item.match == "order" and item.key_name == "message index"
        assert (item.matched, item.only_in_a, item.only_in_b_keys) == (FRAMES, 0, [FRAMES, FRAMES + 1])
        assert item.differing_messages == 0


def test_topic_in_one_file_only(tmp_path: Path, reference: Path) -> None:
    other = write_run(tmp_path / "b.mcap", extra_topic="/debug/extra")
    report = diff_files(reference, other)
    extra = topic(report, "/debug/extra")
    assert extra.status == "only in B" and not extra.in_a and extra.in_b
    assert (extra.count_a, extra.count_b, extra.only_in_b, extra.only_in_b_keys) == (0, FRAMES, FRAMES,
                                                                                      list(range(FRAMES)))
    assert not report.equal
    assert sum(not item.equal for item in report.topics) == 1
    reverse = diff_files(other, reference)
    assert topic(reverse, "/debug/extra").status == "only in A"


def test_schema_differences_are_reported(tmp_path: Path, reference: Path) -> None:
    report = diff_files(reference, write_run(tmp_path / "b.mcap", metrics_schema="mvcap.OtherMetrics"))
    metrics = topic(report, "/metrics")
    assert metrics.schema_note == "schema 'mvcap.Metrics' vs 'mvcap.OtherMetrics'"
    assert not metrics.equal and metrics.differing_messages == 0
    assert "schema: schema 'mvcap.Metrics' vs 'mvcap.OtherMetrics'" in format_report(report)


def test_duplicate_and_backward_frames(tmp_path: Path) -> None:
    """Two messages per frame pair in order; frame numbers that go backwards still pair correctly."""
    frames_a = [3, 1, 1, 2, 0, 2]
    frames_b = [1, 1, 0, 2, 2, 3]  # same multiset, other order
    for name, frames in (("a", frames_a), ("b", frames_b)):
        with McapWriter(tmp_path / f"{name}.mcap") as writer:
            seen: dict[int, int] = {}
            for index, frame in enumerate(frames):
                occurrence = seen.get(frame, 0)
                seen[frame] = occurrence + 1
                value = frame + 0.5 * occurrence + (0.125 if (name, frame, occurrence) == ("b", 2, 1) else 0.0)
                writer.write_json("/d", "mvcap.D", ANY_SCHEMA, {"frame": frame, "v": value}, index)
    item = topic(diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap"), "/d")
    assert item.match == "frame" and item.matched == 6 and item.only_in_a == item.only_in_b == 0
    assert item.max_abs_diff == 0.125 and item.differing_keys == [2]


# --------------------------------------------------------------------------------------------------
# Topic globs, arguments and bad input


def test_topic_globs_select_topics(tmp_path: Path, reference: Path) -> None:
    other = write_run(tmp_path / "b.mcap", edit=bump_point({1}), extra_topic="/debug/extra")
    report = diff_files(reference, other, topics=["/hand/st*", "/tf"])
    assert [item.topic for item in report.topics] == ["/hand/state", "/tf"]
    assert report.equal and report.topic_globs == ["/hand/st*", "/tf"]
    assert not diff_files(reference, other, topics=["/hand/*"]).equal
    assert [item.topic for item in diff_files(reference, other, topics=["/hand/k*", "/*/keypoints3d"]).topics] == [
        "/hand/keypoints3d"
    ]
    with pytest.raises(DiffError, match="'/HAND/\\*' matches none"):  # case-sensitive
        diff_files(reference, other, topics=["/HAND/*"])
    with pytest.raises(DiffError, match="--topics '/nope/\\*' matches none of the 9 topics"):
        diff_files(reference, other, topics=["/hand/*", "/nope/*"])
    with pytest.raises(DiffError, match="--topics"):
        diff_files(reference, other, topics=[""])


@pytest.mark.parametrize("atol", [-1.0, float("nan"), float("inf"), "0.1", True])
def test_bad_tolerance(reference: Path, atol: Any) -> None:
    with pytest.raises(DiffError, match="--atol"):
        diff_files(reference, reference, atol=atol)


def test_bad_files(tmp_path: Path, reference: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file\n")
    truncated = tmp_path / "cut.mcap"
    data = reference.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    for bad, fragment in ((tmp_path / "missing.mcap", "no such file"), (text, "not an MCAP file"),
                          (truncated, "truncated")):
        for a, b in ((bad, reference), (reference, bad)):
            with pytest.raises(MvcapError, match=fragment) as info:
                diff_files(a, b)
            assert str(bad) in str(info.value) and "\n" not in str(info.value)


def test_invalid_json_message_is_an_error(tmp_path: Path, reference: Path) -> None:
    bad = tmp_path / "bad.mcap"
    with McapWriter(bad) as writer:
        writer.write_raw("/hand/state", "mvcap.Test", "jsonschema", json.dumps(ANY_SCHEMA).encode(), "json",
                         b"{not json", 0)
    with pytest.raises(MvcapError, match="not valid JSON"):
        diff_files(reference, bad)


def _cli_has_diff() -> bool:
    from mvcap.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return "diff" in action.choices


@pytest.mark.skipif(not _cli_has_diff(), reason="`mvcap diff` is not wired into mvcap.cli yet")
def test_cli_exit_codes(tmp_path: Path, reference: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "mvcap.cli", "diff", *args], capture_output=True, text=True,
                              timeout=120)

    other = write_run(tmp_path / "b.mcap", edit=bump_point({5, 7}))
    same = run(str(reference), str(reference))
    assert same.returncode == 0 and "equal: 8 topics" in same.stdout
    different = run(str(reference), str(other))
    assert different.returncode == 1 and "DIFFERENT" in different.stdout
    assert run(str(reference), str(other), "--atol", "0.01").returncode == 0
    as_json = run(str(reference), str(other), "--json", "--topics", "/hand/k*")
    assert as_json.returncode == 1
    parsed = json.loads(as_json.stdout)
    assert parsed["equal"] is False and [t["topic"] for t in parsed["topics"]] == ["/hand/keypoints3d"]
    assert parsed["topics"][0]["differing_keys"] == [5, 7]
    for args, fragment in (
        ((str(tmp_path / "missing.mcap"), str(reference)), "missing.mcap"),
        ((str(reference), str(reference), "--atol", "-1"), "--atol"),
        ((str(reference), str(reference), "--topics", "/nope"), "--topics"),
    ):
        result = run(*args)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0]


def test_tolerance_per_topic_in_its_units(tmp_path: Path, reference: Path) -> None:
    """A glob's tolerance applies to its topics (first match wins); the others keep the default."""
    other = write_run(tmp_path / "b.mcap", edit=bump_point({5, 7}, delta=0.003))  # 3 mm on /hand/keypoints3d
    assert not diff_files(reference, other, topic_atol=[("/cam*", 0.01)]).equal
    report = diff_files(reference, other, topic_atol=[("/hand/key*", 0.005), ("/hand/*", 0.0)])
    assert report.equal and topic(report, "/hand/keypoints3d").atol == 0.005
    assert topic(report, "/hand/state").atol == 0.0 and topic(report, "/tf").atol == 0.0
    assert not diff_files(reference, other, topic_atol=[("/hand/*", 0.0), ("/hand/key*", 0.005)]).equal
    with pytest.raises(DiffError, match="matches none"):
        diff_files(reference, other, topic_atol=[("/nope/*", 1.0)])
    with pytest.raises(DiffError, match="finite number"):
        diff_files(reference, other, topic_atol=[("/hand/*", float("nan"))])


def _jpeg(image: np.ndarray) -> bytes:
    import cv2

    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return data.tobytes()


def test_images_compared_by_their_pixels(tmp_path: Path) -> None:
    """Re-encoded images that differ in a few pixels are equal within a level tolerance; a moved object is not."""
    picture = np.zeros((48, 64, 3), np.uint8)
    picture[10:30, 20:40] = 200
    nudged = picture.copy()
    nudged[10, 20] = 190  # one edge pixel: a rendering decision another CPU can make otherwise
    moved = np.zeros_like(picture)
    moved[14:34, 20:40] = 200

    def run(name: str, image: np.ndarray) -> Path:
        def edit(topic_name: str, frame: int, message: Any) -> Any:
            if topic_name == "/cam0/image":
                message.data = _jpeg(image)
            return message

        return write_run(tmp_path / name, edit=edit)

    a, b, c = run("a.mcap", picture), run("b.mcap", nudged), run("c.mcap", moved)
    assert not diff_files(a, b).equal  # bytes differ
    close = diff_files(a, b, image_tolerance=0.5)
    image = topic(close, "/cam0/image")
    assert close.equal and image.status == "within atol" and image.images_compared == FRAMES
    assert 0 < image.image_max_mean_diff <= 0.5
    far = topic(diff_files(a, c, image_tolerance=0.5), "/cam0/image")
    assert not far.equal and far.image_max_mean_diff > 5
    garbage = topic(diff_files(a, write_run(tmp_path / "d.mcap"), image_tolerance=0.5), "/cam0/image")
    assert not garbage.equal and garbage.image_max_mean_diff == float("inf")  # does not decode


def test_cli_tolerances(tmp_path: Path, reference: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "mvcap.cli", "diff", *args], capture_output=True, text=True,
                              timeout=120)

    other = write_run(tmp_path / "b.mcap", edit=bump_point({5, 7}))
    result = run(str(reference), str(other), "--atol", "/hand/keypoints3d=0.005", "--atol", "1e-12")
    assert result.returncode == 0 and "/hand/keypoints3d: max |diff|" in result.stdout
    for args, fragment in ((("--atol", "x=y"),), "--atol"), ((("--atol", "1", "--atol", "2"),), "two default"):
        bad = run(str(reference), str(other), *args[0])
        lines = bad.stderr.strip().splitlines()
        assert bad.returncode == 2 and len(lines) == 1 and fragment in lines[0], bad.stderr


# --------------------------------------------------------------------------------------------------
# Bounded memory and the approximate median


def test_gaps_and_offsets_keep_memory_bounded(tmp_path: Path) -> None:
    """B lacks a long run of frames on one topic and has another time base: nothing piles up."""
    frames = 3_000

    def write(path: Path, offset: int, skip: range) -> None:
        with McapWriter(path) as writer:
            for frame in range(frames):
                time = offset + frame * PERIOD
                if frame not in skip:
                    writer.write_json("/a", "mvcap.A", ANY_SCHEMA, {"frame": frame, "v": [frame * 1.0] * 3}, time)
                writer.write_json("/b", "mvcap.B", ANY_SCHEMA, {"frame": frame, "v": 1.0}, time)
                writer.write_json("/c", "mvcap.C", ANY_SCHEMA, {"v": frame}, time)  # no frame: by log time

    write(tmp_path / "a.mcap", T0, range(0))
    write(tmp_path / "b.mcap", T0, range(500, 2_000))
    write(tmp_path / "c.mcap", T0 + 7_000_000, range(500, 2_000))
    report = diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap")
    a = topic(report, "/a")
    assert (a.only_in_a, a.only_in_a_keys[:2], a.matched) == (1_500, [500, 501], frames - 1_500)
    assert len(a.only_in_a_keys) == MAX_LISTED_KEYS
    assert topic(report, "/b").equal and topic(report, "/c").equal
    assert report.peak_held_messages <= 3
    # Log times shifted by 7 ms: /c (no frames, now no common log time) pairs by order; /a and /b by frame.
    shifted = diff_files(tmp_path / "a.mcap", tmp_path / "c.mcap")
    assert topic(shifted, "/c").match == "order" and topic(shifted, "/c").equal
    assert topic(shifted, "/a").only_in_a == 1_500 and topic(shifted, "/b").equal
    assert shifted.peak_held_messages <= 3


def test_median_is_approximate_beyond_the_exact_limit(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    rows, width = 110, 600
    assert rows * width > MEDIAN_EXACT_LIMIT
    base = rng.normal(0.0, 1.0, (rows, width))
    changed = base + rng.lognormal(-9.0, 2.0, (rows, width)) * rng.choice([-1.0, 1.0], (rows, width))
    changed[:, :50] = base[:, :50]  # some exact zeros
    for name, values in (("a", base), ("b", changed)):
        with McapWriter(tmp_path / f"{name}.mcap") as writer:
            for frame in range(rows):
                writer.write_json("/big", "mvcap.Big", ANY_SCHEMA, {"frame": frame, "v": values[frame].tolist()},
                                  frame)
    item = topic(diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap"), "/big")
    diffs = np.concatenate([np.zeros(rows), np.abs(changed - base).ravel()])  # the frame leaves are equal
    assert item.leaves_compared == diffs.size
    assert not item.median_exact
    assert item.max_abs_diff == diffs.max()
    exact = np.median(diffs)
    assert abs(item.median_abs_diff / exact - 1.0) <= MEDIAN_RELATIVE_ERROR
    assert item.median_abs_diff != exact  # really the histogram estimate
    assert "~" in format_report(diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap"))


def test_abs_diff_statistics() -> None:
    rng = np.random.default_rng(3)
    values = np.concatenate([np.zeros(40), rng.lognormal(0.0, 4.0, 1_000), [np.inf] * 3])
    rng.shuffle(values)
    exact = AbsDiffStatistics()
    approximate = AbsDiffStatistics(exact_limit=100)
    for chunk in np.array_split(values, 37):
        exact.add(chunk)
        approximate.add(chunk)
    assert exact.exact and not approximate.exact
    assert exact.count == approximate.count == values.size
    assert exact.max == approximate.max == np.inf
    assert exact.median() == np.median(values)
    assert abs(approximate.median() / np.median(values) - 1.0) <= MEDIAN_RELATIVE_ERROR
    mostly_zero = AbsDiffStatistics(exact_limit=0)
    mostly_zero.add(np.array([0.0, 0.0, 0.0, 5.0]))
    assert mostly_zero.median() == 0.0  # zeros are counted exactly
    assert AbsDiffStatistics().median() is None
    with pytest.raises(ValueError):
        AbsDiffStatistics().add(np.array([np.nan]))


def test_vectorised_and_leaf_walks_agree(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Long numeric lists (with nulls, null rows, dict rows) are compared as arrays; the result is the walk's."""
    rng = np.random.default_rng(11)

    def random_list(shape_kind: int) -> list:
        if shape_kind == 0:
            values: list = rng.normal(size=24).tolist()
        elif shape_kind == 1:
            values = rng.normal(size=(24, 3)).tolist()
        else:
            columns = zip(rng.normal(size=24).tolist(), rng.integers(0, 9, 24).tolist(), strict=True)
            values = [{"x": u, "y": v} for u, v in columns]
        for index in rng.choice(24, 3, replace=False).tolist():
            values[index] = None
        if shape_kind == 1:
            values[int(rng.integers(24))] = [None, 1.0, None]
        return values

    for name in ("a", "b"):
        with McapWriter(tmp_path / f"{name}.mcap") as writer:
            for frame in range(30):
                writer.write_json("/v", "mvcap.V", ANY_SCHEMA,
                                  {"frame": frame, **{f"l{kind}": random_list(kind) for kind in range(3)}}, frame)
    fast = topic(diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap", atol=0.5), "/v")
    monkeypatch.setattr("mvcap.pipeline.diff.comparison._ARRAY_MIN_LENGTH", 10**9)
    slow = topic(diff_files(tmp_path / "a.mcap", tmp_path / "b.mcap", atol=0.5), "/v")
    fields = ("leaves_compared", "max_abs_diff", "median_abs_diff", "leaves_over_atol", "differing_keys",
              "null_vs_value", "missing_fields", "value_mismatches")
    assert {f: getattr(fast, f) for f in fields} == {f: getattr(slow, f) for f in fields}
    assert fast.max_abs_diff_at == slow.max_abs_diff_at
    assert fast.null_vs_value > 0 and fast.leaves_over_atol > 0 and fast.leaves_compared > 30 * 100
