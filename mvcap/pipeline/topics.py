"""Typed stage topics: one declaration gives the JSON schema, the per-frame messages and their inverse.

A stage's inputs and outputs are *batches*: ``dict[str, np.ndarray]`` whose arrays share a leading frame
axis ``B``. Every batch has ``frame`` (B,) and ``timestamp_ns`` (B,) (the multi-view frame's capture
time, which is also the message log time). A :class:`TopicSpec` declares the other fields with their
per-frame shapes, so the runner can log any stage output as one JSON message per frame and replay can
read it back exactly: floats are written in Python's shortest round-trip form and NaN as ``null``.

Shapes use ``"C"`` for the number of cameras and ``"*"`` for a variable length (stored NaN-padded in
memory, written without the padding).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from mvcap.errors import MvcapError, shorten

__all__ = ["Batch", "Field", "TopicSpec", "concat_batches", "slice_batch"]

Batch = dict[str, np.ndarray]
Kind = Literal["float", "int", "bool"]
_DTYPES: dict[str, type] = {"float": np.float64, "int": np.int64, "bool": np.bool_}
_KINDS: dict[str, type] = {"float": np.floating, "int": np.integer, "bool": np.bool_}


@dataclass(frozen=True)
class Field:
    """One field of a topic's message: name, per-frame shape, element kind, meaning (with units)."""

    name: str
    shape: tuple[int | str, ...]
    kind: Kind
    description: str
    nullable: bool = False

    def resolved_shape(self, n_cameras: int, ragged: int = 0) -> tuple[int, ...]:
        return tuple(n_cameras if d == "C" else ragged if d == "*" else int(d) for d in self.shape)

    def json_schema(self) -> dict[str, Any]:
        item: dict[str, Any] = {"type": {"float": "number", "int": "integer", "bool": "boolean"}[self.kind]}
        if self.nullable:
            item = {"type": [item["type"], "null"]}
        for dimension in reversed(self.shape):
            item = {"type": "array", "items": item} | ({"minItems": dimension, "maxItems": dimension}
                                                        if isinstance(dimension, int) else {})
        return item | {"description": self.description}


def _to_json(array: np.ndarray, kind: Kind, ragged: bool) -> Any:
    if kind == "float":
        if ragged:
            finite = np.flatnonzero(np.isfinite(array))
            array = array[: finite[-1] + 1] if finite.size else array[:0]
        values = array.tolist()
        if array.size and not np.all(np.isfinite(array)):
            return _nan_to_none(values)
        return values
    return array.tolist()


def _nan_to_none(values: Any) -> Any:
    if isinstance(values, list):
        return [_nan_to_none(v) for v in values]
    return None if values != values else values  # NaN is the only value unequal to itself


