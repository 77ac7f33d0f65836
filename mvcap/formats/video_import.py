"""Import one video per camera, with the rig's calibration, into a session MCAP.

The output is a session (``docs/session-format.md``) with each camera's ``/<cam>/calibration``, one ``/tf``
and the frames as ``/<cam>/image`` (``foxglove.CompressedImage``, JPEG), all cameras interleaved in capture
time order; it has no keypoints yet (a detector adds ``/<cam>/keypoints2d``). ``docs/import.md`` is the user
guide. In short:

- **Camera of a video**: the rig camera whose name is the file stem, else the one rig camera whose name
  followed by a separator (``_ - .`` or space) starts the stem (``cam0_test.mp4`` -> ``cam0``).
- **Decoding** streams frame by frame with ``cv2.VideoCapture`` (FFmpeg); memory holds one frame per camera.
- **Timestamps** (the message log times, integer ns): the container's presentation times by default, or
  ``frame / fps`` for a given ``fps``, or per-camera ``timestamps.csv`` files (``frame,timestamp_ns``).
- **Images**: frames are re-encoded as JPEG at ``quality``; with ``passthrough`` the MJPEG packets of an
  MJPEG video (``.avi``/``.mov``/``.mkv`` with codec MJPG) are stored as they are, without decoding.
"""

from __future__ import annotations

import csv
import heapq
import itertools
import json
import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mvcap.errors import MvcapError, opencv_reason
from mvcap.files import MAX_IMAGE_PIXELS, read_text
from mvcap.formats.calib_import import ForeignCalibration, _size_text
from mvcap.formats.session import SessionWriter
from mvcap.geometry.camera import Rig
from mvcap.progress import progress

__all__ = [
    "DEFAULT_MAX_RATE_MISMATCH",
    "STANDARD_DHT_SEGMENT",
    "TIMESTAMPS_HEADER",
    "TIMESTAMPS_SUFFIX",
    "VIDEO_SUFFIXES",
    "CameraImport",
    "ImportSummary",
    "VideoImportError",
    "find_videos",
    "frame_count_tolerance",
    "import_videos",
    "jpeg_with_huffman_tables",
    "match_videos",
    "read_timestamps_csv",
]

log = logging.getLogger("mvcap.formats.video_import")

#: File name endings taken as videos when a directory is given.
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv", ".mjpeg", ".mjpg")
#: A camera's timestamps file, beside its video: ``<video stem>.timestamps.csv`` or ``<cam>.timestamps.csv``.
TIMESTAMPS_SUFFIX = ".timestamps.csv"
TIMESTAMPS_HEADER = ("frame", "timestamp_ns")
#: Largest relative difference between the cameras' container frame rates (29.97 vs 30 fps is 0.1 %).
DEFAULT_MAX_RATE_MISMATCH = 0.01
_SEPARATORS = "_-. "
_MAX_NS = 2**63 - 1


class VideoImportError(MvcapError):
    """A video, timestamps file or option is unusable; the message names the file and the problem."""


def frame_count_tolerance(frames: int) -> int:
    """Frames by which the cameras' frame counts may differ: 5 frames or 2 % of ``frames``, the larger.

    Cameras started and stopped by hand differ by a few frames; more means videos of different takes.
    """
    return max(5, math.ceil(0.02 * frames))


# --------------------------------------------------------------------------------------------------
# Finding and matching videos


def find_videos(paths: Sequence[Path]) -> list[Path]:
    """Video files of ``paths``: files as given, directories expanded to their videos (sorted by name).

    Raises
    ------
    VideoImportError
        A path does not exist, or a directory holds no file ending in :data:`VIDEO_SUFFIXES`.
    """
    videos: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
            if not found:
                raise VideoImportError(f"{path}: no video files ({', '.join(VIDEO_SUFFIXES)}) in this directory")
            videos += found
        elif path.is_file():
            videos.append(path)
        else:
            raise VideoImportError(f"{path}: no such file or directory")
    if not videos:
        raise VideoImportError("no videos given")
    return videos


def _camera_of(stem: str, names: Sequence[str]) -> list[str]:
    if stem in names:
        return [stem]
    return [name for name in names if stem.startswith(name) and stem[len(name)] in _SEPARATORS]


