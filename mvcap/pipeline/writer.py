"""The run writer: everything the runner writes into ``run.mcap`` (stage topics, pass-through, scene, metrics)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

from mvcap.formats.mcap_io import McapWriter
from mvcap.geometry.camera import Rig
from mvcap.geometry.rotations import matrices_from_quaternions_xyzw
from mvcap.pipeline.metrics import METRICS_SCHEMA
from mvcap.pipeline.stages import (
    DETECTIONS,
    POINTS3D,
    STATE,
    SYNC_FRAMES,
)
from mvcap.pipeline.topics import Batch, TopicSpec

__all__ = [
    "RunWriter",
]


class RunWriter:
    """Everything the runner writes into run.mcap: stage topics, pass-through, visualisation, metrics."""

    def __init__(self, path: Path, rig: Rig, start_ns: int) -> None:
        from mvcap.formats import foxglove
        from mvcap.viz import scene as viz

        self.mcap = McapWriter(path, profile="mvcap.run")
        self.rig = rig
        self._schemas: dict[str, dict] = {}
        self._viz = viz
        for camera in rig.cameras:
            calibration = foxglove.camera_calibration(camera, start_ns)
            self.mcap.write_protobuf(f"/{camera.name}/calibration", calibration, start_ns)
        self.mcap.write_protobuf("/tf", foxglove.rig_transforms(rig, start_ns), start_ns)
        self.mcap.write_protobuf("/cameras/scene", foxglove.camera_frustums(rig, start_ns), start_ns)

    def topic(self, spec: TopicSpec, batch: Batch) -> None:
        schema = self._schemas.get(spec.topic)
        if schema is None:
            schema = self._schemas[spec.topic] = spec.json_schema()
        for time_ns, message in spec.messages(batch, self.rig.names):
            self.mcap.write_json(spec.topic, spec.schema_name, schema, message, time_ns)

    def raw(self, schema: Any, channel: Any, message: Any) -> None:
        self.mcap.write_raw(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                            schema.data if schema else b"", channel.message_encoding, message.data, message.log_time,
                            message.publish_time)

    def visualisation(self, outputs: Mapping[str, Batch], truth: np.ndarray | None) -> None:
        """Per frame: palm transform, annotations per camera, the 3D scene and the metrics."""
        viz = self._viz
        state, points3d = outputs[STATE.topic], outputs[POINTS3D.topic]
        detections = outputs[DETECTIONS.topic]["points"]
        inliers = outputs["/pose/palm"]["inliers"]
        rotations = matrices_from_quaternions_xyzw(state["rotation"])
        projected = np.moveaxis(self.rig.project(state["keypoints"]), 0, 1)  # (B, C, 21, 2)
        # Each camera's annotations carry that camera's capture time, the log time of its image.
        sync = outputs.get(SYNC_FRAMES.topic)
        camera_times = sync["camera_times_ns"] if sync is not None else None
        for i, time_ns in enumerate(state["timestamp_ns"].tolist()):
            solved = bool(state["solved"][i])
            if solved:
                transforms = FrameTransforms()
                transforms.transforms.append(viz.palm_transform(rotations[i], state["translation"][i], time_ns))
                self.mcap.write_protobuf("/tf", transforms, time_ns)
            outlier = ~inliers[i] & np.isfinite(points3d["points"][i, :, 0]) if solved else None
            for c, name in enumerate(self.rig.names):
                camera_time = int(camera_times[i, c]) if camera_times is not None and camera_times[i, c] >= 0 \
                    else time_ns
                self.mcap.write_protobuf(
                    f"/{name}/annotations",
                    viz.image_annotations(camera_time, name, detections[i, c], projected[i, c] if solved else None,
                                          outlier),
                    camera_time,
                )
            self.mcap.write_protobuf("/hand/scene", viz.hand_scene(
                time_ns, state["keypoints"][i] if solved else None, points3d["points"][i],
                None if truth is None else truth[i]), time_ns)

    def metrics(self, rows: Sequence[dict[str, Any]]) -> None:
        for row in rows:
            self.mcap.write_json("/metrics", "mvcap.Metrics", METRICS_SCHEMA, row, row["timestamp_ns"])


