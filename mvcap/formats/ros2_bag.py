"""A ROS 2 bag (MCAP storage) read as an mvcap image source: :class:`Ros2Bag`, :func:`open_ros2_bag`.

:class:`Ros2Bag` offers what the pipeline needs from a :class:`mvcap.formats.session.Session` for images,
with the same names and return types: ``cameras``, ``rig``, ``channels()``, ``image_size(camera)``,
``frame_period_ns()``, ``default_tolerance_ns()``, ``message_count(topic)`` and ``iter_images(camera)``
yielding ``(log_time_ns, data, format)``. Messages are CDR-decoded with the bag's ``ros2msg`` schemas;
each camera's intrinsics come from its first CameraInfo, or the rig from ``--calib``.

References
----------
ROS 2 ``sensor_msgs`` CameraInfo and REP 104 (distortion models); the MCAP ``ros2`` profile,
https://mcap.dev/spec/registry.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Message, Schema
from mcap_ros2.decoder import DecoderFactory

from mvcap.files import check_image
from mvcap.formats.mcap_reader import ChannelInfo, McapFormatError, McapReader
from mvcap.formats.ros2_images import encode_png, image_format, raw_image_to_array
from mvcap.formats.ros2_topics import (
    _IMAGE_SCHEMAS,
    CAMERA_INFO_SCHEMA,
    COMPRESSED_IMAGE_SCHEMA,
    TIME_SOURCES,
    Ros2BagError,
    UnsupportedImageError,
    _check_camera_name,
    _excluded_by_default,
    camera_info_candidates,
    camera_name_for_topic,
    parse_camera_topics,
)
from mvcap.formats.session import frame_period_from_intervals
from mvcap.geometry.camera import CalibrationError, Camera, Rig

__all__ = ["Ros2Bag", "is_ros2_bag", "open_ros2_bag"]

log = logging.getLogger("mvcap.formats.ros2_bag")


def _field(message: Any, *names: str) -> Any:
    """A message field by its ROS 2 name (or the ROS 1 spelling, e.g. ``K`` for ``k``), None if absent."""
    for name in names:
        value = getattr(message, name, None)
        if value is not None:
            return value
    return None


@dataclass(frozen=True)
class _Topic:
    """One image topic of the bag: its channels share one schema."""

    topic: str
    schema_name: str
    message_count: int


@dataclass(frozen=True)
class _FirstImage:
    """What the first message of a camera's image topic says."""

    time_ns: int
    size: tuple[int, int]
    format: str  # "jpeg", "png" or the raw encoding


def _resolve_bag_path(path: Path) -> Path:
    """A rosbag2 directory holding one MCAP file is read as that file."""
    if not path.is_dir():
        return path
    files = sorted(path.glob("*.mcap"))
    if len(files) == 1:
        return files[0]
    if not files:
        hint = " (it holds SQLite .db3 files: convert with `ros2 bag convert` to MCAP storage)" if any(
            path.glob("*.db3")
        ) else ""
        raise Ros2BagError(f"{path}: a directory without an .mcap file{hint}")
    raise Ros2BagError(
        f"{path}: a split bag of {len(files)} .mcap files; merge them first (`mcap merge` or `ros2 bag convert`)"
    )


def is_ros2_bag(path: str | Path) -> bool:
    """True when ``path`` (an MCAP file, or a rosbag2 directory with one) is a ROS 2 bag.

    A ROS 2 bag has the MCAP profile ``ros2`` or CDR-encoded channels; anything else (an mvcap session,
    not MCAP at all) gives False, so a caller can try :meth:`Session.open` next and report its error.
    """
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file() or any(path.glob("*.mcap"))
    try:
        reader = McapReader(path)
    except (McapFormatError, Ros2BagError, OSError):
        return False
    return reader.profile == "ros2" or any(info.message_encoding == "cdr" for info in reader.channels())


# --------------------------------------------------------------------------------------------------
# The bag


