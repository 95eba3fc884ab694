"""The controller's tick without a bus: ControllerLoop.on_tick and the input readers, driven
with hand-made joint states and tips, a real Model and Steering, and a sink made of lists."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import pytest

from ctr_common.app.controller_loop import (
    ControllerLoop,
    Fault,
    Hold,
    Inputs,
    LockstepInputs,
    Poses,
    RealtimeInputs,
    Skip,
    TickTime,
    Tracking,
)
from ctr_common.control.poses import PoseSchedule
from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.mechanics import Model
from ctr_common.model.springs import solve_with_springs
from ctr_common.runtime.clock import Clock, LockstepClock
from ctr_common.runtime.config import load_deploy
from ctr_common.runtime.messages import JointState, TipMeasurement, TipUnavailable
from ctr_common.runtime.states import ControllerState, DriverState
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM

T = 0.05
LOG = logging.getLogger("test_controller_loop")


@pytest.fixture(scope="module")
def model():
    return Model(KHADEM)


@pytest.fixture(scope="module")
def q0():
    return np.asarray(load_deploy("sim").start_q(), float)


class ListSink:
    """Every output in a list, in order."""

    def __init__(self):
        self.commands, self.statuses, self.poses, self.steps, self.paths = [], [], [], [], []
        self.order: list[str] = []

    def command(self, cmd):
        self.commands.append(cmd)
        self.order.append("command")

    def status(self, st):
        self.statuses.append(st)
        self.order.append("status")

    def pose(self, msg):
        self.poses.append(msg)
        self.order.append("pose")

    def record(self, step):
        self.steps.append(step)

    def path(self, points_m):
        self.paths.append(points_m)


class FakeInbox:
    """An inbox holding one message (or none) that arrived at ``received_at``."""

    def __init__(self, msg=None, received_at: float = 0.0):
        self.latest, self.received_at = msg, received_at

    def wait(self, pred, timeout_s):
        return self.latest if self.latest is not None and pred(self.latest) else None

    def fresh_with_arrival(self, max_age_s):
        return (self.latest, self.received_at) if self.latest is not None else (None, 0.0)


def _when(k: int) -> TickTime:
    return TickTime(k, k * T, 1000.0 + k * T, 500.0 + k * T, 500.0 + k * T)


def _js(q, setpoint, *, tick=0, cmd_tick=-1, state=DriverState.ENABLED) -> JointState:
    return JointState(q=np.array(q, float), setpoint=np.array(setpoint, float), tick=tick,
                      cmd_tick=cmd_tick, state=state)


def _tracking_loop(model, q0, *, lockstep=True, clock=None, now=lambda: 500.0):
    steering = Steering(model, SteeringConfig(period_s=T))
    task = Tracking(steering, study_circle(KHADEM, q0=q0), T)
    sink = ListSink()
    loop = ControllerLoop(task, None, sink, clock or LockstepClock(period_s=T), period_s=T,
                          lockstep=lockstep, log=LOG, stop=threading.Event(), now=now)
    return loop, sink


def _off(q0):
    """A set-point distinct from q0 in every joint (m, rad)."""
    return q0 + np.array([1e-4, 2e-4, 3e-4, 0.01, 0.02, 0.03])


def test_a_hold_sends_the_drivers_setpoint_exactly(model, q0):
    loop, sink = _tracking_loop(model, q0)
    setpoint = _off(q0)
    out = loop.on_tick(0, Hold(_when(0), _js(q0, setpoint), 0.0, "no tip: two blobs"))
    assert np.array_equal(out.command.q, setpoint) and out.command.tick == 0
    assert out.status.state == ControllerState.PAUSED and out.status.reason == "no tip: two blobs"
    assert not out.missed and out.step is None and out.exit_code is None
    assert sink.order == ["command", "status"] and not sink.steps
    # the joint state predates our newest command (its tick 0, sent at 500 s): hold that one
    out = loop.on_tick(1, Hold(_when(1), _js(q0, q0, cmd_tick=-1), 500.0 + 0.01, "again",
                               missed=True))
    assert np.array_equal(out.command.q, setpoint) and out.missed
    assert out.status.deadline_missed


def test_a_driver_fault_holds_its_setpoint_and_runs_no_step(model, q0):
    loop, sink = _tracking_loop(model, q0)
    setpoint = _off(q0)
    js = _js(q0, setpoint, state=DriverState.FAULT)
    out = loop.on_tick(0, Inputs(_when(0), js, 0.0, TipMeasurement(tip=np.zeros(3), tick=0)))
    assert np.array_equal(out.command.q, setpoint)
    assert out.status.state == ControllerState.PAUSED
    assert out.status.reason.startswith("driver FAULT")
    assert not sink.steps and loop.task.steering.timing_summary() == "no steps"


def test_a_tracking_step_commands_what_steering_computes(model, q0):
    loop, sink = _tracking_loop(model, q0)
    x0 = model.solve(q0).tip
    tip = x0 + np.array([1e-3, -5e-4, 2e-4])
    meas = TipMeasurement(tip=tip, tick=0, stamp=123.5)
    out = loop.on_tick(0, Inputs(_when(0), _js(q0, q0), 0.0, meas))
    ref = Steering(Model(KHADEM), SteeringConfig(period_s=T))
    xd, xd_dot = study_circle(KHADEM, q0=q0).at(0.0)
    rep = ref.step(q0, tip, xd, xd_dot, q_set=q0, dt_s=T)
    assert np.array_equal(out.command.q, rep.q_cmd) and not np.array_equal(rep.q_cmd, q0)
    assert out.command.meas_stamp == 123.5
    st = out.status
    assert st.state == ControllerState.ENABLED and st.error_m == rep.error_m
    assert np.array_equal(st.mu, rep.mu) and st.margin == rep.margin and st.meas_tick == 0
    assert not st.deadline_missed  # lockstep: time is simulated
    scalars = out.step.fields["scalars"]
    assert st.robust_margin == rep.robust_margin <= rep.margin  # the robust margin, too
    assert list(scalars) == ["tip_error_mm", "isotropy", "isotropy_mm", "isotropy_ume", "cost",
                             "model_margin", "step_ms", "robust_margin", "lateness_ms"]
    assert sink.order == ["command", "status"] and sink.steps == [out.step]


def test_a_control_stop_faults_and_sends_no_command(model, q0):
    loop, sink = _tracking_loop(model, q0)
    meas = TipMeasurement(tip=np.array([np.nan, 0.0, 0.1]), tick=4)
    out = loop.on_tick(4, Inputs(_when(4), _js(q0, q0), 0.0, meas))
    assert out.exit_code == 1 and out.command is None and not sink.commands
    assert out.status.state == ControllerState.FAULT and "x_measured" in out.status.reason
    assert out.status.meas_tick == 4 and sink.statuses == [out.status]


def _schedule(q0) -> PoseSchedule:
    """8 rows turning the tubes; pose 0 held from row 3, pose 1 skipped, pose 2 from row 6."""
    rows = np.array([q0 + np.r_[0, 0, 0, 0.01 * i, 0.0, -0.01 * i] for i in range(8)])
    return PoseSchedule(q=rows, targets=np.array([rows[3], q0, rows[6]]),
                        announce=np.array([3, -1, 6]), hold_ticks=2, period_s=T,
                        skipped={1: "below min_margin"})


def test_the_poses_task_announces_where_holds_start_and_held_ticks_do_not_advance(model, q0):
    sched = _schedule(q0)
    sink = ListSink()
    loop = ControllerLoop(Poses(sched, model, KHADEM, (), 5e-4, LOG), None, sink,
                          LockstepClock(period_s=T), period_s=T, lockstep=True, log=LOG,
                          stop=threading.Event(), now=lambda: 500.0)
    at = {}
    for k in range(9):
        row = k - (k > 3)  # tick 3 is held (driver FAULT): the schedule waits
        q = sched.q[max(row - 1, 0)]
        if k == 4:
            q = sched.targets[0]  # there at tick 4
        state = DriverState.FAULT if k == 3 else DriverState.ENABLED
        out = loop.on_tick(k, Inputs(_when(k), _js(q, q, state=state), 0.0, None))
        at[k] = out
    assert np.array_equal(at[4].command.q, sched.q[3]) and np.array_equal(at[8].command.q,
                                                                        sched.q[7])
    assert at[3].status.state == ControllerState.PAUSED and not at[3].announced
    assert [(m.pose, m.tick, m.until_tick, m.reached) for m in sink.poses] == [
        (1, 0, 0, False), (0, 4, 5, True), (2, 7, 8, False)]
    assert sink.poses[0].reason == "not visited: below min_margin"
    assert "measured joints off the pose" in sink.poses[2].reason
    # the announcement goes out before the command of its tick
    assert sink.order[sink.order.index("pose", 1) + 1] == "command"
    sol = solve_with_springs(Model(KHADEM), sched.targets[0], ())  # (cold: to 1e-9 m)
    st = at[4].status
    assert np.allclose(st.x_desired, sol.tip, rtol=0, atol=1e-9)
    assert np.isnan(st.x_measured).all() and st.error_m != st.error_m  # NaN: no tip
    assert np.isnan(st.mu).all() and st.meas_tick == -1
    assert "lateness_ms" not in at[4].step.fields["scalars"] and "mu" not in at[4].step.fields


def test_lockstep_reader_holds_without_a_tip_and_gives_up_on_a_lost_stage(q0):
    js = _js(q0, q0, tick=2)
    gone = TipUnavailable(tick=3, reason="two blobs")
    track = LockstepInputs(FakeInbox(js, 7.0), FakeInbox(), FakeInbox(gone), tip_optional=False,
                           wait_s=0.05)
    got = track.read(_when(3))
    assert isinstance(got, Hold) and got.reason == "no tip: two blobs" and got.js_recv == 7.0
    poses = LockstepInputs(FakeInbox(js, 7.0), FakeInbox(), FakeInbox(gone), tip_optional=True,
                           wait_s=0.05)
    got = poses.read(_when(3))
    assert isinstance(got, Inputs) and got.meas is None and got.recv == 0.0
    lost = LockstepInputs(FakeInbox(), FakeInbox(), FakeInbox(gone), tip_optional=False,
                          wait_s=0.05).read(_when(3))
    assert isinstance(lost, Fault) and lost.reason == "lockstep: no joint state for tick 3"
    sink = ListSink()
    loop = ControllerLoop(None, None, sink, LockstepClock(period_s=T), period_s=T,
                          lockstep=True, log=LOG, stop=threading.Event())
    out = loop.on_tick(3, lost)
    assert out.exit_code == 1 and not sink.statuses and not sink.commands  # logged only


def test_realtime_reader_skips_on_stale_joints_holds_blind_then_faults(q0):
    now = [0.0]
    tips, joints = FakeInbox(), FakeInbox()
    reader = RealtimeInputs(joints, tips, max_age_s=0.1, max_blind_s=1.0, first_timeout_s=1.0,
                            stop=threading.Event(), tip_optional=False, log=LOG,
                            now=lambda: now[0])
    sink = ListSink()
    loop = ControllerLoop(None, reader, sink, LockstepClock(period_s=T), period_s=T,
                          lockstep=False, log=LOG, stop=threading.Event())
    skip = reader.read(_when(0))
    assert isinstance(skip, Skip)
    out = loop.on_tick(0, skip)
    assert out.command is None and out.missed and out.status.deadline_missed
    assert out.status.reason == "stale joint state: no command sent" and not sink.commands
    setpoint = _off(q0)
    joints.latest, joints.received_at = _js(q0, setpoint), 0.0
    for k, t in ((1, 0.0), (2, 0.6), (3, 1.0)):
        now[0] = t
        out = loop.on_tick(k, reader.read(_when(k)))
        assert np.array_equal(out.command.q, setpoint) and out.missed
        assert out.status.reason == "stale tip measurement: holding"
    now[0] = 1.01
    fault = reader.read(_when(4))
    assert isinstance(fault, Fault) and "max_blind_s 1 s" in fault.reason
    out = loop.on_tick(4, fault)
    assert out.exit_code == 1 and out.command is None
    assert sink.statuses[-1].state == ControllerState.FAULT and len(sink.commands) == 3
    # a fresh tip ends the blindness
    tips.latest = TipMeasurement(tip=np.zeros(3), tick=5)
    assert isinstance(reader.read(_when(5)), Inputs) and reader.blind_since is None


@dataclass
class SkippingClock(Clock):
    """A realtime clock that finds tick ``late`` already past when asked for it."""

    late: int = 2

    def start(self) -> None:
        pass

    def wall_of(self, k: int) -> float:
        return 1000.0 + k * self.period_s

    def due_monotonic(self, k: int) -> float:
        return 500.0 + k * self.period_s

    def next_tick(self, k: int) -> int:
        if k == self.late:
            self.skipped += 1
            k += 1
        self.ticks += 1
        return k


def test_a_skipped_realtime_tick_counts_as_a_miss(model, q0):
    x0 = model.solve(q0).tip
    tips = FakeInbox(TipMeasurement(tip=x0, tick=0), 499.0)
    joints = FakeInbox(_js(q0, q0), 499.0)
    reader = RealtimeInputs(joints, tips, max_age_s=0.1, max_blind_s=1.0, first_timeout_s=1.0,
                            stop=threading.Event(), tip_optional=False, log=LOG)
    loop, sink = _tracking_loop(model, q0, lockstep=False, clock=SkippingClock(period_s=T))
    loop.reader = reader
    assert loop.run(5) == 0
    assert [c.tick for c in sink.commands] == [0, 1, 3, 4]  # no command for tick 2
    assert loop.misses == 1 and loop.ticks_done == 5 and len(sink.paths[0]) == 5
    # held on purpose: from the tip's arrival to the tick's due time, and the computation
    st0, cmd0 = sink.statuses[0], sink.commands[0]
    assert cmd0.held_ms > 1e3 * 1.0 and st0.lateness_ms == 0.0 and not st0.deadline_missed
    done = loop.done(5, "no workers")
    assert done.state == ControllerState.DONE and done.tick == 5
    assert done.reason == "5 of 5 steps, 1 deadline misses, no workers"
