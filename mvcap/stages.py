"""Pipeline stages: the slots of a hand-capture pipeline and their methods.

A stage is a small class with declared inputs (``reads``: topic names) and outputs (``writes``:
:class:`~mvcap.topics.TopicSpec`), parameters with defaults, and a ``process`` method from input
batches to output batches (``dict[topic, Batch]``, arrays with a leading frame axis). Stages never
touch MCAP: the runner (:mod:`mvcap.pipeline`) logs every output topic and can feed recorded ones
back in (replay).

Slots, in pipeline order: ``sync``, ``keypoints2d``, ``undistort``, ``triangulate``, ``hand_model``,
``pose``, ``ik``, ``solve``, ``export``. ``pose`` and ``ik`` are the two operators G(theta) and
L(R, T) of the paper's two-step iteration, which ``solve`` alternates per frame; their per-frame
results are logged under ``/pose`` and ``/ik``.

References
----------
Y. Wu and T. S. Huang, "Capturing Articulated Human Hand Motion: A Divide-and-Conquer Approach",
ICCV 1999, Sec. 3.1 (the two-step iteration).
"""

from __future__ import annotations

import csv
import io
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mvcap.camera import Rig
from mvcap.errors import MvcapError
from mvcap.hand import (
    FINGER_KEYPOINTS,
    JOINT_NAMES,
    KEYPOINT_NAMES,
    N_JOINTS,
    PALM_KEYPOINTS,
    HandModel,
    clip_to_limits,
    forward_kinematics,
)
from mvcap.ik import ik_lm
from mvcap.ik_ga import ik_ga
from mvcap.objective import FitProblem, unobserved_joints
from mvcap.pose import fit_rigid, lms_rigid
from mvcap.session import matrix_to_quaternion, quaternion_to_matrix
from mvcap.topics import Batch, Field, TopicSpec
from mvcap.triangulation import extrinsic_matrices, reprojection_errors, triangulate_dlt

log = logging.getLogger("mvcap.stages")

SESSION = "session"  # pseudo-topic: the recorded session itself (multi-view frames of 2D keypoints)

# --------------------------------------------------------------------------------------------------
# Topics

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
DETECTIONS = TopicSpec(
    "/keypoints2d/detections", "mvcap.Detections2D",
    "2D keypoints per camera (pixels of the distorted image), null where not detected.",
    (
        Field("points", ("C", 21, 2), "float", "u, v pixels per camera and keypoint", nullable=True),
        Field("scores", ("C", 21), "float", "detection score in (0, 1]", nullable=True),
    ),
    per_camera_names=True,
)
NORMALIZED = TopicSpec(
    "/undistort/points", "mvcap.NormalizedPoints",
    "Undistorted normalised image coordinates (x/z, y/z in each camera frame), null where not detected.",
    (Field("points", ("C", 21, 2), "float", "normalised x, y per camera and keypoint", nullable=True),),
    per_camera_names=True,
)
POINTS3D = TopicSpec(
    "/triangulate/points3d", "mvcap.Points3D",
    "Triangulated keypoints (world, metres), null with fewer than min_views views.",
    (
        Field("points", (21, 3), "float", "x, y, z world metres", nullable=True),
        Field("n_views", (21,), "int", "number of views used"),
        Field("reprojection_error_px", (21, "C"), "float", "reprojection error per camera, px", nullable=True),
        Field("inlier_views", (21, "C"), "bool", "views used for the point"),
        Field("covariance", (21, 3, 3), "float", "3D covariance from the reprojection model and the 2D noise, m^2 "
              "(method robust; null for dlt)", nullable=True),
    ),
    per_camera_names=True,
)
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
PALM_POSE = TopicSpec(
    "/pose/palm", "mvcap.PalmPose",
    "Palm pose from the last G(theta) step of the frame: x_world = R x_palm + T; keypoints used.",
    (
        Field("rotation", (4,), "float", "quaternion x, y, z, w of R", nullable=True),
        Field("translation", (3,), "float", "T, metres", nullable=True),
        Field("inliers", (21,), "bool", "keypoints the pose was fitted to"),
        Field("residual_mm", (21,), "float", "3D residual of each keypoint, mm", nullable=True),
    ),
)
JOINTS = TopicSpec(
    "/ik/joints", "mvcap.JointAngles",
    "Joint angles from the last L(R, T) step of the frame, radians, in mvcap.hand.JOINT_NAMES order.",
    (
        Field("angles", (N_JOINTS,), "float", "joint angles, radians", nullable=True),
        Field("unobserved", (N_JOINTS,), "bool", "no observed keypoint constrains the joint: held at theta(t-1)"),
    ),
)
STATE = TopicSpec(
    "/solve/state", "mvcap.HandSolution",
    "The frame's solution: palm pose, joint angles, fitted keypoints; null where the frame was not solved.",
    (
        Field("solved", (), "bool", "a solution exists for this frame"),
        Field("rotation", (4,), "float", "palm quaternion x, y, z, w", nullable=True),
        Field("translation", (3,), "float", "palm translation, metres", nullable=True),
        Field("angles", (N_JOINTS,), "float", "joint angles, radians (JOINT_NAMES order)", nullable=True),
        Field("keypoints", (21, 3), "float", "fitted model keypoints, world metres", nullable=True),
        Field("error", (), "float", "final e (truncated squared 3D residuals plus prior), m^2", nullable=True),
        Field("n_inliers", (), "int", "observed keypoints within the truncation radius of the solution"),
        Field("partial", (), "bool", "some joints were constrained by no observed keypoint (held at theta(t-1))"),
    ),
)
ITERATIONS = TopicSpec(
    "/solve/iterations", "mvcap.SolveIterations",
    "The two-step iteration of the frame: e before any step, then after each G and L step (m^2).",
    (
        Field("errors", ("*",), "float", "e^0, e^1 (after G), e^2 (after L), ..."),
        Field("iterations", (), "int", "G+L rounds run"),
        Field("converged", (), "bool", "stopped because the change of e fell below the threshold"),
    ),
)

