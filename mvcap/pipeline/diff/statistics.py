"""Running statistics of absolute differences (:class:`AbsDiffStatistics`): count, exact maximum, bounded median."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["MEDIAN_BINS_PER_OCTAVE", "MEDIAN_EXACT_LIMIT", "MEDIAN_RELATIVE_ERROR", "AbsDiffStatistics"]

#: Numeric leaves per topic up to which the median absolute difference is exact.
MEDIAN_EXACT_LIMIT = 65_536
#: Histogram resolution of the approximate median: bins per factor of two.
MEDIAN_BINS_PER_OCTAVE = 64
#: Bound on ``|approximate - exact| / exact`` of the median once a topic exceeds :data:`MEDIAN_EXACT_LIMIT`.
MEDIAN_RELATIVE_ERROR = 2.0 ** (1.0 / (2 * MEDIAN_BINS_PER_OCTAVE)) - 1.0

_HISTOGRAM_BATCH = 65_536  # values buffered before they are binned (approximate median)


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


