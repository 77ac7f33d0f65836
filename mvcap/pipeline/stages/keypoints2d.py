"""Slot ``keypoints2d``: 2D keypoints per camera, recorded in the session or detected by MediaPipe."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from mvcap.errors import MvcapError, opencv_reason
from mvcap.files import check_image
from mvcap.geometry.triangulation import extrinsic_matrices, triangulate_dlt
from mvcap.pipeline.stages.base import SESSION, Stage, StageContext, frame_header
from mvcap.pipeline.stages.params import Param, choice, integer, number, text
from mvcap.pipeline.topics import Batch, Field, TopicSpec

__all__ = [
    "DETECTIONS",
    "MediapipeKeypointsStage",
    "RecordedKeypointsStage",
]

DETECTIONS = TopicSpec(
    "/keypoints2d/detections", "mvcap.Detections2D",
    "2D keypoints per camera (pixels of the distorted image), null where not detected.",
    (
        Field("points", ("C", 21, 2), "float", "u, v pixels per camera and keypoint", nullable=True),
        Field("scores", ("C", 21), "float", "detection score in (0, 1]", nullable=True),
    ),
    per_camera_names=True,
)


class RecordedKeypointsStage(Stage):
    """2D keypoints as recorded in the session (``/<cam>/keypoints2d``), optionally score-filtered."""

    slot, method = "keypoints2d", "recorded"
    defaults: ClassVar[dict[str, Param]] = {"min_score": number(0.0, 0.0, 1.0)}  # scores are in [0, 1]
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
        return {DETECTIONS.topic: frame_header(frames) | {"points": points, "scores": scores}}


class MediapipeKeypointsStage(Stage):
    """2D keypoints found in the session's images by MediaPipe's hand landmarker (:mod:`mvcap.detection.landmarker`).

    One detector per camera, in MediaPipe's VIDEO mode (it tracks the hand between frames). Of the hands
    found in an image, the tracked one (``hand``) is chosen by :func:`mvcap.detection.landmarker.select_hand`: by its
    distance to the prediction from the previous frame (its triangulated keypoints projected into this camera,
    the paper's "prediction from t-1") while that is at most ``lost_after`` frames old, else by handedness.
    Images are decoded one frame at a time. A pipeline with a first pass (the median hand model) would run
    the detector twice, so each frame's detections (float32, 252 bytes per camera) go to a scratch file in the
    run folder, read back on the second pass and removed at the end: memory stays bounded.
    """

    slot, method = "keypoints2d", "mediapipe"
    defaults: ClassVar[dict[str, Param]] = {
        "hand": choice("right", "right", "left"),
        # Hands the landmarker looks for per image (at least the tracked one); its cost grows with the count.
        "num_hands": integer(2, 1, 16),
        "min_detection_confidence": number(0.5, 0.0, 1.0),  # MediaPipe's thresholds are probabilities
        "min_presence_confidence": number(0.5, 0.0, 1.0),
        "min_tracking_confidence": number(0.5, 0.0, 1.0),
        "max_distance_px": number(80.0, 0.0, 1e6, low_open=True),  # a distance in the image: positive
        "lost_after": integer(5, 0, 1_000_000),  # frames; an int64 frame counter compares with it
        "model": text(None),  # path of the .task model file; null: the fetched one (`mvcap models fetch`)
    }
    reads = (SESSION,)
    writes = (DETECTIONS,)
    reads_images = True

    def __init__(self, params: Mapping[str, Any], context: StageContext,
                 operators: Mapping[str, Stage] | None = None) -> None:
        super().__init__(params, context, operators)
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
        return {DETECTIONS.topic: frame_header(frames) | {"points": points, "scores": scores}}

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

        from mvcap.detection.landmarker import HandDetector, select_hand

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
            where = f"/{camera.name}/image at {int(times_ns[c])} ns"
            # Header checked first: a small file may declare gigapixels (docs/limits.md).
            check_image(data, where, MvcapError, expected_size=camera.image_size)
            try:
                image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if len(data) else None
            except cv2.error as exc:
                raise MvcapError(f"{where}: the image cannot be decoded ({opencv_reason(exc)})") from exc
            if image is None or not image.size:
                raise MvcapError(f"{where}: the image cannot be decoded")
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


