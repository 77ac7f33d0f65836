"""``mvcap calibrate boards/``: a multi-camera rig from images (or videos) of a calibration board.

Pipeline (:func:`calibrate_boards`):

1. **Inputs** (:func:`discover_inputs`). ``boards/`` holds ``board.yaml`` and one entry per camera: a folder
   ``boards/<cam>/`` of images, or a video ``boards/<cam>.mp4`` (any suffix of :data:`VIDEO_SUFFIXES`). An
   image's frame number is the last run of digits in its file name (``000123.jpg`` and ``left123.png`` are
   frame 123), a video's is the frame index; the same number in two cameras is the same instant. Long
   inputs are sampled (:func:`select_frames`): at most ``max_frames`` frames per camera, spread evenly over
   the union of all cameras' frame numbers (so sampled frames stay shared between cameras), seeded.
2. **Detection** (:func:`detect_board`, :func:`detect_views`), in a bounded thread pool: the plain image
   first, then inverted (a white-on-black board), mirrored (a camera that flips its images, like a selfie
   webcam: the board is detected in the flipped image) and both. A detection only counts when the corner
   grid has the handedness of a board seen from its printed side by an ordinary camera. A mirrored view's
   corners are kept in the flipped image's pixels: a mirroring camera has no right-handed pinhole model in
   its recorded pixels, so the calibration describes the un-mirrored camera and the report says which
   frames (and warns to un-mirror that camera's images or keypoints). Views are then checked
   (:func:`view_problem`): enough corners, not collinear, not tiny in the image.
3. **Hold-out** (:func:`choose_holdout`): a seeded ~15 % of the frames seen by two or more cameras are set
   aside (keeping the camera graph connected) for the metric check of step 7.
4. **Intrinsics** per camera (:func:`calibrate_intrinsics`: ``cv2.calibrateCamera``'s closed form, then a
   least-squares solve), skipped when known intrinsics are given: views chosen greedily for coverage of the
   image, ``k3`` fixed at zero unless a
   4-fold held-out check shows it predicts unseen views better, and one pass that drops views whose
   per-view RMS is more than three times the median (blurred or misdetected views).
5. **Chessboard orderings** (:func:`resolve_symmetric_orderings`): ``findChessboardCornersSB`` numbers the
   corners only up to the board's symmetry (a half turn; quarter turns for a square grid). Per frame, the
   numbering of every camera is made consistent with the cameras already resolved, by choosing the
   symmetry whose camera-to-camera rotation agrees with the consensus over all shared frames.
6. **Extrinsics**: :func:`mvcap.calibration.bundle.calibrate_extrinsics` (spanning-tree initialisation over the camera
   graph, then a robust bundle adjustment over all cameras and board poses, optionally refining the
   intrinsics). The world is the first camera, or the board in one frame (``origin="board"``).
7. **Metric check** (:func:`metric_check`): the held-out frames' corners are triangulated with the new
   calibration and a similarity transform fitted to the board; its scale times the nominal square length
   is the recovered square length, compared with ``board.yaml``.
8. **Outputs**, each atomic: the calibration YAML, optionally anipose ``calibration.toml`` (metres), the
   report (``<out>.report.md``, :class:`CalibrationReport`), ``<out>.mcap`` for Foxglove, ``<out>.log``.

Everything is deterministic: inputs are sorted, sampling and the hold-out are seeded, the thread pool's
results are collected in input order, so the same input and seed give byte-identical outputs (apart from
the log's time stamps).

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000 (planar-target
intrinsics, ``cv2.calibrateCamera``).
S. Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
IEEE TPAMI 13(4), 1991 (similarity fit of the metric check).
B. Triggs, P. McLauchlan, R. Hartley, A. Fitzgibbon, "Bundle adjustment - a modern synthesis", Vision
Algorithms: Theory and Practice, 2000 (the global refinement, in :mod:`mvcap.calibration.bundle`).
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import math
import os
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from mvcap.calibration.board import (
    Board,
    BoardError,
    aruco_dictionary_names,
    board_from_dict,
    detect_corners,
    load_board,
)
from mvcap.errors import MvcapError
from mvcap.files import atomic_write_text
from mvcap.formats.foxglove import (
    CAMERAS_SCENE_TOPIC,
    COLORS,
    WORLD_FRAME,
    annotations_topic,
    camera_calibration,
    camera_frustums,
    rig_transforms,
)
from mvcap.formats.mcap_io import McapWriter
from mvcap.formats.rig_io import save_anipose, save_rig
from mvcap.geometry.camera import Camera, Rig
from mvcap.geometry.triangulation import triangulate_rig
from mvcap.progress import progress

__all__ = [
    "BOARD_SCENE_TOPIC",
    "DETECTION_ATTEMPTS",
    "IMAGE_SUFFIXES",
    "REPORT_TOPIC",
    "VIDEO_SUFFIXES",
    "CalibrationInputError",
    "CalibrationReport",
    "CameraInput",
    "CameraReport",
    "IntrinsicFit",
    "MetricCheck",
    "PairReport",
    "ViewDetection",
    "ViewRecord",
    "board_from_cli",
    "board_symmetries",
    "calibrate_boards",
    "calibrate_intrinsics",
    "choose_holdout",
    "describe_board",
    "detect_board",
    "detect_views",
    "discover_inputs",
    "grid_orientation",
    "metric_check",
    "output_paths",
    "resolve_symmetric_orderings",
    "select_frames",
    "triangulate_board",
    "view_problem",
]

log = logging.getLogger("mvcap.calibration.calibrate")

#: Image files read from a camera folder (other files there are ignored).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pnm")
#: Files of ``boards/`` read as one camera's video (the camera is named after the file's stem).
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv", ".mjpeg", ".mjpg")
#: Detection attempts, in order; the first that finds the board (with the right handedness) wins.
DETECTION_ATTEMPTS = ("plain", "inverted", "mirrored", "inverted+mirrored")
BOARD_SCENE_TOPIC = "/board/scene"
REPORT_TOPIC = "/calibration/report"

# A view needs this many corners (a homography has 8 degrees of freedom; 6 points leave a little redundancy)
_MIN_VIEW_CORNERS = 6
# ... spread over this share of the image (the convex hull of its corners): smaller boards are too far away
# for their corners to constrain the lens.
_MIN_VIEW_AREA_FRACTION = 0.004
# ... and not all on one line of the board: the ratio of the singular values of the centred board
# coordinates must exceed this.
_MIN_VIEW_SPREAD = 0.15
# Intrinsics: most views used per camera (chosen for coverage), the fewest accepted.
_MAX_INTRINSIC_VIEWS = 40
_MIN_INTRINSIC_VIEWS = 4
# Views whose per-view RMS exceeds this multiple of the median are dropped once (blur, misdetections).
_REJECT_FACTOR = 3.0
# ... unless dropping at most this share of the view's corners (single misdetected corners) brings it back under.
_MAX_OUTLIER_CORNERS = 0.1
# k3 is freed only when the held-out check lowers the prediction RMS of unseen views by this fraction.
_K3_MIN_GAIN = 0.01
_K3_FOLDS = 4
_K3_MIN_VIEWS = 8
# Coverage grid over the image (columns; rows follow the aspect ratio).
_COVERAGE_COLUMNS = 8
_CALIBRATE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
# Hold-out for the metric check.
_HOLDOUT_FRACTION = 0.15
_MIN_FRAMES_FOR_HOLDOUT = 6
_MIN_SHARED_AFTER_HOLDOUT = 3
# Board co-visibility counts only views with this many corners (mvcap.calibration.bundle.camera_graph's default).
_GRAPH_MIN_CORNERS = 6
# Symmetric chessboard numbering: a frame agrees with the consensus rotation within this angle.
_ORDERING_TOLERANCE_DEG = 10.0
# Warnings.
_FEW_SHARED_FRAMES = 5
_LOW_COVERAGE = 0.5
_HIGH_RMS_PX = 1.0
# A print scaled by the printer or a length in the wrong unit is off by several per cent; one real frame
# scatters by ~0.25 % (leave-one-out on ../shared/data/opencv_stereo_chessboard).
_METRIC_WARN_PERCENT = 1.0
# Foxglove output: frame n is shown at n * this; previews are at most this many pixels wide or high.
_FRAME_INTERVAL_NS = 100_000_000
_PREVIEW_MAX_SIDE = 1280
_PREVIEW_QUALITY = 80
_CORNER_RADIUS_PX = 3.0
_CORNER_SPHERE_M = 0.004
_BOARD_LINE_M = 0.002


class CalibrationInputError(MvcapError, ValueError):
    """Unusable calibration input; the one-line message names the file or folder and what is wrong."""


# --------------------------------------------------------------------------------------------------
# Board from command-line flags

_FLAG_NAMES = {
    "type": "--type",
    "squares": "--squares",
    "square_length": "--square-length",
    "marker_length": "--marker-length",
    "dictionary": "--dictionary",
    "legacy_pattern": "--legacy-pattern",
    "inner_corners": "--inner-corners",
}


def board_from_cli(
    type: str | None,
    squares: Sequence[int] | None,
    square_length: float | None,
    marker_length: float | None,
    dictionary: str | None,
    legacy_pattern: bool | None,
    inner_corners: Sequence[int] | None,
) -> Board | None:
    """The board described by ``mvcap calibrate``'s board flags, or None when no flag was given.

    Parameters
    ----------
    type : {"charuco", "chessboard"}, optional
        ``--type``; inferred from the other flags when omitted (``--inner-corners``: chessboard,
        ``--squares``: charuco).
    squares : pair of int, optional
        ``--squares W H`` (charuco).
    square_length : float, optional
        ``--square-length`` in metres.
    marker_length : float, optional
        ``--marker-length`` in metres (charuco).
    dictionary : str, optional
        ``--dictionary`` (charuco), a ``cv2.aruco`` predefined name.
    legacy_pattern : bool, optional
        ``--legacy-pattern`` (charuco); None or False both mean the current OpenCV layout.
    inner_corners : pair of int, optional
        ``--inner-corners W H`` (chessboard).

    Returns
    -------
    Board or None
        None when every argument is None or False (the board then comes from ``boards/board.yaml``).

    Raises
    ------
    BoardError
        A flag is missing, not used by the board type, or has an impossible value; the message names
        the flag.
    """
    values = {
        "type": type,
        "squares": squares,
        "square_length": square_length,
        "marker_length": marker_length,
        "dictionary": dictionary,
        "legacy_pattern": legacy_pattern or None,
        "inner_corners": inner_corners,
    }
    given = {key: value for key, value in values.items() if value is not None}
    if not given:
        return None
    if "type" not in given:
        if "inner_corners" in given and "squares" not in given:
            given["type"] = "chessboard"
        elif "squares" in given and "inner_corners" not in given:
            given["type"] = "charuco"
        else:
            raise BoardError("board flags: give --type charuco or --type chessboard")
    for key in ("squares", "inner_corners"):
        if key in given:
            given[key] = tuple(given[key]) if isinstance(given[key], list | tuple) else given[key]
    try:
        return board_from_dict(given, source="board flags")
    except BoardError as exc:
        message = str(exc)
        for key, flag in _FLAG_NAMES.items():
            message = re.sub(rf"(?<![\w-])'?{key}'?(?![\w-])", flag, message)
        raise BoardError(message.replace("unknown key", "unused flag").replace("needs key", "needs flag")) from exc


def describe_board(board: Board) -> str:
    """A one-line description of a board, e.g. ``charuco 5x7 squares of 40 mm, DICT_4X4_50 markers of 28 mm``."""
    square_mm = f"{board.square_length * 1000:g} mm"
    if board.type == "charuco":
        assert board.squares is not None and board.marker_length is not None
        legacy = ", legacy pattern" if board.legacy_pattern else ""
        return (
            f"charuco {board.squares[0]}x{board.squares[1]} squares of {square_mm}, {board.dictionary} markers "
            f"of {board.marker_length * 1000:g} mm{legacy}"
        )
    assert board.inner_corners is not None
    return f"chessboard {board.inner_corners[0]}x{board.inner_corners[1]} inner corners, squares of {square_mm}"


# --------------------------------------------------------------------------------------------------
# Inputs


@dataclass(frozen=True)
class CameraInput:
    """One camera's recorded board views.

    Attributes
    ----------
    name : str
        Camera name: the folder name, or the video file's stem.
    path : Path
        The folder or the video file.
    kind : {"images", "video"}
    files : dict of int to Path
        Images: frame number -> file, ascending; empty for a video.
    frame_count : int
        Number of frames (images, or the frames the video reports).
    """

    name: str
    path: Path
    kind: str
    files: Mapping[int, Path] = field(default_factory=dict)
    frame_count: int = 0

    @property
    def frame_numbers(self) -> list[int]:
        """The camera's frame numbers, ascending."""
        return list(self.files) if self.kind == "images" else list(range(self.frame_count))


def _frame_number(path: Path) -> int | None:
    digits = re.findall(r"\d+", path.stem)
    return int(digits[-1]) if digits else None