class Ros2Bag:
    """A ROS 2 bag read as an mvcap image source (use :func:`open_ros2_bag`).

    Mirrors the image part of :class:`mvcap.formats.session.Session`.

    Attributes
    ----------
    path : Path
        The MCAP file.
    cameras : list of str
        Camera names in rig order.
    rig : Rig
        The ``rig`` argument restricted to the bag's cameras, or (one camera) the CameraInfo intrinsics
        with the camera at the world origin.
    calibration_source : {"override", "camera_info"}
    image_topics : dict of str to str
        Camera -> its ROS image topic.
    camera_info_topics : dict of str to (str or None)
        Camera -> the CameraInfo topic used, None when there is none.
    time_source : {"header", "log"}
    metadata : dict
        The bag's MCAP metadata records by name.
    has_truth : bool
        Always False (Session compatibility).
    reader : McapReader
    """

    def __init__(
        self,
        path: str | Path,
        camera_topics: Mapping[str, str] | None = None,
        rig: Rig | None = None,
        *,
        camera_info_topics: Mapping[str, str] | None = None,
        time_source: str = "header",
    ) -> None:
        if time_source not in TIME_SOURCES:
            raise Ros2BagError(f"--ros-time: must be one of {', '.join(TIME_SOURCES)}, got {time_source!r}")
        self.path = _resolve_bag_path(Path(path))
        self.time_source = time_source
        self.has_truth = False
        self._check_not_sqlite()
        try:
            self.reader = McapReader(self.path)
            self._channels = self.reader.channels()
            self.metadata: dict[str, dict[str, str]] = self.reader.metadata()
        except McapFormatError as exc:
            raise Ros2BagError(str(exc)) from exc
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._decoder_factory = DecoderFactory()
        self._topics = self._image_topics()
        self._info_schemas = {
            info.topic: info.schema_name for info in self._channels if info.schema_name == CAMERA_INFO_SCHEMA
        }
        if camera_topics:
            self.image_topics = self._explicit_mapping(dict(camera_topics))
            self._first = {camera: self._first_image(camera) for camera in self.image_topics}
        else:
            self.image_topics, self._first = self._default_mapping()
        self._topic_camera = {topic: camera for camera, topic in self.image_topics.items()}
        self.camera_info_topics = self._find_camera_info(dict(camera_info_topics or {}))
        infos = {camera: self._camera_info(camera) for camera in self.image_topics}
        self.rig, self.calibration_source = self._make_rig(infos, rig)
        self.cameras: list[str] = self.rig.names
        self._frame_period_ns: int | None = None

    def __repr__(self) -> str:
        return f"Ros2Bag({str(self.path)!r}, cameras={self.cameras})"

    # -- opening -----------------------------------------------------------------------------------

    def _check_not_sqlite(self) -> None:
        try:
            with open(self.path, "rb") as handle:
                head = handle.read(16)
        except OSError:
            return  # McapReader reports a missing or unreadable file
        if head.startswith(b"SQLite format 3\x00"):
            raise Ros2BagError(
                f"{self.path}: a rosbag2 SQLite (.db3) bag, not MCAP: convert it with "
                "`ros2 bag convert` to the mcap storage, or record with `ros2 bag record -s mcap`"
            )

    def _image_topics(self) -> dict[str, _Topic]:
        """Every topic with an image schema, checked to be ROS 2 (cdr + ros2msg) and consistent."""
        topics: dict[str, _Topic] = {}
        for info in self._channels:
            if info.schema_name not in _IMAGE_SCHEMAS:
                continue
            where = f"{self.path}: topic {info.topic}"
            if info.message_encoding != "cdr":
                raise Ros2BagError(f"{where}: message encoding {info.message_encoding!r}, expected 'cdr' (ROS 2)")
            if info.schema_encoding != "ros2msg":
                raise Ros2BagError(
                    f"{where}: schema encoding {info.schema_encoding!r} is not supported (only 'ros2msg')"
                )
            previous = topics.get(info.topic)
            if previous is not None and previous.schema_name != info.schema_name:
                raise Ros2BagError(f"{where}: channels with two schemas ({previous.schema_name}, {info.schema_name})")
            count = info.message_count + (previous.message_count if previous else 0)
            topics[info.topic] = _Topic(info.topic, info.schema_name, count)
        return topics

    def _no_images(self, detail: str = "") -> Ros2BagError:
        others = sorted({info.topic for info in self._channels})
        listed = ", ".join(others[:12]) + (" ..." if len(others) > 12 else "")
        return Ros2BagError(
            f"{self.path}: no usable image topics (sensor_msgs/msg/CompressedImage or Image){detail}; "
            f"topics: {listed or 'none'}"
        )

    def _explicit_mapping(self, mapping: dict[str, str]) -> dict[str, str]:
        mapping = parse_camera_topics(mapping)
        for camera, topic in mapping.items():
            if topic not in self._topics:
                schema = next((info.schema_name for info in self._channels if info.topic == topic), None)
                if schema is not None:
                    raise Ros2BagError(
                        f"--camera-topic {camera}={topic}: the topic has schema {schema!r}, not an image "
                        f"({', '.join(_IMAGE_SCHEMAS)})"
                    )
                available = ", ".join(sorted(self._topics)) or "none"
                raise Ros2BagError(
                    f"--camera-topic {camera}={topic}: no such topic in {self.path.name} (image topics: {available})"
                )
            if self._topics[topic].message_count == 0:
                raise Ros2BagError(f"--camera-topic {camera}={topic}: the topic has no messages")
        return mapping

    def _default_mapping(self) -> tuple[dict[str, str], dict[str, _FirstImage]]:
        """Cameras from the topic names (:func:`camera_name_for_topic`), one topic each."""
        by_camera: dict[str, list[str]] = {}
        skipped: list[str] = []
        for topic in sorted(self._topics):
            reason = _excluded_by_default(topic)
            if reason is None and self._topics[topic].message_count == 0:
                reason = "no messages"
            if reason is not None:
                log.info("%s: skipping %s (%s)", self.path, topic, reason)
                skipped.append(topic)
                continue
            camera = camera_name_for_topic(topic)
            by_camera.setdefault(camera, []).append(topic)
        mapping: dict[str, str] = {}
        first: dict[str, _FirstImage] = {}
        for camera in sorted(by_camera):
            candidates = by_camera[camera]
            # image_transport records the same images raw and compressed: take the compressed stream
            # (passed through, no re-encoding), and the raw one if the compressed one is unusable.
            compressed = [t for t in candidates if self._topics[t].schema_name == COMPRESSED_IMAGE_SCHEMA]
            raw = [t for t in candidates if t not in compressed]
            for group in (compressed, raw):
                if not group:
                    continue
                if len(group) > 1:
                    raise Ros2BagError(
                        f"{self.path}: topics {', '.join(group)} all map to camera {camera!r}: choose with "
                        f"--camera-topic {camera}=TOPIC"
                    )
                topic = group[0]
                _check_camera_name(camera, f"{self.path}: topic {topic}")
                try:
                    first[camera] = self._first_image(camera, topic)
                except UnsupportedImageError as exc:
                    # e.g. a 32FC1 or 16UC1 depth stream under an unusual name: not a camera image
                    log.warning("skipping %s: %s", topic, exc)
                    skipped.append(topic)
                    continue
                mapping[camera] = topic
                break
        if not mapping:
            detail = f" ({len(skipped)} skipped: {', '.join(skipped)}; name one with --camera-topic)" if skipped else ""
            raise self._no_images(detail)
        return mapping, first

    def _find_camera_info(self, explicit: dict[str, str]) -> dict[str, str | None]:
        result: dict[str, str | None] = {}
        unknown = sorted(set(explicit) - set(self.image_topics))
        if unknown:
            raise Ros2BagError(
                f"--camera-info-topic: no camera {', '.join(unknown)} (cameras: {', '.join(self.image_topics)})"
            )
        for camera, topic in self.image_topics.items():
            if camera in explicit:
                info_topic = explicit[camera]
                if self._info_schemas.get(info_topic) != CAMERA_INFO_SCHEMA:
                    raise Ros2BagError(
                        f"--camera-info-topic {camera}={info_topic}: no {CAMERA_INFO_SCHEMA} topic of that name in "
                        f"{self.path.name} (CameraInfo topics: {', '.join(sorted(self._info_schemas)) or 'none'})"
                    )
                result[camera] = info_topic
            else:
                result[camera] = next((t for t in camera_info_candidates(topic) if t in self._info_schemas), None)
        used: dict[str, str] = {}
        for camera, info_topic in result.items():
            if info_topic is None:
                continue
            if info_topic in used:
                raise Ros2BagError(
                    f"{self.path}: cameras {used[info_topic]} and {camera} would both use {info_topic}: give each "
                    "its own with --camera-info-topic CAMERA=TOPIC"
                )
            used[info_topic] = camera
        return result

    # -- decoding ----------------------------------------------------------------------------------

    def _decode(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        decoder = self._decoders.get(channel.id)
        if decoder is None:
            if schema is None or schema.encoding != "ros2msg":
                raise Ros2BagError(f"{self.path}: topic {channel.topic}: no ros2msg schema to decode it")
            try:
                decoder = self._decoder_factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # the msgdef parser raises many types on malformed text
                raise Ros2BagError(
                    f"{self.path}: topic {channel.topic}: schema {schema.name!r} cannot be parsed ({exc})"
                ) from exc
            if decoder is None:
                raise Ros2BagError(
                    f"{self.path}: topic {channel.topic}: cannot decode {channel.message_encoding!r} messages"
                )
            self._decoders[channel.id] = decoder
        try:
            return decoder(message.data)
        except Exception as exc:  # struct.error, UnicodeDecodeError, ValueError, ... on malformed CDR
            raise Ros2BagError(
                f"{self.path}: topic {channel.topic}: CDR decode error in the message at log time "
                f"{message.log_time} ({type(exc).__name__}: {exc})"
            ) from exc

    def _raw(self, topics: Iterable[str]) -> Iterator[tuple[Schema | None, Channel, Message]]:
        try:
            yield from self.reader.iter_raw(list(topics))
        except McapFormatError as exc:
            raise Ros2BagError(str(exc)) from exc

    def _capture_time(self, decoded: Any, message: Message, topic: str) -> int:
        if self.time_source == "log":
            return int(message.log_time)
        stamp = getattr(_field(decoded, "header"), "stamp", None)
        seconds, nanoseconds = getattr(stamp, "sec", None), getattr(stamp, "nanosec", None)
        where = f"{self.path}: topic {topic} at log time {message.log_time}"
        if not isinstance(seconds, int) or not isinstance(nanoseconds, int):
            raise Ros2BagError(f"{where}: the message has no header.stamp (use --ros-time log)")
        if seconds < 0 or not 0 <= nanoseconds < 1_000_000_000:
            raise Ros2BagError(f"{where}: invalid header.stamp {seconds} s {nanoseconds} ns (use --ros-time log)")
        time = seconds * 1_000_000_000 + nanoseconds
        return time if time else int(message.log_time)  # an unstamped message: the recorder's time

    def _encoded(
        self, decoded: Any, topic: str, log_time: int, size: tuple[int, int] | None
    ) -> tuple[bytes, str, tuple[int, int] | None]:
        """``(data, format, size)`` of one image message; raw images become PNG (size None: not decoded)."""
        where = f"{self.path}: topic {topic} at log time {log_time}"
        data = _field(decoded, "data")
        if not isinstance(data, bytes | bytearray):
            raise Ros2BagError(f"{where}: the message has no uint8[] data field")
        if self._topics[topic].schema_name == COMPRESSED_IMAGE_SCHEMA:
            fmt = image_format(data)
            if fmt is None:
                raise UnsupportedImageError(
                    f"{where}: unsupported CompressedImage format {_field(decoded, 'format')!r} "
                    "(the data is neither JPEG nor PNG)"
                )
            return bytes(data), fmt, None
        width, height = _field(decoded, "width"), _field(decoded, "height")
        step, encoding = _field(decoded, "step"), _field(decoded, "encoding")
        if not all(isinstance(value, int) for value in (width, height, step)) or not isinstance(encoding, str):
            raise Ros2BagError(f"{where}: the Image message lacks width, height, step or encoding")
        if size is not None and (width, height) != size:
            raise Ros2BagError(f"{where}: a {width}x{height} image in a {size[0]}x{size[1]} stream")
        image = raw_image_to_array(
            encoding, width, height, step, data, bool(_field(decoded, "is_bigendian")), where=where
        )
        return encode_png(image), "png", (width, height)

    def _first_image(self, camera: str, topic: str | None = None) -> _FirstImage:
        topic = topic or self.image_topics[camera]
        messages = self._raw([topic])
        try:
            for schema, channel, message in messages:
                decoded = self._decode(schema, channel, message)
                time = self._capture_time(decoded, message, topic)
                data, fmt, size = self._encoded(decoded, topic, message.log_time, None)
                if size is None:
                    where = f"{self.path}: topic {topic} at log time {message.log_time}"
                    check_image(data, where, Ros2BagError)  # header first: the size limit (docs/limits.md)
                    try:
                        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
                    except cv2.error:  # an empty or malformed buffer; most corrupt images give None
                        image = None
                    if image is None or not image.size:
                        raise Ros2BagError(
                            f"{self.path}: topic {topic} at log time {message.log_time}: the {fmt} image cannot "
                            "be decoded"
                        )
                    size = (int(image.shape[1]), int(image.shape[0]))
                return _FirstImage(time, size, fmt if fmt == "jpeg" else str(_field(decoded, "encoding") or fmt))
        finally:
            messages.close()
        raise Ros2BagError(f"{self.path}: topic {topic} has no messages")

    # -- calibration -------------------------------------------------------------------------------

    def _camera_info(self, camera: str) -> tuple[tuple[int, int], Camera | None] | None:
        """``(image size, intrinsics or None if uncalibrated)`` from the camera's first CameraInfo."""
        topic = self.camera_info_topics[camera]
        if topic is None:
            return None
        messages = self._raw([topic])
        try:
            entry = next(messages, None)
        finally:
            messages.close()
        if entry is None:
            log.warning("%s: %s has no messages", self.path, topic)
            return None
        decoded = self._decode(*entry)
        where = f"{self.path}: topic {topic}"
        width, height = _field(decoded, "width"), _field(decoded, "height")
        if not isinstance(width, int) or not isinstance(height, int) or width <= 0 or height <= 0:
            raise Ros2BagError(f"{where}: image size must be positive, got {width}x{height}")
        size = (width, height)
        binning = [_field(decoded, "binning_x") or 0, _field(decoded, "binning_y") or 0]
        roi = _field(decoded, "roi")
        roi_box = tuple(int(getattr(roi, name, 0) or 0) for name in ("x_offset", "y_offset", "width", "height"))
        if max(binning) > 1 or (roi_box[2:] != (0, 0) and roi_box != (0, 0, width, height)):
            raise Ros2BagError(f"{where}: binning {binning} or region of interest {list(roi_box)} is not supported")
        K = np.asarray(_field(decoded, "k", "K") or [], dtype=np.float64)
        if K.size != 9:
            raise Ros2BagError(f"{where}: k must have 9 values, got {K.size}")
        if K[0] == 0:  # ROS marks an uncalibrated camera with K[0] == 0
            return size, None
        D = np.asarray(_field(decoded, "d", "D") or [], dtype=np.float64)
        model = _field(decoded, "distortion_model") or ""
        if D.size == 0 or (np.isfinite(D).all() and not D.any()):
            dist = np.zeros(5)
        elif model == "plumb_bob" and D.size in (4, 5):
            dist = D
        elif model == "rational_polynomial" and D.size == 8:
            dist = D
        else:
            raise Ros2BagError(
                f"{where}: distortion model {model!r} with {D.size} coefficients is not supported "
                "(plumb_bob with 5 or rational_polynomial with 8)"
            )
        try:
            intrinsics = Camera(name=camera, image_size=size, K=K.reshape(3, 3), dist=dist)
        except CalibrationError as exc:
            raise Ros2BagError(f"{where}: {exc}") from exc
        return size, intrinsics

    def _make_rig(
        self, infos: dict[str, tuple[tuple[int, int], Camera | None] | None], rig: Rig | None
    ) -> tuple[Rig, str]:
        for camera, info in infos.items():
            image_size = self._first[camera].size
            if info is not None and info[0] != image_size:
                raise Ros2BagError(
                    f"{self.path}: {self.camera_info_topics[camera]} says {info[0][0]}x{info[0][1]} but the images "
                    f"on {self.image_topics[camera]} are {image_size[0]}x{image_size[1]}"
                )
        if rig is not None:
            missing = [camera for camera in infos if camera not in rig]
            if missing:
                raise Ros2BagError(
                    f"--calib: no camera {', '.join(missing)} (bag {self.path.name} has cameras "
                    f"{', '.join(infos)}; calibration has {', '.join(rig.names)})"
                )
            for camera in infos:
                calibrated, image_size = rig[camera], self._first[camera].size
                if tuple(calibrated.image_size) != image_size:
                    raise Ros2BagError(
                        f"--calib: camera {camera} is {calibrated.width}x{calibrated.height} but bag "
                        f"{self.path.name} has {image_size[0]}x{image_size[1]} images on {self.image_topics[camera]}"
                    )
                info = infos[camera]
                if info is not None and info[1] is not None:
                    fx_info, fx_rig = info[1].K[0, 0], calibrated.K[0, 0]
                    if abs(fx_info - fx_rig) > 0.02 * fx_rig:
                        log.warning(
                            "%s: camera %s: CameraInfo fx %.1f differs from the --calib fx %.1f; using --calib",
                            self.path, camera, fx_info, fx_rig,
                        )
            return rig.subset([name for name in rig.names if name in infos]), "override"
        if len(infos) > 1:
            raise Ros2BagError(
                f"{self.path}: {len(infos)} cameras ({', '.join(infos)}) but CameraInfo has no extrinsics: give "
                "the rig with --calib rig.yaml"
            )
        ((camera, info),) = infos.items()
        if info is None or info[1] is None:
            what = (
                "no CameraInfo" if info is None else f"an uncalibrated CameraInfo ({self.camera_info_topics[camera]})"
            )
            raise Ros2BagError(
                f"{self.path}: camera {camera} ({self.image_topics[camera]}) has {what}: give its intrinsics with "
                "--calib rig.yaml"
            )
        return Rig([info[1]]), "camera_info"

    # -- Session-like queries ----------------------------------------------------------------------

    def channels(self) -> list[ChannelInfo]:
        """The bag's channels (topic, schema name, schema encoding, message encoding, count)."""
        return list(self._channels)

    def _check_camera(self, camera: str) -> str:
        if camera not in self.image_topics:
            raise Ros2BagError(f"{self.path}: no camera {camera!r} (cameras: {', '.join(self.cameras)})")
        return camera

    def image_size(self, camera: str) -> tuple[int, int]:
        """``(width, height)`` of a camera's images."""
        return self._first[self._check_camera(camera)].size

    def image_schema(self, camera: str) -> str:
        """The ROS schema of a camera's image topic (:data:`COMPRESSED_IMAGE_SCHEMA` or :data:`IMAGE_SCHEMA`)."""
        return self._topics[self.image_topics[self._check_camera(camera)]].schema_name

    def image_count(self, camera: str) -> int:
        """Number of image messages of a camera."""
        return self._topics[self.image_topics[self._check_camera(camera)]].message_count

    def message_count(self, topic: str) -> int:
        """Messages on a ROS topic; an mvcap image topic ``/<cam>/image`` counts the camera's mapped topic."""
        match = re.match(r"^/([^/]+)/image$", topic)
        if match and match.group(1) in self.image_topics and topic not in self._topics:
            return self.image_count(match.group(1))
        return sum(info.message_count for info in self._channels if info.topic == topic)

    @property
    def first_time_ns(self) -> int:
        """Capture time of the earliest image (the first image of each camera is its earliest)."""
        return min(first.time_ns for first in self._first.values())

    def image_times_ns(self) -> dict[str, np.ndarray]:
        """Capture times of every camera's images, shape (M_c,) int64 each, in bag order (increasing).

        With ``time_source="log"`` this reads the message indexes only; with ``"header"`` it decodes
        the messages (without converting any image).
        """
        if self.time_source == "log":
            try:
                log_times = self.reader.log_times(list(self._topic_camera))
            except McapFormatError as exc:
                raise Ros2BagError(str(exc)) from exc
            return {camera: log_times[topic] for camera, topic in self.image_topics.items()}
        times: dict[str, list[int]] = {camera: [] for camera in self.image_topics}
        for schema, channel, message in self._raw(self._topic_camera):
            decoded = self._decode(schema, channel, message)
            times[self._topic_camera[channel.topic]].append(self._capture_time(decoded, message, channel.topic))
        return {camera: np.array(values, dtype=np.int64) for camera, values in times.items()}

    def frame_period_ns(self) -> int:
        """The frame period from the intervals between consecutive images of each camera, ns.

        The same estimate as :meth:`Session.frame_period_ns` (median of all cameras' intervals, refined
        by the mean of those within half a median of it), on image capture times.

        Raises
        ------
        Ros2BagError
            No camera has two images.
        """
        if self._frame_period_ns is None:
            intervals = np.concatenate(
                [np.diff(times) for times in self.image_times_ns().values()] + [np.zeros(0, np.int64)]
            )
            if intervals.size == 0:
                raise Ros2BagError(f"{self.path}: cannot tell the frame period: no camera has two images")
            self._frame_period_ns = frame_period_from_intervals(intervals)
        return self._frame_period_ns

    def default_tolerance_ns(self) -> int:
        """Half a frame period (0 when the period cannot be determined)."""
        try:
            return self.frame_period_ns() // 2
        except Ros2BagError:
            return 0

    def iter_images(self, camera: str) -> Iterator[tuple[int, bytes, str]]:
        """Stream ``(log_time_ns, data, format)`` of a camera's images, as :meth:`Session.iter_images`.

        ``log_time_ns`` is the capture time (``header.stamp``, or the bag's log time with
        ``time_source="log"``); ``format`` is ``"jpeg"`` or ``"png"`` (raw images are encoded as PNG).
        """
        self._check_camera(camera)
        for _, time, data, fmt in self._iter(self.image_topics[camera]):
            yield time, data, fmt

    def iter_all_images(self) -> Iterator[tuple[str, int, bytes, str]]:
        """Stream ``(camera, log_time_ns, data, format)`` of every camera's images in bag order."""
        yield from self._iter(*self._topic_camera)

    def _iter(self, *topics: str) -> Iterator[tuple[str, int, bytes, str]]:
        previous: dict[str, int] = {}
        for schema, channel, message in self._raw(topics):
            camera = self._topic_camera[channel.topic]
            decoded = self._decode(schema, channel, message)
            time = self._capture_time(decoded, message, channel.topic)
            last = previous.get(camera)
            if last is not None and time <= last:
                hint = " (use --ros-time log)" if self.time_source == "header" else ""
                raise Ros2BagError(
                    f"{self.path}: topic {channel.topic} at log time {message.log_time}: capture time {time} is "
                    f"not after the previous image's {last}{hint}"
                )
            previous[camera] = time
            data, fmt, _ = self._encoded(decoded, channel.topic, message.log_time, self._first[camera].size)
            yield camera, time, data, fmt


def open_ros2_bag(
    path: str | Path,
    camera_topics: Mapping[str, str] | None = None,
    rig: Rig | None = None,
    *,
    camera_info_topics: Mapping[str, str] | None = None,
    time_source: str = "header",
) -> Ros2Bag:
    """Open a ROS 2 bag (MCAP storage) as an image source with the image API of a Session.

    Parameters
    ----------
    path : path
        The ``.mcap`` file, or a rosbag2 directory holding one.
    camera_topics : mapping of str to str, optional
        Camera name -> image topic (CLI ``--camera-topic``, see :func:`parse_camera_topics`). By default
        every image topic is a camera named by :func:`camera_name_for_topic`, skipping depth and rectified
        topics; when a camera has both, its compressed topic is preferred to its raw one.
    rig : Rig, optional
        Calibration (``--calib``): its intrinsics and extrinsics are used; CameraInfo (if any) must agree
        in image size. Required for more than one camera (CameraInfo has no extrinsics). Without it, the
        one camera's CameraInfo gives the intrinsics and the camera defines the world frame.
    camera_info_topics : mapping of str to str, optional
        Camera -> CameraInfo topic, for layouts that :func:`camera_info_candidates` does not find.
    time_source : {"header", "log"}
        Capture time from each image's ``header.stamp`` (a zero stamp falls back to the log time) or
        from the bag's log time (the recorder's receive time).

    Returns
    -------
    Ros2Bag

    Raises
    ------
    Ros2BagError
        Not MCAP (or a SQLite bag), no image topics, a mapped topic not found, an unsupported Image
        encoding or CompressedImage format, a CDR decode error, an unusable CameraInfo, a size mismatch,
        or a calibration that is missing.
    """
    return Ros2Bag(path, camera_topics, rig, camera_info_topics=camera_info_topics, time_source=time_source)
