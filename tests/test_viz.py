"""Tests of mvcap.viz.scene: Foxglove messages (values, NaN handling, determinism), MCAP round trip, layout."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion

from mvcap.formats import foxglove
from mvcap.formats.mcap_io import McapReader, McapWriter, decode_all
from mvcap.formats.session import matrix_from_quaternion_xyzw, quaternion_xyzw_from_matrix
from mvcap.geometry.camera import Camera, Rig
from mvcap.hand.model import BONES, N_KEYPOINTS, HandModel, forward_kinematics
from mvcap.viz import layout as viz_layout
from mvcap.viz import scene as viz
from tests.foxglove_check import foxglove_read_check

REPO = Path(__file__).resolve().parents[1]
START_NS = 1_700_000_000_123_456_789  # Unix-like: float64 seconds would not hold the nanoseconds
PERIOD_NS = 33_333_333


def rotation(rvec: list[float]) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]


def make_rig() -> Rig:
    """Four cameras around the workspace with 5-, 8-, 4- and 0-coefficient distortion."""
    K = np.array([[910.5, 0.25, 641.2], [0.0, 905.25, 359.8], [0.0, 0.0, 1.0]])
    return Rig(
        [
            Camera("cam0", (1280, 720), K, [-0.28, 0.09, 1e-3, -2e-3, -0.01], rotation([0.1, -1.4, 0.2]),
                   [0.31, -0.12, 1.42], rms_px=0.27),
            Camera("cam1", (1920, 1080), K * [[1.5], [1.5], [1]], [0.5, -0.1, 2e-4, 1e-4, 0.03, 0.45, -0.08, 0.02],
                   rotation([0.05, 0.02, 3.1]), [-0.05, 0.21, 1.13]),
            Camera("cam2", (640, 480), K * [[0.5], [0.5], [1]], [-0.3, 0.09, 0.0, 1e-3], rotation([2.9, 0.3, -0.4]),
                   [0.01, 0.02, 0.97]),
            Camera("cam3", (800, 600), K * [[0.7], [0.7], [1]], [], rotation([-1.2, 0.8, 0.3]), [0.1, 0.05, 1.3]),
        ]
    )  # fmt: skip


def hand_points(frame: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints (21, 3) of a moving hand, with its palm rotation and translation."""
    angles = np.full(20, 0.3) + 0.1 * np.sin(0.2 * frame + np.arange(20))
    palm_rotation = rotation([0.3, -0.2 + 0.01 * frame, 0.5])
    palm_translation = np.array([0.02, -0.01, 0.25 + 0.001 * frame])
    points = forward_kinematics(HandModel(), angles, palm_rotation, palm_translation)
    return points, palm_rotation, palm_translation


def frame_messages(rig: Rig, frame: int) -> dict[str, object]:
    """One frame's visualisation messages, as the pipeline writes them."""
    points, palm_rotation, palm_translation = hand_points(frame)
    timestamp = START_NS + frame * PERIOD_NS
    rng = np.random.default_rng(frame)
    messages: dict[str, object] = {}
    for camera in rig.cameras:
        detected = camera.project(points) + rng.normal(0, 0.5, (N_KEYPOINTS, 2))
        detected[rng.random(N_KEYPOINTS) < 0.1] = np.nan
        outlier = rng.random(N_KEYPOINTS) < 0.1
        messages[foxglove.annotations_topic(camera.name)] = viz.image_annotations(
            timestamp, camera.name, detected, camera.project(points), outlier
        )
    triangulated = points + rng.normal(0, 0.002, points.shape)
    triangulated[[4, 8]] = np.nan
    messages[viz.HAND_SCENE_TOPIC] = viz.hand_scene(timestamp, points, triangulated, points)
    messages["/tf"] = FrameTransforms(transforms=[viz.palm_transform(palm_rotation, palm_translation, timestamp)])
    return messages


