"""The motor driver: takes ``joints/servo_jp``, moves the axes safely, publishes
``joints/measured_js`` and ``status/motor_driver``.

Whatever it is sent, it enforces the joint limits (eq. 17) and the tip order, limits the
speed, and holds position with FAULT when no valid command arrived within the watchdog time
(100 ms) (:class:`ctr_common.motors.DriverSafety`, shared by both backends):

* ``sim``: ideal axes. lockstep: one motion per command (tick k in, tick k out); realtime:
  every ``[motor_driver] period_s``.
* ``serial``: the board of docs/serial-protocol.md on ``[motor_driver] port`` (a device, or
  the emulator the launcher started: ``CTR_MOTOR_PORT``). Every period it sends the position
  DriverSafety approved (or only reads the state while it holds) and publishes the encoder
  positions the board reports; a lost port is a FAULT, and the driver reconnects once a second
  until the port is back. lockstep: a command's tick is answered once the axes have reached
  its set-point (simulated time stands still meanwhile, so no watchdog fires).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import deque

import numpy as np

from ctr_common.bus import Inbox
from ctr_common.clock import make_clock
from ctr_common.messages import DriverStatus, JointCommand, JointState
from ctr_common.motors import DriverSafety
from ctr_common.simulation import PAPER_Q0
from services.runtime import Context, main


def run(ctx: Context) -> int:
    cfg = ctx.deploy.section("motor_driver")
    backends = {"sim": run_sim, "serial": run_serial}
    return backends[cfg["backend"]](ctx, cfg)


class _Status:
    """Publishes the driver's status; keeps the reasons of limited commands."""

    def __init__(self, ctx: Context, safety: DriverSafety, inbox_rejected) -> None:
        self.ctx, self.safety, self.limited = ctx, safety, []
        self.inbox_rejected = inbox_rejected
        self.link = ""

    def publish(self, now_s: float) -> None:
        s = self.safety
        state, reason = (("FAULT", self.link) if self.link else (s.state, s.reason))
        age = now_s - s.last_command_s if s.last_command_s >= 0 else -1.0
        self.ctx.publish(self.ctx.keys.status("motor_driver"), DriverStatus(
            state=state, reason=reason, last_command_age_s=age, hold_since_s=s.hold_since_s,
            last_command_s=s.last_command_s, limited=self.limited[-5:],
            rejected=s.rejected + self.inbox_rejected()))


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

    def report(self, ctx: Context) -> None:
        """Log median and p99; with a run folder, keep (received at, latency ms) per command
        in ``loop_latency.npy``."""
        if not self.ms:
            return
        a = np.array(self.ms)
        p50, p99 = np.percentile(a[:, 1], [50, 99])
        ctx.log.info("loop messaging latency (measurement published -> command received, "
                     "less compute and the wait for the tick): %.2f ms median, %.2f ms p99 "
                     "over %d commands", p50, p99, a.shape[0])
        if ctx.run_dir is not None:
            ctx.run_dir.mkdir(parents=True, exist_ok=True)
            np.save(ctx.run_dir / "loop_latency.npy", a)


def run_sim(ctx: Context, cfg: dict) -> int:
    period = ctx.deploy.tables["run"]["period_s"]
    robot = ctx.deploy.robot
    safety = DriverSafety(robot, np.array(PAPER_Q0), cfg["max_speed_beta_m_s"],
                          cfg["max_speed_alpha_rad_s"], cfg["watchdog_s"])
    lock = threading.Lock()
    t0 = time.monotonic()

    def now() -> float:
        return time.monotonic() - t0

    def publish_joints(tick: int, t_sim: float) -> None:
        ctx.publish(ctx.keys.measured_js, _joint_state(safety, safety.q, tick, t_sim))

    latency = LoopLatency()

    def on_command(msg: JointCommand) -> None:
        latency.add(msg)
        with lock:
            reasons = safety.command(msg.q, now(), msg.tick)
            if reasons:
                status.limited.extend(reasons)
                for r in reasons:
                    ctx.log.info("command limited: %s", r)
            if ctx.mode == "lockstep":
                safety.advance(period, now())
                publish_joints(msg.tick, msg.t_sim)
                status.publish(now())

    inbox = Inbox(ctx.session, ctx.keys.servo_jp, JointCommand, on_reject=ctx.reject,
                  on_message=on_command)
    status = _Status(ctx, safety, lambda: inbox.rejected)
    if not ctx.wait_for_start():
        return 0
    publish_joints(-1, 0.0)  # the initial state
    status.publish(now())
    if ctx.mode == "lockstep":
        ctx.stop.wait()
    else:
        dt = cfg["period_s"]
        clock = make_clock("realtime", dt, ctx.stop)
        clock.start()
        k = k_last = 0
        last_state = safety.state
        while not ctx.stop.is_set():
            k = clock.next_tick(k)
            with lock:
                # the axes move for the time that passed, also over skipped periods
                safety.advance(dt * max(1, k - k_last), now())
                publish_joints(k, now())
                if safety.state != last_state or k // 10 != k_last // 10:
                    _state_change(ctx, k, now(), last_state, safety.state, safety.reason)
                    last_state = safety.state
                    status.publish(now())
            k_last = k
            k += 1
        ctx.log.info("loop: %s", clock.summary())
    inbox.close()
    lat50, lat99 = inbox.latency_ms()
    if np.isfinite(lat50):
        ctx.log.info("command transport %.2f ms median, %.2f ms p99", lat50, lat99)
    latency.report(ctx)
    return 0


