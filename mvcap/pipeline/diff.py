"""Numeric comparison of two MCAP files, topic by topic (``mvcap diff A.mcap B.mcap``).

Typical uses: a least-squares run against a robust run of the same session, a replayed run against
the original, or any two recordings. See ``docs/diff.md`` for the user-level description.

What is compared
----------------
For every topic of either file (optionally filtered by ``fnmatch`` globs) the message counts, the
schemas, and the messages themselves. Messages are paired per topic by a *key* (the matching mode):

``frame``
    The JSON ``frame`` field, when every message of the topic in both files is a JSON object with an
    integer ``frame``; the k-th message of a frame in A pairs with the k-th of that frame in B.
``log_time``
    Otherwise the log time (k-th message of a log time with the k-th), when at least half of the
    messages of the file with fewer messages on the topic share a log time with the other file.
``order``
    Otherwise the position of the message within its topic.

Each pair is walked as a tree: JSON as decoded, protobuf after conversion to a dict (every field of
the descriptor, so proto3 default values are compared too; fields with presence that are unset are
absent; enums by name; ``bytes`` as a length and SHA-256 digest). Leaves are compared as follows:
numbers by absolute difference (feeding the per-topic maximum and median), ``null``/NaN against a
value (a number, or e.g. a whole ``[u, v]`` row), fields present on one side only, strings/booleans/
other values by equality (a type change is a value difference), and bytes by equality. A message
*differs* when a numeric difference exceeds ``atol`` or any non-numeric difference occurs.

Streaming and memory
--------------------
Each file is read twice, one chunk at a time. The first pass (no comparison) finds the matching
mode of every topic and, per file and topic, the message count, the log-time range and the frame
numbers as a list of contiguous intervals. The second pass reads both files side by side, always
advancing the file that holds fewer unmatched messages. An unmatched message is held only while the
other file can still produce its partner: it is released as soon as the other file's first-pass
index lacks its key, or the other file has moved past it on that topic (frame numbers that never
decrease, log times, positions). Memory therefore grows with the local misalignment of the two
files, not with their length; only a topic whose frame numbers go backwards holds its unmatched
messages until the end. Per-topic statistics are running values: the maximum is exact, the median
is exact up to :data:`MEDIAN_EXACT_LIMIT` numeric leaves and otherwise read from a logarithmic
histogram (:class:`AbsDiffStatistics`, relative error at most :data:`MEDIAN_RELATIVE_ERROR`).
"""

from __future__ import annotations

import bisect
import fnmatch
import hashlib
import heapq
import itertools
import json
import logging
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.descriptor import Descriptor, FieldDescriptor
from google.protobuf.message import Message as ProtobufMessage

from mvcap.errors import MvcapError
from mvcap.formats.mcap_io import McapFormatError, McapReader
from mvcap.progress import progress

__all__ = [
    "MAX_EXAMPLES",
    "MAX_LISTED_KEYS",
    "MEDIAN_BINS_PER_OCTAVE",
    "MEDIAN_EXACT_LIMIT",
    "MEDIAN_RELATIVE_ERROR",
    "AbsDiffStatistics",
    "DiffError",
    "DiffReport",
    "LeafDifference",
    "SchemaInfo",
    "TopicDiff",
    "diff_files",
    "format_report",
]

log = logging.getLogger("mvcap.pipeline.diff")

#: Numeric leaves per topic up to which the median absolute difference is exact.
MEDIAN_EXACT_LIMIT = 65_536
#: Histogram resolution of the approximate median: bins per factor of two.
MEDIAN_BINS_PER_OCTAVE = 64
#: Bound on ``|approximate - exact| / exact`` of the median once a topic exceeds :data:`MEDIAN_EXACT_LIMIT`.
MEDIAN_RELATIVE_ERROR = 2.0 ** (1.0 / (2 * MEDIAN_BINS_PER_OCTAVE)) - 1.0
#: Keys listed per topic for "only in A", "only in B" and "differing" (the counts are always complete).
MAX_LISTED_KEYS = 20
#: Example leaf differences kept per topic.
MAX_EXAMPLES = 10

_HISTOGRAM_BATCH = 65_536  # values buffered before they are binned (approximate median)
_TEXT_EXAMPLES = 5  # example differences per topic in the text report (all MAX_EXAMPLES in JSON)
_TEXT_KEYS = 10  # keys per list in the text report (MAX_LISTED_KEYS in JSON)
_KEY_NAMES = {"frame": "frame", "log_time": "log time (ns)", "order": "message index", "none": "key"}
# A topic whose frames are not increasing keeps frame intervals only up to this many (then min/max only).
_MAX_FRAME_INTERVALS = 1_000_000
# Lists shorter than this are walked leaf by leaf; longer ones are tried as numeric arrays first.
_ARRAY_MIN_LENGTH = 16
_EXACT_FLOAT_INT = 2**53  # integers up to this magnitude convert to float64 without rounding
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_ABSENT = object()  # a field missing on one side of a pair


class DiffError(MvcapError):
    """Bad arguments of :func:`diff_files` (topic globs, tolerance); one line naming the option."""


# --------------------------------------------------------------------------------------------------
# Running statistics of absolute differences