def write_run(path: Path, rig: Rig, frames: int = 5) -> int:
    """A run-like MCAP with one message of every builder and ``frames`` frames; returns the message count."""
    count = 0
    with McapWriter(path) as writer:
        for camera in rig.cameras:
            calibration = foxglove.camera_calibration(camera, START_NS)
            writer.write_protobuf(f"/{camera.name}/calibration", calibration, START_NS)
        writer.write_protobuf("/tf", foxglove.rig_transforms(rig, START_NS), START_NS)
        writer.write_protobuf(foxglove.CAMERAS_SCENE_TOPIC, foxglove.camera_frustums(rig, START_NS), START_NS)
        count += len(rig) + 2
        for frame in range(frames):
            for topic, message in frame_messages(rig, frame).items():
                writer.write_protobuf(topic, message, START_NS + frame * PERIOD_NS)
                count += 1
    return count


# --------------------------------------------------------------------------------------------------
# Calibration and transforms


@pytest.mark.parametrize(
    ("index", "model", "coefficients"),
    [(0, "plumb_bob", 5), (1, "rational_polynomial", 8), (2, "plumb_bob", 5), (3, "plumb_bob", 5)],
)
def test_camera_calibration_fields(index: int, model: str, coefficients: int) -> None:
    camera = make_rig().cameras[index]
    message = foxglove.camera_calibration(camera, START_NS)
    assert (message.timestamp.seconds, message.timestamp.nanos) == (1_700_000_000, 123_456_789)
    assert message.frame_id == camera.name
    assert (message.width, message.height) == camera.image_size
    assert message.distortion_model == model
    assert len(message.D) == coefficients
    np.testing.assert_array_equal(np.array(message.D), camera.dist8[:coefficients])
    np.testing.assert_array_equal(np.array(message.K).reshape(3, 3), camera.K)
    np.testing.assert_array_equal(np.array(message.R).reshape(3, 3), np.eye(3))
    np.testing.assert_array_equal(np.array(message.P).reshape(3, 4), np.hstack([camera.K, np.zeros((3, 1))]))


def test_rig_transforms_give_camera_poses_in_world() -> None:
    rig = make_rig()
    message = foxglove.rig_transforms(rig, START_NS)
    assert [t.child_frame_id for t in message.transforms] == rig.names
    rng = np.random.default_rng(0)
    for camera, transform in zip(rig.cameras, message.transforms, strict=True):
        assert transform.parent_frame_id == "world"
        q = transform.rotation
        assert q.w >= 0 and abs(np.linalg.norm([q.x, q.y, q.z, q.w]) - 1) < 1e-15
        camera_to_world = matrix_from_quaternion_xyzw([q.x, q.y, q.z, q.w])
        np.testing.assert_allclose(camera_to_world, camera.R.T, atol=1e-12)
        translation = np.array([transform.translation.x, transform.translation.y, transform.translation.z])
        np.testing.assert_allclose(translation, camera.center, atol=1e-12)
        # p_parent = R p_child + t takes camera-frame points back to the world points they came from.
        world = rng.uniform(-0.3, 0.3, (10, 3))
        np.testing.assert_allclose(camera.world_to_camera(world) @ camera_to_world.T + translation, world, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 0.7, np.pi - 1e-9, np.pi])
def test_palm_transform_maps_palm_to_world(angle: float) -> None:
    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    palm_rotation = rotation(list(axis / np.linalg.norm(axis) * angle))
    palm_translation = rng.normal(0, 0.1, 3)
    message = viz.palm_transform(palm_rotation, palm_translation, START_NS + 7)
    assert (message.parent_frame_id, message.child_frame_id) == ("world", "palm")
    assert (message.timestamp.seconds, message.timestamp.nanos) == (1_700_000_000, 123_456_796)
    q = np.array([message.rotation.x, message.rotation.y, message.rotation.z, message.rotation.w])
    np.testing.assert_allclose(q, quaternion_xyzw_from_matrix(palm_rotation), atol=1e-15)
    np.testing.assert_allclose(matrix_from_quaternion_xyzw(q), palm_rotation, atol=1e-12)
    translation = message.translation
    np.testing.assert_array_equal([translation.x, translation.y, translation.z], palm_translation)
    assert viz.palm_transform(palm_rotation, palm_translation, 0, frame_id="hand").child_frame_id == "hand"