def _image_folder(name: str, folder: Path) -> CameraInput:
    files: dict[int, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.name.startswith(".") or not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        number = _frame_number(path)
        if number is None:
            raise CalibrationInputError(
                f"{path}: no frame number in the file name (frames are matched across cameras by the number "
                f"in the name, e.g. 000123.jpg)"
            )
        if number in files:
            raise CalibrationInputError(
                f"{path}: frame number {number} is also that of {files[number].name} (one image per camera and "
                f"frame number)"
            )
        files[number] = path
    if not files:
        raise CalibrationInputError(
            f"{folder}: no images ({', '.join(IMAGE_SUFFIXES[:3])}, ... named by frame number, e.g. 000123.jpg)"
        )
    return CameraInput(name, folder, "images", dict(sorted(files.items())), len(files))


def _video(name: str, path: Path) -> CameraInput:
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise CalibrationInputError(f"{path}: OpenCV cannot open this video")
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if count <= 0:
            # Some containers do not store the count: read through once (grab() does not convert frames).
            count = 0
            while capture.grab():
                count += 1
    finally:
        capture.release()
    if count == 0:
        raise CalibrationInputError(f"{path}: the video has no frames")
    return CameraInput(name, path, "video", {}, count)


def discover_inputs(boards_dir: str | Path) -> tuple[list[CameraInput], Path | None]:
    """Find the cameras of a ``boards/`` folder.

    Parameters
    ----------
    boards_dir : path
        The folder: ``board.yaml`` (or ``board.yml``), one sub-folder of images per camera and/or one
        video per camera (:data:`VIDEO_SUFFIXES`). Hidden entries and other files are ignored.

    Returns
    -------
    cameras : list of CameraInput
        Sorted by name.
    board_file : Path or None
        ``board.yaml`` if present.

    Raises
    ------
    CalibrationInputError
        The folder is missing or empty, has no camera, a camera folder has no images, an image has no
        frame number or a duplicate one, a camera has both a folder and a video, or a video is unreadable.
    """
    folder = Path(boards_dir)
    if not folder.is_dir():
        raise CalibrationInputError(f"{folder}: not a folder (expected boards/board.yaml and one folder per camera)")
    entries = sorted(path for path in folder.iterdir() if not path.name.startswith("."))
    if not entries:
        raise CalibrationInputError(f"{folder}: empty folder (expected board.yaml and one folder of images per camera)")
    board_file = next((folder / name for name in ("board.yaml", "board.yml") if (folder / name).is_file()), None)
    cameras: dict[str, CameraInput] = {}
    for path in entries:
        if path.is_dir():
            cameras[path.name] = _image_folder(path.name, path)
    for path in entries:
        if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            if path.stem in cameras:
                raise CalibrationInputError(
                    f"{path}: camera {path.stem} has both a folder and a video; keep one of them"
                )
            cameras[path.stem] = _video(path.stem, path)
    if not cameras:
        raise CalibrationInputError(
            f"{folder}: no camera folders or videos (expected {folder}/<cam>/000000.jpg ... or {folder}/<cam>.mp4)"
        )
    return [cameras[name] for name in sorted(cameras)], board_file


def select_frames(cameras: Sequence[CameraInput], max_frames: int, seed: int) -> dict[str, list[int]]:
    """The frames to read of each camera: at most ``max_frames`` each, evenly spread, shared between cameras.

    Parameters
    ----------
    cameras : sequence of CameraInput
    max_frames : int
        Largest number of frames read per camera.
    seed : int
        Seeds the phase of the even spacing.

    Returns
    -------
    frames : dict of str to list of int
        Camera name -> frame numbers to read, ascending.

    Notes
    -----
    The selection is made on the sorted union ``U`` of all cameras' frame numbers, so a frame chosen
    for one camera is chosen for every camera that has it (co-visible views stay co-visible): the frames of
    the union are visited in a low-discrepancy order (the van der Corput sequence over positions in ``U``, shifted
    by a phase drawn from ``seed``), and each visited frame is taken for every camera that has it and is
    still under ``max_frames``. Every prefix of that order is spread evenly over ``U``, so each camera's
    frames are spread over its recording, and no period in the cameras' frame numbers aliases with it.
    """
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
        raise CalibrationInputError(f"max_frames must be a positive integer, got {max_frames!r}")
    owned = {camera.name: camera.frame_numbers for camera in cameras}
    if all(len(frames) <= max_frames for frames in owned.values()):
        return {name: list(frames) for name, frames in owned.items()}
    owners: dict[int, list[str]] = {}
    for name, frames in owned.items():
        for frame in frames:
            owners.setdefault(frame, []).append(name)
    union = np.array(sorted(owners))
    bits = max(1, int(np.ceil(np.log2(union.size))) + 1)
    sequence = np.arange(2**bits)
    reversed_bits = np.zeros_like(sequence)
    for bit in range(bits):
        reversed_bits |= ((sequence >> bit) & 1) << (bits - 1 - bit)
    phase = float(np.random.default_rng([seed, 17]).uniform())
    positions = np.floor(((reversed_bits / 2**bits + phase) % 1.0) * union.size).astype(np.int64)
    _, first = np.unique(positions, return_index=True)
    order = np.concatenate([positions[np.sort(first)], np.setdiff1d(np.arange(union.size), positions)])
    chosen: dict[str, list[int]] = {name: [] for name in owned}
    for frame in union[order].tolist():
        for name in owners[frame]:
            if len(chosen[name]) < max_frames:
                chosen[name].append(frame)
    return {name: sorted(frames) for name, frames in chosen.items()}


# --------------------------------------------------------------------------------------------------
# Detection


@dataclass(frozen=True, eq=False)
class ViewDetection:
    """The board found (or not) in one camera's image of one frame.

    Attributes
    ----------
    camera : str
    frame : int
    source : str
        The image file, or ``<video>#<index>``.
    image_size : tuple of int
        ``(width, height)``.
    ids : array of int, shape (M,)
        Corner ids (rows of :meth:`Board.object_points`); empty when not found.
    pixels : array, shape (M, 2)
        Corner positions in the (un-mirrored) image, pixels.
    attempt : str or None
        The :data:`DETECTION_ATTEMPTS` entry that found the board; None when none did.
    preview : bytes
        A grey JPEG of the image (un-mirrored when mirroring was needed), for the Foxglove output.
    preview_scale : float
        Preview pixels per image pixel (1 unless the image is larger than the preview limit).
    """

    camera: str
    frame: int
    source: str
    image_size: tuple[int, int]
    ids: np.ndarray
    pixels: np.ndarray
    attempt: str | None
    preview: bytes = b""
    preview_scale: float = 1.0

    @property
    def found(self) -> bool:
        return self.attempt is not None

    def with_corners(self, ids: np.ndarray, pixels: np.ndarray) -> ViewDetection:
        """A copy with other corner ids/pixels (e.g. a renumbered chessboard)."""
        return ViewDetection(
            self.camera, self.frame, self.source, self.image_size, ids, pixels, self.attempt, self.preview,
            self.preview_scale,
        )


def grid_orientation(board: Board, ids: np.ndarray, pixels: np.ndarray) -> float:
    """Sign of the handedness with which the board's corner grid appears in the image.

    Parameters
    ----------
    board : Board
    ids : array of int, shape (M,)
    pixels : array, shape (M, 2)

    Returns
    -------
    sign : float
        +1 when the board's x and y axes map to image directions of the same handedness as the image's
        (the printed side seen by an ordinary camera), -1 when mirrored, 0 when the corners are too few or
        collinear to tell. It is the sign of the determinant of the least-squares affine map from board
        (x, y) to pixels, the mean Jacobian of the view's homography.
    """
    if ids.size < 3:
        return 0.0
    board_xy = board.object_points()[ids, :2]
    centred_board = board_xy - board_xy.mean(axis=0)
    centred_pixels = pixels - pixels.mean(axis=0)
    singular = np.linalg.svd(centred_board, compute_uv=False)
    if singular[-1] <= 1e-9 * max(singular[0], 1e-300):
        return 0.0
    affine, *_ = np.linalg.lstsq(centred_board, centred_pixels, rcond=None)  # pixels ≈ board_xy @ affine
    return float(np.sign(np.linalg.det(affine)))


def detect_board(board: Board, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Find the board in a grey image, trying the plain image, then inverted, mirrored, and both.

    Parameters
    ----------
    board : Board
    gray : array of uint8, shape (H, W)

    Returns
    -------
    ids : array of int, shape (M,)
        Corner ids; empty when not found.
    pixels : array, shape (M, 2)
        Corner positions. For a mirrored attempt they are positions in the flipped (un-mirrored) image,
        ``x_flipped = W - 1 - x_recorded``: that is the image of an ordinary camera, the one the calibration
        describes (the recorded image of a mirroring camera has no right-handed pinhole model).
    attempt : str or None
        The :data:`DETECTION_ATTEMPTS` entry that succeeded, None when none did.

    Notes
    -----
    A detection is accepted only when :func:`grid_orientation` is not negative: the printed side of a
    board seen by an ordinary camera shows its corner grid with the image's handedness, so a negative one
    is a mirrored view, or wrongly decoded markers. (A plain chessboard cannot tell: its pattern is
    symmetric and ``findChessboardCornersSB`` numbers every grid with the image's handedness, so a mirrored
    chessboard view is found in the plain image as an ordinary view of the board in another pose.)
    """
    for attempt in DETECTION_ATTEMPTS:
        image = 255 - gray if "inverted" in attempt else gray
        if "mirrored" in attempt:
            image = np.ascontiguousarray(image[:, ::-1])
        ids, pixels = detect_corners(board, image)
        if ids.size == 0 or grid_orientation(board, ids, pixels) < 0:
            continue
        return ids, pixels, attempt
    return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), None


def _preview(gray: np.ndarray) -> tuple[bytes, float]:
    height, width = gray.shape
    scale = min(1.0, _PREVIEW_MAX_SIDE / max(width, height))
    if scale < 1.0:
        gray = cv2.resize(gray, (round(width * scale), round(height * scale)), interpolation=cv2.INTER_AREA)
        scale = gray.shape[1] / width
    ok, encoded = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, _PREVIEW_QUALITY])
    if not ok:  # pragma: no cover - OpenCV's JPEG encoder does not fail on a valid grey image
        raise RuntimeError("JPEG encoding failed")
    return encoded.tobytes(), scale


def _read_gray(path: Path) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise CalibrationInputError(f"{path}: cannot read image ({exc.strerror or exc})") from exc
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
    if image is None:
        raise CalibrationInputError(f"{path}: not a readable image (corrupt or unsupported format)")
    return image


def _detect_view(board: Board, camera: str, frame: int, source: str, gray: np.ndarray) -> ViewDetection:
    ids, pixels, attempt = detect_board(board, gray)
    shown = np.ascontiguousarray(gray[:, ::-1]) if attempt is not None and "mirrored" in attempt else gray
    preview, scale = _preview(shown)
    height, width = gray.shape
    return ViewDetection(camera, frame, source, (width, height), ids, pixels, attempt, preview, scale)


def _video_frames(camera: CameraInput, frames: Sequence[int]) -> Iterator[tuple[int, str, np.ndarray]]:
    wanted = set(frames)
    last = max(frames, default=-1)
    capture = cv2.VideoCapture(str(camera.path))
    try:
        index = 0
        while index <= last and capture.grab():
            if index in wanted:
                ok, image = capture.retrieve()
                if not ok:
                    raise CalibrationInputError(f"{camera.path}: cannot decode frame {index}")
                gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                yield index, f"{camera.path}#{index}", gray
            index += 1
    finally:
        capture.release()


def _jobs(
    board: Board, cameras: Sequence[CameraInput], frames: Mapping[str, Sequence[int]]
) -> Iterator[Callable[[], ViewDetection]]:
    for camera in cameras:
        if camera.kind == "images":
            for frame in frames[camera.name]:
                path = camera.files[frame]

                def job(path: Path = path, frame: int = frame, name: str = camera.name) -> ViewDetection:
                    return _detect_view(board, name, frame, str(path), _read_gray(path))

                yield job
        else:
            # A video is decoded sequentially in this thread; only the detection runs in the pool.
            for frame, source, gray in _video_frames(camera, frames[camera.name]):

                def job(
                    gray: np.ndarray = gray, frame: int = frame, source: str = source, name: str = camera.name
                ) -> ViewDetection:
                    return _detect_view(board, name, frame, source, gray)

                yield job


def detect_views(
    board: Board,
    cameras: Sequence[CameraInput],
    frames: Mapping[str, Sequence[int]],
    workers: int | None = None,
) -> dict[str, list[ViewDetection]]:
    """Detect the board in the selected frames of every camera, in a bounded thread pool.

    Parameters
    ----------
    board : Board
    cameras : sequence of CameraInput
    frames : dict of str to list of int
        Frames to read per camera (:func:`select_frames`).
    workers : int, optional
        Threads (default: the number of CPUs, at most 8). At most twice as many images are in memory at a
        time; a video is decoded in the calling thread, frame by frame.

    Returns
    -------
    detections : dict of str to list of ViewDetection
        Camera name -> its views in frame order (also those where the board was not found).

    Raises
    ------
    CalibrationInputError
        An image is unreadable, or the images of one camera differ in size.
    """
    workers = workers or min(8, os.cpu_count() or 1)
    if workers < 1:
        raise CalibrationInputError(f"workers must be a positive integer, got {workers!r}")
    total = sum(len(frames[camera.name]) for camera in cameras)
    results: dict[str, list[ViewDetection]] = {camera.name: [] for camera in cameras}
    pending: collections.deque[concurrent.futures.Future[ViewDetection]] = collections.deque()

    def collect() -> ViewDetection:
        view = pending.popleft().result()
        previous = results[view.camera]
        if previous and previous[0].image_size != view.image_size:
            first = previous[0]
            raise CalibrationInputError(
                f"{view.source}: image size {view.image_size[0]}x{view.image_size[1]} differs from "
                f"{first.image_size[0]}x{first.image_size[1]} of {first.source} (one camera, one image size)"
            )
        previous.append(view)
        return view

    with concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mvcap-detect") as pool:
        try:
            for _ in progress(_completed(pool, _jobs(board, cameras, frames), pending, collect, 2 * workers),
                              total=total, description="detecting boards"):
                pass
        except BaseException:
            for future in pending:
                future.cancel()
            raise
    return results


def _completed(
    pool: concurrent.futures.Executor,
    jobs: Iterator[Callable[[], ViewDetection]],
    pending: collections.deque,
    collect: Callable[[], ViewDetection],
    limit: int,
) -> Iterator[ViewDetection]:
    for job in jobs:
        pending.append(pool.submit(job))
        if len(pending) >= limit:
            yield collect()
    while pending:
        yield collect()


def _dictionary_hint(board: Board, views: Sequence[ViewDetection], cameras: Mapping[str, CameraInput]) -> str:
    """Why a ChArUco board may not have been found: markers of another dictionary are visible, or none."""
    samples = list(views[:: max(1, len(views) // 3)])[:3]
    counts: dict[str, int] = {}
    for view in samples:
        gray = _view_image(view, cameras)
        if gray is None:
            continue
        for name in aruco_dictionary_names():
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
            for image in (gray, 255 - gray, np.ascontiguousarray(gray[:, ::-1])):
                _, ids, _ = cv2.aruco.ArucoDetector(dictionary).detectMarkers(image)
                counts[name] = max(counts.get(name, 0), 0 if ids is None else len(ids))
    # Larger dictionaries contain the smaller ones of their marker size: name the smallest that explains the markers.
    best = min(counts, key=lambda name: (-counts[name], _dictionary_markers(name), name), default=None)
    if best is not None and counts[best] >= 4:
        if best == board.dictionary:
            return (
                f"{counts[best]} {best} markers are visible, so the board size or layout differs: check "
                f"squares, marker_length and legacy_pattern"
            )
        return f"{counts[best]} {best} markers are visible: is the dictionary {best}, not {board.dictionary}?"
    return "no ArUco markers of any common dictionary are visible: check the images show the board, sharp"


def _dictionary_markers(name: str) -> int:
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


def _chessboard_hint(board: Board, views: Sequence[ViewDetection], cameras: Mapping[str, CameraInput]) -> str:
    assert board.inner_corners is not None
    width, height = board.inner_corners
    gray = _view_image(views[len(views) // 2], cameras) if views else None
    if gray is not None:
        for size in ((width - 1, height - 1), (width + 1, height + 1), (height, width)):
            if min(size) < 2 or size == (width, height):
                continue
            found, _ = cv2.findChessboardCornersSB(gray, size)
            if found:
                return f"a {size[0]}x{size[1]} inner-corner chessboard is visible: is inner_corners {list(size)}?"
    return (
        "check inner_corners (inner corners, not squares: a board of 10x7 squares has 9x6) and that the whole "
        "board is in the image (a chessboard is found only when all its corners are visible)"
    )


def _view_image(view: ViewDetection, cameras: Mapping[str, CameraInput]) -> np.ndarray | None:
    camera = cameras[view.camera]
    if camera.kind == "images":
        return _read_gray(Path(view.source))
    return next((gray for _, _, gray in _video_frames(camera, [view.frame])), None)


# --------------------------------------------------------------------------------------------------
# View checks and chessboard symmetry


def view_problem(board: Board, ids: np.ndarray, pixels: np.ndarray, image_size: tuple[int, int]) -> str | None:
    """Why a detected view is unusable for calibration, or None when it is fine.

    Parameters
    ----------
    board : Board
    ids : array of int, shape (M,)
    pixels : array, shape (M, 2)
    image_size : tuple of int
        ``(width, height)``.

    Returns
    -------
    reason : str or None
        ``"only M corners"`` (fewer than 6), ``"corners on one line"`` (the board coordinates' smaller
        singular value is under 0.15 of the larger), or ``"board too small in the image"`` (the corners'
        convex hull covers under 0.4 % of the image).
    """
    if ids.size < _MIN_VIEW_CORNERS:
        return f"only {ids.size} corner{'s' if ids.size != 1 else ''} (need {_MIN_VIEW_CORNERS})"
    board_xy = board.object_points()[ids, :2]
    singular = np.linalg.svd(board_xy - board_xy.mean(axis=0), compute_uv=False)
    if singular[1] < _MIN_VIEW_SPREAD * singular[0]:
        return "corners on one line"
    hull = cv2.convexHull(pixels.astype(np.float32))
    fraction = cv2.contourArea(hull) / (image_size[0] * image_size[1])
    if fraction < _MIN_VIEW_AREA_FRACTION:
        return f"board too small in the image ({100 * fraction:.2f} % of it)"
    return None


def _rigid_fit(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with ``target ≈ source @ R.T + t`` (Kabsch), (3, 3) and (3,)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((target - target_mean).T @ (source - source_mean))
    d = np.sign(np.linalg.det(u @ vt))
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    return rotation, target_mean - rotation @ source_mean


def board_symmetries(board: Board) -> list[tuple[np.ndarray, np.ndarray]]:
    """The renumberings of a chessboard's corners that its detector cannot tell apart.

    Parameters
    ----------
    board : Board

    Returns
    -------
    symmetries : list of (permutation, rotation)
        ``permutation`` (N,) int: the corner detected as id ``i`` may truly be corner ``permutation[i]``;
        ``rotation`` (3, 3): the board-frame rotation ``G`` with ``object_points[permutation] ≈
        object_points @ G.T + g``. The identity comes first. ChArUco boards have only the identity; a
        chessboard adds the half turn, and a square grid of corners also both quarter turns.
    """
    points = board.object_points()
    identity = (np.arange(len(points)), np.eye(3))
    if board.type != "chessboard":
        return [identity]
    assert board.inner_corners is not None
    columns, rows = board.inner_corners
    grid = np.arange(len(points)).reshape(rows, columns)
    turns = [np.rot90(grid, 2)]
    if rows == columns:
        turns += [np.rot90(grid, 1), np.rot90(grid, 3)]
    symmetries = [identity]
    for turned in turns:
        permutation = turned.ravel()
        rotation, _ = _rigid_fit(points, points[permutation])
        symmetries.append((permutation, rotation))
    return symmetries


def _angle_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    cosine = (np.trace(rotation_a @ rotation_b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def _view_rotation(board: Board, view: ViewDetection, camera: Camera) -> np.ndarray | None:
    """Board -> camera rotation of one view by PnP, (3, 3); None when PnP fails."""
    objects = board.object_points()[view.ids].astype(np.float64)
    ok, rvec, _ = cv2.solvePnP(objects, view.pixels.astype(np.float64), camera.K, camera.dist,
                               flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    return cv2.Rodrigues(rvec)[0]


def resolve_symmetric_orderings(
    board: Board,
    views: Mapping[str, Sequence[ViewDetection]],
    cameras: Mapping[str, Camera],
    order: Sequence[str],
) -> tuple[dict[str, list[ViewDetection]], dict[str, list[int]]]:
    """Renumber symmetric chessboard detections so that all cameras of a frame agree on the numbering.

    Parameters
    ----------
    board : Board
        Anything but a chessboard is returned unchanged.
    views : dict of str to list of ViewDetection
        Usable views per camera (found, checked).
    cameras : dict of str to Camera
        Intrinsics per camera (for the board pose of each view).
    order : sequence of str
        Cameras in the order to resolve them; each is resolved against the cameras before it.

    Returns
    -------
    views : dict of str to list of ViewDetection
        The views, renumbered where needed.
    inconsistent : dict of str to list of int
        Per camera, frames whose numbering agrees with no symmetry (within 10 deg); such views are
        kept as detected.

    Notes
    -----
    A view numbered with symmetry ``(p, G)`` has the board -> camera rotation ``R G^T`` instead of ``R``.
    The rotation from camera ``r`` to camera ``c`` is the same in every frame both see, so, taking the
    cameras in ``order``, the consensus rotation from each earlier camera ``r`` is the candidate
    ``R_c G^T R_r^T`` (over all shared frames and symmetries) that the most frames match within 10 deg,
    and in each frame camera ``c`` takes the symmetry closest to the consensus of all earlier cameras
    there. Frames no earlier camera sees keep the detected numbering. Within each frame the numbering is
    then consistent across cameras, which is all the bundle adjustment needs (a frame whose board is
    numbered the other way round just has its board pose turned).
    """
    symmetries = board_symmetries(board)
    resolved = {name: list(views.get(name, [])) for name in order}
    inconsistent: dict[str, list[int]] = {name: [] for name in order}
    if len(symmetries) == 1:
        return resolved, inconsistent
    rotations: dict[str, dict[int, np.ndarray]] = {}
    for name in order:
        rotations[name] = {}
        for view in resolved[name]:
            rotation = _view_rotation(board, view, cameras[name])
            if rotation is not None:
                rotations[name][view.frame] = rotation
    done: list[str] = []
    for name in order:
        own = rotations[name]
        consensus: dict[str, np.ndarray] = {}
        for earlier in done:
            shared = sorted(set(own) & set(rotations[earlier]))
            if not shared:
                continue
            # hypotheses[f, s]: the camera-to-camera rotation if this camera's view of frame f has symmetry s.
            hypotheses = np.stack(
                [np.stack([own[f] @ g.T @ rotations[earlier][f].T for _, g in symmetries]) for f in shared]
            )
            candidates = hypotheses.reshape(-1, 3, 3)
            cosines = (np.einsum("cij,fsij->cfs", candidates, hypotheses) - 1.0) / 2.0
            angles = np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0))).min(axis=2)  # (candidates, frames)
            support = np.count_nonzero(angles < _ORDERING_TOLERANCE_DEG, axis=1)
            consensus[earlier] = candidates[int(np.argmax(support))]
        renumbered = []
        for view in resolved[name]:
            frame = view.frame
            references = [earlier for earlier in consensus if frame in rotations[earlier]]
            if frame not in own or not references:
                renumbered.append(view)
                continue
            costs = [
                sum(_angle_deg(consensus[r], own[frame] @ g.T @ rotations[r][frame].T) for r in references)
                for _, g in symmetries
            ]
            best = int(np.argmin(costs))
            if costs[best] >= _ORDERING_TOLERANCE_DEG * len(references):
                inconsistent[name].append(frame)
            permutation, rotation = symmetries[best]
            if best:
                # ids map through the permutation; keep them ascending, as detections are.
                new_ids = permutation[view.ids]
                order_ids = np.argsort(new_ids, kind="stable")
                view = view.with_corners(new_ids[order_ids], view.pixels[order_ids])
                own[frame] = own[frame] @ rotation.T
            renumbered.append(view)
        resolved[name] = renumbered
        done.append(name)
    return resolved, inconsistent


# --------------------------------------------------------------------------------------------------
# Intrinsics


@dataclass(frozen=True, eq=False)
class IntrinsicFit:
    """The intrinsic calibration of one camera.

    Attributes
    ----------
    camera : Camera
        ``K`` and ``dist`` (4 coefficients ``k1 k2 p1 p2`` when ``k3`` is fixed, else 5), ``R = I``, ``t = 0``,
        ``rms_px`` the calibration's RMS.
    rms_px : float
        Reprojection RMS over the used views, ``sqrt(mean(dx^2 + dy^2))``.
    used : tuple of int
        Frames used.
    rejected : dict of int to str
        Frame -> reason, for views dropped for a high per-view RMS.
    unused : tuple of int
        Frames left out by the coverage selection (only when there are more than 40 views).
    k3_free : bool
        Whether ``k3`` was estimated.
    holdout_rms_px : tuple of float
        Prediction RMS of unseen views (4-fold) with ``k3`` fixed and free; NaN when not checked.
    coverage : float
        Share of the cells of an 8-column grid over the image that hold a used corner.
    per_view_rms_px : dict of int to float
        Frame -> per-view RMS of the final fit.
    dropped_corners : dict of int to int
        Frame -> number of outlier corners removed from a view that was kept.
    """

    camera: Camera
    rms_px: float
    used: tuple[int, ...]
    rejected: Mapping[int, str]
    unused: tuple[int, ...]
    k3_free: bool
    holdout_rms_px: tuple[float, float]
    coverage: float
    per_view_rms_px: Mapping[int, float]
    dropped_corners: Mapping[int, int] = field(default_factory=dict)


def _coverage_grid(image_size: tuple[int, int]) -> tuple[int, int]:
    width, height = image_size
    return _COVERAGE_COLUMNS, max(2, round(_COVERAGE_COLUMNS * height / width))


def _cell_histogram(pixels: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Corners per cell of the coverage grid, flattened, shape (cells,)."""
    columns, rows = _coverage_grid(image_size)
    width, height = image_size
    column = np.clip((pixels[:, 0] + 0.5) * columns / width, 0, columns - 1).astype(np.int64)
    row = np.clip((pixels[:, 1] + 0.5) * rows / height, 0, rows - 1).astype(np.int64)
    return np.bincount(row * columns + column, minlength=rows * columns)


def _select_for_coverage(views: Sequence[ViewDetection], image_size: tuple[int, int], limit: int) -> list[int]:
    """Indices of up to ``limit`` views chosen greedily to spread the corners over the image.

    Each step takes the view with the largest gain of ``sum over cells sqrt(corners in cell)`` (the square root
    rewards new cells over crowding covered ones); ties go to the earlier view.
    """
    if len(views) <= limit:
        return list(range(len(views)))
    histograms = np.stack([_cell_histogram(view.pixels, image_size) for view in views]).astype(np.float64)
    counts = np.zeros(histograms.shape[1])
    available = np.ones(len(views), dtype=bool)
    chosen = []
    for _ in range(limit):
        gains = np.sqrt(counts + histograms).sum(axis=1) - np.sqrt(counts).sum()
        gains[~available] = -np.inf
        best = int(np.argmax(gains))
        chosen.append(best)
        available[best] = False
        counts += histograms[best]
    return sorted(chosen)


def _without_outlier_corners(board: Board, view: ViewDetection, K: np.ndarray, dist: np.ndarray, limit_px: float
                             ) -> ViewDetection | None:
    """The view without its outlier corners if that brings its RMS under ``limit_px``, else None (reject it).

    A single misdetected corner (a ChArUco corner interpolated from a wrong marker, a chessboard corner on a
    reflection) sinks a view's RMS. With the camera's intrinsics, the view's pose alone is refitted and its
    worst corner dropped, one at a time (at most :data:`_MAX_OUTLIER_CORNERS` of the corners), until the RMS
    is under the limit; a view whose error is spread over its corners (blur, a bad board) stays rejected.
    """
    objects = board.object_points()[view.ids].astype(np.float64)
    pixels = view.pixels.astype(np.float64)
    keep = np.ones(view.ids.size, dtype=bool)
    for _ in range(int(_MAX_OUTLIER_CORNERS * view.ids.size)):
        fit = _view_pose(objects[keep], pixels[keep], K, dist)
        if fit is None:
            return None
        projected, _ = cv2.projectPoints(objects, fit[0][:3], fit[0][3:], K, dist)
        residuals = np.where(keep, np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1), -np.inf)
        keep[int(np.argmax(residuals))] = False
        refit = _view_pose(objects[keep], pixels[keep], K, dist)
        if refit is not None and refit[1] <= limit_px:
            return view.with_corners(view.ids[keep], view.pixels[keep])
    return None


def _view_pose(
    object_points: np.ndarray, pixels: np.ndarray, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """Best board pose of one view for given intrinsics: both IPPE solutions refined by LM, the lower error kept.

    Returns the pose vector (6,) (Rodrigues vector, translation) and its RMS (px), or None when no pose fits.
    """
    best: tuple[np.ndarray, float] | None = None
    try:
        _, rvecs, tvecs, _ = cv2.solvePnPGeneric(object_points, pixels, K, dist, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        rvecs, tvecs = (), ()
    for rvec, tvec in zip(rvecs, tvecs, strict=True):
        rvec, tvec = cv2.solvePnPRefineLM(object_points, pixels, K, dist, rvec, tvec)
        projected, _ = cv2.projectPoints(object_points, rvec, tvec, K, dist)
        rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pixels) ** 2, axis=1))))
        if tvec.ravel()[2] > 0 and math.isfinite(rms) and (best is None or rms < best[1]):
            best = (np.concatenate([rvec.ravel(), tvec.ravel()]), rms)
    return best


