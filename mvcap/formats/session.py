"""The recorded-session format: per-camera 2D hand keypoints, calibration, images and ground truth in MCAP.

A session is an MCAP file (see ``docs/session-format.md`` for the full specification):

- ``/<cam>/calibration``  foxglove.CameraCalibration (protobuf): intrinsics and distortion.
- ``/tf``                 foxglove.FrameTransforms (protobuf): each camera's pose in "world".
- ``/<cam>/image``        foxglove.CompressedImage (protobuf), optional.
- ``/<cam>/keypoints2d``  ``mvcap.Keypoints2D`` (JSON): 21 keypoints in pixels of the distorted image.
- ``/truth/...``          simulated ground truth (3D keypoints, hand state, detection flags).
- metadata ``mvcap.session``: generator, version, command line, seed, fps, ...

Cameras need not be synchronised: :func:`iter_groups` groups per-camera keypoint messages into
multi-view frames by capture time (the message log time), streaming, with bounded memory.

This module reads sessions (:class:`Session`, its frame records) and groups frames; the topic and
schema names live in :mod:`mvcap.formats.session_schema` and the writer in
:mod:`mvcap.formats.session_writer`, both re-exported here; ``mvcap info``'s summary is
:mod:`mvcap.formats.session_summary`.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from mvcap.errors import MvcapError, shorten
from mvcap.formats.foxglove import WORLD_FRAME
from mvcap.formats.mcap_reader import ChannelInfo, DecodedMessage, McapFormatError, McapReader
from mvcap.formats.session_schema import (
    _CAMERA_TOPIC,
    _RESERVED_NAMES,
    CALIBRATION_SCHEMA,
    DETECTION_TRUTH_SCHEMA,
    FORMAT,
    HAND_STATE_SCHEMA,
    IMAGE_SCHEMA,
    JSON_SCHEMAS,
    KEYPOINTS2D_SCHEMA,
    KEYPOINTS3D_SCHEMA,
    METADATA_NAME,
    RMS_METADATA_KEY,
    TF_SCHEMA,
    TF_TOPIC,
    TRUTH_HAND_STATE_TOPIC,
    TRUTH_KEYPOINTS3D_TOPIC,
    calibration_topic,
    detection_truth_topic,
    image_topic,
    keypoints_topic,
)
from mvcap.formats.session_writer import SessionWriter
from mvcap.geometry.camera import CalibrationError, Camera, Rig
from mvcap.geometry.rotations import matrix_from_quaternion_xyzw, quaternion_xyzw_from_matrix
from mvcap.hand.model import JOINT_NAMES, N_JOINTS, N_KEYPOINTS

__all__ = [
    "CALIBRATION_SCHEMA",
    "DETECTION_TRUTH_SCHEMA",
    "FORMAT",
    "HAND_STATE_SCHEMA",
    "IMAGE_SCHEMA",
    "JSON_SCHEMAS",
    "KEYPOINTS2D_SCHEMA",
    "KEYPOINTS3D_SCHEMA",
    "METADATA_NAME",
    "RMS_METADATA_KEY",
    "TF_SCHEMA",
    "TF_TOPIC",
    "TRUTH_HAND_STATE_TOPIC",
    "TRUTH_KEYPOINTS3D_TOPIC",
    "WORLD_FRAME",
    "DetectionTruth",
    "MultiViewFrame",
    "Session",
    "SessionError",
    "SessionWriter",
    "TruthFrame",
    "calibration_topic",
    "detection_truth_topic",
    "group_frames",
    "image_topic",
    "iter_groups",
    "keypoints_topic",
    "matrix_from_quaternion_xyzw",
    "quaternion_xyzw_from_matrix",
]

log = logging.getLogger("mvcap.formats.session")
T = TypeVar("T")

# --------------------------------------------------------------------------------------------------
# Records


class SessionError(MvcapError):
    """A session file is unusable (not MCAP, truncated, malformed message, no cameras, ...)."""


@dataclass(frozen=True, eq=False)
class MultiViewFrame:
    """Keypoint detections of every camera at one moment (a group of per-camera messages).

    Attributes
    ----------
    index : int
        0, 1, ... in time order.
    timestamp_ns : int
        Median capture time of the grouped messages.
    cameras : tuple of str
        All cameras of the session, in rig order (C of them).
    points : array, shape (C, 21, 2)
        Pixels of the distorted image; NaN where a keypoint is missing (whole camera if absent).
    scores : array, shape (C, 21)
        Detector scores; NaN where missing.
    present : array of bool, shape (C,)
        The camera had a message in this group.
    camera_times_ns : array of int64, shape (C,)
        Capture time per camera, -1 where absent.
    source_frames : array of int64, shape (C,)
        The ``frame`` field of each camera's message (-1 where absent); for frames grouped from images,
        the image's index in its camera's stream.
    images : tuple of (bytes, str) or None, length C, or None
        For frames grouped from images (:meth:`Session.iter_frames` with ``source="images"``): each
        camera's encoded image and its format ("jpeg" or "png"), None where absent; None otherwise.
    """

    index: int
    timestamp_ns: int
    cameras: tuple[str, ...]
    points: np.ndarray
    scores: np.ndarray
    present: np.ndarray
    camera_times_ns: np.ndarray
    source_frames: np.ndarray
    images: tuple[tuple[bytes, str] | None, ...] | None = None

    @property
    def complete(self) -> bool:
        """Every camera has a message in this frame."""
        return bool(self.present.all())


@dataclass(frozen=True, eq=False)
class TruthFrame:
    """Ground truth of one simulated frame.

    Attributes
    ----------
    frame : int
    timestamp_ns : int
    keypoints3d : array, shape (21, 3)
        World metres (NaN if the file lacks /truth/keypoints3d).
    palm_rotation : array, shape (3, 3)
        Palm-to-world rotation (NaN if the file lacks /truth/hand_state).
    palm_translation : array, shape (3,)
        Palm-to-world translation, metres.
    joints : array, shape (20,)
        Joint angles (radians) in the order of :data:`mvcap.hand.JOINT_NAMES`.
    """

    frame: int
    timestamp_ns: int
    keypoints3d: np.ndarray
    palm_rotation: np.ndarray
    palm_translation: np.ndarray
    joints: np.ndarray


@dataclass(frozen=True, eq=False)
class DetectionTruth:
    """What one simulated detection message should have been.

    Attributes
    ----------
    camera : str
    frame : int
    timestamp_ns : int
    points : array, shape (21, 2)
        Noise-free projections in pixels; NaN if behind the camera.
    outlier : array of bool, shape (21,)
        The detection of this keypoint is a simulated gross outlier.
    occluded : array of bool, shape (21,)
        The keypoint is hidden in this view.
    """

    camera: str
    frame: int
    timestamp_ns: int
    points: np.ndarray
    outlier: np.ndarray
    occluded: np.ndarray


# --------------------------------------------------------------------------------------------------
# Frame grouping


def iter_groups(
    events: Iterable[tuple[int, int, T]], n_cameras: int, tolerance_ns: int
) -> Iterator[list[tuple[int, T] | None]]:
    """Group per-camera messages into multi-view frames by capture time, streaming.

    Rule: walk the messages in time order; a group starts at the earliest message not yet
    assigned (its anchor, time ``t0``) and takes, for every camera, the earliest unassigned
    message of that camera with time ``<= t0 + tolerance_ns``; at most one per camera. Messages
    left over (a second message of a camera inside the window) start or join later groups.

    Parameters
    ----------
    events : iterable of (time_ns, camera_index, payload)
        In non-decreasing time order; ``camera_index`` in ``[0, n_cameras)``.
    n_cameras : int
    tolerance_ns : int
        Window length after the anchor, >= 0 (the session default is half a frame period).

    Yields
    ------
    group : list of length n_cameras
        ``(time_ns, payload)`` per camera, None where the camera has no message in the group.
        Groups come in order of their anchor time.

    Notes
    -----
    Memory holds only the messages within one window after the current anchor.
    """
    if tolerance_ns < 0:
        raise ValueError(f"tolerance_ns must be >= 0, got {tolerance_ns}")
    source = iter(events)
    pending: deque[tuple[int, int, T]] = deque()
    exhausted = False
    previous_time: int | None = None

    def pull() -> bool:
        nonlocal exhausted, previous_time
        try:
            time, camera, payload = next(source)
        except StopIteration:
            exhausted = True
            return False
        if previous_time is not None and time < previous_time:
            raise ValueError(f"events must be in time order: {time} after {previous_time}")
        if not 0 <= camera < n_cameras:
            raise ValueError(f"camera index {camera} outside [0, {n_cameras})")
        previous_time = time
        pending.append((time, camera, payload))
        return True

    while pending or (not exhausted and pull()):
        window_end = pending[0][0] + tolerance_ns
        while not exhausted and pending[-1][0] <= window_end:
            pull()
        group: list[tuple[int, T] | None] = [None] * n_cameras
        left: deque[tuple[int, int, T]] = deque()
        for time, camera, payload in pending:
            if time <= window_end and group[camera] is None:
                group[camera] = (time, payload)
            else:
                left.append((time, camera, payload))
        pending = left
        yield group


def frame_period_from_intervals(intervals: np.ndarray) -> int:
    """The frame period (ns) from the intervals between consecutive messages of each camera, shape (N,), N > 0.

    The median (robust to dropped frames and late starts), refined by the mean of the intervals within
    half a median of it (see :meth:`Session.frame_period_ns`).
    """
    median = float(np.median(intervals))
    regular = intervals[np.abs(intervals - median) <= 0.5 * median]
    return round(float(regular.mean()) if regular.size else median)


def group_frames(times: Sequence[np.ndarray | Sequence[int]], tolerance_ns: int) -> np.ndarray:
    """Group per-camera capture times into multi-view frames (the rule of :func:`iter_groups`).

    Parameters
    ----------
    times : sequence of C arrays of int, shape (M_c,) each
        Capture times (ns) of each camera's messages, in any order.
    tolerance_ns : int

    Returns
    -------
    groups : array of int64, shape (G, C)
        For each frame and camera, the index into ``times[c]`` of the grouped message, -1 where
        absent. Rows are in time order.
    """
    arrays = [np.asarray(t, dtype=np.int64).reshape(-1) for t in times]
    all_times = np.concatenate([*arrays, np.zeros(0, np.int64)])
    cameras = np.concatenate(
        [np.full(a.size, c, np.int64) for c, a in enumerate(arrays)] + [np.zeros(0, np.int64)]
    )
    positions = np.concatenate([np.arange(a.size) for a in arrays] + [np.zeros(0, np.int64)])
    order = np.lexsort((positions, cameras, all_times))
    events = zip(all_times[order].tolist(), cameras[order].tolist(), positions[order].tolist(), strict=True)
    rows = [
        [-1 if entry is None else entry[1] for entry in group]
        for group in iter_groups(events, len(arrays), tolerance_ns)
    ]
    return np.array(rows, dtype=np.int64).reshape(-1, len(arrays))


def _median_time(times: list[int]) -> int:
    ordered = sorted(times)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else (ordered[middle - 1] + ordered[middle]) // 2


# --------------------------------------------------------------------------------------------------
# Reading


#: Largest pixel coordinate a keypoint may have (|u|, |v|): detections lie in or near the image, and beyond
#: this the undistortion's and triangulation's polynomials would overflow to inf, which no output can hold.
MAX_PIXEL = 1e7


def _numbers(value: Any, shape: tuple[int, ...], where: str, what: str,
             bounds: tuple[float, float] | None = None) -> np.ndarray:
    """A JSON list of numbers (null entries become NaN rows) as a float array of ``shape``.

    The numbers given must be finite (JSON's ``1e400`` reads as inf, ``NaN`` as not-a-number: null says
    "missing") and, with ``bounds``, within them.
    """
    if not isinstance(value, list) or len(value) != shape[0]:
        raise SessionError(f"{where}: '{what}' must be a list of {shape[0]} entries")
    filler = math.nan if len(shape) == 1 else [math.nan] * shape[1]
    rows = [filler if entry is None else entry for entry in value]
    try:
        raw = np.array(rows)
    except (TypeError, ValueError, OverflowError) as exc:
        raise SessionError(f"{where}: '{what}' entries must be numbers or null") from exc
    if raw.shape != shape or raw.dtype.kind not in "iuf":
        raise SessionError(
            f"{where}: '{what}' must be {shape[0]} entries of {shape[1:] or 'one'} numbers or null"
        )
    raw = raw.astype(np.float64)
    given = raw[np.array([entry is not None for entry in value])]
    if not np.isfinite(given).all():
        raise SessionError(f"{where}: '{what}' must be finite numbers or null, got {given[~np.isfinite(given)][0]}")
    if bounds is not None and given.size and not (bounds[0] <= given.min() and given.max() <= bounds[1]):
        bad = given[(given < bounds[0]) | (given > bounds[1])][0]
        raise SessionError(f"{where}: '{what}' must lie in [{bounds[0]:g}, {bounds[1]:g}], got {bad:g}")
    return raw


def _booleans(value: Any, where: str, what: str) -> np.ndarray:
    if (
        not isinstance(value, list)
        or len(value) != N_KEYPOINTS
        or not all(isinstance(v, bool) for v in value)
    ):
        raise SessionError(f"{where}: '{what}' must be a list of {N_KEYPOINTS} booleans")
    return np.array(value, dtype=bool)


def _frame_number(obj: Any, where: str) -> int:
    if not isinstance(obj, dict):
        raise SessionError(f"{where}: expected a JSON object")
    frame = obj.get("frame")
    if isinstance(frame, bool) or not isinstance(frame, int) or not 0 <= frame < 2**63:
        raise SessionError(f"{where}: 'frame' must be an integer in [0, 2^63)")
    return frame


@dataclass(frozen=True)
class _CameraRecord:
    """What the file says about one camera."""

    image_size: tuple[int, int] | None = None
    camera: Camera | None = None  # fully calibrated (intrinsics + pose)


class Session:
    """A recorded session, read lazily and streamed.

    Use :meth:`open`. Attributes: ``path``; ``cameras`` (rig order: the order of the cameras in
    ``/tf``, then the uncalibrated ones sorted by name); ``rig`` (the session's calibration, or the
    ``calib`` override restricted to the session's cameras; None when some camera has no
    calibration); ``metadata`` (records by name); ``has_truth``; ``reader`` (the :class:`McapReader`).
    """

    def __init__(self, path: str | Path, calib: Rig | None = None) -> None:
        self.path = Path(path)
        try:
            self.reader = McapReader(self.path)
            self._channels = self.reader.channels()
            self.metadata: dict[str, dict[str, str]] = self.reader.metadata()
        except McapFormatError as exc:
            raise SessionError(str(exc)) from exc
        self._topics = {info.topic: info for info in self._channels}
        names = {match.group(1) for topic in self._topics if (match := _CAMERA_TOPIC.match(topic))}
        names -= _RESERVED_NAMES
        if not names:
            raise SessionError(
                f"{self.path}: no camera topics (/<cam>/keypoints2d, /<cam>/image or /<cam>/calibration)"
            )
        self._check_schemas(names)
        tf_order, records = self._read_calibration(names)
        self.cameras: list[str] = [name for name in tf_order if name in names] + sorted(names - set(tf_order))
        self._records = {name: records.get(name, _CameraRecord()) for name in self.cameras}
        self.has_truth = any(topic.startswith("/truth/") for topic in self._topics)
        self.has_keypoints = any(keypoints_topic(name) in self._topics for name in self.cameras)
        self.has_images = any(image_topic(name) in self._topics for name in self.cameras)
        self.calibration_source: str | None
        if calib is not None:
            self.rig: Rig | None = self._override(calib)
            self.calibration_source = "override"
        elif all(self._records[name].camera is not None for name in self.cameras):
            self.rig = Rig([self._records[name].camera for name in self.cameras])  # type: ignore[misc]
            self.calibration_source = "session"
        else:
            missing = [name for name in self.cameras if self._records[name].camera is None]
            if len(missing) < len(self.cameras):
                log.warning("%s: cameras %s are not calibrated; the session has no rig", self.path, missing)
            self.rig = None
            self.calibration_source = None
        self._frame_period_ns: int | None = None

    @classmethod
    def open(cls, path: str | Path, calib: Rig | None = None) -> Session:
        """Open a session file; ``calib`` overrides the session's calibration.

        Raises
        ------
        SessionError
            Not MCAP, empty, truncated, corrupt, no camera topics, a malformed calibration, or a
            ``calib`` lacking a session camera or disagreeing on its image size.
        """
        return cls(path, calib)

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r}, cameras={self.cameras})"

    # -- opening -----------------------------------------------------------------------------------

    def _check_schemas(self, names: set[str]) -> None:
        expected = {TF_TOPIC: (TF_SCHEMA, "protobuf")}
        for name in sorted(names):
            expected[calibration_topic(name)] = (CALIBRATION_SCHEMA, "protobuf")
            expected[image_topic(name)] = (IMAGE_SCHEMA, "protobuf")
            expected[keypoints_topic(name)] = (KEYPOINTS2D_SCHEMA, "json")
            expected[detection_truth_topic(name)] = (DETECTION_TRUTH_SCHEMA, "json")
        expected[TRUTH_KEYPOINTS3D_TOPIC] = (KEYPOINTS3D_SCHEMA, "json")
        expected[TRUTH_HAND_STATE_TOPIC] = (HAND_STATE_SCHEMA, "json")
        for topic, (schema_name, encoding) in expected.items():
            info = self._topics.get(topic)
            if info is not None and (info.schema_name, info.message_encoding) != (schema_name, encoding):
                raise SessionError(
                    f"{self.path}: topic {topic} has schema {info.schema_name!r} ({info.message_encoding}), "
                    f"expected {schema_name!r} ({encoding})"
                )

    def _messages(self, topics: Iterable[str]) -> Iterator[DecodedMessage]:
        topics = [topic for topic in topics if topic in self._topics]
        if not topics:
            return
        try:
            yield from self.reader.iter_messages(topics)
        except McapFormatError as exc:
            raise SessionError(str(exc)) from exc

    def _read_calibration(self, names: set[str]) -> tuple[list[str], dict[str, _CameraRecord]]:
        """Camera order of ``/tf`` and each camera's image size / calibration (first message of each)."""
        calibrations: dict[str, Any] = {}
        transforms: dict[str, Any] = {}
        tf_order: list[str] = []
        wanted = {calibration_topic(name): name for name in names}
        pending_calibrations = {topic for topic in wanted if topic in self._topics}
        has_tf = TF_TOPIC in self._topics
        messages = self._messages([*pending_calibrations, TF_TOPIC])
        for topic, _, message in messages:
            if topic == TF_TOPIC:
                for transform in message.transforms:
                    child = transform.child_frame_id
                    if child not in transforms:
                        transforms[child] = transform
                        tf_order.append(child)
            elif topic in pending_calibrations:
                calibrations[wanted[topic]] = message
                pending_calibrations.discard(topic)
            if not pending_calibrations and (not has_tf or names <= set(transforms)):
                break
        messages.close()
        records = {}
        for name in names:
            records[name] = self._camera_record(name, calibrations.get(name), transforms.get(name))
        return tf_order, records

    def _camera_record(self, name: str, calibration: Any, transform: Any) -> _CameraRecord:
        if calibration is None:
            return _CameraRecord()
        where = f"{self.path}: {calibration_topic(name)}"
        width, height = int(calibration.width), int(calibration.height)
        if width <= 0 or height <= 0:
            raise SessionError(f"{where}: image size must be positive, got {width}x{height}")
        size = (width, height)
        K = np.array(calibration.K, dtype=np.float64)
        if K.size != 9:
            raise SessionError(f"{where}: K must have 9 values, got {K.size}")
        if K[0] == 0:  # Foxglove and ROS mark an uncalibrated camera with K[0] == 0
            return _CameraRecord(image_size=size)
        D = np.array(calibration.D, dtype=np.float64)
        model = calibration.distortion_model
        if model == "plumb_bob" and D.size in (4, 5):
            dist = D
        elif model == "rational_polynomial" and D.size == 8:
            dist = D
        elif D.size == 0 or not D.any():
            dist = np.zeros(5)
        else:
            raise SessionError(
                f"{where}: distortion model {model!r} with {D.size} coefficients is not supported "
                "(use plumb_bob with 5 or rational_polynomial with 8)"
            )
        if transform is None:
            return _CameraRecord(image_size=size)
        tf_where = f"{self.path}: {TF_TOPIC} transform of {name!r}"
        if transform.parent_frame_id != WORLD_FRAME:
            raise SessionError(
                f"{tf_where}: parent frame is {transform.parent_frame_id!r}; mvcap needs {WORLD_FRAME!r}"
            )
        rotation = transform.rotation
        quaternion = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
        norm = float(np.linalg.norm(quaternion))
        if not math.isfinite(norm) or abs(norm - 1) > 1e-6:
            raise SessionError(f"{tf_where}: rotation is not a unit quaternion (norm {norm:.6g})")
        centre = np.array([transform.translation.x, transform.translation.y, transform.translation.z])
        camera_to_world = matrix_from_quaternion_xyzw(quaternion)
        R = camera_to_world.T
        rms_text = self.reader.channel_metadata(calibration_topic(name)).get(RMS_METADATA_KEY)
        try:
            rms = None if rms_text is None else float(rms_text)
            camera = Camera(
                name=name, image_size=size, K=K.reshape(3, 3), dist=dist, R=R, t=-R @ centre, rms_px=rms
            )
        except (CalibrationError, ValueError) as exc:
            raise SessionError(f"{where}: {exc}") from exc
        return _CameraRecord(image_size=size, camera=camera)

    def _override(self, calib: Rig) -> Rig:
        missing = [name for name in self.cameras if name not in calib]
        if missing:
            raise SessionError(
                f"--calib: no camera {', '.join(missing)} (session {self.path.name} has cameras "
                f"{', '.join(self.cameras)}; calibration has {', '.join(calib.names)})"
            )
        for name in self.cameras:
            recorded = self._records[name].image_size
            if recorded is not None and tuple(calib[name].image_size) != recorded:
                raise SessionError(
                    f"--calib: camera {name} is {calib[name].width}x{calib[name].height} but session "
                    f"{self.path.name} records {recorded[0]}x{recorded[1]} images"
                )
        return calib.subset(self.cameras)

    # -- queries -----------------------------------------------------------------------------------

    def channels(self) -> list[ChannelInfo]:
        """The file's channels (topic, schema name, schema encoding, message encoding, count)."""
        return list(self._channels)

    def image_size(self, camera: str) -> tuple[int, int] | None:
        """``(width, height)`` of a camera from the rig or the recorded calibration, None if unknown."""
        if self.rig is not None:
            return tuple(self.rig[camera].image_size)  # type: ignore[return-value]
        return self._records[camera].image_size

    def recorded_camera(self, camera: str) -> Camera | None:
        """The calibration the file itself holds for ``camera`` (intrinsics and pose), None if incomplete."""
        return self._records[self._check_camera(camera)].camera

    def message_count(self, topic: str) -> int:
        info = self._topics.get(topic)
        return 0 if info is None else info.message_count

    def frame_period_ns(self) -> int:
        """The frame period from the intervals between consecutive keypoint messages of each camera, ns.

        A session without keypoints (images only, before detection) uses its images instead.

        The median of all cameras' intervals (robust to dropped frames and late starts), refined by
        the mean of the intervals within half a median of it: within a run of consecutive frames the
        capture-time jitter telescopes, so the mean is accurate to ``2 * jitter * runs / intervals``
        where the median alone is only accurate to about the jitter over the square root of the count.

        Raises
        ------
        SessionError
            No camera has two keypoint messages.
        """
        if self._frame_period_ns is None:
            topic_of = keypoints_topic if self.has_keypoints else image_topic
            topics = [topic_of(name) for name in self.cameras if topic_of(name) in self._topics]
            try:
                times = self.reader.log_times(topics) if topics else {}
            except McapFormatError as exc:
                raise SessionError(str(exc)) from exc
            intervals = np.concatenate([np.diff(t) for t in times.values()] + [np.zeros(0, np.int64)])
            if intervals.size == 0:
                raise SessionError(
                    f"{self.path}: cannot tell the frame period: no camera has two keypoint or image messages"
                )
            self._frame_period_ns = frame_period_from_intervals(intervals)
        return self._frame_period_ns

    def default_tolerance_ns(self) -> int:
        """Half a frame period (0 when the period cannot be determined)."""
        try:
            return self.frame_period_ns() // 2
        except SessionError:
            return 0

    def iter_frames(self, tolerance_ns: int | None = None, source: str = "keypoints") -> Iterator[MultiViewFrame]:
        """Stream multi-view frames: per-camera messages grouped by capture time (see :func:`iter_groups`).

        Parameters
        ----------
        tolerance_ns : int, optional
            Grouping window after each frame's first message; default half a frame period.
        source : {"keypoints", "images"}
            Group the ``/<cam>/keypoints2d`` messages (points and scores filled in), or the
            ``/<cam>/image`` messages (``images`` filled in, points and scores NaN: a detector stage
            finds the keypoints).
        """
        if source not in ("keypoints", "images"):
            raise ValueError(f"source must be 'keypoints' or 'images', got {source!r}")
        tolerance = self.default_tolerance_ns() if tolerance_ns is None else int(tolerance_ns)
        topic_of = keypoints_topic if source == "keypoints" else image_topic
        camera_index = {topic_of(name): c for c, name in enumerate(self.cameras)}
        n_cameras = len(self.cameras)
        cameras = tuple(self.cameras)
        image_counts = [0] * n_cameras

        def events() -> Iterator[tuple[int, int, Any]]:
            for topic, time, message in self._messages(camera_index):
                yield time, camera_index[topic], (topic, message)

        for index, group in enumerate(iter_groups(events(), n_cameras, tolerance)):
            points = np.full((n_cameras, N_KEYPOINTS, 2), np.nan)
            scores = np.full((n_cameras, N_KEYPOINTS), np.nan)
            camera_times = np.full(n_cameras, -1, dtype=np.int64)
            source_frames = np.full(n_cameras, -1, dtype=np.int64)
            images: list[tuple[bytes, str] | None] = [None] * n_cameras
            for c, entry in enumerate(group):
                if entry is None:
                    continue
                time, (topic, message) = entry
                camera_times[c] = time
                if source == "images":
                    images[c] = (bytes(message.data), message.format)
                    source_frames[c] = image_counts[c]
                    image_counts[c] += 1
                    continue
                where = f"{self.path}: {topic} at log time {time}"
                source_frames[c] = _frame_number(message, where)
                named = message.get("camera", cameras[c])
                if named != cameras[c]:  # the message of another camera on this one's topic
                    raise SessionError(f"{where}: 'camera' is {shorten(named)}, not {cameras[c]!r} (the topic's)")
                points[c] = _numbers(message.get("points"), (N_KEYPOINTS, 2), where, "points",
                                     (-MAX_PIXEL, MAX_PIXEL))
                scores[c] = _numbers(message.get("scores"), (N_KEYPOINTS,), where, "scores", (0.0, 1.0))
            present = camera_times >= 0
            yield MultiViewFrame(
                index=index,
                timestamp_ns=_median_time(camera_times[present].tolist()),
                cameras=cameras,
                points=points,
                scores=scores,
                present=present,
                camera_times_ns=camera_times,
                source_frames=source_frames,
                images=tuple(images) if source == "images" else None,
            )

    def iter_truth(self) -> Iterator[TruthFrame]:
        """Stream the ground truth of a simulated session, one :class:`TruthFrame` per frame.

        ``/truth/keypoints3d`` and ``/truth/hand_state`` messages are joined on their ``frame``;
        fields of a topic the file lacks are NaN.
        """
        wanted = [
            topic for topic in (TRUTH_KEYPOINTS3D_TOPIC, TRUTH_HAND_STATE_TOPIC) if topic in self._topics
        ]
        pending: dict[int, dict[str, Any]] = {}
        for topic, time, message in self._messages(wanted):
            frame = _frame_number(message, f"{self.path}: {topic} at log time {time}")
            parts = pending.setdefault(frame, {"time": time})
            parts[topic] = (time, message)
            if all(name in parts for name in wanted):
                del pending[frame]
                yield self._truth_frame(frame, parts)
        for frame in sorted(pending):
            yield self._truth_frame(frame, pending[frame])

    def _truth_frame(self, frame: int, parts: dict[str, Any]) -> TruthFrame:
        keypoints = np.full((N_KEYPOINTS, 3), np.nan)
        rotation = np.full((3, 3), np.nan)
        translation = np.full(3, np.nan)
        joints = np.full(N_JOINTS, np.nan)
        if TRUTH_KEYPOINTS3D_TOPIC in parts:
            time, message = parts[TRUTH_KEYPOINTS3D_TOPIC]
            where = f"{self.path}: {TRUTH_KEYPOINTS3D_TOPIC} at log time {time}"
            keypoints = _numbers(message.get("points"), (N_KEYPOINTS, 3), where, "points")
        if TRUTH_HAND_STATE_TOPIC in parts:
            time, message = parts[TRUTH_HAND_STATE_TOPIC]
            where = f"{self.path}: {TRUTH_HAND_STATE_TOPIC} at log time {time}"
            palm, angles = message.get("palm"), message.get("joints")
            if not isinstance(palm, dict) or not isinstance(angles, dict):
                raise SessionError(f"{where}: 'palm' and 'joints' must be objects")
            quaternion = _numbers(palm.get("rotation"), (4,), where, "palm.rotation")
            if not np.isfinite(quaternion).all() or abs(np.linalg.norm(quaternion) - 1) > 1e-6:
                raise SessionError(f"{where}: 'palm.rotation' must be a unit quaternion [qx, qy, qz, qw]")
            rotation = matrix_from_quaternion_xyzw(quaternion)
            translation = _numbers(palm.get("translation"), (3,), where, "palm.translation")
            missing = [name for name in JOINT_NAMES if name not in angles]
            if missing:
                raise SessionError(f"{where}: 'joints' lacks {', '.join(missing)}")
            joints = _numbers([angles[name] for name in JOINT_NAMES], (N_JOINTS,), where, "joints")
        return TruthFrame(
            frame=frame,
            timestamp_ns=int(parts["time"]),
            keypoints3d=keypoints,
            palm_rotation=rotation,
            palm_translation=translation,
            joints=joints,
        )

    def iter_detection_truth(self, camera: str | None = None) -> Iterator[DetectionTruth]:
        """Stream ``/truth/<cam>/keypoints2d`` of one camera (or all cameras) in time order."""
        names = self.cameras if camera is None else [self._check_camera(camera)]
        topics = {detection_truth_topic(name): name for name in names}
        for topic, time, message in self._messages(topics):
            where = f"{self.path}: {topic} at log time {time}"
            yield DetectionTruth(
                camera=topics[topic],
                frame=_frame_number(message, where),
                timestamp_ns=time,
                points=_numbers(message.get("points"), (N_KEYPOINTS, 2), where, "points"),
                outlier=_booleans(message.get("outlier"), where, "outlier"),
                occluded=_booleans(message.get("occluded"), where, "occluded"),
            )

    def _check_camera(self, camera: str) -> str:
        if camera not in self._records:
            raise SessionError(f"{self.path}: no camera {camera!r} (cameras: {', '.join(self.cameras)})")
        return camera

    def iter_images(self, camera: str) -> Iterator[tuple[int, bytes, str]]:
        """Stream ``(log_time_ns, data, format)`` of a camera's encoded images."""
        for _, time, message in self._messages([image_topic(self._check_camera(camera))]):
            yield time, bytes(message.data), message.format


