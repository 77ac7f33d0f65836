"""The hand detector: result conversion and hand selection on synthetic detections, MediaPipe on real video."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from mvcap.detection.landmarker import (
    DEFAULT_MAX_DISTANCE_PX,
    Detections,
    DetectorError,
    HandDetector,
    MediapipeMissingError,
    _detections_from_result,
    keypoint_distances,
    select_hand,
)
from mvcap.detection.models import ModelNotFoundError
from mvcap.formats.calib_import import import_calibration
from mvcap.geometry.camera import Rig
from mvcap.geometry.triangulation import extrinsic_matrices, normalized_observations, triangulate_dlt
from tests.detector_check import require_hand_detector

# --------------------------------------------------------------------------------------------------------------
# Synthetic detections (no MediaPipe needed)


def _hand(offset: tuple[float, float], seed: int) -> np.ndarray:
    """21 keypoints of a hand-sized (~150 px) point cloud around ``offset``, shape (21, 2)."""
    return np.asarray(offset) + np.random.default_rng(seed).uniform(-75.0, 75.0, size=(21, 2))


def _detections(points: list[np.ndarray], labels: list[str], handedness_scores: list[float]) -> Detections:
    points_array = np.asarray(points, dtype=np.float64).reshape(len(points), 21, 2)
    scores = np.asarray(handedness_scores, dtype=np.float64)
    return Detections(
        points=points_array,
        scores=np.repeat(scores[:, None], 21, axis=1),
        handedness=np.asarray(labels, dtype="<U5"),
        handedness_scores=scores,
        world_points=np.zeros((len(points), 21, 3)),
        image_size=(720, 720),
    )


def test_keypoint_distances_average_over_keypoints_known_in_both() -> None:
    predicted = _hand((300.0, 300.0), seed=1)
    shifted = predicted + [3.0, 4.0]  # 5 px away
    partly_known = predicted + [0.0, 12.0]
    partly_known[:10] = np.nan
    predicted_with_gaps = predicted.copy()
    predicted_with_gaps[15:] = np.nan  # keypoints 10..14 are the only ones known in both for partly_known
    no_overlap = predicted.copy()
    no_overlap[:15] = np.nan
    distances = keypoint_distances(np.stack([shifted, partly_known, no_overlap]), predicted_with_gaps)
    np.testing.assert_allclose(distances, [5.0, 12.0, np.inf], rtol=1e-12)
    with pytest.raises(ValueError, match="predicted must have shape"):
        keypoint_distances(np.stack([shifted]), predicted[:20])


def test_select_hand_without_prediction_goes_by_handedness() -> None:
    right, left = _hand((500.0, 300.0), seed=2), _hand((200.0, 300.0), seed=3)
    detections = _detections([left, right], ["Left", "Right"], [0.97, 0.91])
    assert select_hand(detections, "right") == 1
    assert select_hand(detections, "left") == 0
    two_rights = _detections([left, right], ["Right", "Right"], [0.62, 0.91])
    assert select_hand(two_rights, "right") == 1  # the more confident label wins
    assert select_hand(two_rights, "left") is None
    assert select_hand(Detections.empty((720, 720)), "right") is None


def test_select_hand_with_prediction_gates_and_reassociates_flipped_labels() -> None:
    right, left = _hand((500.0, 300.0), seed=4), _hand((200.0, 300.0), seed=5)
    predicted = right + 20.0  # where the tracked right hand is expected: 28 px away from the detection
    both = _detections([left, right], ["Left", "Right"], [0.97, 0.95])
    assert select_hand(both, "right", predicted) == 1
    # MediaPipe's label flipped, the position did not: the same hand is kept.
    flipped = _detections([left, right], ["Right", "Left"], [0.97, 0.95])
    assert select_hand(flipped, "right", predicted) == 1
    # A correctly labelled hand far from the prediction is not the tracked hand.
    only_left_there = _detections([right + 300.0], ["Right"], [0.99])
    assert select_hand(only_left_there, "right", predicted) is None
    assert select_hand(only_left_there, "right", predicted, max_distance_px=400.0) == 0
    assert select_hand(only_left_there, "right") == 0  # without prediction: by label
    # Two hands inside the gate (hands touching): the label decides, then the distance.
    touching = _detections([right + 5.0, right + 30.0], ["Left", "Right"], [0.9, 0.9])
    assert select_hand(touching, "right", predicted) == 1
    nearer_of_two = _detections([right + 60.0, right + 15.0], ["Right", "Right"], [0.99, 0.6])
    assert select_hand(nearer_of_two, "right", predicted) == 1
    with pytest.raises(DetectorError, match="hand must be 'right' or 'left'"):
        select_hand(both, "Right", predicted)  # type: ignore[arg-type]
    with pytest.raises(DetectorError, match="max_distance_px must be positive"):
        select_hand(both, "right", predicted, max_distance_px=0.0)
    assert 54.0 < DEFAULT_MAX_DISTANCE_PX < 120.0  # above the fastest measured motion, below a hand's size


def test_detections_validate_their_shapes() -> None:
    good = _detections([_hand((300.0, 300.0), seed=6)], ["Right"], [0.9])
    assert len(good) == 1 and len(Detections.empty((640, 480))) == 0
    with pytest.raises(ValueError, match=r"Detections.scores must have shape \(1, 21\)"):
        Detections(good.points, good.scores[:, :20], good.handedness, good.handedness_scores, good.world_points, (1, 1))
    with pytest.raises(ValueError, match="'Left' or 'Right'"):
        Detections(good.points, good.scores, np.array(["right"]), good.handedness_scores, good.world_points, (1, 1))


def _landmark(x: float, y: float, z: float = 0.0) -> SimpleNamespace:
    return SimpleNamespace(x=x, y=y, z=z, visibility=None, presence=None)


def test_mediapipe_results_become_pixels_and_scores() -> None:
    rng = np.random.default_rng(7)
    normalised = rng.uniform(0.1, 0.9, size=(2, 21, 2))
    normalised[1, 20] = (1.02, 0.5)  # extrapolated beyond the right edge
    world = rng.normal(0.0, 0.05, size=(2, 21, 3))
    result = SimpleNamespace(
        hand_landmarks=[[_landmark(*p) for p in hand] for hand in normalised],
        handedness=[
            [SimpleNamespace(index=1, score=0.93, category_name="Right", display_name="")],
            [SimpleNamespace(index=0, score=0.71, category_name="Left", display_name="")],
        ],
        hand_world_landmarks=[[_landmark(*p) for p in hand] for hand in world],
    )
    detections = _detections_from_result(result, (640, 480))
    np.testing.assert_allclose(detections.points, normalised * [640.0, 480.0], rtol=1e-15)
    np.testing.assert_allclose(detections.world_points, world, rtol=1e-15)
    assert detections.handedness.tolist() == ["Right", "Left"]
    np.testing.assert_allclose(detections.handedness_scores, [0.93, 0.71])
    expected_scores = np.array([[0.93] * 21, [0.71] * 20 + [0.0]])
    np.testing.assert_allclose(detections.scores, expected_scores)
    empty = _detections_from_result(SimpleNamespace(hand_landmarks=[], handedness=[], hand_world_landmarks=[]), (9, 9))
    assert len(empty) == 0 and empty.image_size == (9, 9)


def test_detector_options_and_missing_mediapipe(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DetectorError, match="mode must be 'video' or 'image'"):
        HandDetector(mode="live")  # type: ignore[arg-type]
    with pytest.raises(DetectorError, match="num_hands must be a positive integer"):
        HandDetector(num_hands=0)
    with pytest.raises(DetectorError, match=r"min_presence_confidence must be a number in \[0, 1\]"):
        HandDetector(min_presence_confidence=1.5)
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        pass
    else:
        with pytest.raises(ModelNotFoundError, match="run `mvcap models fetch`"):
            HandDetector(model_path=Path("/nonexistent/hand_landmarker.task"))
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # makes `import mediapipe` fail, installed or not
    with pytest.raises(MediapipeMissingError) as caught:
        HandDetector()
    message = str(caught.value)
    assert message.startswith("mediapipe is not installed") and "mvcap[mediapipe]" in message
    assert "\n" not in message


# --------------------------------------------------------------------------------------------------------------
# MediaPipe on the handpose3d stereo videos (two real webcams, 720x720, 30 fps, one right hand)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "handpose3d_stereo_hands"  # beside the repo
SNAPSHOT_FRAMES = (0, 100, 200, 300)
TRACKED_FRAMES = range(100, 130)
# Two-view residuals: each keypoint gives 4 coordinates for 3 unknowns, so with landmark noise sigma per
# coordinate the reprojection RMS per view is sigma / sqrt(2). Over all ~350 frames seen by both cameras the
# per-frame RMS had median 3.3 px (image mode) and 2.8 px (video mode), i.e. sigma ~ 4-5 px (~3 % of the 150 px
# hand); the 90th percentile was 6.2 px, fast-motion outliers reached 20 px. Frames 100-129 are a fast stretch:
# median 4.6 px (video mode), at most 7.7 px; frames 100, 200, 300 gave 6.3, 3.3, 2.0 px (image mode). A
# mislabelled keypoint, swapped axes or unscaled coordinates give tens to hundreds of pixels.
SNAPSHOT_RMS_PX = 10.0  # ~3 sigma/sqrt(2) with sigma = 4.7 px: no single frame may be a gross failure
TRACKED_MEDIAN_RMS_PX = 7.0  # 1.5 x the 4.6 px measured on this stretch


def _handpose3d_rig() -> Rig:
    """The two cameras of the recording; T is in the author's board units, which reprojection errors ignore."""
    return import_calibration([DATA / "camera_parameters"], unit=1.0, image_size=(720, 720))


