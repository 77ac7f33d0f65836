"""The stage base class, the context stages share, and parameter checking."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from mvcap.geometry.camera import Rig
from mvcap.hand.model import (
    HandModel,
)
from mvcap.pipeline.topics import Batch, TopicSpec

__all__ = [
    "SESSION",
    "OperatorStage",
    "ParameterError",
    "Stage",
    "StageContext",
    "check_params",
]

SESSION = "session"  # pseudo-topic: the recorded session itself (multi-view frames of 2D keypoints)


class ParameterError(ValueError):
    """A stage parameter has the wrong type or value (the pipeline turns it into an MvcapError)."""


@dataclass
class StageContext:
    """What stages share during a run: the rig, the hand model once known, the seed, the run folder."""

    rig: Rig
    seed: int = 0
    run_dir: Path | None = None
    hand: HandModel | None = None
    truth_available: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def cameras(self) -> list[str]:
        return self.rig.names


class Stage:
    """A pipeline stage: declared topics and parameters, and a batch-in, batch-out ``process``."""

    slot: ClassVar[str]
    method: ClassVar[str]
    defaults: ClassVar[dict[str, Any]] = {}
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[TopicSpec, ...]] = ()
    session_wide: ClassVar[bool] = False  # needs every frame's input before its output (a first pass)
    reads_images: ClassVar[bool] = False  # takes the session's images (frames grouped from /<cam>/image)

    def __init__(self, params: Mapping[str, Any], context: StageContext) -> None:
        self.params = check_params(type(self), params)
        self.context = context

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        raise NotImplementedError

    def finish(self) -> None:
        """Called once after the last batch (flush files)."""

    def summary(self) -> dict[str, Any]:
        """Figures about the run so far, for run.log and manifest.yaml."""
        return {}


def check_params(stage: type[Stage], params: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(params) - set(stage.defaults))
    if unknown:
        known = ", ".join(sorted(stage.defaults)) or "none"
        raise ParameterError(f"{stage.slot} ({stage.method}) has no parameter {', '.join(unknown)} (known: {known})")
    checked = dict(stage.defaults)
    for name, value in params.items():
        default = stage.defaults[name]
        if isinstance(default, float) and isinstance(value, str):
            # YAML 1.1 (PyYAML) reads 1e-5 as a string: accept any float literal for float parameters.
            try:
                value = float(value)
            except ValueError:
                pass
        if default is not None and value is not None:
            expected = (int, float) if isinstance(default, float) else type(default)
            if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, expected):
                raise ParameterError(
                    f"{stage.slot}.{name} must be {type(default).__name__}, got {value!r}")
            value = float(value) if isinstance(default, float) else value
        checked[name] = value
    return checked


def _frame_header(batch: Batch) -> Batch:
    return {"frame": batch["frame"], "timestamp_ns": batch["timestamp_ns"]}


class OperatorStage(Stage):
    """A stage that ``solve`` calls per frame and iteration; the runner logs its results under its slot."""

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        return {}  # its work happens inside solve