def match_videos(videos: Sequence[Path], camera_names: Sequence[str]) -> dict[str, Path]:
    """Pair each rig camera with its video by file name.

    Rule: a video belongs to the camera named like its stem; otherwise to the single camera whose name,
    followed by one of ``_ - .`` or a space, starts the stem (``cam0_test.mp4`` -> ``cam0``, and not
    ``cam0`` for ``cam01.mp4``).

    Returns
    -------
    dict of str to Path
        In rig order.

    Raises
    ------
    VideoImportError
        A video matches no camera or several, two videos match one camera, or a camera has no video; the
        message lists the cameras and the videos.
    """
    names = list(camera_names)
    listing = f"(cameras: {', '.join(names)}; videos: {', '.join(video.name for video in videos)})"
    matched: dict[str, Path] = {}
    for video in videos:
        candidates = _camera_of(video.stem, names)
        if not candidates:
            raise VideoImportError(f"{video}: matches no camera of the calibration {listing}")
        if len(candidates) > 1:
            raise VideoImportError(f"{video}: matches several cameras ({', '.join(candidates)}) {listing}")
        if candidates[0] in matched:
            raise VideoImportError(
                f"{video}: camera {candidates[0]!r} already has video {matched[candidates[0]].name} {listing}"
            )
        matched[candidates[0]] = video
    missing = [name for name in names if name not in matched]
    if missing:
        raise VideoImportError(f"no video for camera(s) {', '.join(missing)} {listing}")
    return {name: matched[name] for name in names}


# --------------------------------------------------------------------------------------------------
# Timestamps files


def read_timestamps_csv(path: Path) -> np.ndarray:
    """Capture times of a camera's frames from a ``timestamps.csv`` file.

    Format: a header line ``frame,timestamp_ns``, then one line per decoded frame in order: ``frame`` =
    0, 1, 2, ... (the index of the decoded frame), ``timestamp_ns`` = its capture time in integer
    nanoseconds (any epoch shared by the cameras, e.g. Unix time), non-negative and strictly increasing.

    Returns
    -------
    times : array of int64, shape (N,)

    Raises
    ------
    VideoImportError
        Unreadable file, wrong header, a line that is not two integers, frames out of order, or
        timestamps not increasing; the message names the file and line.
    """
    path = Path(path)
    text = read_text(path, "timestamps", VideoImportError)
    rows = [(number, row) for number, row in enumerate(csv.reader(text.splitlines()), start=1) if row]
    if not rows or tuple(cell.strip() for cell in rows[0][1]) != TIMESTAMPS_HEADER:
        raise VideoImportError(f"{path}: the first line must be the header {','.join(TIMESTAMPS_HEADER)}")
    times: list[int] = []
    for number, row in rows[1:]:
        try:
            frame, time = (int(cell.strip()) for cell in row) if len(row) == 2 else (None, None)
        except ValueError:
            frame = time = None
        if frame is None or time is None:
            raise VideoImportError(f"{path}: line {number}: expected two integers frame,timestamp_ns")
        if frame != len(times):
            raise VideoImportError(f"{path}: line {number}: frame {frame}, expected {len(times)} (frames 0, 1, 2, ...)")
        if not 0 <= time <= _MAX_NS:
            raise VideoImportError(f"{path}: line {number}: timestamp_ns {time} outside [0, 2^63)")
        if times and time <= times[-1]:
            raise VideoImportError(f"{path}: line {number}: timestamp_ns {time} is not after {times[-1]}")
        times.append(time)
    if not times:
        raise VideoImportError(f"{path}: no timestamps after the header")
    return np.array(times, dtype=np.int64)


# --------------------------------------------------------------------------------------------------
# JPEG packets (passthrough)

