"""Motor-side safety of the driver loop, whatever the axes (``sim`` or ``serial`` backend).

Whatever it is sent, a driver only moves the axes to configurations that satisfy the joint
limits of eq. 17 and the tip order, at no more than its speed limits, and holds position
(FAULT) when no valid command has arrived within its watchdog time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ctr_common.control.laws import ControlStop
from ctr_common.control.limits import LimitEvent, LimitKind, enforce_limits
from ctr_common.model.robot import Robot
from ctr_common.runtime.states import DriverState

__all__ = ["DriverSafety"]


@dataclass
class DriverSafety:
    """Limits, rate limiting and the command watchdog of a motor driver (SI units, s)."""

    robot: Robot
    q0: np.ndarray
    max_speed_beta_m_s: float = 0.05
    max_speed_alpha_rad_s: float = 3.0
    watchdog_s: float = 0.1
    state: str = DriverState.DISABLED          # DISABLED (no command yet) / ENABLED / FAULT
    reason: str = "waiting for the first command"
    target: np.ndarray = field(init=False)
    q: np.ndarray = field(init=False)
    target_tick: int = -1  # the command tick of the target (-1: none yet)
    last_command_s: float = -1.0
    hold_since_s: float = -1.0
    rejected: int = 0

    def __post_init__(self) -> None:
        for name in ("max_speed_beta_m_s", "max_speed_alpha_rad_s", "watchdog_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"DriverSafety {name} must be a finite number > 0, got {v!r}")
        q0 = np.array(self.q0, dtype=float)
        safe, reasons = enforce_limits(q0, q0, self.robot)
        if reasons:
            raise ValueError("initial joints violate the limits: "
                             f"{'; '.join(map(str, reasons))}")
        self.q = safe
        self.target = safe.copy()

    @property
    def cap(self) -> np.ndarray:
        n = self.robot.n
        return np.array([self.max_speed_beta_m_s] * n + [self.max_speed_alpha_rad_s] * n)

    def command(self, q_cmd: np.ndarray, now_s: float, tick: int = -1) -> list[LimitEvent]:
        """Accept a set-point (of command tick ``tick``): made safe (eq. 17, tip order);
        returns why it was changed."""
        try:
            safe, reasons = enforce_limits(np.asarray(q_cmd, dtype=float), self.q, self.robot)
        except (ControlStop, ValueError) as exc:
            self.rejected += 1
            return [LimitEvent(LimitKind.REFUSED, f"refused: {exc}")]
        self.target = safe
        self.target_tick = tick
        self.last_command_s = now_s
        if self.state != DriverState.ENABLED:
            self.state, self.reason, self.hold_since_s = DriverState.ENABLED, "", -1.0
        return reasons

    def advance(self, dt_s: float, now_s: float) -> np.ndarray:
        """Move the axes toward the target for dt_s at the speed limits; the watchdog holds."""
        if (self.state == DriverState.ENABLED and self.last_command_s >= 0
                and now_s - self.last_command_s > self.watchdog_s):
            self.state = DriverState.FAULT
            self.reason = (f"no valid command for {1e3 * (now_s - self.last_command_s):.0f} ms "
                           f"(watchdog {1e3 * self.watchdog_s:.0f} ms): holding position")
            self.hold_since_s = now_s
            self.target = self.q.copy()
        if self.state != DriverState.ENABLED:
            return self.q
        delta = self.target - self.q
        reach = self.cap * dt_s
        if np.all(np.abs(delta) <= reach):
            self.q = self.target.copy()  # reached exactly, no rounding drift
        else:
            self.q = self.q + np.clip(delta, -reach, reach)
        return self.q