def _joint_state(safety: DriverSafety, q: np.ndarray, tick: int, t: float) -> JointState:
    """The axes at ``q`` (measured), heading for the set-point the driver accepted."""
    return JointState(q=q, tick=tick, t_sim=t, setpoint=safety.target,
                      cmd_tick=safety.target_tick, state=safety.state)


def _state_change(ctx: Context, k: int, t: float, old: str, new: str, reason: str) -> None:
    if new == "FAULT" and old != "FAULT":
        ctx.log.error("FAULT: %s", reason)
        if ctx.recorder is not None:
            ctx.recorder.log_step(k, t, events=[("ERROR", f"driver FAULT: {reason}")])


def run_serial(ctx: Context, cfg: dict) -> int:
    from ctr_common.motor_serial import BoardRefusedError, SerialLinkError, SerialMotorBackend
    from ctr_common.serial_protocol import Scales

    robot = ctx.deploy.robot
    period = ctx.deploy.tables["run"]["period_s"]
    port = os.environ.get("CTR_MOTOR_PORT") or cfg["port"]
    scales = Scales.from_dict({"counts_per_m": cfg["counts_per_m"],
                               "counts_per_rad": cfg["counts_per_rad"]})
    backend = SerialMotorBackend(robot, scales, response_timeout_s=cfg["response_timeout_s"],
                                 retries=cfg["retries"])
    try:
        board = backend.open(port, cfg["baud"])  # disabled: its link watchdog is not armed
    except (SerialLinkError, BoardRefusedError) as exc:
        ctx.log.error("cannot open the board on %s: %s", port, exc)
        return 1
    safety = DriverSafety(robot, board.q, cfg["max_speed_beta_m_s"],
                          cfg["max_speed_alpha_rad_s"], cfg["watchdog_s"])
    lock = threading.Lock()
    lockstep = ctx.mode == "lockstep"
    pending: list = []  # lockstep: the command tick waiting for the axes to arrive
    sim_now = [0.0]
    t0 = time.monotonic()

    def now() -> float:  # simulated time in lockstep (the watchdog must not see wall time)
        return sim_now[0] if lockstep else time.monotonic() - t0

    latency = LoopLatency()

    def on_command(msg: JointCommand) -> None:
        latency.add(msg)
        with lock:
            if lockstep:
                sim_now[0] = msg.t_sim
                reasons = safety.command(msg.q, now(), msg.tick)
                safety.advance(period, now())
                pending.append((msg.tick, msg.t_sim, time.monotonic()))
            else:
                reasons = safety.command(msg.q, now(), msg.tick)
            if reasons:
                status.limited.extend(reasons)

    inbox = Inbox(ctx.session, ctx.keys.servo_jp, JointCommand, on_reject=ctx.reject,
                  on_message=on_command)
    status = _Status(ctx, safety, lambda: inbox.rejected)
    if not ctx.wait_for_start():
        backend.close()
        return 0
    try:
        board = backend.enable()  # from here on the board expects a frame every < 200 ms
    except (SerialLinkError, BoardRefusedError) as exc:
        ctx.log.error("cannot enable the board on %s: %s", port, exc)
        backend.close()
        return 1
    ctx.publish(ctx.keys.measured_js, _joint_state(safety, board.q, -1, 0.0))
    dt = cfg["period_s"]
    clock = make_clock("realtime", dt, ctx.stop)  # the serial link runs on the wall clock
    clock.start()
    k = 0
    last_state = safety.state
    next_reconnect = next_status = 0.0
    per_count = 1.0 / np.abs(scales.per_unit)
    while not ctx.stop.is_set():
        k = clock.next_tick(k) + 1
        with lock:
            try:
                if status.link:
                    if time.monotonic() < next_reconnect:
                        continue
                    next_reconnect = time.monotonic() + 1.0
                    board = backend.reconnect()
                    board = backend.enable()
                    safety = DriverSafety(robot, board.q, cfg["max_speed_beta_m_s"],
                                          cfg["max_speed_alpha_rad_s"], cfg["watchdog_s"])
                    status.safety = safety
                    status.link = ""
                    ctx.log.info("board back on %s", port)
                if lockstep:
                    board = (backend.send_targets(safety.q) if pending
                             else backend.read_state())
                    if pending and np.all(np.abs(board.q - safety.q) <= 1.5 * per_count):
                        tick, t_sim, _ = pending.pop(0)
                        ctx.publish(ctx.keys.measured_js,
                                    _joint_state(safety, board.q, tick, t_sim))
                        status.publish(now())
                else:
                    board = backend.step(now(), safety).state  # moves for the time passed
                    ctx.publish(ctx.keys.measured_js,
                                _joint_state(safety, board.q, k, now()))
            except (SerialLinkError, BoardRefusedError, ValueError) as exc:
                if not status.link:
                    status.link = f"serial link: {exc}"
                    ctx.log.error("FAULT: %s", status.link)
                    if ctx.recorder is not None:
                        ctx.recorder.log_step(k, now(), events=[("ERROR", status.link)])
                    status.publish(now())
                next_reconnect = time.monotonic() + 1.0
                continue
            if safety.state != last_state or time.monotonic() >= next_status:
                next_status = time.monotonic() + 10 * dt
                _state_change(ctx, k, now(), last_state, safety.state, safety.reason)
                last_state = safety.state
                status.publish(now())
    ctx.log.info("loop: %s; link %s", clock.summary(), backend.link_stats())
    latency.report(ctx)
    with lock:
        backend.close()
    inbox.close()
    return 0


if __name__ == "__main__":
    sys.exit(main("motor_driver", run))