def test_transform_arguments_are_checked() -> None:
    with pytest.raises(foxglove.VizError, match="not a rotation"):
        viz.palm_transform(np.diag([1.0, 1.0, -1.0]), np.zeros(3), 0)  # a reflection
    with pytest.raises(foxglove.VizError, match="not a rotation"):
        viz.palm_transform(np.eye(3) * 1.01, np.zeros(3), 0)
    with pytest.raises(foxglove.VizError, match="palm translation"):
        viz.palm_transform(np.eye(3), [0.0, np.nan, 0.0], 0)
    with pytest.raises(foxglove.VizError, match="shape"):
        viz.palm_transform(np.eye(3), np.zeros(4), 0)
    with pytest.raises(foxglove.VizError, match="frame_id"):
        viz.palm_transform(np.eye(3), np.zeros(3), 0, frame_id="")
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(foxglove.VizError, match="timestamp_ns"):
            viz.palm_transform(np.eye(3), np.zeros(3), bad)  # type: ignore[arg-type]
    assert viz.palm_transform(np.eye(3), np.zeros(3), np.int64(3_000_000_001)).timestamp.nanos == 1


# --------------------------------------------------------------------------------------------------
# Image annotations


def annotation_pixels(annotation: PointsAnnotation) -> np.ndarray:
    return np.array([[p.x, p.y] for p in annotation.points]).reshape(-1, 2)


def test_image_annotations_layers_and_nan_skipping() -> None:
    camera = make_rig()["cam0"]
    points, _, _ = hand_points()
    rng = np.random.default_rng(2)
    detected = camera.project(points) + rng.normal(0, 0.5, (N_KEYPOINTS, 2))
    detected[[2, 9, 15]] = np.nan
    outlier = np.zeros(N_KEYPOINTS, dtype=bool)
    outlier[[4, 9, 20]] = True  # keypoint 9 is also undetected: it is neither inlier nor outlier
    reprojected = camera.project(points)
    reprojected[13] = np.nan

    message = viz.image_annotations(START_NS, "cam0", detected, reprojected, outlier)
    assert (message.timestamp.seconds, message.timestamp.nanos) == (1_700_000_000, 123_456_789)
    inliers, outliers, bones, joints = message.points
    np.testing.assert_array_equal(annotation_pixels(inliers), np.delete(detected, [2, 4, 9, 15, 20], axis=0))
    np.testing.assert_array_equal(annotation_pixels(outliers), detected[[4, 20]])
    kept_bones = [bone for bone in BONES if 13 not in bone]
    assert len(kept_bones) == len(BONES) - 3  # keypoint 13 ends three bones
    np.testing.assert_array_equal(annotation_pixels(bones), reprojected[np.array(kept_bones).ravel()])
    np.testing.assert_array_equal(annotation_pixels(joints), np.delete(reprojected, 13, axis=0))
    assert [a.type for a in message.points] == [
        PointsAnnotation.POINTS, PointsAnnotation.POINTS, PointsAnnotation.LINE_LIST, PointsAnnotation.POINTS,
    ]  # fmt: skip
    for annotation, color in zip(message.points, ["detected", "outlier", "reprojected", "reprojected"], strict=True):
        assert annotation.timestamp == message.timestamp
        rgba = (annotation.outline_color.r, annotation.outline_color.g, annotation.outline_color.b,
                annotation.outline_color.a)  # fmt: skip
        np.testing.assert_allclose(rgba, foxglove.COLORS[color], atol=1e-7)  # Color holds doubles
        assert annotation.thickness > 0
    assert [text.text for text in message.texts] == ["cam0", "detected 16", "outliers 2", "fitted model"]
    assert all(text.font_size > 0 and text.timestamp == message.timestamp for text in message.texts)


def test_image_annotations_optional_parts() -> None:
    detected = np.full((N_KEYPOINTS, 2), np.nan)
    detected[:5] = np.arange(10.0).reshape(5, 2)
    only_detected = viz.image_annotations(0, "cam1", detected)
    assert len(only_detected.points) == 1
    np.testing.assert_array_equal(annotation_pixels(only_detected.points[0]), detected[:5])
    assert [text.text for text in only_detected.texts] == ["cam1", "detected 5", "outliers 0"]
    nothing = viz.image_annotations(0, "cam1", np.full((N_KEYPOINTS, 2), np.nan), legend=False)
    assert len(nothing.points) == 0 and len(nothing.texts) == 0
    hidden_model = viz.image_annotations(0, "cam1", detected, np.full((N_KEYPOINTS, 2), np.nan), legend=False)
    assert len(hidden_model.points) == 1  # no bone or joint of the model is visible


