"""The controller's choice of the set-point a command is integrated from."""

from __future__ import annotations

import numpy as np

from ctr_common.control.setpoint import DRIVER_ANSWER_S, set_point
from ctr_common.runtime.messages import JointCommand, JointState

T = 0.01
Q = np.array([-0.28, -0.20, -0.09, 1.5, 2.5, 0.3])


def _last(tick: int, stamp: float) -> JointCommand:
    # a wall-clock stamp an hour away from the monotonic times of the rule: it plays no part
    cmd = JointCommand(q=Q + 0.001, tick=tick, t_sim=tick * T)
    cmd.stamp = stamp + 3600.0
    return cmd


def _js(cmd_tick: int) -> JointState:
    # the axes lag their set-point, which lags the newest command
    return JointState(q=Q - 0.001, setpoint=Q, cmd_tick=cmd_tick, tick=3)


def test_a_driver_that_answered_gives_itsset_point():
    q_set, dt = set_point(_js(cmd_tick=9), js_recv=100.002, last=_last(9, 100.0),
                          last_sent=100.0, k=10, period=T)
    np.testing.assert_array_equal(q_set, Q)
    assert dt == T


def test_before_the_driver_answers_the_newest_command_is_theset_point():
    """An overrunning step starts right after publishing: the joint state predates it."""
    last = _last(9, 100.0)
    q_set, _ = set_point(_js(cmd_tick=8), js_recv=100.001, last=last, last_sent=100.0, k=10,
                         period=T)
    np.testing.assert_array_equal(q_set, last.q)


def test_a_command_the_driver_never_took_is_not_integrated_from():
    q_set, _ = set_point(_js(cmd_tick=8), js_recv=100.0 + 2 * DRIVER_ANSWER_S,
                          last=_last(9, 100.0), last_sent=100.0, k=14, period=T)
    np.testing.assert_array_equal(q_set, Q)


def test_the_command_covers_the_ticks_since_the_last_one_at_most_three():
    js, last = _js(cmd_tick=9), _last(9, 100.0)
    assert set_point(js, 100.002, last, 100.0, k=11, period=T)[1] == 2 * T
    assert set_point(js, 100.002, last, 100.0, k=40, period=T)[1] == 3 * T
