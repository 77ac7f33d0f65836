"""Slot ``sync``: the session's multi-view frames, grouped by capture time (``/sync/frames``)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

from mvcap.pipeline.stages.base import SESSION, Stage, frame_header
from mvcap.pipeline.stages.params import Param, number
from mvcap.pipeline.topics import Batch, Field, TopicSpec

__all__ = [
    "SYNC_FRAMES",
    "SyncStage",
]

SYNC_FRAMES = TopicSpec(
    "/sync/frames", "mvcap.SyncFrame",
    "Multi-view frame: which cameras contributed a message, at what capture time.",
    (
        Field("present", ("C",), "bool", "camera had a keypoint message in this frame"),
        Field("camera_times_ns", ("C",), "int", "capture time per camera, ns (-1 if absent)"),
        Field("source_frames", ("C",), "int", "the message's own frame number per camera (-1 if absent)"),
    ),
    per_camera_names=True,
)


class SyncStage(Stage):
    """Group per-camera keypoint messages into multi-view frames by capture time.

    The grouping itself is :meth:`mvcap.formats.session.Session.iter_frames` (documented in
    docs/session-format.md); this stage records its result.
    """

    slot, method = "sync", "time"
    defaults: ClassVar[dict[str, Param]] = {
        # The grouping window after a frame's first message (null: half the frame period). A minute is far beyond
        # any camera's frame period, and the window in ns stays an int64; a wider one only merges frames.
        "tolerance_ms": number(None, 0.0, 60_000.0),
    }
    reads = (SESSION,)
    writes = (SYNC_FRAMES,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        frames = inputs[SESSION]
        return {SYNC_FRAMES.topic: frame_header(frames) | {
            "present": frames["present"],
            "camera_times_ns": frames["camera_times_ns"],
            "source_frames": frames["source_frames"],
        }}


