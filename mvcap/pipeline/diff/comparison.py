"""The comparison of matched message pairs of one topic, leaf by leaf or array by array (:class:`_TopicComparison`).

Numbers by absolute difference (feeding the per-topic maximum and median), ``null``/NaN against a value,
fields present on one side only, strings/booleans/other values by equality and bytes by equality.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mvcap.pipeline.diff.report import MAX_EXAMPLES, MAX_LISTED_KEYS, LeafDifference
from mvcap.pipeline.diff.statistics import AbsDiffStatistics
from mvcap.pipeline.diff.trees import (
    _ABSENT,
    _Blob,
    _Image,
    _is_null,
    _is_number,
    _numeric_block,
    _NumericBlock,
    _path_text,
    _preview,
    image_mean_difference,
)

# Lists shorter than this are walked leaf by leaf; longer ones are tried as numeric arrays first.
_ARRAY_MIN_LENGTH = 16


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

    def __init__(self, atol: float, image_tolerance: float | None = None) -> None:
        self.atol = atol
        self.image_tolerance = image_tolerance  # mean |pixel difference| (levels) within which images are equal
        self.images_compared = 0
        self.image_max_mean_diff: float | None = None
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
        scalar_paths: list[tuple | None] = []
        scalar_diffs: list[float] = []
        scalar_values: list[tuple[Any, Any]] = []
        arrays: list[tuple[tuple | None, _NumericBlock, _NumericBlock, np.ndarray]] = []  # path, a, b, |a-b|
        # Non-numeric differences and numeric ones beyond atol.
        differences, bytes_differ = self._walk(key, a, b, scalar_paths, scalar_diffs, scalar_values, arrays)
        differences += self._numeric(key, scalar_paths, scalar_diffs, scalar_values, arrays)
        if bytes_differ:
            self.bytes_differing_messages += 1
        if differences:
            self.differing.add(key)

    def _walk(
        self,
        key: int,
        a: Any,
        b: Any,
        scalar_paths: list[tuple | None],
        scalar_diffs: list[float],
        scalar_values: list[tuple[Any, Any]],
        arrays: list[tuple[tuple | None, _NumericBlock, _NumericBlock, np.ndarray]],
    ) -> tuple[int, bool]:
        """Walk both trees: count the non-numeric differences, collect the numeric ones (scalars and arrays).

        One loop over an explicit stack, with the state in locals: this is the per-leaf hot path of a diff.
        Returns the number of non-numeric differences (null mismatches, missing fields, values, bytes) and
        whether a bytes field differs.
        """
        differences = 0
        bytes_differ = False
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
                differences += self._list_pair(key, path, x, y, stack, arrays)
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
                if x != y and self._images_within_tolerance(x, y):
                    continue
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
        return differences, bytes_differ

    def _images_within_tolerance(self, x: Any, y: Any) -> bool:
        """Two different image payloads whose decoded pixels differ by at most the image tolerance on average."""
        if self.image_tolerance is None or not (isinstance(x, _Image) and isinstance(y, _Image)):
            return False
        self.images_compared += 1
        mean = image_mean_difference(x, y)
        self.image_max_mean_diff = max(mean, self.image_max_mean_diff or 0.0)
        return mean <= self.image_tolerance

    def _list_pair(
        self,
        key: int,
        path: tuple | None,
        x: list,
        y: list,
        stack: list[tuple[tuple | None, Any, Any]],
        arrays: list[tuple[tuple | None, _NumericBlock, _NumericBlock, np.ndarray]],
    ) -> int:
        """Two lists of the walk: compared as numeric blocks when both are, else their items go on ``stack``.

        Returns the null mismatches of the blocks (0 when the items were pushed instead).
        """
        if len(x) == len(y) and len(x) >= _ARRAY_MIN_LENGTH:
            x_block = _numeric_block(x)
            y_block = _numeric_block(y) if x_block is not None else None
            if y_block is not None and x_block.compatible(y_block):
                return self._compare_blocks(key, path, x_block, y_block, arrays)
        for index in range(max(len(x), len(y)) - 1, -1, -1):
            stack.append(
                (
                    (path, index),
                    x[index] if index < len(x) else _ABSENT,
                    y[index] if index < len(y) else _ABSENT,
                )
            )
        return 0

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


