"""What ``mvcap info`` reports about a session: :func:`session_info` (one streaming pass) and :func:`format_info`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mvcap.formats.mcap_reader import ChannelInfo
from mvcap.formats.session import Session, SessionError
from mvcap.formats.session_schema import METADATA_NAME, image_topic, keypoints_topic
from mvcap.geometry.camera import Rig
from mvcap.hand.model import KEYPOINT_NAMES, N_KEYPOINTS

__all__ = ["CameraSummary", "SessionInfo", "format_info", "session_info"]


@dataclass(frozen=True, eq=False)
class CameraSummary:
    """Per-camera part of :class:`SessionInfo`.

    Attributes
    ----------
    coverage : array, shape (21,)
        Fraction of the session's multi-view frames in which each keypoint is detected in this camera.
    """

    name: str
    image_size: tuple[int, int] | None
    calibrated: bool
    rms_px: float | None
    keypoint_messages: int
    image_messages: int
    frames_present: int
    coverage: np.ndarray


@dataclass(frozen=True, eq=False)
class SessionInfo:
    """What ``mvcap info`` reports about a session.

    ``duration_s`` is the time the frames cover: last minus first frame timestamp plus one frame
    period. ``calibration`` is "session", "override" (``--calib``) or None.
    """

    path: Path
    size_bytes: int
    library: str
    cameras: tuple[CameraSummary, ...]
    calibration: str | None
    frame_count: int
    incomplete_frames: int
    first_frame_ns: int | None
    last_frame_ns: int | None
    frame_period_ns: int | None
    duration_s: float
    rate_fps: float | None
    topics: tuple[ChannelInfo, ...]
    has_truth: bool
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    frame_source: str = "keypoints"  # "images" for a session of images only (2D keypoints still to detect)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready types (``mvcap info --json``); coverage maps keypoint names to fractions."""
        return {
            "path": str(self.path),
            "size_bytes": self.size_bytes,
            "library": self.library,
            "calibration": self.calibration,
            "cameras": [
                {
                    "name": camera.name,
                    "image_size": None if camera.image_size is None else list(camera.image_size),
                    "calibrated": camera.calibrated,
                    "rms_px": camera.rms_px,
                    "keypoint_messages": camera.keypoint_messages,
                    "image_messages": camera.image_messages,
                    "frames_present": camera.frames_present,
                    "coverage": dict(zip(KEYPOINT_NAMES, camera.coverage.tolist(), strict=True)),
                }
                for camera in self.cameras
            ],
            "frame_source": self.frame_source,
            "frame_count": self.frame_count,
            "incomplete_frames": self.incomplete_frames,
            "first_frame_ns": self.first_frame_ns,
            "last_frame_ns": self.last_frame_ns,
            "frame_period_ns": self.frame_period_ns,
            "duration_s": self.duration_s,
            "rate_fps": self.rate_fps,
            "topics": [topic._asdict() for topic in self.topics],
            "has_truth": self.has_truth,
            "metadata": self.metadata,
        }


def session_info(path: str | Path, calib: Rig | None = None) -> SessionInfo:
    """Summarise a session in one streaming pass over its keypoint messages (its images if it has no keypoints).

    Raises
    ------
    SessionError
        As :meth:`Session.open`, or on a malformed keypoint message.
    """
    session = Session.open(path, calib=calib)
    n_cameras = len(session.cameras)
    present = np.zeros(n_cameras, dtype=np.int64)
    detected = np.zeros((n_cameras, N_KEYPOINTS), dtype=np.int64)
    frame_count = incomplete = 0
    first = last = None
    source = "images" if session.has_images and not session.has_keypoints else "keypoints"
    for frame in session.iter_frames(source=source):
        frame_count += 1
        incomplete += not frame.complete
        present += frame.present
        detected += np.isfinite(frame.points).all(axis=-1)
        first = frame.timestamp_ns if first is None else first
        last = frame.timestamp_ns
    try:
        period: int | None = session.frame_period_ns()
    except SessionError:
        period = None
    cameras = []
    for c, name in enumerate(session.cameras):
        camera = session.rig[name] if session.rig is not None else session.recorded_camera(name)
        cameras.append(
            CameraSummary(
                name=name,
                image_size=session.image_size(name),
                calibrated=camera is not None,
                rms_px=None if camera is None else camera.rms_px,
                keypoint_messages=session.message_count(keypoints_topic(name)),
                image_messages=session.message_count(image_topic(name)),
                frames_present=int(present[c]),
                coverage=detected[c] / frame_count if frame_count else np.zeros(N_KEYPOINTS),
            )
        )
    span = 0.0 if first is None or last is None else (last - first) / 1e9
    return SessionInfo(
        path=session.path,
        size_bytes=session.reader.size_bytes,
        library=session.reader.library,
        cameras=tuple(cameras),
        calibration=session.calibration_source,
        frame_count=frame_count,
        incomplete_frames=incomplete,
        first_frame_ns=first,
        last_frame_ns=last,
        frame_period_ns=period,
        frame_source=source,
        duration_s=span + (period / 1e9 if period and frame_count else 0.0),
        rate_fps=1e9 / period if period else None,
        topics=tuple(session.channels()),
        has_truth=session.has_truth,
        metadata=session.metadata,
    )


