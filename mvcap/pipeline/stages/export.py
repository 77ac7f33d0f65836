"""Slot ``export``: the solution as ``hand.csv`` in the run folder."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mvcap.errors import shorten
from mvcap.geometry.camera import Rig
from mvcap.hand.model import (
    JOINT_NAMES,
    KEYPOINT_NAMES,
)
from mvcap.pipeline.stages.base import Stage, StageContext
from mvcap.pipeline.stages.keypoints2d import DETECTIONS
from mvcap.pipeline.stages.params import Param, ParameterError, check_file_name, file_name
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
    """``hand.csv``: one row per frame (empty cells where the frame was not solved).

    Written atomically inside the run's (temporary) folder: rows go to a hidden ``.<filename>.part`` beside it,
    renamed to ``filename`` by :meth:`finish`; ``filename`` is a plain name (:func:`check_file_name`), so the
    file can neither leave the run folder nor replace another of its files.
    """

    slot, method = "export", "csv"
    # A plain name in the run folder: never a path out of it, nor another output's name (check_file_name).
    defaults: ClassVar[dict[str, Param]] = {"filename": file_name("hand.csv")}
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
        reason = check_file_name(self.params["filename"])  # checked by the declaration; kept where the file opens
        if reason:
            raise ParameterError(f"export.filename ({self.method}): {reason}, got {shorten(self.params['filename'])}")
        return self.context.run_dir / self.params["filename"]

    @property
    def _partial_path(self) -> Path:
        return self.path.with_name(f".{self.path.name}.part")

    def _open(self) -> io.TextIOBase:
        return self._partial_path.open("x", encoding="utf-8", newline="")  # "x": never through an existing file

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
            self._file = self._open()
        self._file.write(self._buffer.getvalue())
        self._buffer.seek(0)
        self._buffer.truncate()
        return {}

    def finish(self) -> None:
        if self._file is None:
            self._file = self._open()
            self._file.write(self._buffer.getvalue())
        self._file.close()
        os.replace(self._partial_path, self.path)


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


