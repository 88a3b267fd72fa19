"""On-line order statistics in fixed memory: `LogHistogram`, counts of positive samples (wall
times [us]) in logarithmic bins, for the median and the 99th percentile of a run's step and
command times without keeping every sample (the server's node, physics_server.node, and every
agent's, agents.node). A quantile is numpy's to half the bin's relative width: each sample is
known to within a factor 10**(1 / (2 BINS_PER_DECADE)) = 1.0023 (0.23 %), and so is a
quantile, which interpolates between two of them. No IO.
"""

from __future__ import annotations

import math

import numpy as np

BINS_PER_DECADE = 500  # LogHistogram resolution: bins are 10**(1/500) = 1.0046 wide
HISTOGRAM_LOW = 1e-1  # [us] the first bin's lower edge (anything below is counted in it)
HISTOGRAM_DECADES = 9  # up to 1e8 us = 100 s (anything above is counted in the last bin)


class LogHistogram:
    """Counts of samples in logarithmic bins from HISTOGRAM_LOW over HISTOGRAM_DECADES decades,
    BINS_PER_DECADE bins a decade, with the exact minimum and maximum: fixed memory (36 kB of
    counts, and at most PENDING samples waiting) however many samples. Samples wait in a list
    and are binned PENDING at a time (one array operation instead of one per sample). Units
    are the caller's (the node's: [us])."""

    PENDING = 1024

    def __init__(self) -> None:
        self._counts = np.zeros(BINS_PER_DECADE * HISTOGRAM_DECADES, np.int64)
        self._pending: list[float] = []
        self._count = 0
        self._min = math.inf
        self._max = -math.inf

    def add(self, value: float) -> None:
        """Count one sample (NaN: ignored, a missing value; <= 0: in the first bin)."""
        self._pending.append(value)
        if len(self._pending) >= self.PENDING:
            self._fold()

    def _fold(self) -> None:
        if not self._pending:
            return
        v = np.asarray(self._pending, float)
        self._pending.clear()
        v = v[~np.isnan(v)]
        if not v.size:
            return
        with np.errstate(divide="ignore", invalid="ignore"):  # log10 of 0 or less: -inf, nan
            position = np.log10(v / HISTOGRAM_LOW) * BINS_PER_DECADE
        bins = np.clip(np.nan_to_num(position, nan=0.0), 0, self._counts.size - 1).astype(np.int64)
        self._counts += np.bincount(bins, minlength=self._counts.size)
        self._count += v.size
        self._min = min(self._min, float(v.min()))
        self._max = max(self._max, float(v.max()))

    @property
    def count(self) -> int:
        """Samples counted (NaNs excluded)."""
        self._fold()
        return self._count

    def _value_at(self, rank: int) -> float:
        """The sample of 0-based rank `rank` in sorted order, as its bin's geometric centre
        (clamped to the exact minimum and maximum)."""
        b = int(np.searchsorted(np.cumsum(self._counts), rank, side="right"))
        centre = HISTOGRAM_LOW * 10.0 ** ((b + 0.5) / BINS_PER_DECADE)
        return min(max(centre, self._min), self._max)

    def percentile(self, q: float) -> float:
        """The q-th percentile [0, 100] as numpy's default (linear between the samples of the
        two nearest ranks), each sample known to its bin; NaN with no samples."""
        if not self.count:
            return math.nan
        rank = q / 100.0 * (self._count - 1)
        lo = math.floor(rank)
        low = self._value_at(lo)
        return low if rank == lo else low + (rank - lo) * (self._value_at(lo + 1) - low)

    def median(self) -> float:
        return self.percentile(50.0)
