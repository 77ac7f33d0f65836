"""Slot ``hand_model``: the subject's hand, measured over the whole session (``/hand_model/model``).

A session-wide stage: the runner gives it every frame's triangulated keypoints in a first pass; bone lengths
are robust medians kept as 0.1 mm histograms, so memory does not grow with the session.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mvcap.hand.model import (
    FINGER_KEYPOINTS,
    PALM_KEYPOINTS,
    HandModel,
)
from mvcap.pipeline.stages.base import SessionWideStage, Stage, StageContext
from mvcap.pipeline.stages.params import Param, choice, flag, integer, number
from mvcap.pipeline.stages.triangulate import POINTS3D
from mvcap.pipeline.topics import Batch, Field, TopicSpec

__all__ = [
    "HAND_MODEL",
    "DefaultHandModelStage",
    "MedianHandModelStage",
    "hand_model_batch",
    "hand_model_from_batch",
]

log = logging.getLogger("mvcap.pipeline.stages.hand_model")

HAND_MODEL = TopicSpec(
    "/hand_model/model", "mvcap.HandModel",
    "The subject's hand model used for the whole session (written once, at the first frame's time).",
    (
        Field("segments", (5, 3), "float", "segment lengths per finger (thumb first), metres"),
        Field("palm", (6, 3), "float", "palm keypoints in the right-hand palm frame, metres"),
        Field("base_rotations", (5, 3, 3), "float", "rest orientation of each finger's first segment"),
        Field("left", (), "bool", "left hand (mirror image of the right-hand geometry)"),
        Field("couple_dip", (), "bool", "DIP = 2/3 PIP coupling"),
        Field("segment_samples", (5, 3), "int", "triangulated frames each segment length was measured in"),
    ),
)


# Segments measured for the subject's model: (from, to) keypoints of each finger's three segments.
_SEGMENTS = np.stack([FINGER_KEYPOINTS[:, :-1], FINGER_KEYPOINTS[:, 1:]], axis=-1)  # (5, 3, 2)


_HISTOGRAM_BIN_M = 1e-4  # 0.1 mm


_HISTOGRAM_MAX_M = 0.3


class _HandModelStage(Stage):
    """The ``hand_model`` slot: a :meth:`model` of the subject, emitted once at the first frame's time."""

    slot = "hand_model"
    reads = (POINTS3D.topic,)
    writes = (HAND_MODEL,)

    def __init__(self, params: Mapping[str, Any], context: StageContext,
                 operators: Mapping[str, Stage] | None = None) -> None:
        super().__init__(params, context, operators)
        self._emitted = False

    def model(self) -> tuple[HandModel, np.ndarray]:
        """The subject's model and the number of frames each segment (5, 3) was measured in."""
        raise NotImplementedError

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        """Main pass: the model, once, at the first frame's time (nothing for later batches)."""
        if self._emitted:
            return {}
        self._emitted = True
        model, counts = self.model()
        self.context.hand = model
        batch = inputs[POINTS3D.topic]
        log.info("hand model (%s): palm scale %.3f, segments (mm) %s", self.method,
                 model.palm[3, 0] / HandModel().palm[3, 0], np.round(model.segments * 1e3, 1).tolist())
        return {HAND_MODEL.topic: hand_model_batch(model, counts, int(batch["frame"][0]),
                                                   int(batch["timestamp_ns"][0]))}


