"""Slot ``export``: the solution as ``hand.csv`` in the run folder."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mvcap.geometry.camera import Rig
from mvcap.hand.model import (
    JOINT_NAMES,
    KEYPOINT_NAMES,
)
from mvcap.pipeline.stages.base import Stage, StageContext
from mvcap.pipeline.stages.keypoints2d import DETECTIONS
from mvcap.pipeline.stages.solve import STATE
from mvcap.pipeline.topics import Batch

__all__ = [
    "CsvExportStage",
    "csv_header",
    "reprojection_rms",
]


def csv_header() -> list[str]:
    columns = ["frame", "timestamp_ns", "palm_qx", "palm_qy", "palm_qz", "palm_qw", "palm_tx", "palm_ty", "palm_tz"]
    columns += [f"{name}_deg" for name in JOINT_NAMES]
    columns += [f"{name}_{axis}" for name in KEYPOINT_NAMES for axis in "xyz"]
    return [*columns, "reproj_err_px", "n_inliers"]


class CsvExportStage(Stage):
    """``hand.csv``: one row per frame (empty cells where the frame was not solved)."""

    slot, method = "export", "csv"
    defaults: ClassVar[dict[str, Any]] = {"filename": "hand.csv"}
    reads = (STATE.topic, DETECTIONS.topic)
    writes = ()

    def __init__(self, params: Mapping[str, Any], context: StageContext,
                 operators: Mapping[str, Stage] | None = None) -> None:
        super().__init__(params, context, operators)
        self._buffer = io.StringIO()
        self._writer = csv.writer(self._buffer, lineterminator="\n")
        self._writer.writerow(csv_header())
        self._file: io.TextIOBase | None = None

    @property
    def path(self) -> Path:
        assert self.context.run_dir is not None
        return self.context.run_dir / self.params["filename"]

    def process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        state = inputs[STATE.topic]
        errors = reprojection_rms(self.context.rig, state["keypoints"], inputs[DETECTIONS.topic]["points"])
        for i, frame in enumerate(state["frame"]):
            row: list[object] = [int(frame), int(state["timestamp_ns"][i])]
            if state["solved"][i]:
                numbers = np.concatenate([state["rotation"][i], state["translation"][i],
                                          np.rad2deg(state["angles"][i]), state["keypoints"][i].ravel(), [errors[i]]])
                row += [repr(float(v)) if np.isfinite(v) else "" for v in numbers]
                row.append(int(state["n_inliers"][i]))
            else:
                row += [""] * (len(csv_header()) - 2)
            self._writer.writerow(row)
        if self._file is None:
            self._file = self.path.open("w", encoding="utf-8", newline="")
        self._file.write(self._buffer.getvalue())
        self._buffer.seek(0)
        self._buffer.truncate()
        return {}

    def finish(self) -> None:
        if self._file is None:
            self._file = self.path.open("w", encoding="utf-8", newline="")
            self._file.write(self._buffer.getvalue())
        self._file.close()


def reprojection_rms(rig: Rig, keypoints: np.ndarray, detections: np.ndarray) -> np.ndarray:
    """Median reprojection error (px) of fitted keypoints (B, 21, 3) against detections (B, C, 21, 2): (B,)."""
    projected = rig.project(keypoints)  # (C, B, 21, 2)
    distances = np.linalg.norm(np.moveaxis(projected, 0, 1) - detections, axis=-1)  # (B, C, 21)
    flat = distances.reshape(len(distances), -1)
    with np.errstate(all="ignore"):
        out = np.full(len(flat), np.nan)
        has = np.isfinite(flat).any(axis=1)
        out[has] = np.nanmedian(flat[has], axis=1)
    return out


