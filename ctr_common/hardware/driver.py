"""The motor driver's one loop, whatever the axes are: commands in, safe motion, joint states out.

Every command goes through :class:`~ctr_common.hardware.safety.DriverSafety` (eq. 17 and the
tip order with a clearance, reach, speed limits, command watchdog). The loop then drives an
:class:`AxesBackend`, the way ros2_control drives a hardware interface: once a period it
``write()``s the position the safety approved (``None`` while the driver does not move them:
the axes keep their last target) and ``read()``s where the axes are, which the safety checks
(eq. 17 and the tip order exactly, following error) and the loop publishes as
``joints/measured_js``.

FAULT is latched (:class:`DriverSafety`): watchdog, measured joints outside the limits,
following error, a refused command, and a lost link all hold position until an explicit
:meth:`MotorDriver.reset`. A backend that loses its link raises :class:`AxesError`; the loop
tries ``reconnect()`` once a second, which only re-opens the link and reads the axes: they are
not enabled again (a latch on the board, such as its ESTOP, stays) until ``reset()``.

Backends: :class:`~ctr_common.hardware.sim_axes.SimAxes` (ideal axes: the state mirrors the
command) and :class:`~ctr_common.hardware.serial_axes.SerialAxes` (the board of
docs/serial-protocol.md).

Timing: realtime, the loop runs every ``loop_period_s`` on the wall clock and the axes move for
the time that passed. lockstep, a command of tick k moves the safety's set-point by one control
period at once; tick k is answered (its joint state published) as soon as the axes have
reached that set-point (at once for ideal axes), or at once when the driver is not moving them
(FAULT: holding), and simulated time stands still meanwhile, so the watchdog sees simulated
time. A tick is answered only with joints really read from the axes: not while the link is
lost.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from ctr_common.control.limits import LimitEvent
from ctr_common.hardware.safety import SAFETY_SETTINGS, DriverSafety
from ctr_common.model.robot import Robot
from ctr_common.runtime.buffers import FloatRing
from ctr_common.runtime.clock import make_clock
from ctr_common.runtime.messages import DriverStatus, JointCommand, JointState
from ctr_common.runtime.states import DriverState

__all__ = ["AxesBackend", "AxesError", "LoopLatency", "MotorDriver"]


class AxesError(RuntimeError):
    """The axes cannot be reached (link lost) or refused a request (a board's latch): the
    driver holds with FAULT."""


class AxesBackend(Protocol):
    """The hardware interface of the motor driver (SI units: m, rad)."""

    #: lockstep: a set-point counts as reached within this distance of each axis (m, rad)
    reach_tolerance: np.ndarray

    def open(self) -> np.ndarray:
        """Connect without moving or enabling; returns the measured joints."""

    def enable(self) -> np.ndarray:
        """Power the axes (they hold where they are; a board clears its latches); returns
        the measured joints. AxesError if the axes refuse (e.g. a board's ESTOP input)."""

    def write(self, q: np.ndarray | None) -> None:
        """Send the approved position ``q``; ``None``: send no new target (holding)."""

    def read(self) -> np.ndarray:
        """Where the axes are now."""

    def reconnect(self) -> np.ndarray:
        """Re-open the link after an :class:`AxesError`, without enabling the axes (only
        :meth:`enable` does, on an explicit reset); returns the measured joints."""

    def close(self) -> None:
        """Release the axes (idempotent)."""

    def summary(self) -> str:
        """Link counters for the log ("" if there is no link)."""


class LoopLatency:
    """Messaging latency of the control loop, seen where a command arrives: measurement
    published -> command received, less what the controller held on purpose (the sample's
    wait for its tick or for the step before, and the computation), from the command's own
    fields (same-host clocks)."""

    def __init__(self) -> None:
        self.ms = FloatRing(20000, 2)  # (received at, latency ms) of the latest commands

    def add(self, msg: JointCommand) -> None:
        if msg.meas_stamp > 0:
            now = time.time()
            self.ms.append(now, 1e3 * (now - msg.meas_stamp) - msg.held_ms)

    def report(self, log: logging.Logger, run_dir: Path | None) -> None:
        """Log median and p99; with a run folder, keep (received at, latency ms) per command
        in ``loop_latency.npy``."""
        if not len(self.ms):
            return
        a = self.ms.values()
        p50, p99 = np.percentile(a[:, 1], [50, 99])
        log.info("loop messaging latency (measurement published -> command received, less "
                 "compute and the wait for the tick): %.2f ms median, %.2f ms p99 over %d "
                 "commands", p50, p99, a.shape[0])
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            np.save(run_dir / "loop_latency.npy", a)


class MotorDriver:
    """Commands -> :class:`DriverSafety` -> an :class:`AxesBackend`, one loop for every
    backend. ``faults`` lists ``(time s, reason)`` of every FAULT cause of the run (driver
    clock, :meth:`now`), across resets.

    Parameters
    ----------
    robot : Robot
        The robot whose limits (eq. 17, tip order) the set-points keep.
    axes : AxesBackend
        The axes (``sim`` or ``serial``).
    control_period_s : float
        The control period T (s): a lockstep command advances the axes by it; realtime, the
        pace each command is given.
    loop_period_s : float
        The realtime loop's period (s).
    lockstep : bool
        Simulated time, one period per command (else the monotonic clock).
    publish_joints, publish_status : callable
        Put the driver's ``JointState`` and ``DriverStatus`` on the bus.
    log : logging.Logger
    on_event : callable, optional
        ``on_event(k, t, text)`` records each FAULT cause.
    **limits : float
        The safety settings, keywords of :class:`DriverSafety` (speed limits m/s and rad/s,
        acceleration limits m/s^2 and rad/s^2, ``watchdog_s`` s, ``clearance_m`` m, following
        errors m and rad; :meth:`DriverSafety.settings_from_table` gives them from a deploy's
        ``[motor_driver]``); the ones not given take the deploy's declared defaults.
    """

    def __init__(self, robot: Robot, axes: AxesBackend, *, control_period_s: float,
                 loop_period_s: float, lockstep: bool,
                 publish_joints: Callable[[JointState], None],
                 publish_status: Callable[[DriverStatus], None],
                 log: logging.Logger,
                 on_event: Callable[[int, float, str], None] | None = None,
                 **limits: float) -> None:
        unknown = sorted(set(limits) - set(SAFETY_SETTINGS))
        if unknown:
            raise TypeError(f"MotorDriver got unknown safety settings {unknown}; valid: "
                            f"{', '.join(SAFETY_SETTINGS)}")
        self.robot, self.axes, self.log = robot, axes, log
        self.control_period_s, self.loop_period_s = control_period_s, loop_period_s
        self._safety_args = dict(limits)
        self.lockstep = lockstep
        self._publish_joints, self._publish_status = publish_joints, publish_status
        self._on_event = on_event
        self.safety: DriverSafety | None = None
        self.limited: list[LimitEvent] = []
        self.link_fault = ""            # why the axes cannot be reached ("" while they can)
        self.latency = LoopLatency()
        self.inbox_rejected: Callable[[], int] = lambda: 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pending: list[tuple[int, float]] = []  # lockstep: (tick, t_sim) to answer
        self._reported = 0              # faults already logged and sent to on_event
        self._sim_now = 0.0
        self._t0 = time.monotonic()
        self.measured_q: np.ndarray | None = None  # the axes' last read-back (m, rad)

    @property
    def faults(self) -> list[tuple[float, str]]:
        """Every FAULT cause so far, ``(time s, reason)`` (see :class:`DriverSafety`)."""
        return self.safety.faults if self.safety is not None else []

    # ------------------------------------------------------------------ clock
    def now(self) -> float:
        """The clock the watchdog runs on (s): simulated time in lockstep, else wall time
        since the driver started."""
        return self._sim_now if self.lockstep else time.monotonic() - self._t0

    # ------------------------------------------------------------------ inputs
    def open(self) -> None:
        """Connect to the axes (not yet enabled); the safety starts where they are."""
        self.safety = DriverSafety(self.robot, self.axes.open(), **self._safety_args)

    def on_command(self, msg: JointCommand) -> None:
        """A validated ``joints/servo_jp`` (called from the bus)."""
        self.latency.add(msg)
        with self._lock:
            s = self.safety
            if s is None:
                return
            if self.lockstep:
                self._sim_now = msg.t_sim
            latched = s.state == DriverState.FAULT
            # realtime: the set-point paces itself to reach each command when the next is due
            reasons = s.command(msg.q, self.now(), msg.tick,
                                0.0 if self.lockstep else self.control_period_s)
            if self.lockstep:
                s.advance(self.control_period_s, self.now())
                self._pending.append((msg.tick, msg.t_sim))
            if latched:  # refused for the latch, which the status already says
                self.log.debug("command refused: %s", reasons[0])
            else:
                for r in reasons:
                    self.log.info("command limited: %s", r)
                self.limited.extend(reasons)
                del self.limited[:-50]
        self._wake.set()

    def reset(self, by: str) -> str:
        """Clear a latched FAULT on the explicit request of ``by`` (who asks, for the log).

        If the link is lost, reconnect first; then read the axes, which must satisfy eq. 17
        and the tip order, and enable them (a board: ENABLE, which clears its watchdog and
        ESTOP latches, and is refused while its emergency-stop input is active). On success
        the safety restarts at the measured joints in DISABLED (the next valid command
        enables, as at the start) and "" is returned; otherwise the reason it cannot reset,
        and the driver stays in FAULT. Not in FAULT: nothing to clear, "".
        """
        with self._lock:
            latched = self.safety is not None and self.safety.state == DriverState.FAULT
            why = self._reset()
            if why:
                self.log.warning("reset by %s refused: %s", by, why)
            elif latched:
                self.log.warning("reset by %s: FAULT cleared, waiting for a command", by)
            else:
                self.log.info("reset by %s: not in FAULT, nothing to clear", by)
            if self.safety is not None:
                self._publish_status(self.status())
            return why

    def _reset(self) -> str:
        s = self.safety
        if s is None:
            return "the driver is not open"
        if s.state != DriverState.FAULT:
            return ""
        if self.link_fault:
            why = self._reconnect()
            if why:
                return f"axes unreachable: {why}"
        try:
            q = self.axes.read()
        except AxesError as exc:
            self._lost(-1, str(exc))
            return f"axes unreachable: {exc}"
        n = self.robot.n
        if not (np.all(np.isfinite(q)) and self.robot.within_limits(q[:n])):
            return ("measured joints outside eq. 17 / the tip order: beta = "
                    f"{np.array2string(q[:n], precision=6)} m")
        try:
            q = self.axes.enable()
        except AxesError as exc:
            return f"the axes refused to enable: {exc}"
        try:
            s.reset(q)
        except ValueError as exc:
            return str(exc)
        return ""

    # ------------------------------------------------------------------ outputs
    def status(self) -> DriverStatus:
        s = self.safety
        assert s is not None
        now = self.now()
        age = now - s.last_command_s if s.last_command_s >= 0 else -1.0
        return DriverStatus(state=s.state, reason=s.reason, last_command_age_s=age,
                            hold_since_s=s.hold_since_s, last_command_s=s.last_command_s,
                            limited=[str(r) for r in self.limited[-5:]],
                            rejected=s.rejected + self.inbox_rejected())

    def _joints(self, q: np.ndarray, tick: int, t: float) -> JointState:
        """The axes at ``q`` (measured), heading for the set-point the driver accepted."""
        s = self.safety
        assert s is not None
        return JointState(q=q, tick=tick, t_sim=t, setpoint=s.target, cmd_tick=s.target_tick,
                          state=s.state)

    # ------------------------------------------------------------------ the loop
    def run(self, stop: threading.Event) -> None:
        """Enable the axes, then drive them until ``stop``; AxesError if enabling fails."""
        assert self.safety is not None
        q = self.axes.enable()
        with self._lock:
            self.safety.check_measured(q, self.now())
            self._publish_joints(self._joints(q, -1, 0.0))  # the initial state
            self._report(0)
            self._publish_status(self.status())
        clock = make_clock("realtime", self.loop_period_s, stop)
        clock.start()
        k = k_last = k_shown = 0
        shown = (self.safety.state, self.safety.reason)
        next_reconnect = 0.0
        while not stop.is_set():
            if self.lockstep:
                self._wake.wait(self.loop_period_s)
                self._wake.clear()
            else:
                k = clock.next_tick(k)
            with self._lock:
                if self.link_fault and time.monotonic() >= next_reconnect:
                    next_reconnect = time.monotonic() + 1.0
                    self._reconnect()
                if not self.link_fault:
                    try:
                        self._period(k, k_last)
                    except AxesError as exc:
                        self._lost(k, str(exc))
                        next_reconnect = time.monotonic() + 1.0
                    k_last = k
                self._report(k)
                s = self.safety
                if (s.state, s.reason) != shown or (not self.lockstep and k >= k_shown + 10):
                    shown, k_shown = (s.state, s.reason), k
                    self._publish_status(self.status())
            k += 1
        loop = "answered each command's tick" if self.lockstep else str(clock.summary())
        self.log.info("loop: %s%s", loop,
                      f"; link {self.axes.summary()}" if self.axes.summary() else "")

    def _period(self, k: int, k_last: int) -> None:
        """One pass: move, write, read, check, publish (under the lock)."""
        s = self.safety
        if self.lockstep:
            moving = s.state == DriverState.ENABLED
            self.axes.write(s.q if moving and self._pending else None)
            q = self.axes.read()
            self.measured_q = q
            s.check_measured(q, self.now())
            moving = s.state == DriverState.ENABLED
            if self._pending and (not moving
                                  or np.all(np.abs(q - s.q) <= self.axes.reach_tolerance)):
                tick, t_sim = self._pending.pop(0)
                self._publish_joints(self._joints(q, tick, t_sim))
                self._publish_status(self.status())
            return
        # the axes move for the time that passed, also over skipped periods, but never for
        # longer than the watchdog time: after a stall the set-point does not leap ahead
        s.advance(min(self.loop_period_s * max(1, k - k_last), s.watchdog_s), self.now())
        self.axes.write(s.q if s.state == DriverState.ENABLED else None)
        q = self.axes.read()
        self.measured_q = q
        s.check_measured(q, self.now())
        self._publish_joints(self._joints(q, k, self.now()))

    def fault(self, reason: str) -> None:
        """Latch a FAULT for a reason found outside the loop (e.g. the tip check): hold,
        report it; only :meth:`reset` clears it."""
        with self._lock:
            if self.safety is not None:
                self.safety.fault(reason, self.now())
                self._publish_status(self.status())

    def _lost(self, k: int, why: str) -> None:
        """The axes cannot be reached: FAULT (latched), reconnect attempts from the loop."""
        if not self.link_fault:
            self.link_fault = why
            self.safety.fault(f"axes: {why}", self.now())
            self._report(k)
            self._publish_status(self.status())

    def _reconnect(self) -> str:
        """Re-open the link (the axes are not enabled: the FAULT stays latched until reset);
        returns "" or why the axes are still unreachable."""
        try:
            self.axes.reconnect()
        except AxesError as exc:
            self.log.warning("axes still unreachable: %s", exc)
            return str(exc)
        self.safety.reason = f"axes reconnected after: {self.link_fault}; reset needed"
        self.link_fault = ""
        self.log.warning("axes back, not enabled: FAULT latched until reset")
        return ""

    def _report(self, k: int) -> None:
        """Log each new FAULT cause and hand it to ``on_event``."""
        faults = self.safety.faults
        for _t, why in faults[self._reported:]:
            self._event(k, f"driver FAULT: {why}")
        self._reported = len(faults)

    def _event(self, k: int, text: str) -> None:
        self.log.error("FAULT: %s", text)
        if self._on_event is not None:
            self._on_event(k, self.now(), text)
