"""Pipeline definitions and the runner that executes them over a session and logs every stage to MCAP.

A pipeline (``pipelines/*.yaml``) lists the stages in order, each a slot of :mod:`mvcap.stages` with a
method and parameters, plus the seed::

    name: hand_multicam_ls
    seed: 0
    stages:
      - {stage: sync, method: time, params: {tolerance_ms: null}}
      - {stage: triangulate, method: dlt, params: {min_views: 2}}
      ...

The runner checks the chain before running (every topic a stage reads is written by an earlier
stage), streams the session in batches of frames (bounded memory for any session length), runs the
stages, and writes into a run folder, atomically (a temporary folder renamed at the end):
``run.mcap`` (every stage's outputs, the passed-through images and ground truth, and Foxglove
visualisation topics), ``hand.csv``, ``run.log`` and ``manifest.yaml``. See docs/run-format.md.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import signal
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

from mvcap import __version__
from mvcap.camera import Rig, rig_to_dict
from mvcap.errors import MvcapError
from mvcap.files import read_yaml
from mvcap.mcap_io import McapWriter
from mvcap.progress import log_to_file, progress
from mvcap.session import Session, SessionError, image_topic, keypoints_topic
from mvcap.stages import (
    DETECTIONS,
    ITERATIONS,
    POINTS3D,
    SESSION,
    SLOTS,
    STAGE_CLASSES,
    STATE,
    SYNC_FRAMES,
    AlternatingSolveStage,
    ParameterError,
    Stage,
    StageContext,
    check_params,
    quaternions_to_matrices,
)
from mvcap.topics import Batch, TopicSpec

__all__ = [
    "DEFAULT_PIPELINE",
    "VIDEO_PIPELINE",
    "Pipeline",
    "PipelineError",
    "RunSummary",
    "StageConfig",
    "build_stages",
    "load_pipeline",
    "pipeline_from_dict",
    "process_session",
    "validate",
    "with_overrides",
]

log = logging.getLogger("mvcap.pipeline")

PIPELINES_DIR = Path(__file__).resolve().parent.parent / "pipelines"
DEFAULT_PIPELINE = PIPELINES_DIR / "hand_multicam.yaml"
VIDEO_PIPELINE = PIPELINES_DIR / "hand_video.yaml"
BATCH_FRAMES = 64


class PipelineError(MvcapError):
    """The pipeline definition, an override or a stage parameter is invalid."""


# --------------------------------------------------------------------------------------------------
# Definitions


@dataclass(frozen=True)
class StageConfig:
    slot: str
    method: str
    params: Mapping[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.slot, "method": self.method, "params": dict(self.params)}


@dataclass(frozen=True)
class Pipeline:
    """A validated pipeline definition."""

    name: str
    seed: int
    stages: tuple[StageConfig, ...]
    description: str = ""
    camera_topics: Mapping[str, str] = field(default_factory=dict)  # ROS 2 bag input: camera -> image topic

    def to_dict(self) -> dict[str, Any]:
        document = {"name": self.name, "description": self.description, "seed": self.seed,
                    "stages": [s.to_dict() for s in self.stages]}
        return document | ({"camera_topics": dict(self.camera_topics)} if self.camera_topics else {})

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @property
    def config_hash(self) -> str:
        """SHA-256 of the canonical JSON of the definition (what decides whether a run is up to date)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()

    def stage(self, slot: str) -> StageConfig:
        for stage in self.stages:
            if stage.slot == slot:
                return stage
        raise PipelineError(f"pipeline {self.name!r} has no stage {slot!r}")


