"""The controller: one of the three laws at period T, on the measured tip.

Each step it solves the nominal model, sends the batch of perturbed solves (J, C and, for
reshaping, the exact UME gradient) to the live model workers in shares, re-sends a share
elsewhere if its worker dies or times out (and solves it itself as a last resort), and
publishes ``joints/servo_jp`` and ``status/controller`` (error, isotropy, cost, step time,
why a command was limited). lockstep: step k waits for the measurement of tick k and the
joints of tick k-1; realtime: a periodic loop on the wall clock that acts on the newest due
tick (skipping ticks it is too late for), holds on a stale measurement, and counts a deadline
missed for every tick whose command was not published within T of its due time.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import uuid

import numpy as np
import zenoh

from ctr_common.bus import Inbox, live_names
from ctr_common.clock import make_clock
from ctr_common.control import ControlGains, ControlStop
from ctr_common.mechanics import Guess, Model
from ctr_common.messages import (
    ControllerStatus,
    JointCommand,
    JointState,
    MessageError,
    SolveReply,
    SolveRequest,
    TipMeasurement,
    TipUnavailable,
    decode,
    encode,
)
from ctr_common.steering import Steering, SteeringConfig
from ctr_common.study import study_circle
from services.runtime import Context, main


class WorkerPool:
    """Row solver over the live model workers (found by their liveliness tokens)."""

    def __init__(self, ctx: Context, model: Model, timeout_s: float, max_workers: int = 0):
        self.ctx = ctx
        self.model = model
        self.timeout_s = timeout_s
        self.max_workers = max_workers
        self.prefix = ctx.keys.worker_alive("")[:-1].rstrip("/")
        self.alive: set[str] = set(live_names(ctx.session, self.prefix))
        self.lock = threading.Lock()
        self.resent = 0
        self.local = 0
        self.min_rows_remote = 32  # below this a round trip costs more than the solves
        self.trace: list[tuple[float, float, float]] = []  # (to worker, compute, back) ms
        self.own_share = (os.cpu_count() or 1) > len(self.alive) + 2
        self._sub = ctx.session.liveliness().declare_subscriber(
            self.prefix + "/**", self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self.prefix) + 1:]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
                self.ctx.log.warning("model worker %s is gone", name)

    def workers(self) -> list[str]:
        with self.lock:
            names = sorted(self.alive)
        return names[: self.max_workers] if self.max_workers > 0 else names

    def _send(self, worker: str, req: SolveRequest):
        req.stamp = time.time()
        return self.ctx.session.get(self.ctx.keys.solve(worker), payload=encode(req),
                                    timeout=self.timeout_s, target=zenoh.QueryTarget.ALL,
                                    consolidation=zenoh.ConsolidationMode.NONE)

    @staticmethod
    def _collect(handler, expect_rows: int, rid: str) -> SolveReply | None:
        for reply in handler:
            if reply.ok is None:
                continue
            try:
                rep = decode(reply.ok.payload.to_bytes(), SolveReply)
            except MessageError:
                continue
            if rep.request_id == rid and rep.tips.shape[0] == expect_rows:
                return rep
        return None

    def __call__(self, Q, F, guess: Guess, grid, starts):
        """Solve the rows: small batches here; large ones in shares, one for this process
        (computed while the workers compute theirs) and one per live worker."""
        n_rows = Q.shape[0]
        names = self.workers()
        tips = np.full((n_rows, 3), np.nan)
        ok = np.zeros(n_rows, dtype=bool)
        Z = np.full((n_rows, self.model.n + 2), np.nan)
        if not names or n_rows < self.min_rows_remote:
            return self.model.solve_tips(Q, F, guess, grid=grid, starts=starts)
        B = guess.B if guess.B is not None else np.zeros((0, 0))
        # with spare cores the controller takes a share too (on two cores it only adds
        # contention: measured 91 % of 50 ms deadlines with, 97.5 % without)
        own = 1 if self.own_share else 0
        parts = np.array_split(np.arange(n_rows), len(names) + own)
        mine = parts[0] if own else np.zeros(0, dtype=np.int64)
        shares = parts[own:]
        pending = []
        for worker, rows in zip(names, shares, strict=True):
            if rows.size == 0:
                continue
            rid = uuid.uuid4().hex
            req = SolveRequest(Q=Q[rows], F=F[rows], z=guess.z, guess_q=guess.q,
                               guess_force=guess.force, B=B,
                               grid=np.asarray(grid if grid is not None else [], dtype=np.int64),
                               starts=starts[rows] if starts is not None else np.zeros((0, 0)),
                               request_id=rid)
            pending.append((worker, rows, req, self._send(worker, req)))
        if mine.size:
            t, o, z = self.model.solve_tips(Q[mine], F[mine], guess, grid=grid,
                                            starts=None if starts is None else starts[mine])
            tips[mine], ok[mine], Z[mine] = t, o, z
        for worker, rows, req, handler in pending:
            rep = self._collect(handler, rows.size, req.request_id)
            if rep is not None:
                now = time.time()
                self.trace.append((1e3 * (rep.stamp - rep.compute_ms / 1e3 - req.stamp),
                                   rep.compute_ms, 1e3 * (now - rep.stamp)))
            if rep is None:
                rep = self._resend(worker, rows, req)
            if rep is None:
                self.local += 1
                t, o, z = self.model.solve_tips(Q[rows], F[rows], guess, grid=grid,
                                                starts=None if starts is None else starts[rows])
                tips[rows], ok[rows], Z[rows] = t, o, z
                continue
            tips[rows], ok[rows], Z[rows] = rep.tips, rep.ok, rep.Z
        return tips, ok, Z

    def _resend(self, failed: str, rows, req: SolveRequest) -> SolveReply | None:
        self.ctx.log.warning("model worker %s did not answer its %d rows: re-sending",
                             failed, rows.size)
        with self.lock:
            self.alive.discard(failed)
        for other in self.workers():
            self.resent += 1
            rep = self._collect(self._send(other, req), rows.size, req.request_id)
            if rep is not None:
                return rep
        return None


def run(ctx: Context) -> int:
    cfg = ctx.deploy.section("controller")
    run_cfg = ctx.deploy.section("run")
    period = run_cfg["period_s"]
    robot = ctx.deploy.robot
    model = Model(robot)
    steering_cfg = SteeringConfig(
        law=cfg["law"], period_s=period,
        gains=ControlGains(K=cfg["K"], upsilon=cfg["upsilon"], dls_lambda=cfg["dls_lambda"]),
        max_speed_beta_m_s=cfg["max_speed_beta_m_s"],
        max_speed_alpha_rad_s=cfg["max_speed_alpha_rad_s"])
    pool = WorkerPool(ctx, model, cfg["query_timeout_s"], cfg["workers"])
    steering = Steering(model, steering_cfg, row_solver=pool)
    duration = run_cfg["duration_s"]
    traj = study_circle(robot, radius_m=ctx.deploy.tables["trajectory"]["radius_m"],
                        period_s=duration)
    tips = Inbox(ctx.session, ctx.keys.measured_cp, TipMeasurement, on_reject=ctx.reject)
    unavailable = Inbox(ctx.session, ctx.keys.tip_unavailable, TipUnavailable,
                        on_reject=ctx.reject)
    joints = Inbox(ctx.session, ctx.keys.measured_js, JointState, on_reject=ctx.reject)
    K = round(duration / period)
    if not ctx.wait_for_start():
        return 0
    ctx.log.info("running %s for %d steps (%d model workers)", cfg["law"], K,
                 len(pool.workers()))
    misses = 0
    age_ms: list[float] = []  # how old the measurement was when its step started
    timings: list[dict[str, float]] = []  # the steps' parts (ms)
    lockstep = ctx.mode == "lockstep"
    clock = make_clock(ctx.mode, period, ctx.stop)
    if ctx.recorder is not None:
        ctx.recorder.log_static_path(np.array([traj.at(clock.time_of(k))[0] for k in range(K)]))
    if not lockstep and not _inputs_live(ctx, tips, joints, run_cfg["start_timeout_s"]):
        return 1
    clock.start()
    k = 0
    last: JointCommand | None = None  # the newest command sent
    while k < K and not ctx.stop.is_set():
        free = time.time()  # the loop is ready for the next tick
        j = clock.next_tick(k)
        misses += j - k  # ticks already past when the loop came round: no command for them
        k = j
        if k >= K:
            break
        t = clock.time_of(k)
        due = clock.wall_of(k)
        recv = 0.0
        if lockstep:
            js = joints.wait(lambda m, k=k: m.tick >= k - 1, 20.0)
            js_recv = joints.received_stamp
            meas = _lockstep_measurement(tips, unavailable, k, 20.0)
            if js is None or meas is None:
                ctx.log.error("lockstep: no measurement for tick %d", k)
                return 1
            if isinstance(meas, TipUnavailable):  # no tip from bad data: hold, say why
                last = JointCommand(q=js.setpoint, tick=k, t_sim=t)
                ctx.publish(ctx.keys.servo_jp, last)
                _status(ctx, k, t, None, "HOLD", f"no tip: {meas.reason}", False, due)
                k += 1
                continue
        else:
            meas, recv = tips.fresh_with_stamp(cfg["max_measurement_age_s"])
            js, js_recv = joints.fresh_with_stamp(cfg["max_measurement_age_s"])
            if meas is None or js is None:
                misses += 1
                _status(ctx, k, t, None, "HOLD", "stale measurement or joint state: "
                        "no command sent", True, due)
                k += 1
                continue
        xd, xd_dot = traj.at(t)
        t0 = time.perf_counter()
        start_stamp = time.time()
        q_set, dt = _set_point(js, js_recv, last, k, period)
        try:
            rep = steering.step(js.q, meas.tip, xd, xd_dot, q_set=q_set, dt_s=dt)
        except ControlStop as exc:
            ctx.log.error("controller stopped at t = %.2f s: %s", t, exc.reason)
            _status(ctx, k, t, meas, "FAULT", exc.reason, False, due)
            return 1
        compute_ms = rep.timings_ms["total"]
        timings.append(rep.timings_ms)
        # held on purpose: the sample's wait for its tick (or, when the loop overran, for the
        # step before to finish), and the computation; the rest is messaging and scheduling
        held_ms = 1e3 * max(0.0, max(due, free) - recv) + compute_ms if recv else compute_ms
        cmd = JointCommand(q=rep.q_cmd, tick=k, t_sim=t, meas_stamp=meas.stamp,
                           held_ms=held_ms)
        ctx.publish(ctx.keys.servo_jp, cmd)
        last = cmd
        step_ms = 1e3 * (time.perf_counter() - t0)
        lateness_ms = 1e3 * (cmd.stamp - due)
        deadline_missed = not lockstep and lateness_ms > 1e3 * period
        misses += int(deadline_missed)
        if recv:
            age_ms.append(1e3 * (start_stamp - meas.stamp))
        if step_ms > 0.5e3 * period:
            ctx.log.warning("slow step %d: %.1f ms (%s)", k, step_ms, ", ".join(
                f"{name} {v:.1f}" for name, v in rep.timings_ms.items()))
        st = ControllerStatus(x_desired=xd, x_measured=meas.tip, mu=rep.mu, tick=k, t_sim=t,
                              state="ENABLED", error_m=rep.error_m, isotropy=rep.isotropy,
                              cost=rep.cost, margin=rep.margin, step_ms=step_ms,
                              meas_tick=meas.tick, deadline_missed=deadline_missed,
                              due_stamp=due, lateness_ms=lateness_ms,
                              limited=rep.clamped + rep.speed_limited)
        ctx.publish(ctx.keys.status("controller"), st)
        if ctx.recorder is not None:
            ctx.recorder.log_step(
                k, t, tip_measured=meas.tip, tip_desired=xd, mu=rep.mu, joints=js.q,
                scalars={"tip_error_mm": 1e3 * rep.error_m, "isotropy": rep.isotropy,
                         "cost": rep.cost, "step_ms": step_ms, "lateness_ms": lateness_ms},
                events=[("INFO", r) for r in rep.clamped])
        k += 1
    ctx.log.info("loop: %s", clock.summary())
    if timings:
        ctx.log.info("step parts (ms, median): %s", ", ".join(
            f"{name} {np.median([t[name] for t in timings]):.2f}" for name in timings[0]))
    if pool.trace:
        tr = np.array(pool.trace)
        p50, p99 = np.percentile(tr, 50, axis=0), np.percentile(tr, 99, axis=0)
        ctx.log.info("worker shares (ms): to worker %.2f / %.2f, compute %.2f / %.2f, back "
                     "%.2f / %.2f (median / p99)", p50[0], p99[0], p50[1], p99[1], p50[2],
                     p99[2])
    lat50, lat99 = tips.latency_ms()
    ctx.log.info("measurement transport %.2f ms median, %.2f ms p99", lat50, lat99)
    if age_ms:  # (the loop's messaging latency is measured where commands arrive: the driver)
        pm = np.percentile(age_ms, [50, 99])
        ctx.log.info("measurement age when its step started: %.2f ms median, %.2f ms p99",
                     pm[0], pm[1])
    _status(ctx, K, K * period, None, "DONE",
            f"{K} steps, {misses} deadline misses, {pool.resent} shares re-sent, "
            f"{pool.local} solved locally; measurement transport {lat50:.2f} ms median, "
            f"{lat99:.2f} ms p99", False)
    ctx.stop.wait(2.0)
    tips.close()
    joints.close()
    return 0


def _set_point(js: JointState, js_recv: float, last: JointCommand | None, k: int,
               period: float) -> tuple[np.ndarray, float]:
    """The set-point to integrate the command of tick ``k`` from, and the time it covers.
    The driver's reported set-point, unless the joint state predates our newest command (in
    realtime a step that overran starts before the driver has answered): then that command.
    The time covers the ticks since the newest command (at most 3: after a longer gap the
    loop starts again rather than catching up). In lockstep the driver has always answered
    and every tick has its command: the set-point and one period."""
    if last is None:
        return js.setpoint, period
    answered = js.cmd_tick >= last.tick or js_recv > last.stamp + _DRIVER_ANSWER_S
    q_set = js.setpoint if answered else last.q
    return q_set, period * min(max(k - last.tick, 1), 3)


_DRIVER_ANSWER_S = 0.05  # a joint state received this long after a command reflects it


def _inputs_live(ctx: Context, tips: Inbox, joints: Inbox, timeout_s: float) -> bool:
    """realtime: tick 0 is due once the first tip measurement and joint state are in (the
    cameras may still be calibrating when the run starts); a FAULT if they never come."""
    t0 = time.monotonic()
    for inbox, what in ((tips, "tip measurement"), (joints, "joint state")):
        while inbox.wait(lambda m: True, 0.1) is None:
            if ctx.stop.is_set():
                return False
            if time.monotonic() - t0 > timeout_s:
                reason = f"no {what} within {timeout_s:.0f} s of the start"
                ctx.log.error("controller stopped: %s", reason)
                _status(ctx, 0, 0.0, None, "FAULT", reason, False)
                return False
    ctx.log.info("inputs live %.0f ms after the start", 1e3 * (time.monotonic() - t0))
    return True


def _lockstep_measurement(tips: Inbox, unavailable: Inbox, k: int, timeout_s: float):
    """The tip of tick k, or the notice that there is none (whichever arrives)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = tips.wait(lambda m: m.tick >= k, 0.02)
        if m is not None and m.tick == k:
            return m
        u = unavailable.latest
        if u is not None and u.tick == k:
            return u
    return None


def _status(ctx: Context, k: int, t: float, meas, state: str, reason: str,
            missed: bool, due: float = 0.0) -> None:
    nan3 = np.full(3, np.nan)
    ctx.publish(ctx.keys.status("controller"), ControllerStatus(
        x_desired=nan3, x_measured=meas.tip if meas is not None else nan3,
        mu=np.full((3, 3), np.nan), tick=k, t_sim=t, state=state, error_m=float("nan"),
        isotropy=float("nan"), cost=float("nan"), margin=float("nan"), step_ms=0.0,
        meas_tick=meas.tick if meas is not None else -1, deadline_missed=missed, limited=[],
        due_stamp=due, lateness_ms=float("nan"), reason=reason))


if __name__ == "__main__":
    sys.exit(main("controller", run))