def test_image_annotations_arguments_are_checked() -> None:
    good = np.zeros((N_KEYPOINTS, 2))
    with pytest.raises(foxglove.VizError, match="cam0: detected keypoints must have shape"):
        viz.image_annotations(0, "cam0", np.zeros((20, 2)))
    with pytest.raises(foxglove.VizError, match="cam0: reprojected keypoints must have shape"):
        viz.image_annotations(0, "cam0", good, np.zeros((N_KEYPOINTS, 3)))
    with pytest.raises(foxglove.VizError, match="cam0: outlier must be a boolean array"):
        viz.image_annotations(0, "cam0", good, None, np.zeros(N_KEYPOINTS))
    with pytest.raises(foxglove.VizError, match="numeric"):
        viz.image_annotations(0, "cam0", [["a", "b"]] * N_KEYPOINTS)


# --------------------------------------------------------------------------------------------------
# 3D scene


def line_segments(line: LinePrimitive) -> np.ndarray:
    """The (S, 2, 3) segments of an indexed LINE_LIST."""
    points = np.array([[p.x, p.y, p.z] for p in line.points])
    return points[np.array(line.indices)].reshape(-1, 2, 3)


def test_hand_scene_entities() -> None:
    points, _, _ = hand_points()
    triangulated = points + 0.001
    triangulated[[0, 7]] = np.nan
    truth = points - 0.001
    update = viz.hand_scene(START_NS, points, triangulated, truth)
    assert [entity.id for entity in update.entities] == ["hand/fit", "hand/triangulated", "hand/truth"]
    assert len(update.deletions) == 0
    fit, tri, true = update.entities
    for entity, expected, diameter in ((fit, points, 0.008), (tri, np.delete(triangulated, [0, 7], 0), 0.005),
                                       (true, truth, 0.006)):  # fmt: skip
        assert entity.frame_id == "world" and not entity.frame_locked
        assert entity.HasField("lifetime") and entity.lifetime.seconds == 0 and entity.lifetime.nanos == 0
        assert (entity.timestamp.seconds, entity.timestamp.nanos) == (1_700_000_000, 123_456_789)
        centres = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres])
        np.testing.assert_array_equal(centres, expected)
        assert all(s.size.x == s.size.y == s.size.z == diameter and s.pose.orientation.w == 1 for s in entity.spheres)
    assert len(tri.lines) == 0
    for entity, source in ((fit, points), (true, truth)):
        (line,) = entity.lines
        assert line.type == LinePrimitive.LINE_LIST and line.pose.orientation.w == 1 and line.thickness > 0
        np.testing.assert_array_equal(line_segments(line), source[np.array(BONES)])
    assert fit.spheres[0].color != true.spheres[0].color != tri.spheres[0].color


def test_hand_scene_skips_nan_bones_and_deletes_absent_layers() -> None:
    points, _, _ = hand_points()
    fitted = points.copy()
    fitted[5] = np.nan  # index MCP: ends three bones (wrist, index PIP, middle MCP)
    update = viz.hand_scene(42, fitted, None, np.full((N_KEYPOINTS, 3), np.nan), frame_id="table")
    assert [entity.id for entity in update.entities] == ["hand/fit"]
    assert update.entities[0].frame_id == "table"
    assert len(update.entities[0].spheres) == 20
    kept = np.array([bone for bone in BONES if 5 not in bone])
    assert len(kept) == len(BONES) - 3
    np.testing.assert_array_equal(line_segments(update.entities[0].lines[0]), points[kept])
    assert [(d.id, d.type, d.timestamp.nanos) for d in update.deletions] == [
        ("hand/triangulated", SceneEntityDeletion.MATCHING_ID, 42),
        ("hand/truth", SceneEntityDeletion.MATCHING_ID, 42),
    ]
    with pytest.raises(foxglove.VizError, match="fit keypoints must have shape"):
        viz.hand_scene(0, points[:20])


