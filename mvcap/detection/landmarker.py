"""2D hand keypoints from camera images with MediaPipe's hand landmarker, and the choice of the tracked hand.

:class:`HandDetector` runs MediaPipe's ``HandLandmarker`` (palm detector + 21-keypoint landmark network, the
``hand_landmarker.task`` that ``mvcap models fetch`` builds, see :mod:`mvcap.detection.models`) on BGR images and
returns :class:`Detections` in pixels. :func:`select_hand` picks the detection of the hand being tracked, by handedness
and, when the previous solution is known, by its distance to that solution's projection.

MediaPipe (the ``mediapipe`` extra, docs/detector.md) is imported only when a :class:`HandDetector` is made,
so this module, :func:`select_hand` and :class:`Detections` work without it.

Keypoints follow MediaPipe's order, which is :data:`mvcap.hand.model.KEYPOINT_NAMES`.
"""

from __future__ import annotations

import atexit
import logging
import weakref
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType, TracebackType
from typing import Any, Literal

import cv2
import numpy as np

from mvcap.detection.models import hand_model_path, verify_hand_model
from mvcap.errors import MvcapError

__all__ = [
    "DEFAULT_MAX_DISTANCE_PX",
    "HANDEDNESS_LABELS",
    "N_KEYPOINTS",
    "Detections",
    "DetectorError",
    "HandDetector",
    "MediapipeMissingError",
    "keypoint_distances",
    "select_hand",
]

log = logging.getLogger("mvcap.detection.landmarker")

N_KEYPOINTS = 21
#: MediaPipe's handedness labels, which name the subject's hand in an unmirrored image (docs/detector.md).
HANDEDNESS_LABELS = ("Left", "Right")
#: Gate of :func:`select_hand`: mean keypoint distance to the prediction beyond which a detection is rejected.
#: On the 720x720, 30 fps handpose3d videos the hand's keypoints moved at most 54 px between frames (99th
#: percentile 36 px) and a hand spans 120-200 px, so 80 px keeps the tracked hand through fast motion while a
#: second hand lies farther away unless the two touch.
DEFAULT_MAX_DISTANCE_PX = 80.0

MEDIAPIPE_INSTALL_HINT = "pip install 'mvcap[mediapipe]' && pip install --no-deps mediapipe==1.2.3 (docs/detector.md)"


# MediaPipe's own finaliser fails with a TypeError when it runs during interpreter shutdown, after the modules it
# needs are gone; closing the detectors still open at exit avoids that noise.
_OPEN_DETECTORS: weakref.WeakSet[HandDetector] = weakref.WeakSet()


@atexit.register
def _close_open_detectors() -> None:
    for detector in list(_OPEN_DETECTORS):
        detector.close()


class DetectorError(MvcapError, ValueError):
    """Bad input to the detector (image, timestamp, option) or a model MediaPipe cannot load."""


class MediapipeMissingError(DetectorError, ImportError):
    """The optional ``mediapipe`` package is not installed."""


