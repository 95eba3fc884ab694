"""The controller process: one of the three laws at period T, on the measured tip; or, with
``[controller] task = "poses"``, the robot taken through the ``[poses]`` configurations in joint
space (ctr_common/control/poses.py), each held pose announced on ``calibration/pose``.

This module is wiring: the model, the worker pool, the Steering law, the trajectory or pose
schedule and the inboxes, handed to :class:`ctr_common.app.controller_loop.ControllerLoop`,
which holds the tick (the task, the hold and fault policies, the status and the recording) and
its timing. lockstep: tick k waits for the measurement of tick k and the joints of tick k-1;
realtime: a periodic loop on the monotonic clock that acts on the newest due tick, holds the
driver's set-point on a stale tip, sends nothing on a stale joint state, and counts a deadline
missed for every tick whose command was not published within T of its due time.
"""

from __future__ import annotations

import sys

from ctr_common.app.compose import desired_trajectory, pose_schedule
from ctr_common.app.controller_loop import (
    BusSink,
    ControllerLoop,
    LockstepInputs,
    Poses,
    RealtimeInputs,
    Tracking,
)
from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.mechanics import Model
from ctr_common.runtime.clock import make_clock
from ctr_common.runtime.config import DeployConfig
from ctr_common.runtime.messages import JointState, TipMeasurement, TipUnavailable
from ctr_common.runtime.service import Context, ServiceSpec, main
from ctr_common.runtime.worker_pool import WorkerPool

#: its recording sends the run's blueprint (runtime.service.ServiceSpec)
SERVICE = ServiceSpec("controller", blueprint=True)

#: s after the DONE status before the inboxes close: the launcher takes the last status
DONE_LINGER_S = 2.0


def _steering_config(deploy: DeployConfig) -> SteeringConfig:
    """The Steering settings of a deploy file (``[controller]``, the period, the driver's
    clearance: the driver then never clamps)."""
    return SteeringConfig.from_table(deploy.controller, period_s=deploy.run.control_period_s,
                                     clearance_m=deploy.motor_driver.clearance_m)


def _task(ctx: Context, model: Model, steering: Steering) -> Tracking | Poses:
    """The deploy's task: tracking its trajectory, or through its pose schedule."""
    period = ctx.deploy.run.control_period_s
    traj = desired_trajectory(ctx.deploy, ctx.robot, ctx.q0)
    if ctx.deploy.controller.task != "poses":
        return Tracking(steering, traj, period)
    poses = pose_schedule(ctx.deploy, ctx.robot, ctx.q0)
    for i, why in poses.skipped.items():
        ctx.log.warning("pose %d skipped: %s", i, why)
    return Poses(poses, model, ctx.robot, ctx.deploy.plant.springs,
                 ctx.deploy.motor_driver.clearance_m, ctx.log)


def run(ctx: Context) -> int:
    cfg, period = ctx.deploy.controller, ctx.deploy.run.control_period_s
    model = Model(ctx.robot)
    pool = WorkerPool(ctx.session, ctx.keys, model, ctx.log, cfg.query_timeout_s,
                      cfg.max_workers, min_remote_rows=cfg.min_remote_rows)
    steering = Steering(model, _steering_config(ctx.deploy), row_solver=pool)
    task = _task(ctx, model, steering)
    tips = ctx.inbox(ctx.keys.measured_cp, TipMeasurement)
    unavailable = ctx.inbox(ctx.keys.tip_unavailable, TipUnavailable)
    joints = ctx.inbox(ctx.keys.measured_js, JointState)
    ticks = round(ctx.deploy.run.duration_s / period)
    if isinstance(task, Tracking):  # (the poses task runs no law)
        steering.prime(ctx.q0)  # the first step starts warm, with every kernel loaded
    if not ctx.wait_for_start():
        return 0
    ctx.log.info("running %s for %d steps (%d model workers)",
                 cfg.law if isinstance(task, Tracking) else
                 f"{len(task.schedule.targets) - len(task.schedule.skipped)} poses", ticks,
                 len(pool.workers()))
    lockstep = ctx.mode == "lockstep"
    clock = make_clock(ctx.mode, period, ctx.stop)
    reader = (LockstepInputs(joints, tips, unavailable, tip_optional=not task.needs_tip)
              if lockstep else
              RealtimeInputs(joints, tips, max_age_s=cfg.max_measurement_age_s,
                             max_blind_s=cfg.max_blind_s,
                             first_timeout_s=cfg.first_input_timeout_s, stop=ctx.stop,
                             tip_optional=not task.needs_tip, log=ctx.log))
    loop = ControllerLoop(task, reader, BusSink(ctx), clock, period_s=period,
                          lockstep=lockstep, log=ctx.log, stop=ctx.stop)
    rc = loop.run(ticks)
    if rc:
        return rc
    ctx.log.info("step parts (ms, median): %s; %s", steering.timing_summary(), pool.summary())
    lat50, lat99 = tips.latency_ms()
    loop.done(ticks, f"{pool.resent} shares re-sent, {pool.local} solved locally; measurement "
                     f"transport {lat50:.2f} ms median, {lat99:.2f} ms p99")
    ctx.stop.wait(DONE_LINGER_S)
    for inbox in (tips, unavailable, joints):
        inbox.close()
    pool.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