class AbsDiffStatistics:
    """Count, exact maximum and bounded-memory median of a stream of absolute differences.

    Values are kept exactly until more than ``exact_limit`` have been added; from then on they are
    counted in a histogram with ``bins_per_octave`` logarithmic bins per factor of two over the
    positive floats, plus exact counts of zeros and infinities.

    Parameters
    ----------
    exact_limit : int
        Largest count for which :meth:`median` is exact (:data:`MEDIAN_EXACT_LIMIT`).
    bins_per_octave : int
        Histogram resolution (:data:`MEDIAN_BINS_PER_OCTAVE`).

    Notes
    -----
    The median is the mean of the two middle order statistics (``numpy.median``). In histogram mode
    each of them is replaced by the geometric centre of its bin, ``2 ** ((i + 0.5) / S)`` for bin
    ``i = floor(S log2 v)``, so it is off by a factor within ``2 ** (+-1 / (2 S))``; zeros and
    infinities are exact. The estimate of the median (a mean of two non-negative values) therefore has
    a relative error of at most ``2 ** (1 / (2 S)) - 1`` (0.54 % for ``S = 64``). Memory: a buffer of
    at most ``max(exact_limit, 65536)`` floats, plus one counter per occupied bin (a few thousand for
    differences spanning tens of orders of magnitude; never more than ``2100 S``). Deterministic: no
    sampling.
    """

    def __init__(self, exact_limit: int = MEDIAN_EXACT_LIMIT, bins_per_octave: int = MEDIAN_BINS_PER_OCTAVE) -> None:
        if exact_limit < 0 or bins_per_octave < 1:
            raise ValueError("exact_limit must be >= 0 and bins_per_octave >= 1")
        self.exact_limit = exact_limit
        self.bins_per_octave = bins_per_octave
        self.count = 0
        self.max = -math.inf
        self._exact = True
        # Exact mode: every value so far. Histogram mode: values not yet binned (binning in batches is
        # much cheaper than per message).
        self._buffer = np.empty(min(1024, max(exact_limit, 1)))
        self._buffered = 0
        self._zeros = 0
        self._infinities = 0
        self._bins: dict[int, int] = {}

    @property
    def exact(self) -> bool:
        """True while :meth:`median` is exact (no more than ``exact_limit`` values so far)."""
        return self._exact

    def add(self, values: np.ndarray) -> None:
        """Add absolute differences, shape (N,), non-negative (NaN is not allowed)."""
        values = np.asarray(values, dtype=np.float64).ravel()
        if values.size == 0:
            return
        if np.isnan(values).any() or (values < 0).any():
            raise ValueError("absolute differences must be non-negative numbers")
        self.count += values.size
        self.max = max(self.max, float(values.max()))
        if self._exact and self.count > self.exact_limit:
            self._exact = False
            self._flush()
        capacity = max(self.exact_limit, _HISTOGRAM_BATCH)
        if self._buffered + values.size > self._buffer.size:
            if not self._exact and self._buffered + values.size > capacity:
                self._flush()
                if values.size > capacity:
                    self._count_in_bins(values)
                    return
            grown = np.empty(min(capacity, max(2 * self._buffer.size, self._buffered + values.size)))
            grown[: self._buffered] = self._buffer[: self._buffered]
            self._buffer = grown
        self._buffer[self._buffered : self._buffered + values.size] = values
        self._buffered += values.size

    def _flush(self) -> None:
        if self._buffered:
            self._count_in_bins(self._buffer[: self._buffered])
            self._buffered = 0

    def _count_in_bins(self, values: np.ndarray) -> None:
        zero = values == 0
        infinite = np.isinf(values)
        self._zeros += int(zero.sum())
        self._infinities += int(infinite.sum())
        positive = values[~zero & ~infinite]
        if positive.size:
            bins, counts = np.unique(np.floor(np.log2(positive) * self.bins_per_octave), return_counts=True)
            for index, count in zip(bins.astype(np.int64).tolist(), counts.tolist(), strict=True):
                self._bins[index] = self._bins.get(index, 0) + count

    def median(self) -> float | None:
        """Median of the values added (None when there are none); see the class notes for accuracy."""
        if self.count == 0:
            return None
        if self._exact:
            return float(np.median(self._buffer[: self._buffered]))
        self._flush()
        lower, upper = (self.count - 1) // 2, self.count // 2
        return 0.5 * (self._order_statistic(lower) + self._order_statistic(upper))

    def _order_statistic(self, rank: int) -> float:
        """Approximate value of rank ``rank`` (0-based) in histogram mode."""
        if rank < self._zeros:
            return 0.0
        seen = self._zeros
        for index in sorted(self._bins):
            seen += self._bins[index]
            if rank < seen:
                return float(2.0 ** ((index + 0.5) / self.bins_per_octave))
        return math.inf


# --------------------------------------------------------------------------------------------------
# Report


@dataclass(frozen=True)
class SchemaInfo:
    """Schema of a topic in one file (of its first channel).

    ``sha256`` is the digest of the schema data, known when the topic has messages (else None).
    """

    name: str
    encoding: str
    message_encoding: str
    sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "encoding": self.encoding,
            "message_encoding": self.message_encoding,
            "sha256": self.sha256,
        }


@dataclass
class LeafDifference:
    """One example difference inside a matched pair of messages.

    ``kind`` is ``"numeric"`` (beyond ``atol``), ``"null"`` (null/NaN vs a value), ``"missing"``
    (field on one side only; the absent side shows ``"<absent>"``), ``"value"`` (strings, booleans,
    types) or ``"bytes"``. ``key`` is the pair's frame, log time or index (see the topic's ``match``).
    """

    key: int
    path: str
    kind: str
    a: Any
    b: Any
    abs_diff: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "path": self.path,
            "kind": self.kind,
            "a": self.a,
            "b": self.b,
            "abs_diff": _json_float(self.abs_diff),
        }


