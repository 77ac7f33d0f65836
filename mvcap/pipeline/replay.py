"""Replay: re-run one stage (and the stages after it) from the inputs recorded in a run, without the session.

``run.mcap`` holds every stage's outputs as typed JSON messages (:mod:`mvcap.pipeline.topics`), the pipeline
definition and the exact rig in its ``mvcap.run`` metadata. Replaying stage S builds the pipeline
again (with any ``--set`` overrides), feeds the recorded topics the re-run stages read, and writes a
new run folder in which the topics of the stages before S are copied byte for byte. With unchanged
parameters the re-run stages reproduce their recorded messages exactly (floats are stored in their
shortest round-trip form, and every stage is deterministic).

``pose`` and ``ik`` are operators of ``solve``: replaying either re-runs ``solve`` with them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from mvcap.errors import MvcapError
from mvcap.files import parse_yaml
from mvcap.formats.mcap_io import McapReader
from mvcap.formats.rig_io import rig_from_dict
from mvcap.formats.session import Session
from mvcap.geometry.camera import CalibrationError
from mvcap.outputs import check_outputs, discard_dir
from mvcap.pipeline.definition import Pipeline, PipelineError, pipeline_from_dict, with_overrides
from mvcap.pipeline.runner import (
    BATCH_FRAMES,
    RunInput,
    RunSummary,
    build_stages,
    execute,
    file_sha256,
    replace_dir,
    temporary_run_dir,
)
from mvcap.pipeline.stages import SESSION, STAGE_CLASSES, TOPICS, Stage, StageContext
from mvcap.pipeline.topics import Batch
from mvcap.progress import log_to_file

__all__ = ["read_run_topic", "replay_run"]

log = logging.getLogger("mvcap.pipeline.replay")


def read_run_topic(reader: McapReader, topic: str, n_cameras: int) -> Batch:
    """Every message of a run's stage topic as one batch (arrays with a leading frame axis, null -> NaN).

    ``n_cameras`` is the run's camera count (its ``cameras`` metadata); the inverse of the runner's logging.
    """
    return TOPICS[topic].batch([m for _, _, m in reader.iter_messages([topic])], n_cameras, str(reader.path))


def _stages_to_run(pipeline: Pipeline, stage: str, only: bool) -> list[str]:
    """The slots a replay of ``stage`` re-runs: it and every later one, or (``only``) it with its composition.

    A stage that composes operators (solve: pose and ik) runs with them, and an operator runs inside the stage
    composing it, so ``--only`` on any of them re-runs the whole composition.
    """
    slots = [s.slot for s in pipeline.stages]
    if not only:
        return slots[slots.index(stage):]
    composed = {s.slot: set(STAGE_CLASSES[(s.slot, s.method)].operators) for s in pipeline.stages}
    group = {stage} | composed[stage] | {slot for slot, parts in composed.items() if stage in parts}
    group |= {part for slot in group for part in composed[slot]}
    return [s for s in slots if s in group]


def _recorded_batches(
    reader: McapReader, topics: Sequence[str], n_cameras: int, source: str, size: int
) -> Iterator[dict[str, Batch]]:
    """Recorded per-frame topics grouped into batches of frames (messages of one frame share a frame number)."""
    if not topics:
        return
    specs = {topic: TOPICS[topic] for topic in topics}
    frames: dict[int, dict[str, dict]] = {}
    order: list[int] = []

    def flush(count: int) -> dict[str, Batch]:
        chosen, rest = order[:count], order[count:]
        batch = {t: spec.batch([frames[f][t] for f in chosen], n_cameras, source) for t, spec in specs.items()}
        for f in chosen:
            del frames[f]
        order[:] = rest
        return batch

    for topic, _, message in reader.iter_messages(list(topics)):
        frame = message.get("frame") if isinstance(message, dict) else None
        if not isinstance(frame, int):
            raise MvcapError(f"{source}: a message on {topic} has no frame number")
        if frame not in frames:
            frames[frame] = {}
            order.append(frame)
        frames[frame][topic] = message
        complete = [f for f in order if len(frames[f]) == len(specs)]
        if len(complete) >= 2 * size and complete[:size] == order[:size]:
            yield flush(size)
    incomplete = [f for f in order if len(frames[f]) != len(specs)]
    if incomplete:
        raise MvcapError(f"{source}: frames {incomplete[:5]} lack messages on some of {', '.join(topics)}")
    while order:
        yield flush(min(size, len(order)))


def replay_run(
    run_mcap: str | Path,
    stage: str,
    overrides: Iterable[str] = (),
    run_dir: str | Path | None = None,
    only: bool = False,
    show_progress: bool = True,
    batch_frames: int = BATCH_FRAMES,
    force: bool = False,
) -> RunSummary:
    """Re-run ``stage`` (and, unless ``only``, every later stage) from a run's recorded inputs.

    Parameters
    ----------
    run_mcap : path
        ``run.mcap`` of an earlier run.
    stage : str
        The slot to re-run, e.g. ``"ik"``.
    overrides : iterable of str
        ``stage.param=value`` assignments applied to the recorded pipeline.
    run_dir : path, optional
        Output folder; default: ``<run folder>-replay-<stage>`` beside the original.
    only : bool
        Re-run that stage alone (``solve`` with its operators for pose/ik/solve).
    batch_frames : int
        Frames per batch (as in :func:`~mvcap.pipeline.runner.process_session`).
    force : bool
        Replace a ``run_dir`` that is not a run folder (:func:`mvcap.outputs.check_outputs`; never the input).
    """
    run_mcap = Path(run_mcap)
    if run_dir is not None:  # checked before any reading; the default is checked once the stage is known
        check_outputs([(Path(run_dir), "run")], [run_mcap], force)
    reader = McapReader(run_mcap)
    metadata = reader.metadata().get("mvcap.run")
    if metadata is None or "pipeline_yaml" not in metadata or "rig_yaml" not in metadata:
        raise MvcapError(f"{run_mcap}: not an mvcap run (no mvcap.run metadata with the pipeline and rig)")
    try:
        # The same bounded parser as for a user's files: a received run may hold an alias bomb.
        rig_source, pipeline_source = f"{run_mcap} (recorded rig)", f"{run_mcap} (recorded pipeline)"
        rig = rig_from_dict(parse_yaml(metadata["rig_yaml"], rig_source, CalibrationError), source=rig_source)
        pipeline = pipeline_from_dict(parse_yaml(metadata["pipeline_yaml"], pipeline_source, PipelineError),
                                      pipeline_source)
    except CalibrationError as exc:
        raise MvcapError(f"{run_mcap}: recorded metadata is unreadable ({exc})") from exc
    pipeline = with_overrides(pipeline, overrides)
    slots = [s.slot for s in pipeline.stages]
    if stage not in slots:
        raise PipelineError(f"{run_mcap}: the run's pipeline has no stage {stage!r} (stages: {', '.join(slots)})")
    rerun = _stages_to_run(pipeline, stage, only)
    run_dir = Path(run_dir) if run_dir is not None else run_mcap.parent.with_name(
        f"{run_mcap.parent.name}-replay-{stage}")
    check_outputs([(run_dir, "run")], [run_mcap], force)
    temporary = temporary_run_dir(run_dir)
    summary = RunSummary(str(run_mcap), run_dir)
    try:
        with log_to_file(temporary / "run.log"):
            context = StageContext(rig=rig, seed=pipeline.seed, run_dir=temporary)
            stages = [s for s in build_stages(pipeline, context) if s.slot in rerun]
            source = _recorded_input(reader, run_mcap, stages, len(rig), batch_frames)
            log.info("replay of %s: re-running %s", run_mcap, ", ".join(rerun))
            execute(source, rig, pipeline, stages, context, summary,
                    extra_metadata={"replay_of": str(run_mcap), "replayed_stages": ",".join(rerun)})
        replace_dir(temporary, run_dir)
    except BaseException:
        discard_dir(temporary)
        raise
    return summary


def _recorded_input(reader: McapReader, run_mcap: Path, stages: Sequence[Stage], n_cameras: int, batch_frames: int
                    ) -> RunInput:
    produced = {spec.topic for stage in stages for spec in stage.writes}
    needed = sorted({topic for stage in stages for topic in stage.reads} - produced)
    if SESSION in needed:
        needing = [s.slot for s in stages if SESSION in s.reads]
        raise PipelineError(f"{run_mcap}: stage {', '.join(needing)} reads the original session, which a run does "
                            "not hold; run `mvcap process` on the session instead")
    available = {channel.topic for channel in reader.channels()}
    missing = [topic for topic in needed if topic not in available]
    if missing:
        raise MvcapError(f"{run_mcap}: the run holds no {', '.join(missing)} to replay from")
    whole_run = [t for t in needed if t == "/hand_model/model"]
    per_frame = [t for t in needed if t not in whole_run]
    if "/sync/frames" in available and "/sync/frames" not in produced and "/sync/frames" not in per_frame:
        per_frame.append("/sync/frames")  # per-camera capture times, for the image annotations
    recorded = {topic: read_run_topic(reader, topic, n_cameras) for topic in whole_run}
    # Copied unchanged: images, ground truth, and every stage topic no re-run stage writes.
    copied = [t for t in available if t.startswith("/truth/") or t.endswith("/image")
              or (t in TOPICS and t not in produced)]
    session = Session.open(run_mcap)
    time_range = reader.time_range() or (0, 0)
    counts = {c.topic: c.message_count for c in reader.channels()}
    return RunInput(
        label=str(run_mcap),
        input_sha256=file_sha256(run_mcap),
        batches=lambda: _recorded_batches(reader, per_frame, n_cameras, str(run_mcap), batch_frames),
        passthrough=lambda: reader.iter_raw(copied),
        truth=session.iter_truth if session.has_truth else None,
        tolerance_ns=_tolerance(reader),
        n_frames_hint=max((counts.get(t, 0) for t in per_frame), default=0),
        start_ns=int(time_range[0]),
        metadata={name: record for name, record in reader.metadata().items() if name.startswith("session/")},
        recorded=recorded,
        batch_frames=batch_frames,
    )


def _tolerance(reader: McapReader) -> int:
    """Half the median interval of the recorded frames (the truth join's tolerance)."""
    import numpy as np

    times = reader.log_times(["/sync/frames"]).get("/sync/frames")
    if times is None or len(times) < 2:
        return 16_666_666
    return int(np.median(np.diff(np.sort(times))) // 2)