def test_camera_frustums_follow_the_lens() -> None:
    rig = make_rig()
    depth = 0.15
    update = foxglove.camera_frustums(rig, START_NS, depth=depth)
    assert [entity.id for entity in update.entities] == [f"camera/{name}" for name in rig.names]
    for camera, entity in zip(rig.cameras, update.entities, strict=True):
        assert entity.frame_id == "world" and entity.HasField("lifetime") and not entity.frame_locked
        (line,) = entity.lines
        points = np.array([[p.x, p.y, p.z] for p in line.points])
        np.testing.assert_allclose(points[0], camera.center, atol=1e-12)
        in_camera = camera.world_to_camera(points)
        np.testing.assert_allclose(in_camera[1:, 2], depth, atol=1e-12)
        width, height = camera.image_size
        corners = [[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]]
        # Back-projected with undistortion: projecting with distortion returns to the image corners.
        np.testing.assert_allclose(camera.project(points[1:5]), corners, atol=1e-6)
        # The "up" triangle stands on the top edge of the rectangle, its tip above the image.
        normalized = in_camera[:, :2] / depth
        np.testing.assert_allclose(normalized[5:7, 1], normalized[1:3, 1].min(), atol=1e-12)
        assert normalized[7, 1] < normalized[1:3, 1].min() and camera.project(points[7])[1] < -0.5
        segments = np.array(line.indices).reshape(-1, 2)
        assert len(segments) == 11 and {0, 1, 2, 3, 4} <= set(segments.ravel())
        (label,) = entity.texts
        assert label.text == camera.name and label.billboard
        np.testing.assert_allclose([label.pose.position.x, label.pose.position.y, label.pose.position.z],
                                   camera.center, atol=1e-12)  # fmt: skip
    for bad in (0.0, -0.1, np.inf, np.nan, "0.1"):
        with pytest.raises(foxglove.VizError, match="depth"):
            foxglove.camera_frustums(rig, 0, depth=bad)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# Determinism, files, Foxglove compatibility


def test_builders_are_deterministic(tmp_path: Path) -> None:
    rig = make_rig()
    for frame in (0, 3):
        first, second = frame_messages(rig, frame), frame_messages(rig, frame)
        for topic, message in first.items():
            assert message.SerializeToString(deterministic=True) == second[topic].SerializeToString(deterministic=True)
    write_run(tmp_path / "a.mcap", rig, frames=3)
    write_run(tmp_path / "b.mcap", rig, frames=3)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_run_mcap_round_trip(tmp_path: Path) -> None:
    rig = make_rig()
    path = tmp_path / "run.mcap"
    written = write_run(path, rig, frames=6)
    assert decode_all(path) == written
    reader = McapReader(path)
    schemas = {channel.topic: channel.schema_name for channel in reader.channels()}
    assert schemas["/cam1/calibration"] == "foxglove.CameraCalibration"
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/cam0/annotations"] == "foxglove.ImageAnnotations"
    assert schemas["/hand/scene"] == schemas["/cameras/scene"] == "foxglove.SceneUpdate"
    messages = list(reader.iter_messages())
    calibration = next(m.message for m in messages if m.topic == "/cam1/calibration")
    np.testing.assert_array_equal(np.array(calibration.K).reshape(3, 3), rig["cam1"].K)
    np.testing.assert_array_equal(np.array(calibration.D), rig["cam1"].dist)
    tf = [m for m in messages if m.topic == "/tf"]
    for camera, transform in zip(rig.cameras, tf[0].message.transforms, strict=True):
        q = transform.rotation
        np.testing.assert_allclose(matrix_from_quaternion_xyzw([q.x, q.y, q.z, q.w]), camera.R.T, atol=1e-12)
    palm = tf[3].message.transforms[0]
    _, palm_rotation, _ = hand_points(2)
    assert palm.child_frame_id == "palm" and tf[3].log_time_ns == START_NS + 2 * PERIOD_NS
    q = palm.rotation
    np.testing.assert_allclose(matrix_from_quaternion_xyzw([q.x, q.y, q.z, q.w]), palm_rotation, atol=1e-12)
    annotations = [m.message for m in messages if m.topic == "/cam2/annotations"]
    expected = [frame_messages(rig, frame)["/cam2/annotations"] for frame in range(6)]
    assert [[len(a.points) for a in m.points] for m in annotations] == [[len(a.points) for a in m.points]
                                                                           for m in expected]  # fmt: skip
    scenes = [m.message for m in messages if m.topic == "/hand/scene"]
    assert all([len(e.spheres) for e in scene.entities] == [21, 19, 21] for scene in scenes)


