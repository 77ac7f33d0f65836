"""The result of a diff: per-topic comparisons (:class:`TopicDiff`), the report (:class:`DiffReport`), its text.

:meth:`DiffReport.to_dict` is the JSON of ``mvcap diff --json``; :func:`format_report` the human-readable
table and details.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from mvcap.errors import MvcapError
from mvcap.pipeline.diff.statistics import MEDIAN_RELATIVE_ERROR

__all__ = [
    "MAX_EXAMPLES",
    "MAX_LISTED_KEYS",
    "DiffError",
    "DiffReport",
    "LeafDifference",
    "SchemaInfo",
    "TopicDiff",
    "format_report",
]


class DiffError(MvcapError):
    """Bad arguments of :func:`diff_files` (topic globs, tolerance); one line naming the option."""


#: Keys listed per topic for "only in A", "only in B" and "differing" (the counts are always complete).
MAX_LISTED_KEYS = 20
#: Example leaf differences kept per topic.
MAX_EXAMPLES = 10

_TEXT_EXAMPLES = 5  # example differences per topic in the text report (all MAX_EXAMPLES in JSON)
_TEXT_KEYS = 10  # keys per list in the text report (MAX_LISTED_KEYS in JSON)
_KEY_NAMES = {"frame": "frame", "log_time": "log time (ns)", "order": "message index", "none": "key"}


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
    atol: float = 0.0  # the tolerance its numbers were compared with
    images_compared: int = 0  # image payloads that differed as bytes and were compared by their pixels
    image_max_mean_diff: float | None = None  # largest mean |pixel difference| of those, levels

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
        if self.max_abs_diff or self.image_max_mean_diff:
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
            "atol": self.atol,
            "images_compared": self.images_compared,
            "image_max_mean_diff": _json_float(self.image_max_mean_diff),
        }


@dataclass
class DiffReport:
    """Result of :func:`~mvcap.pipeline.diff.api.diff_files`: one :class:`TopicDiff` per topic, sorted by topic name."""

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
    lines = [f"A: {report.a}", f"B: {report.b}", f"atol: {report.atol:g}"]
    if report.topic_globs is not None:
        lines.append(f"topics: {' '.join(report.topic_globs)}")
    own = [f"{topic.topic} {topic.atol:g}" for topic in report.topics if topic.atol != report.atol]
    if own:
        lines.append(f"atol per topic: {', '.join(own)}")
    lines += ["", *_summary_table(report.topics)]
    differing = [topic for topic in report.topics if not topic.equal]
    for topic in differing:
        lines += ["", *_topic_details(topic)]
    lines.append("")
    if report.equal:
        within = [topic for topic in report.topics if topic.status == "within atol"]
        lines.append(f"equal: {len(report.topics)} topics" + (f", {len(within)} within tolerance:" if within else ""))
        lines += [f"  {t.topic}: max |diff| {_number(t.max_abs_diff)} (atol {t.atol:g})"
                  + (f", images: mean |diff| up to {_number(t.image_max_mean_diff)} levels" if t.image_max_mean_diff
                     else "") for t in within]
    else:
        lines.append(f"DIFFERENT: {len(differing)} of {len(report.topics)} topics differ")
    return "\n".join(lines)


def _summary_table(topics: list[TopicDiff]) -> list[str]:
    """The table of every topic: a header, a rule and one row per topic, columns aligned."""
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
        for topic in topics
    ]
    widths = [max(len(row[column]) for row in [header, *rows]) for column in range(len(header))]
    numeric = set(range(2, 9))

    def line(cells: list[str]) -> str:
        return "  ".join(
            cell.rjust(width) if column in numeric else cell.ljust(width)
            for column, (cell, width) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    return [line(header), line(["-" * width for width in widths]), *(line(row) for row in rows)]


def _topic_details(topic: TopicDiff) -> list[str]:
    """The details of a topic that is not equal: schema, counts, unmatched and differing keys, examples."""
    lines = [f"{topic.topic}: {topic.status} (matched by {topic.match}; keys are {topic.key_name})"]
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
    if topic.images_compared:
        details.append(f"{topic.images_compared} images compared by pixel: largest mean |diff| "
                       f"{_number(topic.image_max_mean_diff)} levels")
    if details:
        lines.append("  " + "; ".join(details))
    for example in topic.examples[:_TEXT_EXAMPLES]:
        diff = f" (|diff| {_number(example.abs_diff)})" if example.abs_diff is not None else ""
        lines.append(
            f"    {topic.key_name} {example.key} {example.path}: {example.kind} "
            f"{example.a!r} vs {example.b!r}{diff}"
        )
    return lines
