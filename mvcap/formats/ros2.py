"""Read ROS 2 bags recorded with the MCAP storage plugin as image sources, or convert them to sessions.

A ROS 2 bag in MCAP storage has CDR-encoded channels with ``ros2msg`` schemas. mvcap reads the camera
images (``sensor_msgs/msg/CompressedImage`` and ``sensor_msgs/msg/Image``) and the intrinsics of each
camera (``sensor_msgs/msg/CameraInfo``); CameraInfo has no extrinsics, so a bag of several cameras needs
a rig file (``--calib``). See ``docs/ros2.md`` for the topic-to-camera rule and the flags.

Two ways in:

- :func:`open_ros2_bag` returns a :class:`Ros2Bag`, which offers what the pipeline needs from a
  :class:`mvcap.formats.session.Session` for images, with the same names and return types: ``cameras``,
  ``rig``, ``channels()``, ``image_size(camera)``, ``frame_period_ns()``, ``default_tolerance_ns()``,
  ``message_count(topic)`` and ``iter_images(camera)`` yielding ``(log_time_ns, data, format)``.
- :func:`convert_ros2_bag` streams the bag into a session MCAP (``docs/session-format.md``), written
  atomically, which then opens with :meth:`mvcap.formats.session.Session.open`.

Images stay encoded: a CompressedImage's JPEG or PNG bytes pass through untouched, and a raw Image
is converted to 8-bit BGR (or kept as grey) and encoded losslessly as PNG, so that both sources hand
the detector the same ``(time, bytes, format)`` items and no decoded frame is held longer than one
message.

The bag reader is :mod:`mvcap.formats.ros2_bag`, the image conversions :mod:`mvcap.formats.ros2_images`
and the message definitions, topic rules and errors :mod:`mvcap.formats.ros2_topics`; this module holds the
conversion to a session and gathers their public names.

References
----------
ROS 2 ``sensor_msgs`` message definitions (Image, CompressedImage, CameraInfo) and REP 104 (CameraInfo
distortion models); ``image_transport`` topic naming (``<base>/compressed``, ``camera_info`` beside the
base topic); the MCAP ``ros2`` profile, https://mcap.dev/spec/registry.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from mvcap import __version__
from mvcap.formats.ros2_bag import Ros2Bag, is_ros2_bag, open_ros2_bag
from mvcap.formats.ros2_images import PNG_COMPRESSION, RAW_ENCODINGS, encode_png, image_format, raw_image_to_array
from mvcap.formats.ros2_topics import (
    CAMERA_INFO_SCHEMA,
    COMPRESSED_IMAGE_SCHEMA,
    DEFAULT_CAMERA_NAME,
    IMAGE_SCHEMA,
    ROS2_MSGDEFS,
    SUFFIX_WORDS,
    TIME_SOURCES,
    Ros2BagError,
    UnsupportedImageError,
    camera_info_candidates,
    camera_name_for_topic,
    parse_camera_topics,
)
from mvcap.formats.session_writer import SessionWriter
from mvcap.geometry.camera import Rig
from mvcap.progress import progress

__all__ = [
    "CAMERA_INFO_SCHEMA",
    "COMPRESSED_IMAGE_SCHEMA",
    "DEFAULT_CAMERA_NAME",
    "IMAGE_SCHEMA",
    "PNG_COMPRESSION",
    "RAW_ENCODINGS",
    "ROS2_MSGDEFS",
    "SUFFIX_WORDS",
    "TIME_SOURCES",
    "Ros2Bag",
    "Ros2BagError",
    "Ros2ImportSummary",
    "UnsupportedImageError",
    "camera_info_candidates",
    "camera_name_for_topic",
    "convert_ros2_bag",
    "encode_png",
    "image_format",
    "is_ros2_bag",
    "open_ros2_bag",
    "parse_camera_topics",
    "raw_image_to_array",
]

log = logging.getLogger("mvcap.formats.ros2")


# --------------------------------------------------------------------------------------------------
# Conversion to a session


@dataclass(frozen=True)
class Ros2ImportSummary:
    """What :func:`convert_ros2_bag` wrote.

    Attributes
    ----------
    images : dict of str to int
        Images per camera.
    reencoded : int
        Raw images encoded as PNG (the others were passed through).
    first_ns, last_ns : int or None
        Capture times of the first and last image.
    """

    bag: Path
    output: Path
    cameras: tuple[str, ...]
    image_topics: dict[str, str]
    calibration_source: str
    time_source: str
    images: dict[str, int]
    reencoded: int
    first_ns: int | None
    last_ns: int | None
    file_bytes: int

    def __str__(self) -> str:
        topics = ", ".join(f"{camera} <- {self.image_topics[camera]}" for camera in self.cameras)
        total = sum(self.images.values())
        span = 0.0 if self.first_ns is None or self.last_ns is None else (self.last_ns - self.first_ns) / 1e9
        return (
            f"{self.bag} -> {self.output}: {len(self.cameras)} cameras ({topics}), {total} images "
            f"({self.reencoded} raw re-encoded as PNG) over {span:.3f} s, {self.file_bytes / 1e6:.2f} MB"
        )


def convert_ros2_bag(
    path: str | Path,
    output: str | Path,
    camera_topics: Mapping[str, str] | None = None,
    rig: Rig | None = None,
    *,
    camera_info_topics: Mapping[str, str] | None = None,
    time_source: str = "header",
    metadata: Mapping[str, str] | None = None,
    compression: str = "zstd",
) -> Ros2ImportSummary:
    """Stream a ROS 2 bag's camera images into an mvcap session MCAP (written atomically).

    The session holds the rig (``/<cam>/calibration`` and ``/tf`` at the first image's time) and every
    image on ``/<cam>/image`` (foxglove.CompressedImage) at its capture time; it has no keypoints yet.
    Memory stays bounded: messages are read one chunk at a time and written as they come.

    Parameters
    ----------
    path, camera_topics, rig, camera_info_topics, time_source
        As :func:`open_ros2_bag`.
    output : path
        The session ``.mcap`` to write (not the bag itself).
    metadata : mapping of str to str, optional
        More ``mvcap.session`` metadata (e.g. ``command``); cannot replace the generator's entries.
    compression : {"zstd", "lz4", "none"}

    Returns
    -------
    Ros2ImportSummary

    Raises
    ------
    Ros2BagError
        As :func:`open_ros2_bag`, or a malformed image met while streaming (the output is then not
        written).
    """
    bag = open_ros2_bag(
        path, camera_topics, rig, camera_info_topics=camera_info_topics, time_source=time_source
    )
    output = Path(output)
    if output.exists() and output.resolve() == bag.path.resolve():
        raise Ros2BagError(f"-o {output}: the output would overwrite the bag")
    entries = _session_metadata(bag, time_source, metadata)
    counts, reencoded, first, last = _write_session(bag, output, entries, compression)
    summary = Ros2ImportSummary(
        bag=bag.path,
        output=output,
        cameras=tuple(bag.cameras),
        image_topics={camera: bag.image_topics[camera] for camera in bag.cameras},
        calibration_source=bag.calibration_source,
        time_source=time_source,
        images=counts,
        reencoded=reencoded,
        first_ns=first,
        last_ns=last,
        file_bytes=output.stat().st_size,
    )
    log.info("%s", summary)
    return summary


def _session_metadata(bag: Ros2Bag, time_source: str, metadata: Mapping[str, str] | None) -> dict[str, str]:
    """The ``mvcap.session`` metadata: the generator's entries, then ``metadata`` (which may not replace them)."""
    entries = {
        "generator": "mvcap.ros2",
        "mvcap_version": __version__,
        "source": bag.path.name,
        "camera_topics": json.dumps({camera: bag.image_topics[camera] for camera in bag.cameras}),
        "camera_info_topics": json.dumps({camera: bag.camera_info_topics[camera] for camera in bag.cameras}),
        "calibration": bag.calibration_source,
        "time_source": time_source,
    }
    clashes = sorted(set(metadata or {}) & set(entries))
    if clashes:
        raise ValueError(f"extra metadata may not replace {', '.join(clashes)}")
    entries.update(metadata or {})
    return entries


def _write_session(
    bag: Ros2Bag, output: Path, entries: dict[str, str], compression: str
) -> tuple[dict[str, int], int, int | None, int | None]:
    """Write the rig and every image; ``(images per camera, raw images re-encoded, first and last capture time)``."""
    counts = dict.fromkeys(bag.cameras, 0)
    reencoded = 0
    first = last = None
    total = sum(bag.image_count(camera) for camera in bag.cameras)
    raw_cameras = {camera for camera in bag.cameras if bag.image_schema(camera) == IMAGE_SCHEMA}
    with SessionWriter(output, metadata=entries, compression=compression) as writer:
        writer.write_rig(bag.rig, bag.first_time_ns)
        for camera, time, data, fmt in progress(bag.iter_all_images(), total, "ros2 import"):
            writer.write_image(camera, time, data, fmt)
            counts[camera] += 1
            reencoded += camera in raw_cameras
            first = time if first is None else min(first, time)
            last = time if last is None else max(last, time)
    return counts, reencoded, first, last