def pipeline_from_dict(document: object, source: str) -> Pipeline:
    if not isinstance(document, dict) or not isinstance(document.get("stages"), list):
        raise PipelineError(f"{source}: expected a mapping with a 'stages' list")
    unknown = sorted(set(document) - {"name", "description", "seed", "stages", "camera_topics"})
    if unknown:
        raise PipelineError(f"{source}: unknown key {', '.join(unknown)}")
    seed = document.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise PipelineError(f"{source}: seed must be an integer, got {seed!r}")
    stages = []
    for entry in document["stages"]:
        if not isinstance(entry, dict) or "stage" not in entry:
            raise PipelineError(f"{source}: each stage needs 'stage' (and optionally 'method', 'params'): {entry!r}")
        extra = sorted(set(entry) - {"stage", "method", "params"})
        if extra:
            raise PipelineError(f"{source}: stage {entry['stage']!r} has unknown key {', '.join(extra)}")
        slot = str(entry["stage"])
        methods = sorted(m for s, m in STAGE_CLASSES if s == slot)
        if not methods:
            raise PipelineError(f"{source}: unknown stage {slot!r} (stages: {', '.join(SLOTS)})")
        method = str(entry.get("method", methods[0]))
        if (slot, method) not in STAGE_CLASSES:
            raise PipelineError(f"{source}: stage {slot!r} has no method {method!r} (methods: {', '.join(methods)})")
        params = entry.get("params") or {}
        if not isinstance(params, dict):
            raise PipelineError(f"{source}: params of stage {slot!r} must be a mapping")
        try:
            # Stored with every default filled in, so the manifest and the config hash say exactly what ran.
            checked = check_params(STAGE_CLASSES[(slot, method)], params)
        except ParameterError as exc:
            raise PipelineError(f"{source}: {exc}") from exc
        stages.append(StageConfig(slot, method, checked))
    from mvcap.ros2 import parse_camera_topics

    try:
        camera_topics = parse_camera_topics(document.get("camera_topics") or {}, f"{source}: camera_topics")
    except MvcapError as exc:
        raise PipelineError(str(exc)) from exc
    pipeline = Pipeline(str(document.get("name", Path(source).stem)), seed, tuple(stages),
                        str(document.get("description", "")), camera_topics)
    validate(pipeline, source)
    return pipeline


def load_pipeline(path: str | Path = DEFAULT_PIPELINE) -> Pipeline:
    """Read and validate a pipeline YAML file."""
    return pipeline_from_dict(read_yaml(path, "pipeline definition", PipelineError), str(path))


def with_overrides(pipeline: Pipeline, assignments: Iterable[str], source: str = "--set") -> Pipeline:
    """Apply ``stage.param=value`` assignments (``value`` parsed as YAML; ``stage.method=name`` too)."""
    document = pipeline.to_dict()
    for assignment in assignments:
        key, sep, raw = assignment.partition("=")
        slot, dot, name = key.strip().partition(".")
        if sep and slot == "seed" and not dot:
            try:
                document["seed"] = int(raw)
            except ValueError as exc:
                raise PipelineError(f"{source} {assignment!r}: seed must be an integer") from exc
            continue
        if not sep or not dot or not name:
            raise PipelineError(f"{source} {assignment!r}: expected stage.param=value (or seed=N)")
        entries = [e for e in document["stages"] if e["stage"] == slot]
        if not entries:
            raise PipelineError(f"{source} {assignment!r}: the pipeline has no stage {slot!r} "
                                f"(stages: {', '.join(e['stage'] for e in document['stages'])})")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise PipelineError(f"{source} {assignment!r}: cannot parse the value") from exc
        if name == "method":
            entries[0]["method"] = value
            known = STAGE_CLASSES.get((slot, value))
            entries[0]["params"] = {k: v for k, v in entries[0]["params"].items() if known and k in known.defaults}
        else:
            entries[0]["params"][name] = value
    return pipeline_from_dict(document, source)


def validate(pipeline: Pipeline, source: str, available: Iterable[str] = (SESSION,)) -> None:
    """Check parameters and the chain: every topic a stage reads is written by an earlier stage."""
    written = set(available)
    slots = [s.slot for s in pipeline.stages]
    if len(set(slots)) != len(slots):
        raise PipelineError(f"{source}: a stage appears twice: {slots}")
    for config in pipeline.stages:
        cls = STAGE_CLASSES[(config.slot, config.method)]
        missing = [topic for topic in cls.reads if topic not in written]
        if missing:
            raise PipelineError(f"{source}: stage {config.slot!r} reads {', '.join(missing)}, "
                                f"which no earlier stage writes")
        written |= {spec.topic for spec in cls.writes}
    if "solve" in slots and not {"pose", "ik"} <= set(slots[: slots.index("solve")]):
        raise PipelineError(f"{source}: stage 'solve' needs 'pose' and 'ik' stages before it")


