"""The realtime and lockstep clocks behind one API."""

from __future__ import annotations

import time

import pytest

from ctr_common.clock import LockstepClock, RealtimeClock, make_clock


def test_realtime_clock_keeps_deadlines_and_counts_overruns():
    c = make_clock("realtime", 0.02)
    assert isinstance(c, RealtimeClock)
    c.start()
    t0 = time.monotonic()
    for k in range(5):
        c.wait(k)
        assert time.monotonic() >= t0 + k * 0.02 - 1e-3  # never early
    time.sleep(0.1)  # overrun: tick 5 was due at 0.1 s, we are past 0.18 s
    late, missed = c.wait(5)
    assert missed and late > 0.02
    s = c.summary()
    assert s["ticks"] == 6 and s["overruns"] >= 1 and s["period_ms"] == 20.0


def test_lockstep_clock_is_simulated_time():
    c = make_clock("lockstep", 0.05)
    assert isinstance(c, LockstepClock)
    t0 = time.monotonic()
    for k in range(100):
        assert c.wait(k) == (0.0, False)
    assert time.monotonic() - t0 < 0.05  # no sleeping
    assert c.time_of(7) == pytest.approx(0.35) and c.now() == pytest.approx(99 * 0.05)


def test_bad_clock_arguments():
    with pytest.raises(ValueError, match="unknown clock mode"):
        make_clock("fast", 0.1)
    with pytest.raises(ValueError, match="period_s must be > 0"):
        make_clock("realtime", 0.0)