@dataclass(frozen=True)
class Detections:
    """The hands MediaPipe found in one image (M hands, M = 0 .. ``num_hands``).

    Attributes
    ----------
    points : array, shape (M, 21, 2)
        Keypoints in pixels of the image given to the detector (``u`` right, ``v`` down; MediaPipe's
        normalised ``x, y`` times width, height). Keypoints of a partly visible hand may lie outside the image
        (MediaPipe extrapolates them).
    scores : array, shape (M, 21)
        Per-keypoint confidence in [0, 1]: the hand's handedness score for keypoints inside the image, 0 for
        keypoints outside it. MediaPipe 1.2 returns no per-keypoint visibility or presence, and its palm
        detection and hand presence scores serve only as thresholds; the handedness score is the one per-hand
        confidence it reports (docs/detector.md).
    handedness : array of str, shape (M,)
        ``"Left"`` or ``"Right"``: the subject's hand, for an image that is not mirrored.
    handedness_scores : array, shape (M,)
        MediaPipe's probability of that label, in [0.5, 1].
    world_points : array, shape (M, 21, 3)
        MediaPipe's metric 3D estimate of the keypoints in metres, in a frame centred on the hand (not the
        camera's frame).
    image_size : tuple of int
        ``(width, height)`` of the image.
    """

    points: np.ndarray
    scores: np.ndarray
    handedness: np.ndarray
    handedness_scores: np.ndarray
    world_points: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        count = np.shape(self.points)[0] if np.ndim(self.points) == 3 else -1
        shapes = {
            "points": (np.shape(self.points), (count, N_KEYPOINTS, 2)),
            "scores": (np.shape(self.scores), (count, N_KEYPOINTS)),
            "handedness": (np.shape(self.handedness), (count,)),
            "handedness_scores": (np.shape(self.handedness_scores), (count,)),
            "world_points": (np.shape(self.world_points), (count, N_KEYPOINTS, 3)),
        }
        for name, (shape, expected) in shapes.items():
            if count < 0 or shape != expected:
                raise ValueError(f"Detections.{name} must have shape {expected}, got {shape}")
        unknown = set(np.asarray(self.handedness).tolist()) - set(HANDEDNESS_LABELS)
        if unknown:
            raise ValueError(f"Detections.handedness must be 'Left' or 'Right', got {sorted(unknown)}")

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @classmethod
    def empty(cls, image_size: tuple[int, int]) -> Detections:
        """No hand in an image of ``image_size`` (width, height)."""
        return cls(
            points=np.zeros((0, N_KEYPOINTS, 2)),
            scores=np.zeros((0, N_KEYPOINTS)),
            handedness=np.zeros(0, dtype="<U5"),
            handedness_scores=np.zeros(0),
            world_points=np.zeros((0, N_KEYPOINTS, 3)),
            image_size=image_size,
        )


def _import_mediapipe() -> ModuleType:
    try:
        import mediapipe
        from mediapipe.tasks.python import vision  # noqa: F401  (fails when a dependency is missing)
    except ImportError as exc:
        raise MediapipeMissingError(f"mediapipe is not installed ({exc}): {MEDIAPIPE_INSTALL_HINT}") from exc
    return mediapipe