@dataclass
class TopicDiff:
    """Comparison of one topic.

    Keys (``*_keys``) are frame numbers, log times in ns or message indexes according to ``match``;
    the lists hold at most :data:`MAX_LISTED_KEYS` entries, the counts are complete.
    """

    topic: str
    match: str
    schema_a: SchemaInfo | None
    schema_b: SchemaInfo | None
    count_a: int = 0
    count_b: int = 0
    matched: int = 0
    only_in_a: int = 0
    only_in_a_keys: list[int] = field(default_factory=list)
    only_in_b: int = 0
    only_in_b_keys: list[int] = field(default_factory=list)
    leaves_compared: int = 0
    max_abs_diff: float | None = None
    max_abs_diff_at: LeafDifference | None = None
    median_abs_diff: float | None = None
    median_exact: bool = True
    leaves_over_atol: int = 0
    differing_messages: int = 0
    differing_keys: list[int] = field(default_factory=list)
    null_vs_value: int = 0
    missing_fields: int = 0
    value_mismatches: int = 0
    bytes_compared: int = 0
    bytes_differing_messages: int = 0
    examples: list[LeafDifference] = field(default_factory=list)

    @property
    def in_a(self) -> bool:
        return self.schema_a is not None

    @property
    def in_b(self) -> bool:
        return self.schema_b is not None

    @property
    def key_name(self) -> str:
        """What the keys of this topic are: ``frame``, ``log time (ns)`` or ``message index``."""
        return _KEY_NAMES[self.match]

    @property
    def schema_note(self) -> str:
        """How the schemas differ ("" when they do not, or the topic is in one file only)."""
        if self.schema_a is None or self.schema_b is None:
            return ""
        notes = [
            f"{label} {getattr(self.schema_a, key)!r} vs {getattr(self.schema_b, key)!r}"
            for key, label in (("name", "schema"), ("encoding", "schema encoding"), ("message_encoding", "encoding"))
            if getattr(self.schema_a, key) != getattr(self.schema_b, key)
        ]
        known = self.schema_a.sha256 is not None and self.schema_b.sha256 is not None
        if not notes and known and self.schema_a.sha256 != self.schema_b.sha256:
            notes.append("schema content differs")
        return "; ".join(notes)

    @property
    def schema_compatible(self) -> bool:
        """Same schema name, schema encoding and message encoding (the content may still differ)."""
        if self.schema_a is None or self.schema_b is None:
            return True
        return (self.schema_a.name, self.schema_a.encoding, self.schema_a.message_encoding) == (
            self.schema_b.name,
            self.schema_b.encoding,
            self.schema_b.message_encoding,
        )

    @property
    def equal(self) -> bool:
        """In both files, compatible schemas, same counts, nothing unmatched, no differing message."""
        return (
            self.in_a
            and self.in_b
            and self.schema_compatible
            and self.count_a == self.count_b
            and self.only_in_a == 0
            and self.only_in_b == 0
            and self.differing_messages == 0
        )

    @property
    def status(self) -> str:
        """``same``, ``within atol``, ``differs``, ``only in A`` or ``only in B``."""
        if not self.in_b:
            return "only in A"
        if not self.in_a:
            return "only in B"
        if not self.equal:
            return "differs"
        if self.max_abs_diff:
            return "within atol"
        return "same"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite floats as the strings ``"inf"``/``"nan"``)."""
        return {
            "topic": self.topic,
            "status": self.status,
            "equal": self.equal,
            "match": self.match,
            "key_name": self.key_name,
            "schema_a": self.schema_a.to_dict() if self.schema_a is not None else None,
            "schema_b": self.schema_b.to_dict() if self.schema_b is not None else None,
            "schema_note": self.schema_note,
            "count_a": self.count_a,
            "count_b": self.count_b,
            "matched": self.matched,
            "only_in_a": self.only_in_a,
            "only_in_a_keys": list(self.only_in_a_keys),
            "only_in_b": self.only_in_b,
            "only_in_b_keys": list(self.only_in_b_keys),
            "leaves_compared": self.leaves_compared,
            "max_abs_diff": _json_float(self.max_abs_diff),
            "max_abs_diff_at": self.max_abs_diff_at.to_dict() if self.max_abs_diff_at else None,
            "median_abs_diff": _json_float(self.median_abs_diff),
            "median_exact": self.median_exact,
            "leaves_over_atol": self.leaves_over_atol,
            "differing_messages": self.differing_messages,
            "differing_keys": list(self.differing_keys),
            "null_vs_value": self.null_vs_value,
            "missing_fields": self.missing_fields,
            "value_mismatches": self.value_mismatches,
            "bytes_compared": self.bytes_compared,
            "bytes_differing_messages": self.bytes_differing_messages,
            "examples": [example.to_dict() for example in self.examples],
        }


@dataclass
class DiffReport:
    """Result of :func:`diff_files`: one :class:`TopicDiff` per topic, sorted by topic name."""

    a: str
    b: str
    atol: float
    topic_globs: list[str] | None
    topics: list[TopicDiff]
    peak_held_messages: int = 0  # most messages waiting for a partner at once (memory diagnostic)

    @property
    def equal(self) -> bool:
        """True when every topic is equal within ``atol`` (the CLI exits 0, else 1)."""
        return all(topic.equal for topic in self.topics)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the whole report."""
        return {
            "a": self.a,
            "b": self.b,
            "atol": self.atol,
            "topic_globs": list(self.topic_globs) if self.topic_globs is not None else None,
            "equal": self.equal,
            "topics_compared": len(self.topics),
            "topics_differing": sum(not topic.equal for topic in self.topics),
            "peak_held_messages": self.peak_held_messages,
            "topics": [topic.to_dict() for topic in self.topics],
        }


def _json_float(value: float | None) -> float | str | None:
    if value is None or math.isfinite(value):
        return value
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


# --------------------------------------------------------------------------------------------------
# Message trees


@dataclass(frozen=True)
class _Blob:
    """A bytes field, reduced to what equality needs (so that held messages stay small)."""

    size: int
    sha256: str

    @classmethod
    def of(cls, data: bytes) -> _Blob:
        return cls(len(data), hashlib.sha256(data).hexdigest())

    def __str__(self) -> str:
        return f"<{self.size} bytes sha256:{self.sha256[:16]}>"


class _ProtobufConverter:
    """Protobuf message -> dict of every descriptor field (cached field plans per message type)."""

    _SCALAR, _MESSAGE, _BYTES, _ENUM = range(4)

    def __init__(self) -> None:
        self._plans: dict[Descriptor, list[tuple[str, bool, bool, int, Any]]] = {}

    def _plan(self, descriptor: Descriptor) -> list[tuple[str, bool, bool, int, Any]]:
        plan = self._plans.get(descriptor)
        if plan is None:
            plan = []
            for field_descriptor in descriptor.fields:
                value_field = field_descriptor
                is_map = (
                    field_descriptor.is_repeated
                    and field_descriptor.message_type is not None
                    and field_descriptor.message_type.GetOptions().map_entry
                )
                if is_map:
                    value_field = field_descriptor.message_type.fields_by_name["value"]
                optional = field_descriptor.has_presence and not field_descriptor.is_repeated
                plan.append(
                    (field_descriptor.name, field_descriptor.is_repeated, optional, *self._kind(value_field), is_map)
                )
            self._plans[descriptor] = plan
        return plan

    def _kind(self, field_descriptor: FieldDescriptor) -> tuple[int, Any]:
        if field_descriptor.type in (FieldDescriptor.TYPE_MESSAGE, FieldDescriptor.TYPE_GROUP):
            return self._MESSAGE, None
        if field_descriptor.type == FieldDescriptor.TYPE_BYTES:
            return self._BYTES, None
        if field_descriptor.type == FieldDescriptor.TYPE_ENUM:
            return self._ENUM, field_descriptor.enum_type
        return self._SCALAR, None

    def convert(self, message: ProtobufMessage) -> dict[str, Any]:
        """The message as a dict; unset fields with presence are left out, map keys sorted."""
        result: dict[str, Any] = {}
        for name, repeated, optional, kind, extra, is_map in self._plan(message.DESCRIPTOR):
            if optional and not message.HasField(name):
                continue
            value = getattr(message, name)
            if is_map:
                result[name] = {str(key): self._value(kind, extra, value[key]) for key in sorted(value)}
            elif repeated:
                if kind == self._SCALAR:
                    result[name] = list(value)
                else:
                    result[name] = [self._value(kind, extra, item) for item in value]
            else:
                result[name] = self._value(kind, extra, value)
        return result

    def _value(self, kind: int, extra: Any, value: Any) -> Any:
        if kind == self._MESSAGE:
            return self.convert(value)
        if kind == self._BYTES:
            return _Blob.of(value)
        if kind == self._ENUM:
            enum_value = extra.values_by_number.get(value)
            return enum_value.name if enum_value is not None else value
        return value


def _is_number(value: Any) -> bool:
    kind = type(value)
    return kind is int or (kind is float and value == value)


def _is_null(value: Any) -> bool:
    return value is None or (type(value) is float and value != value)


