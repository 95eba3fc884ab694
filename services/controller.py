"""The controller process: one of the three laws at period T, on the measured tip; or, with
``[controller] task = "poses"``, the robot taken through the ``[poses]`` configurations in joint
space (ctr_common/control/poses.py), each held pose announced on ``calibration/pose``.

Each tick it runs one :class:`ctr_common.control.steering.Steering` step (the perturbed solves
spread over the live model workers by :class:`ctr_common.control.worker_pool.WorkerPool`),
publishes ``joints/servo_jp`` and ``status/controller``. lockstep: tick k waits for the
measurement of tick k and the joints of tick k-1; realtime: a periodic loop on the monotonic
clock (a stepped wall clock changes nothing it decides) that acts on the newest due tick
(skipping ticks it is too late for), holds the driver's set-point on a stale tip, sends nothing
on a stale joint state, and counts a deadline missed for every tick whose command was not
published within T of its due time.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ctr_common.control.laws import ControlGains, ControlStop
from ctr_common.control.limits import clearance_limits, enforce_limits
from ctr_common.control.setpoint import set_point
from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.control.worker_pool import WorkerPool
from ctr_common.model.mechanics import Model
from ctr_common.model.springs import solve_with_springs
from ctr_common.runtime.bus import wait_first, wait_tick
from ctr_common.runtime.clock import make_clock
from ctr_common.runtime.messages import (
    ControllerStatus,
    JointCommand,
    JointState,
    PoseReached,
    TipMeasurement,
    TipUnavailable,
)
from ctr_common.runtime.service import Context, main
from ctr_common.runtime.states import ControllerState, DriverState

#: a pose is reached when every measured joint is this close to it (m, rad)
POSE_TOL_M, POSE_TOL_RAD = 2e-4, 2e-3


def run(ctx: Context) -> int:
    cfg, period = ctx.deploy.controller, ctx.deploy.run.control_period_s
    duration = ctx.deploy.run.duration_s
    model = Model(ctx.robot)
    pool = WorkerPool(ctx.session, ctx.keys, model, ctx.log, cfg.query_timeout_s,
                      cfg.max_workers, min_remote_rows=cfg.min_remote_rows)
    steering = Steering(model, SteeringConfig(
        law=cfg.law, period_s=period,
        gains=ControlGains(K=cfg.K, upsilon=cfg.upsilon, dls_lambda=cfg.dls_lambda),
        max_speed_beta_m_s=cfg.max_speed_beta_m_s,
        max_speed_alpha_rad_s=cfg.max_speed_alpha_rad_s, min_margin=cfg.min_margin,
        clearance_m=ctx.deploy.motor_driver.clearance_m,  # the driver then never clamps
        metric=cfg.metric,
        force_direction=tuple(cfg.force_direction) if cfg.force_direction else None,
        nu=cfg.nu, stiffness_n_per_m=cfg.stiffness_n_per_m, kinematics=cfg.kinematics,
        gradient=cfg.gradient),
        row_solver=pool)
    traj = ctx.deploy.desired_trajectory(ctx.robot, ctx.q0)
    poses = ctx.deploy.pose_schedule(ctx.robot, ctx.q0) if cfg.task == "poses" else None
    for i, why in (poses.skipped.items() if poses is not None else ()):
        ctx.log.warning("pose %d skipped: %s", i, why)
    guess = [None]  # the model's last solution, poses task (warm start)
    springs = tuple(ctx.deploy.plant.springs)  # known springs at the tip: part of the model
    tips = ctx.inbox(ctx.keys.measured_cp, TipMeasurement)
    unavailable = ctx.inbox(ctx.keys.tip_unavailable, TipUnavailable)
    joints = ctx.inbox(ctx.keys.measured_js, JointState)

    def status(state: ControllerState, k: int, t: float, reason: str, **kw) -> None:
        ctx.publish(ctx.keys.status("controller"),
                    ControllerStatus.without_step(state, reason, tick=k, t_sim=t, **kw))

    sent_at = [0.0]  # when the newest command was sent (monotonic s)

    def send(cmd: JointCommand) -> JointCommand:
        """Publish ``cmd`` on ``joints/servo_jp``, noting when (for ``set_point``)."""
        ctx.publish(ctx.keys.servo_jp, cmd)
        sent_at[0] = time.monotonic()
        return cmd

    def hold(js: JointState, js_recv: float, last: JointCommand | None, k: int, t: float,
             reason: str, due: float, missed: bool = False) -> JointCommand:
        """Send back for tick k the set-point the next command would start from (the
        driver's, or our newest command when the joint state predates it: ``set_point``),
        PAUSED with why; the command sent."""
        q = set_point(js, js_recv, last, sent_at[0], k, period)[0]
        cmd = send(JointCommand(q=q, tick=k, t_sim=t))
        status(ControllerState.PAUSED, k, t, reason, due_stamp=due, deadline_missed=missed)
        return cmd

    progress = [0]  # the poses task's place in its schedule: ticks held do not advance it

    def pose_step(js: JointState, meas: TipMeasurement | None, k: int, t: float, due: float
                  ) -> tuple[JointCommand, bool]:
        """One tick of the poses task: the schedule's next command (made safe), the pose
        announced where its hold starts, and the nominal model's tip at the measured joints as
        the desired tip (so the run's error is the model's error against the cameras; none
        when the cameras give no tip: the task moves in joint space without it). Returns the
        command and whether its deadline was missed (realtime)."""
        t0 = time.perf_counter()
        p = progress[0]
        progress[0] += 1
        q_cmd, events = enforce_limits(poses.at(p), js.q, ctx.robot)
        q_cmd, inside = clearance_limits(q_cmd, js.setpoint, ctx.robot,
                                         ctx.deploy.motor_driver.clearance_m)
        events = [*events, *inside]
        if p == 0:  # the poses the schedule leaves out, announced as not reached, with why
            for j, why in poses.skipped.items():
                ctx.publish(ctx.keys.pose_reached, PoseReached(
                    q=poses.targets[j], q_measured=js.q, pose=j, tick=k, until_tick=k, t_sim=t,
                    reached=False, reason=f"not visited: {why}"))
        i = poses.pose_announced_at(p)
        if i is not None:
            n = ctx.robot.n
            off = np.abs(js.q - poses.targets[i])
            ok = bool(off[:n].max() <= POSE_TOL_M and off[n:].max() <= POSE_TOL_RAD)
            why = "" if ok else (f"measured joints off the pose by {1e3 * off[:n].max():.3f} "
                                 f"mm, {off[n:].max():.4f} rad")
            ctx.publish(ctx.keys.pose_reached, PoseReached(
                q=poses.targets[i], q_measured=js.q, pose=i, tick=k,
                until_tick=k + poses.hold_ticks - 1, t_sim=t, reached=ok, reason=why))
            ctx.log.info("pose %d of %d %s at t = %.2f s%s", i + 1, len(poses.targets),
                         "held" if ok else "NOT reached", t, f": {why}" if why else "")
        cmd = send(JointCommand(q=q_cmd, tick=k, t_sim=t,
                                meas_stamp=meas.stamp if meas else 0.0,
                                held_ms=1e3 * (time.perf_counter() - t0)))
        lateness_ms = 1e3 * (sent_at[0] - clock.due_monotonic(k))
        step_ms = 1e3 * (time.perf_counter() - t0)
        # the model's tip for the report only, after the command is out
        sol = solve_with_springs(model, js.q, springs, guess[0])  # (no springs: plain solve)
        guess[0] = sol.guess if sol.converged else None
        x_model = sol.tip if sol.converged else np.full(3, np.nan)
        tip = meas.tip if meas is not None else np.full(3, np.nan)
        err = float(np.linalg.norm(tip - x_model))
        st = ControllerStatus.without_step(ControllerState.ENABLED, "" if sol.converged else
                                           f"model: {sol.reason}", tick=k, t_sim=t,
                                           x_measured=tip, meas_tick=meas.tick if meas else -1,
                                           due_stamp=due)
        st.x_desired, st.error_m, st.margin, st.step_ms = x_model, err, sol.margin, step_ms
        st.lateness_ms = lateness_ms
        st.deadline_missed = ctx.mode != "lockstep" and st.lateness_ms > 1e3 * period
        st.limited, st.limit_kinds = [str(e) for e in events], [str(e.kind) for e in events]
        ctx.publish(ctx.keys.status("controller"), st)
        if ctx.recorder is not None:
            ctx.recorder.log_step(k, t, tip_measured=tip, tip_desired=x_model,
                                  joints=js.q, scalars={"tip_error_mm": 1e3 * err,
                                                        "model_margin": sol.margin,
                                                        "step_ms": step_ms})
        return cmd, st.deadline_missed

    K = round(duration / period)
    if poses is None:  # (the poses task runs no law)
        steering.prime(ctx.q0)  # the first step starts warm, with every kernel loaded
    if not ctx.wait_for_start():
        return 0
    ctx.log.info("running %s for %d steps (%d model workers)",
                 cfg.law if poses is None else
                 f"{len(poses.targets) - len(poses.skipped)} poses", K,
                 len(pool.workers()))
    misses = 0
    lockstep = ctx.mode == "lockstep"
    clock = make_clock(ctx.mode, period, ctx.stop)
    if ctx.recorder is not None and poses is None:
        ctx.recorder.log_static_path(np.array([traj.at(clock.time_of(k))[0] for k in range(K)]))
    if not lockstep:  # tick 0 is due once the first tip and joint state are in
        t0 = time.monotonic()
        missing = wait_first({"tip measurement": tips, "joint state": joints},
                             cfg.first_input_timeout_s, ctx.stop)
        if missing:
            reason = f"no {missing} within {cfg.first_input_timeout_s:.0f} s of the start"
            ctx.log.error("controller stopped: %s", reason)
            status(ControllerState.FAULT, 0, 0.0, reason)
        if missing is not None:
            return 1
        ctx.log.info("inputs live %.0f ms after the start", 1e3 * (time.monotonic() - t0))
    clock.start()
    k = 0
    last: JointCommand | None = None  # the newest command sent
    blind_since: float | None = None  # realtime: when the tip went stale (monotonic s)
    while k < K and not ctx.stop.is_set():
        free = time.monotonic()  # the loop is ready for the next tick
        j = clock.next_tick(k)
        misses += j - k  # ticks already past when the loop came round: no command for them
        k = j
        if k >= K:
            break
        t, due = clock.time_of(k), clock.wall_of(k)
        recv = 0.0
        if lockstep:
            js = joints.wait(lambda m, k=k: m.tick >= k - 1, 20.0)
            js_recv = joints.received_at
            meas = wait_tick([tips, unavailable], k, 20.0)
            if js is None or meas is None:
                ctx.log.error("lockstep: no %s for tick %d", " and no ".join(
                    what for what, m in (("joint state", js), ("tip measurement", meas))
                    if m is None), k)
                return 1
            if isinstance(meas, TipUnavailable) and poses is not None:
                meas = None  # the poses task moves in joint space: it goes on without a tip
            elif isinstance(meas, TipUnavailable):  # no tip from bad data: hold, say why
                last = hold(js, js_recv, last, k, t, f"no tip: {meas.reason}", due)
                k += 1
                continue
        else:
            meas, recv = tips.fresh_with_arrival(cfg.max_measurement_age_s)
            js, js_recv = joints.fresh_with_arrival(cfg.max_measurement_age_s)
            if js is not None and meas is None and poses is not None:
                pass  # the poses task needs the joints only
            elif js is None:  # the driver's own link: its watchdog decides
                misses += 1
                status(ControllerState.PAUSED, k, t, "stale joint state: no command sent",
                       deadline_missed=True, due_stamp=due)
                k += 1
                continue
            elif meas is None and js.state != DriverState.FAULT:
                # blind, not dead: hold where the driver is heading (its set-point, or our
                # newest command if the joint state predates it), so that its watchdog keeps
                # meaning "no controller" (a camera's 250 ms gap latched a FAULT in soaks);
                # no control happened, so the tick counts as missed. Blind too long: FAULT
                now = time.monotonic()
                blind_since = now if blind_since is None else blind_since
                if now - blind_since > cfg.max_blind_s:
                    reason = (f"no fresh tip measurement for {now - blind_since:.2f} s "
                              f"([controller] max_blind_s {cfg.max_blind_s:g} s)")
                    ctx.log.error("controller stopped at t = %.2f s: %s", t, reason)
                    status(ControllerState.FAULT, k, t, reason, due_stamp=due)
                    return 1
                misses += 1
                last = hold(js, js_recv, last, k, t, "stale tip measurement: holding", due,
                            missed=True)
                k += 1
                continue
            blind_since = None
        if js.state == DriverState.FAULT:  # the driver holds until reset: hold with it
            last = hold(js, js_recv, last, k, t, "driver FAULT: holding until it is reset", due)
            k += 1
            continue
        if poses is not None:
            last, missed = pose_step(js, meas, k, t, due)
            misses += int(missed)
            k += 1
            continue
        xd, xd_dot = traj.at(t)
        t0 = time.perf_counter()
        q_set, dt = set_point(js, js_recv, last, sent_at[0], k, period)
        try:
            rep = steering.step(js.q, meas.tip, xd, xd_dot, q_set=q_set, dt_s=dt)
        except ControlStop as exc:
            ctx.log.error("controller stopped at t = %.2f s: %s", t, exc.reason)
            status(ControllerState.FAULT, k, t, exc.reason, x_measured=meas.tip,
                   meas_tick=meas.tick, due_stamp=due)
            return 1
        # held on purpose: the sample's wait for its tick (or, when the loop overran, for the
        # step before to finish), and the computation; the rest is messaging and scheduling
        compute_ms = rep.timings_ms["total"]
        # (monotonic times: a stepped wall clock changes none of these)
        due_m = clock.due_monotonic(k)
        held_ms = 1e3 * max(0.0, max(due_m, free) - recv) + compute_ms if recv else compute_ms
        last = send(JointCommand(q=rep.q_cmd, tick=k, t_sim=t, meas_stamp=meas.stamp,
                                 held_ms=held_ms))
        step_ms = 1e3 * (time.perf_counter() - t0)
        lateness_ms = 1e3 * (sent_at[0] - due_m)
        deadline_missed = not lockstep and lateness_ms > 1e3 * period
        misses += int(deadline_missed)
        if step_ms > 0.5e3 * period:
            ctx.log.warning("slow step %d: %.1f ms (%s)", k, step_ms, ", ".join(
                f"{name} {v:.1f}" for name, v in rep.timings_ms.items()))
        limits = rep.clamped + rep.speed_limited + rep.stability
        ctx.publish(ctx.keys.status("controller"), ControllerStatus(
            x_desired=xd, x_measured=meas.tip, mu=rep.mu, tick=k, t_sim=t,
            state=ControllerState.ENABLED, error_m=rep.error_m, isotropy=rep.isotropy,
            isotropy_mm=rep.isotropy_mm, isotropy_ume=rep.isotropy_ume, cost=rep.cost,
            margin=rep.margin, step_ms=step_ms, meas_tick=meas.tick,
            deadline_missed=deadline_missed, due_stamp=due, lateness_ms=lateness_ms,
            limited=[str(e) for e in limits], limit_kinds=[str(e.kind) for e in limits]))
        if ctx.recorder is not None:
            ctx.recorder.log_step(
                k, t, tip_measured=meas.tip, tip_desired=xd, mu=rep.mu, joints=js.q,
                scalars={"tip_error_mm": 1e3 * rep.error_m, "isotropy": rep.isotropy,
                         "isotropy_mm": rep.isotropy_mm, "isotropy_ume": rep.isotropy_ume,
                         "cost": rep.cost, "model_margin": rep.margin, "step_ms": step_ms,
                         "lateness_ms": lateness_ms},
                events=[("INFO", str(r)) for r in rep.clamped])
        k += 1
    ctx.log.info("loop: %s", clock.summary())
    ctx.log.info("step parts (ms, median): %s; %s", steering.timing_summary(), pool.summary())
    lat50, lat99 = tips.latency_ms()
    k = min(k, K)
    early = "" if k >= K else " (stopped early: the run was stopped)"
    status(ControllerState.DONE, k, k * period,
           f"{k} of {K} steps{early}, {misses} deadline misses, {pool.resent} shares re-sent, "
           f"{pool.local} solved locally; measurement transport {lat50:.2f} ms median, "
           f"{lat99:.2f} ms p99")
    ctx.stop.wait(2.0)
    for inbox in (tips, unavailable, joints):
        inbox.close()
    pool.close()
    return 0


if __name__ == "__main__":
    sys.exit(main("controller", run))