@dataclass(frozen=True)
class _IntrinsicProblem:
    """One camera's board views flattened for :func:`scipy.optimize.least_squares`.

    Parameters: ``fx fy cx cy k1 k2 p1 p2 [k3]`` then a pose (Rodrigues vector, translation) per view.
    """

    object_points: np.ndarray  # (P, 3)
    pixels: np.ndarray  # (P, 2)
    point_view: np.ndarray  # (P,)
    n_views: int
    k3_free: bool

    @property
    def n_intrinsics(self) -> int:
        return 9 if self.k3_free else 8

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """K (3, 3), dist (5,), poses (V, 6)."""
        fx, fy, cx, cy = x[:4]
        dist = np.zeros(5)
        dist[: self.n_intrinsics - 4] = x[4 : self.n_intrinsics]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return K, dist, x[self.n_intrinsics :].reshape(self.n_views, 6)

    def errors(self, x: np.ndarray) -> np.ndarray:
        """Projection minus detection of every corner, (P, 2) px."""
        from scipy.spatial.transform import Rotation

        K, dist, poses = self.split(x)
        rotations = Rotation.from_rotvec(poses[:, :3]).as_matrix()
        in_camera = np.einsum("pij,pj->pi", rotations[self.point_view], self.object_points) + poses[self.point_view, 3:]
        depth = np.maximum(in_camera[:, 2], 1e-9)
        # A trial pose can put corners behind or beside the camera; bounding x/z, y/z (100 is 89.4 deg off axis,
        # far outside any lens) keeps the distortion polynomial finite instead of overflowing.
        xy = np.clip(in_camera[:, :2] / depth[:, None], -100.0, 100.0)
        k1, k2, p1, p2, k3 = dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        projected = np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)
        return projected - self.pixels

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """Dense Jacobian of ``errors(x).ravel()`` by central differences, (2 P, parameters).

        A view's residuals depend only on its own pose, so one pose coordinate of all views is stepped at
        once: 2 x (intrinsics + 6) evaluations however many views there are.
        """
        n = self.n_intrinsics
        jacobian = np.zeros((2 * len(self.pixels), x.size))
        rows = np.arange(2 * len(self.pixels))
        view_of_row = np.repeat(self.point_view, 2)
        for column in range(n + 6):
            step = 1e-6 * max(1.0, abs(float(x[column])))
            delta = np.zeros_like(x)
            if column < n:
                delta[column] = step
            else:
                delta[n + column - n :: 6] = step
            derivative = (self.errors(x + delta) - self.errors(x - delta)).ravel() / (2 * step)
            if column < n:
                jacobian[:, column] = derivative
            else:
                jacobian[rows, n + 6 * view_of_row + column - n] = derivative
        return jacobian