# --------------------------------------------------------------------------------------------------
# Stage base


class ParameterError(ValueError):
    """A stage parameter has the wrong type or value (the pipeline turns it into an MvcapError)."""


@dataclass
class StageContext:
    """What stages share during a run: the rig, the hand model once known, the seed, the run folder."""

    rig: Rig
    seed: int = 0
    run_dir: Path | None = None
    hand: HandModel | None = None
    truth_available: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def cameras(self) -> list[str]:
        return self.rig.names


class Stage:
    """A pipeline stage: declared topics and parameters, and a batch-in, batch-out ``process``."""

    slot: ClassVar[str]
    method: ClassVar[str]
    defaults: ClassVar[dict[str, Any]] = {}
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[TopicSpec, ...]] = ()
    session_wide: ClassVar[bool] = False  # needs every frame's input before its output (a first pass)
    reads_images: ClassVar[bool] = False  # takes the session's images (frames grouped from /<cam>/image)

    def __init__(self, params: Mapping[str, Any], context: StageContext) -> None:
        self.params = check_params(type(self), params)
        self.context = context

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        raise NotImplementedError

    def finish(self) -> None:
        """Called once after the last batch (flush files)."""

    def summary(self) -> dict[str, Any]:
        """Figures about the run so far, for run.log and manifest.yaml."""
        return {}


def check_params(stage: type[Stage], params: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(params) - set(stage.defaults))
    if unknown:
        known = ", ".join(sorted(stage.defaults)) or "none"
        raise ParameterError(f"{stage.slot} ({stage.method}) has no parameter {', '.join(unknown)} (known: {known})")
    checked = dict(stage.defaults)
    for name, value in params.items():
        default = stage.defaults[name]
        if isinstance(default, float) and isinstance(value, str):
            # YAML 1.1 (PyYAML) reads 1e-5 as a string: accept any float literal for float parameters.
            try:
                value = float(value)
            except ValueError:
                pass
        if default is not None and value is not None:
            expected = (int, float) if isinstance(default, float) else type(default)
            if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, expected):
                raise ParameterError(
                    f"{stage.slot}.{name} must be {type(default).__name__}, got {value!r}")
            value = float(value) if isinstance(default, float) else value
        checked[name] = value
    return checked


def _frame_header(batch: Batch) -> Batch:
    return {"frame": batch["frame"], "timestamp_ns": batch["timestamp_ns"]}


# --------------------------------------------------------------------------------------------------
# sync, keypoints2d, undistort


