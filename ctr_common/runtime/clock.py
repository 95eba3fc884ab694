"""Time for periodic services: wall clock (realtime) and simulated clock (lockstep), one API.

A periodic loop asks ``k = clock.next_tick(k)`` for the tick to run next and then does its
work for tick k. In ``realtime`` that blocks until tick k is due on the wall clock
(``t0 + k T``, monotonic); a loop that fell behind (its last tick overran, or the machine was
not running it) gets the latest tick already due instead, and the ticks it skips are counted:
a controller acts on the newest time, it does not replay the past in a burst. In ``lockstep``
time is simulated, ``t_k = k T``, and a tick is due as soon as its inputs have arrived (the
caller waits for those), so ``next_tick`` returns k at once. Every periodic loop reports its
period, skipped ticks and lateness (:meth:`summary`).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

from ctr_common.runtime.buffers import FloatRing

__all__ = ["Clock", "LockstepClock", "RealtimeClock", "make_clock"]


@dataclass
class Clock:
    """Base: tick k is at simulated or wall time ``k * period_s`` after the start."""

    period_s: float
    stop: threading.Event = field(default_factory=threading.Event)
    skipped: int = 0
    ticks: int = 0
    # the latest ticks' lateness, allocated once (a deque of Python floats grew 3.2 MB in a
    # driver at 200 Hz before it was full)
    lateness_s: FloatRing = field(default_factory=lambda: FloatRing(100_000))

    def __post_init__(self) -> None:
        if not (self.period_s > 0):
            raise ValueError(f"period_s must be > 0, got {self.period_s}")

    def time_of(self, k: int) -> float:
        """Time of tick k (s since the start)."""
        return k * self.period_s

    def start(self) -> None:
        """Tick 0 is now."""

    def next_tick(self, k: int) -> int:
        """Block until tick k is due; return the tick to run (k, or a later one already due)."""
        raise NotImplementedError

    def now(self) -> float:
        """Seconds since the start on this clock."""
        raise NotImplementedError

    def wall_of(self, k: int) -> float:
        """Wall-clock time (``time.time()``, s) at which tick k is due: for the record only (a
        wall clock can be stepped; nothing is decided on it)."""
        raise NotImplementedError

    def due_monotonic(self, k: int) -> float:
        """``time.monotonic()`` (s) at which tick k is due: what lateness and deadlines are
        measured against (lockstep: when tick k was asked for)."""
        raise NotImplementedError

    def summary(self) -> dict[str, float]:
        lat = sorted(self.lateness_s.values().tolist())
        pick = (lambda q: 1e3 * lat[min(len(lat) - 1, int(q * len(lat)))]) if lat else (
            lambda q: float("nan"))
        return {"period_ms": 1e3 * self.period_s, "ticks": self.ticks, "skipped": self.skipped,
                "lateness_ms_median": pick(0.5), "lateness_ms_p99": pick(0.99)}


@dataclass
class RealtimeClock(Clock):
    """Wall clock (monotonic): sleeps until tick k is due; if later ticks are due already,
    runs the latest of them and counts the others as skipped."""

    _t0: float = 0.0
    _wall0: float = 0.0

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._wall0 = time.time()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def wall_of(self, k: int) -> float:
        return self._wall0 + k * self.period_s

    def due_monotonic(self, k: int) -> float:
        return self._t0 + k * self.period_s

    def next_tick(self, k: int) -> int:
        now = time.monotonic() - self._t0
        latest = math.floor(now / self.period_s + 1e-9)
        if latest > k:
            self.skipped += latest - k
            k = latest
        else:
            due = k * self.period_s
            if due > now:
                self.stop.wait(due - now)
        self.ticks += 1
        self.lateness_s.append(max(0.0, time.monotonic() - self._t0 - k * self.period_s))
        return k


@dataclass
class LockstepClock(Clock):
    """Simulated clock: tick k is at k T; due as soon as the caller's inputs for it are in."""

    _k: int = 0
    _asked: float = 0.0

    def now(self) -> float:
        return self._k * self.period_s

    def wall_of(self, k: int) -> float:
        return time.time()  # no wall-clock deadline: a tick is due when it is asked for

    def due_monotonic(self, k: int) -> float:
        return self._asked

    def next_tick(self, k: int) -> int:
        self._k = k
        self._asked = time.monotonic()
        self.ticks += 1
        return k


def make_clock(mode: str, period_s: float, stop: threading.Event | None = None) -> Clock:
    """The clock of a run mode ("realtime" or "lockstep")."""
    kinds = {"realtime": RealtimeClock, "lockstep": LockstepClock}
    if mode not in kinds:
        raise ValueError(f"unknown clock mode {mode!r}; choose one of {', '.join(kinds)}")
    return kinds[mode](period_s=period_s, stop=stop or threading.Event())