def _refine(
    board: Board, views: Sequence[ViewDetection], K: np.ndarray, dist: np.ndarray, k3_free: bool
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`_refine_views` on the views whose pose can be fitted under the starting intrinsics.

    A view without a pose (a near edge-on or nearly collinear one) is left out with a per-view RMS of
    infinity, so the caller rejects it, instead of failing the camera's whole calibration.
    """
    objects = board.object_points()
    fittable = [i for i, view in enumerate(views) if _view_pose(objects[view.ids], view.pixels, K, dist) is not None]
    if len(fittable) < _MIN_INTRINSIC_VIEWS:
        return None
    result = _refine_views(board, [views[i] for i in fittable], K, dist, k3_free)
    if result is None:
        return None
    rms, K_out, dist_out, kept_per_view = result
    per_view = np.full(len(views), np.inf)
    per_view[fittable] = kept_per_view
    return rms, K_out, dist_out, per_view


def _refine_views(
    board: Board, views: Sequence[ViewDetection], K: np.ndarray, dist: np.ndarray, k3_free: bool
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """Least-squares intrinsics from a starting K and dist: RMS, K, dist (5,), per-view RMS (V,); None if stuck.

    Every view's pose starts from :func:`_view_pose` under the starting intrinsics; then all are solved
    jointly (trust-region reflective with the sparse Jacobian). Views whose other IPPE pose fits better
    under the solution are switched and the solve repeated once, so no view stays in the mirror-image
    local minimum that planar poses have.
    """
    from scipy.optimize import least_squares

    objects = board.object_points()
    object_points = [np.ascontiguousarray(objects[view.ids]) for view in views]
    problem = _IntrinsicProblem(
        object_points=np.concatenate(object_points),
        pixels=np.concatenate([view.pixels for view in views]),
        point_view=np.repeat(np.arange(len(views)), [view.ids.size for view in views]),
        n_views=len(views),
        k3_free=k3_free,
    )
    intrinsics = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(dist, float).ravel()[:5]])
    intrinsics = np.concatenate([intrinsics, np.zeros(max(0, 9 - intrinsics.size))])[: problem.n_intrinsics]
    poses: list[np.ndarray] | None = None
    for _ in range(2):
        K_now, dist_now, _ = problem.split(np.concatenate([intrinsics, np.zeros(6 * len(views))]))
        fitted = [_view_pose(points, view.pixels, K_now, dist_now) for points, view in zip(object_points, views,
                                                                                             strict=True)]
        if any(pose is None for pose in fitted):
            return None
        candidates = [pose[0] for pose in fitted]  # type: ignore[index]
        if poses is not None:
            current = problem.errors(np.concatenate([intrinsics, np.concatenate(poses)]))
            per_view = np.sqrt(np.bincount(problem.point_view, np.sum(current**2, axis=1)) /
                               np.bincount(problem.point_view))
            switched = [v for v in range(len(views)) if fitted[v][1] < per_view[v] - 1e-9]  # type: ignore[index]
            if not switched:
                break
            poses = [candidates[v] if v in switched else poses[v] for v in range(len(views))]
        else:
            poses = candidates
        result = least_squares(
            lambda x: problem.errors(x).ravel(),
            np.concatenate([intrinsics, np.concatenate(poses)]),
            jac=problem.jacobian,
            method="lm",
            x_scale="jac",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            max_nfev=500,
        )
        intrinsics = result.x[: problem.n_intrinsics]
        poses = list(result.x[problem.n_intrinsics :].reshape(-1, 6))
    x = np.concatenate([intrinsics, np.concatenate(poses)])
    errors = np.sum(problem.errors(x) ** 2, axis=1)
    K_out, dist_out, _ = problem.split(x)
    if not (np.isfinite(errors).all() and K_out[0, 0] > 0 and K_out[1, 1] > 0):
        return None
    per_view = np.sqrt(np.bincount(problem.point_view, errors) / np.bincount(problem.point_view))
    return float(np.sqrt(np.mean(errors))), K_out, dist_out, per_view


def _calibrate(
    board: Board,
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    k3_free: bool,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Intrinsics of one camera: RMS, K (3, 3), dist (5,), per-view RMS (V,).

    Without ``start``, two starting points are refined and the better result kept: OpenCV's closed-form
    start on all views (Zhang's homography method inside ``cv2.calibrateCamera``) and the same on the views
    that show at least 60 % of the corners (partial views with few corners make the closed form unstable).
    ``cv2.calibrateCamera`` itself is only the start: its default (Schur) engine in OpenCV 5 diverges on
    some sets with partial ChArUco views (8 % focal-length error on the sample's cam3) and its Bouguet
    engine is ten times slower, so the joint least-squares solve is :func:`_refine`.
    """
    if start is not None:
        starts = [start]
    else:
        objects = board.object_points()
        flags = 0 if k3_free else cv2.CALIB_FIX_K3
        subsets = [list(views)]
        large = [view for view in views if view.ids.size >= 0.6 * board.corner_count]
        if _MIN_INTRINSIC_VIEWS <= len(large) < len(views):
            subsets.append(large)
        starts = []
        for subset in subsets:
            try:
                _, K, dist, _, _ = cv2.calibrateCamera(
                    [objects[view.ids].astype(np.float64) for view in subset],
                    [view.pixels.astype(np.float64) for view in subset],
                    image_size, None, None, flags=flags,
                )
            except cv2.error:
                continue
            starts.append((K, dist.ravel()[:5] if k3_free else np.concatenate([dist.ravel()[:4], [0.0]])))
    results = [result for K, dist in starts if (result := _refine(board, views, K, dist, k3_free)) is not None]
    if not results and start is None:
        # A plain pinhole guess as the last resort: the focal length of a 60 deg horizontal field of view.
        width, height = image_size
        focal = width / (2 * math.tan(math.radians(30)))
        K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
        results = [result for result in [_refine(board, views, K, np.zeros(5), k3_free)] if result is not None]
    best = min(results, key=lambda result: result[0], default=None)
    if best is None:
        raise CalibrationInputError("no intrinsic calibration fits the board views (check the board definition)")
    return best


def _pnp_residuals(board: Board, view: ViewDetection, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Reprojection residual lengths of one view after fitting its pose alone (PnP), shape (M,) px."""
    objects = board.object_points()[view.ids].astype(np.float64)
    pixels = view.pixels.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(objects, pixels, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(objects, pixels, K, dist)
    if not ok:
        return np.full(len(objects), np.inf)
    rvec, tvec = cv2.solvePnPRefineLM(objects, pixels, K, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(objects, rvec, tvec, K, dist)
    return np.linalg.norm(projected.reshape(-1, 2) - pixels, axis=1)


def _holdout_rms(
    board: Board,
    views: Sequence[ViewDetection],
    image_size: tuple[int, int],
    k3_free: bool,
    start: tuple[np.ndarray, np.ndarray],
    seed: int,
) -> float:
    """RMS with which intrinsics fitted on 3/4 of the views predict the other quarter (4-fold).

    Each fold's fit starts from ``start`` (K, dist: the fit of the same model on all views), which makes it
    converge in a few steps.
    """
    K_all, dist_all = start
    folds = np.random.default_rng([seed, 3]).permutation(len(views)) % _K3_FOLDS
    squared, count = 0.0, 0
    for fold in range(_K3_FOLDS):
        train = [view for view, f in zip(views, folds, strict=True) if f != fold]
        test = [view for view, f in zip(views, folds, strict=True) if f == fold]
        _, K, dist, _ = _calibrate(board, train, image_size, k3_free, start=(K_all, dist_all))
        for view in test:
            residuals = _pnp_residuals(board, view, K, dist)
            squared += float(np.sum(residuals**2))
            count += residuals.size
    return math.sqrt(squared / count)


def calibrate_intrinsics(
    board: Board, views: Sequence[ViewDetection], image_size: tuple[int, int], name: str, seed: int = 0
) -> IntrinsicFit:
    """Intrinsic calibration of one camera from its board views (``cv2.calibrateCamera``).

    Parameters
    ----------
    board : Board
    views : sequence of ViewDetection
        Usable views (found, passed :func:`view_problem`), in frame order.
    image_size : tuple of int
        ``(width, height)``.
    name : str
        Camera name.
    seed : int
        Seeds the folds of the ``k3`` check.

    Returns
    -------
    IntrinsicFit

    Raises
    ------
    CalibrationInputError
        Fewer than 4 usable views.

    Notes
    -----
    1. Up to 40 views are chosen greedily for coverage of the image (:func:`_select_for_coverage`).
    2. ``k3`` (the sixth-order radial term) is fixed at zero unless freeing it lowers the 4-fold held-out
       prediction RMS (each held-out view's pose fitted alone by PnP with the fold's intrinsics) by at
       least 1 %: a free ``k3`` fits the training views a little better almost always, but only a lens
       that needs it (wide angle, strong distortion) predicts new views better, and an unneeded ``k3``
       extrapolates badly outside the covered part of the image. Checked with at least 8 views.
    3. Views whose per-view RMS is over three times the median are dropped (blurred images, misdetected
       corners), once, and the camera is calibrated again. The skew is zero, the aspect ratio free.

    References
    ----------
    Zhang 2000 (see the module references); OpenCV ``calibrateCamera``.
    """
    if len(views) < _MIN_INTRINSIC_VIEWS:
        raise CalibrationInputError(
            f"camera {name}: only {len(views)} usable board views, intrinsics need at least {_MIN_INTRINSIC_VIEWS} "
            f"(record more, with the board tilted 30-50 deg in different directions)"
        )
    selected_indices = _select_for_coverage(views, image_size, _MAX_INTRINSIC_VIEWS)
    selected = [views[index] for index in selected_indices]
    unused = tuple(view.frame for index, view in enumerate(views) if index not in set(selected_indices))
    fits = {False: _calibrate(board, selected, image_size, False)}
    holdout = (math.nan, math.nan)
    if len(selected) >= _K3_MIN_VIEWS:
        fits[True] = _calibrate(board, selected, image_size, True)
        holdout = tuple(  # type: ignore[assignment]
            _holdout_rms(board, selected, image_size, free, (fits[free][1], fits[free][2]), seed)
            for free in (False, True)
        )
    k3_free = bool(holdout[1] < (1.0 - _K3_MIN_GAIN) * holdout[0])
    rms, K, dist, per_view = fits[k3_free]
    median = float(np.median(per_view))
    too_high = per_view > _REJECT_FACTOR * median
    rejected: dict[int, str] = {}
    dropped: dict[int, int] = {}
    if too_high.any() and len(selected) - int(too_high.sum()) >= _MIN_INTRINSIC_VIEWS:
        kept = []
        for view, error, high in zip(selected, per_view, too_high, strict=True):
            cleaned = _without_outlier_corners(board, view, K, dist, _REJECT_FACTOR * median) if high else view
            if cleaned is None:
                rejected[view.frame] = f"per-view RMS {error:.3g} px > {_REJECT_FACTOR:g} x median {median:.3g} px"
                continue
            if cleaned is not view:
                dropped[view.frame] = view.ids.size - cleaned.ids.size
                log.info("camera %s frame %d: %d outlier corners dropped (per-view RMS %.3g px)", name, view.frame,
                         dropped[view.frame], error)
            kept.append(cleaned)
        selected = kept
        rms, K, dist, per_view = _calibrate(board, selected, image_size, k3_free, start=(K, dist))
    coverage = np.sum([_cell_histogram(view.pixels, image_size) for view in selected], axis=0)
    camera = Camera(name, image_size, K, dist if k3_free else dist[:4], rms_px=rms)
    return IntrinsicFit(
        camera=camera,
        rms_px=rms,
        used=tuple(view.frame for view in selected),
        rejected=rejected,
        unused=unused,
        k3_free=k3_free,
        holdout_rms_px=holdout,
        coverage=float(np.mean(coverage > 0)),
        per_view_rms_px={view.frame: float(e) for view, e in zip(selected, per_view, strict=True)},
        dropped_corners=dropped,
    )


def _known_intrinsics_rejections(
    board: Board, views: Sequence[ViewDetection], camera: Camera
) -> tuple[dict[int, str], dict[int, float]]:
    """With given intrinsics: per-view PnP RMS, and the views over three times the median (as for a fit)."""
    per_view = {
        view.frame: float(np.sqrt(np.mean(_pnp_residuals(board, view, camera.K, camera.dist) ** 2))) for view in views
    }
    median = float(np.median(list(per_view.values()))) if per_view else math.nan
    rejected = {
        frame: f"per-view RMS {error:.3g} px > {_REJECT_FACTOR:g} x median {median:.3g} px (given intrinsics)"
        for frame, error in per_view.items()
        if error > _REJECT_FACTOR * median
    }
    return rejected, per_view


# --------------------------------------------------------------------------------------------------
# Hold-out and metric check


def _frame_cameras(views: Mapping[str, Sequence[ViewDetection]]) -> dict[int, list[str]]:
    """Frame -> cameras whose view of it has enough corners to link cameras, ascending frames."""
    cameras: dict[int, list[str]] = {}
    for name, camera_views in views.items():
        for view in camera_views:
            if view.ids.size >= _GRAPH_MIN_CORNERS:
                cameras.setdefault(view.frame, []).append(name)
    return dict(sorted(cameras.items()))


def _components(names: Sequence[str], frame_cameras: Mapping[int, Sequence[str]]) -> int:
    parent = {name: name for name in names}

    def root(name: str) -> str:
        while parent[name] != name:
            parent[name] = parent[parent[name]]
            name = parent[name]
        return name

    for cameras in frame_cameras.values():
        for other in cameras[1:]:
            parent[root(other)] = root(cameras[0])
    return len({root(name) for name in names})


def choose_holdout(
    views: Mapping[str, Sequence[ViewDetection]], seed: int, keep: frozenset[int] = frozenset()
) -> list[int]:
    """Frames to set aside for the metric check: about 15 % of those seen by two or more cameras.

    Parameters
    ----------
    views : dict of str to list of ViewDetection
        Usable views per camera.
    seed : int
        Seeds the choice.
    keep : set of int
        Frames that must stay in the calibration (e.g. the origin frame).

    Returns
    -------
    frames : list of int
        Ascending. Empty with fewer than 6 multi-camera frames. A frame is only held out if every camera
        keeps at least three quarters of its views (and at least 4), at least 3 frames shared with other
        cameras (or all it had), and the cameras stay as connected as before.
    """
    frame_cameras = _frame_cameras(views)
    candidates = [frame for frame, cameras in frame_cameras.items() if len(cameras) >= 2 and frame not in keep]
    if len(candidates) < _MIN_FRAMES_FOR_HOLDOUT:
        return []
    target = max(1, int(_HOLDOUT_FRACTION * len(candidates)))
    names = list(views)
    counts = {name: len(camera_views) for name, camera_views in views.items()}
    minimum = {name: max(_MIN_INTRINSIC_VIEWS, math.ceil(0.75 * count)) for name, count in counts.items()}

    def shared(frames: Mapping[int, Sequence[str]]) -> dict[str, int]:
        result = dict.fromkeys(names, 0)
        for cameras in frames.values():
            if len(cameras) >= 2:
                for name in cameras:
                    result[name] += 1
        return result

    needed_shared = {name: min(_MIN_SHARED_AFTER_HOLDOUT, n) for name, n in shared(frame_cameras).items()}
    components = _components(names, frame_cameras)
    remaining = dict(frame_cameras)
    held: list[int] = []
    for index in np.random.default_rng([seed, 5]).permutation(len(candidates)):
        frame = candidates[int(index)]
        trial = {f: cameras for f, cameras in remaining.items() if f != frame}
        trial_counts = dict(counts)
        for name in remaining[frame]:
            trial_counts[name] -= 1
        trial_shared = shared(trial)
        if (
            all(trial_counts[name] >= minimum[name] for name in names)
            and all(trial_shared[name] >= needed_shared[name] for name in names)
            and _components(names, trial) == components
        ):
            remaining, counts = trial, trial_counts
            held.append(frame)
            if len(held) == target:
                break
    return sorted(held)


@dataclass(frozen=True)
class MetricCheck:
    """Board square length recovered by triangulating the corners of board views.

    Attributes
    ----------
    frames : tuple of int
        Frames used (corners seen by at least two cameras).
    held_out : bool
        True when these frames were left out of the calibration (otherwise the check is optimistic).
    nominal_mm : float
        ``square_length`` of the board definition, mm.
    recovered_mm : float
        Mean over frames of the scale of the similarity fit of the board to the triangulated corners, times
        the nominal square length, mm.
    recovered_std_mm : float
        Its standard deviation over frames, mm.
    adjacent_mean_mm, adjacent_std_mm : float
        Mean and standard deviation of the distances between triangulated neighbouring corners, mm.
    n_adjacent : int
        Number of neighbour pairs.
    shape_rms_mm : float
        RMS distance of the triangulated corners from the fitted board (flatness and shape), mm.
    n_corners : int
        Triangulated corners.
    """

    frames: tuple[int, ...]
    held_out: bool
    nominal_mm: float
    recovered_mm: float
    recovered_std_mm: float
    adjacent_mean_mm: float
    adjacent_std_mm: float
    n_adjacent: int
    shape_rms_mm: float
    n_corners: int

    @property
    def error_mm(self) -> float:
        return self.recovered_mm - self.nominal_mm

    @property
    def error_percent(self) -> float:
        return 100.0 * self.error_mm / self.nominal_mm


def _similarity_fit(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray]:
    """Scale of the least-squares similarity ``target ≈ s R source + t`` (Umeyama 1991) and the residuals (N,)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    centred_source, centred_target = source - source_mean, target - target_mean
    u, singular, vt = np.linalg.svd(centred_target.T @ centred_source / len(source))
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    rotation = u @ np.diag(signs) @ vt
    scale = float(np.sum(singular * signs) / np.mean(np.sum(centred_source**2, axis=1)))
    fitted = scale * centred_source @ rotation.T + target_mean
    return scale, np.linalg.norm(fitted - target, axis=1)


def _neighbour_pairs(board: Board) -> np.ndarray:
    """Pairs of corner ids one square apart along x or y, shape (K, 2)."""
    columns = board.grid_squares[0] - 1
    rows = board.grid_squares[1] - 1
    grid = np.arange(rows * columns).reshape(rows, columns)
    return np.concatenate(
        [np.stack([grid[:, :-1].ravel(), grid[:, 1:].ravel()], axis=1),
         np.stack([grid[:-1].ravel(), grid[1:].ravel()], axis=1)]
    )


def triangulate_board(board: Board, rig: Rig, frame_views: Mapping[str, ViewDetection]) -> np.ndarray:
    """World positions of the board corners seen by two or more cameras in one frame, (N, 3), NaN elsewhere."""
    pixels = np.full((board.corner_count, len(rig), 2), np.nan)
    for index, name in enumerate(rig.names):
        view = frame_views.get(name)
        if view is not None:
            pixels[view.ids, index] = view.pixels
    return triangulate_rig(rig, pixels)


def metric_check(
    board: Board, rig: Rig, frames: Mapping[int, Mapping[str, ViewDetection]], held_out: bool
) -> MetricCheck | None:
    """Recover the board's square length by triangulating its corners with a calibrated rig.

    Parameters
    ----------
    board : Board
    rig : Rig
        The calibration.
    frames : dict of int to dict of str to ViewDetection
        Frame -> camera -> view (consistently numbered across cameras).
    held_out : bool
        Whether the frames were left out of the calibration (recorded in the result).

    Returns
    -------
    MetricCheck or None
        None when no frame has at least 4 corners seen by two cameras, not on one line.

    Notes
    -----
    Per frame, the corners are triangulated (DLT on undistorted coordinates, :func:`triangulate_rig`) and the
    board's corner grid fitted with a similarity transform (Umeyama 1991); the scale of that fit times the
    nominal square length is the frame's recovered square length. Unlike the reprojection error, this checks
    the metric scale and the 3D consistency of the cameras, independently of the data they were fitted to.

    References
    ----------
    Umeyama 1991 (see the module references).
    """
    objects = board.object_points()
    pairs = _neighbour_pairs(board)
    lengths, adjacent, residuals, used = [], [], [], []
    for frame, frame_views in sorted(frames.items()):
        points = triangulate_board(board, rig, frame_views)
        finite = np.isfinite(points).all(axis=1)
        if finite.sum() < 4:
            continue
        board_xy = objects[finite, :2]
        singular = np.linalg.svd(board_xy - board_xy.mean(axis=0), compute_uv=False)
        if singular[1] < _MIN_VIEW_SPREAD * singular[0]:
            continue
        scale, residual = _similarity_fit(objects[finite], points[finite])
        lengths.append(scale * board.square_length)
        residuals.append(residual)
        both = finite[pairs].all(axis=1)
        adjacent.append(np.linalg.norm(points[pairs[both, 0]] - points[pairs[both, 1]], axis=1))
        used.append(frame)
    if not used:
        return None
    distances = np.concatenate(adjacent)
    residual = np.concatenate(residuals)
    return MetricCheck(
        frames=tuple(used),
        held_out=held_out,
        nominal_mm=1000.0 * board.square_length,
        recovered_mm=1000.0 * float(np.mean(lengths)),
        recovered_std_mm=1000.0 * float(np.std(lengths)),
        adjacent_mean_mm=1000.0 * float(np.mean(distances)) if distances.size else math.nan,
        adjacent_std_mm=1000.0 * float(np.std(distances)) if distances.size else math.nan,
        n_adjacent=int(distances.size),
        shape_rms_mm=1000.0 * float(np.sqrt(np.mean(residual**2))),
        n_corners=int(residual.size),
    )


# --------------------------------------------------------------------------------------------------
# Report


@dataclass(frozen=True)
class ViewRecord:
    """What happened to one camera's view of one frame.

    Attributes
    ----------
    frame : int
    source : str
        Image file or ``<video>#<index>``.
    status : {"calibration", "held out", "rejected", "no board"}
        ``calibration``: used for the extrinsics (and the intrinsics when it is in ``intrinsics``).
    reason : str
        Why it was rejected; for a view used, the outlier corners left out of the intrinsic fit (else empty).
    corners : int
    attempt : str or None
        Detection attempt that found the board (:data:`DETECTION_ATTEMPTS`).
    intrinsics : bool
        Used by the camera's intrinsic calibration.
    """

    frame: int
    source: str
    status: str
    reason: str
    corners: int
    attempt: str | None
    intrinsics: bool = False


@dataclass(frozen=True)
class CameraReport:
    """Per-camera numbers of a calibration.

    Attributes
    ----------
    name, source : str
        Camera name; its folder or video.
    image_size : tuple of int
    views : tuple of ViewRecord
        Every frame read, ascending.
    intrinsic_rms_px : float or None
        RMS of the per-camera intrinsic calibration (None with given intrinsics).
    k3_free : bool or None
        Whether k3 was estimated (None with given intrinsics).
    k3_holdout_rms_px : tuple of float
        Held-out prediction RMS with k3 fixed and free (NaN when not checked).
    coverage : float
        Share of the image's coverage cells holding a corner of the calibration views.
    camera : Camera
        The final camera (intrinsics after the bundle adjustment, pose in the world).
    rms_px, median_px, p95_px : float
        Reprojection error of its inlier corners after the bundle adjustment, px (NaN without any).
    n_outliers : int
        Corners the bundle adjustment's robust loss rejected.
    """

    name: str
    source: str
    image_size: tuple[int, int]
    views: tuple[ViewRecord, ...]
    intrinsic_rms_px: float | None
    k3_free: bool | None
    k3_holdout_rms_px: tuple[float, float]
    coverage: float
    camera: Camera
    rms_px: float
    median_px: float
    p95_px: float
    n_outliers: int

    def count(self, status: str) -> int:
        return sum(record.status == status for record in self.views)

    @property
    def detected(self) -> int:
        return sum(record.attempt is not None for record in self.views)

    @property
    def intrinsic_views(self) -> int:
        return sum(record.intrinsics for record in self.views)

    def frames_with(self, word: str) -> list[int]:
        """Frames whose detection attempt contains ``word`` ("inverted" or "mirrored")."""
        return [record.frame for record in self.views if record.attempt and word in record.attempt]


@dataclass(frozen=True)
class PairReport:
    """Reprojection error of two cameras' inlier corners in the frames both see, px."""

    cameras: tuple[str, str]
    shared_frames: int
    median_px: float
    p95_px: float


@dataclass(frozen=True)
class CalibrationReport:
    """The result of :func:`calibrate_boards`; ``str()`` is the terminal summary, :meth:`to_markdown` the report file.

    Attributes
    ----------
    boards_dir : str
    outputs : tuple of str
        Files written.
    board : Board
    origin : str
        How the world frame is defined.
    origin_frame : int or None
        The frame whose board is the world frame (``origin="board"``), else None.
    intrinsics_given : bool
        Known intrinsics were kept fixed.
    refine_intrinsics : bool
        The bundle adjustment refined the intrinsics.
    seed, max_frames : int
    cameras : tuple of CameraReport
        In rig order.
    pairs : tuple of PairReport
    graph : str
        The camera graph: which camera is placed through which (spanning tree), with shared views.
    tree : tuple of (str, str)
        Spanning-tree edges (parent, child).
    metric : MetricCheck or None
    iterations : int
    cost_initial, cost_final : float
        Bundle-adjustment cost (robust loss), before and after.
    warnings : tuple of str
        Problems with the fix to each.
    rig : Rig
        The calibration.
    """

    boards_dir: str
    outputs: tuple[str, ...]
    board: Board
    origin: str
    origin_frame: int | None
    intrinsics_given: bool
    refine_intrinsics: bool
    seed: int
    max_frames: int
    cameras: tuple[CameraReport, ...]
    pairs: tuple[PairReport, ...]
    graph: str
    tree: tuple[tuple[str, str], ...]
    metric: MetricCheck | None
    iterations: int
    cost_initial: float
    cost_final: float
    warnings: tuple[str, ...]
    rig: Rig

    @property
    def rms_px(self) -> float:
        """RMS of all cameras' inlier reprojection errors after the bundle adjustment, px."""
        squares = [(c.rms_px**2, c.count("calibration")) for c in self.cameras if math.isfinite(c.rms_px)]
        weights = sum(n for _, n in squares)
        return math.sqrt(sum(s * n for s, n in squares) / weights) if weights else math.nan

    def to_dict(self) -> dict:
        """The report's numbers as plain JSON-compatible types (NaN as None)."""

        def number(value: float | None) -> float | None:
            return None if value is None or not math.isfinite(value) else float(value)

        metric = None
        if self.metric is not None:
            m = self.metric
            metric = {
                "frames": list(m.frames),
                "held_out": m.held_out,
                "nominal_mm": number(m.nominal_mm),
                "recovered_mm": number(m.recovered_mm),
                "recovered_std_mm": number(m.recovered_std_mm),
                "error_mm": number(m.error_mm),
                "error_percent": number(m.error_percent),
                "adjacent_mean_mm": number(m.adjacent_mean_mm),
                "adjacent_std_mm": number(m.adjacent_std_mm),
                "shape_rms_mm": number(m.shape_rms_mm),
                "corners": m.n_corners,
            }
        return {
            "boards_dir": self.boards_dir,
            "board": self.board.to_dict(),
            "origin": self.origin,
            "origin_frame": self.origin_frame,
            "intrinsics_given": self.intrinsics_given,
            "refine_intrinsics": self.refine_intrinsics,
            "seed": self.seed,
            "cameras": [
                {
                    "name": c.name,
                    "images": len(c.views),
                    "detected": c.detected,
                    "calibration_views": c.count("calibration"),
                    "intrinsic_views": c.intrinsic_views,
                    "held_out_views": c.count("held out"),
                    "rejected_views": c.count("rejected"),
                    "inverted_frames": c.frames_with("inverted"),
                    "mirrored_frames": c.frames_with("mirrored"),
                    "intrinsic_rms_px": number(c.intrinsic_rms_px),
                    "k3_free": c.k3_free,
                    "coverage": number(c.coverage),
                    "rms_px": number(c.rms_px),
                    "median_px": number(c.median_px),
                    "p95_px": number(c.p95_px),
                    "outliers": c.n_outliers,
                }
                for c in self.cameras
            ],
            "pairs": [
                {"cameras": list(p.cameras), "shared_frames": p.shared_frames, "median_px": number(p.median_px),
                 "p95_px": number(p.p95_px)}
                for p in self.pairs
            ],
            "tree": [list(edge) for edge in self.tree],
            "metric_check": metric,
            "bundle_adjustment": {
                "iterations": self.iterations,
                "cost_initial": number(self.cost_initial),
                "cost_final": number(self.cost_final),
            },
            "warnings": list(self.warnings),
        }

    def _metric_line(self) -> str:
        m = self.metric
        if m is None:
            if len(self.cameras) == 1:
                return "metric check: needs two cameras"
            return "metric check: not possible (no frame with corners seen by two cameras)"
        which = "held-out" if m.held_out else "calibration (none could be held out)"
        return (
            f"metric check on {len(m.frames)} {which} frames: square length {m.recovered_mm:.3f} mm "
            f"(± {m.recovered_std_mm:.3f}) vs {m.nominal_mm:g} mm, error {m.error_mm:+.3f} mm "
            f"({m.error_percent:+.2f} %)"
        )

    def __str__(self) -> str:
        lines = [f"calibrated {len(self.cameras)} cameras from {self.boards_dir} ({describe_board(self.board)})"]
        for c in self.cameras:
            intrinsic = "given" if c.intrinsic_rms_px is None else f"{c.intrinsic_rms_px:.3f} px"
            lines.append(
                f"  {c.name}: {c.count('calibration')}/{len(c.views)} views, intrinsic RMS {intrinsic}, "
                f"after adjustment RMS {c.rms_px:.3f} px (median {c.median_px:.3f}, p95 {c.p95_px:.3f}), "
                f"f {c.camera.K[0, 0]:.1f} px"
            )
        lines.append(f"  reprojection RMS, all cameras: {self.rms_px:.3f} px")
        lines.append("  " + self._metric_line())
        lines.append("  camera graph: " + "; ".join(self.graph.splitlines()))
        lines += [f"  warning: {warning}" for warning in self.warnings]
        if self.outputs:
            lines.append("  wrote " + ", ".join(self.outputs))
        return "\n".join(lines)

    def to_markdown(self) -> str:
        """The report as Markdown (``<out>.report.md``)."""

        def px(value: float | None) -> str:
            return "–" if value is None or not math.isfinite(value) else f"{value:.3f}"

        def frames(values: Sequence[int]) -> str:
            return ", ".join(str(v) for v in values) if values else "–"

        out = [
            "# mvcap calibration report",
            "",
            f"- input: `{self.boards_dir}`",
            f"- board: {describe_board(self.board)}",
            f"- world frame: {self.origin}",
            f"- intrinsics: {'given, kept fixed' if self.intrinsics_given else 'calibrated per camera'}"
            f"{', refined in the bundle adjustment' if self.refine_intrinsics else ''}",
            f"- seed {self.seed}, at most {self.max_frames} frames per camera",
            f"- outputs: {', '.join(f'`{name}`' for name in self.outputs) or '–'}",
            "",
            "## Warnings",
            "",
        ]
        out += [f"- {warning}" for warning in self.warnings] or ["None."]
        out += [
            "",
            "## Detections",
            "",
            "| camera | source | image | frames read | board found | calibration | intrinsics | held out | "
            "rejected | inverted | mirrored |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in self.cameras:
            out.append(
                f"| {c.name} | `{c.source}` | {c.image_size[0]}x{c.image_size[1]} | {len(c.views)} | {c.detected} | "
                f"{c.count('calibration')} | {c.intrinsic_views if c.intrinsic_rms_px is not None else '–'} | "
                f"{c.count('held out')} | {c.count('rejected')} | {len(c.frames_with('inverted'))} | "
                f"{len(c.frames_with('mirrored'))} |"
            )
        unusual = [
            (c.name, word, c.frames_with(word)) for c in self.cameras for word in ("inverted", "mirrored")
            if c.frames_with(word)
        ]
        out += ["", "Frames that needed an inverted or mirrored image to find the board:", ""]
        out += [f"- {name}, {word}: {frames(values)}" for name, word, values in unusual] or ["- none"]
        out += ["", "Views not used, and why:", ""]
        skipped = []
        for c in self.cameras:
            missing = [r.frame for r in c.views if r.status == "no board"]
            if missing:
                listed = ", ".join(map(str, missing[:30])) + (" ..." if len(missing) > 30 else "")
                skipped.append(f"- {c.name}: no board found in {len(missing)} frames ({listed})")
            skipped += [
                f"- {c.name} frame {r.frame} (`{Path(r.source).name}`): {r.reason}"
                for r in c.views if r.status == "rejected"
            ]
        out += skipped or ["- none"]
        trimmed = [f"- {c.name} frame {r.frame} (`{Path(r.source).name}`): {r.reason}"
                   for c in self.cameras for r in c.views if r.status == "calibration" and r.reason]
        if trimmed:
            out += ["", "Views kept without a few misdetected corners:", "", *trimmed]
        out += [
            "",
            "## Intrinsics",
            "",
            "| camera | views | intrinsic RMS (px) | k3 | held-out RMS k3 fixed / free (px) | coverage | fx | fy | cx "
            "| cy | dist |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in self.cameras:
            K = c.camera.K
            if c.intrinsic_rms_px is None:
                k3, holdout, views, coverage = "given", "–", "–", "–"
            else:
                k3 = "free" if c.k3_free else "fixed at 0"
                holdout = f"{px(c.k3_holdout_rms_px[0])} / {px(c.k3_holdout_rms_px[1])}"
                views, coverage = str(c.intrinsic_views), f"{100 * c.coverage:.0f} %"
            dist = ", ".join(f"{value:.5g}" for value in c.camera.dist)
            out.append(
                f"| {c.name} | {views} | {px(c.intrinsic_rms_px)} | {k3} | {holdout} | {coverage} | {K[0, 0]:.2f} | "
                f"{K[1, 1]:.2f} | {K[0, 2]:.2f} | {K[1, 2]:.2f} | {dist} |"
            )
        out += [
            "",
            "Intrinsics in the table are the final ones (after the bundle adjustment"
            f"{', which refined them' if self.refine_intrinsics else ''}); the RMS is that of the per-camera fit.",
            "",
            "## Reprojection error after bundle adjustment",
            "",
            f"Cost {self.cost_initial:.6g} -> {self.cost_final:.6g} in {self.iterations} iterations; all cameras: "
            f"RMS {px(self.rms_px)} px.",
            "",
            "| camera | RMS (px) | median (px) | p95 (px) | outlier corners | centre x, y, z (m) |",
            "|---|---|---|---|---|---|",
        ]
        for c in self.cameras:
            centre = ", ".join(f"{value:.4f}" for value in c.camera.center)
            out.append(
                f"| {c.name} | {px(c.rms_px)} | {px(c.median_px)} | {px(c.p95_px)} | {c.n_outliers} | {centre} |"
            )
        out += ["", "| pair | shared frames | median (px) | p95 (px) | distance (mm) |", "|---|---|---|---|---|"]
        for p in self.pairs:
            a, b = (self.rig[name] for name in p.cameras)
            distance = 1000 * float(np.linalg.norm(a.center - b.center))
            out.append(
                f"| {p.cameras[0]}–{p.cameras[1]} | {p.shared_frames} | {px(p.median_px)} | {px(p.p95_px)} | "
                f"{distance:.2f} |"
            )
        out += ["", "## Camera graph", "", "```", self.graph, "```", "", "## Metric check", "", self._metric_line()]
        if self.metric is not None:
            m = self.metric
            out += [
                "",
                f"- frames: {frames(m.frames)}",
                f"- neighbouring corners: {m.adjacent_mean_mm:.3f} ± {m.adjacent_std_mm:.3f} mm over {m.n_adjacent} "
                "pairs",
                f"- shape: the {m.n_corners} triangulated corners lie {m.shape_rms_mm:.3f} mm RMS from the fitted "
                "board",
            ]
        return "\n".join(out) + "\n"


def _quantiles(values: np.ndarray) -> tuple[float, float, float]:
    """RMS, median, 95th percentile of error magnitudes; NaN for none."""
    if values.size == 0:
        return math.nan, math.nan, math.nan
    return float(np.sqrt(np.mean(values**2))), float(np.median(values)), float(np.percentile(values, 95))


# --------------------------------------------------------------------------------------------------
# Foxglove output


def _color(name: str) -> Color:
    r, g, b, a = COLORS[name]
    return Color(r=r, g=g, b=b, a=a)


def _stamp(time_ns: int) -> Timestamp:
    seconds, nanos = divmod(int(time_ns), 1_000_000_000)
    return Timestamp(seconds=seconds, nanos=nanos)


def _preview_size(view: ViewDetection) -> tuple[int, int]:
    width, height = view.image_size
    return round(width * view.preview_scale), round(height * view.preview_scale)


def _to_preview(pixels: np.ndarray, view: ViewDetection) -> np.ndarray:
    """Image pixels -> preview pixels (pixel centres at integers in both), shape (..., 2)."""
    scale = np.array(_preview_size(view)) / np.array(view.image_size)
    return (pixels + 0.5) * scale - 0.5


def _preview_camera(camera: Camera, view: ViewDetection) -> Camera:
    """The camera of the preview image: K scaled to its size (distortion is in normalised units, unchanged)."""
    size = _preview_size(view)
    sx, sy = size[0] / camera.width, size[1] / camera.height
    K = camera.K
    scaled = np.array(
        [[sx * K[0, 0], sx * K[0, 1], sx * (K[0, 2] + 0.5) - 0.5], [0.0, sy * K[1, 1], sy * (K[1, 2] + 0.5) - 0.5],
         [0.0, 0.0, 1.0]]
    )
    return camera.replace(image_size=size, K=scaled)


def _add_points(message: ImageAnnotations, stamp: Timestamp, pixels: np.ndarray, color: str, radius: float) -> None:
    if not len(pixels):
        return
    annotation = message.points.add(
        timestamp=stamp, type=PointsAnnotation.POINTS, outline_color=_color(color), thickness=radius
    )
    for x, y in pixels.tolist():
        annotation.points.add(x=x, y=y)


def _view_annotations(
    stamp: Timestamp, view: ViewDetection, record: ViewRecord, reprojected: np.ndarray | None
) -> ImageAnnotations:
    """Detected corners (blue: used, vermillion: rejected), reprojected calibration corners (yellow), a caption."""
    message = ImageAnnotations(timestamp=stamp)
    detected = _to_preview(view.pixels, view)
    _add_points(message, stamp, detected, "outlier" if record.status == "rejected" else "detected", _CORNER_RADIUS_PX)
    if reprojected is not None:
        inside = np.isfinite(reprojected).all(axis=1)
        _add_points(message, stamp, _to_preview(reprojected[inside], view), "reprojected", _CORNER_RADIUS_PX / 2)
    if record.status == "no board":
        caption = f"{view.camera} frame {view.frame}: no board found"
    else:
        how = "" if record.attempt == "plain" else f", found {record.attempt}"
        state = f"rejected: {record.reason}" if record.status == "rejected" else record.status
        caption = f"{view.camera} frame {view.frame}: {record.corners} corners{how}; {state}"
    message.texts.add(
        timestamp=stamp,
        position=Point2(x=8.0, y=20.0),
        text=caption,
        font_size=14.0,
        text_color=_color("frustum"),
        background_color=_color("legend_background"),
    )
    return message


def _board_entity(update: SceneUpdate, stamp: Timestamp, entity_id: str, points: np.ndarray | None,
                  color: str, outline: np.ndarray | None = None) -> None:
    """Spheres at ``points`` (N, 3) (and a line loop through ``outline`` (4, 3)), or a deletion when empty."""
    finite = np.zeros((0, 3)) if points is None else points[np.isfinite(points).all(axis=1)]
    if not len(finite):
        update.deletions.add(timestamp=stamp, type=SceneEntityDeletion.MATCHING_ID, id=entity_id)
        return
    entity = update.entities.add(timestamp=stamp, frame_id=WORLD_FRAME, id=entity_id, frame_locked=False)
    entity.lifetime.SetInParent()
    for x, y, z in finite.tolist():
        entity.spheres.add(
            pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0)),
            size=Vector3(x=_CORNER_SPHERE_M, y=_CORNER_SPHERE_M, z=_CORNER_SPHERE_M),
            color=_color(color),
        )
    if outline is not None:
        line = entity.lines.add(
            type=LinePrimitive.LINE_LOOP,
            pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
            thickness=_BOARD_LINE_M,
            color=_color(color),
        )
        for x, y, z in outline.tolist():
            line.points.add(x=x, y=y, z=z)


def _write_mcap(
    path: Path,
    board: Board,
    rig: Rig,
    detections: Mapping[str, Sequence[ViewDetection]],
    records: Mapping[tuple[str, int], ViewRecord],
    board_poses: Mapping[int, np.ndarray],
    triangulated: Mapping[int, np.ndarray],
    report: dict,
) -> None:
    """``<out>.mcap``: images, detections and reprojections, camera poses and frustums, triangulated boards."""
    objects = board.object_points()
    width, height = board.size
    sheet = np.array([[0.0, 0.0, 0.0], [width, 0.0, 0.0], [width, height, 0.0], [0.0, height, 0.0]])
    frames = sorted({view.frame for views in detections.values() for view in views})
    with McapWriter(path) as writer:
        writer.add_metadata("mvcap.calibrate", {"board": describe_board(board), "origin": str(report["origin"])})
        writer.write_protobuf("/tf", rig_transforms(rig, 0), 0)
        scale = float(np.median(np.linalg.norm(rig.centers - rig.centers.mean(axis=0), axis=1))) if len(rig) > 1 else 1
        writer.write_protobuf(CAMERAS_SCENE_TOPIC, camera_frustums(rig, 0, depth=max(0.05, 0.15 * scale)), 0)
        writer.write_json(REPORT_TOPIC, "mvcap.CalibrationReport", {"type": "object"}, report, 0)
        for name in rig.names:
            if detections[name]:
                preview_camera = _preview_camera(rig[name], detections[name][0])
                writer.write_protobuf(f"/{name}/calibration", camera_calibration(preview_camera, 0), 0)
        by_frame: dict[int, list[ViewDetection]] = {}
        for name in rig.names:
            for view in detections[name]:
                by_frame.setdefault(view.frame, []).append(view)
        for frame in frames:
            time_ns = frame * _FRAME_INTERVAL_NS
            stamp = _stamp(time_ns)
            pose = board_poses.get(frame)
            world = None if pose is None else objects @ pose[:3, :3].T + pose[:3, 3]
            for view in by_frame.get(frame, []):
                image = CompressedImage(timestamp=stamp, frame_id=view.camera, data=view.preview, format="jpeg")
                writer.write_protobuf(f"/{view.camera}/image", image, time_ns)
                reprojected = None if world is None else rig[view.camera].project(world)
                annotations = _view_annotations(stamp, view, records[(view.camera, frame)], reprojected)
                writer.write_protobuf(annotations_topic(view.camera), annotations, time_ns)
            update = SceneUpdate()
            _board_entity(update, stamp, "board/triangulated", triangulated.get(frame), "triangulated")
            outline = None if pose is None else sheet @ pose[:3, :3].T + pose[:3, 3]
            _board_entity(update, stamp, "board/adjusted", world, "fit", outline)
            writer.write_protobuf(BOARD_SCENE_TOPIC, update, time_ns)


# --------------------------------------------------------------------------------------------------
# The command


def output_paths(output: str | Path) -> dict[str, Path]:
    """The files :func:`calibrate_boards` writes for ``-o OUTPUT`` (a ``.yaml`` / ``.yml`` path).

    Returns
    -------
    paths : dict of str to Path
        ``calibration`` (OUTPUT), ``report`` (``<stem>.report.md``), ``mcap`` (``<stem>.mcap``) and ``log``
        (``<stem>.log``), all beside OUTPUT.
    """
    output = Path(output)
    if output.suffix.lower() not in (".yaml", ".yml"):
        raise CalibrationInputError(f"{output}: the calibration output must be a .yaml file (e.g. calib/rig.yaml)")
    return {
        "calibration": output,
        "report": output.with_suffix(".report.md"),
        "mcap": output.with_suffix(".mcap"),
        "log": output.with_suffix(".log"),
    }


class _LogBuffer(logging.Handler):
    """Collects the run's log lines; they are written beside the outputs only if the calibration succeeds."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


def _check_options(origin: str, origin_frame: int | None, max_frames: int, workers: int | None, seed: int) -> None:
    if origin not in ("camera", "board"):
        raise CalibrationInputError(f"--origin must be 'camera' or 'board', got {origin!r}")
    if origin_frame is not None:
        if isinstance(origin_frame, bool) or not isinstance(origin_frame, int) or origin_frame < 0:
            raise CalibrationInputError(f"--origin-frame must be a frame number, got {origin_frame!r}")
        if origin != "board":
            raise CalibrationInputError("--origin-frame needs --origin board")
    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
        raise CalibrationInputError(f"--max-frames must be a positive integer, got {max_frames!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise CalibrationInputError(f"--workers must be a positive integer, got {workers!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise CalibrationInputError(f"--seed must be a non-negative integer, got {seed!r}")


def calibrate_boards(
    boards_dir: str | Path,
    output: Path,
    *,
    board: Board | None = None,
    intrinsics: Rig | None = None,
    origin: str = "camera",
    origin_frame: int | None = None,
    refine_intrinsics: bool = True,
    export_anipose: Path | None = None,
    max_frames: int = 200,
    workers: int | None = None,
    seed: int = 0,
) -> CalibrationReport:
    """Calibrate a multi-camera rig from board images or videos (``mvcap calibrate``).

    Parameters
    ----------
    boards_dir : path
        ``board.yaml`` and one image folder or video per camera (see the module notes and
        ``docs/calibration.md``).
    output : path
        The calibration YAML to write (``.yaml``); the report, MCAP and log go beside it
        (:func:`output_paths`).
    board : Board, optional
        The board (e.g. from :func:`board_from_cli`); default ``boards_dir/board.yaml``.
    intrinsics : Rig, optional
        Known intrinsics (``--intrinsics``), kept fixed: only the extrinsics are solved. Must hold every
        camera of ``boards_dir``; its order is the rig's order.
    origin : {"camera", "board"}
        World frame: the first camera (rig order; sorted names without ``intrinsics``), or the board in
        ``origin_frame`` (origin at its first outer corner, x along its rows, z out of the printed face).
    origin_frame : int, optional
        With ``origin="board"``: the frame; default the frame seen by the most cameras (then most corners,
        then the lowest number).
    refine_intrinsics : bool
        Refine the intrinsics in the bundle adjustment (ignored with ``intrinsics``, which stay fixed).
    export_anipose : path, optional
        Also write anipose ``calibration.toml`` (translations in metres).
    max_frames : int
        At most this many frames are read per camera (:func:`select_frames`).
    workers : int, optional
        Detection threads (default: CPUs, at most 8).
    seed : int
        Seeds frame sampling, the hold-out and the k3 check folds.

    Returns
    -------
    CalibrationReport
        Also written as ``<stem>.report.md``; ``str(report)`` is the terminal summary.

    Raises
    ------
    CalibrationInputError
        Unusable input (one line naming the file or folder); nothing is written then.
    BoardError
        An impossible ``board.yaml``.
    """
    _check_options(origin, origin_frame, max_frames, workers, seed)
    paths = output_paths(output)
    buffer = _LogBuffer()
    root = logging.getLogger("mvcap")
    previous_level = root.level
    root.addHandler(buffer)
    if root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(logging.INFO)
    try:
        report = _run(
            Path(boards_dir), paths, board, intrinsics, origin, origin_frame, refine_intrinsics, export_anipose,
            max_frames, workers, seed,
        )
    finally:
        root.removeHandler(buffer)
        root.setLevel(previous_level)
    atomic_write_text(paths["log"], "\n".join(buffer.lines) + "\n")
    return report


def _no_board_error(
    board: Board, folder: Path, views: Sequence[ViewDetection], cameras: Mapping[str, CameraInput]
) -> CalibrationInputError:
    hint = _dictionary_hint(board, views, cameras) if board.type == "charuco" else _chessboard_hint(board, views,
                                                                                                     cameras)
    return CalibrationInputError(
        f"{folder}: no board found in any of its {len(views)} images (looked for a {describe_board(board)}; tried "
        f"the images as they are, inverted, mirrored, and inverted and mirrored); {hint}"
    )


def _warnings(
    cameras: Sequence[CameraReport], graph_shared: Mapping[tuple[str, str], int], tree: Sequence[tuple[str, str]],
    metric: MetricCheck | None, board_file: str, inconsistent: Mapping[str, Sequence[int]],
) -> list[str]:
    warnings = []
    for c in cameras:
        mirrored = c.frames_with("mirrored")
        if mirrored:
            warnings.append(
                f"camera {c.name}: {len(mirrored)} of {c.detected} board views were found only in the mirrored "
                f"image (frames {', '.join(map(str, mirrored[:10]))}{' ...' if len(mirrored) > 10 else ''}): the "
                f"calibration describes the un-mirrored camera, so un-mirror its images or keypoints (x -> W - 1 - x) "
                f"before using them with it, or turn the camera's mirror setting off"
            )
        if c.intrinsic_rms_px is not None:
            if c.coverage < _LOW_COVERAGE:
                warnings.append(
                    f"camera {c.name}: the board corners cover only {100 * c.coverage:.0f} % of the image; record "
                    f"views with the board near the image's edges and corners, where the lens distortion is largest"
                )
            if c.intrinsic_views < 10:
                warnings.append(
                    f"camera {c.name}: only {c.intrinsic_views} views for its intrinsics; record 15-30, with the "
                    f"board tilted 30-50 deg in different directions"
                )
            if c.intrinsic_rms_px > _HIGH_RMS_PX:
                warnings.append(
                    f"camera {c.name}: intrinsic RMS {c.intrinsic_rms_px:.2f} px is high; check focus and motion "
                    f"blur, that the board is flat, and that the lens has no stronger distortion than k1-k3 model"
                )
        if math.isfinite(c.rms_px) and c.rms_px > _HIGH_RMS_PX:
            fix = (
                "check that the --intrinsics are this camera's, at this resolution and focus"
                if c.intrinsic_rms_px is None
                else "check that the cameras' frames with one number are one instant (synchronised capture, a "
                "board held still)"
            )
            warnings.append(
                f"camera {c.name}: reprojection RMS {c.rms_px:.2f} px after the bundle adjustment is high; {fix}"
            )
        rejected = c.count("rejected")
        if c.detected and rejected > 0.25 * c.detected:
            warnings.append(
                f"camera {c.name}: {rejected} of {c.detected} board views were rejected (see 'Views not used'); "
                f"record sharper views showing more of the board"
            )
        if c.n_outliers > 0.01 * max(1, sum(r.corners for r in c.views if r.status == "calibration")):
            warnings.append(
                f"camera {c.name}: {c.n_outliers} corners are outliers of the bundle adjustment; look for motion "
                f"blur, a board that moved between cameras' exposures, or unsynchronised frame numbers"
            )
        if inconsistent.get(c.name):
            warnings.append(
                f"camera {c.name}: in frames {', '.join(map(str, inconsistent[c.name]))} the chessboard's corner "
                f"order agrees with no other camera's; those views were not used (check the frame numbering)"
            )
    for parent, child in tree:
        shared = graph_shared.get((parent, child), graph_shared.get((child, parent), 0))
        if shared < _FEW_SHARED_FRAMES:
            warnings.append(
                f"camera {child} is linked to the rig only through {parent}, by {shared} shared board "
                f"view{'s' if shared != 1 else ''}; record more frames where {child} and a neighbour both see the board"
            )
    if metric is None and len(cameras) > 1:
        warnings.append(
            "no metric check was possible: no frame shows the board to two cameras with enough corners; record "
            "frames where neighbouring cameras both see the whole board"
        )
    elif metric is not None:
        if not metric.held_out:
            warnings.append(
                "the metric check uses the calibration's own frames (too few frames seen by two cameras to hold "
                "some out), so it is optimistic; record more frames that several cameras see"
            )
        if abs(metric.error_percent) > _METRIC_WARN_PERCENT:
            warnings.append(
                f"the recovered square length {metric.recovered_mm:.2f} mm differs from the {metric.nominal_mm:g} mm "
                f"of {board_file} by {metric.error_percent:+.2f} %: measure the printed squares with calipers and "
                f"correct square_length (metres), and check the board is flat"
            )
    return warnings


def _choose_origin_frame(usable: Mapping[str, Sequence[ViewDetection]], requested: int | None, folder: Path) -> int:
    seen: dict[int, tuple[int, int]] = {}
    for views in usable.values():
        for view in views:
            cameras, corners = seen.get(view.frame, (0, 0))
            seen[view.frame] = (cameras + 1, corners + view.ids.size)
    if requested is not None:
        if requested not in seen:
            raise CalibrationInputError(
                f"{folder}: --origin-frame {requested}: no camera has a usable board view in frame {requested} "
                f"(usable frames: {', '.join(map(str, sorted(seen)[:20]))}{' ...' if len(seen) > 20 else ''})"
            )
        return requested
    return min(seen, key=lambda frame: (-seen[frame][0], -seen[frame][1], frame))


def _run(
    boards_dir: Path,
    paths: Mapping[str, Path],
    board: Board | None,
    intrinsics: Rig | None,
    origin: str,
    origin_frame: int | None,
    refine_intrinsics: bool,
    export_anipose: Path | None,
    max_frames: int,
    workers: int | None,
    seed: int,
) -> CalibrationReport:
    from mvcap.calibration.bundle import (
        BoardObservation,
        BundleError,
        CalibrationGraphError,
        calibrate_extrinsics,
        camera_graph,
    )

    inputs, board_file = discover_inputs(boards_dir)
    if board is None:
        if board_file is None:
            raise CalibrationInputError(
                f"{boards_dir}: no board.yaml (write one, see docs/boards.md, or describe the board with --type, "
                f"--squares, --square-length, ...)"
            )
        board = load_board(board_file)
    board_source = str(board_file) if board_file is not None else "the board flags"
    by_name = {camera.name: camera for camera in inputs}
    if intrinsics is not None:
        missing = [name for name in by_name if name not in intrinsics]
        if missing:
            raise CalibrationInputError(
                f"{by_name[missing[0]].path}: camera {missing[0]} has no intrinsics in the --intrinsics file "
                f"(it has {', '.join(intrinsics.names)})"
            )
        order = [name for name in intrinsics.names if name in by_name]
        unused = [name for name in intrinsics.names if name not in by_name]
        if unused:
            log.warning("--intrinsics cameras without board views, left out: %s", ", ".join(unused))
    else:
        order = sorted(by_name)
    log.info("calibrating %s: cameras %s, %s", boards_dir, ", ".join(order), describe_board(board))

    frames = select_frames([by_name[name] for name in order], max_frames, seed)
    detections = detect_views(board, [by_name[name] for name in order], frames, workers)
    problems: dict[tuple[str, int], str] = {}
    usable: dict[str, list[ViewDetection]] = {}
    for name in order:
        found = [view for view in detections[name] if view.found]
        if not found:
            raise _no_board_error(board, by_name[name].path, detections[name], by_name)
        size = detections[name][0].image_size
        if intrinsics is not None and tuple(intrinsics[name].image_size) != size:
            known = intrinsics[name].image_size
            raise CalibrationInputError(
                f"{by_name[name].path}: images are {size[0]}x{size[1]} but the --intrinsics of {name} are for "
                f"{known[0]}x{known[1]}"
            )
        usable[name] = []
        for view in found:
            problem = view_problem(board, view.ids, view.pixels, view.image_size)
            if problem is None:
                usable[name].append(view)
            else:
                problems[(name, view.frame)] = problem
        attempts = collections.Counter(view.attempt for view in found)
        log.info(
            "%s: board found in %d of %d images (%s), %d usable", name, len(found), len(detections[name]),
            ", ".join(f"{attempt} {attempts[attempt]}" for attempt in DETECTION_ATTEMPTS if attempts[attempt]),
            len(usable[name]),
        )

    def observations(views: Mapping[str, Sequence[ViewDetection]]) -> list[BoardObservation]:
        return [BoardObservation(name, v.frame, v.ids, v.pixels) for name in order for v in views[name]]

    try:
        camera_graph(observations(usable), order, min_corners=_GRAPH_MIN_CORNERS).check()
    except CalibrationGraphError as exc:
        raise CalibrationInputError(f"{boards_dir}: {exc}") from exc
    chosen_origin = _choose_origin_frame(usable, origin_frame, boards_dir) if origin == "board" else None
    held = set(choose_holdout(usable, seed, frozenset() if chosen_origin is None else frozenset({chosen_origin})))
    log.info("held out for the metric check: frames %s", ", ".join(map(str, sorted(held))) or "none")

    # Intrinsics.
    fits: dict[str, IntrinsicFit] = {}
    cameras: dict[str, Camera] = {}
    for name in order:
        train = [view for view in usable[name] if view.frame not in held]
        if intrinsics is not None:
            rejected, _ = _known_intrinsics_rejections(board, train, intrinsics[name])
            problems.update({(name, frame): reason for frame, reason in rejected.items()})
            cameras[name] = intrinsics[name].replace(R=np.eye(3), t=np.zeros(3))
            continue
        try:
            fit = calibrate_intrinsics(board, train, train[0].image_size if train else (1, 1), name, seed)
        except CalibrationInputError as exc:
            raise CalibrationInputError(f"{by_name[name].path}: {exc}") from exc
        fits[name] = fit
        cameras[name] = fit.camera
        problems.update({(name, frame): reason for frame, reason in fit.rejected.items()})
        log.info(
            "%s intrinsics: RMS %.4f px over %d views, f %.2f %.2f px, k3 %s (held-out RMS %.4f fixed, %.4f free), "
            "coverage %.0f %%", name, fit.rms_px, len(fit.used), fit.camera.K[0, 0], fit.camera.K[1, 1],
            "free" if fit.k3_free else "fixed", *fit.holdout_rms_px, 100 * fit.coverage,
        )
    kept = {name: [view for view in usable[name] if (name, view.frame) not in problems] for name in order}
    kept, inconsistent = resolve_symmetric_orderings(board, kept, cameras, order)
    for name, frames_off in inconsistent.items():
        for frame in frames_off:
            problems[(name, frame)] = "chessboard corner order agrees with no other camera's"
    kept = {name: [view for view in kept[name] if (name, view.frame) not in problems] for name in order}

    # Extrinsics.
    training = {name: [view for view in kept[name] if view.frame not in held] for name in order}
    try:
        result = calibrate_extrinsics(
            board,
            observations(training),
            {name: cameras[name] for name in order},
            refine_intrinsics=refine_intrinsics and intrinsics is None,
            origin="first" if chosen_origin is None else f"board:{chosen_origin}",
            seed=seed,
            min_corners=_GRAPH_MIN_CORNERS,
        )
    except (CalibrationGraphError, BundleError) as exc:
        raise CalibrationInputError(f"{boards_dir}: {exc}") from exc
    for (name, frame), reason in result.rejected_views.items():
        problems[(name, frame)] = f"bundle adjustment: {reason}"
    rig = result.rig

    # Metric check and triangulated boards.
    views_by_frame: dict[int, dict[str, ViewDetection]] = {}
    for name in order:
        for view in kept[name]:
            if (name, view.frame) not in problems:
                views_by_frame.setdefault(view.frame, {})[name] = view
    multi = {frame: views for frame, views in views_by_frame.items() if len(views) >= 2}
    metric = metric_check(board, rig, {f: v for f, v in multi.items() if f in held}, held_out=True)
    if metric is None:
        metric = metric_check(board, rig, {f: v for f, v in multi.items() if f not in held}, held_out=False)
    if metric is not None:
        log.info("metric check: square length %.4f mm (nominal %g mm)", metric.recovered_mm, metric.nominal_mm)
    triangulated = {frame: triangulate_board(board, rig, views) for frame, views in multi.items()}

    # Report.
    records: dict[tuple[str, int], ViewRecord] = {}
    camera_reports = []
    for name in order:
        fit = fits.get(name)
        used_for_intrinsics = set(fit.used) if fit is not None else set()
        for view in detections[name]:
            key = (name, view.frame)
            if not view.found:
                status, reason = "no board", ""
            elif key in problems:
                status, reason = "rejected", problems[key]
            elif view.frame in held:
                status, reason = "held out", ""
            else:
                status, reason = "calibration", ""
                if fit is not None and view.frame in fit.dropped_corners:
                    reason = f"{fit.dropped_corners[view.frame]} outlier corners left out of the intrinsic fit"
            records[key] = ViewRecord(
                view.frame, view.source, status, reason, int(view.ids.size), view.attempt,
                status == "calibration" and view.frame in used_for_intrinsics,
            )
        rms, median, p95 = _quantiles(result.residuals.get(name, np.zeros(0)))
        camera_reports.append(
            CameraReport(
                name=name,
                source=str(by_name[name].path),
                image_size=detections[name][0].image_size,
                views=tuple(records[(name, view.frame)] for view in detections[name]),
                intrinsic_rms_px=None if fit is None else fit.rms_px,
                k3_free=None if fit is None else fit.k3_free,
                k3_holdout_rms_px=(math.nan, math.nan) if fit is None else fit.holdout_rms_px,
                coverage=math.nan if fit is None else fit.coverage,
                camera=rig[name],
                rms_px=rms,
                median_px=median,
                p95_px=p95,
                n_outliers=int(result.n_outliers.get(name, 0)),
            )
        )
    pairs = tuple(
        PairReport((a, b), result.graph.shared(a, b), *_quantiles(values)[1:])
        for (a, b), values in result.pair_residuals.items()
    )
    if chosen_origin is None:
        origin_text = f"camera {order[0]} (x right, y down, z forward: its optical frame)"
    else:
        origin_text = (
            f"the board in frame {chosen_origin} (origin at its first outer corner, x along its rows, z out of the "
            f"printed face)"
        )
    outputs = [paths["calibration"], paths["report"], paths["mcap"], paths["log"]]
    if export_anipose is not None:
        outputs.insert(1, Path(export_anipose))
    report = CalibrationReport(
        boards_dir=str(boards_dir),
        outputs=tuple(path.name for path in outputs),
        board=board,
        origin=origin_text,
        origin_frame=chosen_origin,
        intrinsics_given=intrinsics is not None,
        refine_intrinsics=refine_intrinsics and intrinsics is None,
        seed=seed,
        max_frames=max_frames,
        cameras=tuple(camera_reports),
        pairs=pairs,
        graph=result.graph.describe() or f"{order[0]}: a single camera (no extrinsics to link)",
        tree=tuple(result.graph.tree),
        metric=metric,
        iterations=result.iterations,
        cost_initial=result.cost_initial,
        cost_final=result.cost_final,
        warnings=tuple(
            _warnings(camera_reports, result.graph.shared_frames, result.graph.tree, metric, board_source, inconsistent)
        ),
        rig=rig,
    )
    for warning in report.warnings:
        log.warning("%s", warning)

    # Outputs, each atomic; the calibration itself last.
    _write_mcap(paths["mcap"], board, rig, detections, records, result.board_poses, triangulated, report.to_dict())
    if export_anipose is not None:
        save_anipose(rig, export_anipose, unit="m")
    atomic_write_text(paths["report"], report.to_markdown())
    save_rig(rig, paths["calibration"])
    log.info("wrote %s", ", ".join(str(path) for path in outputs))
    return report