def _read_frames(path: Path, wanted: set[int]) -> dict[int, np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames: dict[int, np.ndarray] = {}
    index = 0
    while index <= max(wanted):
        ok, image = capture.read()
        if not ok:
            break
        if index in wanted:
            frames[index] = image
        index += 1
    capture.release()
    return frames


@pytest.fixture(scope="module")
def real_video() -> tuple[Rig, list[dict[int, np.ndarray]]]:
    require_hand_detector()
    videos = [DATA / "media" / f"cam{index}_test.mp4" for index in (0, 1)]
    if not all(video.is_file() for video in videos):
        pytest.skip(f"the handpose3d stereo videos are not in {DATA / 'media'}")
    wanted = set(SNAPSHOT_FRAMES) | set(TRACKED_FRAMES)
    frames = [_read_frames(video, wanted) for video in videos]
    assert all(len(per_camera) == len(wanted) for per_camera in frames), "a video is shorter than 301 frames"
    return _handpose3d_rig(), frames


def _reprojection_rms(rig: Rig, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate (21, C, 2) pixels; return the 3D points (21, 3) and the RMS reprojection error in pixels."""
    points3d = triangulate_dlt(extrinsic_matrices(rig), normalized_observations(rig, observed))
    reprojected = np.stack([camera.project(points3d) for camera in rig.cameras], axis=-2)
    return points3d, float(np.sqrt(np.mean(np.sum((reprojected - observed) ** 2, axis=-1))))


def _chirality(points3d: np.ndarray) -> float:
    """Cosine between (wrist->middle MCP) x (pinky MCP->index MCP) and the curl of the three outer fingers.

    The cross product points out of the back of a right hand and out of the palm of a left one, and bent
    fingers curl towards the palm, so the cosine is negative for a right hand (a right-handed world frame).
    """
    forward = points3d[9] - points3d[0]
    across = points3d[5] - points3d[17]
    normal = np.cross(forward, across)
    curl = np.mean(points3d[[12, 16, 20]] - points3d[[9, 13, 17]], axis=0)
    return float(normal @ curl / (np.linalg.norm(normal) * np.linalg.norm(curl)))


def test_image_mode_finds_the_right_hand_in_both_views_and_triangulates(real_video) -> None:
    rig, frames = real_video
    detectors = [HandDetector(mode="image"), HandDetector(mode="image")]
    with detectors[0], detectors[1]:
        # Frame 0: the hand is still outside camera 0's view (it enters at frame 12).
        assert len(detectors[0].detect(frames[0][0])) == 0
        for frame in SNAPSHOT_FRAMES[1:]:
            observed = []
            for camera, detector in enumerate(detectors):
                detections = detector.detect(frames[camera][frame])
                index = select_hand(detections, "right")
                assert index is not None, f"no right hand in camera {camera}, frame {frame}"
                points = detections.points[index]
                assert np.all((points >= 0.0) & (points < 720.0)), f"keypoints outside the image: {points}"
                assert np.all(detections.scores[index] > 0.5)
                observed.append(points)
            points3d, rms = _reprojection_rms(rig, np.stack(observed, axis=1))
            assert rms < SNAPSHOT_RMS_PX, f"frame {frame}: reprojection RMS {rms:.2f} px"
            # MediaPipe's "Right" is the subject's right hand in an unmirrored image: the 3D hand agrees.
            assert _chirality(points3d) < -0.5, f"frame {frame}: the triangulated hand is not a right hand"
        mirrored = detectors[0].detect(np.ascontiguousarray(frames[0][200][:, ::-1]))
        assert mirrored.handedness.tolist() == ["Left"]  # a mirrored (selfie) image swaps the label
        with pytest.raises(DetectorError, match=r"\(H, W, 3\) uint8 BGR"):
            detectors[0].detect(cv2.cvtColor(frames[0][200], cv2.COLOR_BGR2GRAY))


def test_video_mode_tracks_the_hand_with_the_projected_prediction(real_video) -> None:
    rig, frames = real_video
    detectors = [HandDetector(mode="video"), HandDetector(mode="video")]
    with detectors[0], detectors[1]:
        predicted_points3d = None
        errors = []
        for frame in TRACKED_FRAMES:
            observed = []
            for camera, detector in enumerate(detectors):
                detections = detector.detect(frames[camera][frame], timestamp_ms=round(frame * 1000 / 30))
                predicted = None if predicted_points3d is None else rig.cameras[camera].project(predicted_points3d)
                index = select_hand(detections, "right", predicted)
                assert index is not None, f"camera {camera} lost the right hand at frame {frame}"
                observed.append(detections.points[index])
            predicted_points3d, rms = _reprojection_rms(rig, np.stack(observed, axis=1))
            errors.append(rms)
        assert np.median(errors) < TRACKED_MEDIAN_RMS_PX, f"per-frame RMS {np.round(errors, 2)}"
        assert max(errors) < SNAPSHOT_RMS_PX
        with pytest.raises(DetectorError, match="timestamp_ms must increase"):
            detectors[0].detect(frames[0][100], timestamp_ms=0)
    with pytest.raises(DetectorError, match="closed"):
        detectors[0].detect(frames[0][100], timestamp_ms=10**6)
