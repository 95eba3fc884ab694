"""The motor driver's one loop, whatever the axes are: commands in, safe motion, joint states out.

Every command goes through :class:`~ctr_common.hardware.safety.DriverSafety` (eq. 17, tip
order, speed limits, command watchdog). The loop then drives an :class:`AxesBackend`, the way
ros2_control drives a hardware interface: once a period it ``write()``s the position the
safety approved (``None`` while the driver holds: the axes keep their last target) and
``read()``s where the axes are, which it publishes as ``joints/measured_js``.

Backends: :class:`~ctr_common.hardware.sim_axes.SimAxes` (ideal axes: the state mirrors the
command) and :class:`~ctr_common.hardware.serial_axes.SerialAxes` (the board of
docs/serial-protocol.md). A backend that loses its link raises :class:`AxesError`: the driver
reports FAULT and tries ``reconnect()`` once a second.

Timing: realtime, the loop runs every ``loop_period_s`` on the wall clock and the axes move for
the time that passed. lockstep, a command of tick k moves the safety's set-point by one control
period at once; tick k is answered (its joint state published) as soon as the axes have
reached that set-point (at once for ideal axes), and simulated time stands still meanwhile,
so the watchdog sees simulated time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from ctr_common.control.limits import LimitEvent
from ctr_common.hardware.safety import DriverSafety
from ctr_common.model.robot import Robot
from ctr_common.runtime.clock import make_clock
from ctr_common.runtime.messages import DriverStatus, JointCommand, JointState
from ctr_common.runtime.states import DriverState

__all__ = ["AxesBackend", "AxesError", "LoopLatency", "MotorDriver"]


class AxesError(RuntimeError):
    """The axes cannot be reached (link lost, board refused): the driver holds with FAULT."""


class AxesBackend(Protocol):
    """The hardware interface of the motor driver (SI units: m, rad)."""

    #: lockstep: a set-point counts as reached within this distance of each axis (m, rad)
    reach_tolerance: np.ndarray

    def open(self) -> np.ndarray:
        """Connect without moving; returns the measured joints."""

    def enable(self) -> np.ndarray:
        """Power the axes (they hold where they are); returns the measured joints."""

    def write(self, q: np.ndarray | None) -> None:
        """Send the approved position ``q``; ``None``: send no new target (holding)."""

    def read(self) -> np.ndarray:
        """Where the axes are now."""

    def reconnect(self) -> np.ndarray:
        """Re-open and re-enable after an :class:`AxesError`; returns the measured joints."""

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
        self.ms: deque = deque(maxlen=20000)

    def add(self, msg: JointCommand) -> None:
        if msg.meas_stamp > 0:
            now = time.time()
            self.ms.append((now, 1e3 * (now - msg.meas_stamp) - msg.held_ms))

    def report(self, log: logging.Logger, run_dir: Path | None) -> None:
        """Log median and p99; with a run folder, keep (received at, latency ms) per command
        in ``loop_latency.npy``."""
        if not self.ms:
            return
        a = np.array(self.ms)
        p50, p99 = np.percentile(a[:, 1], [50, 99])
        log.info("loop messaging latency (measurement published -> command received, less "
                 "compute and the wait for the tick): %.2f ms median, %.2f ms p99 over %d "
                 "commands", p50, p99, a.shape[0])
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            np.save(run_dir / "loop_latency.npy", a)


class MotorDriver:
    """Commands -> :class:`DriverSafety` -> an :class:`AxesBackend`, one loop for every
    backend. ``publish_joints`` / ``publish_status`` put the driver's messages on the bus;
    ``on_event(level, text)`` (optional) records state changes."""

    def __init__(self, robot: Robot, axes: AxesBackend, *, control_period_s: float,
                 loop_period_s: float, max_speed_beta_m_s: float, max_speed_alpha_rad_s: float,
                 watchdog_s: float, lockstep: bool,
                 publish_joints: Callable[[JointState], None],
                 publish_status: Callable[[DriverStatus], None],
                 log: logging.Logger,
                 on_event: Callable[[int, float, str], None] | None = None) -> None:
        self.robot, self.axes, self.log = robot, axes, log
        self.control_period_s, self.loop_period_s = control_period_s, loop_period_s
        self._limits = (max_speed_beta_m_s, max_speed_alpha_rad_s, watchdog_s)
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
        self._sim_now = 0.0
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ clock
    def now(self) -> float:
        """The clock the watchdog runs on (s): simulated time in lockstep, else wall time
        since the driver started."""
        return self._sim_now if self.lockstep else time.monotonic() - self._t0

    def _new_safety(self, q: np.ndarray) -> DriverSafety:
        vb, va, wd = self._limits
        return DriverSafety(self.robot, q, vb, va, wd)

    # ------------------------------------------------------------------ inputs
    def open(self) -> None:
        """Connect to the axes (not yet enabled); the safety starts where they are."""
        self.safety = self._new_safety(self.axes.open())

    def on_command(self, msg: JointCommand) -> None:
        """A validated ``joints/servo_jp`` (called from the bus)."""
        self.latency.add(msg)
        with self._lock:
            s = self.safety
            if s is None:
                return
            if self.lockstep:
                self._sim_now = msg.t_sim
            reasons = s.command(msg.q, self.now(), msg.tick)
            if self.lockstep:
                s.advance(self.control_period_s, self.now())
                self._pending.append((msg.tick, msg.t_sim))
            for r in reasons:
                self.log.info("command limited: %s", r)
            self.limited.extend(reasons)
            del self.limited[:-50]
        self._wake.set()

    # ------------------------------------------------------------------ outputs
    def status(self) -> DriverStatus:
        s = self.safety
        assert s is not None
        state, reason = ((DriverState.FAULT, self.link_fault) if self.link_fault
                         else (s.state, s.reason))
        now = self.now()
        age = now - s.last_command_s if s.last_command_s >= 0 else -1.0
        return DriverStatus(state=state, reason=reason, last_command_age_s=age,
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
            self._publish_joints(self._joints(q, -1, 0.0))  # the initial state
            self._publish_status(self.status())
        clock = make_clock("realtime", self.loop_period_s, stop)
        clock.start()
        k = k_last = 0
        last_state = self.safety.state
        next_reconnect = 0.0
        while not stop.is_set():
            if self.lockstep:
                self._wake.wait(self.loop_period_s)
                self._wake.clear()
            else:
                k = clock.next_tick(k)
            with self._lock:
                if self.link_fault:
                    if time.monotonic() < next_reconnect:
                        k += 1
                        continue
                    next_reconnect = time.monotonic() + 1.0
                    if not self._reconnect():
                        k += 1
                        continue
                try:
                    self._period(k, k_last)
                except AxesError as exc:
                    self._lost(k, str(exc))
                    next_reconnect = time.monotonic() + 1.0
                    k += 1
                    continue
                s = self.safety
                if s.state != last_state or (not self.lockstep and k // 10 != k_last // 10):
                    if s.state == DriverState.FAULT and last_state != DriverState.FAULT:
                        self._event(k, f"driver FAULT: {s.reason}")
                    last_state = s.state
                    self._publish_status(self.status())
            k_last = k
            k += 1
        loop = "answered each command's tick" if self.lockstep else str(clock.summary())
        self.log.info("loop: %s%s", loop,
                      f"; link {self.axes.summary()}" if self.axes.summary() else "")

    def _period(self, k: int, k_last: int) -> None:
        """One pass: move, write, read, publish (under the lock)."""
        s = self.safety
        if self.lockstep:
            self.axes.write(s.q if self._pending else None)
            q = self.axes.read()
            if self._pending and np.all(np.abs(q - s.q) <= self.axes.reach_tolerance):
                tick, t_sim = self._pending.pop(0)
                self._publish_joints(self._joints(q, tick, t_sim))
                self._publish_status(self.status())
            return
        # the axes move for the time that passed, also over skipped periods, but never for
        # longer than the watchdog time: after a stall the set-point does not leap ahead
        s.advance(min(self.loop_period_s * max(1, k - k_last), s.watchdog_s), self.now())
        self.axes.write(s.q if s.state == DriverState.ENABLED else None)
        self._publish_joints(self._joints(self.axes.read(), k, self.now()))

    def _lost(self, k: int, why: str) -> None:
        if not self.link_fault:
            self.link_fault = f"axes: {why}"
            self._event(k, self.link_fault)
            self._publish_status(self.status())

    def _reconnect(self) -> bool:
        try:
            q = self.axes.reconnect()
        except AxesError as exc:
            self.log.warning("axes still unreachable: %s", exc)
            return False
        self.safety = self._new_safety(q)
        self.link_fault = ""
        self.log.info("axes back")
        return True

    def _event(self, k: int, text: str) -> None:
        self.log.error("FAULT: %s", text)
        if self._on_event is not None:
            self._on_event(k, self.now(), text)
