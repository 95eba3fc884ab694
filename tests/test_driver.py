"""The one driver loop (MotorDriver) over ideal axes: lockstep answers, realtime motion."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from ctr_common.hardware.driver import MotorDriver
from ctr_common.hardware.sim_axes import SimAxes
from ctr_common.runtime.messages import JointCommand
from ctr_common.runtime.states import DriverState
from tests.builders import KHADEM

Q0 = np.array(KHADEM.start_q)


def _driver(lockstep: bool, **kw) -> tuple[MotorDriver, list, list]:
    joints, statuses = [], []
    d = MotorDriver(KHADEM, SimAxes(Q0), control_period_s=0.05, loop_period_s=0.005,
                    max_speed_beta_m_s=0.05, max_speed_alpha_rad_s=3.0,
                    watchdog_s=kw.get("watchdog_s", 0.1), lockstep=lockstep,
                    publish_joints=joints.append, publish_status=statuses.append,
                    log=logging.getLogger("test-driver"))
    d.open()
    return d, joints, statuses


def _wait(pred, timeout=5.0):
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.001)


def test_lockstep_answers_each_command_with_its_own_tick_and_speed_limited_motion():
    d, joints, _ = _driver(lockstep=True)
    stop = threading.Event()
    th = threading.Thread(target=d.run, args=(stop,), daemon=True)
    th.start()
    try:
        _wait(lambda: len(joints) == 1)
        assert joints[0].tick == -1 and np.array_equal(joints[0].q, Q0)
        # beyond one period's reach, within the watchdog time's (5 mm, 0.3 rad)
        target = Q0 + np.array([0.004, 0.0, 0.0, 0.25, 0.0, 0.0])
        for k in range(3):
            d.on_command(JointCommand(q=target, tick=k, t_sim=0.05 * k))
            _wait(lambda k=k: len(joints) == k + 2)
            js = joints[-1]
            assert js.tick == k and js.cmd_tick == k and js.state == DriverState.ENABLED
            # the set-point goes straight to the target, the fraction a pass that the slowest
            # joint allows: the rotation's 0.15 of 0.25 rad (3 rad/s for 50 ms) at the first
            # tick; from that speed it can stop at the target within the second
            expected = Q0 + min(1.0, 0.6 * (k + 1)) * (target - Q0)
            np.testing.assert_allclose(js.q, expected, atol=1e-12)
            np.testing.assert_array_equal(js.setpoint, target)
    finally:
        stop.set()
        th.join(timeout=5)
    assert not th.is_alive()


def test_realtime_motion_after_a_stall_is_capped_at_the_watchdog_time():
    """A loop that comes round late moves the axes for the time that passed, but never for
    longer than the watchdog: the set-point does not leap ahead after a stall. (Targets are
    never farther than the watchdog time's reach, 0.3 rad here, plus 1 %, or are refused.)"""
    d, _, _ = _driver(lockstep=False, watchdog_s=0.1)
    d.now = lambda: 1.0  # the driver's clock stands still: no time passes between the calls
    target = Q0 + np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0])
    d.on_command(JointCommand(q=target, tick=0))
    d._period(k=10, k_last=0)   # 50 ms of skipped periods: 0.15 rad at 3 rad/s
    assert d.safety.q[3] - Q0[3] == pytest.approx(3.0 * 0.05, abs=1e-12)
    q1 = d.safety.q.copy()
    d.on_command(JointCommand(q=q1 + np.array([0, 0, 0, 0.3 * 1.005, 0, 0]), tick=1))
    d._period(k=210, k_last=10)  # 1 s of skipped periods: moved for 0.1 s, not 1 s
    # ... and paced: the command came just now, so the 0.3 rad are to be covered by when the
    # next is due (50 ms on), at one speed: 0.1 / 0.15 of the way this pass, 2 rad/s < 3
    assert d.safety.q[3] - q1[3] == pytest.approx(0.3 * 1.005 * 0.1 / 0.15, abs=1e-12)
    assert d.safety.state == DriverState.ENABLED
