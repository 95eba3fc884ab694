"""The motor driver process: ``joints/servo_jp`` in, safe motion of the axes,
``joints/measured_js`` and ``status/motor_driver`` out.

Wiring of :class:`ctr_common.hardware.driver.MotorDriver` (one loop, the limits of eq. 17 and
the tip order, speed limits, command watchdog) to the backend of ``[motor_driver] backend``:
``sim`` (ideal axes) or ``serial`` (the board of docs/serial-protocol.md on ``port``, or the
emulator the launcher started, handed over in ``CTR_MOTOR_PORT``).
"""

from __future__ import annotations

import os
import sys

from ctr_common.hardware.driver import AxesError, MotorDriver
from ctr_common.hardware.safety import DriverSafety
from ctr_common.runtime.messages import DriverReset, JointCommand, TipMeasurement
from ctr_common.runtime.service import Context, ServiceSpec, main

#: the driver holds its axes itself before it exits: when the launcher dies it is stopped,
#: not killed
SERVICE = ServiceSpec("motor_driver", holds_hardware=True)


def _axes(ctx: Context):
    cfg = ctx.deploy.motor_driver
    if cfg.backend == "sim":
        from ctr_common.hardware.sim_axes import SimAxes

        return SimAxes(ctx.q0)
    from ctr_common.hardware.protocol import Scales
    from ctr_common.hardware.serial_axes import SerialAxes, SerialMotorBackend

    scales = Scales(counts_per_m=cfg.counts_per_m, counts_per_rad=cfg.counts_per_rad)
    backend = SerialMotorBackend(ctx.robot, scales, response_timeout_s=cfg.response_timeout_s,
                                 retries=cfg.retries)
    return SerialAxes(backend, os.environ.get("CTR_MOTOR_PORT") or cfg.port, cfg.baud)


def run(ctx: Context) -> int:
    cfg = ctx.deploy.motor_driver
    axes = _axes(ctx)

    def on_event(k: int, t: float, text: str) -> None:
        if ctx.recorder is not None:
            ctx.recorder.log_step(k, t, events=[("ERROR", text)])

    driver = MotorDriver(
        ctx.robot, axes, control_period_s=ctx.deploy.run.control_period_s,
        loop_period_s=cfg.loop_period_s, **DriverSafety.settings_from_table(cfg),
        lockstep=ctx.mode == "lockstep",
        publish_joints=lambda m: ctx.publish(ctx.keys.measured_js, m),
        publish_status=lambda m: ctx.publish(ctx.keys.status("motor_driver"), m),
        log=ctx.log, on_event=on_event)
    try:
        driver.open()
    except AxesError as exc:
        ctx.log.error("cannot open the axes: %s", exc)
        return 1
    # one controller, this run's, newest command first (docs/security.md)
    # realtime: a command longer than the watchdog time on its way is no command (a slow
    # link delivers them regularly, and would keep the watchdog quiet)
    inbox = ctx.inbox(ctx.keys.servo_jp, JointCommand, on_message=driver.on_command,
                      single_source=True, newest_only=True,
                      max_transit_s=0.0 if ctx.mode == "lockstep" else cfg.watchdog_s)
    driver.inbox_rejected = lambda: inbox.rejected

    # the camera against the encoders: the measured tip against the model at the measured
    # joints (newest measurement only: a solve each, never a backlog)
    tips = None
    if cfg.tip_hold_m > 0:
        from ctr_common.hardware.tip_check import TipConsistency
        from ctr_common.model.mechanics import Model

        check = TipConsistency(Model(ctx.robot), warn_m=cfg.tip_warn_m, hold_m=cfg.tip_hold_m,
                               springs=tuple(ctx.deploy.plant.springs))
        check.warm(ctx.q0)  # load the compiled code now, not at the first tip

        def on_tip(msg: TipMeasurement) -> None:
            q = driver.measured_q
            if q is None:
                return
            verdict = check.check(q, msg.tip)
            if verdict.action == "warn":
                ctx.log.warning("tip check: %s", verdict.reason)
            elif verdict.action == "hold":
                driver.fault(f"tip check: {verdict.reason}")

        tips = ctx.inbox(ctx.keys.measured_cp, TipMeasurement, on_message=on_tip,
                         newest_only=True)
    # a latched FAULT is cleared only by an explicit reset: the launcher or `ctr driver reset`
    resets = ctx.inbox(ctx.keys.driver_reset, DriverReset,
                       on_message=lambda m: driver.reset(m.by or m.source))
    try:
        if not ctx.wait_for_start():
            return 0
        try:
            driver.run(ctx.stop)
        except AxesError as exc:
            ctx.log.error("cannot enable the axes: %s", exc)
            return 1
    finally:
        inbox.close()
        resets.close()
        if tips is not None:
            tips.close()
            ctx.log.info("tip check: %d tips, the farthest %.2f mm from the model", check.checked,
                         1e3 * check.worst_m)
        axes.close()
    for t, why in driver.faults:
        ctx.log.error("FAULT at %.3f s: %s", t, why)
    lat50, lat99 = inbox.latency_ms()
    if lat50 == lat50:  # not NaN: commands came
        ctx.log.info("command transport %.2f ms median, %.2f ms p99", lat50, lat99)
    driver.latency.report(ctx.log, ctx.run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