@dataclass
class _NumericBlock:
    """A list of numbers, or of null or equal-shape rows of numbers; see :func:`_numeric_block`."""

    values: np.ndarray  # (N,) or (N, K) float64, NaN where null
    null_rows: np.ndarray  # (N,) bool: the whole row is null (always False for a 1-D block)
    columns: tuple[str, ...] | None = None  # field names when the rows are dicts (e.g. protobuf Point2)

    def compatible(self, other: _NumericBlock) -> bool:
        return self.values.shape == other.values.shape and self.columns == other.columns

    def index_path(self, index: tuple[int, ...]) -> tuple[int | str, ...]:
        """Path components of an element, e.g. ``(3, "x")`` for row 3 of a block of dicts."""
        if self.columns is None or len(index) < 2:
            return index
        return (index[0], self.columns[index[1]])


_NUMERIC_KINDS = frozenset((float, int, type(None)))


def _numbers_as_float(values: list, kinds: set[type]) -> np.ndarray | None:
    """float64 array of numbers/None (NaN); None when an integer would not convert exactly."""
    try:
        array = np.array(values, dtype=np.float64)
    except (OverflowError, ValueError, TypeError):
        return None
    if int in kinds and array.size and np.nanmax(np.abs(array), initial=0.0) > _EXACT_FLOAT_INT:
        return None  # possibly a large integer whose float64 difference would be rounded
    return array


def _numeric_block(value: list) -> _NumericBlock | None:
    """``value`` as numbers, when it is a list of numbers/nulls or of rows of them.

    Rows may be lists of one length or dicts with the same keys in the same order (such as
    ``{"x", "y"}`` points), and may be null. None otherwise (booleans, strings, ragged or nested
    rows, integers beyond 2**53): those take the exact leaf-by-leaf walk. Type checks run over
    ``map(type, ...)`` in C rather than per leaf in Python.
    """
    kinds = set(map(type, value))
    if kinds <= _NUMERIC_KINDS:
        array = _numbers_as_float(value, kinds)
        return None if array is None else _NumericBlock(array, np.zeros(len(value), dtype=bool))
    columns = None
    if kinds <= {list, type(None)}:
        rows = [row for row in value if row is not None]
    elif kinds <= {dict, type(None)}:
        dicts = [row for row in value if row is not None]
        layouts = set(map(tuple, dicts))
        if len(layouts) != 1:
            return None
        columns = layouts.pop()
        rows = [list(row.values()) for row in dicts]
    else:
        return None
    lengths = set(map(len, rows))
    if len(lengths) != 1:
        return None
    inner_kinds = set(map(type, itertools.chain.from_iterable(rows)))
    if not inner_kinds <= _NUMERIC_KINDS:
        return None
    width = lengths.pop()
    null_rows = np.fromiter((row is None for row in value), dtype=bool, count=len(value))
    if null_rows.any():
        empty = [None] * width
        filled = iter(rows)
        rows = [empty if row is None else next(filled) for row in value]
    array = _numbers_as_float(rows, inner_kinds)
    return None if array is None else _NumericBlock(array.reshape(len(value), width), null_rows, columns)


def _path_text(node: tuple | None, suffix: Sequence[int | str] = ()) -> str:
    """``points[3][2]``-style text of a path node ``(parent, component)`` plus trailing indexes."""
    components: list[str | int] = []
    while node is not None:
        node, component = node
        components.append(component)
    text = ""
    for component in [*reversed(components), *suffix]:
        if isinstance(component, str):
            if _IDENTIFIER.fullmatch(component):
                text += f".{component}" if text else component
            else:
                text += f"[{json.dumps(component)}]"
        else:
            text += f"[{component}]"
    return text or "(message)"


def _preview(value: Any) -> Any:
    """A short JSON-ready rendering of one side of a difference."""
    if value is _ABSENT:
        return "<absent>"
    if isinstance(value, _Blob):
        return str(value)
    if isinstance(value, dict):
        return f"{{{len(value)} fields}}"
    if isinstance(value, list):
        return f"[{len(value)} items]"
    if isinstance(value, str) and len(value) > 80:
        return value[:77] + "..."
    if isinstance(value, float) and not math.isfinite(value):
        return _json_float(value)
    return value


# --------------------------------------------------------------------------------------------------
# Per-topic comparison of matched pairs


class _KeyTally:
    """A count of keys plus the first few (repeats of the last key are not listed twice)."""

    def __init__(self) -> None:
        self.count = 0
        self.keys: list[int] = []

    def add(self, label: int) -> None:
        self.count += 1
        if len(self.keys) < MAX_LISTED_KEYS and (not self.keys or self.keys[-1] != label):
            self.keys.append(label)