def test_run_mcap_reads_in_foxglove(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_run(path, make_rig(), frames=6)
    foxglove_read_check(path)


# --------------------------------------------------------------------------------------------------
# Layout


def panel_ids(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict) and node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
    return panel_ids(node["first"]) + panel_ids(node["second"])


def test_saved_layout_is_the_generated_one(tmp_path: Path) -> None:
    saved = json.loads((REPO / "docs" / "foxglove-layout.json").read_text(encoding="utf-8"))
    assert saved == viz_layout.foxglove_layout()
    viz_layout.save_foxglove_layout(tmp_path / "layout.json")
    assert (tmp_path / "layout.json").read_text(encoding="utf-8") == (REPO / "docs" / "foxglove-layout.json").read_text(
        encoding="utf-8"
    )


def test_layout_panels_and_topics() -> None:
    layout = viz_layout.foxglove_layout()
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    config = layout["configById"]
    ids = panel_ids(layout["layout"])
    assert sorted(ids) == sorted(config)
    assert sorted(panel_id.split("!")[0] for panel_id in ids) == sorted(["3D", "Plot", "RawMessages"] + ["Image"] * 4)
    three_d = config["3D!hand"]
    assert three_d["followTf"] == "world"
    assert {"/hand/scene", "/cameras/scene"} <= {t for t, s in three_d["topics"].items() if s["visible"]}
    for name in ("cam0", "cam1", "cam2", "cam3"):
        image_mode = config[f"Image!{name}"]["imageMode"]
        assert image_mode["imageTopic"] == f"/{name}/image"
        assert image_mode["calibrationTopic"] == f"/{name}/calibration"
        assert image_mode["annotations"] == {f"/{name}/annotations": {"visible": True}}
    paths = [path["value"] for path in config["Plot!metrics"]["paths"]]
    assert paths == ["/metrics.reproj_err_px", "/metrics.n_inliers", "/metrics.error_mm", "/metrics.mpjpe_mm"]
    assert all(path["enabled"] and path["timestampMethod"] == "receiveTime" for path in config["Plot!metrics"]["paths"])
    assert config["RawMessages!state"]["topicPath"] == "/solve/state"


def test_layout_for_other_rigs() -> None:
    for names in (["left"], ["a", "b", "c"], [f"c{i}" for i in range(7)]):
        layout = viz_layout.foxglove_layout(names)
        assert sorted(i for i in panel_ids(layout["layout"]) if i.startswith("Image!")) == sorted(
            f"Image!{name}" for name in names
        )
    with pytest.raises(foxglove.VizError, match="distinct"):
        viz_layout.foxglove_layout(["a", "a"])
    with pytest.raises(foxglove.VizError, match="distinct"):
        viz_layout.foxglove_layout([])


def test_foxglove_check_rejects_a_non_foxglove_schema(tmp_path: Path) -> None:
    """The compatibility check can fail: a ``foxglove.``-named schema that Foxglove does not define."""
    from google.protobuf import descriptor_pb2

    schema = descriptor_pb2.FileDescriptorSet()
    file = schema.file.add(name="bogus.proto", package="foxglove", syntax="proto3")
    file.message_type.add(name="Bogus").field.add(
        name="value", number=1, type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
        label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
    )  # fmt: skip
    path = tmp_path / "bogus.mcap"
    with McapWriter(path) as writer:
        writer.write_raw("/bogus", "foxglove.Bogus", "protobuf", schema.SerializeToString(), "protobuf",
                         b"\x09" + np.float64(1.5).tobytes(), 0)  # fmt: skip
    assert decode_all(path) == 1  # valid protobuf, so only Foxglove's schema check can object
    with pytest.raises(AssertionError, match="rejects"):
        foxglove_read_check(path)