def build_stages(pipeline: Pipeline, context: StageContext) -> list[Stage]:
    stages: dict[str, Stage] = {}
    for config in pipeline.stages:
        cls = STAGE_CLASSES[(config.slot, config.method)]
        try:
            if cls is AlternatingSolveStage:
                stage = cls(config.params, context, stages["pose"], stages["ik"])  # type: ignore[call-arg]
            else:
                stage = cls(config.params, context)
        except ParameterError as exc:
            raise PipelineError(str(exc)) from exc
        stages[config.slot] = stage
    return list(stages.values())


# --------------------------------------------------------------------------------------------------
# Running


@dataclass
class RunSummary:
    session: str
    run_dir: Path
    frames_total: int = 0
    frames_solved: int = 0
    wall_time_s: float = 0.0
    stage_time_s: dict[str, float] = field(default_factory=dict)
    stage_summaries: dict[str, dict[str, Any]] = field(default_factory=dict)
    interrupted: bool = False
    skipped: bool = False
    error: str | None = None

    def __str__(self) -> str:
        if self.error:
            return f"{self.session}: FAILED: {self.error}"
        if self.skipped:
            return f"{self.session}: up to date in {self.run_dir} (use --force to re-run)"
        state = "INTERRUPTED, partial run" if self.interrupted else "done"
        return (f"{self.session}: {state}: {self.frames_solved}/{self.frames_total} frames solved in "
                f"{self.wall_time_s:.1f} s -> {self.run_dir}")


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def default_run_dir(session_path: Path) -> Path:
    return Path("runs") / session_path.stem


