"""The session format's names: topics, schema names, the camera-name rule and the JSON schemas.

Shared by the writer (:mod:`mvcap.formats.session_writer`), the reader (:mod:`mvcap.formats.session`)
and the ROS 2 import (its camera names must be topic segments); ``docs/session-format.md`` is the
specification.
"""

from __future__ import annotations

import re

from mvcap.hand.model import JOINT_NAMES, KEYPOINT_NAMES, N_KEYPOINTS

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
    "calibration_topic",
    "detection_truth_topic",
    "image_topic",
    "is_camera_name",
    "keypoints_topic",
]

# --------------------------------------------------------------------------------------------------
# Names

TF_TOPIC = "/tf"
TRUTH_KEYPOINTS3D_TOPIC = "/truth/keypoints3d"
TRUTH_HAND_STATE_TOPIC = "/truth/hand_state"
METADATA_NAME = "mvcap.session"
#: Version of this format, stored in the ``mvcap.session`` metadata as ``format``.
FORMAT = "mvcap.session/1"

CALIBRATION_SCHEMA = "foxglove.CameraCalibration"
TF_SCHEMA = "foxglove.FrameTransforms"
IMAGE_SCHEMA = "foxglove.CompressedImage"
KEYPOINTS2D_SCHEMA = "mvcap.Keypoints2D"
KEYPOINTS3D_SCHEMA = "mvcap.Keypoints3D"
HAND_STATE_SCHEMA = "mvcap.HandState"
DETECTION_TRUTH_SCHEMA = "mvcap.DetectionTruth"
#: Channel metadata key of ``/<cam>/calibration`` holding the calibration's reprojection RMS (pixels).
RMS_METADATA_KEY = "mvcap.rms_px"

_CAMERA_SUFFIXES = ("keypoints2d", "image", "calibration")
_CAMERA_TOPIC = re.compile(r"^/([^/]+)/(keypoints2d|image|calibration)$")
_CAMERA_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_RESERVED_NAMES = {"truth", "tf"}
_IMAGE_FORMATS = ("jpeg", "png")


def calibration_topic(camera: str) -> str:
    return f"/{camera}/calibration"


def image_topic(camera: str) -> str:
    return f"/{camera}/image"


def keypoints_topic(camera: str) -> str:
    return f"/{camera}/keypoints2d"


def detection_truth_topic(camera: str) -> str:
    return f"/truth/{camera}/keypoints2d"


def is_camera_name(name: object) -> bool:
    """True when ``name`` can be a camera's topic segment (the session format's rule; the ROS 2 import shares it).

    Letters, digits, '_', '.' and '-', starting with a letter or digit; not 'truth' or 'tf'.
    """
    return isinstance(name, str) and bool(_CAMERA_NAME.match(name)) and name not in _RESERVED_NAMES


def _check_camera_name(name: str) -> str:
    if not is_camera_name(name):
        raise ValueError(
            f"camera name {name!r} cannot be a topic segment: use letters, digits, '_', '.', '-' "
            "(not 'truth' or 'tf')"
        )
    return name


# --------------------------------------------------------------------------------------------------
# JSON schemas (each titled with its schema name, as Foxglove shows the title)

_NULLABLE_POINT2 = {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
_KEYPOINT_LIST = f"{N_KEYPOINTS} entries in MediaPipe order: {', '.join(KEYPOINT_NAMES)}"


def _points_schema(item: dict, what: str) -> dict:
    return {
        "type": "array",
        "minItems": N_KEYPOINTS,
        "maxItems": N_KEYPOINTS,
        "items": item,
        "description": f"{what}; {_KEYPOINT_LIST}",
    }


_FRAME_PROPERTY = {"type": "integer", "minimum": 0, "description": "frame number (per camera for detections)"}
_CAMERA_PROPERTY = {"type": "string", "description": "camera name (the <cam> of the topic)"}

JSON_SCHEMAS: dict[str, dict] = {
    KEYPOINTS2D_SCHEMA: {
        "title": KEYPOINTS2D_SCHEMA,
        "description": "2D hand keypoints detected in one camera image; log time = capture time",
        "type": "object",
        "properties": {
            "frame": _FRAME_PROPERTY,
            "camera": _CAMERA_PROPERTY,
            "points": _points_schema(
                _NULLABLE_POINT2, "[u, v] pixels of the distorted image, null if not detected"
            ),
            "scores": _points_schema(
                {"type": ["number", "null"]}, "detector confidence, null if not detected"
            ),
        },
        "required": ["frame", "camera", "points", "scores"],
    },
    KEYPOINTS3D_SCHEMA: {
        "title": KEYPOINTS3D_SCHEMA,
        "description": "True 3D hand keypoints of a simulated session",
        "type": "object",
        "properties": {
            "frame": _FRAME_PROPERTY,
            "points": _points_schema(
                {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                "[x, y, z] world metres",
            ),
        },
        "required": ["frame", "points"],
    },
    HAND_STATE_SCHEMA: {
        "title": HAND_STATE_SCHEMA,
        "description": "True hand state of a simulated session: palm pose and joint angles",
        "type": "object",
        "properties": {
            "frame": _FRAME_PROPERTY,
            "palm": {
                "type": "object",
                "description": "palm-to-world pose: x_world = R x_palm + T",
                "properties": {
                    "rotation": {
                        "type": "array",
                        "items": {"type": "number"},
                        "minItems": 4,
                        "maxItems": 4,
                        "description": "unit quaternion [qx, qy, qz, qw] of R, qw >= 0",
                    },
                    "translation": {
                        "type": "array",
                        "items": {"type": "number"},
                        "minItems": 3,
                        "maxItems": 3,
                        "description": "T, world metres",
                    },
                },
                "required": ["rotation", "translation"],
            },
            "joints": {
                "type": "object",
                "description": "joint angles in radians",
                "properties": {name: {"type": "number"} for name in JOINT_NAMES},
                "required": list(JOINT_NAMES),
            },
        },
        "required": ["frame", "palm", "joints"],
    },
    DETECTION_TRUTH_SCHEMA: {
        "title": DETECTION_TRUTH_SCHEMA,
        "description": "What the simulated detections on /<cam>/keypoints2d should have been",
        "type": "object",
        "properties": {
            "frame": _FRAME_PROPERTY,
            "camera": _CAMERA_PROPERTY,
            "points": _points_schema(_NULLABLE_POINT2, "noise-free [u, v] pixels, null if behind the camera"),
            "outlier": _points_schema({"type": "boolean"}, "the detection is a simulated gross outlier"),
            "occluded": _points_schema({"type": "boolean"}, "the keypoint is hidden in this view"),
        },
        "required": ["frame", "camera", "points", "outlier", "occluded"],
    },
}
