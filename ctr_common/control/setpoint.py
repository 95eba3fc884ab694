"""What a command is integrated from: the set-point rule of the controller.

A command of tick k is ``q_set + dt * q_dot``. ``q_set`` is where the axes are heading (the
driver's accepted set-point, which ``joints/measured_js`` carries), not where they are (the
measured joints lag a moving set-point); ``dt`` is the time the command covers.
"""

from __future__ import annotations

import numpy as np

from ctr_common.runtime.messages import JointCommand, JointState

__all__ = ["DRIVER_ANSWER_S", "set_point"]

#: a joint state received this long (s) after a command reflects it
DRIVER_ANSWER_S = 0.05


def set_point(js: JointState, js_recv: float, last: JointCommand | None, last_sent: float,
              k: int, period: float) -> tuple[np.ndarray, float]:
    """The set-point to integrate the command of tick ``k`` from (m, rad), and the time it
    covers (s).

    The driver's reported set-point, unless the joint state predates our newest command ``last``
    (in realtime a step that overran starts before the driver has answered): then that
    command. The time covers the ticks since the newest command (at most 3: after a longer gap
    the loop starts again rather than catching up). In lockstep the driver has always answered
    and every tick has its command: the set-point and one period. ``js_recv``: when ``js``
    arrived and ``last_sent`` when ``last`` was sent, both on the monotonic clock
    (``time.monotonic()``, s: a stepped wall clock must not change the rule)."""
    if last is None:
        return js.setpoint, period
    answered = js.cmd_tick >= last.tick or js_recv > last_sent + DRIVER_ANSWER_S
    q_set = js.setpoint if answered else last.q
    return q_set, period * min(max(k - last.tick, 1), 3)
