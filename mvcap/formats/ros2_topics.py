"""ROS 2 names for the bag import: message types and definitions, topic-to-camera rules, errors.

The three message types mvcap reads (``sensor_msgs/msg/CompressedImage``, ``Image`` and ``CameraInfo``)
with their full definitions as rosbag2 stores them; the default rule naming an image topic's camera and
finding its CameraInfo topic (``docs/ros2.md``); ``--camera-topic`` parsing; :class:`Ros2BagError`.

References
----------
ROS 2 ``sensor_msgs`` message definitions; ``image_transport`` topic naming (``<base>/compressed``,
``camera_info`` beside the base topic).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

from mvcap.errors import MvcapError
from mvcap.formats.session_schema import is_camera_name

__all__ = [
    "CAMERA_INFO_SCHEMA",
    "COMPRESSED_IMAGE_SCHEMA",
    "DEFAULT_CAMERA_NAME",
    "IMAGE_SCHEMA",
    "ROS2_MSGDEFS",
    "SUFFIX_WORDS",
    "TIME_SOURCES",
    "Ros2BagError",
    "UnsupportedImageError",
    "camera_info_candidates",
    "camera_name_for_topic",
    "parse_camera_topics",
]

COMPRESSED_IMAGE_SCHEMA = "sensor_msgs/msg/CompressedImage"
IMAGE_SCHEMA = "sensor_msgs/msg/Image"
CAMERA_INFO_SCHEMA = "sensor_msgs/msg/CameraInfo"
_IMAGE_SCHEMAS = (COMPRESSED_IMAGE_SCHEMA, IMAGE_SCHEMA)
#: Where the capture time of an image comes from: its ``header.stamp`` or the bag's MCAP log time.
TIME_SOURCES = ("header", "log")


class Ros2BagError(MvcapError):
    """A ROS 2 bag or its mapping to cameras is unusable; one line naming the file, topic or option."""


class UnsupportedImageError(Ros2BagError):
    """An image topic's encoding or format is not one mvcap reads (the default mapping skips such topics)."""


# --------------------------------------------------------------------------------------------------
# Message definitions (ROS 2 Humble/Jazzy), concatenated with their dependencies as rosbag2 stores
# them in MCAP schema records; comments are left out (they do not change the encoding).

_SEPARATOR = "=" * 80
_TIME_MSGDEF = "int32 sec\nuint32 nanosec\n"
_HEADER_MSGDEF = "builtin_interfaces/Time stamp\nstring frame_id\n"
_ROI_MSGDEF = "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"


def _concatenate(main: str, *dependencies: tuple[str, str]) -> str:
    parts = [main]
    for name, text in dependencies:
        parts.append(f"{_SEPARATOR}\nMSG: {name}\n{text}")
    return "".join(parts)


_HEADER_DEPENDENCIES = (("std_msgs/Header", _HEADER_MSGDEF), ("builtin_interfaces/Time", _TIME_MSGDEF))

#: Full message definitions (with dependencies) of the three message types mvcap reads, by schema name.
ROS2_MSGDEFS: dict[str, str] = {
    COMPRESSED_IMAGE_SCHEMA: _concatenate(
        "std_msgs/Header header\nstring format\nuint8[] data\n", *_HEADER_DEPENDENCIES
    ),
    IMAGE_SCHEMA: _concatenate(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
        "uint32 step\nuint8[] data\n",
        *_HEADER_DEPENDENCIES,
    ),
    CAMERA_INFO_SCHEMA: _concatenate(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi\n",
        *_HEADER_DEPENDENCIES,
        ("sensor_msgs/RegionOfInterest", _ROI_MSGDEF),
    ),
}

# --------------------------------------------------------------------------------------------------
# Topic names

#: Topic segments that name an image stream or a transport rather than a camera; stripped from the end
#: of an image topic to find its camera (see :func:`camera_name_for_topic`).
SUFFIX_WORDS = frozenset(
    {
        "compressed",
        "image",
        "image_raw",
        "image_color",
        "image_mono",
        "image_rect",
        "image_rect_color",
        "image_rect_mono",
        "image_rect_raw",
        "color",
        "rgb",
        "mono",
        "raw",
    }
)
#: Camera name of an image topic with no segment left after stripping (e.g. ``/image_raw``).
DEFAULT_CAMERA_NAME = "camera"
_TOPIC = re.compile(r"^(/[A-Za-z0-9_~{}.\-]+)+$")
_RECTIFIED = re.compile(r"^image_rect")


def _segments(topic: str) -> list[str]:
    return [segment for segment in topic.split("/") if segment]