class MedianHandModelStage(_HandModelStage, SessionWideStage):
    """Subject hand model: the median of each triangulated segment length over the whole session.

    Lengths are accumulated in 0.1 mm histograms (bounded memory for any session length); the median of
    the wrist-to-MCP distances relative to the generic model scales the palm. A segment measured in
    fewer than ``min_samples`` frames keeps the generic length scaled like the palm.
    """

    method = "median"
    defaults: ClassVar[dict[str, Param]] = {
        "side": choice("right", "right", "left"),
        # Frames a length needs to be measured (a median of none is meaningless); at most a billion frames.
        "min_samples": integer(10, 1, 1_000_000_000),
        "couple_dip": flag(True),
    }

    def __init__(self, params: Mapping[str, Any], context: StageContext,
                 operators: Mapping[str, Stage] | None = None) -> None:
        super().__init__(params, context, operators)
        n_bins = round(_HISTOGRAM_MAX_M / _HISTOGRAM_BIN_M)
        self._segments = np.zeros((5, 3, n_bins), dtype=np.int64)
        self._palm = np.zeros((5, n_bins), dtype=np.int64)  # wrist -> thumb_cmc, index..pinky MCP

    def accumulate(self, inputs: Mapping[str, Batch]) -> None:
        """First pass: add one batch of triangulated frames to the length histograms."""
        batch = inputs[POINTS3D.topic]
        points = batch["points"]
        segments = np.linalg.norm(points[:, _SEGMENTS[..., 1]] - points[:, _SEGMENTS[..., 0]], axis=-1)
        palm = np.linalg.norm(points[:, PALM_KEYPOINTS[1:]] - points[:, :1], axis=-1)
        for histogram, lengths in ((self._segments, segments), (self._palm, palm)):
            bins = np.floor(lengths / _HISTOGRAM_BIN_M)
            ok = np.isfinite(bins) & (bins < histogram.shape[-1])
            flat = histogram.reshape(-1, histogram.shape[-1])
            index = np.broadcast_to(np.arange(flat.shape[0]).reshape(lengths.shape[1:]), lengths.shape)
            np.add.at(flat, (index[ok], bins[ok].astype(np.int64)), 1)

    def model(self) -> tuple[HandModel, np.ndarray]:
        generic = HandModel.default(side=self.params["side"]).replace(couple_dip=self.params["couple_dip"])
        palm_lengths, palm_counts = _histogram_medians(self._palm)
        reference = np.linalg.norm(generic.palm[1:], axis=-1)
        usable = palm_counts >= self.params["min_samples"]
        scale = float(np.median(palm_lengths[usable] / reference[usable])) if usable.any() else 1.0
        segment_lengths, counts = _histogram_medians(self._segments)
        segments = np.where(counts >= self.params["min_samples"], segment_lengths, generic.segments * scale)
        return generic.replace(palm=generic.palm * scale, segments=segments), counts


def _histogram_medians(histograms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    counts = histograms.sum(axis=-1)
    cumulative = np.cumsum(histograms, axis=-1)
    median_bin = np.argmax(cumulative >= (counts[..., None] + 1) / 2, axis=-1)
    return (median_bin + 0.5) * _HISTOGRAM_BIN_M, counts


class DefaultHandModelStage(_HandModelStage):
    """The generic adult model, scaled by ``scale`` (no measurement)."""

    method = "default"
    defaults: ClassVar[dict[str, Param]] = {
        "side": choice("right", "right", "left"),
        # Relative to the generic adult hand: a child's is ~0.6; beyond 0.1-10 is a unit mistake (mm for m).
        "scale": number(1.0, 0.1, 10.0),
        "couple_dip": flag(True),
    }

    def model(self) -> tuple[HandModel, np.ndarray]:
        generic = HandModel.default(side=self.params["side"], scale=self.params["scale"])
        return generic.replace(couple_dip=self.params["couple_dip"]), np.zeros((5, 3), dtype=np.int64)


def hand_model_batch(model: HandModel, counts: np.ndarray, frame: int, time_ns: int) -> Batch:
    return {
        "frame": np.array([frame]), "timestamp_ns": np.array([time_ns]),
        "segments": model.segments[None], "palm": model.palm[None], "base_rotations": model.base_rotations[None],
        "left": np.array([model.side == "left"]), "couple_dip": np.array([model.couple_dip]),
        "segment_samples": counts[None],
    }


def hand_model_from_batch(batch: Batch) -> HandModel:
    return HandModel(
        palm=batch["palm"][0], segments=batch["segments"][0], base_rotations=batch["base_rotations"][0],
        side="left" if batch["left"][0] else "right", couple_dip=bool(batch["couple_dip"][0]),
    )


