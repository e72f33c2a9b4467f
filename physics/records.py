"""Bounded records of what a tracker and its controller log as they run.

A viewer is left running for hours; plain lists of per-solve and per-frame figures grew in it
without end (90 MB of Python heap per simulated hour in balance mode,
``benchmarks/bench_memory.py``). Two records bound them:

- :class:`Samples`, for figures that reports summarise (medians, percentiles, shares): every
  value up to ``capacity`` (65,536: 11 minutes of solves at 100 Hz, so every benchmark and test
  run is exact), then a uniform random sample of all values seen (reservoir sampling, Vitter's
  algorithm R, seeded so that a run reproduces); the count, the maximum and the count above a
  threshold stay exact.
- :class:`Recent`, for per-frame records that are read by frame: the newest ``keep`` entries
  (all of them when ``keep`` is None, as a whole run's result needs), with their absolute index.
"""

from __future__ import annotations

import math

import numpy as np


class Samples:
    """Up to ``capacity`` values of a stream; the count, maximum and exceedances exact.

    ``above`` is a threshold whose exceedances are counted exactly (``inf``: none counted).
    """

    def __init__(self, capacity: int = 1 << 16, *, above: float = math.inf, seed: int = 0):
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = int(capacity)
        self.above = float(above)
        self.count = 0
        self.exceed = 0
        self.max = -math.inf
        self._buf = np.empty(min(self.capacity, 1024))
        self._rng = np.random.default_rng(seed)

    def append(self, x: float) -> None:
        x = float(x)
        n = self.count
        self.count += 1
        self.exceed += x > self.above
        if x > self.max:
            self.max = x
        if n < self.capacity:
            if n == len(self._buf):   # grow geometrically up to the capacity
                grown = np.empty(min(2 * n, self.capacity))
                grown[:n] = self._buf
                self._buf = grown
            self._buf[n] = x
            return
        j = int(self._rng.integers(0, n + 1))
        if j < self.capacity:
            self._buf[j] = x

    def extend(self, xs) -> None:
        for x in xs:
            self.append(x)

    def values(self) -> np.ndarray:
        """The kept values, (min(count, capacity),): every value while count <= capacity."""
        return self._buf[:min(self.count, self.capacity)].copy()

    @property
    def exact(self) -> bool:
        """Whether every value seen is kept (quantiles of values() are then exact)."""
        return self.count <= self.capacity

    def exceed_fraction(self) -> float | None:
        """The exact share of values above ``above`` (None before any)."""
        return self.exceed / self.count if self.count else None

    def __len__(self) -> int:
        return self.count

    def __bool__(self) -> bool:
        return self.count > 0


class Recent:
    """A list that keeps its newest ``keep`` entries (None: every entry).

    Iteration, ``len`` and ``[i]`` see the kept entries, as a list would; :attr:`total` counts
    every entry appended and :meth:`at` reads one by its absolute index. Old entries go in
    chunks (when twice ``keep`` are held), so an append costs O(1) amortised.
    """

    def __init__(self, items=(), keep: int | None = None):
        if keep is not None and (int(keep) != keep or keep < 1):
            raise ValueError(f"keep must be a positive integer or None, got {keep!r}")
        self.keep = None if keep is None else int(keep)
        self._items = list(items)
        self.start = 0          # absolute index of the first kept entry
        self._trim()

    def append(self, x) -> None:
        self._items.append(x)
        if self.keep is not None and len(self._items) >= 2 * self.keep:
            self._trim()

    def _trim(self) -> None:
        if self.keep is not None and len(self._items) > self.keep:
            drop = len(self._items) - self.keep
            del self._items[:drop]
            self.start += drop

    @property
    def total(self) -> int:
        """Entries appended in all (kept or dropped)."""
        return self.start + len(self._items)

    def at(self, index: int):
        """The entry with absolute index ``index`` (0 is the first ever appended)."""
        if not self.start <= index < self.total:
            raise IndexError(f"entry {index} is not kept (kept: {self.start}..{self.total - 1})")
        return self._items[index - self.start]

    def __getitem__(self, i):
        return self._items[i]

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self):
        return iter(self._items)

    def __eq__(self, other) -> bool:
        # Compares as the list of kept entries does (a tracker's fall_times == [0.2]).
        if isinstance(other, (Recent, list, tuple)):
            return self._items == list(other)
        return NotImplemented

    __hash__ = None

    def __repr__(self) -> str:
        return f"Recent({self._items!r}, keep={self.keep}, start={self.start})"
