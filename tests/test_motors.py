"""Driver-side safety: limits and tip order whatever is sent, speed limits, the watchdog."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from ctr_common.control.limits import LimitKind
from ctr_common.hardware.safety import DriverSafety
from tests.builders import KHADEM

Q0 = np.array(KHADEM.start_q)


def _safe(q: np.ndarray) -> bool:
    lo, hi = KHADEM.limits.bounds(q[:3])
    tips = q[:3] + KHADEM.lengths
    return bool(np.all(q[:3] >= lo - 1e-12) and np.all(q[:3] <= hi + 1e-12)
                and tips[0] >= tips[1] - 1e-12 and tips[1] >= tips[2] - 1e-12)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6), min_size=1,
                max_size=20), st.sampled_from([0.0, 0.0005]))
def test_never_moves_outside_the_limits(steps, clearance_m):
    """Commands within the reach of the watchdog time (steps in units of it), from the set-point
    (as controllers integrate them) or from the start (a drifting controller)."""
    d = DriverSafety(KHADEM, Q0, clearance_m=clearance_m)
    t = 0.0
    for i, c in enumerate(steps):
        d.command((d.q if i % 2 else Q0) + np.array(c) * d.reach, t)
        for _ in range(5):
            t += 0.005
            q = d.advance(0.005, t)
            assert _safe(q)


def test_speed_limit_and_exact_arrival():
    """At the speed caps alone (accelerations far above them), every joint moves the same
    fraction of the way a pass, the one the slowest allows: the rotation's 0.03 of 0.3 rad."""
    d = DriverSafety(KHADEM, Q0, max_speed_beta_m_s=0.05, max_speed_alpha_rad_s=3.0, watchdog_s=0.1,
                     max_accel_beta_m_s2=1e6, max_accel_alpha_rad_s2=1e6)
    target = Q0 + np.array([0.0, 0.0, 0.004, 0.0, 0.0, 0.3])   # reach: 5 mm, 0.3 rad
    d.command(target, 0.0)
    q1 = d.advance(0.01, 0.01)
    np.testing.assert_allclose(q1 - Q0, [0, 0, 0.0004, 0, 0, 0.03], atol=1e-15)
    for k in range(30):
        d.command(target, 0.01 * (k + 2))
        d.advance(0.01, 0.01 * (k + 2))
    assert np.array_equal(d.q, target)


def test_watchdog_holds_and_faults_after_100_ms():
    d = DriverSafety(KHADEM, Q0, watchdog_s=0.1)
    assert d.state == "DISABLED"
    d.command(Q0 + np.array([0, 0, 0.004, 0, 0, 0]), 0.0)
    t = 0.0
    while d.state == "ENABLED":
        t += 0.005
        d.advance(0.005, t)
    assert d.state == "FAULT" and "watchdog" in d.reason
    assert 0.1 < d.hold_since_s - d.last_command_s <= 0.1 + 0.005 + 1e-9
    held = d.q.copy()
    for _ in range(10):
        t += 0.005
        assert np.array_equal(d.advance(0.005, t), held)  # holds position
    (refused,) = d.command(np.array([np.nan] * 6), t)
    assert refused.kind == LimitKind.REFUSED and str(refused).startswith("refused")
    assert "FAULT latched: no valid command" in str(refused) and "reset needed" in str(refused)
    assert d.state == "FAULT"