def _camera_segment(segments: list[str]) -> int:
    """Index of the segment naming the camera (-1 when every segment is a suffix word)."""
    index = len(segments) - 1
    while index >= 0 and segments[index] in SUFFIX_WORDS:
        index -= 1
    return index


def camera_name_for_topic(topic: str) -> str:
    """The camera an image topic belongs to, by the default rule.

    Rule: split the topic at ``/``, strip from the end every segment in :data:`SUFFIX_WORDS`
    (``compressed``, ``image_raw``, ``image``, ``color``, ...); the camera is the last segment left,
    or ``"camera"`` when none is left.

    Examples: ``/rig/cam0/image_raw/compressed`` -> ``cam0``; ``/left/image_raw`` -> ``left``;
    ``/cam1/color/image_raw`` -> ``cam1``; ``/image_raw`` -> ``camera``.
    """
    segments = _segments(topic)
    index = _camera_segment(segments)
    return segments[index] if index >= 0 else DEFAULT_CAMERA_NAME


def camera_info_candidates(topic: str) -> list[str]:
    """The CameraInfo topics looked for, in order, for an image topic.

    ``camera_info`` beside the image topic, then beside each of its parents up to the camera's own
    segment: ``/rig/cam0/image_raw/compressed`` -> ``/rig/cam0/image_raw/camera_info``,
    ``/rig/cam0/camera_info``; ``/cam1/color/image_raw`` -> ``/cam1/color/camera_info``,
    ``/cam1/camera_info``. This covers ``image_transport``'s layout, where ``camera_info`` sits beside
    the base image topic and ``compressed`` below it.
    """
    segments = _segments(topic)
    stop = _camera_segment(segments)
    return ["/" + "/".join([*segments[:level], "camera_info"]) for level in range(len(segments) - 1, stop, -1)]


def _excluded_by_default(topic: str) -> str | None:
    """Why the default mapping skips an image topic (None: it does not)."""
    segments = _segments(topic)
    if any("depth" in segment.lower() or segment.lower() == "disparity" for segment in segments):
        return "a depth topic"
    if any(_RECTIFIED.match(segment) for segment in segments):
        return "a rectified image (the CameraInfo intrinsics describe the unrectified one)"
    return None


def _check_camera_name(name: str, where: str) -> str:
    if not is_camera_name(name):
        raise Ros2BagError(
            f"{where}: camera name {name!r} cannot be an mvcap camera (letters, digits, '_', '.', '-', "
            "not starting with '_', not 'truth' or 'tf'): name it with --camera-topic NAME=TOPIC"
        )
    return name


def parse_camera_topics(items: Iterable[str] | Mapping[str, str], option: str = "--camera-topic") -> dict[str, str]:
    """Parse ``cam=topic`` assignments (CLI ``--camera-topic``, or a pipeline YAML list or mapping).

    Parameters
    ----------
    items : iterable of str, or mapping of str to str
        ``"cam0=/left/image_raw/compressed"`` strings, or ``{camera: topic}`` as YAML gives it.
    option : str
        The option or key named in error messages.

    Returns
    -------
    dict of str to str
        Camera name -> topic, in the given order.

    Raises
    ------
    Ros2BagError
        An item without ``=``, an invalid camera name or topic, or a camera or topic given twice.
    """
    pairs: list[tuple[Any, Any]]
    if isinstance(items, Mapping):
        pairs = list(items.items())
    elif isinstance(items, str):
        raise Ros2BagError(f"{option}: expected a list of CAMERA=TOPIC entries, got the string {items!r}")
    else:
        pairs = []
        for item in items:
            if not isinstance(item, str) or "=" not in item:
                raise Ros2BagError(f"{option}: expected CAMERA=TOPIC (e.g. cam0=/cam0/image_raw), got {item!r}")
            name, _, topic = item.partition("=")
            pairs.append((name.strip(), topic.strip()))
    result: dict[str, str] = {}
    for name, topic in pairs:
        if not isinstance(name, str) or not isinstance(topic, str):
            raise Ros2BagError(f"{option}: camera names and topics must be strings, got {name!r}: {topic!r}")
        _check_camera_name(name, option)
        if not _TOPIC.match(topic):
            raise Ros2BagError(f"{option}: {topic!r} (camera {name}) is not a ROS topic name like /cam0/image_raw")
        if name in result:
            raise Ros2BagError(f"{option}: camera {name} is given twice ({result[name]} and {topic})")
        if topic in result.values():
            raise Ros2BagError(f"{option}: topic {topic} is given for two cameras")
        result[name] = topic
    return result
