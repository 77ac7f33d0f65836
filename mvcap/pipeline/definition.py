"""Pipeline definitions: ``pipelines/*.yaml`` into a :class:`Pipeline`, ``--set`` overrides, the stages built.

A definition names a method per slot with its parameters, and a seed; ``config_hash`` identifies it in a run's
manifest, so a run is up to date only for the same definition (docs/run-format.md).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mvcap.errors import MvcapError, shorten
from mvcap.files import parse_yaml, read_yaml
from mvcap.formats.session import Session
from mvcap.pipeline.stages import (
    SESSION,
    SLOTS,
    STAGE_CLASSES,
    ParameterError,
    Stage,
    StageContext,
    check_params,
)

__all__ = [
    "DEFAULT_PIPELINE",
    "PIPELINES_DIR",
    "VIDEO_PIPELINE",
    "Pipeline",
    "PipelineError",
    "StageConfig",
    "build_stages",
    "default_pipeline_path",
    "frame_source",
    "load_pipeline",
    "pipeline_from_dict",
    "validate",
    "with_overrides",
]

def _shipped_pipelines_dir() -> Path:
    """The folder of the shipped pipeline definitions.

    The checkout's ``pipelines/`` is the source; the wheel installs it as the package ``mvcap.default_pipelines``
    (``package-dir`` in pyproject.toml), which an editable install maps back to the checkout. A source tree on
    ``PYTHONPATH`` without an install has only the folder.
    """
    spec = importlib.util.find_spec("mvcap.default_pipelines")
    if spec is not None and spec.submodule_search_locations:
        return Path(next(iter(spec.submodule_search_locations)))
    return Path(__file__).resolve().parents[2] / "pipelines"


#: The shipped pipelines: the default, and the one with the hand detector (for sessions of images only).
PIPELINES_DIR = _shipped_pipelines_dir()
DEFAULT_PIPELINE = PIPELINES_DIR / "hand_multicam.yaml"
VIDEO_PIPELINE = PIPELINES_DIR / "hand_video.yaml"


class PipelineError(MvcapError):
    """The pipeline definition, an override or a stage parameter is invalid."""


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


#: The seed feeds numpy's SeedSequence (non-negative) and the GA's 64-bit generator; int64 keeps it in every array.
MAX_SEED = 2**63 - 1
#: A pipeline's name is one line of the run log and the manifest; its description a paragraph.
MAX_NAME_CHARS, MAX_DESCRIPTION_CHARS = 200, 10_000


def _one_line_text(document: dict, key: str, default: str, limit: int, source: str) -> str:
    value = document.get(key, default)
    if not isinstance(value, str | int | float | None) or isinstance(value, bool) or len(str(value)) > limit \
            or (key == "name" and ("\n" in str(value) or "\0" in str(value))):
        lines = "one line of " if key == "name" else ""
        raise PipelineError(f"{source}: {key} must be {lines}text of at most {limit} characters, "
                            f"got {shorten(value)}")
    return str(value)  # (a YAML null was always read as "None": kept, so no definition's config hash changes)


def pipeline_from_dict(document: object, source: str) -> Pipeline:
    """Validate a pipeline definition (a parsed YAML mapping): every field, every stage and every parameter.

    The one check for a user's pipeline YAML, ``--set`` overrides and the recorded pipeline of a received run
    (``mvcap replay``): stage parameters against their declarations
    (:func:`~mvcap.pipeline.stages.params.check_params`), so e.g. a file name can never lead out of the run.
    """
    if not isinstance(document, dict) or not isinstance(document.get("stages"), list):
        raise PipelineError(f"{source}: expected a mapping with a 'stages' list")
    unknown = sorted(str(key) for key in set(document) - {"name", "description", "seed", "stages", "camera_topics"})
    if unknown:
        raise PipelineError(f"{source}: unknown key {shorten(', '.join(unknown), repr_=False)}")
    seed = document.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise PipelineError(f"{source}: seed must be an integer in [0, 2^63 - 1], got {shorten(seed)}")
    stages = []
    for entry in document["stages"]:
        if not isinstance(entry, dict) or "stage" not in entry:
            raise PipelineError(f"{source}: each stage needs 'stage' (and optionally 'method', 'params'): "
                                f"{shorten(entry)}")
        extra = sorted(str(key) for key in set(entry) - {"stage", "method", "params"})
        if extra:
            raise PipelineError(f"{source}: stage {shorten(entry['stage'])} has unknown key "
                                f"{shorten(', '.join(extra), repr_=False)}")
        slot = entry["stage"]
        methods = sorted(m for s, m in STAGE_CLASSES if s == slot)
        if not isinstance(slot, str) or not methods:
            raise PipelineError(f"{source}: unknown stage {shorten(slot)} (stages: {', '.join(SLOTS)})")
        method = entry.get("method", methods[0])
        if not isinstance(method, str) or (slot, method) not in STAGE_CLASSES:
            raise PipelineError(f"{source}: stage {slot!r} has no method {shorten(method)} "
                                f"(methods: {', '.join(methods)})")
        if any(config.slot == slot for config in stages):  # here, not after: a list of 10^6 entries stops at once
            raise PipelineError(f"{source}: a stage appears twice: {[*(c.slot for c in stages), slot]}")
        params = entry.get("params") or {}
        if not isinstance(params, dict):
            raise PipelineError(f"{source}: params of stage {slot!r} must be a mapping")
        try:
            # Stored with every default filled in, so the manifest and the config hash say exactly what ran.
            checked = check_params(STAGE_CLASSES[(slot, method)], params)
        except ParameterError as exc:
            raise PipelineError(f"{source}: {exc}") from exc
        stages.append(StageConfig(slot, method, checked))
    from mvcap.formats.ros2 import parse_camera_topics

    try:
        camera_topics = parse_camera_topics(document.get("camera_topics") or {}, f"{source}: camera_topics")
    except MvcapError as exc:
        raise PipelineError(str(exc)) from exc
    name = _one_line_text(document, "name", Path(source).stem, MAX_NAME_CHARS, source)
    description = _one_line_text(document, "description", "", MAX_DESCRIPTION_CHARS, source)
    pipeline = Pipeline(name, seed, tuple(stages), description, camera_topics)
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
        quoted = shorten(assignment)
        if sep and slot == "seed" and not dot:
            try:
                document["seed"] = int(raw)
            except ValueError as exc:
                raise PipelineError(f"{source} {quoted}: seed must be an integer") from exc
            continue
        if not sep or not dot or not name:
            raise PipelineError(f"{source} {quoted}: expected stage.param=value (or seed=N)")
        entries = [e for e in document["stages"] if e["stage"] == slot]
        if not entries:
            raise PipelineError(f"{source} {quoted}: the pipeline has no stage {shorten(slot)} "
                                f"(stages: {', '.join(e['stage'] for e in document['stages'])})")
        try:
            value = parse_yaml(raw, f"{source} {quoted}")
        except MvcapError as exc:
            raise PipelineError(f"{source} {quoted}: cannot parse the value") from exc
        if name == "method":
            entries[0]["method"] = value
            known = STAGE_CLASSES.get((slot, value)) if isinstance(value, str) else None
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
    for position, config in enumerate(pipeline.stages):
        needed = STAGE_CLASSES[(config.slot, config.method)].operators
        missing = [slot for slot in needed if slot not in slots[:position]]
        if missing:
            raise PipelineError(f"{source}: stage {config.slot!r} needs {' and '.join(map(repr, missing))} "
                                f"stage{'s' if len(missing) > 1 else ''} before it")


def build_stages(pipeline: Pipeline, context: StageContext) -> list[Stage]:
    stages: dict[str, Stage] = {}
    for config in pipeline.stages:
        cls = STAGE_CLASSES[(config.slot, config.method)]
        try:
            stage = cls(config.params, context, {slot: stages[slot] for slot in cls.operators})
        except ParameterError as exc:
            raise PipelineError(str(exc)) from exc
        stages[config.slot] = stage
    return list(stages.values())


def frame_source(pipeline: Pipeline) -> str:
    """"images" when the pipeline's 2D keypoints come from a detector reading images, else "keypoints"."""
    config = pipeline.stage("keypoints2d")
    return "images" if STAGE_CLASSES[(config.slot, config.method)].reads_images else "keypoints"


def default_pipeline_path(input_path: str | Path) -> Path:
    """The pipeline for an input when none is given: a ROS 2 bag or a session of images only runs the detector."""
    from mvcap.formats.ros2 import is_ros2_bag

    if is_ros2_bag(input_path):
        return VIDEO_PIPELINE
    session = Session.open(input_path)
    return VIDEO_PIPELINE if session.has_images and not session.has_keypoints else DEFAULT_PIPELINE


