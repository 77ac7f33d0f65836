"""Writing a session MCAP (``docs/session-format.md``): :class:`SessionWriter`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.timestamp_pb2 import Timestamp

from mvcap.errors import MvcapError
from mvcap.formats.foxglove import camera_calibration, rig_transforms
from mvcap.formats.mcap_writer import McapWriter, nan_to_none
from mvcap.formats.session_schema import (
    _IMAGE_FORMATS,
    DETECTION_TRUTH_SCHEMA,
    FORMAT,
    HAND_STATE_SCHEMA,
    JSON_SCHEMAS,
    KEYPOINTS2D_SCHEMA,
    KEYPOINTS3D_SCHEMA,
    METADATA_NAME,
    RMS_METADATA_KEY,
    TF_TOPIC,
    TRUTH_HAND_STATE_TOPIC,
    TRUTH_KEYPOINTS3D_TOPIC,
    _check_camera_name,
    calibration_topic,
    detection_truth_topic,
    image_topic,
    keypoints_topic,
)
from mvcap.geometry.camera import Rig
from mvcap.geometry.rotations import quaternion_xyzw_from_matrix
from mvcap.hand.model import JOINT_NAMES, N_JOINTS, N_KEYPOINTS
from mvcap.validate import as_float_array, check_shape

__all__ = [
    "SessionWriteError",
    "SessionWriter",
]


def _timestamp(time_ns: int) -> Timestamp:
    return Timestamp(seconds=time_ns // 1_000_000_000, nanos=time_ns % 1_000_000_000)


class SessionWriteError(MvcapError, ValueError):
    """The writer was given a value the session format cannot hold (wrong shape, infinite, bad name or order)."""


def _array(value: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    """Floats of ``shape``, NaN for a missing value (written as null), never infinite."""
    return as_float_array(value, shape, what, SessionWriteError, allow_nan=True)


def _flags(value: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    return check_shape(np.asarray(value, dtype=bool), shape, what, SessionWriteError)


def _frame(frame: int) -> int:
    if isinstance(frame, bool) or not isinstance(frame, int | np.integer) or frame < 0:
        raise SessionWriteError(f"frame must be a non-negative integer, got {frame!r}")
    return int(frame)


def _nullable_rows(points: np.ndarray) -> list[list[float] | None]:
    """Rows of an (N, D) array as lists, None for rows with any NaN."""
    rows: list[Any] = nan_to_none(points)
    missing = np.isnan(points).any(axis=1)
    return [None if gone else row for row, gone in zip(rows, missing.tolist(), strict=True)]


class SessionWriter:
    """Write a session MCAP atomically (the file appears only when closed without an exception).

    Parameters
    ----------
    path : path
        Output ``.mcap``.
    metadata : dict of str to str, optional
        Stored as the ``mvcap.session`` metadata record, with ``format`` set to this format's version.
    compression : {"zstd", "lz4", "none"}

    Notes
    -----
    Write messages in (roughly) increasing capture time: readers hold all chunks whose time
    ranges overlap in memory while merging them. Camera names must be usable as topic segments.
    """

    def __init__(
        self, path: str | Path, *, metadata: dict[str, str] | None = None, compression: str = "zstd"
    ) -> None:
        self._writer = McapWriter(path, compression=compression)
        self.path = self._writer.path
        try:
            extra = {key: value for key, value in (metadata or {}).items() if key != "format"}
            self._writer.add_metadata(METADATA_NAME, {"format": FORMAT, **extra})
        except BaseException:
            self._writer.abort()
            raise

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self._writer.__exit__(exc_type, exc, tb)

    @property
    def closed(self) -> bool:
        return self._writer.closed

    @property
    def mcap(self) -> McapWriter:
        """The underlying writer, for extra topics."""
        return self._writer

    def close(self) -> None:
        """Finish the file and move it into place (valid with whatever was written so far)."""
        self._writer.close()

    def abort(self) -> None:
        """Discard the file."""
        self._writer.abort()

    def write_rig(self, rig: Rig, log_time_ns: int = 0) -> None:
        """Write each camera's ``/<cam>/calibration`` and one ``/tf`` message with every camera's pose.

        Parameters
        ----------
        rig : Rig
            Its camera order is the session's camera order.
        log_time_ns : int
            Log time of these messages: the first frame's capture time, or 0.
        """
        for camera in rig.cameras:
            _check_camera_name(camera.name)
            metadata = {} if camera.rms_px is None else {RMS_METADATA_KEY: repr(float(camera.rms_px))}
            self._writer.write_protobuf(
                calibration_topic(camera.name),
                camera_calibration(camera, log_time_ns),
                log_time_ns,
                channel_metadata=metadata,
            )
        self._writer.write_protobuf(TF_TOPIC, rig_transforms(rig, log_time_ns), log_time_ns)

    def _write_json(self, topic: str, schema_name: str, obj: dict, log_time_ns: int) -> None:
        self._writer.write_json(topic, schema_name, JSON_SCHEMAS[schema_name], obj, log_time_ns)

    def write_keypoints2d(
        self, camera: str, frame: int, log_time_ns: int, points: np.ndarray, scores: np.ndarray
    ) -> None:
        """Write one camera's detections.

        Parameters
        ----------
        camera : str
        frame : int
            The camera's frame number.
        log_time_ns : int
            Capture time of the image.
        points : array, shape (21, 2)
            Pixels of the distorted image; a row with NaN is written as null (not detected).
        scores : array, shape (21,)
            NaN is written as null.
        """
        points = _array(points, (N_KEYPOINTS, 2), "points")
        scores = _array(scores, (N_KEYPOINTS,), "scores")
        obj = {
            "frame": _frame(frame),
            "camera": _check_camera_name(camera),
            "points": _nullable_rows(points),
            "scores": nan_to_none(scores),
        }
        self._write_json(keypoints_topic(camera), KEYPOINTS2D_SCHEMA, obj, log_time_ns)

    def write_image(self, camera: str, log_time_ns: int, data: bytes, format: str = "jpeg") -> None:
        """Write one encoded image (``format`` "jpeg" or "png") on ``/<cam>/image``."""
        if format not in _IMAGE_FORMATS:
            raise SessionWriteError(f"image format must be one of {', '.join(_IMAGE_FORMATS)}, got {format!r}")
        message = CompressedImage(
            timestamp=_timestamp(int(log_time_ns)),
            frame_id=_check_camera_name(camera),
            data=bytes(data),
            format=format,
        )
        self._writer.write_protobuf(image_topic(camera), message, log_time_ns)

    def write_truth(
        self,
        frame: int,
        log_time_ns: int,
        keypoints3d: np.ndarray,
        palm_rotation: np.ndarray,
        palm_translation: np.ndarray,
        joints: np.ndarray,
    ) -> None:
        """Write the ground truth of one frame on ``/truth/keypoints3d`` and ``/truth/hand_state``.

        Parameters
        ----------
        frame : int
        log_time_ns : int
        keypoints3d : array, shape (21, 3)
            World metres.
        palm_rotation : array, shape (3, 3)
            Palm-to-world rotation.
        palm_translation : array, shape (3,)
            Palm-to-world translation, metres.
        joints : array, shape (20,)
            Radians, in the order of :data:`mvcap.hand.JOINT_NAMES`.
        """
        keypoints3d = _array(keypoints3d, (N_KEYPOINTS, 3), "keypoints3d")
        rotation = _array(palm_rotation, (3, 3), "palm_rotation")
        translation = _array(palm_translation, (3,), "palm_translation")
        joints = _array(joints, (N_JOINTS,), "joints")
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all() and np.isfinite(joints).all()):
            raise SessionWriteError("palm pose and joint angles must be finite")
        self._write_json(
            TRUTH_KEYPOINTS3D_TOPIC,
            KEYPOINTS3D_SCHEMA,
            {"frame": _frame(frame), "points": nan_to_none(keypoints3d)},
            log_time_ns,
        )
        state = {
            "frame": _frame(frame),
            "palm": {
                "rotation": quaternion_xyzw_from_matrix(rotation).tolist(),
                "translation": translation.tolist(),
            },
            "joints": dict(zip(JOINT_NAMES, joints.tolist(), strict=True)),
        }
        self._write_json(TRUTH_HAND_STATE_TOPIC, HAND_STATE_SCHEMA, state, log_time_ns)

    def write_detection_truth(
        self,
        camera: str,
        frame: int,
        log_time_ns: int,
        points: np.ndarray,
        outlier: np.ndarray,
        occluded: np.ndarray,
    ) -> None:
        """Write what one simulated detection message should have been on ``/truth/<cam>/keypoints2d``.

        Parameters
        ----------
        points : array, shape (21, 2)
            Noise-free projections (pixels); NaN rows (behind the camera) are written as null.
        outlier, occluded : array of bool, shape (21,)
        """
        points = _array(points, (N_KEYPOINTS, 2), "points")
        outlier = _flags(outlier, (N_KEYPOINTS,), "outlier")
        occluded = _flags(occluded, (N_KEYPOINTS,), "occluded")
        obj = {
            "frame": _frame(frame),
            "camera": _check_camera_name(camera),
            "points": _nullable_rows(points),
            "outlier": outlier.tolist(),
            "occluded": occluded.tolist(),
        }
        self._write_json(detection_truth_topic(camera), DETECTION_TRUTH_SCHEMA, obj, log_time_ns)
