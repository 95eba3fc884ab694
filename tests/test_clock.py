"""The realtime and lockstep clocks behind one API."""

from __future__ import annotations

import time

import pytest

from ctr_common.runtime.clock import LockstepClock, RealtimeClock, make_clock


def test_realtime_clock_never_early_and_skips_what_is_past():
    c = make_clock("realtime", 0.02)
    assert isinstance(c, RealtimeClock)
    c.start()
    t0 = time.monotonic()
    k, asked, skipped = 0, [], 0
    while k < 5:
        j = c.next_tick(k)
        assert j >= k and time.monotonic() >= t0 + j * 0.02 - 1e-3  # never early
        skipped += j - k
        asked.append(j)
        k = j + 1
    assert asked == sorted(set(asked))
    time.sleep(0.1)  # overrun: tick k was due at most 20 ms after the last, 0.1 s have passed
    j = c.next_tick(k)
    assert j >= k + 4  # the latest due tick, not the oldest
    skipped += j - k
    assert time.monotonic() >= t0 + j * 0.02 - 1e-3
    s = c.summary()
    assert s["skipped"] == skipped >= 4 and s["ticks"] == len(asked) + 1
    assert s["period_ms"] == 20.0
    assert abs(c.wall_of(j) - c.wall_of(0) - j * 0.02) < 1e-6


def test_lockstep_clock_is_simulated_time():
    c = make_clock("lockstep", 0.05)
    assert isinstance(c, LockstepClock)
    t0 = time.monotonic()
    for k in range(100):
        assert c.next_tick(k) == k
    assert time.monotonic() - t0 < 0.05  # no sleeping
    assert c.time_of(7) == pytest.approx(0.35) and c.now() == pytest.approx(99 * 0.05)
    assert c.summary()["skipped"] == 0


def test_bad_clock_arguments():
    with pytest.raises(ValueError, match="unknown clock mode"):
        make_clock("fast", 0.1)
    with pytest.raises(ValueError, match="period_s must be > 0"):
        make_clock("realtime", 0.0)
