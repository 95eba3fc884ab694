"""Numeric buffers for long runs: memory that stays flat (:class:`FloatRing`) or grows by the
bytes of the data alone (:class:`RowTable`).

A Python list or deque of floats or small arrays costs 32-300 bytes an entry for 8-176 bytes
of data. Over a 10 min realtime run that was most of what the services grew: a driver's clock
kept the lateness of its last 100 000 ticks as Python floats (3.2 MB, 8 min at 200 Hz), and
the launcher one small array per control step (about 600 bytes a step with its truth row).
"""

from __future__ import annotations

import numpy as np

__all__ = ["FloatRing", "RowTable"]


class FloatRing:
    """The latest ``capacity`` rows of ``width`` floats, in a buffer allocated once.

    ``append`` overwrites the oldest row once full; ``values()`` returns the kept rows, oldest
    first, as a new (n, width) array (``(n,)`` when ``width`` is 1).
    """

    def __init__(self, capacity: int, width: int = 1, dtype: type = np.float64) -> None:
        if capacity < 1 or width < 1:
            raise ValueError(f"capacity and width must be >= 1, got {capacity}, {width}")
        self._a = np.zeros((capacity, width), dtype=dtype)
        self._n = 0  # rows appended in all

    def append(self, *row: float) -> None:
        """Keep one row (``width`` numbers)."""
        if len(row) != self._a.shape[1]:
            raise ValueError(f"a row of this ring has {self._a.shape[1]} numbers, got "
                             f"{len(row)}")
        self._a[self._n % self._a.shape[0]] = row
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, self._a.shape[0])

    def clear(self) -> None:
        self._n = 0

    def values(self) -> np.ndarray:
        cap = self._a.shape[0]
        if self._n <= cap:
            out = self._a[: self._n].copy()
        else:
            i = self._n % cap
            out = np.concatenate([self._a[i:], self._a[:i]])
        return out[:, 0] if out.shape[1] == 1 else out


class RowTable:
    """A growing table of float64 rows of ``width`` columns, kept in blocks of ``block`` rows
    (no copy as it grows; 8 bytes a value). ``append`` returns the row's index, ``set`` writes
    a row again, ``array()`` returns all rows as one (n, width) array."""

    def __init__(self, width: int, block: int = 4096) -> None:
        if width < 1 or block < 1:
            raise ValueError(f"width and block must be >= 1, got {width}, {block}")
        self.width = int(width)
        self._block = int(block)
        self._blocks: list[np.ndarray] = []
        self._n = 0

    def append(self, row: np.ndarray | list[float]) -> int:
        i = self._n
        b, r = divmod(i, self._block)
        if b == len(self._blocks):
            self._blocks.append(np.full((self._block, self.width), np.nan))
        self._blocks[b][r] = row
        self._n += 1
        return i

    def set(self, i: int, row: np.ndarray | list[float]) -> None:
        if not 0 <= i < self._n:
            raise IndexError(f"row {i} of a table of {self._n}")
        b, r = divmod(i, self._block)
        self._blocks[b][r] = row

    def __len__(self) -> int:
        return self._n

    def array(self) -> np.ndarray:
        if not self._blocks:
            return np.zeros((0, self.width))
        return np.concatenate(self._blocks)[: self._n]