class HandDetector:
    """MediaPipe's hand landmarker on BGR images, as a context manager.

    Parameters
    ----------
    model_path : path, optional
        ``hand_landmarker.task``; by default :func:`mvcap.detection.models.hand_model_path` (the fetched model). The
        file is checked against the recorded network hashes before it is loaded.
    mode : {"video", "image"}
        ``"video"`` (default) tracks hands between calls: a tracked hand's region comes from its keypoints
        in the previous frame, and the palm detector runs only while fewer than ``num_hands`` hands are
        tracked. It needs one detector per camera, consecutive frames (after a gap of many frames a stale
        region can lose the hand for a frame) and strictly increasing timestamps. ``"image"`` detects every
        image afresh. On the handpose3d stereo videos (2 x 378 frames, 720x720) video mode triangulated
        with a lower reprojection error (per-frame RMS median 2.8 against 3.3 px, 90th percentile 5.6
        against 6.2 px) and flipped the handedness label on 4 instead of 14 frames (docs/detector.md).
    num_hands : int
        Most hands reported per image (1 or more; 2 for a person's two hands). In video mode with one hand
        in view, ``num_hands=1`` halves the time per image (the palm detector stops running once the hand
        is tracked: 79 against 39 images/s on one core) but then never looks for a second hand while it
        tracks one, so a wrong first pick stays until that hand is lost.
    min_detection_confidence : float
        Palm detector score a new hand needs, in [0, 1].
    min_presence_confidence : float
        Landmark network's hand presence score below which a hand is dropped (and, in video mode, the palm
        detector runs again), in [0, 1].
    min_tracking_confidence : float
        Video mode: overlap a tracked hand needs with the previous frame's to stay the same hand, in [0, 1].

    Raises
    ------
    MediapipeMissingError
        ``mediapipe`` is not installed.
    mvcap.detection.models.ModelError
        The model file is missing or not the recorded one.
    DetectorError
        An option is out of range, or MediaPipe cannot load the model.
    """

    def __init__(
        self,
        model_path: str | Path | None = None,
        *,
        mode: Literal["video", "image"] = "video",
        num_hands: int = 2,
        min_detection_confidence: float = 0.5,
        min_presence_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
    ) -> None:
        if mode not in ("video", "image"):
            raise DetectorError(f"detector mode must be 'video' or 'image', got {mode!r}")
        if isinstance(num_hands, bool) or not isinstance(num_hands, int | np.integer) or num_hands < 1:
            raise DetectorError(f"num_hands must be a positive integer, got {num_hands!r}")
        confidences = {
            "min_detection_confidence": min_detection_confidence,
            "min_presence_confidence": min_presence_confidence,
            "min_tracking_confidence": min_tracking_confidence,
        }
        for name, value in confidences.items():
            if not isinstance(value, int | float | np.floating) or not 0.0 <= float(value) <= 1.0:
                raise DetectorError(f"{name} must be a number in [0, 1], got {value!r}")
        mediapipe = _import_mediapipe()
        path = Path(model_path) if model_path is not None else hand_model_path()
        verify_hand_model(path)
        from mediapipe.tasks.python import BaseOptions, vision

        options = vision.HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(path)),
            running_mode=vision.RunningMode.VIDEO if mode == "video" else vision.RunningMode.IMAGE,
            num_hands=int(num_hands),
            min_hand_detection_confidence=float(min_detection_confidence),
            min_hand_presence_confidence=float(min_presence_confidence),
            min_tracking_confidence=float(min_tracking_confidence),
        )
        try:
            self._landmarker: Any = vision.HandLandmarker.create_from_options(options)
        except (RuntimeError, ValueError) as exc:
            raise DetectorError(f"{path}: MediaPipe cannot load the hand model ({_one_line(exc)})") from exc
        self._mediapipe = mediapipe
        self.mode = mode
        self.num_hands = int(num_hands)
        self.model_path = path
        self._last_timestamp_ms: int | None = None
        _OPEN_DETECTORS.add(self)

    def __enter__(self) -> HandDetector:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Release MediaPipe's graph; further :meth:`detect` calls fail. Closing twice is harmless."""
        if self._landmarker is not None:
            self._landmarker.close()
            self._landmarker = None
        _OPEN_DETECTORS.discard(self)

    def detect(self, image_bgr: np.ndarray, timestamp_ms: int | None = None) -> Detections:
        """Find up to ``num_hands`` hands and their 21 keypoints in one image.

        Parameters
        ----------
        image_bgr : array of uint8, shape (H, W, 3)
            The camera image in OpenCV's BGR channel order, as recorded (distorted, not mirrored).
        timestamp_ms : int
            Capture time in milliseconds; required in video mode, where it must increase strictly from
            call to call. Ignored in image mode.

        Returns
        -------
        Detections
            The hands found, in MediaPipe's order.

        Raises
        ------
        DetectorError
            The image is not (H, W, 3) uint8, the timestamp is missing or not increasing, or the detector
            is closed.
        """
        if self._landmarker is None:
            raise DetectorError("the hand detector is closed")
        image = np.asarray(image_bgr)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
            raise DetectorError(f"image must be an (H, W, 3) uint8 BGR array, got {image.dtype} {image.shape}")
        height, width = image.shape[:2]
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        mp_image = self._mediapipe.Image(image_format=self._mediapipe.ImageFormat.SRGB, data=rgb)
        if self.mode == "video":
            if timestamp_ms is None or isinstance(timestamp_ms, bool) or not isinstance(timestamp_ms, int | np.integer):
                raise DetectorError(f"video mode needs an integer timestamp_ms, got {timestamp_ms!r}")
            if self._last_timestamp_ms is not None and timestamp_ms <= self._last_timestamp_ms:
                previous = self._last_timestamp_ms
                raise DetectorError(f"timestamp_ms must increase between frames, got {timestamp_ms} after {previous}")
            result = self._landmarker.detect_for_video(mp_image, int(timestamp_ms))
            self._last_timestamp_ms = int(timestamp_ms)
        else:
            result = self._landmarker.detect(mp_image)
        return _detections_from_result(result, (width, height))


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:200] + ("..." if len(text) > 200 else "")


