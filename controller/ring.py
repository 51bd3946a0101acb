"""One fixed-size ring of float samples: the newest ``size`` values of one quantity, written
in place (no allocation per sample), so a long run keeps bounded memory. The daemon's timing
statistics (controller/daemon/metrics.py) and the plant node's (hil/plant_node.py) both keep
theirs in it."""

from __future__ import annotations

import operator

import numpy as np


class Ring:
    """The newest ``size`` float64 samples, oldest first on read. Allocated and filled (NaN)
    at creation, so every page is touched then: the resident size does not creep while the
    ring fills (a stall source inside User-Mode Linux, where page faults are dear)."""

    __slots__ = ("buf", "i")

    def __init__(self, size: int) -> None:
        try:
            n = -1 if isinstance(size, bool) else operator.index(size)
        except TypeError:
            n = -1
        if n < 1:
            raise ValueError(f"ring size must be an integer >= 1, got {size!r}")
        self.buf = np.full(n, np.nan)
        self.i = 0  # samples put so far (the next one goes to i mod size)

    def put(self, x: float) -> None:
        """Add sample ``x``, overwriting the oldest once the ring is full."""
        self.buf[self.i % self.buf.shape[0]] = x
        self.i += 1

    append = put  # list-like name (the plant node's rings)

    def __len__(self) -> int:
        return min(self.i, self.buf.shape[0])

    def values(self) -> np.ndarray:
        """A copy of the kept samples, oldest first."""
        size = self.buf.shape[0]
        if self.i <= size:
            return self.buf[:self.i].copy()
        k = self.i % size
        return np.concatenate([self.buf[k:], self.buf[:k]])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        v = self.values()
        return v if dtype is None else v.astype(dtype)
