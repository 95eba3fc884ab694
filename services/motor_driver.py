"""The motor driver: takes ``joints/servo_jp``, moves the axes safely, publishes
``joints/measured_js`` and ``status/motor_driver``.

Backend ``sim`` (here): ideal axes, rate-limited. Whatever it is sent, it enforces the joint
limits (eq. 17) and the tip order, limits the speed, and holds position with FAULT when no
valid command arrived within the watchdog time (100 ms). lockstep: one motion per command
(tick k in, tick k out); realtime: runs every ``[motor_driver] period_s``.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from ctr_common.bus import Inbox
from ctr_common.clock import make_clock
from ctr_common.messages import DriverStatus, JointCommand, JointState
from ctr_common.motors import DriverSafety
from ctr_common.simulation import PAPER_Q0
from services.runtime import Context, main


def run(ctx: Context) -> int:
    cfg = ctx.deploy.section("motor_driver")
    if cfg["backend"] != "sim":
        ctx.log.error("backend %r is not available in this build (only 'sim')", cfg["backend"])
        return 2
    period = ctx.deploy.tables["run"]["period_s"]
    robot = ctx.deploy.robot
    safety = DriverSafety(robot, np.array(PAPER_Q0), cfg["max_speed_beta_m_s"],
                          cfg["max_speed_alpha_rad_s"], cfg["watchdog_s"])
    lock = threading.Lock()
    t0 = time.monotonic()
    limited_log: list[str] = []

    def now() -> float:
        return time.monotonic() - t0

    def status() -> None:
        age = now() - safety.last_command_s if safety.last_command_s >= 0 else -1.0
        ctx.publish(ctx.keys.status("motor_driver"), DriverStatus(
            state=safety.state, reason=safety.reason, last_command_age_s=age,
            hold_since_s=safety.hold_since_s, last_command_s=safety.last_command_s,
            limited=limited_log[-5:], rejected=safety.rejected + inbox.rejected))

    def publish_joints(tick: int, t_sim: float) -> None:
        ctx.publish(ctx.keys.measured_js, JointState(q=safety.q, tick=tick, t_sim=t_sim,
                                                     state=safety.state))

    def on_command(msg: JointCommand) -> None:
        with lock:
            reasons = safety.command(msg.q, now())
            if reasons:
                limited_log.extend(reasons)
                for r in reasons:
                    ctx.log.info("command limited: %s", r)
            if ctx.mode == "lockstep":
                safety.advance(period, now())
                publish_joints(msg.tick, msg.t_sim)
                status()

    inbox = Inbox(ctx.session, ctx.keys.servo_jp, JointCommand, on_reject=ctx.reject,
                  on_message=on_command)
    if not ctx.wait_for_start():
        return 0
    publish_joints(-1, 0.0)  # the initial state
    status()
    if ctx.mode == "lockstep":
        ctx.stop.wait()
        inbox.close()
        lat50, lat99 = inbox.latency_ms()
        ctx.log.info("command transport %.2f ms median, %.2f ms p99", lat50, lat99)
        return 0
    dt = cfg["period_s"]
    clock = make_clock("realtime", dt, ctx.stop)
    clock.start()
    k = 0
    last_state = safety.state
    while not ctx.stop.is_set():
        clock.wait(k)
        with lock:
            safety.advance(dt, now())
            publish_joints(k, now())
            if safety.state != last_state or k % 10 == 0:
                if safety.state == "FAULT" and last_state != "FAULT":
                    ctx.log.error("FAULT: %s", safety.reason)
                    if ctx.recorder is not None:
                        ctx.recorder.log_step(k, now(), events=[("ERROR", f"driver FAULT: "
                                                                 f"{safety.reason}")])
                last_state = safety.state
                status()
        k += 1
    ctx.log.info("loop: %s", clock.summary())
    inbox.close()
    lat50, lat99 = inbox.latency_ms()
    ctx.log.info("command transport %.2f ms median, %.2f ms p99", lat50, lat99)
    return 0


if __name__ == "__main__":
    sys.exit(main("motor_driver", run))