class SyncStage(Stage):
    """Group per-camera keypoint messages into multi-view frames by capture time.

    The grouping itself is :meth:`mvcap.session.Session.iter_frames` (documented in
    docs/session-format.md); this stage records its result.
    """

    slot, method = "sync", "time"
    defaults: ClassVar[dict[str, Any]] = {"tolerance_ms": None}
    reads = (SESSION,)
    writes = (SYNC_FRAMES,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        frames = inputs[SESSION]
        return {SYNC_FRAMES.topic: _frame_header(frames) | {
            "present": frames["present"],
            "camera_times_ns": frames["camera_times_ns"],
            "source_frames": frames["source_frames"],
        }}


class RecordedKeypointsStage(Stage):
    """2D keypoints as recorded in the session (``/<cam>/keypoints2d``), optionally score-filtered."""

    slot, method = "keypoints2d", "recorded"
    defaults: ClassVar[dict[str, Any]] = {"min_score": 0.0}
    reads = (SESSION,)
    writes = (DETECTIONS,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        frames = inputs[SESSION]
        points, scores = frames["points"].copy(), frames["scores"].copy()
        if self.params["min_score"] > 0:
            # NaN scores (detectors that give none) are kept: only a known low score drops a point.
            low = scores < self.params["min_score"]
            points[low] = np.nan
            scores[low] = np.nan
        return {DETECTIONS.topic: _frame_header(frames) | {"points": points, "scores": scores}}


class MediapipeKeypointsStage(Stage):
    """2D keypoints found in the session's images by MediaPipe's hand landmarker (:mod:`mvcap.detector`).

    One detector per camera, in MediaPipe's VIDEO mode (it tracks the hand between frames). Of the hands
    found in an image, the tracked one (``hand``) is chosen by :func:`mvcap.detector.select_hand`: by its
    distance to the prediction from the previous frame (its triangulated keypoints projected into this camera,
    the paper's "prediction from t-1") while that is at most ``lost_after`` frames old, else by handedness.
    Images are decoded one frame at a time. A pipeline with a first pass (the median hand model) would run
    the detector twice, so each frame's detections (float32, 252 bytes per camera) go to a scratch file in the
    run folder, read back on the second pass and removed at the end: memory stays bounded.
    """

    slot, method = "keypoints2d", "mediapipe"
    defaults: ClassVar[dict[str, Any]] = {
        "hand": "right", "num_hands": 2, "min_detection_confidence": 0.5, "min_presence_confidence": 0.5,
        "min_tracking_confidence": 0.5, "max_distance_px": 80.0, "lost_after": 5, "model": None,
    }
    reads = (SESSION,)
    writes = (DETECTIONS,)
    reads_images = True

    def __init__(self, params: Mapping[str, Any], context: StageContext) -> None:
        super().__init__(params, context)
        if self.params["hand"] not in ("right", "left"):
            raise ParameterError(f"keypoints2d (mediapipe): hand must be right or left, got {self.params['hand']!r}")
        self._detectors: list[Any] | None = None
        self._done = np.zeros(0, dtype=bool)  # frames whose detections are in the scratch file
        self._scratch: Any = None
        self._record = (len(context.cameras), 21, 3)  # u, v, score per camera and keypoint
        self._last_points: np.ndarray | None = None  # triangulated keypoints of the last frame with any, (21, 3)
        self._age = 0
        self._projections = extrinsic_matrices(context.rig)
        self.detection_seconds = 0.0
        self._images = self._found = 0

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        frames = inputs[SESSION]
        n = len(frames["frame"])
        points = np.full((n, len(self.context.cameras), 21, 2), np.nan)
        scores = np.full((n, len(self.context.cameras), 21), np.nan)
        for i, frame in enumerate(frames["frame"].tolist()):
            record = self._recall(frame)
            if record is None:
                record = self._detect(frames["images"][i], frames["camera_times_ns"][i])
                self._remember(frame, record)
            points[i], scores[i] = record[..., :2], record[..., 2]
        return {DETECTIONS.topic: _frame_header(frames) | {"points": points, "scores": scores}}

    def _recall(self, frame: int) -> np.ndarray | None:
        if frame >= len(self._done) or not self._done[frame]:
            return None
        size = int(np.prod(self._record)) * 4
        self._scratch.seek(frame * size)
        return np.frombuffer(self._scratch.read(size), dtype=np.float32).reshape(self._record)

    def _remember(self, frame: int, record: np.ndarray) -> None:
        if self._scratch is None:
            import tempfile

            self._scratch = tempfile.TemporaryFile(dir=self.context.run_dir)  # removed when closed
        if frame >= len(self._done):
            self._done = np.concatenate([self._done, np.zeros(max(frame + 1 - len(self._done), 1024), bool)])
        self._scratch.seek(frame * record.nbytes)
        self._scratch.write(record.astype(np.float32).tobytes())
        self._done[frame] = True

    def _detect(self, images: Any, times_ns: np.ndarray) -> np.ndarray:
        """u, v, score of the tracked hand per camera and keypoint, shape (C, 21, 3) float32, NaN if not found."""
        import cv2

        from mvcap.detector import HandDetector, select_hand

        cameras = self.context.rig.cameras
        if self._detectors is None:
            options = {key: self.params[key] for key in ("num_hands", "min_detection_confidence",
                                                         "min_presence_confidence", "min_tracking_confidence")}
            self._detectors = [HandDetector(self.params["model"], mode="video", **options) for _ in cameras]
        record = np.full((len(cameras), 21, 3), np.nan, dtype=np.float32)
        predicted = self._last_points if self._age <= self.params["lost_after"] else None
        for c, (camera, detector) in enumerate(zip(cameras, self._detectors, strict=True)):
            if images[c] is None:
                continue
            data, _ = images[c]
            self._images += 1
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise MvcapError(f"/{camera.name}/image at {int(times_ns[c])} ns: the image cannot be decoded")
            begin = time.perf_counter()
            detections = detector.detect(image, int(times_ns[c]) // 1_000_000)
            self.detection_seconds += time.perf_counter() - begin
            projected = None if predicted is None else camera.project(predicted)
            choice = select_hand(detections, self.params["hand"], projected, self.params["max_distance_px"])
            if choice is not None:
                self._found += 1
                record[c, :, :2], record[c, :, 2] = detections.points[choice], detections.scores[choice]
        self._update_prediction(record[..., :2])
        return record

    def _update_prediction(self, points: np.ndarray) -> None:
        normalized = np.stack([camera.undistort_points(points[c].astype(np.float64))
                               for c, camera in enumerate(self.context.rig.cameras)], axis=1)  # (21, C, 2)
        triangulated = triangulate_dlt(self._projections, normalized)
        if np.count_nonzero(np.isfinite(triangulated[:, 0])) >= 6:
            self._last_points, self._age = triangulated, 1
        else:
            self._age += 1

    def finish(self) -> None:
        for detector in self._detectors or []:
            detector.close()
        if self._scratch is not None:
            self._scratch.close()
            self._scratch = None

    def summary(self) -> dict[str, Any]:
        return {"frames": int(self._done.sum()), "hand found (camera images)": f"{self._found}/{self._images}",
                "detection images/s": round(self._images / self.detection_seconds, 1) if self.detection_seconds
                else None}


class UndistortStage(Stage):
    """Pixels of the distorted image -> undistorted normalised coordinates, per camera."""

    slot, method = "undistort", "newton"
    reads = (DETECTIONS.topic,)
    writes = (NORMALIZED,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        detections = inputs[DETECTIONS.topic]
        pixels = detections["points"]
        normalized = np.stack(
            [camera.undistort_points(pixels[:, c]) for c, camera in enumerate(self.context.rig.cameras)], axis=1
        )
        return {NORMALIZED.topic: _frame_header(detections) | {"points": normalized}}


# --------------------------------------------------------------------------------------------------
# triangulate


class _TriangulateStage(Stage):
    """What both triangulation methods share: the count of keypoints left untriangulated."""

    slot = "triangulate"
    writes = (POINTS3D,)
    _keypoints = 0
    _untriangulated = 0

    def summary(self) -> dict[str, Any]:
        return {"keypoints": self._keypoints, "untriangulated (fewer than min_views views)": self._untriangulated}

    def _count(self, points: np.ndarray) -> None:
        self._keypoints += points.shape[0] * points.shape[1]
        self._untriangulated += int(np.count_nonzero(~np.isfinite(points[..., 0])))


class DltTriangulateStage(_TriangulateStage):
    """Linear (DLT) triangulation over all views of every keypoint, the least-squares baseline."""

    method = "dlt"
    defaults: ClassVar[dict[str, Any]] = {"min_views": 2}
    reads = (NORMALIZED.topic, DETECTIONS.topic)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        normalized = inputs[NORMALIZED.topic]["points"]  # (B, C, 21, 2)
        pixels = inputs[DETECTIONS.topic]["points"]
        rig = self.context.rig
        extrinsics = extrinsic_matrices(rig)
        per_point = np.swapaxes(normalized, 1, 2)  # (B, 21, C, 2)
        valid = np.all(np.isfinite(per_point), axis=-1)
        n_views = valid.sum(axis=-1)
        points = triangulate_dlt(extrinsics, per_point, valid)
        points[n_views < max(2, self.params["min_views"])] = np.nan
        errors = reprojection_errors(rig, points, np.swapaxes(pixels, 1, 2))
        self._count(points)
        return {POINTS3D.topic: _frame_header(inputs[NORMALIZED.topic]) | {
            "points": points,
            "n_views": np.where(np.isfinite(points[..., 0]), n_views, 0),
            "reprojection_error_px": errors,
            "inlier_views": valid & np.isfinite(points[..., :1]),
            "covariance": np.full(points.shape + (3,), np.nan),
        }}


class RobustTriangulateStage(_TriangulateStage):
    """Outlier-proof triangulation: best-supported camera pair per point, refit on the consistent views.

    See :func:`mvcap.triangulation.triangulate_robust`; detection scores weight the refit.
    """

    method = "robust"
    defaults: ClassVar[dict[str, Any]] = {
        "threshold_px": None, "noise_px": 1.0, "min_views": 2, "max_pairs": 28, "refine": True,
    }
    reads = (DETECTIONS.topic,)

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        from mvcap.triangulation import triangulate_robust

        detections = inputs[DETECTIONS.topic]
        pixels = np.swapaxes(detections["points"], 1, 2)  # (B, 21, C, 2)
        scores = np.swapaxes(detections["scores"], 1, 2)
        result = triangulate_robust(
            self.context.rig, pixels, scores, threshold_px=self.params["threshold_px"],
            noise_px=self.params["noise_px"], min_views=self.params["min_views"],
            max_pairs=self.params["max_pairs"], refine=self.params["refine"], seed=self.context.seed,
        )
        self._count(result.points)
        return {POINTS3D.topic: _frame_header(detections) | {
            "points": result.points,
            "n_views": result.n_views,
            "reprojection_error_px": result.reprojection_error_px,
            "inlier_views": result.inliers,
            "covariance": result.covariance,
        }}


# --------------------------------------------------------------------------------------------------
# hand_model


# Segments measured for the subject's model: (from, to) keypoints of each finger's three segments.
_SEGMENTS = np.stack([FINGER_KEYPOINTS[:, :-1], FINGER_KEYPOINTS[:, 1:]], axis=-1)  # (5, 3, 2)
_HISTOGRAM_BIN_M = 1e-4  # 0.1 mm
_HISTOGRAM_MAX_M = 0.3


class MedianHandModelStage(Stage):
    """Subject hand model: the median of each triangulated segment length over the whole session.

    Lengths are accumulated in 0.1 mm histograms (bounded memory for any session length); the median of
    the wrist-to-MCP distances relative to the generic model scales the palm. A segment measured in
    fewer than ``min_samples`` frames keeps the generic length scaled like the palm.
    """

    slot, method = "hand_model", "median"
    defaults: ClassVar[dict[str, Any]] = {"side": "right", "min_samples": 10, "couple_dip": True}
    reads = (POINTS3D.topic,)
    writes = (HAND_MODEL,)
    session_wide = True

    def __init__(self, params: Mapping[str, Any], context: StageContext) -> None:
        super().__init__(params, context)
        if self.params["side"] not in ("right", "left"):
            raise ParameterError(f"hand_model.side must be 'right' or 'left', got {self.params['side']!r}")
        n_bins = round(_HISTOGRAM_MAX_M / _HISTOGRAM_BIN_M)
        self._segments = np.zeros((5, 3, n_bins), dtype=np.int64)
        self._palm = np.zeros((5, n_bins), dtype=np.int64)  # wrist -> thumb_cmc, index..pinky MCP
        self._emitted = False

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


def _histogram_medians(histograms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    counts = histograms.sum(axis=-1)
    cumulative = np.cumsum(histograms, axis=-1)
    median_bin = np.argmax(cumulative >= (counts[..., None] + 1) / 2, axis=-1)
    return (median_bin + 0.5) * _HISTOGRAM_BIN_M, counts


class DefaultHandModelStage(MedianHandModelStage):
    """The generic adult model, scaled by ``scale`` (no measurement)."""

    method = "default"
    defaults: ClassVar[dict[str, Any]] = {"side": "right", "scale": 1.0, "couple_dip": True}
    session_wide = False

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


# --------------------------------------------------------------------------------------------------
# pose and ik: the operators G(theta) and L(R, T)


class OperatorStage(Stage):
    """A stage that ``solve`` calls per frame and iteration; the runner logs its results under its slot."""

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        return {}  # its work happens inside solve


class LsPoseStage(OperatorStage):
    """G(theta), least squares: closed-form rigid fit of the model keypoints FK(theta) to the observed.

    With the robust (truncated) e, G refits on the keypoints within the truncation radius of the current pose,
    which never increases e, until that inlier set stops changing (at most ``refits`` times). A second
    candidate starts from the fit to every observed keypoint, which reaches the right pose when the hand moved
    farther than the radius since the last frame; G returns the candidate with the lower e.
    """

    slot, method = "pose", "ls"
    defaults: ClassVar[dict[str, Any]] = {"refits": 3}
    reads = (POINTS3D.topic, HAND_MODEL.topic)
    writes = (PALM_POSE,)

    def fit(self, problem: FitProblem, angles: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
            seed: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose (R (3, 3), T (3,)) for the angles (20,), starting from the current pose."""
        keypoints = problem.keypoints(angles)
        best = self._refit(problem, keypoints, rotation, translation)
        if problem.radius is not None and not np.array_equal(problem.inliers(rotation, translation, keypoints),
                                                             problem.weights):
            # Some keypoint is beyond the radius at the start (else the refit above began with this very fit).
            best = self._better(problem, keypoints, best, fit_rigid(keypoints, problem.observed, problem.weights))
        return best

    def _better(self, problem: FitProblem, keypoints: np.ndarray, best: tuple[np.ndarray, np.ndarray],
                start: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The better by e of ``best`` and the refit from ``start``, poses (R (3, 3), T (3,))."""
        if not np.all(np.isfinite(start[0])):
            return best
        candidate = self._refit(problem, keypoints, *start)
        better = problem.pose_error(*candidate, keypoints) < problem.pose_error(*best, keypoints)
        return candidate if better else best

    def _refit(self, problem: FitProblem, keypoints: np.ndarray, rotation: np.ndarray, translation: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        error = problem.pose_error(rotation, translation, keypoints)
        weights = problem.inliers(rotation, translation, keypoints)
        for _ in range(self.params["refits"] if problem.radius is not None else 1):
            new_rotation, new_translation = fit_rigid(keypoints, problem.observed, weights)
            new_error = problem.pose_error(new_rotation, new_translation, keypoints)
            if not new_error <= error:  # also NaN: fewer than 3 inliers
                break
            rotation, translation, error = new_rotation, new_translation, new_error
            new_weights = problem.inliers(rotation, translation, keypoints)
            if np.array_equal(new_weights, weights):
                break
            weights = new_weights
        return rotation, translation


class LmsPoseStage(LsPoseStage):
    """G(theta), the paper's Least Median of Squares: the pose of the best minimal subset, outliers out, LS refit.

    The model points are FK(theta): the palm keypoints and the finger keypoints the current joint angles
    predict, so finger points that no longer fit an out-of-date model become outliers rather than tilting the
    palm (Wu & Huang 1999, Sec. 3.2; :func:`mvcap.pose.lms_rigid`). The LMS pose, refitted on the keypoints
    within the truncation radius, competes with the least-squares candidates: G returns the one with the lower
    e, so a least-median consensus on the wrong points (most fingers out of date) cannot replace a better pose.
    LMS is drawn only when the least-squares candidate leaves some observed keypoint outside the radius.
    """

    method = "lms"
    defaults: ClassVar[dict[str, Any]] = {"n_subsets": None, "outlier_fraction": 0.5, "confidence": 0.99,
                                          "cutoff": 2.5, "refits": 3}

    def fit(self, problem: FitProblem, angles: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
            seed: int) -> tuple[np.ndarray, np.ndarray]:
        best = super().fit(problem, angles, rotation, translation, seed)
        keypoints = problem.keypoints(angles)
        if np.array_equal(problem.inliers(*best, keypoints), problem.weights):
            # Every observed keypoint is within the radius: no outliers for LMS to find, and the least-squares
            # pose is already the minimum of e for these angles (e is the plain LS error around it).
            return best
        options = {key: value for key, value in self.params.items() if key != "refits"}
        lms = lms_rigid(keypoints, problem.observed, problem.weights, seed=seed, **options)
        return self._better(problem, keypoints, best, (lms.rotation, lms.translation))


class LmIkStage(OperatorStage):
    """L(R, T), gradient baseline: bounded Levenberg-Marquardt-style least squares from the current angles.

    With the robust e it fits the keypoints within the truncation radius at the start (which never increases e).
    """

    slot, method = "ik", "lm"
    defaults: ClassVar[dict[str, Any]] = {"max_nfev": 100, "fingertips_only": False}
    reads = (POINTS3D.topic, HAND_MODEL.topic)
    writes = (JOINTS,)

    def solve(self, problem: FitProblem, rotation: np.ndarray, translation: np.ndarray, angles: np.ndarray,
              seeds: np.ndarray, seed: int) -> np.ndarray:
        """Joint angles (20,) for the fixed pose, from ``angles`` (20,); ``seeds`` (S, 20) are other starts."""
        return self._polish(problem, rotation, translation, angles)

    def _polish(self, problem: FitProblem, rotation: np.ndarray, translation: np.ndarray, angles: np.ndarray
                ) -> np.ndarray:
        # Two candidates, as in G: the fit to the keypoints within the radius, and (robust e only) the fit to every
        # observed keypoint, which catches fingers that moved farther than the radius since the last frame.
        inliers = problem.inliers(rotation, translation, problem.keypoints(angles))
        best = self._fit(problem, rotation, translation, angles, inliers)
        if problem.radius is not None:
            candidate = self._fit(problem, rotation, translation, angles, problem.weights)
            if problem.error(rotation, translation, candidate) < problem.error(rotation, translation, best):
                best = candidate
        return best

    def _fit(self, problem: FitProblem, rotation: np.ndarray, translation: np.ndarray, angles: np.ndarray,
             weights: np.ndarray) -> np.ndarray:
        return ik_lm(problem.model, rotation, translation, problem.observed, weights, problem.model.free(angles),
                     prior_mean=problem.prior_mean, prior_weights=problem.prior_weights,
                     max_nfev=self.params["max_nfev"]).angles


class GaIkStage(LmIkStage):
    """L(R, T), the paper's genetic algorithm per finger (Gray-coded angles, elitism), seeded with theta(t-1).

    See :func:`mvcap.ik_ga.ik_ga`. Its fitness is each finger's share of the frame's e, robust terms and prior
    included, so the GA minimises the same e as G.
    """

    method = "ga"
    defaults: ClassVar[dict[str, Any]] = {
        "bits": 8, "population": 32, "generations": 40, "patience": 8, "elite": 2, "crossover_rate": 0.9,
        "mutation_rate": None, "fingertips_only": False,
    }

    def solve(self, problem: FitProblem, rotation: np.ndarray, translation: np.ndarray, angles: np.ndarray,
              seeds: np.ndarray, seed: int) -> np.ndarray:
        options = {key: value for key, value in self.params.items() if key in _GA_OPTIONS}
        result = ik_ga(problem.model, rotation, translation, problem.observed, problem.weights,
                       np.vstack([angles[None], seeds]), radius=problem.radius, prior_mean=problem.prior_mean,
                       prior_weights=problem.prior_weights, seed=seed, **options)
        return result.angles


_GA_OPTIONS = ("bits", "population", "generations", "patience", "elite", "crossover_rate", "mutation_rate")


class GaLmIkStage(GaIkStage):
    """L(R, T): the genetic algorithm's answer polished by the gradient method (off the GA's angle grid)."""

    method = "ga+lm"
    defaults: ClassVar[dict[str, Any]] = GaIkStage.defaults | {"max_nfev": 100}

    def solve(self, problem: FitProblem, rotation: np.ndarray, translation: np.ndarray, angles: np.ndarray,
              seeds: np.ndarray, seed: int) -> np.ndarray:
        coarse = super().solve(problem, rotation, translation, angles, seeds, seed)
        if not problem.error(rotation, translation, coarse) <= problem.error(rotation, translation, angles):
            coarse = angles
        return self._polish(problem, rotation, translation, coarse)


# --------------------------------------------------------------------------------------------------
# solve


@dataclass
class FrameSolution:
    """One frame's result of :class:`AlternatingSolveStage`."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    angles: np.ndarray  # (20,)
    inliers: np.ndarray  # (21,) weights of the keypoints within the radius at the solution
    unobserved: np.ndarray  # (20,) bool: joints held at theta(t-1) by the prior
    errors: list[float]  # e^0, then after each step
    iterations: int
    converged: bool


class AlternatingSolveStage(Stage):
    """The two-step iteration per frame: R, T = G(theta); theta = L(R, T); until e stops decreasing.

    e(R, T, theta) (:mod:`mvcap.objective`) is the sum over the observed keypoints of the truncated squared 3D
    distance between the model keypoint FK(theta) placed at (R, T) and the triangulated one (truncation radius
    ``robust_radius_mm``; null gives the plain least-squares e), plus a prior holding joints that no observed
    keypoint constrains at theta(t-1). It is fixed for the frame, and both operators minimise it. A step is
    kept only if it does not increase e, so e^0 >= e^1 >= ... holds on every frame (the paper's convergence
    theorem). The start, the L-first rule, the stopping threshold (a round lowering e by less than
    n (tolerance_mm)^2) and the restart from a fresh start are described in docs/solve.md.
    """

    slot, method = "solve", "alternate"
    defaults: ClassVar[dict[str, Any]] = {
        "max_iterations": 15, "tolerance_mm": 0.2, "robust_radius_mm": 10.0, "prior_weight": 1e-4,
        "min_palm_points": 3, "restart_after_unsolved": True, "restart_outliers": 3,
    }
    reads = (POINTS3D.topic, HAND_MODEL.topic)
    writes = (STATE, ITERATIONS, PALM_POSE, JOINTS)

    def __init__(self, params: Mapping[str, Any], context: StageContext, pose: LsPoseStage, ik: LmIkStage) -> None:
        super().__init__(params, context)
        self.pose, self.ik = pose, ik
        self._history: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # solutions of t-2, t-1
        self._counts = {"frames": 0, "unsolved": 0, "converged": 0, "iterations": 0, "partial": 0}

    def summary(self) -> dict[str, Any]:
        solved = self._counts["frames"] - self._counts["unsolved"]
        return {"frames": self._counts["frames"], "unsolved": self._counts["unsolved"],
                "converged (by the threshold, not the cap)": self._counts["converged"],
                "mean iterations": round(self._counts["iterations"] / solved, 3) if solved else None,
                "partial (joints held at t-1)": self._counts["partial"]}

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        points = inputs[POINTS3D.topic]
        model = self.context.hand
        if model is None:
            model = hand_model_from_batch(inputs[HAND_MODEL.topic])
            self.context.hand = model
        n = len(points["frame"])
        state = _frame_header(points) | {
            "solved": np.zeros(n, bool), "rotation": np.full((n, 4), np.nan), "translation": np.full((n, 3), np.nan),
            "angles": np.full((n, N_JOINTS), np.nan), "keypoints": np.full((n, 21, 3), np.nan),
            "error": np.full(n, np.nan), "n_inliers": np.zeros(n, np.int64), "partial": np.zeros(n, bool),
        }
        width = 2 * self.params["max_iterations"] + 2
        iterations = _frame_header(points) | {
            "errors": np.full((n, width), np.nan), "iterations": np.zeros(n, np.int64), "converged": np.zeros(n, bool),
        }
        pose = _frame_header(points) | {
            "rotation": np.full((n, 4), np.nan), "translation": np.full((n, 3), np.nan),
            "inliers": np.zeros((n, 21), bool), "residual_mm": np.full((n, 21), np.nan),
        }
        joints = _frame_header(points) | {"angles": np.full((n, N_JOINTS), np.nan),
                                          "unobserved": np.zeros((n, N_JOINTS), bool)}
        for i in range(n):
            result = self._solve_frame(model, points["points"][i], int(points["frame"][i]))
            self._counts["frames"] += 1
            if result is None:
                self._counts["unsolved"] += 1
                continue
            self._counts["converged"] += int(result.converged)
            self._counts["iterations"] += result.iterations
            self._counts["partial"] += int(result.unobserved.any())
            keypoints = forward_kinematics(model, result.angles, result.rotation, result.translation)
            quaternion = matrix_to_quaternion(result.rotation)
            state["solved"][i] = True
            state["rotation"][i], state["translation"][i] = quaternion, result.translation
            state["angles"][i], state["keypoints"][i], state["error"][i] = result.angles, keypoints, result.errors[-1]
            state["n_inliers"][i] = int(np.count_nonzero(result.inliers))
            state["partial"][i] = result.unobserved.any()
            iterations["errors"][i, : len(result.errors)] = result.errors
            iterations["iterations"][i], iterations["converged"][i] = result.iterations, result.converged
            pose["rotation"][i], pose["translation"][i] = quaternion, result.translation
            pose["inliers"][i] = result.inliers > 0
            pose["residual_mm"][i] = np.linalg.norm(keypoints - points["points"][i], axis=-1) * 1e3
            joints["angles"][i], joints["unobserved"][i] = result.angles, result.unobserved
        return {STATE.topic: state, ITERATIONS.topic: iterations, PALM_POSE.topic: pose, JOINTS.topic: joints}

    def _problem(self, model: HandModel, observed: np.ndarray) -> tuple[FitProblem, np.ndarray]:
        weights = np.isfinite(observed[:, 0]).astype(np.float64)
        if self.ik.params["fingertips_only"]:
            # The paper's multi-camera variant: only the end-effectors (and the palm) enter e, in both steps.
            weights[np.setdiff1d(FINGER_KEYPOINTS[:, 1:3], PALM_KEYPOINTS)] = 0.0
        radius = self.params["robust_radius_mm"]
        unobserved = unobserved_joints(weights)
        prior_mean = prior_weights = None
        if self._history and unobserved.any():
            prior_mean, prior_weights = self._history[-1][2], self.params["prior_weight"] * unobserved
        problem = FitProblem(model, observed, weights, None if radius is None else radius * 1e-3,
                             prior_mean, prior_weights)
        return problem, unobserved

    def _solve_frame(self, model: HandModel, observed: np.ndarray, frame: int) -> FrameSolution | None:
        problem, unobserved = self._problem(model, observed)
        palm_weights = problem.weights[PALM_KEYPOINTS]
        if np.count_nonzero(palm_weights) < self.params["min_palm_points"]:
            log.warning("frame %d not solved: %d of 6 palm keypoints triangulated (need %d)", frame,
                        int(np.count_nonzero(palm_weights)), self.params["min_palm_points"])
            if self.params["restart_after_unsolved"]:
                self._history.clear()
            return None
        # One seed per step, from the run's seed and the frame number: replaying one frame reproduces it.
        steps = 2 * self.params["max_iterations"] + 1
        step_seeds = np.random.SeedSequence([self.context.seed, frame]).generate_state(2 * steps)
        previous_angles = self._history[-1][2] if self._history else np.zeros(N_JOINTS)
        if self._history:
            start = self._start(problem)
            result = self._iterate(problem, start, self._fingers_out_of_date(problem, *start), step_seeds[:steps])
        else:
            result = None
        if result is None or self._needs_restart(problem, result):
            # A fresh start: the palm from the palm keypoints alone (LMS over their triples), the fingers by L
            # first. It catches a frame whose start from t-1 leads into a wrong basin (many outliers left).
            palm = lms_rigid(model.palm_points, observed[PALM_KEYPOINTS], palm_weights,
                             seed=int(step_seeds[steps]), outlier_fraction=0.34)
            if np.all(np.isfinite(palm.rotation)):
                fresh = self._iterate(problem, (palm.rotation, palm.translation, previous_angles), True,
                                      step_seeds[steps:])
                if result is None or fresh.errors[-1] < result.errors[-1]:
                    result = fresh
        if result is None:
            log.warning("frame %d not solved: palm keypoints are degenerate (collinear)", frame)
            return None
        self._history = [*self._history[-1:], (result.rotation, result.translation, result.angles)]
        result.unobserved = unobserved & (problem.prior_weights is not None)
        return result

    def _needs_restart(self, problem: FitProblem, result: FrameSolution) -> bool:
        limit = self.params["restart_outliers"]
        return limit is not None and problem.n_used - int(np.count_nonzero(result.inliers)) >= limit

    def _iterate(self, problem: FitProblem, start: tuple[np.ndarray, np.ndarray, np.ndarray], ik_first: bool,
                 step_seeds: np.ndarray) -> FrameSolution:
        """The two-step iteration from a start state (R, T, angles); ``ik_first`` begins with an L step."""
        rotation, translation, angles = start
        seeds = self._history[-1][2][None] if self._history else np.zeros((0, N_JOINTS))  # theta(t-1)
        error = problem.error(rotation, translation, angles)
        errors = [error]
        threshold = problem.n_used * (self.params["tolerance_mm"] * 1e-3) ** 2

        def ik_step(step: int) -> None:
            nonlocal angles, error
            candidate_angles = self.ik.solve(problem, rotation, translation, angles, seeds, int(step_seeds[step]))
            candidate = problem.error(rotation, translation, candidate_angles)
            if candidate <= error:
                angles, error = candidate_angles, candidate
            errors.append(error)

        if ik_first:
            ik_step(0)
        converged = False
        rounds = 0
        for rounds in range(1, self.params["max_iterations"] + 1):
            round_start = error
            candidate_rotation, candidate_translation = self.pose.fit(problem, angles, rotation, translation,
                                                                      int(step_seeds[2 * rounds - 1]))
            candidate = problem.error(candidate_rotation, candidate_translation, angles)
            if candidate <= error:
                rotation, translation, error = candidate_rotation, candidate_translation, candidate
            errors.append(error)
            ik_step(2 * rounds)
            if round_start - error <= threshold:
                converged = True
                break
        inliers = problem.inliers(rotation, translation, problem.keypoints(angles))
        return FrameSolution(rotation, translation, angles, inliers, np.zeros(N_JOINTS, bool), errors, rounds,
                             converged)

    @staticmethod
    def _fingers_out_of_date(problem: FitProblem, rotation: np.ndarray, translation: np.ndarray, angles: np.ndarray
                             ) -> bool:
        """The palm keypoints fit the start but some finger keypoint does not: the frame then begins with L.

        G on out-of-date fingers can prefer a wrong palm: with most finger keypoints beyond the radius, a tilted
        palm that brings one more keypoint within it lowers the truncated e (the paper's hard case).
        """
        if problem.radius is None:
            return False
        outside = (problem.weights > 0) & (problem.inliers(rotation, translation, problem.keypoints(angles)) == 0)
        return not outside[PALM_KEYPOINTS].any() and outside.any()

    def _start(self, problem: FitProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The start of frame t: the solution of t-1, or its constant-velocity extrapolation if that fits better."""
        previous = self._history[-1]
        if len(self._history) < 2:
            return previous
        (rotation_0, translation_0, angles_0), (rotation_1, translation_1, angles_1) = self._history
        angles = clip_to_limits(2 * angles_1 - angles_0)
        if problem.model.couple_dip:
            angles = problem.model.expand(problem.model.free(angles))
        predicted = (rotation_1 @ rotation_0.T @ rotation_1, 2 * translation_1 - translation_0, angles)
        return predicted if problem.error(*predicted) < problem.error(*previous) else previous


# --------------------------------------------------------------------------------------------------
# export


def csv_header() -> list[str]:
    columns = ["frame", "timestamp_ns", "palm_qx", "palm_qy", "palm_qz", "palm_qw", "palm_tx", "palm_ty", "palm_tz"]
    columns += [f"{name}_deg" for name in JOINT_NAMES]
    columns += [f"{name}_{axis}" for name in KEYPOINT_NAMES for axis in "xyz"]
    return [*columns, "reproj_err_px", "n_inliers"]


class CsvExportStage(Stage):
    """``hand.csv``: one row per frame (empty cells where the frame was not solved)."""

    slot, method = "export", "csv"
    defaults: ClassVar[dict[str, Any]] = {"filename": "hand.csv"}
    reads = (STATE.topic, DETECTIONS.topic)
    writes = ()

    def __init__(self, params: Mapping[str, Any], context: StageContext) -> None:
        super().__init__(params, context)
        self._buffer = io.StringIO()
        self._writer = csv.writer(self._buffer, lineterminator="\n")
        self._writer.writerow(csv_header())
        self._file: io.TextIOBase | None = None

    @property
    def path(self) -> Path:
        assert self.context.run_dir is not None
        return self.context.run_dir / self.params["filename"]

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        state = inputs[STATE.topic]
        errors = reprojection_rms(self.context.rig, state["keypoints"], inputs[DETECTIONS.topic]["points"])
        for i, frame in enumerate(state["frame"]):
            row: list[object] = [int(frame), int(state["timestamp_ns"][i])]
            if state["solved"][i]:
                numbers = np.concatenate([state["rotation"][i], state["translation"][i],
                                          np.rad2deg(state["angles"][i]), state["keypoints"][i].ravel(), [errors[i]]])
                row += [repr(float(v)) if np.isfinite(v) else "" for v in numbers]
                row.append(int(state["n_inliers"][i]))
            else:
                row += [""] * (len(csv_header()) - 2)
            self._writer.writerow(row)
        if self._file is None:
            self._file = self.path.open("w", encoding="utf-8", newline="")
        self._file.write(self._buffer.getvalue())
        self._buffer.seek(0)
        self._buffer.truncate()
        return {}

    def finish(self) -> None:
        if self._file is None:
            self._file = self.path.open("w", encoding="utf-8", newline="")
            self._file.write(self._buffer.getvalue())
        self._file.close()


def reprojection_rms(rig: Rig, keypoints: np.ndarray, detections: np.ndarray) -> np.ndarray:
    """Median reprojection error (px) of fitted keypoints (B, 21, 3) against detections (B, C, 21, 2): (B,)."""
    projected = rig.project(keypoints)  # (C, B, 21, 2)
    distances = np.linalg.norm(np.moveaxis(projected, 0, 1) - detections, axis=-1)  # (B, C, 21)
    flat = distances.reshape(len(distances), -1)
    with np.errstate(all="ignore"):
        out = np.full(len(flat), np.nan)
        has = np.isfinite(flat).any(axis=1)
        out[has] = np.nanmedian(flat[has], axis=1)
    return out


# --------------------------------------------------------------------------------------------------
# Registry

STAGE_CLASSES: dict[tuple[str, str], type[Stage]] = {
    (cls.slot, cls.method): cls
    for cls in (
        SyncStage, RecordedKeypointsStage, MediapipeKeypointsStage, UndistortStage, DltTriangulateStage,
        RobustTriangulateStage, MedianHandModelStage, DefaultHandModelStage, LsPoseStage, LmsPoseStage, LmIkStage,
        GaIkStage, GaLmIkStage, AlternatingSolveStage, CsvExportStage,
    )
}
SLOTS: tuple[str, ...] = ("sync", "keypoints2d", "undistort", "triangulate", "hand_model", "pose", "ik", "solve",
                          "export")
TOPICS: dict[str, TopicSpec] = {
    spec.topic: spec for spec in (SYNC_FRAMES, DETECTIONS, NORMALIZED, POINTS3D, HAND_MODEL, PALM_POSE, JOINTS,
                                  STATE, ITERATIONS)
}


def quaternions_to_matrices(quaternions: np.ndarray) -> np.ndarray:
    """(…, 4) quaternions with NaN rows -> (…, 3, 3) rotations with NaN rows."""
    out = np.full(quaternions.shape[:-1] + (3, 3), np.nan)
    ok = np.all(np.isfinite(quaternions), axis=-1)
    out[ok] = quaternion_to_matrix(quaternions[ok])
    return out
