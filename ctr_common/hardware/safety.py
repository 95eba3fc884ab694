"""Motor-side safety of the driver loop, whatever the axes (``sim`` or ``serial`` backend).

Whatever it is sent, a driver only moves its set-point to configurations that satisfy the joint
limits of eq. 17 and the tip order with a clearance to spare, at no more than its speed limits;
it checks that the axes really are where it sends them; and once anything is wrong it holds
position in FAULT until it is explicitly reset. The rules, all in :class:`DriverSafety`:

* **Clearance** (:func:`ctr_common.control.limits.clearance_limits`, which the safe control
  laws apply too, so that the driver's clamp finds nothing to do). Every accepted set-point
  keeps ``clearance_m`` inside every constraint of
  eq. 17 and the tip order (``a . beta <= b`` becomes ``a . beta <= b - clearance``), so no
  set-point sits on a boundary that the axes, which do not follow the set-point exactly, could
  then cross. A set-point already inside the clearance band (the start, or the measured joints
  after a reset, may lie on a bound) is never commanded deeper into it: each constraint's
  bound is ``max(b - clearance, a . beta_now)`` with ``beta_now`` the current set-point, so the
  current set-point is always allowed, a command can move it out of the band but never
  further in, and once out it cannot return. A command outside these bounds is projected
  onto them (the nearest allowed translations; rotations untouched).
* **Acceleration.** Each pass moves the set-point one fraction of the way to its target, the
  same for every joint, so it stays on the straight segment between the previous set-point
  and the target: both satisfy eq. 17, the tip order and the clearance, and these are linear
  in beta, so every set-point does. The fraction is the largest that keeps every joint within
  its speed cap, within the speed it gains by at most ``max_accel_* x dt`` a pass, and within
  the speed it can still stop from before the target in such passes (``k a dt`` with
  ``a dt^2 k (k + 1) / 2 = d``, the discrete form of ``sqrt(2 a d)``). Staying on the segment
  comes first, so the acceleration limit bounds speeding up, not slowing down: the pass that
  lands on the target may slow by up to ``2 a dt``; a target that turns a joint back stops
  the whole motion at once (overshooting a target at the clearance could leave eq. 17); and
  a new target that starts a joint from rest slows the others to that joint's pace.
* **Pace.** Every command is a target the set-point can stop at, but it need not get there
  before the next command is due: in realtime the driver gives each command the control
  period, and the fraction is also at most what reaches the target when the period is up
  (``dt / (due - now + dt)``). A stream of commands then moves the set-point at the
  stream's own speed, with no stop at each target, as long as stopping from that speed takes
  about a pass (``v <~ a dt``: 10 mm/s and 0.5 rad/s at 5 ms passes); a faster stream still
  slows before each target, without stopping (without the pace, the set-point would move in
  pulses: docs/benchmarks.md, "Motor driver"). A pass that comes after the next command was
  due is not paced: the target is reached as fast as the limits allow. In lockstep a pass
  covers a whole control period (no pace), and a command within the controller's speeds is
  reached in it.
* **Reach.** A command farther from the current set-point, in any joint, than the speed limits
  cover in the watchdog time (``cap * watchdog_s``, 1 % tolerance) is no set-point a
  controller integrating from the driver's set-point can send: refused, FAULT. So are
  commands that are not finite or have the wrong size.
* **Measured joints.** Every pass, the joints read back from the axes must satisfy eq. 17 and
  the tip order exactly (:meth:`Robot.within_limits`, no clearance) and follow the set-point
  within ``following_error_m`` / ``following_error_rad`` (see :meth:`following_error`);
  otherwise FAULT.
* **Watchdog.** No valid command for ``watchdog_s`` while ENABLED: FAULT.
* **Latch.** FAULT holds the set-point where it is (the target becomes the current set-point)
  and refuses every command ("FAULT latched: <reason>; reset needed") until :meth:`reset`,
  which restarts at the measured joints in DISABLED; the next valid command enables, as at the
  start. Nothing else leaves FAULT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from ctr_common.control.laws import ControlStop, finite_array
from ctr_common.control.limits import (
    LimitEvent,
    LimitKind,
    beta_constraints,
    clearance_limits,
)
from ctr_common.model.robot import Robot
from ctr_common.runtime.settings import MotorDriverConfig, mirror, mirrored_key, table_values
from ctr_common.runtime.states import DriverState

__all__ = ["SAFETY_SETTINGS", "DriverSafety"]

#: a command may be this fraction beyond the reach of the watchdog time (round-off, jitter)
REACH_TOLERANCE = 0.01


@dataclass
class DriverSafety:
    """Limits with clearance, rate limiting, the checks of the measured joints, the command
    watchdog and the FAULT latch of a motor driver (SI units: m, rad, s; see the module).

    ``q0``: where the set-point starts (m, rad): it must satisfy eq. 17 and the tip order (it
    may lie in the clearance band). ``max_speed_beta_m_s`` (m/s), ``max_speed_alpha_rad_s``
    (rad/s): the set-point's speed limits; ``max_accel_beta_m_s2`` (m/s^2),
    ``max_accel_alpha_rad_s2`` (rad/s^2): its acceleration limits (the emulated board's
    defaults); ``watchdog_s`` (s): longest time without a valid
    command while ENABLED; ``clearance_m`` (m, >= 0): how far accepted set-points stay inside
    the limits; ``following_error_m`` (m), ``following_error_rad`` (rad): how far the measured
    translations / rotations may be from the set-point.

    ``q`` is the set-point (where the axes are sent now, rate limited), ``target`` the
    accepted command it moves towards (the hold position in FAULT), ``q_from`` the set-point
    where the latest :meth:`advance` began. ``faults`` lists ``(time s, reason)`` of every
    FAULT cause, in order (the one that latched it, and a lost link while latched); it and
    ``rejected`` (commands refused for what they were, not for the latch) survive
    :meth:`reset`.

    The settings' defaults are the deploy's ``[motor_driver]`` ones, declared once
    (:mod:`ctr_common.runtime.settings`); :meth:`from_table` takes them from such a table.
    """

    robot: Robot
    q0: np.ndarray
    max_speed_beta_m_s: float = mirror(MotorDriverConfig, "max_speed_beta_m_s")
    max_speed_alpha_rad_s: float = mirror(MotorDriverConfig, "max_speed_alpha_rad_s")
    max_accel_beta_m_s2: float = mirror(MotorDriverConfig, "max_accel_beta_m_s2")
    max_accel_alpha_rad_s2: float = mirror(MotorDriverConfig, "max_accel_alpha_rad_s2")
    watchdog_s: float = mirror(MotorDriverConfig, "watchdog_s")
    clearance_m: float = mirror(MotorDriverConfig, "clearance_m")
    following_error_m: float = mirror(MotorDriverConfig, "following_error_m")
    following_error_rad: float = mirror(MotorDriverConfig, "following_error_rad")
    state: str = field(init=False, default=DriverState.DISABLED)  # DISABLED / ENABLED / FAULT
    reason: str = field(init=False, default="")
    q: np.ndarray = field(init=False)
    target: np.ndarray = field(init=False)
    q_from: np.ndarray = field(init=False)
    v: np.ndarray = field(init=False)
    target_tick: int = field(init=False, default=-1)  # command tick of the target (-1: none)
    last_command_s: float = field(init=False, default=-1.0)
    next_due_s: float = field(init=False, default=-1.0)  # when the next command is due (pace)
    hold_since_s: float = field(init=False, default=-1.0)
    rejected: int = field(init=False, default=0)
    faults: list[tuple[float, str]] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        for name in ("max_speed_beta_m_s", "max_speed_alpha_rad_s", "max_accel_beta_m_s2",
                     "max_accel_alpha_rad_s2", "watchdog_s", "following_error_m",
                     "following_error_rad"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"DriverSafety {name} must be a finite number > 0, got {v!r}")
        c = self.clearance_m
        if not (isinstance(c, int | float) and math.isfinite(c) and c >= 0):
            raise ValueError(f"DriverSafety clearance_m must be a finite number >= 0, got {c!r}")
        self._start(self.q0, "waiting for the first command")

    @staticmethod
    def settings_from_table(table: MotorDriverConfig) -> dict[str, float]:
        """The safety settings a deploy's ``[motor_driver]`` table gives, by keyword.

        Parameters
        ----------
        table : MotorDriverConfig
            The deploy's ``[motor_driver]``.

        Returns
        -------
        dict
            ``{keyword: value}`` of the speed (m/s, rad/s) and acceleration (m/s^2, rad/s^2)
            limits, ``watchdog_s`` (s), ``clearance_m`` (m) and the following errors (m, rad):
            the keywords of :class:`DriverSafety` (and of
            :class:`ctr_common.hardware.driver.MotorDriver`).
        """
        return table_values(DriverSafety, table)

    @classmethod
    def from_table(cls, robot: Robot, q0: np.ndarray, table: MotorDriverConfig) -> DriverSafety:
        """A driver's safety with the settings of a deploy's ``[motor_driver]`` table.

        Parameters
        ----------
        robot : Robot
            The robot whose limits (eq. 17, tip order) the set-points keep.
        q0 : numpy.ndarray
            Where the set-point starts, ``[beta (m), alpha (rad)]``.
        table : MotorDriverConfig
            The deploy's ``[motor_driver]``.

        Returns
        -------
        DriverSafety
        """
        return cls(robot, q0, **cls.settings_from_table(table))

    # ------------------------------------------------------------------ parameters
    @property
    def cap(self) -> np.ndarray:
        """Speed limit of each joint: n translations (m/s), then n rotations (rad/s)."""
        n = self.robot.n
        return np.array([self.max_speed_beta_m_s] * n + [self.max_speed_alpha_rad_s] * n)

    @property
    def accel(self) -> np.ndarray:
        """Acceleration limit of each joint: n translations (m/s^2), then n rotations
        (rad/s^2)."""
        n = self.robot.n
        return np.array([self.max_accel_beta_m_s2] * n + [self.max_accel_alpha_rad_s2] * n)

    @property
    def reach(self) -> np.ndarray:
        """How far each joint's set-point moves in the watchdog time (m, rad): a command
        farther than this (plus REACH_TOLERANCE) from the set-point is refused."""
        return self.cap * self.watchdog_s

    @property
    def following_tolerance(self) -> np.ndarray:
        """Largest following error of each joint (m, rad)."""
        n = self.robot.n
        return np.array([self.following_error_m] * n + [self.following_error_rad] * n)

    # ------------------------------------------------------------------ state
    def _start(self, q: np.ndarray, reason: str) -> None:
        n = self.robot.n
        try:
            q = finite_array("q", q, (2 * n,), "joints").copy()
        except (ControlStop, ValueError) as exc:
            raise ValueError(f"joints to start from: {exc}") from exc
        if not self.robot.within_limits(q[:n]):
            raise ValueError(f"joints to start from violate the limits (eq. 17 / tip order): "
                             f"beta = {np.array2string(q[:n], precision=6)} m")
        self.q, self.target, self.q_from = q, q.copy(), q.copy()
        self.v = np.zeros(2 * n)  # the set-point's velocity (m/s, rad/s)
        self.state, self.reason = DriverState.DISABLED, reason
        self.target_tick, self.last_command_s, self.hold_since_s = -1, -1.0, -1.0
        self.next_due_s = -1.0

    def reset(self, q: np.ndarray) -> None:
        """Clear a FAULT: restart at ``q`` (the measured joints, m, rad) in DISABLED; the next
        valid command enables. ValueError (nothing changed) if ``q`` is not finite or
        violates eq. 17 / the tip order. ``faults`` and ``rejected`` are kept."""
        self._start(q, "reset: waiting for the first command")

    def fault(self, reason: str, now_s: float) -> bool:
        """Latch FAULT for ``reason`` at ``now_s`` (s): hold the set-point where it is; record
        it in ``faults``. Returns whether FAULT was newly entered."""
        entered = self.state != DriverState.FAULT
        if entered:
            self.hold_since_s = now_s
        self.state, self.reason = DriverState.FAULT, reason
        self.target = self.q.copy()
        self.v = np.zeros_like(self.q)
        self.faults.append((now_s, reason))
        return entered

    # ------------------------------------------------------------------ commands
    def command(self, q_cmd: np.ndarray, now_s: float, tick: int = -1,
                period_s: float = 0.0) -> list[LimitEvent]:
        """Accept a set-point (of command tick ``tick``, at ``now_s`` s) as the target, made
        safe (eq. 17 and the tip order with the clearance); returns why it was changed.
        ``period_s`` (s): when the next command is due after this one, the time the set-point
        may take to reach it (the pace, see the module; 0: as fast as the limits allow).

        Refused (one ``REFUSED`` event, the target unchanged): every command while FAULT is
        latched; a command that is not 2n finite numbers, or is beyond the reach of the
        watchdog time from the current set-point, which also latches FAULT."""
        if self.state == DriverState.FAULT:
            return [LimitEvent(LimitKind.REFUSED,
                               f"refused: FAULT latched: {self.reason}; reset needed")]
        n = self.robot.n
        why = ""
        try:
            q_cmd = finite_array("q_cmd", q_cmd, (2 * n,), "commanded joints")
        except (ControlStop, ValueError) as exc:
            why = str(exc)
        else:
            far = np.abs(q_cmd - self.q) / (self.reach * (1.0 + REACH_TOLERANCE))
            j = int(np.argmax(far))
            if far[j] > 1.0:
                unit = "m" if j < n else "rad"
                why = (f"{_joint_name(j, n)} = {q_cmd[j]:.6g} {unit} is "
                       f"{abs(q_cmd[j] - self.q[j]):.6g} {unit} from the set-point "
                       f"{self.q[j]:.6g} {unit}, beyond the {self.reach[j]:.6g} {unit} its "
                       f"speed limit covers in the watchdog time ({1e3 * self.watchdog_s:.0f} "
                       "ms)")
        if why:
            self.rejected += 1
            self.fault(f"command refused: {why}", now_s)
            return [LimitEvent(LimitKind.REFUSED, f"refused: {why}; FAULT latched")]
        safe, reasons = clearance_limits(q_cmd, self.q, self.robot, self.clearance_m)
        self.target = safe
        self.target_tick = tick
        self.last_command_s = now_s
        paced = isinstance(period_s, int | float) and math.isfinite(period_s) and period_s > 0
        self.next_due_s = now_s + min(period_s, self.watchdog_s) if paced else -1.0
        if self.state == DriverState.DISABLED:
            self.state, self.reason, self.hold_since_s = DriverState.ENABLED, "", -1.0
        return reasons

    def advance(self, dt_s: float, now_s: float) -> np.ndarray:
        """Move the set-point toward the target for ``dt_s`` (s) within the speed and
        acceleration limits, on the segment to the target (see the module); the watchdog
        latches FAULT. Returns the set-point (m, rad)."""
        self.q_from = self.q.copy()
        if (self.state == DriverState.ENABLED and self.last_command_s >= 0
                and now_s - self.last_command_s > self.watchdog_s):
            self.fault(f"no valid command for {1e3 * (now_s - self.last_command_s):.0f} ms "
                       f"(watchdog {1e3 * self.watchdog_s:.0f} ms): holding position", now_s)
        if self.state != DriverState.ENABLED or not dt_s > 0:
            self.v = np.zeros_like(self.q)
            return self.q
        delta = self.target - self.q
        moving = np.abs(delta) > 0.0
        if not moving.any():
            self.v = np.zeros_like(self.q)
            return self.q
        d, dv = np.abs(delta[moving]), self.accel[moving] * dt_s
        # one fraction r of the way to the target for every joint, so that the set-point stays
        # on the segment to it; each joint bounds r by its cap, by the speed it can still stop
        # from before the target in passes like this one (from k a dt, k passes of -a dt cover
        # a dt^2 k (k + 1) / 2), and by the speed it may gain this pass
        k = np.sqrt(0.25 + 2.0 * d / (dv * dt_s)) - 0.5
        v_along = self.v[moving] * np.sign(delta[moving])  # its speed toward the target now
        bound = np.minimum(np.minimum(self.cap[moving], k * dv), v_along + dv) * dt_s / d
        r = float(np.min(bound))
        if self.next_due_s > now_s:  # the pace: reach the target when the next command is due
            r = min(r, dt_s / (self.next_due_s - now_s + dt_s))
        r = min(1.0, max(0.0, r))
        q = self.target.copy() if r >= 1.0 else self.q + r * delta
        self.v = (q - self.q) / dt_s
        self.q = q
        return self.q

    # ------------------------------------------------------------------ measured joints
    def following_error(self, q_meas: np.ndarray) -> np.ndarray:
        """How far each measured joint (m, rad) is from the set-point's latest motion: the
        distance to the interval between ``q_from`` and ``q`` (0 inside it). Realtime, that
        is one loop period's motion and the error is the axes' lag; lockstep, a command
        steps the set-point by a whole control period at once and the axes, on their way,
        are inside the interval: what counts is that they are not elsewhere."""
        lo, hi = np.minimum(self.q_from, self.q), np.maximum(self.q_from, self.q)
        return np.maximum(0.0, np.maximum(lo - q_meas, q_meas - hi))

    def check_measured(self, q_meas: np.ndarray, now_s: float) -> str:
        """Check the joints read back from the axes (m, rad) at ``now_s`` (s): finite, within
        eq. 17 and the tip order (exactly, no clearance), within the following error of the
        set-point. A failure latches FAULT; returns its reason ("" if they pass, or if FAULT
        is already latched: then there is nothing more to stop)."""
        if self.state == DriverState.FAULT:
            return ""
        n = self.robot.n
        why = ""
        q_meas = np.asarray(q_meas, dtype=float)
        if q_meas.shape != (2 * n,) or not np.all(np.isfinite(q_meas)):
            why = f"measured joints are not {2 * n} finite numbers: {q_meas!r}"
        elif not self.robot.within_limits(q_meas[:n]):
            A, b, labels = beta_constraints(self.robot, 0.0)
            over = A @ q_meas[:n] - b
            j = int(np.argmax(over))
            why = (f"measured joints outside eq. 17 / the tip order ({labels[j]}: "
                   f"{1e3 * over[j]:.4g} mm beyond; beta = "
                   f"{np.array2string(q_meas[:n], precision=6)} m)")
        else:
            ratio = self.following_error(q_meas) / self.following_tolerance
            j = int(np.argmax(ratio))
            if ratio[j] > 1.0:
                unit = "m" if j < n else "rad"
                why = (f"following error: {_joint_name(j, n)} measured {q_meas[j]:.6g} {unit}, "
                       f"set-point {self.q[j]:.6g} {unit} (from {self.q_from[j]:.6g}): "
                       f"{ratio[j] * self.following_tolerance[j]:.4g} {unit} off, limit "
                       f"{self.following_tolerance[j]:.4g} {unit}")
        if why:
            self.fault(why, now_s)
        return why


def _joint_name(j: int, n: int) -> str:
    return f"beta_{j + 1}" if j < n else f"alpha_{j - n + 1}"


#: the keywords of :class:`DriverSafety` that are settings (a deploy's ``[motor_driver]`` keys)
SAFETY_SETTINGS: tuple[str, ...] = tuple(f.name for f in fields(DriverSafety)
                                         if mirrored_key(f) is not None)