class _TopicComparison:
    """Running comparison results of one topic."""

    def __init__(self, atol: float) -> None:
        self.atol = atol
        self.statistics = AbsDiffStatistics()
        self.matched = 0
        self.leaves_over_atol = 0
        self.differing = _KeyTally()  # keys of the differing pairs
        self.null_vs_value = 0
        self.missing_fields = 0
        self.value_mismatches = 0
        self.bytes_compared = 0
        self.bytes_differing_messages = 0
        self.examples: list[LeafDifference] = []
        self.max_at: LeafDifference | None = None  # where the largest non-zero difference was seen
        self._max = 0.0

    def _example(self, key: int, path: str, kind: str, a: Any, b: Any, abs_diff: float | None = None) -> None:
        self.examples.append(LeafDifference(key, path, kind, _preview(a), _preview(b), abs_diff))

    def compare(self, key: int, a: Any, b: Any) -> None:
        """Compare one matched pair (decoded trees of A and B)."""
        self.matched += 1
        differences = 0  # non-numeric differences and numeric ones beyond atol
        bytes_differ = False
        scalar_paths: list[tuple | None] = []
        scalar_diffs: list[float] = []
        scalar_values: list[tuple[Any, Any]] = []
        arrays: list[tuple[tuple | None, _NumericBlock, _NumericBlock, np.ndarray]] = []  # path, a, b, |a-b|
        stack: list[tuple[tuple | None, Any, Any]] = [(None, a, b)]
        want_examples = len(self.examples) < MAX_EXAMPLES
        while stack:
            path, x, y = stack.pop()
            if _is_number(x) and _is_number(y):
                if x == y:
                    scalar_diffs.append(0.0)
                else:
                    try:
                        scalar_diffs.append(float(abs(x - y)))
                    except OverflowError:
                        scalar_diffs.append(math.inf)
                scalar_paths.append(path)
                scalar_values.append((x, y))
                continue
            x_dict, y_dict = isinstance(x, dict), isinstance(y, dict)
            if x_dict and y_dict:
                children = [(key_, x[key_], y.get(key_, _ABSENT)) for key_ in x]
                children += [(key_, _ABSENT, y[key_]) for key_ in y if key_ not in x]
                for name, x_value, y_value in reversed(children):
                    stack.append(((path, name), x_value, y_value))
                continue
            if isinstance(x, list) and isinstance(y, list):
                if len(x) == len(y) and len(x) >= _ARRAY_MIN_LENGTH:
                    x_block = _numeric_block(x)
                    y_block = _numeric_block(y) if x_block is not None else None
                    if y_block is not None and x_block.compatible(y_block):
                        differences += self._compare_blocks(key, path, x_block, y_block, arrays)
                        continue
                for index in range(max(len(x), len(y)) - 1, -1, -1):
                    stack.append(
                        (
                            (path, index),
                            x[index] if index < len(x) else _ABSENT,
                            y[index] if index < len(y) else _ABSENT,
                        )
                    )
                continue
            if x is _ABSENT or y is _ABSENT:
                self.missing_fields += 1
                differences += 1
                if want_examples:
                    self._example(key, _path_text(path), "missing", x, y)
                    want_examples = len(self.examples) < MAX_EXAMPLES
                continue
            x_null, y_null = _is_null(x), _is_null(y)
            if x_null and y_null:
                continue
            if x_null or y_null:
                self.null_vs_value += 1
                differences += 1
                if want_examples:
                    self._example(key, _path_text(path), "null", None if x_null else x, None if y_null else y)
                    want_examples = len(self.examples) < MAX_EXAMPLES
                continue
            if isinstance(x, _Blob) or isinstance(y, _Blob):
                self.bytes_compared += 1
                if x != y:
                    bytes_differ = True
                    differences += 1
                    if want_examples:
                        self._example(key, _path_text(path), "bytes", x, y)
                        want_examples = len(self.examples) < MAX_EXAMPLES
                continue
            if type(x) is not type(y) or x != y:
                self.value_mismatches += 1
                differences += 1
                if want_examples:
                    self._example(key, _path_text(path), "value", x, y)
                    want_examples = len(self.examples) < MAX_EXAMPLES

        differences += self._numeric(key, scalar_paths, scalar_diffs, scalar_values, arrays)
        if bytes_differ:
            self.bytes_differing_messages += 1
        if differences:
            self.differing.add(key)

    def _compare_blocks(
        self,
        key: int,
        path: tuple | None,
        x_block: _NumericBlock,
        y_block: _NumericBlock,
        arrays: list[tuple[tuple | None, _NumericBlock, _NumericBlock, np.ndarray]],
    ) -> int:
        """Nulls of two same-shape numeric blocks; their differences go to ``arrays``. Null mismatches."""
        x, y = x_block.values, y_block.values
        one_null_row = x_block.null_rows != y_block.null_rows
        x_null, y_null = np.isnan(x), np.isnan(y)
        one_null = (x_null != y_null) & ~(x_block.null_rows | y_block.null_rows).reshape((-1,) + (1,) * (x.ndim - 1))
        mismatches = int(one_null_row.sum()) + int(one_null.sum())
        self.null_vs_value += mismatches
        if mismatches and len(self.examples) < MAX_EXAMPLES:
            width = x.shape[1] if x.ndim == 2 else 0
            present = f"{{{width} fields}}" if x_block.columns is not None else f"[{width} items]"
            for row in np.flatnonzero(one_null_row)[: MAX_EXAMPLES - len(self.examples)].tolist():
                x_row = None if x_block.null_rows[row] else present
                y_row = None if y_block.null_rows[row] else present
                self._example(key, _path_text(path, (row,)), "null", x_row, y_row)
            for index in np.argwhere(one_null)[: max(0, MAX_EXAMPLES - len(self.examples))]:
                at = tuple(index.tolist())
                self._example(
                    key, _path_text(path, x_block.index_path(at)), "null", _nan_none(x[at]), _nan_none(y[at])
                )
        with np.errstate(invalid="ignore"):
            diff = np.where(x == y, 0.0, np.abs(x - y))  # x == y first: equal infinities differ by 0
        diff[x_null | y_null] = np.nan
        arrays.append((path, x_block, y_block, diff))
        return mismatches

    def _numeric(
        self,
        key: int,
        scalar_paths: list[tuple | None],
        scalar_diffs: list[float],
        scalar_values: list[tuple[Any, Any]],
        arrays: list[tuple[tuple | None, _NumericBlock, _NumericBlock, np.ndarray]],
    ) -> int:
        """Feed one message's numeric differences to the statistics; the count beyond atol."""
        atol = self.atol
        over = 0
        pieces = []
        if scalar_diffs:
            diffs = np.array(scalar_diffs)
            pieces.append(diffs)
            beyond = np.flatnonzero(diffs > atol)
            over += beyond.size
            for index in beyond[: max(0, MAX_EXAMPLES - len(self.examples))].tolist():
                x, y = scalar_values[index]
                self._example(key, _path_text(scalar_paths[index]), "numeric", x, y, scalar_diffs[index])
            best = int(np.argmax(diffs))
            if diffs[best] > self._max:
                self._max = float(diffs[best])
                x, y = scalar_values[best]
                self.max_at = LeafDifference(
                    key, _path_text(scalar_paths[best]), "numeric", _preview(x), _preview(y), self._max
                )
        for path, x_block, y_block, diff in arrays:
            x_array, y_array = x_block.values, y_block.values
            valid = diff[~np.isnan(diff)]
            if valid.size == 0:
                continue
            pieces.append(valid)
            beyond = diff > atol  # False where NaN (a null, counted apart)
            count = int(beyond.sum())
            over += count
            if count and len(self.examples) < MAX_EXAMPLES:
                for index in np.argwhere(beyond)[: MAX_EXAMPLES - len(self.examples)]:
                    at = tuple(index.tolist())
                    self._example(
                        key,
                        _path_text(path, x_block.index_path(at)),
                        "numeric",
                        float(x_array[at]),
                        float(y_array[at]),
                        float(diff[at]),
                    )
            if valid.max() > self._max:
                at = tuple(int(i) for i in np.unravel_index(int(np.nanargmax(diff)), diff.shape))
                self._max = float(diff[at])
                self.max_at = LeafDifference(
                    key,
                    _path_text(path, x_block.index_path(at)),
                    "numeric",
                    float(x_array[at]),
                    float(y_array[at]),
                    self._max,
                )
        if pieces:
            self.statistics.add(np.concatenate(pieces) if len(pieces) > 1 else pieces[0])
        self.leaves_over_atol += over
        return over