def _size_text(size: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size} B" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024  # type: ignore[assignment]
    raise AssertionError("unreachable")


def _shorten(text: str, limit: int = 90) -> str:
    text = text.replace("\n", " ")
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters; see --json)"


def format_info(info: SessionInfo) -> str:
    """Human-readable description of a session (the output of ``mvcap info``)."""
    lines = [
        f"Session      {info.path}  ({_size_text(info.size_bytes)}, written by {info.library or 'unknown'})"
    ]
    source = {"session": "from the session", "override": "from --calib"}.get(
        info.calibration or "", "incomplete"
    )
    lines.append(f"Cameras      {len(info.cameras)}  (calibration {source})")
    name_width = max(len(camera.name) for camera in info.cameras)
    for camera in info.cameras:
        size = (
            "size unknown" if camera.image_size is None else f"{camera.image_size[0]}x{camera.image_size[1]}"
        )
        if camera.calibrated:
            state = "calibrated" + ("" if camera.rms_px is None else f" (rms {camera.rms_px:.3g} px)")
        else:
            state = "not calibrated"
        lines.append(
            f"  {camera.name:<{name_width}}  {size:>12}  {state:<26} "
            f"{camera.keypoint_messages} keypoint messages, {camera.image_messages} images"
        )
    if info.frame_count:
        incomplete = f"{info.incomplete_frames} incomplete (some camera missing)"
        of_images = " of images" if info.frame_source == "images" else ""
        lines.append(f"Frames       {info.frame_count} multi-view frames{of_images}, {incomplete}")
        if info.frame_source == "images":
            lines.append("             no 2D keypoints yet: `mvcap process` runs the hand detector on the images")
        rate = "unknown" if info.rate_fps is None else f"{info.rate_fps:.3f} fps"
        period = (
            "" if info.frame_period_ns is None else f" (frame period {info.frame_period_ns / 1e6:.3f} ms)"
        )
        lines.append(f"Duration     {info.duration_s:.3f} s   rate {rate}{period}")
        first, last = (info.first_frame_ns or 0) / 1e9, (info.last_frame_ns or 0) / 1e9
        lines.append(f"Time range   {first:.6f} .. {last:.6f} s (log time)")
    else:
        lines.append("Frames       0 (no keypoint messages)")
    lines.append(f"Ground truth {'yes' if info.has_truth else 'no'}")
    lines.append("Topics")
    topic_width = max(len(topic.topic) for topic in info.topics)
    schema_width = max(len(topic.schema_name) for topic in info.topics)
    for topic in sorted(info.topics, key=lambda topic: topic.topic):
        lines.append(
            f"  {topic.topic:<{topic_width}}  {topic.schema_name:<{schema_width}}  "
            f"{topic.message_encoding:<8} {topic.message_count:>8}"
        )
    if info.frame_count:
        lines.append("Detection coverage (fraction of frames with the keypoint detected)")
        column = max(6, name_width + 1)
        label_width = max(len(name) for name in (*KEYPOINT_NAMES, "(camera present)")) + 2
        lines.append(f"  {'keypoint':<{label_width}}" + "".join(f"{c.name:>{column}}" for c in info.cameras))
        lines.append(
            f"  {'(camera present)':<{label_width}}"
            + "".join(f"{c.frames_present / info.frame_count:>{column}.2f}" for c in info.cameras)
        )
        for k, name in enumerate(KEYPOINT_NAMES):
            lines.append(
                f"  {name:<{label_width}}" + "".join(f"{c.coverage[k]:>{column}.2f}" for c in info.cameras)
            )
        lines.append(
            f"  {'(all keypoints)':<{label_width}}"
            + "".join(f"{c.coverage.mean():>{column}.2f}" for c in info.cameras)
        )
    session_metadata = info.metadata.get(METADATA_NAME)
    if session_metadata:
        lines.append(f"Metadata     {METADATA_NAME}")
        key_width = max(len(key) for key in session_metadata)
        lines.extend(f"  {key:<{key_width}}  {_shorten(value)}" for key, value in session_metadata.items())
    others = [name for name in info.metadata if name != METADATA_NAME]
    if others:
        lines.append(f"Other metadata records: {', '.join(others)}")
    return "\n".join(lines)