def run_is_up_to_date(run_dir: Path, input_hash: str, pipeline: Pipeline) -> bool:
    manifest = run_dir / "manifest.yaml"
    if not manifest.is_file():
        return False
    try:
        document = yaml.safe_load(manifest.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return False
    return (isinstance(document, dict) and document.get("input_sha256") == input_hash
            and document.get("config_hash") == pipeline.config_hash
            and document.get("mvcap_version") == __version__ and not document.get("interrupted"))


def _session_batches(session: Session, tolerance_ms: float | None, batch_frames: int, source: str
                     ) -> Iterator[Batch]:
    tolerance = None if tolerance_ms is None else round(tolerance_ms * 1e6)
    frames = []
    for frame in session.iter_frames(tolerance, source):
        frames.append(frame)
        if len(frames) == batch_frames:
            yield _stack_frames(frames)
            frames = []
    if frames:
        yield _stack_frames(frames)


def _stack_frames(frames: list) -> Batch:
    return {
        "frame": np.array([f.index for f in frames], dtype=np.int64),
        "timestamp_ns": np.array([f.timestamp_ns for f in frames], dtype=np.int64),
        "points": np.stack([f.points for f in frames]),
        "scores": np.stack([f.scores for f in frames]),
        "present": np.stack([f.present for f in frames]),
        "camera_times_ns": np.stack([f.camera_times_ns for f in frames]),
        "source_frames": np.stack([f.source_frames for f in frames]),
    } | ({} if frames[0].images is None else {"images": np.array([f.images for f in frames], dtype=object)})


class _Interrupt:
    """Turn SIGINT/SIGTERM into a flag checked between batches, so the run can close its files cleanly."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _Interrupt:
        def handler(signum: int, frame: object) -> None:
            if self.requested:  # a second Ctrl-C: stop now
                raise KeyboardInterrupt
            self.requested = True
            log.warning("interrupt received: finishing the current batch, then closing the run")

        with contextlib.suppress(ValueError):  # not the main thread: no signal handling
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)


class RunWriter:
    """Everything the runner writes into run.mcap: stage topics, pass-through, visualisation, metrics."""

    def __init__(self, path: Path, rig: Rig, start_ns: int) -> None:
        from mvcap import viz

        self.mcap = McapWriter(path, profile="mvcap.run")
        self.rig = rig
        self._schemas: dict[str, dict] = {}
        self._viz = viz
        for camera in rig.cameras:
            self.mcap.write_protobuf(f"/{camera.name}/calibration", viz.camera_calibration(camera, start_ns), start_ns)
        self.mcap.write_protobuf("/tf", viz.rig_transforms(rig, start_ns), start_ns)
        self.mcap.write_protobuf("/cameras/scene", viz.camera_frustums(rig, start_ns), start_ns)

    def topic(self, spec: TopicSpec, batch: Batch) -> None:
        schema = self._schemas.get(spec.topic)
        if schema is None:
            schema = self._schemas[spec.topic] = spec.json_schema()
        for time_ns, message in spec.messages(batch, self.rig.names):
            self.mcap.write_json(spec.topic, spec.schema_name, schema, message, time_ns)

    def raw(self, schema: Any, channel: Any, message: Any) -> None:
        self.mcap.write_raw(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                            schema.data if schema else b"", channel.message_encoding, message.data, message.log_time,
                            message.publish_time)

    def visualisation(self, outputs: Mapping[str, Batch], truth: np.ndarray | None) -> None:
        """Per frame: palm transform, annotations per camera, the 3D scene and the metrics."""
        viz = self._viz
        state, points3d = outputs[STATE.topic], outputs[POINTS3D.topic]
        detections = outputs[DETECTIONS.topic]["points"]
        inliers = outputs["/pose/palm"]["inliers"]
        rotations = quaternions_to_matrices(state["rotation"])
        projected = np.moveaxis(self.rig.project(state["keypoints"]), 0, 1)  # (B, C, 21, 2)
        # Each camera's annotations carry that camera's capture time, the log time of its image.
        sync = outputs.get(SYNC_FRAMES.topic)
        camera_times = sync["camera_times_ns"] if sync is not None else None
        for i, time_ns in enumerate(state["timestamp_ns"].tolist()):
            solved = bool(state["solved"][i])
            if solved:
                transforms = FrameTransforms()
                transforms.transforms.append(viz.palm_transform(rotations[i], state["translation"][i], time_ns))
                self.mcap.write_protobuf("/tf", transforms, time_ns)
            outlier = ~inliers[i] & np.isfinite(points3d["points"][i, :, 0]) if solved else None
            for c, name in enumerate(self.rig.names):
                camera_time = int(camera_times[i, c]) if camera_times is not None and camera_times[i, c] >= 0 \
                    else time_ns
                self.mcap.write_protobuf(
                    f"/{name}/annotations",
                    viz.image_annotations(camera_time, name, detections[i, c], projected[i, c] if solved else None,
                                          outlier),
                    camera_time,
                )
            self.mcap.write_protobuf("/hand/scene", viz.hand_scene(
                time_ns, state["keypoints"][i] if solved else None, points3d["points"][i],
                None if truth is None else truth[i]), time_ns)

    def metrics(self, rows: Sequence[dict[str, Any]]) -> None:
        for row in rows:
            self.mcap.write_json("/metrics", "mvcap.Metrics", METRICS_SCHEMA, row, row["timestamp_ns"])


METRICS_SCHEMA = {
    "title": "mvcap.Metrics",
    "description": "Per-frame figures for the Plot panel; null where not defined for the frame.",
    "type": "object",
    "properties": {
        "frame": {"type": "integer"},
        "timestamp_ns": {"type": "integer"},
        "solved": {"type": "integer", "description": "1 if the frame was solved"},
        "reproj_err_px": {"type": ["number", "null"], "description": "median reprojection error of the fit, px"},
        "n_inliers": {"type": "integer", "description": "keypoints used by the fit"},
        "error_mm": {"type": ["number", "null"], "description": "RMS 3D residual of the used keypoints, mm"},
        "iterations": {"type": "integer", "description": "G+L rounds of the two-step iteration"},
        "mpjpe_mm": {"type": ["number", "null"], "description": "mean keypoint error vs ground truth, mm"},
        "palm_rotation_error_deg": {"type": ["number", "null"], "description": "vs ground truth, degrees"},
        "palm_translation_error_mm": {"type": ["number", "null"], "description": "vs ground truth, mm"},
        "joint_rmse_deg": {"type": ["number", "null"], "description": "joint-angle RMSE vs ground truth, deg"},
    },
}


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def metric_rows(rig: Rig, outputs: Mapping[str, Batch], truth: Mapping[str, np.ndarray] | None) -> list[dict[str, Any]]:
    from mvcap.metrics import joint_rmse_deg, mpjpe_mm, rotation_error_deg
    from mvcap.stages import reprojection_rms

    state, iterations = outputs[STATE.topic], outputs[ITERATIONS.topic]
    reprojection = reprojection_rms(rig, state["keypoints"], outputs[DETECTIONS.topic]["points"])
    rows = []
    rotations = quaternions_to_matrices(state["rotation"])
    for i in range(len(state["frame"])):
        n = int(state["n_inliers"][i])
        row: dict[str, Any] = {
            "frame": int(state["frame"][i]), "timestamp_ns": int(state["timestamp_ns"][i]),
            "solved": int(state["solved"][i]), "reproj_err_px": _finite_or_none(reprojection[i]), "n_inliers": n,
            "error_mm": _finite_or_none(np.sqrt(state["error"][i] / n) * 1e3) if n else None,
            "iterations": int(iterations["iterations"][i]),
            "mpjpe_mm": None, "palm_rotation_error_deg": None, "palm_translation_error_mm": None,
            "joint_rmse_deg": None,
        }
        if truth is not None and truth["matched"][i] and state["solved"][i]:
            row["mpjpe_mm"] = _finite_or_none(mpjpe_mm(state["keypoints"][i], truth["keypoints"][i]))
            row["palm_rotation_error_deg"] = _finite_or_none(rotation_error_deg(rotations[i], truth["rotation"][i]))
            row["palm_translation_error_mm"] = _finite_or_none(
                np.linalg.norm(state["translation"][i] - truth["translation"][i]) * 1e3)
            row["joint_rmse_deg"] = _finite_or_none(joint_rmse_deg(state["angles"][i], truth["angles"][i]))
        rows.append(row)
    return rows


class _TruthMatcher:
    """Join ground-truth frames to multi-view frames by time (nearest within the grouping tolerance)."""

    def __init__(self, frames: Iterator[Any], tolerance_ns: int) -> None:
        self._iterator = frames
        self._tolerance = tolerance_ns
        self._pending: list = []

    def match(self, times_ns: np.ndarray) -> dict[str, np.ndarray]:
        n = len(times_ns)
        out = {"matched": np.zeros(n, bool), "keypoints": np.full((n, 21, 3), np.nan),
               "rotation": np.full((n, 3, 3), np.nan), "translation": np.full((n, 3), np.nan),
               "angles": np.full((n, 20), np.nan)}
        for i, t in enumerate(times_ns.tolist()):
            while len(self._pending) < 3:
                item = next(self._iterator, None)
                if item is None:
                    break
                self._pending.append(item)
            while self._pending and self._pending[0].timestamp_ns < t - self._tolerance:
                self._pending.pop(0)
            if self._pending and abs(self._pending[0].timestamp_ns - t) <= self._tolerance:
                truth = self._pending.pop(0)
                out["matched"][i] = True
                out["keypoints"][i], out["rotation"][i] = truth.keypoints3d, truth.palm_rotation
                out["translation"][i], out["angles"][i] = truth.palm_translation, truth.joints
        return out


def frame_source(pipeline: Pipeline) -> str:
    """"images" when the pipeline's 2D keypoints come from a detector reading images, else "keypoints"."""
    config = pipeline.stage("keypoints2d")
    return "images" if STAGE_CLASSES[(config.slot, config.method)].reads_images else "keypoints"


def default_pipeline_path(input_path: str | Path) -> Path:
    """The pipeline for an input when none is given: a ROS 2 bag or a session of images only runs the detector."""
    from mvcap.ros2 import is_ros2_bag

    if is_ros2_bag(input_path):
        return VIDEO_PIPELINE
    session = Session.open(input_path)
    return VIDEO_PIPELINE if session.has_images and not session.has_keypoints else DEFAULT_PIPELINE


def check_session(session: Session, pipeline: Pipeline) -> Rig:
    """The rig to use, or one clear error for sessions that cannot be processed."""
    if session.rig is None:
        raise SessionError(f"{session.path}: no calibration in the session; pass --calib CALIB.yaml")
    images = frame_source(pipeline) == "images"
    for camera in session.cameras:
        topic = image_topic(camera) if images else keypoints_topic(camera)
        if session.message_count(topic) == 0:
            what = "images" if images else "2D keypoints"
            hint = "" if images or session.has_keypoints or not session.has_images else (
                f" (it has images: run the hand detector with --pipeline pipelines/{VIDEO_PIPELINE.name})")
            raise SessionError(f"{session.path}: camera {camera!r} has no {what} ({topic}){hint}")
    return session.rig


def process_session(
    session_path: str | Path,
    run_dir: str | Path | None = None,
    pipeline: Pipeline | None = None,
    calib: Rig | None = None,
    force: bool = False,
    show_progress: bool = True,
    camera_topics: Mapping[str, str] | None = None,
) -> RunSummary:
    """Run a pipeline over one session (or ROS 2 bag) and write its run folder.

    Parameters
    ----------
    session_path : path
        The recorded session (.mcap), or a ROS 2 bag recorded with the MCAP storage plugin (its images are
        streamed into a temporary session first, see :func:`mvcap.ros2.convert_ros2_bag`).
    run_dir : path, optional
        Output folder (default ``runs/<session-name>``), written atomically.
    pipeline : Pipeline, optional
        Default: ``pipelines/hand_multicam.yaml``, or ``pipelines/hand_video.yaml`` (the hand detector) for a
        session of images without 2D keypoints.
    calib : Rig, optional
        Calibration overriding the session's (for a bag: the rig giving the extrinsics).
    force : bool
        Re-run even when the folder holds an up-to-date run of the same input, pipeline and version.
    camera_topics : mapping of str to str, optional
        For a ROS 2 bag: camera name -> image topic, over the pipeline's own ``camera_topics`` (default: the
        rule of docs/ros2.md).
    """
    from mvcap.ros2 import convert_ros2_bag, is_ros2_bag

    session_path = Path(session_path)
    run_dir = Path(run_dir) if run_dir is not None else default_run_dir(session_path)
    input_hash = file_sha256(session_path) if session_path.is_file() else _folder_sha256(session_path)
    if not is_ros2_bag(session_path):
        return _process(session_path, session_path, input_hash, run_dir, pipeline, calib, force)
    if not force and pipeline is not None and run_is_up_to_date(run_dir, input_hash, pipeline):
        return RunSummary(str(session_path), run_dir, skipped=True)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    converted = run_dir.parent / f".{run_dir.name}.bag-{os.getpid()}.mcap"
    try:
        log.info("%s: ROS 2 bag: streaming its images into a temporary session", session_path)
        pipeline = pipeline or load_pipeline(default_pipeline_path(session_path))
        topics = dict(pipeline.camera_topics) | dict(camera_topics or {})
        convert_ros2_bag(session_path, converted, topics or None, rig=calib)
        return _process(converted, session_path, input_hash, run_dir, pipeline, None, True)
    finally:
        converted.unlink(missing_ok=True)


def _folder_sha256(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode() + b"\0" + file_sha256(path).encode())
    return digest.hexdigest()


def _process(session_path: Path, label: Path, input_hash: str, run_dir: Path, pipeline: Pipeline | None,
             calib: Rig | None, force: bool) -> RunSummary:
    session = Session.open(session_path, calib=calib)
    pipeline = pipeline or load_pipeline(default_pipeline_path(session_path))
    rig = check_session(session, pipeline)
    summary = RunSummary(str(label), run_dir)
    if not force and run_is_up_to_date(run_dir, input_hash, pipeline):
        summary.skipped = True
        return summary
    temporary = temporary_run_dir(run_dir)
    try:
        with log_to_file(temporary / "run.log"):
            context = StageContext(rig=rig, seed=pipeline.seed, run_dir=temporary, truth_available=session.has_truth)
            stages = build_stages(pipeline, context)
            source = session_input(session, pipeline, input_hash)
            source.label = str(label)
            execute(source, rig, pipeline, stages, context, summary)
        replace_dir(temporary, run_dir)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    return summary


def temporary_run_dir(run_dir: Path) -> Path:
    try:
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        temporary = run_dir.parent / f".{run_dir.name}.tmp-{os.getpid()}"
        shutil.rmtree(temporary, ignore_errors=True)
        temporary.mkdir()
    except OSError as exc:
        raise MvcapError(f"{run_dir}: cannot create the run folder ({exc.strerror or exc})") from exc
    return temporary


def replace_dir(temporary: Path, run_dir: Path) -> None:
    if run_dir.exists():
        old = run_dir.parent / f".{run_dir.name}.old-{os.getpid()}"
        os.replace(run_dir, old)
        os.replace(temporary, run_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(temporary, run_dir)


@dataclass
class RunInput:
    """Where a run's stage inputs come from: a session, or the recorded topics of an earlier run (replay)."""

    label: str  # the input file, for logs and the manifest
    input_sha256: str
    batches: Any  # () -> iterator of dict[topic, Batch]: stage inputs per batch of frames
    passthrough: Any  # () -> iterator of raw (schema, channel, message) records copied into run.mcap
    truth: Any  # () -> iterator of TruthFrame, or None
    tolerance_ns: int
    n_frames_hint: int
    start_ns: int
    metadata: dict[str, dict[str, str]]
    recorded: dict[str, Batch] = field(default_factory=dict)  # whole-run topics known up front (hand model)


def session_input(session: Session, pipeline: Pipeline, input_hash: str) -> RunInput:
    tolerance_ms = next((s.params.get("tolerance_ms") for s in pipeline.stages if s.slot == "sync"), None)
    source = frame_source(pipeline)
    image_and_truth = [c.topic for c in session.channels()
                       if c.topic.startswith("/truth/") or c.topic.endswith("/image")]
    return RunInput(
        label=str(session.path),
        input_sha256=input_hash,
        batches=lambda: ({SESSION: b} for b in _session_batches(session, tolerance_ms, BATCH_FRAMES, source)),
        passthrough=lambda: session.reader.iter_raw(image_and_truth),
        truth=session.iter_truth if session.has_truth else None,
        tolerance_ns=session.default_tolerance_ns(),
        n_frames_hint=session.message_count((image_topic if source == "images" else keypoints_topic)(
            session.cameras[0])),
        start_ns=next(iter(session.reader.time_range() or (0, 0))),
        metadata={f"session/{name}": record for name, record in session.metadata.items()},
    )


def execute(source: RunInput, rig: Rig, pipeline: Pipeline, stages: Sequence[Stage], context: StageContext,
            summary: RunSummary, extra_metadata: Mapping[str, str] | None = None) -> None:
    """Run ``stages`` over ``source`` and write run.mcap, hand.csv and manifest.yaml into ``context.run_dir``."""
    out = context.run_dir
    assert out is not None
    started = time.perf_counter()
    log.info("mvcap %s: pipeline %s on %s (%d cameras)", __version__, pipeline.name, source.label, len(rig))
    timings = {stage.slot: 0.0 for stage in stages}
    n_batches = -(-source.n_frames_hint // BATCH_FRAMES)

    def run_stages(inputs: dict[str, Batch], upto: Sequence[Stage]) -> dict[str, Batch]:
        outputs = dict(source.recorded) | inputs
        for stage in upto:
            begin = time.perf_counter()
            outputs |= stage.process(outputs)
            timings[stage.slot] += time.perf_counter() - begin
        return outputs

    wide = [i for i, stage in enumerate(stages) if stage.session_wide]
    if wide:
        first = wide[0]
        log.info("first pass: measuring the subject's hand over the whole session")
        for inputs in progress(source.batches(), total=n_batches, description="first pass"):
            stages[first].accumulate(run_stages(inputs, stages[:first]))  # type: ignore[attr-defined]

    writer = RunWriter(out / "run.mcap", rig, source.start_ns)
    writer.mcap.add_metadata("mvcap.run", {
        "mvcap_version": __version__, "pipeline": pipeline.name, "pipeline_yaml": pipeline.to_yaml(),
        "config_hash": pipeline.config_hash, "input": source.label, "input_sha256": source.input_sha256,
        "seed": str(pipeline.seed), "cameras": json.dumps(rig.names),
        "rig_yaml": yaml.safe_dump(rig_to_dict(rig), sort_keys=False), **(extra_metadata or {}),
    })
    for name, record in source.metadata.items():
        writer.mcap.add_metadata(name, record)
    passthrough = source.passthrough()
    pending_raw = next(passthrough, None)
    truth = _TruthMatcher(source.truth() if source.truth else iter(()), source.tolerance_ns)
    logged = _logged_topics(stages)
    interrupted = False
    try:
        with _Interrupt() as interrupt:
            for inputs in progress(source.batches(), total=n_batches, description="process"):
                outputs = run_stages(inputs, stages)
                end_ns = _batch_end_ns(inputs)
                while pending_raw is not None and pending_raw[2].log_time <= end_ns:
                    writer.raw(*pending_raw)
                    pending_raw = next(passthrough, None)
                for spec in logged:
                    if spec.topic in outputs and spec.topic not in source.recorded:
                        writer.topic(spec, outputs[spec.topic])
                if STATE.topic in outputs:
                    matched = truth.match(outputs[STATE.topic]["timestamp_ns"])
                    has_truth = bool(matched["matched"].any())
                    writer.visualisation(outputs, matched["keypoints"] if has_truth else None)
                    writer.metrics(metric_rows(rig, outputs, matched if has_truth else None))
                    summary.frames_solved += int(outputs[STATE.topic]["solved"].sum())
                summary.frames_total += len(next(iter(inputs.values()))["frame"])
                if interrupt.requested:
                    interrupted = True
                    break
        if not interrupted:
            while pending_raw is not None:
                writer.raw(*pending_raw)
                pending_raw = next(passthrough, None)
    except KeyboardInterrupt:
        interrupted = True
    for stage in stages:
        stage.finish()
    writer.mcap.close()
    from mvcap.viz import save_foxglove_layout

    save_foxglove_layout(out / "layout.json", rig.names)
    summary.interrupted = interrupted
    summary.wall_time_s = time.perf_counter() - started
    summary.stage_time_s = {slot: round(seconds, 3) for slot, seconds in timings.items()}
    summary.stage_summaries = {stage.slot: stage.summary() for stage in stages if stage.summary()}
    for slot, seconds in timings.items():
        log.info("stage %-12s %8.3f s  %s", slot, seconds, summary.stage_summaries.get(slot, ""))
    unsolved = summary.frames_total - summary.frames_solved
    log.info("%d/%d frames solved%s", summary.frames_solved, summary.frames_total,
             f" ({unsolved} unsolved: reasons above)" if unsolved else "")
    if interrupted:
        log.warning("interrupted after %d frames: run.mcap is closed and valid and holds those frames",
                    summary.frames_total)
    _write_manifest(out, source, rig, pipeline, summary, extra_metadata)


def _batch_end_ns(inputs: Mapping[str, Batch]) -> int:
    if SESSION in inputs:
        return int(inputs[SESSION]["camera_times_ns"].max())
    return max(int(batch["timestamp_ns"].max()) for batch in inputs.values())


def _logged_topics(stages: Sequence[Stage]) -> list[TopicSpec]:
    seen: dict[str, TopicSpec] = {}
    for stage in stages:
        for spec in stage.writes:
            seen.setdefault(spec.topic, spec)
    return list(seen.values())


def _write_manifest(out: Path, source: RunInput, rig: Rig, pipeline: Pipeline, summary: RunSummary,
                    extra: Mapping[str, str] | None) -> None:
    import cv2
    import scipy

    manifest = {
        "mvcap_version": __version__,
        "versions": {"numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__},
        "input": source.label,
        "input_sha256": source.input_sha256,
        **dict(extra or {}),
        "pipeline": pipeline.to_dict(),
        "config_hash": pipeline.config_hash,
        "seed": pipeline.seed,
        "cameras": rig.names,
        "frames_total": summary.frames_total,
        "frames_solved": summary.frames_solved,
        "interrupted": summary.interrupted,
        "wall_time_s": round(summary.wall_time_s, 3),
        "stage_wall_time_s": summary.stage_time_s,
        "stage_summaries": summary.stage_summaries,
        "outputs": ["run.mcap", "hand.csv", "layout.json", "run.log", "manifest.yaml"],
    }
    (out / "manifest.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False), encoding="utf-8")