def _nan_none(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


# --------------------------------------------------------------------------------------------------
# Pass 1: what each file holds per topic


@dataclass
class _TopicScan:
    """One file's view of one topic after the first pass."""

    count: int = 0
    schema_sha256: str | None = None  # of the schema of the first message
    all_frames: bool = True  # every message is a JSON object with an integer "frame"
    frames_increasing: bool = True  # frame numbers never decrease in log-time order
    frame_min: int | None = None
    frame_max: int | None = None
    last_frame: int | None = None
    interval_starts: list[int] = field(default_factory=list)  # contiguous runs of frames, while increasing
    interval_ends: list[int] = field(default_factory=list)
    time_min: int | None = None
    time_max: int | None = None

    def add(self, log_time: int, frame: int | None) -> None:
        self.count += 1
        if self.time_min is None:
            self.time_min = log_time
        self.time_max = log_time
        if frame is None:
            self.all_frames = False
        if not self.all_frames:
            return
        self.frame_min = frame if self.frame_min is None else min(self.frame_min, frame)
        self.frame_max = frame if self.frame_max is None else max(self.frame_max, frame)
        if self.last_frame is not None and frame < self.last_frame:
            self._stop_intervals()
        self.last_frame = frame
        if not self.frames_increasing:
            return
        if self.interval_ends and frame <= self.interval_ends[-1] + 1:
            self.interval_ends[-1] = frame
        elif len(self.interval_starts) < _MAX_FRAME_INTERVALS:
            self.interval_starts.append(frame)
            self.interval_ends.append(frame)
        else:  # too fragmented to index: fall back to the frame range
            self._stop_intervals()

    def _stop_intervals(self) -> None:
        self.frames_increasing = False
        self.interval_starts = []
        self.interval_ends = []

    def may_have_frame(self, frame: int) -> bool:
        """False when this file certainly has no message with ``frame`` on the topic."""
        if self.frame_min is None or self.frame_max is None or not self.frame_min <= frame <= self.frame_max:
            return False
        if not self.interval_starts:
            return True
        position = bisect.bisect_right(self.interval_starts, frame) - 1
        return position >= 0 and frame <= self.interval_ends[position]

    def may_have_time(self, log_time: int) -> bool:
        """False when ``log_time`` is outside this file's log-time range on the topic."""
        return self.time_min is not None and self.time_max is not None and self.time_min <= log_time <= self.time_max


def _frame_of(message: Any) -> int | None:
    if isinstance(message, dict):
        frame = message.get("frame")
        if type(frame) is int:
            return frame
    return None


@dataclass
class _TopicPlan:
    topic: str
    match: str
    scans: tuple[_TopicScan, _TopicScan]

    @property
    def increasing(self) -> bool:
        """Keys never decrease in either file's log-time order (so except for frames that go backwards)."""
        return self.match != "frame" or all(scan.frames_increasing for scan in self.scans)


def _matching_mode(scan_a: _TopicScan, scan_b: _TopicScan, common_log_times: int) -> str:
    present = [scan for scan in (scan_a, scan_b) if scan.count]
    if not present:
        return "none"
    if all(scan.all_frames for scan in present):
        return "frame"
    if len(present) == 1 or 2 * common_log_times >= min(scan_a.count, scan_b.count):
        return "log_time"
    return "order"


def _scan_files(readers: tuple[McapReader, McapReader], topics: list[str]) -> dict[str, _TopicPlan]:
    """First pass: per-topic scans of both files and the matching mode of every topic."""
    scans = {topic: (_TopicScan(), _TopicScan()) for topic in topics}
    common = dict.fromkeys(topics, 0)
    # Per topic: the log time being counted and how many messages of A and of B carry it.
    at_time = {topic: [-1, 0, 0] for topic in topics}

    def stream(side: int) -> Iterator[tuple[int, int, str]]:
        reader = readers[side]
        for schema, channel, message in reader.iter_raw(topics):
            scan = scans[channel.topic][side]
            if scan.count == 0:
                scan.schema_sha256 = hashlib.sha256(schema.data if schema is not None else b"").hexdigest()
            frame = None
            if channel.message_encoding == "json" and scan.all_frames:
                frame = _frame_of(reader.decode(schema, channel, message))
            scan.add(message.log_time, frame)
            yield message.log_time, side, channel.topic

    selected = set(topics)
    total = sum(info.message_count for reader in readers for info in reader.channels() if info.topic in selected)
    # Both streams are in log-time order, so equal log times of a topic meet in the merged stream.
    merged = heapq.merge(stream(0), stream(1), key=lambda item: item[0])
    for log_time, side, topic in progress(merged, total, "diff: indexing"):
        state = at_time[topic]
        if state[0] != log_time:
            common[topic] += min(state[1], state[2])
            state[:] = [log_time, 0, 0]
        state[1 + side] += 1
    plans = {}
    for topic in topics:
        state = at_time[topic]
        common[topic] += min(state[1], state[2])
        plans[topic] = _TopicPlan(topic, _matching_mode(*scans[topic], common[topic]), scans[topic])
    return plans


# --------------------------------------------------------------------------------------------------
# Pass 2: pairing and comparing

_Key = tuple[int, int]  # (frame, log time or index; occurrence among equal values)


class _SideTopicState:
    """Key generation and held (not yet paired) messages of one topic in one file."""

    def __init__(self) -> None:
        self.seen = 0
        self.last_key: _Key | None = None
        self.occurrences: dict[int, int] = {}  # frame -> messages so far, for frames that go backwards
        self.held: dict[_Key, tuple[int, Any]] = {}  # key -> (label, tree), in arrival order
        self.unmatched = _KeyTally()


class _Pairing:
    """Second pass: read both files side by side, pair messages by key and compare the pairs."""

    def __init__(self, readers: tuple[McapReader, McapReader], plans: dict[str, _TopicPlan], atol: float) -> None:
        self.readers = readers
        self.plans = plans
        self.states = {topic: (_SideTopicState(), _SideTopicState()) for topic in plans}
        self.comparisons = {topic: _TopicComparison(atol) for topic in plans}
        self.held_count = [0, 0]
        self.peak_held = 0  # most messages held at once, both files together
        self.last_time = [-1, -1]
        # Held messages of log_time topics, oldest first, so that they can be released by time.
        self.held_by_time: list[list[tuple[int, str, _Key]]] = [[], []]
        self.time_cursor = [0, 0]
        self.converter = _ProtobufConverter()

    def _messages(self, side: int) -> Iterator[tuple[int, str, Any]]:
        reader = self.readers[side]
        for schema, channel, message in reader.iter_raw(list(self.plans)):
            decoded = reader.decode(schema, channel, message)
            if isinstance(decoded, ProtobufMessage):
                decoded = self.converter.convert(decoded)
            yield message.log_time, channel.topic, decoded

    def run(self) -> None:
        """Pair and compare every message; whatever is still held at the end is unmatched."""
        streams = (self._messages(0), self._messages(1))
        heads = [next(streams[0], None), next(streams[1], None)]
        total = sum(scan.count for plan in self.plans.values() for scan in plan.scans)

        def steps() -> Iterator[None]:
            while heads[0] is not None or heads[1] is not None:
                if heads[0] is None:
                    side = 1
                elif heads[1] is None:
                    side = 0
                else:
                    # Advance the file holding fewer unmatched messages (it is behind); on a tie the earlier.
                    side = int((self.held_count[1], heads[1][0]) < (self.held_count[0], heads[0][0]))
                log_time, topic, tree = heads[side]
                heads[side] = next(streams[side], None)
                self._arrive(side, log_time, topic, tree)
                yield None

        for _ in progress(steps(), total, "diff: comparing"):
            pass
        for states in self.states.values():
            for side, state in enumerate(states):
                for label, _ in state.held.values():
                    state.unmatched.add(label)
                self.held_count[side] -= len(state.held)
                state.held.clear()

    def _key(self, side: int, plan: _TopicPlan, state: _SideTopicState, log_time: int, tree: Any) -> _Key:
        if plan.match == "order":
            return state.seen, 0
        if plan.match == "frame":
            value = _frame_of(tree)
            if value is None:
                raise McapFormatError(
                    f"{self.readers[side].path}: topic {plan.topic!r} changed while it was being compared"
                )
        else:
            value = log_time
        if plan.increasing:
            last = state.last_key
            return value, (last[1] + 1 if last is not None and last[0] == value else 0)
        occurrence = state.occurrences.get(value, 0)
        state.occurrences[value] = occurrence + 1
        return value, occurrence

    def _cannot_match(self, plan: _TopicPlan, other: int, other_state: _SideTopicState, key: _Key) -> bool:
        """True when the other file will not produce ``key`` on this topic (given it does not hold it)."""
        other_scan = plan.scans[other]
        if other_state.seen >= other_scan.count:
            return True
        if plan.match == "frame" and not other_scan.may_have_frame(key[0]):
            return True
        if plan.match == "log_time" and (self.last_time[other] > key[0] or not other_scan.may_have_time(key[0])):
            return True
        if plan.match == "order" and key[0] >= other_scan.count:
            return True
        return plan.increasing and other_state.last_key is not None and other_state.last_key > key

    def _release(self, side: int, topic: str, key: _Key) -> None:
        state = self.states[topic][side]
        entry = state.held.pop(key, None)
        if entry is not None:
            state.unmatched.add(entry[0])
            self.held_count[side] -= 1

    def _arrive(self, side: int, log_time: int, topic: str, tree: Any) -> None:
        other = 1 - side
        plan = self.plans[topic]
        state, other_state = self.states[topic][side], self.states[topic][other]
        key = self._key(side, plan, state, log_time, tree)
        label = key[0]
        state.seen += 1
        state.last_key = key
        self.last_time[side] = log_time
        partner = other_state.held.pop(key, None)
        if partner is not None:
            self.held_count[other] -= 1
            a, b = (tree, partner[1]) if side == 0 else (partner[1], tree)
            self.comparisons[topic].compare(label, a, b)
        elif self._cannot_match(plan, other, other_state, key):
            state.unmatched.add(label)
        else:
            state.held[key] = (label, tree)
            self.held_count[side] += 1
            self.peak_held = max(self.peak_held, self.held_count[0] + self.held_count[1])
            if plan.match == "log_time":
                self.held_by_time[side].append((log_time, topic, key))
        # This file has now passed ``key`` on the topic, and ``log_time`` on every topic: what the other
        # file holds below them can no longer be paired.
        if plan.increasing:
            while other_state.held:
                oldest = next(iter(other_state.held))
                if oldest >= key:
                    break
                self._release(other, topic, oldest)
        queue, cursor = self.held_by_time[other], self.time_cursor[other]
        while cursor < len(queue) and queue[cursor][0] < log_time:
            _, held_topic, held_key = queue[cursor]
            self._release(other, held_topic, held_key)
            cursor += 1
        if cursor > 1024 and 2 * cursor > len(queue):  # forget the released prefix now and then
            del queue[:cursor]
            cursor = 0
        self.time_cursor[other] = cursor


# --------------------------------------------------------------------------------------------------
# Public API


def _check_arguments(topics: Sequence[str] | str | None, atol: float) -> tuple[list[str] | None, float]:
    if isinstance(atol, bool) or not isinstance(atol, int | float | np.floating | np.integer):
        raise DiffError(f"--atol must be a number, got {atol!r}")
    atol = float(atol)
    if not math.isfinite(atol) or atol < 0:
        raise DiffError(f"--atol must be a finite number >= 0, got {atol!r}")
    if topics is None:
        return None, atol
    globs = [topics] if isinstance(topics, str) else list(topics)
    if not globs:
        return None, atol
    for glob in globs:
        if not isinstance(glob, str) or not glob.strip():
            raise DiffError(f"--topics: empty or non-text glob {glob!r}")
    return globs, atol


def _schemas(reader: McapReader) -> dict[str, SchemaInfo]:
    """Schema of the first channel of every topic (without the digest, known after the first pass)."""
    schemas: dict[str, SchemaInfo] = {}
    for info in reader.channels():
        schemas.setdefault(info.topic, SchemaInfo(info.schema_name, info.schema_encoding, info.message_encoding))
    return schemas


def diff_files(a: str | Path, b: str | Path, topics: list[str] | None = None, atol: float = 0.0) -> DiffReport:
    """Compare two MCAP files topic by topic, numerically.

    Parameters
    ----------
    a, b : path
        The two files (any MCAP files; typically ``run.mcap`` outputs of two pipeline runs).
    topics : list of str, optional
        ``fnmatch`` globs (case-sensitive, e.g. ``"/hand/*"``); only topics matching one of them are
        compared. Each glob must match a topic of A or B. None or empty: every topic.
    atol : float
        Absolute tolerance: a numeric leaf differs when ``|a - b| > atol`` (0: exact comparison).

    Returns
    -------
    report : DiffReport
        ``report.equal`` is True when both files have the same (selected) topics with compatible
        schemas and equal counts, every message is paired, no numeric difference exceeds ``atol`` and
        every non-numeric leaf is equal.

    Raises
    ------
    McapFormatError
        A file is missing, not MCAP, truncated or corrupt, or a message does not decode.
    DiffError
        ``atol`` is negative or not finite, or a glob is empty or matches no topic.

    Notes
    -----
    Two streaming passes over each file; memory is bounded as described in the module docstring.
    """
    globs, atol = _check_arguments(topics, atol)
    readers = (McapReader(a), McapReader(b))
    schemas = (_schemas(readers[0]), _schemas(readers[1]))
    all_topics = sorted(set(schemas[0]) | set(schemas[1]))
    if globs is None:
        selected = all_topics
    else:
        for glob in globs:
            if not any(fnmatch.fnmatchcase(topic, glob) for topic in all_topics):
                raise DiffError(
                    f"--topics {glob!r} matches none of the {len(all_topics)} topics of {readers[0].path} "
                    f"and {readers[1].path}"
                )
        selected = [topic for topic in all_topics if any(fnmatch.fnmatchcase(topic, glob) for glob in globs)]
    log.info("diff %s vs %s: %d topics, atol %g", readers[0].path, readers[1].path, len(selected), atol)
    plans = _scan_files(readers, selected)
    pairing = _Pairing(readers, plans, atol)
    pairing.run()
    results = []
    for topic in selected:
        plan = plans[topic]
        comparison = pairing.comparisons[topic]
        state_a, state_b = pairing.states[topic]
        statistics = comparison.statistics
        schema_a, schema_b = (
            replace(side[topic], sha256=scan.schema_sha256) if topic in side else None
            for side, scan in zip(schemas, plan.scans, strict=True)
        )
        results.append(
            TopicDiff(
                topic=topic,
                match=plan.match,
                schema_a=schema_a,
                schema_b=schema_b,
                count_a=plan.scans[0].count,
                count_b=plan.scans[1].count,
                matched=comparison.matched,
                only_in_a=state_a.unmatched.count,
                only_in_a_keys=state_a.unmatched.keys,
                only_in_b=state_b.unmatched.count,
                only_in_b_keys=state_b.unmatched.keys,
                leaves_compared=statistics.count,
                max_abs_diff=statistics.max if statistics.count else None,
                max_abs_diff_at=comparison.max_at,
                median_abs_diff=statistics.median(),
                median_exact=statistics.exact,
                leaves_over_atol=comparison.leaves_over_atol,
                differing_messages=comparison.differing.count,
                differing_keys=comparison.differing.keys,
                null_vs_value=comparison.null_vs_value,
                missing_fields=comparison.missing_fields,
                value_mismatches=comparison.value_mismatches,
                bytes_compared=comparison.bytes_compared,
                bytes_differing_messages=comparison.bytes_differing_messages,
                examples=comparison.examples,
            )
        )
    report = DiffReport(str(readers[0].path), str(readers[1].path), atol, globs, results, pairing.peak_held)
    log.info("diff: %s", "equal" if report.equal else f"{sum(not t.equal for t in results)} topics differ")
    return report


# --------------------------------------------------------------------------------------------------
# Text output


def _number(value: float | None, exact: bool = True) -> str:
    if value is None:
        return "-"
    text = "0" if value == 0 else f"{value:.4g}"
    return text if exact else f"~{text}"


def _keys(count: int, keys: list[int]) -> str:
    shown = keys[:_TEXT_KEYS]
    listed = ", ".join(str(key) for key in shown)
    return listed + (f", ... ({count} in all)" if count > len(shown) else "")


def format_report(report: DiffReport) -> str:
    """Human-readable report: a summary table, then details of every topic that is not equal."""
    header = ["topic", "match", "count A", "count B", "only in A", "only in B", "max abs diff", "median abs diff",
              "frames over tol", "status"]
    rows = [
        [
            topic.topic,
            topic.match,
            str(topic.count_a) if topic.in_a else "-",
            str(topic.count_b) if topic.in_b else "-",
            str(topic.only_in_a),
            str(topic.only_in_b),
            _number(topic.max_abs_diff),
            _number(topic.median_abs_diff, topic.median_exact),
            str(topic.differing_messages),
            topic.status,
        ]
        for topic in report.topics
    ]
    widths = [max(len(row[column]) for row in [header, *rows]) for column in range(len(header))]
    numeric = set(range(2, 9))

    def line(cells: list[str]) -> str:
        return "  ".join(
            cell.rjust(width) if column in numeric else cell.ljust(width)
            for column, (cell, width) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    lines = [f"A: {report.a}", f"B: {report.b}", f"atol: {report.atol:g}"]
    if report.topic_globs is not None:
        lines.append(f"topics: {' '.join(report.topic_globs)}")
    lines += ["", line(header), line(["-" * width for width in widths])]
    lines += [line(row) for row in rows]
    differing = [topic for topic in report.topics if not topic.equal]
    for topic in differing:
        lines += ["", f"{topic.topic}: {topic.status} (matched by {topic.match}; keys are {topic.key_name})"]
        if topic.schema_note:
            lines.append(f"  schema: {topic.schema_note}")
        elif topic.schema_a is not None and topic.schema_b is not None and topic.schema_a.name:
            lines.append(f"  schema: {topic.schema_a.name}")
        if topic.count_a != topic.count_b:
            lines.append(f"  messages: {topic.count_a} in A, {topic.count_b} in B, {topic.matched} paired")
        if topic.only_in_a:
            lines.append(f"  only in A ({topic.only_in_a}): {_keys(topic.only_in_a, topic.only_in_a_keys)}")
        if topic.only_in_b:
            lines.append(f"  only in B ({topic.only_in_b}): {_keys(topic.only_in_b, topic.only_in_b_keys)}")
        if topic.differing_messages:
            lines.append(
                f"  differing messages ({topic.differing_messages} of {topic.matched}): "
                f"{_keys(topic.differing_messages, topic.differing_keys)}"
            )
        if topic.leaves_compared:
            at = topic.max_abs_diff_at
            where = f" at {topic.key_name} {at.key} {at.path} ({at.a!r} vs {at.b!r})" if at and at.abs_diff else ""
            lines.append(
                f"  numeric leaves: {topic.leaves_compared}, {topic.leaves_over_atol} over atol; "
                f"max {_number(topic.max_abs_diff)}{where}; "
                f"median {_number(topic.median_abs_diff, topic.median_exact)}"
                + ("" if topic.median_exact else f" (histogram, within {MEDIAN_RELATIVE_ERROR:.2%})")
            )
        counts = [
            (topic.null_vs_value, "null vs value"),
            (topic.missing_fields, "fields on one side only"),
            (topic.value_mismatches, "non-numeric values differ"),
        ]
        details = [f"{count} {what}" for count, what in counts if count]
        if topic.bytes_compared:
            details.append(f"bytes differ in {topic.bytes_differing_messages} messages")
        if details:
            lines.append("  " + "; ".join(details))
        for example in topic.examples[:_TEXT_EXAMPLES]:
            diff = f" (|diff| {_number(example.abs_diff)})" if example.abs_diff is not None else ""
            lines.append(
                f"    {topic.key_name} {example.key} {example.path}: {example.kind} "
                f"{example.a!r} vs {example.b!r}{diff}"
            )
    lines.append("")
    if report.equal:
        lines.append(f"equal: {len(report.topics)} topics" + (f" within atol {report.atol:g}" if report.atol else ""))
    else:
        lines.append(f"DIFFERENT: {len(differing)} of {len(report.topics)} topics differ")
    return "\n".join(lines)
