"""The controller as a tickable loop: what a tick does, apart from the loop that times it.

A tick is read, then acted on. An input reader (:class:`LockstepInputs`, :class:`RealtimeInputs`)
returns the tick's :class:`Inputs`, or why there are none: :class:`Hold` (send the set-point
back, PAUSED), :class:`Skip` (send nothing, PAUSED, a missed deadline) or :class:`Fault` (FAULT,
the loop ends). :meth:`ControllerLoop.on_tick` acts on that: it runs the task (:class:`Tracking`,
the Steering law along a trajectory; :class:`Poses`, a pose schedule in joint space), emits the
command, the status and the recorded step through a :class:`ControllerSink` (the bus in the
service, lists in a test) and returns them as a :class:`TickOutput`. :meth:`ControllerLoop.run`
is the timing: a :class:`~ctr_common.runtime.clock.Clock` says which tick is next, and ticks it
is too late for count as missed.

Every time here is ``time.monotonic()`` (s) unless it says wall clock: a stepped wall clock
changes nothing the loop decides. Joints are [beta (m), alpha (rad)], tips in m in the base
frame.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ctr_common.control.laws import ControlStop
from ctr_common.control.limits import clearance_limits, enforce_limits
from ctr_common.control.setpoint import set_point
from ctr_common.model.springs import solve_with_springs
from ctr_common.runtime.bus import wait_first, wait_tick
from ctr_common.runtime.clock import Clock
from ctr_common.runtime.messages import (
    ControllerStatus,
    JointCommand,
    JointState,
    PoseReached,
    TipMeasurement,
    TipUnavailable,
)
from ctr_common.runtime.states import ControllerState, DriverState

__all__ = [
    "LOCKSTEP_WAIT_S", "POSE_TOL_M", "POSE_TOL_RAD", "SLOW_STEP_FRACTION", "BusSink",
    "ControllerLoop", "ControllerSink", "Fault", "Hold", "Inputs", "LockstepInputs", "Outcome",
    "Plan", "Poses", "Reading", "RealtimeInputs", "RecordedStep", "Skip", "TickOutput",
    "TickTime", "Tracking",
]

#: lockstep: a stage that has not answered tick k within this long (s) is gone, not slow
LOCKSTEP_WAIT_S = 20.0
#: a step taking more than this share of the period is logged with its parts
SLOW_STEP_FRACTION = 0.5
#: a pose is reached when every measured joint is this close to it (m, rad): a few encoder
#: counts, well under what the cameras resolve
POSE_TOL_M, POSE_TOL_RAD = 2e-4, 2e-3


# --- what a tick reads --------------------------------------------------------------------

@dataclass(frozen=True)
class TickTime:
    """When tick ``k`` is.

    Attributes
    ----------
    k : int
        The tick.
    t : float
        Its simulated time (s since the start).
    due : float
        Wall clock (``time.time()``, s) at which it was due: for the record only.
    due_m : float
        Monotonic time (s) at which it is due: what lateness is measured against.
    free : float
        Monotonic time (s) at which the loop was ready for it.
    """

    k: int
    t: float
    due: float
    due_m: float
    free: float


@dataclass(frozen=True)
class Inputs:
    """The inputs a tick acts on: the joint state ``js`` (arrived at ``js_recv``), and the tip
    measurement ``meas`` (arrived at ``recv``; 0 in lockstep), None when the task goes on
    without one."""

    when: TickTime
    js: JointState
    js_recv: float
    meas: TipMeasurement | None
    recv: float = 0.0


@dataclass(frozen=True)
class Hold:
    """No control this tick: send back the set-point the next command would start from, PAUSED
    with ``reason``; ``missed`` counts the tick as a missed deadline."""

    when: TickTime
    js: JointState
    js_recv: float
    reason: str
    missed: bool = False


@dataclass(frozen=True)
class Skip:
    """No command this tick (the joint state is stale: the driver's watchdog decides), PAUSED,
    a missed deadline."""

    when: TickTime
    reason: str


@dataclass(frozen=True)
class Fault:
    """The loop ends (exit 1). ``announce``: with a FAULT status (else only logged: a lockstep
    stage that is gone); ``x_measured`` (m) and ``meas_tick``: the measurement it came on."""

    when: TickTime
    reason: str
    announce: bool = True
    x_measured: np.ndarray | None = None
    meas_tick: int = -1


Reading = Inputs | Hold | Skip | Fault


class LockstepInputs:
    """Lockstep reader: tick k waits for the joint state of tick k - 1 or later and for the tip
    of tick k (or the notice that there is none).

    Parameters
    ----------
    joints, tips, unavailable : Inbox
        ``joints/measured_js``, ``tip/measured_cp``, ``tip/unavailable``.
    tip_optional : bool
        The task goes on without a tip (the poses task); else a tick without one holds.
    wait_s : float
        How long (s) to wait for each before the run is given up.
    """

    def __init__(self, joints, tips, unavailable, *, tip_optional: bool,
                 wait_s: float = LOCKSTEP_WAIT_S):
        self.joints, self.tips, self.unavailable = joints, tips, unavailable
        self.tip_optional, self.wait_s = tip_optional, wait_s

    def first_inputs(self) -> str | None:
        """Lockstep waits tick by tick: nothing to wait for before tick 0 (None)."""
        return None

    def read(self, when: TickTime) -> Reading:
        """Wait for tick ``when.k``'s inputs.

        Parameters
        ----------
        when : TickTime
            The tick.

        Returns
        -------
        Inputs, Hold or Fault
            The inputs; a :class:`Hold` on a tip the cameras could not give (unless the tip is
            optional: then inputs without one); a :class:`Fault`, not announced, when one did
            not come within ``wait_s``.
        """
        k = when.k
        js = self.joints.wait(lambda m, k=k: m.tick >= k - 1, self.wait_s)
        js_recv = self.joints.received_at
        meas = wait_tick([self.tips, self.unavailable], k, self.wait_s)
        if js is None or meas is None:
            lost = " and no ".join(what for what, m in (("joint state", js),
                                                        ("tip measurement", meas)) if m is None)
            return Fault(when, f"lockstep: no {lost} for tick {k}", announce=False)
        if isinstance(meas, TipUnavailable):
            if not self.tip_optional:  # no tip from bad data: hold, say why
                return Hold(when, js, js_recv, f"no tip: {meas.reason}")
            meas = None
        return Inputs(when, js, js_recv, meas)


class RealtimeInputs:
    """Realtime reader: the newest tip and joint state, if at most ``max_age_s`` old.

    A stale joint state sends nothing (:class:`Skip`: the driver's own link, its watchdog
    decides). A stale tip holds where the driver is heading, so that its watchdog keeps meaning
    "no controller", and the tick counts as missed; blind for longer than ``max_blind_s``:
    :class:`Fault`. A driver in FAULT is not blind-timed (the loop holds with it).

    Parameters
    ----------
    joints, tips : Inbox
        ``joints/measured_js`` and ``tip/measured_cp``.
    max_age_s, max_blind_s, first_timeout_s : float
        ``[controller] max_measurement_age_s``, ``max_blind_s``, ``first_input_timeout_s`` (s).
    stop : threading.Event
        Ends the wait for the first inputs.
    tip_optional : bool
        The task goes on without a tip (the poses task).
    log : logging.Logger
    now : callable
        The monotonic clock (s).
    """

    def __init__(self, joints, tips, *, max_age_s: float, max_blind_s: float,
                 first_timeout_s: float, stop: threading.Event, tip_optional: bool,
                 log: logging.Logger, now: Callable[[], float] = time.monotonic):
        self.joints, self.tips = joints, tips
        self.max_age_s, self.max_blind_s = max_age_s, max_blind_s
        self.first_timeout_s, self.stop = first_timeout_s, stop
        self.tip_optional, self.log, self.now = tip_optional, log, now
        self.blind_since: float | None = None  # when the tip went stale (monotonic s)

    def first_inputs(self) -> str | None:
        """Wait until a tip and a joint state have come (tick 0 is due once both are in).

        Returns
        -------
        str or None
            None when both came; why not when one did not come within ``first_timeout_s``;
            "" when stopped first.
        """
        t0 = self.now()
        missing = wait_first({"tip measurement": self.tips, "joint state": self.joints},
                             self.first_timeout_s, self.stop)
        if missing is None:
            self.log.info("inputs live %.0f ms after the start", 1e3 * (self.now() - t0))
            return None
        return missing and f"no {missing} within {self.first_timeout_s:.0f} s of the start"

    def read(self, when: TickTime) -> Reading:
        """The newest inputs for tick ``when.k`` (policies in the class docstring).

        Parameters
        ----------
        when : TickTime
            The tick.

        Returns
        -------
        Inputs, Skip, Hold or Fault
            The inputs (with their arrival times, monotonic s), or why there are none.
        """
        meas, recv = self.tips.fresh_with_arrival(self.max_age_s)
        js, js_recv = self.joints.fresh_with_arrival(self.max_age_s)
        if js is not None and meas is None and self.tip_optional:
            pass  # the poses task needs the joints only
        elif js is None:
            return Skip(when, "stale joint state: no command sent")
        elif meas is None and js.state != DriverState.FAULT:
            now = self.now()
            self.blind_since = now if self.blind_since is None else self.blind_since
            if now - self.blind_since > self.max_blind_s:
                return Fault(when, f"no fresh tip measurement for {now - self.blind_since:.2f} "
                                   f"s ([controller] max_blind_s {self.max_blind_s:g} s)")
            return Hold(when, js, js_recv, "stale tip measurement: holding", missed=True)
        self.blind_since = None
        return Inputs(when, js, js_recv, meas, recv)


# --- what a tick emits --------------------------------------------------------------------

@dataclass
class RecordedStep:
    """One control step for the run's recording (the keywords of ``RunRecorder.log_step``)."""

    k: int
    t: float
    fields: dict


class ControllerSink(Protocol):
    """Where a controller's outputs go: the bus and the recording, or lists in a test."""

    def command(self, cmd: JointCommand) -> None:
        """Send a command (``joints/servo_jp``)."""

    def status(self, status: ControllerStatus) -> None:
        """Publish a status (``status/controller``)."""

    def pose(self, msg: PoseReached) -> None:
        """Announce a pose (``calibration/pose``)."""

    def record(self, step: RecordedStep) -> None:
        """Record a control step."""

    def path(self, points_m: np.ndarray) -> None:
        """Record the desired path, (M, 3) m."""


class BusSink:
    """The service's sink: publishes through a :class:`~ctr_common.runtime.service.Context`
    and records to its recorder, if any."""

    def __init__(self, ctx):
        self.ctx = ctx

    def command(self, cmd: JointCommand) -> None:
        self.ctx.publish(self.ctx.keys.servo_jp, cmd)

    def status(self, status: ControllerStatus) -> None:
        self.ctx.publish(self.ctx.keys.status("controller"), status)

    def pose(self, msg: PoseReached) -> None:
        self.ctx.publish(self.ctx.keys.pose_reached, msg)

    def record(self, step: RecordedStep) -> None:
        if self.ctx.recorder is not None:
            self.ctx.recorder.log_step(step.k, step.t, **step.fields)

    def path(self, points_m: np.ndarray) -> None:
        if self.ctx.recorder is not None:
            self.ctx.recorder.log_static_path(points_m)


@dataclass
class TickOutput:
    """What a tick emitted: the command (None: nothing sent), the status, the recorded step
    (None: not a control step), the poses announced, whether the tick missed its deadline, and
    the loop's exit code when it ends here (None: it goes on)."""

    command: JointCommand | None
    status: ControllerStatus
    step: RecordedStep | None = None
    announced: list[PoseReached] = field(default_factory=list)
    missed: bool = False
    exit_code: int | None = None


# --- the tasks ----------------------------------------------------------------------------

@dataclass
class Plan:
    """A task's command for a tick, before it is sent: ``t0`` (``time.perf_counter()``) when the
    step began, the poses it announced before the command, and what it keeps for the report."""

    t0: float
    command: JointCommand
    announced: list[PoseReached] = field(default_factory=list)
    detail: object = None


@dataclass
class Outcome:
    """A step's report, once its command is out: the one path to the status and the recording.

    ``x_desired`` and ``x_measured`` (m, base frame), the tip error (m), the model's margin,
    the limits applied, and (a law's step) mu, isotropies, cost; NaN or None when the task has
    none. ``events`` are recorded as INFO events; ``timings_ms``: the step's parts (the slow-step
    warning names them; None: no warning). ``scalars``: the task's own recorded series.
    """

    x_desired: np.ndarray
    x_measured: np.ndarray
    meas_tick: int
    error_m: float
    margin: float
    limits: list = field(default_factory=list)
    robust_margin: float = math.nan  # the least over the plausible plants (a law's step)
    reason: str = ""
    mu: np.ndarray | None = None
    isotropy: float = math.nan
    isotropy_mm: float = math.nan
    isotropy_ume: float = math.nan
    cost: float = math.nan
    scalars: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    timings_ms: dict | None = None
    # the poses task's recording has no lateness series
    record_lateness: bool = True


class Tracking:
    """The tracking task: one Steering step per tick towards ``trajectory.at(t)``.

    Parameters
    ----------
    steering : Steering
        The control step (its law, limits and model).
    trajectory : object
        ``at(t) -> (x_d (m), x_d_dot (m/s))``, base frame.
    period_s : float
        The control period T (s).
    """

    needs_tip = True

    def __init__(self, steering, trajectory, period_s: float):
        self.steering, self.trajectory, self.period_s = steering, trajectory, period_s

    def path(self, clock: Clock, ticks: int) -> np.ndarray | None:
        """The desired tip at every tick, (ticks, 3) m, for the recording."""
        return np.array([self.trajectory.at(clock.time_of(k))[0] for k in range(ticks)])

    def plan(self, k: int, inp: Inputs, last: JointCommand | None, last_sent: float,
             sink: ControllerSink) -> Plan | Fault:
        """The law's command for tick ``k``, integrated from the set-point rule's start.

        Parameters
        ----------
        k : int
            The tick.
        inp : Inputs
            Its joint state and tip measurement (m, base frame).
        last : JointCommand or None
            The newest command sent, and ``last_sent`` when (monotonic s): ``set_point``.
        sink : ControllerSink
            Unused (the tracking task announces nothing).

        Returns
        -------
        Plan or Fault
            The command (m, rad) with ``held_ms``; a :class:`Fault` on a
            :class:`~ctr_common.control.laws.ControlStop`.
        """
        js, meas, when = inp.js, inp.meas, inp.when
        xd, xd_dot = self.trajectory.at(when.t)
        t0 = time.perf_counter()
        q_set, dt = set_point(js, inp.js_recv, last, last_sent, k, self.period_s)
        try:
            rep = self.steering.step(js.q, meas.tip, xd, xd_dot, q_set=q_set, dt_s=dt)
        except ControlStop as exc:
            return Fault(when, exc.reason, x_measured=meas.tip, meas_tick=meas.tick)
        # held on purpose: the sample's wait for its tick (or, when the loop overran, for the
        # step before to finish), and the computation; the rest is messaging and scheduling
        compute_ms = rep.timings_ms["total"]
        held_ms = (1e3 * max(0.0, max(when.due_m, when.free) - inp.recv) + compute_ms
                   if inp.recv else compute_ms)
        cmd = JointCommand(q=rep.q_cmd, tick=k, t_sim=when.t, meas_stamp=meas.stamp,
                           held_ms=held_ms)
        return Plan(t0, cmd, detail=(xd, rep))

    def outcome(self, k: int, inp: Inputs, plan: Plan) -> Outcome:
        """The step's report (:class:`Outcome`) from the Steering step's, once the command
        is out: desired and measured tip (m, base frame), mu, isotropies, cost, limits."""
        xd, rep = plan.detail
        return Outcome(
            x_desired=xd, x_measured=inp.meas.tip, meas_tick=inp.meas.tick, error_m=rep.error_m,
            margin=rep.margin, limits=rep.clamped + rep.speed_limited + rep.stability,
            robust_margin=rep.robust_margin,
            mu=rep.mu, isotropy=rep.isotropy, isotropy_mm=rep.isotropy_mm,
            isotropy_ume=rep.isotropy_ume, cost=rep.cost,
            scalars={"isotropy": rep.isotropy, "isotropy_mm": rep.isotropy_mm,
                     "isotropy_ume": rep.isotropy_ume, "cost": rep.cost},
            events=[("INFO", str(r)) for r in rep.clamped], timings_ms=rep.timings_ms)


class Poses:
    """The poses task: the schedule's joints, made safe, one row per tick; each pose announced
    where its hold starts. Ticks held (no tip, driver FAULT) do not advance it.

    The desired tip it reports is the nominal model's at the measured joints, so the run's
    error is the model's error against the measured tip (NaN without one).

    Parameters
    ----------
    schedule : PoseSchedule
        ``ctr_common.control.poses``: the rows, the poses, their hold and the skipped ones.
    model : Model
        The nominal model, for the report.
    robot : Robot
        The limits the command is kept in.
    springs : tuple of Spring
        Known springs at the tip: part of the model.
    clearance_m : float
        ``[motor_driver] clearance_m``: the driver then never clamps.
    log : logging.Logger
    """

    needs_tip = False

    def __init__(self, schedule, model, robot, springs, clearance_m: float,
                 log: logging.Logger):
        self.schedule, self.model, self.robot = schedule, model, robot
        self.springs, self.clearance_m, self.log = tuple(springs), clearance_m, log
        self.progress = 0  # the place in the schedule: ticks held do not advance it
        self.guess = None  # the model's last solution (warm start)

    def path(self, clock: Clock, ticks: int) -> np.ndarray | None:
        """No desired path: the task moves in joint space."""
        return None

    def _announcements(self, p: int, js: JointState, k: int, t: float) -> list[PoseReached]:
        """The poses announced at schedule row ``p``: at row 0 the poses the schedule leaves
        out (not reached, with why), and the pose whose hold starts there."""
        out, sched = [], self.schedule
        if p == 0:
            for j, why in sched.skipped.items():
                out.append(PoseReached(q=sched.targets[j], q_measured=js.q, pose=j, tick=k,
                                       until_tick=k, t_sim=t, reached=False,
                                       reason=f"not visited: {why}"))
        i = sched.pose_announced_at(p)
        if i is not None:
            n = self.robot.n
            off = np.abs(js.q - sched.targets[i])
            ok = bool(off[:n].max() <= POSE_TOL_M and off[n:].max() <= POSE_TOL_RAD)
            why = "" if ok else (f"measured joints off the pose by {1e3 * off[:n].max():.3f} "
                                 f"mm, {off[n:].max():.4f} rad")
            out.append(PoseReached(q=sched.targets[i], q_measured=js.q, pose=i, tick=k,
                                   until_tick=k + sched.hold_ticks - 1, t_sim=t, reached=ok,
                                   reason=why))
            self.log.info("pose %d of %d %s at t = %.2f s%s", i + 1, len(sched.targets),
                          "held" if ok else "NOT reached", t, f": {why}" if why else "")
        return out

    def plan(self, k: int, inp: Inputs, last: JointCommand | None, last_sent: float,
             sink: ControllerSink) -> Plan:
        """The schedule's next row made safe (eq. 17, tip order, the driver's clearance).

        Parameters
        ----------
        k : int
            The tick.
        inp : Inputs
            Its joint state (the tip, if any, only for the report).
        last, last_sent :
            Unused (the schedule does not integrate).
        sink : ControllerSink
            The poses announced go out through it, before the command.

        Returns
        -------
        Plan
            The command (m, rad), the poses announced and the limits applied.
        """
        t0 = time.perf_counter()
        js, meas, t = inp.js, inp.meas, inp.when.t
        p = self.progress
        self.progress += 1
        q_cmd, events = enforce_limits(self.schedule.at(p), js.q, self.robot)
        q_cmd, inside = clearance_limits(q_cmd, js.setpoint, self.robot, self.clearance_m)
        announced = self._announcements(p, js, k, t)
        for msg in announced:
            sink.pose(msg)
        cmd = JointCommand(q=q_cmd, tick=k, t_sim=t, meas_stamp=meas.stamp if meas else 0.0,
                           held_ms=1e3 * (time.perf_counter() - t0))
        return Plan(t0, cmd, announced, detail=[*events, *inside])

    def outcome(self, k: int, inp: Inputs, plan: Plan) -> Outcome:
        """The step's report (:class:`Outcome`): the nominal model's tip at the measured
        joints (m, base frame; NaN when it does not converge) against the measured tip, solved
        after the command is out (for the report only)."""
        sol = solve_with_springs(self.model, inp.js.q, self.springs, self.guess)
        self.guess = sol.guess if sol.converged else None
        x_model = sol.tip if sol.converged else np.full(3, np.nan)
        meas = inp.meas
        tip = meas.tip if meas is not None else np.full(3, np.nan)
        return Outcome(x_desired=x_model, x_measured=tip,
                       meas_tick=meas.tick if meas else -1,
                       error_m=float(np.linalg.norm(tip - x_model)), margin=sol.margin,
                       limits=plan.detail,
                       reason="" if sol.converged else f"model: {sol.reason}",
                       record_lateness=False)


# --- the loop -----------------------------------------------------------------------------

class ControllerLoop:
    """The controller's state and its tick, apart from the timing loop (:meth:`run`).

    Parameters
    ----------
    task : Tracking or Poses
        What a control tick does.
    reader : LockstepInputs or RealtimeInputs
        Where a tick's inputs come from.
    sink : ControllerSink
        Where its outputs go.
    clock : Clock
        The run's clock (``make_clock``).
    period_s : float
        The control period T (s).
    lockstep : bool
        Lockstep: no deadline is ever missed (time is simulated).
    log : logging.Logger
    stop : threading.Event
        Ends :meth:`run` between ticks.
    now : callable
        The monotonic clock (s): when commands are sent.
    """

    def __init__(self, task, reader, sink: ControllerSink, clock: Clock, *, period_s: float,
                 lockstep: bool, log: logging.Logger, stop: threading.Event,
                 now: Callable[[], float] = time.monotonic):
        self.task, self.reader, self.sink, self.clock = task, reader, sink, clock
        self.period_s, self.lockstep, self.log, self.stop = period_s, lockstep, log, stop
        self.now = now
        self.last: JointCommand | None = None  # the newest command sent
        self.last_sent = 0.0                   # when it was sent (monotonic s: set_point)
        self.misses = 0                        # ticks without a command in time
        self.ticks_done = 0                    # ticks run (the tick :meth:`run` stopped at)

    # the tick ----------------------------------------------------------------------------

    def on_tick(self, k: int, inputs: Reading) -> TickOutput:
        """Act on tick ``k``'s reading: emit through the sink (command first: its send time
        is the tick's lateness) and return what was emitted.

        Parameters
        ----------
        k : int
            The tick.
        inputs : Inputs, Hold, Skip or Fault
            What the reader found (:meth:`LockstepInputs.read`, :meth:`RealtimeInputs.read`).

        Returns
        -------
        TickOutput
            The command (None when none was sent), status, recorded step and whether the tick
            missed its deadline; ``exit_code`` 1 when the loop ends on a fault.
        """
        if isinstance(inputs, Fault):
            return self._fault(inputs)
        when = inputs.when
        if isinstance(inputs, Skip):
            st = self._paused(when, inputs.reason, missed=True)
            return TickOutput(None, st, missed=True)
        if isinstance(inputs, Hold):
            return self._hold(when, inputs.js, inputs.js_recv, inputs.reason, inputs.missed)
        if inputs.js.state == DriverState.FAULT:  # the driver holds until reset: hold with it
            return self._hold(when, inputs.js, inputs.js_recv,
                              "driver FAULT: holding until it is reset", False)
        return self._step(k, inputs)

    def _send(self, cmd: JointCommand) -> JointCommand:
        self.sink.command(cmd)
        self.last, self.last_sent = cmd, self.now()
        return cmd

    def _paused(self, when: TickTime, reason: str, missed: bool) -> ControllerStatus:
        st = ControllerStatus.without_step(ControllerState.PAUSED, reason, tick=when.k,
                                           t_sim=when.t, due_stamp=when.due,
                                           deadline_missed=missed)
        self.sink.status(st)
        return st

    def _hold(self, when: TickTime, js: JointState, js_recv: float, reason: str,
              missed: bool) -> TickOutput:
        """Send back for the tick the set-point the next command would start from (the
        driver's, or our newest command when the joint state predates it: ``set_point``),
        PAUSED with why."""
        q = set_point(js, js_recv, self.last, self.last_sent, when.k, self.period_s)[0]
        cmd = self._send(JointCommand(q=q, tick=when.k, t_sim=when.t))
        return TickOutput(cmd, self._paused(when, reason, missed), missed=missed)

    def _fault(self, f: Fault) -> TickOutput:
        when = f.when
        st = ControllerStatus.without_step(ControllerState.FAULT, f.reason, tick=when.k,
                                           t_sim=when.t, x_measured=f.x_measured,
                                           meas_tick=f.meas_tick, due_stamp=when.due)
        if f.announce:
            self.log.error("controller stopped at t = %.2f s: %s", when.t, f.reason)
            self.sink.status(st)
        else:
            self.log.error("%s", f.reason)
        return TickOutput(None, st, exit_code=1)

    def _step(self, k: int, inp: Inputs) -> TickOutput:
        """One control step of the task, its status and its recorded step."""
        plan = self.task.plan(k, inp, self.last, self.last_sent, self.sink)
        if isinstance(plan, Fault):
            return self._fault(plan)
        cmd = self._send(plan.command)
        step_ms = 1e3 * (time.perf_counter() - plan.t0)
        lateness_ms = 1e3 * (self.last_sent - inp.when.due_m)
        missed = not self.lockstep and lateness_ms > 1e3 * self.period_s
        o = self.task.outcome(k, inp, plan)
        if o.timings_ms is not None and step_ms > SLOW_STEP_FRACTION * 1e3 * self.period_s:
            self.log.warning("slow step %d: %.1f ms (%s)", k, step_ms, ", ".join(
                f"{name} {v:.1f}" for name, v in o.timings_ms.items()))
        st, step = self._report(k, inp, o, step_ms, lateness_ms, missed)
        self.sink.status(st)
        self.sink.record(step)
        return TickOutput(cmd, st, step, plan.announced, missed)

    def _report(self, k: int, inp: Inputs, o: Outcome, step_ms: float, lateness_ms: float,
                missed: bool) -> tuple[ControllerStatus, RecordedStep]:
        """The status and the recorded step of a control step: one path for every task."""
        limits = o.limits
        st = ControllerStatus(
            x_desired=o.x_desired, x_measured=o.x_measured,
            mu=o.mu if o.mu is not None else np.full((3, 3), np.nan), tick=k, t_sim=inp.when.t,
            state=ControllerState.ENABLED, error_m=o.error_m, isotropy=o.isotropy,
            isotropy_mm=o.isotropy_mm, isotropy_ume=o.isotropy_ume, cost=o.cost,
            margin=o.margin, robust_margin=o.robust_margin, step_ms=step_ms,
            meas_tick=o.meas_tick, deadline_missed=missed,
            due_stamp=inp.when.due, lateness_ms=lateness_ms,
            limited=[str(e) for e in limits], limit_kinds=[str(e.kind) for e in limits],
            reason=o.reason)
        scalars = {"tip_error_mm": 1e3 * o.error_m, **o.scalars, "model_margin": o.margin,
                   "step_ms": step_ms}
        if math.isfinite(o.robust_margin):
            scalars["robust_margin"] = o.robust_margin
        if o.record_lateness:
            scalars["lateness_ms"] = lateness_ms
        fields = {"tip_measured": o.x_measured, "tip_desired": o.x_desired, "joints": inp.js.q,
                  "scalars": scalars}
        if o.mu is not None:
            fields["mu"] = o.mu
        if o.events:
            fields["events"] = o.events
        return st, RecordedStep(k, inp.when.t, fields)

    # the timing --------------------------------------------------------------------------

    def _when(self, k: int, free: float) -> TickTime:
        c = self.clock
        return TickTime(k, c.time_of(k), c.wall_of(k), c.due_monotonic(k), free)

    def run(self, ticks: int) -> int:
        """Run ticks 0 .. ``ticks`` - 1, or until ``stop``.

        The desired path is recorded, tick 0 waits for the first inputs (realtime), then each
        tick is asked of the clock: ticks it is already too late for count as missed.

        Parameters
        ----------
        ticks : int
            The run's number of control periods.

        Returns
        -------
        int
            0, or 1 when the loop ended on a fault (its FAULT status sent, unless a lockstep
            stage was lost). :attr:`ticks_done` and :attr:`misses` are set; the DONE status is
            :meth:`done`'s.
        """
        path = self.task.path(self.clock, ticks)
        if path is not None:
            self.sink.path(path)
        why = self.reader.first_inputs()
        if why:
            self.log.error("controller stopped: %s", why)
            self.sink.status(ControllerStatus.without_step(ControllerState.FAULT, why,
                                                           tick=0, t_sim=0.0))
        if why is not None:  # (stopped first: "")
            return 1
        self.clock.start()
        k = 0
        while k < ticks and not self.stop.is_set():
            free = self.now()  # the loop is ready for the next tick
            j = self.clock.next_tick(k)
            self.misses += j - k  # ticks already past when the loop came round: no command
            k = j
            if k >= ticks:
                break
            out = self.on_tick(k, self.reader.read(self._when(k, free)))
            self.misses += int(out.missed)
            if out.exit_code is not None:
                self.ticks_done = k
                return out.exit_code
            k += 1
        self.ticks_done = min(k, ticks)
        self.log.info("loop: %s", self.clock.summary())
        return 0

    def done(self, ticks: int, note: str) -> ControllerStatus:
        """Publish the DONE status at the tick the loop stopped.

        Parameters
        ----------
        ticks : int
            The ticks planned (as given to :meth:`run`).
        note : str
            The service's figures, after the steps run and the deadline misses.

        Returns
        -------
        ControllerStatus
            The status sent.
        """
        k = self.ticks_done
        early = "" if k >= ticks else " (stopped early: the run was stopped)"
        st = ControllerStatus.without_step(
            ControllerState.DONE, f"{k} of {ticks} steps{early}, {self.misses} deadline misses, "
                                  f"{note}", tick=k, t_sim=k * self.period_s)
        self.sink.status(st)
        return st