# The "typical" Huffman tables of ITU-T T.81 (JPEG) Annex K.3, as one DHT segment. Motion-JPEG streams
# (AVI1) often omit the DHT segment and rely on them; a standalone JPEG must carry them.
_HUFFMAN_TABLES = (
    (0x00, bytes([0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0]), bytes(range(12))),
    (0x01, bytes([0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0]), bytes(range(12))),
    (
        0x10,
        bytes([0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7D]),
        bytes.fromhex(
            "01020300041105122131410613516107227114328191a1082342b1c11552d1f0243362728209"
            "0a161718191a25262728292a3435363738393a434445464748494a535455565758595a636465"
            "666768696a737475767778797a838485868788898a92939495969798999aa2a3a4a5a6a7a8a9"
            "aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5d6d7d8d9dae1e2e3e4e5e6e7e8e9ea"
            "f1f2f3f4f5f6f7f8f9fa"
        ),
    ),
    (
        0x11,
        bytes([0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77]),
        bytes.fromhex(
            "000102031104052131061241510761711322328108144291a1b1c109233352f0156272d10a16"
            "2434e125f11718191a262728292a35363738393a434445464748494a535455565758595a6364"
            "65666768696a737475767778797a82838485868788898a92939495969798999aa2a3a4a5a6a7"
            "a8a9aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5d6d7d8d9dae2e3e4e5e6e7e8e9"
            "eaf2f3f4f5f6f7f8f9fa"
        ),
    ),
)
_DHT_BODY = b"".join(bytes([table]) + bits + values for table, bits, values in _HUFFMAN_TABLES)
STANDARD_DHT_SEGMENT = b"\xff\xc4" + (len(_DHT_BODY) + 2).to_bytes(2, "big") + _DHT_BODY
_HUFFMAN_SOF = (0xC0, 0xC1, 0xC2, 0xC3)  # baseline, extended, progressive, lossless: Huffman-coded


