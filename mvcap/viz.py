"""Foxglove visualisation messages for runs: arrays in, ``foxglove.*`` protobuf messages out.

A run's ``run.mcap`` carries, besides its JSON stage topics, topics with Foxglove's well-known protobuf
schemas, so Foxglove and Lichtblick show a run with their standard panels (``docs/foxglove.md``):

==========================  ==========================  ====================================================
topic                       builder                     shows
==========================  ==========================  ====================================================
``/<cam>/calibration``      :func:`camera_calibration`  intrinsics and distortion of the camera's image
``/tf``                     :func:`rig_transforms`,     camera poses in ``world`` (once) and the palm frame
                            :func:`palm_transform`      ``palm`` (every frame)
``/<cam>/annotations``      :func:`image_annotations`   detections (inliers, outliers) and the reprojected
                                                        fitted hand over the camera's image
``/hand/scene``             :func:`hand_scene`          fitted, triangulated and true 3D hand
``/cameras/scene``          :func:`camera_frustums`     a wire-frame frustum per camera
==========================  ==========================  ====================================================

Conventions
-----------
- Timestamps are integer nanoseconds, written as ``google.protobuf.Timestamp {seconds, nanos}``.
- A camera's ``frame_id`` is its name, the optical frame (x right, y down, z forward) as in OpenCV.
- ``FrameTransform`` gives the pose of ``child_frame_id`` in ``parent_frame_id``:
  ``p_parent = R p_child + t``. Camera poses are therefore ``R^T`` and the centre ``-R^T t`` of mvcap's
  world -> camera extrinsics ``x_cam = R x_world + t``.
- Image annotations are pixels of the recorded (distorted) image, which is what the Image panel shows.
- Colours are the :data:`COLORS` palette (Okabe & Ito's colour-blind safe set), RGBA in 0..1.

Every builder is deterministic: equal inputs give messages with byte-identical serialisations.
Builders reuse prebuilt constant sub-messages (colours, sphere templates, the bone index list) and
fill repeated fields in place, because building protobuf messages in Python costs far more than
serialising them.

References
----------
Foxglove message schemas, https://docs.foxglove.dev/docs/visualization/message-schemas/introduction
(CameraCalibration, FrameTransform(s), ImageAnnotations, PointsAnnotation, TextAnnotation, SceneUpdate,
SceneEntity, SceneEntityDeletion, SpherePrimitive, LinePrimitive, TextPrimitive).
M. Okabe and K. Ito, "Color Universal Design (CUD): how to make figures and presentations that are
friendly to colorblind people", 2008, https://jfly.uni-koeln.de/color/.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from mvcap.camera import Camera, Rig
from mvcap.errors import MvcapError
from mvcap.files import atomic_write_text
from mvcap.hand import BONES, N_KEYPOINTS
from mvcap.session import WORLD_FRAME

__all__ = [
    "CAMERAS_SCENE_TOPIC",
    "COLORS",
    "HAND_ENTITY_IDS",
    "HAND_SCENE_TOPIC",
    "PALM_FRAME",
    "VizError",
    "annotations_topic",
    "camera_calibration",
    "camera_frustums",
    "foxglove_layout",
    "hand_scene",
    "image_annotations",
    "palm_transform",
    "rig_transforms",
    "save_foxglove_layout",
]

log = logging.getLogger("mvcap.viz")

HAND_SCENE_TOPIC = "/hand/scene"
CAMERAS_SCENE_TOPIC = "/cameras/scene"
PALM_FRAME = "palm"
#: Entity id of each layer of :func:`hand_scene`.
HAND_ENTITY_IDS: dict[str, str] = {"fit": "hand/fit", "triangulated": "hand/triangulated", "truth": "hand/truth"}

#: The palette, RGBA in 0..1 (Okabe & Ito): what each colour marks.
COLORS: dict[str, tuple[float, float, float, float]] = {
    "detected": (0.337, 0.706, 0.914, 1.0),  # sky blue: detected keypoints kept as inliers
    "outlier": (0.835, 0.369, 0.0, 1.0),  # vermillion: detected keypoints rejected as outliers
    "reprojected": (0.941, 0.894, 0.259, 1.0),  # yellow: fitted hand model projected into the image
    "fit": (0.902, 0.624, 0.0, 1.0),  # orange: fitted 3D hand model
    "triangulated": (0.337, 0.706, 0.914, 1.0),  # sky blue: triangulated 3D keypoints (measurements)
    "truth": (0.0, 0.620, 0.451, 0.7),  # bluish green, translucent: simulated ground truth
    "frustum": (0.8, 0.8, 0.8, 1.0),  # light grey: camera frustums and their labels
    "legend_background": (0.0, 0.0, 0.0, 0.6),  # translucent black behind the legend texts
}

# Sizes: pixels for image annotations (a POINTS annotation's thickness is the dot radius, lines'
# thickness the line width), metres for the 3D scene.
_DETECTED_RADIUS_PX = 4.0
_OUTLIER_RADIUS_PX = 5.0
_JOINT_RADIUS_PX = 2.5
_BONE_WIDTH_PX = 2.0
_LEGEND_FONT_PX = 14.0
_LEGEND_LINE_PX = 20.0
_FIT_SPHERE_M = 0.008
_TRIANGULATED_SPHERE_M = 0.005
_TRUTH_SPHERE_M = 0.006
_FIT_LINE_M = 0.004
_TRUTH_LINE_M = 0.0025
_FRUSTUM_LINE_M = 0.002
_FRUSTUM_LABEL_PX = 14.0

_BONES = np.array(BONES, dtype=np.int64)  # (21, 2)
_EYE = np.eye(3)
_NO_POINTS = np.full((N_KEYPOINTS, 3), np.nan)
_NO_POINTS.setflags(write=False)


class VizError(MvcapError, ValueError):
    """Invalid input to a visualisation builder; the message names the argument and the problem."""


def annotations_topic(camera: str) -> str:
    """The image annotations topic of a camera, ``/<cam>/annotations``."""
    return f"/{camera}/annotations"


# --------------------------------------------------------------------------------------------------
# Constant sub-messages (copied into each message, never mutated)


def _color(name: str) -> Color:
    r, g, b, a = COLORS[name]
    return Color(r=r, g=g, b=b, a=a)


_COLOR_MESSAGES = {name: _color(name) for name in COLORS}
_IDENTITY_POSE = Pose(position=Vector3(), orientation=Quaternion(w=1.0))


def _sphere_template(diameter_m: float, color: str) -> SpherePrimitive:
    return SpherePrimitive(
        pose=_IDENTITY_POSE, size=Vector3(x=diameter_m, y=diameter_m, z=diameter_m), color=_COLOR_MESSAGES[color]
    )


def _line_template(width_m: float, color: str) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitive.LINE_LIST, pose=_IDENTITY_POSE, thickness=width_m, color=_COLOR_MESSAGES[color]
    )


_SPHERES = {
    "fit": _sphere_template(_FIT_SPHERE_M, "fit"),
    "triangulated": _sphere_template(_TRIANGULATED_SPHERE_M, "triangulated"),
    "truth": _sphere_template(_TRUTH_SPHERE_M, "truth"),
}
_LINES = {"fit": _line_template(_FIT_LINE_M, "fit"), "truth": _line_template(_TRUTH_LINE_M, "truth")}
_LEGEND_POSITIONS = [Point2(x=8.0, y=_LEGEND_LINE_PX * (row + 1)) for row in range(4)]


# --------------------------------------------------------------------------------------------------
# Argument checks


def _timestamp(timestamp_ns: int) -> Timestamp:
    if isinstance(timestamp_ns, bool) or not isinstance(timestamp_ns, int | np.integer) or timestamp_ns < 0:
        raise VizError(f"timestamp_ns must be a non-negative integer (nanoseconds), got {timestamp_ns!r}")
    seconds, nanos = divmod(int(timestamp_ns), 1_000_000_000)
    return Timestamp(seconds=seconds, nanos=nanos)


def _array(value: Any, shape: tuple[int, ...], what: str, finite: bool = False) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise VizError(f"{what} must be a numeric array of shape {shape}") from exc
    if array.shape != shape:
        raise VizError(f"{what} must have shape {shape}, got {array.shape}")
    if finite and not np.isfinite(array).all():
        raise VizError(f"{what} contains NaN or infinite values")
    return array


def _rotation(value: Any, what: str) -> np.ndarray:
    rotation = _array(value, (3, 3), what, finite=True)
    (a, b, c), (d, e, f), (g, h, i) = rotation.tolist()
    determinant = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if np.abs(rotation @ rotation.T - _EYE).max() > 1e-6 or determinant < 0:
        raise VizError(f"{what} is not a rotation matrix (orthonormal, det +1)")
    return rotation


def _frame_id(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise VizError(f"{what} must be a non-empty string, got {value!r}")
    return value


# --------------------------------------------------------------------------------------------------
# Calibration and transforms


def camera_calibration(camera: Camera, timestamp_ns: int) -> CameraCalibration:
    """The ``foxglove.CameraCalibration`` of a camera (the ``/<cam>/calibration`` topic).

    Parameters
    ----------
    camera : Camera
        Its name becomes ``frame_id`` (the camera's optical frame).
    timestamp_ns : int
        Nanoseconds.

    Returns
    -------
    CameraCalibration
        ``width``, ``height``; ``K`` (9 values, row-major); ``distortion_model`` ``"plumb_bob"`` with ``D``
        = ``k1 k2 p1 p2 k3`` (0- and 4-coefficient models padded with zeros) or ``"rational_polynomial"``
        with the 8 coefficients; ``R`` the identity (a monocular camera is not rectified);
        ``P = [K | 0]`` (12 values, row-major).

    Notes
    -----
    Same content as the session format's ``/<cam>/calibration`` (``docs/session-format.md``).
    """
    if camera.dist.size == 8:
        model, coefficients = "rational_polynomial", camera.dist
    else:
        model, coefficients = "plumb_bob", camera.dist8[:5]
    message = CameraCalibration(
        timestamp=_timestamp(timestamp_ns),
        frame_id=camera.name,
        width=camera.width,
        height=camera.height,
        distortion_model=model,
    )
    message.D.extend(coefficients.tolist())
    message.K.extend(camera.K.ravel().tolist())
    message.R.extend(np.eye(3).ravel().tolist())
    message.P.extend(np.hstack([camera.K, np.zeros((3, 1))]).ravel().tolist())
    return message


def _quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)``, ``w >= 0``, of one rotation matrix, shape (3, 3).

    The scalar twin of :func:`mvcap.session.matrix_to_quaternion` (Shepperd's method: divide by the
    largest of the four squared components), about ten times faster for a single matrix.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = rotation.tolist()
    trace = m00 + m11 + m22
    largest = max(trace, m00, m11, m22)
    if largest == trace:
        q = (m21 - m12, m02 - m20, m10 - m01, 1.0 + trace)
    elif largest == m00:
        q = (1.0 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12)
    elif largest == m11:
        q = (m01 + m10, 1.0 - m00 + m11 - m22, m12 + m21, m02 - m20)
    else:
        q = (m02 + m20, m12 + m21, 1.0 - m00 - m11 + m22, m10 - m01)
    scale = (1.0 if q[3] >= 0 else -1.0) / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] * scale, q[1] * scale, q[2] * scale, q[3] * scale


def _transform(
    stamp: Timestamp, parent: str, child: str, rotation: np.ndarray, translation: np.ndarray
) -> FrameTransform:
    qx, qy, qz, qw = _quaternion(rotation)
    tx, ty, tz = translation.tolist()
    return FrameTransform(
        timestamp=stamp,
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=tx, y=ty, z=tz),
        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )


def rig_transforms(rig: Rig, timestamp_ns: int) -> FrameTransforms:
    """Every camera's pose in ``world`` as one ``foxglove.FrameTransforms`` (for ``/tf``).

    Parameters
    ----------
    rig : Rig
        Transforms follow the rig's camera order.
    timestamp_ns : int
        Nanoseconds.

    Returns
    -------
    FrameTransforms
        Per camera, ``parent_frame_id = "world"``, ``child_frame_id = <cam>``, ``translation`` the camera
        centre ``-R^T t`` and ``rotation`` the unit quaternion (x, y, z, w; ``w >= 0``) of ``R^T``, so that
        ``p_world = R^T p_cam + centre``.
    """
    stamp = _timestamp(timestamp_ns)
    message = FrameTransforms()
    message.transforms.extend(
        [_transform(stamp, WORLD_FRAME, camera.name, camera.R.T, camera.center) for camera in rig.cameras]
    )
    return message


def palm_transform(
    rotation: np.ndarray, translation: np.ndarray, timestamp_ns: int, frame_id: str = PALM_FRAME
) -> FrameTransform:
    """The palm frame's pose in ``world`` (a ``foxglove.FrameTransform`` for ``/tf``).

    Parameters
    ----------
    rotation : array, shape (3, 3)
        Palm -> world rotation ``R`` of ``x_world = R x_palm + T`` (``mvcap.hand`` convention).
    translation : array, shape (3,)
        ``T``, the wrist in world coordinates, metres.
    timestamp_ns : int
        Nanoseconds.
    frame_id : str
        The child frame's name.

    Returns
    -------
    FrameTransform
        ``parent_frame_id = "world"``, ``child_frame_id = frame_id``, translation ``T`` and the unit
        quaternion (x, y, z, w; ``w >= 0``) of ``R``.

    Raises
    ------
    VizError
        For a non-rotation, a non-finite translation or an empty ``frame_id``.
    """
    return _transform(
        _timestamp(timestamp_ns),
        WORLD_FRAME,
        _frame_id(frame_id, "frame_id"),
        _rotation(rotation, "palm rotation"),
        _array(translation, (3,), "palm translation", finite=True),
    )


# --------------------------------------------------------------------------------------------------
# Image annotations


def _add_points(
    annotations: ImageAnnotations, stamp: Timestamp, kind: int, pixels: np.ndarray, color: str, thickness: float
) -> None:
    annotation = annotations.points.add(
        timestamp=stamp, type=kind, outline_color=_COLOR_MESSAGES[color], thickness=thickness
    )
    # One add() per point is about twice as fast as extend() with a list of constructed Point2.
    add = annotation.points.add
    for x, y in pixels.tolist():
        add(x=x, y=y)


def image_annotations(
    timestamp_ns: int,
    camera: str,
    detected: np.ndarray,
    reprojected: np.ndarray | None = None,
    outlier: np.ndarray | None = None,
    *,
    legend: bool = True,
) -> ImageAnnotations:
    """Detections and the reprojected fitted hand over one camera's image (``/<cam>/annotations``).

    Parameters
    ----------
    timestamp_ns : int
        Nanoseconds; best the capture time of the image the detections come from, so that the Image
        panel's "synchronize" option can pair them.
    camera : str
        Camera name, shown in the legend and used in error messages.
    detected : array, shape (21, 2)
        Detected keypoints, pixels of the recorded (distorted) image; NaN rows are missing detections.
    reprojected : array, shape (21, 2), optional
        The fitted hand model projected into this camera (with distortion); NaN rows are skipped.
    outlier : array of bool, shape (21,), optional
        Which detections the fit rejected; all inliers when omitted.
    legend : bool
        Add a colour-coded legend with counts in the top-left corner.

    Returns
    -------
    ImageAnnotations
        ``points`` in this order, each present only when non-empty: inlier detections (``POINTS``,
        ``COLORS["detected"]``), outliers (``POINTS``, ``COLORS["outlier"]``), the model's bones
        (``LINE_LIST`` along :data:`mvcap.hand.BONES`, bones with a NaN end skipped) and its joints
        (``POINTS``), both ``COLORS["reprojected"]``. ``texts``: the legend. Every annotation carries
        ``timestamp``.

    Raises
    ------
    VizError
        For arrays of the wrong shape or an ``outlier`` mask that is not boolean.
    """
    stamp = _timestamp(timestamp_ns)
    detected = _array(detected, (N_KEYPOINTS, 2), f"{camera}: detected keypoints")
    found = np.isfinite(detected).all(axis=1)
    if outlier is None:
        rejected = np.zeros(N_KEYPOINTS, dtype=bool)
    else:
        rejected = np.asarray(outlier)
        if rejected.dtype != np.bool_ or rejected.shape != (N_KEYPOINTS,):
            raise VizError(f"{camera}: outlier must be a boolean array of shape ({N_KEYPOINTS},)")
    inliers = found & ~rejected
    outliers = found & rejected
    message = ImageAnnotations(timestamp=stamp)
    if inliers.any():
        _add_points(message, stamp, PointsAnnotation.POINTS, detected[inliers], "detected", _DETECTED_RADIUS_PX)
    if outliers.any():
        _add_points(message, stamp, PointsAnnotation.POINTS, detected[outliers], "outlier", _OUTLIER_RADIUS_PX)
    if reprojected is not None:
        reprojected = _array(reprojected, (N_KEYPOINTS, 2), f"{camera}: reprojected keypoints")
        visible = np.isfinite(reprojected).all(axis=1)
        bones = _BONES[visible[_BONES].all(axis=1)]
        if bones.size:
            _add_points(
                message, stamp, PointsAnnotation.LINE_LIST, reprojected[bones.ravel()], "reprojected", _BONE_WIDTH_PX
            )
        if visible.any():
            _add_points(message, stamp, PointsAnnotation.POINTS, reprojected[visible], "reprojected", _JOINT_RADIUS_PX)
    if legend:
        lines = [
            (camera, "frustum"),
            (f"detected {int(inliers.sum())}", "detected"),
            (f"outliers {int(outliers.sum())}", "outlier"),
        ]
        if reprojected is not None:
            lines.append(("fitted model", "reprojected"))
        background = _COLOR_MESSAGES["legend_background"]
        add_text = message.texts.add
        for position, (text, color) in zip(_LEGEND_POSITIONS, lines, strict=False):
            add_text(
                timestamp=stamp,
                position=position,
                text=text,
                font_size=_LEGEND_FONT_PX,
                text_color=_COLOR_MESSAGES[color],
                background_color=background,
            )
    return message


# --------------------------------------------------------------------------------------------------
# 3D scene


def _add_hand_layer(update: SceneUpdate, stamp: Timestamp, frame_id: str, layer: str, points: np.ndarray) -> None:
    entity_id = HAND_ENTITY_IDS[layer]
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        # Without this, the layer's previous entity (lifetime 0) would stay on screen.
        update.deletions.add(timestamp=stamp, type=SceneEntityDeletion.MATCHING_ID, id=entity_id)
        return
    joints = points[finite]
    entity = update.entities.add(timestamp=stamp, frame_id=frame_id, id=entity_id, frame_locked=False)
    entity.lifetime.SetInParent()  # an explicit zero: persist until replaced or deleted
    spheres = entity.spheres
    spheres.extend(itertools.repeat(_SPHERES[layer], len(joints)))
    for sphere, (x, y, z) in zip(spheres, joints.tolist(), strict=True):
        position = sphere.pose.position
        position.x, position.y, position.z = x, y, z
    template = _LINES.get(layer)
    if template is None:
        return
    bones = _BONES[finite[_BONES].all(axis=1)]
    if not bones.size:
        return
    line = entity.lines.add()
    line.CopyFrom(template)
    add = line.points.add
    for x, y, z in joints.tolist():
        add(x=x, y=y, z=z)
    renumbered = np.cumsum(finite) - 1  # index of each keypoint among the finite ones
    line.indices.extend(renumbered[bones].ravel().tolist())


def hand_scene(
    timestamp_ns: int,
    fitted: np.ndarray | None = None,
    triangulated: np.ndarray | None = None,
    truth: np.ndarray | None = None,
    frame_id: str = WORLD_FRAME,
) -> SceneUpdate:
    """The 3D hand of one frame as a ``foxglove.SceneUpdate`` (``/hand/scene``).

    Parameters
    ----------
    timestamp_ns : int
        Nanoseconds.
    fitted : array, shape (21, 3), optional
        Keypoints of the fitted hand model, metres in ``frame_id``.
    triangulated : array, shape (21, 3), optional
        Triangulated keypoints; NaN rows (not triangulated) are skipped.
    truth : array, shape (21, 3), optional
        Ground-truth keypoints of simulated sessions.
    frame_id : str
        Frame the points are expressed in.

    Returns
    -------
    SceneUpdate
        One entity per given layer, ids :data:`HAND_ENTITY_IDS` (``hand/fit``, ``hand/triangulated``,
        ``hand/truth``), in that order: spheres at the finite keypoints (8 mm fit, 5 mm triangulated,
        6 mm truth) and, for fit and truth, one ``LINE_LIST`` along :data:`mvcap.hand.BONES` (bones with a
        NaN end skipped). Entities have lifetime 0 (they persist until replaced) and ``frame_locked``
        false. A layer that is absent or has no finite point gets a ``MATCHING_ID`` deletion instead, so
        that the previous frame's entity disappears.

    Raises
    ------
    VizError
        For arrays of the wrong shape or an empty ``frame_id``.
    """
    stamp = _timestamp(timestamp_ns)
    frame_id = _frame_id(frame_id, "frame_id")
    update = SceneUpdate()
    for layer, points in (("fit", fitted), ("triangulated", triangulated), ("truth", truth)):
        array = _NO_POINTS if points is None else _array(points, (N_KEYPOINTS, 3), f"{layer} keypoints")
        _add_hand_layer(update, stamp, frame_id, layer, array)
    return update


def _frustum_points(camera: Camera, depth: float) -> np.ndarray:
    """Centre, image corners at ``depth`` and an "up" marker, world coordinates, shape (8, 3)."""
    width, height = camera.image_size
    # Pixel centres are integers, so the image spans -0.5 .. size - 0.5.
    corners_px = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    corners = camera.undistort_points(corners_px)
    if not np.isfinite(corners).all():
        log.warning(
            "camera %s: image corners cannot be undistorted; drawing its frustum without distortion", camera.name
        )
        corners = camera.pixels_to_normalized(corners_px)
    top_left, top_right = corners[0], corners[1]
    top_width = top_right[0] - top_left[0]
    top_y = min(top_left[1], top_right[1])
    # A small triangle above the top edge (image -y is up) shows which way the image is upright.
    marker = np.array(
        [
            [top_left[0] + 0.35 * top_width, top_y],
            [top_left[0] + 0.65 * top_width, top_y],
            [top_left[0] + 0.5 * top_width, top_y - 0.2 * abs(top_width)],
        ]
    )
    normalized = np.vstack([corners, marker])
    in_camera = np.vstack([np.zeros(3), np.hstack([normalized, np.ones((len(normalized), 1))]) * depth])
    return (in_camera - camera.t) @ camera.R  # x_world = R^T (x_cam - t)


# Apex to the four corners, the image rectangle, the "up" triangle (indices into _frustum_points).
_FRUSTUM_SEGMENTS = [0, 1, 0, 2, 0, 3, 0, 4, 1, 2, 2, 3, 3, 4, 4, 1, 5, 6, 6, 7, 7, 5]


def camera_frustums(rig: Rig, timestamp_ns: int, depth: float = 0.1) -> SceneUpdate:
    """A wire-frame frustum and name label per camera, as a ``foxglove.SceneUpdate`` (``/cameras/scene``).

    Parameters
    ----------
    rig : Rig
        Cameras to draw, in rig order.
    timestamp_ns : int
        Nanoseconds.
    depth : float
        Distance of the frustum's far rectangle from the camera centre along the optical axis, metres.

    Returns
    -------
    SceneUpdate
        Entity ``camera/<cam>`` per camera in frame ``world``: a ``LINE_LIST`` from the camera centre to the
        image corners (back-projected with undistortion, so strongly distorted lenses show their true field
        of view), the far rectangle, a triangle above its top edge marking "up" in the image, and the
        camera's name at its centre. Lifetime 0 (persist until replaced), ``frame_locked`` false.

    Raises
    ------
    VizError
        For a depth that is not a positive finite number.
    """
    stamp = _timestamp(timestamp_ns)
    if isinstance(depth, bool) or not isinstance(depth, int | float | np.floating) or not 0 < depth < np.inf:
        raise VizError(f"frustum depth must be a positive number of metres, got {depth!r}")
    update = SceneUpdate()
    for camera in rig.cameras:
        points = _frustum_points(camera, float(depth))
        entity = update.entities.add(
            timestamp=stamp, frame_id=WORLD_FRAME, id=f"camera/{camera.name}", frame_locked=False
        )
        entity.lifetime.SetInParent()
        line = entity.lines.add(
            type=LinePrimitive.LINE_LIST,
            pose=_IDENTITY_POSE,
            thickness=_FRUSTUM_LINE_M,
            color=_COLOR_MESSAGES["frustum"],
        )
        for x, y, z in points.tolist():
            line.points.add(x=x, y=y, z=z)
        line.indices.extend(_FRUSTUM_SEGMENTS)
        cx, cy, cz = points[0].tolist()
        entity.texts.add(
            pose=Pose(position=Vector3(x=cx, y=cy, z=cz), orientation=Quaternion(w=1.0)),
            billboard=True,
            font_size=_FRUSTUM_LABEL_PX,
            scale_invariant=True,
            color=_COLOR_MESSAGES["frustum"],
            text=camera.name,
        )
    return update


# --------------------------------------------------------------------------------------------------
# Layout


def _title(title: str) -> dict[str, str]:
    # Foxglove and Lichtblick keep a user-set panel title under different keys; each ignores the other's.
    return {"foxglovePanelTitle": title, "lichtblickPanelTitle": title}


def _three_d_panel() -> dict[str, Any]:
    return {
        **_title("hand 3D"),
        "cameraState": {
            "distance": 1.6,
            "perspective": True,
            "phi": 55,
            "target": [0, 0, 0.25],
            "targetOffset": [0, 0, 0],
            "targetOrientation": [0, 0, 0, 1],
            "thetaOffset": 45,
            "fovy": 45,
            "near": 0.01,
            "far": 100,
        },
        "followMode": "follow-pose",
        "followTf": WORLD_FRAME,
        "scene": {"transforms": {"showLabel": True, "labelSize": 0.02, "axisScale": 0.1}},
        "transforms": {},
        "topics": {HAND_SCENE_TOPIC: {"visible": True}, CAMERAS_SCENE_TOPIC: {"visible": True}},
        "layers": {
            "grid": {
                "layerId": "foxglove.Grid",
                "instanceId": "grid",
                "label": "Grid (10 cm)",
                "visible": True,
                "frameId": WORLD_FRAME,
                "size": 1,
                "divisions": 10,
                "order": 1,
            }
        },
        "publish": {
            "type": "point",
            "poseTopic": "/move_base_simple/goal",
            "pointTopic": "/clicked_point",
            "poseEstimateTopic": "/initialpose",
            "poseEstimateXDeviation": 0.5,
            "poseEstimateYDeviation": 0.5,
            "poseEstimateThetaDeviation": 0.26179939,
        },
        "imageMode": {},
    }


def _image_panel(camera: str) -> dict[str, Any]:
    return {
        **_title(camera),
        "cameraState": {},
        "followMode": "follow-pose",
        "scene": {},
        "transforms": {},
        "topics": {},
        "layers": {},
        "publish": {},
        "imageMode": {
            "imageTopic": f"/{camera}/image",
            "calibrationTopic": f"/{camera}/calibration",
            "annotations": {annotations_topic(camera): {"visible": True}},
            "synchronize": False,
            "rotation": 0,
            "flipHorizontal": False,
            "flipVertical": False,
        },
    }


def _plot_path(value: str, label: str) -> dict[str, Any]:
    return {"value": value, "label": label, "enabled": True, "timestampMethod": "receiveTime"}


def _split(direction: str, first: Any, second: Any, percentage: float) -> dict[str, Any]:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percentage}


def _tiles(panel_ids: list[str]) -> Any:
    """A near-square grid of panels as a binary split tree (rows of columns)."""
    if len(panel_ids) == 1:
        return panel_ids[0]
    columns = int(np.ceil(np.sqrt(len(panel_ids))))
    rows = [panel_ids[start : start + columns] for start in range(0, len(panel_ids), columns)]

    def chain(items: list[Any], direction: str) -> Any:
        node = items[-1]
        for position in range(len(items) - 2, -1, -1):
            node = _split(direction, items[position], node, round(100 / (len(items) - position), 3))
        return node

    return chain([chain(row, "row") for row in rows], "column")


def foxglove_layout(cameras: Sequence[str] = ("cam0", "cam1", "cam2", "cam3")) -> dict[str, Any]:
    """A Foxglove / Lichtblick layout for runs, as the JSON document "Import layout from file" reads.

    Parameters
    ----------
    cameras : sequence of str
        Camera names; one Image panel each.

    Returns
    -------
    layout : dict
        ``configById`` (panel id ``<type>!<name>`` -> panel config), ``globalVariables``, ``userNodes``,
        ``playbackConfig`` and ``layout`` (the split tree): a 3D panel following ``world`` with
        ``/hand/scene`` and ``/cameras/scene`` (``/tf`` is always used), an Image panel per camera
        (``/<cam>/image`` with ``/<cam>/calibration`` and ``/<cam>/annotations``), a Plot of
        ``/metrics`` (``reproj_err_px``, ``n_inliers``, ``error_mm``, ``mpjpe_mm``) and a Raw Messages
        panel on ``/solve/state``. ``docs/foxglove-layout.json`` is this for cam0..cam3.

    Raises
    ------
    VizError
        For no cameras, an empty or duplicate name.
    """
    names = [_frame_id(name, "camera name") for name in cameras]
    if not names or len(set(names)) != len(names):
        raise VizError(f"cameras must be one or more distinct names, got {names}")
    plot = {
        **_title("metrics"),
        "paths": [
            _plot_path("/metrics.reproj_err_px", "reprojection error [px]"),
            _plot_path("/metrics.n_inliers", "inliers"),
            _plot_path("/metrics.error_mm", "fit error [mm]"),
            _plot_path("/metrics.mpjpe_mm", "MPJPE vs truth [mm]"),
        ],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }
    raw = {
        **_title("solve state"),
        "topicPath": "/solve/state",
        "diffEnabled": False,
        "diffMethod": "custom",
        "diffTopicPath": "",
        "showFullMessageForDiff": False,
    }
    config: dict[str, Any] = {"3D!hand": _three_d_panel()}
    image_ids = []
    for name in names:
        panel_id = f"Image!{name}"
        config[panel_id] = _image_panel(name)
        image_ids.append(panel_id)
    config["Plot!metrics"] = plot
    config["RawMessages!state"] = raw
    left = _split("column", "3D!hand", _split("row", "Plot!metrics", "RawMessages!state", 60), 62)
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": _split("row", left, _tiles(image_ids), 50),
    }


def save_foxglove_layout(path: str | Path, cameras: Sequence[str] = ("cam0", "cam1", "cam2", "cam3")) -> None:
    """Write :func:`foxglove_layout` as indented JSON (atomically), e.g. beside a ``run.mcap``."""
    text = json.dumps(foxglove_layout(cameras), indent=2) + "\n"
    atomic_write_text(path, text)