def _detections_from_result(result: Any, image_size: tuple[int, int]) -> Detections:
    """Convert a ``HandLandmarkerResult`` (lists of landmark objects) to arrays."""
    hands = [
        (landmarks, categories[0], world)
        for landmarks, categories, world in zip(
            result.hand_landmarks, result.handedness, result.hand_world_landmarks, strict=True
        )
        if len(landmarks) == N_KEYPOINTS and categories
    ]
    if not hands:
        return Detections.empty(image_size)
    width, height = image_size
    normalised = np.array([[(p.x, p.y) for p in landmarks] for landmarks, _, _ in hands], dtype=np.float64)
    points = normalised * np.array([width, height], dtype=np.float64)
    world_points = np.array([[(p.x, p.y, p.z) for p in world] for _, _, world in hands], dtype=np.float64)
    handedness = np.array([category.category_name for _, category, _ in hands], dtype="<U5")
    handedness_scores = np.array([category.score for _, category, _ in hands], dtype=np.float64)
    inside = np.all((normalised >= 0.0) & (normalised <= 1.0), axis=-1)
    scores = np.where(inside, handedness_scores[:, None], 0.0)
    return Detections(points, scores, handedness, handedness_scores, world_points, image_size)


def keypoint_distances(points: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Mean distance of each hand's keypoints to predicted keypoints, over the keypoints known in both.

    Parameters
    ----------
    points : array, shape (M, 21, 2)
        Detected keypoints in pixels (NaN rows are unknown).
    predicted : array, shape (21, 2)
        Predicted keypoints in pixels (NaN rows are unknown).

    Returns
    -------
    distances : array, shape (M,)
        Mean Euclidean distance in pixels; ``inf`` for a hand sharing no known keypoint with the prediction.
    """
    points = np.asarray(points, dtype=np.float64)
    predicted = np.asarray(predicted, dtype=np.float64)
    if points.ndim != 3 or points.shape[1:] != (N_KEYPOINTS, 2):
        raise ValueError(f"points must have shape (M, {N_KEYPOINTS}, 2), got {points.shape}")
    if predicted.shape != (N_KEYPOINTS, 2):
        raise ValueError(f"predicted must have shape ({N_KEYPOINTS}, 2), got {predicted.shape}")
    distances = np.linalg.norm(points - predicted, axis=-1)
    known = np.isfinite(distances)
    counts = known.sum(axis=1)
    totals = np.where(known, distances, 0.0).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(counts > 0, totals / counts, np.inf)


def select_hand(
    detections: Detections,
    hand: Literal["right", "left"],
    predicted: np.ndarray | None = None,
    max_distance_px: float = DEFAULT_MAX_DISTANCE_PX,
) -> int | None:
    """Index of the detection of the tracked hand, or None when none qualifies.

    Without a prediction the choice rests on handedness alone: the detection labelled ``hand`` with the
    highest handedness score. With a prediction (the previous frame's 3D solution projected into this
    camera) position decides: detections whose mean keypoint distance to the prediction exceeds
    ``max_distance_px`` are rejected; among the rest the nearest one labelled ``hand`` is taken, and if
    none is labelled so, the nearest one of the other label (MediaPipe's handedness classifier flips for a
    few frames when a hand is seen edge-on, while the position stays right).

    Parameters
    ----------
    detections : Detections
        The M hands found in one image.
    hand : {"right", "left"}
        The subject's hand being tracked.
    predicted : array, shape (21, 2), optional
        Predicted keypoints in pixels of the same image; NaN rows are ignored.
    max_distance_px : float
        Gate on the mean keypoint distance to ``predicted``, in pixels (positive).

    Returns
    -------
    index : int or None
        Index into ``detections``.

    Notes
    -----
    Once the tracked hand is lost for longer than the prediction can bridge, pass ``predicted=None`` so that
    it is found again by handedness.
    """
    if hand not in ("right", "left"):
        raise DetectorError(f"hand must be 'right' or 'left', got {hand!r}")
    if not max_distance_px > 0:
        raise DetectorError(f"max_distance_px must be positive, got {max_distance_px!r}")
    if len(detections) == 0:
        return None
    labelled = detections.handedness == hand.capitalize()
    if predicted is None:
        if not np.any(labelled):
            return None
        return int(np.argmax(np.where(labelled, detections.handedness_scores, -np.inf)))
    distances = keypoint_distances(detections.points, predicted)
    within = distances <= max_distance_px
    for candidates in (within & labelled, within):
        if np.any(candidates):
            return int(np.argmin(np.where(candidates, distances, np.inf)))
    return None
