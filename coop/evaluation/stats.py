"""On-line statistics of per-step series in bounded memory, so that a server's footprint does not
grow with the length of its run (coop.evaluation.metrics). No IO.

`FinalWindow`: the last `size` rows of a series of rows (a ring buffer); the summary's "final"
(maximum) and "rms" values over the last second are computed from it exactly as from the full
series, in the same order, so they are the same numbers bit for bit. (The wall-time
histograms, shared with the agents, are coop.core.stats.LogHistogram.)
"""

from __future__ import annotations

import numpy as np


class FinalWindow:
    """The last `size` rows of `width` values each (one row per step)."""

    def __init__(self, size: int, width: int) -> None:
        if size < 1:
            raise ValueError(f"a window of {size} rows")
        self._rows = np.zeros((size, width))
        self.count = 0  # rows pushed so far

    def push_rows(self, rows: np.ndarray) -> None:
        """Append rows (m, width), oldest first."""
        size = self._rows.shape[0]
        if rows.shape[0] > size:  # only the last `size` stay
            self.count += rows.shape[0] - size
            rows = rows[-size:]
        self._rows[(self.count + np.arange(rows.shape[0])) % size] = rows
        self.count += rows.shape[0]

    def values(self) -> np.ndarray:
        """(min(count, size), width): the rows in the window, oldest first (a new array)."""
        size = self._rows.shape[0]
        if self.count <= size:
            return self._rows[: self.count].copy()
        start = self.count % size
        return np.concatenate([self._rows[start:], self._rows[:start]])