@dataclass(frozen=True)
class TopicSpec:
    """A stage topic: its name, JSON schema name, meaning, and fields beyond ``frame``/``timestamp_ns``."""

    topic: str
    schema_name: str
    description: str
    fields: tuple[Field, ...]
    per_camera_names: bool = field(default=False)  # messages list the rig's camera order in "cameras"

    def json_schema(self) -> dict[str, Any]:
        properties: dict[str, Any] = {
            "frame": {"type": "integer", "description": "multi-view frame index, 0-based in time order"},
            "timestamp_ns": {"type": "integer", "description": "capture time of the frame, ns (= log time)"},
        }
        if self.per_camera_names:
            properties["cameras"] = {"type": "array", "items": {"type": "string"},
                                     "description": "camera order of the per-camera arrays"}
        properties |= {f.name: f.json_schema() for f in self.fields}
        return {
            "title": self.schema_name,
            "description": self.description,
            "type": "object",
            "properties": properties,
            "required": list(properties),
        }

    def check(self, batch: Batch, n_cameras: int | None = None) -> None:
        """Check a batch against the declaration: every field present, of its kind and per-frame shape.

        Parameters
        ----------
        batch : dict of str to array
            ``frame`` (B,), ``timestamp_ns`` (B,) and each declared field, shape (B, *field.shape).
        n_cameras : int, optional
            Resolves the ``"C"`` dimensions; unchecked when None.

        Raises
        ------
        MvcapError
            Naming the topic, the field and what is wrong.
        """
        declared = (Field("frame", (), "int", ""), Field("timestamp_ns", (), "int", ""), *self.fields)
        n_frames = len(batch["frame"]) if "frame" in batch else None
        for spec in declared:
            if spec.name not in batch:
                raise MvcapError(f"{self.topic}: the batch has no field {spec.name!r}")
            values = np.asarray(batch[spec.name])
            if not np.issubdtype(values.dtype, _KINDS[spec.kind]):
                raise MvcapError(f"{self.topic}: {spec.name} is {values.dtype}, not {spec.kind}")
            expected = [n_frames, *(None if d == "*" or (d == "C" and n_cameras is None) else
                                    n_cameras if d == "C" else d for d in spec.shape)]
            if values.ndim != len(expected) or any(e is not None and e != n for e, n in zip(expected, values.shape,
                                                                                             strict=True)):
                shape = ", ".join("*" if e is None else str(e) for e in expected)
                raise MvcapError(f"{self.topic}: {spec.name} has shape {values.shape}, not ({shape})")

    def messages(self, batch: Batch, cameras: Sequence[str] = ()) -> Iterator[tuple[int, dict[str, Any]]]:
        """Per-frame ``(log_time_ns, message)`` pairs of a batch, in frame order (checked by :meth:`check`)."""
        self.check(batch, len(cameras) if self.per_camera_names else None)
        frames, times = batch["frame"].tolist(), batch["timestamp_ns"].tolist()
        columns = [(f.name, batch[f.name], f.kind, "*" in f.shape) for f in self.fields]
        camera_list = list(cameras)
        for i, (frame, time_ns) in enumerate(zip(frames, times, strict=True)):
            message: dict[str, Any] = {"frame": frame, "timestamp_ns": time_ns}
            if self.per_camera_names:
                message["cameras"] = camera_list
            for name, values, kind, ragged in columns:
                message[name] = _to_json(values[i], kind, ragged)
            yield time_ns, message

    def batch(self, messages: Sequence[dict[str, Any]], n_cameras: int, source: str = "run") -> Batch:
        """Inverse of :meth:`messages`: stack decoded messages into a batch (``null`` -> NaN).

        Every message must match the declaration: each field of its per-frame shape (only ``"*"`` dimensions
        vary), numbers finite or null, integers within int64; else one :class:`~mvcap.errors.MvcapError` naming
        ``source`` (the run file), the topic and the field.
        """
        try:
            out: Batch = {
                "frame": np.array([m["frame"] for m in messages], dtype=np.int64),
                "timestamp_ns": np.array([m["timestamp_ns"] for m in messages], dtype=np.int64),
            }
            if out["frame"].ndim != 1 or out["timestamp_ns"].ndim != 1:
                raise ValueError("frame and timestamp_ns must be integers")
            for f in self.fields:
                values = [m[f.name] for m in messages]
                ragged = max((len(v) for v in values), default=0) if "*" in f.shape else 0
                shape = (len(messages), *f.resolved_shape(n_cameras, ragged))
                if f.kind == "float":
                    array = np.full(shape, np.nan)
                    for i, v in enumerate(values):
                        row = _checked_row(np.array(_none_to_nan(v), dtype=np.float64), f, shape, n_cameras)
                        if np.isinf(row).any():
                            raise ValueError(f"{f.name} holds an infinite number")
                        array[(i, *(slice(0, n) for n in row.shape))] = row  # scalar fields too
                else:
                    if f.kind == "bool" and not all(_all_bool(v) for v in values):
                        raise ValueError(f"{f.name} must hold true or false")
                    rows = [_checked_row(np.array(v, dtype=_DTYPES[f.kind]), f, shape, n_cameras) for v in values]
                    array = np.array(rows, dtype=_DTYPES[f.kind]).reshape(shape)
                out[f.name] = array
            if self.per_camera_names and any(len(m["cameras"]) != n_cameras for m in messages):
                raise ValueError(f"a message names other than the run's {n_cameras} cameras")
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise MvcapError(f"{source}: messages on {self.topic} do not match {self.schema_name} "
                             f"({shorten(str(exc), repr_=False)})") from exc
        return out


def _checked_row(row: np.ndarray, spec: Field, shape: tuple[int, ...], n_cameras: int) -> np.ndarray:
    """One message's field, of the declared per-frame shape (``shape[1:]``; ``"*"`` dimensions may be shorter)."""
    if row.ndim != len(shape) - 1 or any(n != d for n, d, declared in zip(row.shape, shape[1:], spec.shape,
                                                                           strict=True) if declared != "*"):
        raise ValueError(f"{spec.name} has shape {row.shape}, not {_shape_text(spec, n_cameras)}")
    return row


def _shape_text(spec: Field, n_cameras: int) -> str:
    return str(tuple(n_cameras if d == "C" else d for d in spec.shape))  # as numpy prints shapes: (21,), (21, 3)


def _all_bool(values: Any) -> bool:
    if isinstance(values, list):
        return all(_all_bool(v) for v in values)
    return isinstance(values, bool)


def _none_to_nan(values: Any) -> Any:
    if isinstance(values, list):
        return [_none_to_nan(v) for v in values]
    return np.nan if values is None else values


def slice_batch(batch: Batch, index: slice | np.ndarray) -> Batch:
    """The frames ``index`` of a batch."""
    return {name: values[index] for name, values in batch.items()}


def concat_batches(batches: Sequence[Batch]) -> Batch:
    """Concatenate batches with the same fields along the frame axis (ragged fields NaN-padded)."""
    if not batches:
        return {}
    out: Batch = {}
    for name in batches[0]:
        arrays = [b[name] for b in batches]
        if arrays[0].ndim >= 2 and len({a.shape[1:] for a in arrays}) > 1:
            width = max(a.shape[-1] for a in arrays)
            arrays = [np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])], constant_values=np.nan)
                      for a in arrays]
        out[name] = np.concatenate(arrays)
    return out
