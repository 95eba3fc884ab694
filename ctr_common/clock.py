"""Time for periodic services: wall clock (realtime) and simulated clock (lockstep), one API.

``clock.wait(k)`` returns when tick k is due and reports how late it is. In ``realtime`` that
is the wall-clock deadline ``t0 + k T`` (sleeping until then, counting a miss when the
previous tick overran its period); in ``lockstep`` time is simulated, ``t_k = k T``, and a
tick is due as soon as its inputs have arrived (the caller waits for those), so ``wait``
returns at once. Every periodic loop reports its period, jitter and overruns
(:meth:`summary`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

__all__ = ["Clock", "LockstepClock", "RealtimeClock", "make_clock"]


@dataclass
class Clock:
    """Base: tick k is at simulated or wall time ``k * period_s`` after the start."""

    period_s: float
    stop: threading.Event = field(default_factory=threading.Event)
    misses: int = 0
    ticks: int = 0
    lateness_s: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not (self.period_s > 0):
            raise ValueError(f"period_s must be > 0, got {self.period_s}")

    def time_of(self, k: int) -> float:
        """Time of tick k (s since the start)."""
        return k * self.period_s

    def start(self) -> None:
        """Tick 0 is now."""

    def wait(self, k: int) -> tuple[float, bool]:
        """Block until tick k is due; returns (how late it is in s, whether it missed)."""
        raise NotImplementedError

    def now(self) -> float:
        """Seconds since the start on this clock."""
        raise NotImplementedError

    def summary(self) -> dict[str, float]:
        lat = sorted(self.lateness_s)
        pick = (lambda q: 1e3 * lat[min(len(lat) - 1, int(q * len(lat)))]) if lat else (
            lambda q: float("nan"))
        return {"period_ms": 1e3 * self.period_s, "ticks": self.ticks, "overruns": self.misses,
                "lateness_ms_median": pick(0.5), "lateness_ms_p99": pick(0.99)}


@dataclass
class RealtimeClock(Clock):
    """Wall clock (monotonic): sleeps until each deadline; a tick whose start is more than one
    period late counts as a miss (the previous tick overran)."""

    _t0: float = 0.0

    def start(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def wait(self, k: int) -> tuple[float, bool]:
        due = self._t0 + k * self.period_s
        late = time.monotonic() - due
        if late < 0:
            self.stop.wait(-late)
            late = max(0.0, time.monotonic() - due)
        missed = late > self.period_s
        self.ticks += 1
        self.misses += int(missed)
        self.lateness_s.append(late)
        return late, missed


@dataclass
class LockstepClock(Clock):
    """Simulated clock: tick k is at k T; due as soon as the caller's inputs for it are in."""

    _k: int = 0

    def now(self) -> float:
        return self._k * self.period_s

    def wait(self, k: int) -> tuple[float, bool]:
        self._k = k
        self.ticks += 1
        return 0.0, False


def make_clock(mode: str, period_s: float, stop: threading.Event | None = None) -> Clock:
    """The clock of a run mode ("realtime" or "lockstep")."""
    kinds = {"realtime": RealtimeClock, "lockstep": LockstepClock}
    if mode not in kinds:
        raise ValueError(f"unknown clock mode {mode!r}; choose one of {', '.join(kinds)}")
    return kinds[mode](period_s=period_s, stop=stop or threading.Event())
