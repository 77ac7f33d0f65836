"""The pipeline: its definition (YAML), stages (one module per slot), the runner, run folders, replay and diff.

- :mod:`~mvcap.pipeline.definition`: :class:`~mvcap.pipeline.definition.Pipeline` from ``pipelines/*.yaml``
  and ``--set`` overrides; building the stages.
- :mod:`~mvcap.pipeline.topics`: :class:`~mvcap.pipeline.topics.TopicSpec`, one declaration per stage topic
  giving its JSON schema, its messages and their inverse.
- :mod:`~mvcap.pipeline.stages`: the stage classes, one module per slot, and their registry.
- :mod:`~mvcap.pipeline.runner`: :func:`~mvcap.pipeline.runner.process_session`: batches of frames through the
  stages, every output logged (the stages never touch MCAP).
- :mod:`~mvcap.pipeline.writer`, :mod:`~mvcap.pipeline.metrics`, :mod:`~mvcap.pipeline.run_folder`: run.mcap,
  per-frame metrics, the run folder (hashes, up-to-date check, atomic replacement).
- :mod:`~mvcap.pipeline.replay`, :mod:`~mvcap.pipeline.diff`: re-running stages from a run, comparing runs.

May import every layer below it (formats, geometry, hand, detection, viz); only the CLI imports it.
"""

from mvcap.pipeline.definition import Pipeline, PipelineError, load_pipeline, with_overrides
from mvcap.pipeline.runner import RunSummary, process_session

__all__ = ["Pipeline", "PipelineError", "RunSummary", "load_pipeline", "process_session", "with_overrides"]
