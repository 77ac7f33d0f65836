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

Modules
-------
- :mod:`~mvcap.pipeline.diff.api`: :func:`diff_files`, the entry point (arguments, topic selection, the report).
- :mod:`~mvcap.pipeline.diff.matching`: the two passes: per-topic index and matching mode, pairing by key.
- :mod:`~mvcap.pipeline.diff.comparison`: the comparison of the matched pairs of one topic.
- :mod:`~mvcap.pipeline.diff.trees`: messages as comparable trees (protobuf to dicts, numeric blocks, paths).
- :mod:`~mvcap.pipeline.diff.statistics`: :class:`AbsDiffStatistics`, the running maximum and median.
- :mod:`~mvcap.pipeline.diff.report`: :class:`TopicDiff`, :class:`DiffReport` and :func:`format_report`.

The names above are importable from this package (``from mvcap.pipeline.diff import diff_files``).
"""

from mvcap.pipeline.diff.api import DiffError, diff_files
from mvcap.pipeline.diff.report import (
    MAX_EXAMPLES,
    MAX_LISTED_KEYS,
    DiffReport,
    LeafDifference,
    SchemaInfo,
    TopicDiff,
    format_report,
)
from mvcap.pipeline.diff.statistics import (
    MEDIAN_BINS_PER_OCTAVE,
    MEDIAN_EXACT_LIMIT,
    MEDIAN_RELATIVE_ERROR,
    AbsDiffStatistics,
)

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