def _jpeg_header(data: bytes) -> tuple[tuple[int, int], bool, int]:
    """``((width, height), has_huffman_tables, offset of the SOS marker)`` of a JPEG; ValueError if malformed."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG image (no SOI marker)")
    position, size, has_tables, coding = 2, None, False, None
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            raise ValueError(f"corrupt JPEG header at byte {position}")
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        if marker == 0xDA:
            if size is None:
                raise ValueError("JPEG without a frame header (SOF)")
            return size, has_tables or coding not in _HUFFMAN_SOF, position
        length = int.from_bytes(data[position + 2 : position + 4], "big")
        if length < 2 or position + 2 + length > len(data):
            raise ValueError(f"JPEG segment at byte {position} overruns the data")
        if marker == 0xC4:
            has_tables = True
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and length >= 8:
            height = int.from_bytes(data[position + 5 : position + 7], "big")
            width = int.from_bytes(data[position + 7 : position + 9], "big")
            size, coding = (width, height), marker
        position += 2 + length
    raise ValueError("truncated JPEG (no SOS marker)")


def jpeg_with_huffman_tables(data: bytes) -> tuple[bytes, tuple[int, int]]:
    """A Motion-JPEG packet as a standalone JPEG, and its ``(width, height)``.

    Packets without a DHT segment get the standard tables of ITU-T T.81 Annex K.3 inserted before the scan
    (what FFmpeg's ``mjpeg2jpeg`` bitstream filter does); other packets are returned unchanged.

    Raises
    ------
    ValueError
        ``data`` is not a JPEG image or its header is malformed.
    """
    size, has_tables, scan = _jpeg_header(data)
    if has_tables:
        return data, size
    return data[:scan] + STANDARD_DHT_SEGMENT + data[scan:], size


# --------------------------------------------------------------------------------------------------
# Video sources


def _fourcc_text(value: float) -> str:
    code = int(value)
    text = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4))
    return text if text.isprintable() and text.strip() else f"0x{code:08x}"


class _Video:
    """One camera's video, opened for streaming (``frames``); release with ``close``."""

    def __init__(self, camera: str, path: Path, passthrough: bool) -> None:
        self.camera, self.path, self.passthrough = camera, path, passthrough
        if not path.is_file():
            raise VideoImportError(f"{path}: no such file")
        try:
            self.capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        except cv2.error as exc:
            raise VideoImportError(f"{path}: cannot open it as a video ({opencv_reason(exc)})") from exc
        if not self.capture.isOpened():
            raise VideoImportError(f"{path}: cannot open it as a video (not a video file, or truncated/corrupt)")
        if passthrough and not self.capture.set(cv2.CAP_PROP_FORMAT, -1):
            self.close()
            raise VideoImportError(f"{path}: this OpenCV cannot give the encoded packets: drop --passthrough")
        self.size = (int(self.capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self.capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self.fps = float(self.capture.get(cv2.CAP_PROP_FPS))
        self.declared_frames = max(0, int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT)))
        self.codec = _fourcc_text(self.capture.get(cv2.CAP_PROP_FOURCC))
        if min(self.size) <= 0:
            self.close()
            raise VideoImportError(f"{path}: the video stream has no frame size (not a video, or corrupt)")
        if self.size[0] * self.size[1] > MAX_IMAGE_PIXELS:  # before any frame is decoded (docs/limits.md)
            self.close()
            raise VideoImportError(
                f"{path}: {self.size[0]}x{self.size[1]} frames, more than the {MAX_IMAGE_PIXELS}-pixel limit"
            )

    def close(self) -> None:
        self.capture.release()

    def frames(self, limit: int | None) -> Iterator[tuple[float, bytes | np.ndarray]]:
        """``(container time in ms, frame)``: a BGR image (H, W, 3) or, with passthrough, JPEG bytes."""
        for index in itertools.count():
            if limit is not None and index >= limit:
                return
            try:
                ok, frame = self.capture.read()
            except cv2.error as exc:
                raise VideoImportError(f"{self.path}: frame {index} cannot be decoded ({opencv_reason(exc)})") from exc
            if not ok or frame is None or not frame.size:
                if index == 0:
                    raise VideoImportError(f"{self.path}: no frame could be decoded (corrupt or unsupported video)")
                return
            milliseconds = float(self.capture.get(cv2.CAP_PROP_POS_MSEC))
            yield milliseconds, (self._packet(frame, index) if self.passthrough else self._image(frame, index))

    def _image(self, frame: np.ndarray, index: int) -> np.ndarray:
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise VideoImportError(f"{self.path}: frame {index} has shape {frame.shape}, not a BGR image")
        if frame.shape[:2] != (self.size[1], self.size[0]):
            raise VideoImportError(
                f"{self.path}: frame {index} is {frame.shape[1]}x{frame.shape[0]}, the video declares "
                f"{self.size[0]}x{self.size[1]}"
            )
        return frame

    def _packet(self, frame: np.ndarray, index: int) -> bytes:
        try:
            data, size = jpeg_with_huffman_tables(frame.tobytes())
        except ValueError as exc:
            raise VideoImportError(
                f"{self.path}: frame {index}: {exc}; --passthrough needs Motion-JPEG video (codec {self.codec}): "
                "drop --passthrough to re-encode"
            ) from exc
        if size != self.size:
            raise VideoImportError(
                f"{self.path}: frame {index} is a {size[0]}x{size[1]} JPEG, the video declares "
                f"{self.size[0]}x{self.size[1]}"
            )
        return data


# --------------------------------------------------------------------------------------------------
# Import


@dataclass(frozen=True)
class CameraImport:
    """What was imported for one camera.

    Attributes
    ----------
    frames : int
        Images written.
    first_ns, last_ns : int
        Capture times of the first and last image.
    declared_frames : int
        Frame count the container declares (0 if unknown).
    declared_fps : float
        Frame rate the container declares (0 if unknown).
    """

    name: str
    video: Path
    image_size: tuple[int, int]
    codec: str
    frames: int
    first_ns: int
    last_ns: int
    declared_frames: int
    declared_fps: float
    timestamps: str


@dataclass(frozen=True)
class ImportSummary:
    """Result of :func:`import_videos`.

    ``timestamps`` is ``"container"``, ``"fps"`` or ``"csv"``; ``image_size_from_video`` lists the cameras
    whose calibration took its image size from the video.
    """

    path: Path
    cameras: tuple[CameraImport, ...]
    timestamps: str
    passthrough: bool
    quality: int
    image_size_from_video: tuple[str, ...]

    @property
    def images(self) -> int:
        return sum(camera.frames for camera in self.cameras)

    def describe(self) -> str:
        """A few lines for the terminal."""
        encoding = "JPEG packets copied (passthrough)" if self.passthrough else f"JPEG quality {self.quality}"
        lines = [
            f"Wrote {self.path}: {len(self.cameras)} cameras, {self.images} images, {encoding}, "
            f"timestamps from {self.timestamps}"
        ]
        width = max(len(camera.name) for camera in self.cameras)
        for camera in self.cameras:
            span = (camera.last_ns - camera.first_ns) / 1e9
            lines.append(
                f"  {camera.name:<{width}}  {camera.video.name}  {camera.image_size[0]}x{camera.image_size[1]} "
                f"{camera.codec}  {camera.frames} frames  {camera.first_ns / 1e9:.3f}..{camera.last_ns / 1e9:.3f} s "
                f"({span:.3f} s)"
            )
        if self.image_size_from_video:
            lines.append(f"  image size of {', '.join(self.image_size_from_video)} taken from the video(s)")
        return "\n".join(lines)


def _timestamp_files(
    matched: Mapping[str, Path], fps: float | None, timestamps: Mapping[str, Path] | None
) -> tuple[str, dict[str, Path]]:
    """The timestamp source (``container``, ``fps`` or ``csv``) and, for csv, each camera's file."""
    if fps is not None and timestamps is not None:
        raise VideoImportError("give either --fps or timestamps files, not both")
    if fps is not None:
        if not (isinstance(fps, int | float) and math.isfinite(fps) and fps > 0):
            raise VideoImportError(f"--fps must be a positive number, got {fps!r}")
        return "fps", {}
    if timestamps is not None:
        files = {name: Path(path) for name, path in timestamps.items()}
        unknown = sorted(set(files) - set(matched))
        missing = [name for name in matched if name not in files]
        if unknown or missing:
            raise VideoImportError(
                f"timestamps files must be given for exactly the cameras {', '.join(matched)}"
                + (f"; unknown: {', '.join(unknown)}" if unknown else "")
                + (f"; missing: {', '.join(missing)}" if missing else "")
            )
        return "csv", {name: files[name] for name in matched}
    found: dict[str, Path] = {}
    for name, video in matched.items():
        for candidate in (video.with_name(video.stem + TIMESTAMPS_SUFFIX), video.with_name(name + TIMESTAMPS_SUFFIX)):
            if candidate.is_file():
                found[name] = candidate
                break
    if found and len(found) < len(matched):
        without = [name for name in matched if name not in found]
        raise VideoImportError(
            f"{next(iter(found.values()))}: timestamps files exist for {', '.join(found)} but not for "
            f"{', '.join(without)}: give one per camera (or remove them to use the container's times)"
        )
    return ("csv", found) if found else ("container", {})


def _check_rates(videos: Sequence[_Video], max_rate_mismatch: float) -> None:
    rated = [video for video in videos if video.fps > 0]
    if len(rated) < 2:
        return
    slowest = min(rated, key=lambda video: video.fps)
    fastest = max(rated, key=lambda video: video.fps)
    if fastest.fps > slowest.fps * (1 + max_rate_mismatch):
        raise VideoImportError(
            f"{fastest.path}: {fastest.fps:.3f} fps but {slowest.path.name} has {slowest.fps:.3f} fps "
            f"(more than {100 * max_rate_mismatch:g} % apart): videos of different cameras must share a frame rate"
        )


def _check_counts(counts: Mapping[_Video, int], what: str) -> None:
    """The cameras' frame counts agree within :func:`frame_count_tolerance`."""
    known = {video: count for video, count in counts.items() if count > 0}
    if len(known) < 2:
        return
    fewest = min(known, key=known.__getitem__)
    most = max(known, key=known.__getitem__)
    if known[most] - known[fewest] > frame_count_tolerance(known[most]):
        raise VideoImportError(
            f"{fewest.path}: {known[fewest]} {what} but {most.path.name} has {known[most]} (more than "
            f"{frame_count_tolerance(known[most])} apart): are these videos of the same recording?"
        )


def _camera_frames(
    index: int,
    video: _Video,
    source: str,
    fps: float | None,
    csv_times: np.ndarray | None,
    csv_path: Path | None,
    limit: int | None,
    quality: int,
    counts: list[int],
) -> Iterator[tuple[int, int, bytes]]:
    """``(capture time ns, camera index, JPEG bytes)`` of one camera, in frame order; counts its frames."""
    previous: int | None = None
    parameters = [cv2.IMWRITE_JPEG_QUALITY, quality]
    for frame_index, (milliseconds, frame) in enumerate(video.frames(limit)):
        if source == "fps":
            time = round(frame_index * 1e9 / fps)  # type: ignore[operator]
        elif source == "csv":
            if frame_index >= len(csv_times):  # type: ignore[arg-type]
                raise VideoImportError(
                    f"{csv_path}: has timestamps for {len(csv_times)} frames but {video.path.name} has more"  # type: ignore[arg-type]
                )
            time = int(csv_times[frame_index])  # type: ignore[index]
        else:
            if not math.isfinite(milliseconds) or milliseconds < 0:
                raise VideoImportError(
                    f"{video.path}: frame {frame_index} has no usable container timestamp ({milliseconds} ms): "
                    "pass --fps or timestamps files"
                )
            time = round(milliseconds * 1e6)
            if previous is not None and time <= previous:
                raise VideoImportError(
                    f"{video.path}: container timestamps do not increase at frame {frame_index} "
                    f"({previous} then {time} ns): pass --fps or timestamps files"
                )
        previous = time
        if isinstance(frame, bytes):
            data = frame
        else:
            ok, encoded = cv2.imencode(".jpg", frame, parameters)
            if not ok:
                raise VideoImportError(f"{video.path}: frame {frame_index} could not be encoded as JPEG")
            data = encoded.tobytes()
        counts[index] += 1
        yield time, index, data


def _check_options(quality: int, max_frames: int | None) -> None:
    if not (isinstance(quality, int) and 1 <= quality <= 100):
        raise VideoImportError(f"--quality must be an integer in 1..100, got {quality!r}")
    if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
        raise VideoImportError(f"max_frames must be a positive integer, got {max_frames!r}")


def _matched_videos(videos: Mapping[str, Path] | Sequence[Path], names: Sequence[str]) -> dict[str, Path]:
    """Camera name -> video, in calibration order: as given (checked against ``names``) or by file name."""
    if isinstance(videos, Mapping):
        matched = {str(name): Path(path) for name, path in videos.items()}
        if set(matched) != set(names):
            raise VideoImportError(
                f"videos given for cameras {', '.join(matched)} but the calibration has {', '.join(names)}"
            )
        return {name: matched[name] for name in names}
    return match_videos(find_videos([Path(p) for p in videos]), names)


def _check_sizes(opened: Sequence[_Video], rig: Rig) -> None:
    """Every video's frame size is its camera's calibrated image size."""
    for video in opened:
        expected = tuple(rig[video.camera].image_size)
        if expected != video.size:
            raise VideoImportError(
                f"{video.path}: frames are {_size_text(video.size)} but the calibration of camera "
                f"{video.camera!r} is for {_size_text(expected)} images: calibrate on frames as recorded, or "
                "crop/resize the videos as the calibration images were (handpose3d's calibration is for "
                "720x720 crops of 1280x720 frames)"
            )


def _checked_rig(
    rig: Rig | ForeignCalibration, opened: Sequence[_Video], max_rate_mismatch: float
) -> tuple[Rig, tuple[str, ...]]:
    """The rig, with the videos' frame sizes where a foreign calibration records none, and the cameras so sized.

    Checks each video's frame size against its camera, and the videos' frame rates and declared frame counts
    against each other.
    """
    sized_from_video: tuple[str, ...] = ()
    if not isinstance(rig, Rig):
        sized_from_video = tuple(rig.unsized_cameras)
        rig = rig.to_rig({video.camera: video.size for video in opened})
    _check_sizes(opened, rig)
    _check_rates(opened, max_rate_mismatch)
    _check_counts({video: video.declared_frames for video in opened}, "frames declared")
    return rig, sized_from_video


def import_videos(
    videos: Mapping[str, Path] | Sequence[Path],
    rig: Rig | ForeignCalibration,
    out: Path,
    *,
    fps: float | None = None,
    timestamps: Mapping[str, Path] | None = None,
    quality: int = 90,
    passthrough: bool = False,
    max_frames: int | None = None,
    max_rate_mismatch: float = DEFAULT_MAX_RATE_MISMATCH,
    show_progress: bool = True,
    metadata: Mapping[str, str] | None = None,
) -> ImportSummary:
    """Write a session MCAP holding the rig's calibration and every camera's video frames as JPEG images.

    Parameters
    ----------
    videos : mapping of str to path, or sequence of path
        Camera name -> video, or videos (and directories of videos) matched to the rig's cameras by file
        name (:func:`match_videos`). Exactly one video per rig camera.
    rig : Rig or ForeignCalibration
        The calibration; a :class:`~mvcap.formats.calib_import.ForeignCalibration` whose files do not record the
        image size (handpose3d, OpenCV stereo) takes each camera's video frame size.
    out : path
        Output ``.mcap``, written atomically.
    fps : float, optional
        Frame ``i`` of every camera is at ``i / fps`` seconds, instead of the container's times.
    timestamps : mapping of str to path, optional
        Camera name -> ``timestamps.csv`` (:func:`read_timestamps_csv`). Without ``fps`` and
        ``timestamps``, files ``<video stem>.timestamps.csv`` or ``<cam>.timestamps.csv`` beside the videos
        are used when every camera has one.
    quality : int
        JPEG quality 1..100 of the re-encoded frames.
    passthrough : bool
        Store the videos' Motion-JPEG packets unchanged (MJPEG videos only).
    max_frames : int, optional
        Import only the first ``max_frames`` frames of each camera.
    max_rate_mismatch : float
        Largest relative difference of the cameras' container frame rates.
    show_progress : bool
        Report progress (:func:`mvcap.progress.progress`).
    metadata : mapping of str to str, optional
        More ``mvcap.session`` metadata (e.g. ``command``).

    Returns
    -------
    ImportSummary

    Raises
    ------
    VideoImportError
        A video cannot be opened or decoded or is truncated; cameras and videos do not match; frame counts
        or rates differ too much; a frame size differs from the calibration's image size; bad timestamps.
    CalibrationImportError
        The foreign calibration cannot be read.
    """
    _check_options(quality, max_frames)
    matched = _matched_videos(videos, rig.names if isinstance(rig, Rig) else rig.camera_names)
    source, csv_files = _timestamp_files(matched, fps, timestamps)
    csv_times = {name: read_timestamps_csv(path) for name, path in csv_files.items()}

    opened: list[_Video] = []
    try:
        for name, path in matched.items():
            opened.append(_Video(name, path, passthrough))
        rig, sized_from_video = _checked_rig(rig, opened, max_rate_mismatch)
        summary_cameras = _write_session(
            opened, rig, Path(out), source, fps, csv_times, csv_files, max_frames, quality, passthrough, show_progress,
            metadata,
        )
    finally:
        for video in opened:
            video.close()
    summary = ImportSummary(
        path=Path(out), cameras=summary_cameras, timestamps=source, passthrough=passthrough, quality=quality,
        image_size_from_video=sized_from_video,
    )
    log.info("%s", summary.describe())
    return summary


def _write_session(
    opened: Sequence[_Video],
    rig: Rig,
    out: Path,
    source: str,
    fps: float | None,
    csv_times: Mapping[str, np.ndarray],
    csv_files: Mapping[str, Path],
    max_frames: int | None,
    quality: int,
    passthrough: bool,
    show_progress: bool,
    extra_metadata: Mapping[str, str] | None,
) -> tuple[CameraImport, ...]:
    """Stream every camera's frames, merged in capture-time order, into the session at ``out``."""
    counts = [0] * len(opened)
    first: list[int | None] = [None] * len(opened)
    last: list[int | None] = [None] * len(opened)
    streams = [
        _camera_frames(
            index,
            video,
            source,
            fps,
            csv_times.get(video.camera),
            csv_files.get(video.camera),
            max_frames,
            quality,
            counts,
        )
        for index, video in enumerate(opened)
    ]
    # Each camera's stream is in time order; merging them keeps one pending frame per camera in memory.
    merged = heapq.merge(*streams, key=lambda item: (item[0], item[1]))
    metadata = _session_metadata(opened, source, fps, quality, passthrough, extra_metadata)
    declared = [min(v.declared_frames, max_frames or v.declared_frames) for v in opened]
    total = sum(declared) if all(declared) else None
    with SessionWriter(out, metadata=metadata) as writer:
        head = next(merged, None)
        if head is None:
            raise VideoImportError(f"{opened[0].path}: no frames")
        try:
            writer.write_rig(rig, head[0])
        except ValueError as exc:  # a camera name that cannot be a topic segment
            raise VideoImportError(f"calibration: {exc}") from exc
        items = itertools.chain([head], merged)
        for time, index, data in progress(items, total, "import videos") if show_progress else items:
            writer.write_image(opened[index].camera, time, data, "jpeg")
            first[index] = time if first[index] is None else first[index]
            last[index] = time
        _check_complete(opened, counts, csv_times, csv_files, max_frames)
    return _camera_imports(opened, counts, first, last, csv_files, source)


def _session_metadata(
    opened: Sequence[_Video],
    source: str,
    fps: float | None,
    quality: int,
    passthrough: bool,
    extra_metadata: Mapping[str, str] | None,
) -> dict[str, str]:
    """The ``mvcap.session`` metadata: the importer's entries, then ``extra_metadata`` (which may not replace them)."""
    from mvcap import __version__

    metadata = {
        "generator": "mvcap import videos",
        "mvcap_version": __version__,
        "videos": json.dumps({video.camera: video.path.name for video in opened}, separators=(",", ":")),
        "timestamps": source,
        "images": "passthrough" if passthrough else f"jpeg quality {quality}",
    }
    if fps is not None:
        metadata["fps"] = repr(float(fps))
    elif all(video.fps > 0 for video in opened) and len({video.fps for video in opened}) == 1:
        metadata["fps"] = repr(opened[0].fps)
    clashes = sorted(set(extra_metadata or {}) & set(metadata))
    if clashes:
        raise VideoImportError(f"extra metadata may not replace {', '.join(clashes)}")
    metadata.update(extra_metadata or {})
    return metadata


def _camera_imports(
    opened: Sequence[_Video],
    counts: Sequence[int],
    first: Sequence[int | None],
    last: Sequence[int | None],
    csv_files: Mapping[str, Path],
    source: str,
) -> tuple[CameraImport, ...]:
    """What was written for each camera, from its frame count and first and last capture times."""
    return tuple(
        CameraImport(
            name=video.camera,
            video=video.path,
            image_size=video.size,
            codec=video.codec,
            frames=counts[index],
            first_ns=int(first[index] if first[index] is not None else 0),
            last_ns=int(last[index] if last[index] is not None else 0),
            declared_frames=video.declared_frames,
            declared_fps=video.fps,
            timestamps=str(csv_files[video.camera]) if video.camera in csv_files else source,
        )
        for index, video in enumerate(opened)
    )


def _check_complete(
    opened: Sequence[_Video],
    counts: Sequence[int],
    csv_times: Mapping[str, np.ndarray],
    csv_files: Mapping[str, Path],
    max_frames: int | None,
) -> None:
    """After decoding: no truncated video, timestamps files of the right length, frame counts agree."""
    for video, count in zip(opened, counts, strict=True):
        reached_limit = max_frames is not None and count >= max_frames
        if reached_limit:
            continue
        # Containers estimate their frame count from the duration for some formats: allow a frame or two.
        slack = max(2, math.ceil(0.01 * video.declared_frames))
        if video.declared_frames and count < video.declared_frames - slack:
            raise VideoImportError(
                f"{video.path}: only {count} of the {video.declared_frames} frames it declares could be decoded "
                "(truncated or corrupt video?)"
            )
        if video.camera in csv_times and len(csv_times[video.camera]) != count:
            raise VideoImportError(
                f"{csv_files[video.camera]}: has timestamps for {len(csv_times[video.camera])} frames but "
                f"{video.path.name} has {count}"
            )
    _check_counts(dict(zip(opened, counts, strict=True)), "frames decoded")
