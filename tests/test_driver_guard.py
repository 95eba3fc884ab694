"""The driver guards what the axes really do: clearance to the limits, measured joints within
eq. 17, following error, refused absurd commands, and a FAULT latch that only reset() clears
(also across a board that is lost and comes back). Real parts: DriverSafety, MotorDriver,
SimAxes, and SerialAxes on the firmware emulator over a pseudo-terminal.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import fields

import numpy as np
import pytest

from ctr_common.control.limits import LimitKind
from ctr_common.hardware.driver import MotorDriver
from ctr_common.hardware.firmware_emulator import FirmwareEmulator
from ctr_common.hardware.protocol import Flags
from ctr_common.hardware.safety import DriverSafety
from ctr_common.hardware.serial_axes import SerialAxes, SerialMotorBackend
from ctr_common.hardware.sim_axes import SimAxes
from ctr_common.runtime.messages import JointCommand
from ctr_common.runtime.states import DriverState
from tests.builders import KHADEM

Q0 = np.array(KHADEM.start_q)
ALPHA1 = np.array([0, 0, 0, 1.0, 0, 0])  # a turn of tube 1 (rad)
C = 0.0005  # the default clearance (m)


def slacks(beta: np.ndarray) -> np.ndarray:
    """How far (m) ``beta`` is inside each limit of the khadem2019 design, written out:
    beta_min 0.300 m, eps 0.010 m, tube lengths 0.431, 0.332, 0.174 m."""
    b1, b2, b3 = beta
    return np.array([
        b1 + 0.300,                        # beta_1 >= -beta_min
        b2 - b1 - 0.010,                   # beta_2 >= beta_1 + eps
        (b1 + 0.431) - (b2 + 0.332),       # tip order 1-2
        b3 - b2 - 0.010,                   # beta_3 >= beta_2 + eps
        (b2 + 0.332) - (b3 + 0.174),       # tip order 2-3
        -b3,                               # beta_3 <= 0
    ])


def _wait(pred, timeout: float = 10.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.002)


class OffsetAxes(SimAxes):
    """Ideal axes whose encoders can be made to lie: ``offset`` (m, rad) is added to what they
    report (a slipped encoder), a fault the real parts cannot otherwise produce."""

    def __init__(self, q0: np.ndarray) -> None:
        super().__init__(q0)
        self.offset = np.zeros_like(self._q)
        self.written: list[np.ndarray] = []

    def write(self, q: np.ndarray | None) -> None:
        if q is not None:
            self.written.append(np.array(q))
        super().write(q)

    def read(self) -> np.ndarray:
        return super().read() + self.offset


def _driver(axes, lockstep: bool, **kw) -> tuple[MotorDriver, list, list]:
    joints, statuses = [], []
    d = MotorDriver(KHADEM, axes, control_period_s=0.05, loop_period_s=0.005,
                    max_speed_beta_m_s=0.05, max_speed_alpha_rad_s=3.0,
                    watchdog_s=kw.pop("watchdog_s", 0.1), lockstep=lockstep,
                    publish_joints=joints.append, publish_status=statuses.append,
                    log=logging.getLogger("test-guard"), **kw)
    d.open()
    return d, joints, statuses


class Running:
    """MotorDriver.run in a thread, stopped and joined on exit."""

    def __init__(self, d: MotorDriver) -> None:
        self.stop = threading.Event()
        self.th = threading.Thread(target=d.run, args=(self.stop,), daemon=True)

    def __enter__(self) -> Running:
        self.th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.th.join(timeout=5)
        assert not self.th.is_alive()


# ------------------------------------------------------------------ clearance
@pytest.mark.parametrize("start_beta", [
    [-0.299, -0.201, -0.044],   # 1 mm inside beta_min and both tip orders
    [-0.023, -0.012, -0.001],   # 1 mm inside both eps gaps and the entry point
])
def test_clearance_keeps_targets_inside_for_commands_on_and_over_the_bounds(start_beta):
    q0 = np.r_[start_beta, Q0[3:]]
    near = np.flatnonzero(slacks(q0[:3]) < 0.002)             # the limits 1 mm away
    assert near.size == 3
    np.testing.assert_allclose(slacks(q0[:3])[near], 0.001, atol=1e-12)
    s = DriverSafety(KHADEM, q0, clearance_m=C)
    rng = np.random.default_rng(17)
    # the rows a of the limits a . beta <= b, in the order of slacks()
    A = np.array([[-1, 0, 0], [1, -1, 0], [-1, 1, 0], [0, 1, -1], [0, -1, 1], [0, 0, 1.0]])
    t, on_bound, over_bound, clamped = 0.0, 0, 0, 0
    for _ in range(300):
        cmd = s.q + np.r_[rng.uniform(-0.0005, 0.0005, 3), rng.uniform(-0.1, 0.1, 3)]
        j = rng.choice(near)
        over = rng.choice([0.0, rng.uniform(0.0, 0.002)])   # on the bound, or beyond it
        cmd[:3] += (slacks(cmd[:3])[j] + over) * A[j] / (A[j] @ A[j])   # limit j's bound + over
        assert abs(slacks(cmd[:3])[j] + over) < 1e-12
        on_bound += over == 0.0
        over_bound += over > 0.0
        events = s.command(cmd, t)
        assert s.state == DriverState.ENABLED, s.reason
        clamped += bool(events)
        assert all(e.kind == LimitKind.JOINT_LIMIT for e in events)
        assert np.all(slacks(s.target[:3]) >= C - 1e-12), slacks(s.target[:3])
        np.testing.assert_array_equal(s.target[3:], cmd[3:])  # rotations untouched
        for _ in range(10):
            t += 0.005
            s.advance(0.005, t)
            assert np.all(slacks(s.q[:3]) >= C - 1e-12)
    assert on_bound > 50 and over_bound > 50 and clamped == 300


def test_a_start_on_a_bound_is_accepted_and_never_commanded_deeper():
    q0 = Q0.copy()
    q0[0] = -0.300                                 # exactly on beta_1 >= -beta_min
    s = DriverSafety(KHADEM, q0, clearance_m=C)   # no error
    assert slacks(s.q[:3])[0] == 0.0

    def goto(beta_1: float) -> float:
        s.command(np.r_[beta_1, q0[1:]], 0.0)
        for _ in range(20):
            s.advance(0.005, 0.0)
        return float(s.target[0])

    assert goto(-0.301) == pytest.approx(-0.300, abs=1e-11)   # deeper: kept where it is
    assert goto(-0.2997) == -0.2997                 # out into the band: accepted
    assert goto(-0.300) == pytest.approx(-0.2997, abs=1e-11)   # not back to where it was
    assert goto(-0.2990) == -0.2990                 # out of the band (1 mm inside)
    assert goto(-0.302) == pytest.approx(-0.2995, abs=1e-11)   # now the full 0.5 mm clearance
    assert s.state == DriverState.ENABLED
    with pytest.raises(ValueError, match="clearance_m"):
        DriverSafety(KHADEM, q0, clearance_m=-1e-3)


def test_emulated_encoders_stay_inside_while_commands_push_into_the_tip_order():
    """Lockstep on the emulated board: tube 2 pushed into the tip order with tube 1 every
    tick, tube 1 moving in and out at the controller's speed (1.25 mm a tick). The board's
    axes, which do not move together, never cross the tip order: no FAULT on any pass."""
    q0 = Q0.copy()
    q0[1] = -0.1878                                   # 1 mm inside the tip order 1-2
    # the property is the tip order, not the link watchdog: a 200 ms scheduling stall of this
    # lockstep loop tripped the board's in one CI run (WATCHDOG_TRIPPED at tick 7)
    emu = FirmwareEmulator(q0=q0, watchdog_s=2.0).start()
    axes = SerialAxes(SerialMotorBackend(KHADEM), emu.device_path, 115200)
    try:
        d, joints, _ = _driver(axes, lockstep=True)
        rng = np.random.default_rng(3)
        with Running(d):
            _wait(lambda: len(joints) == 1, what="the initial state")
            for k in range(40):
                step = np.array([rng.choice([-1.0, 1.0]), 1.0, 0, 0, 0, 0]) * 0.025 * 0.05
                d.on_command(JointCommand(q=joints[-1].setpoint + step, tick=k, t_sim=0.05 * k))
                _wait(lambda k=k: len(joints) == k + 2, what=f"tick {k}")
        assert d.faults == [] and d.safety.state == DriverState.ENABLED
        tip_order = np.array([slacks(j.q[:3])[2] for j in joints[1:]])
        set_points = np.array([slacks(j.setpoint[:3])[2] for j in joints[1:]])
        assert set_points.min() == pytest.approx(C, abs=1e-9)   # pushed onto the clearance
        assert tip_order.min() >= 0.0                          # measured: never across
    finally:
        axes.close()
        emu.stop()


# ------------------------------------------------------------------ absurd commands
def test_alpha_of_1e6_rad_is_refused_latches_fault_and_the_axes_do_not_move():
    axes = OffsetAxes(Q0)
    d, joints, _ = _driver(axes, lockstep=True)
    with Running(d):
        _wait(lambda: len(joints) == 1, what="the initial state")
        ok = Q0 + np.array([0, 0, 0, 0.1, 0, 0])
        d.on_command(JointCommand(q=ok, tick=0, t_sim=0.0))
        _wait(lambda: len(joints) == 2, what="tick 0")
        sent = len(axes.written)
        d.on_command(JointCommand(q=Q0 + np.array([0, 0, 0, 1e6, 0, 0]), tick=1, t_sim=0.05))
        _wait(lambda: len(joints) == 3, what="tick 1")   # answered even so
        d.on_command(JointCommand(q=ok, tick=2, t_sim=0.1))   # a valid one does not re-enable
        _wait(lambda: len(joints) == 4, what="tick 2")
    assert [j.tick for j in joints] == [-1, 0, 1, 2]
    assert joints[2].state == joints[3].state == DriverState.FAULT
    np.testing.assert_array_equal(joints[3].q, ok)      # held where tick 0 left them
    np.testing.assert_array_equal(joints[3].setpoint, ok)
    assert len(axes.written) == sent                    # nothing sent after the refusal
    assert d.safety.state == DriverState.FAULT and "alpha_1 = 1e+06 rad" in d.safety.reason
    assert next(str(e) for e in d.limited if e.kind == LimitKind.REFUSED).startswith(
        "refused: alpha_1 = 1e+06 rad")
    assert len(d.faults) == 1 and d.faults[0][0] == 0.05
    st = d.status()
    assert st.state == DriverState.FAULT and st.rejected == 1 and "1e+06" in st.reason


# ------------------------------------------------------------------ measured joints
def test_measured_joints_outside_eq17_latch_fault_and_reset_needs_them_inside():
    axes = OffsetAxes(Q0)
    d, joints, _ = _driver(axes, lockstep=True)
    with Running(d):
        _wait(lambda: len(joints) == 1, what="the initial state")
        d.on_command(JointCommand(q=Q0, tick=0, t_sim=0.0))
        _wait(lambda: len(joints) == 2, what="tick 0")
        assert joints[1].state == DriverState.ENABLED
        axes.offset[0] = -0.0145      # beta_1 reads -0.3003 m: 0.3 mm behind -beta_min
        _wait(lambda: d.safety.state == DriverState.FAULT, what="the FAULT")
        assert "measured joints outside eq. 17" in d.safety.reason
        assert "beta_1 >= -beta_min: 0.3 mm beyond" in d.safety.reason
        d.on_command(JointCommand(q=Q0 + 0.1 * ALPHA1, tick=1, t_sim=0.05))
        _wait(lambda: len(joints) == 3, what="tick 1")
        assert joints[2].state == DriverState.FAULT
        np.testing.assert_array_equal(axes._q, Q0)          # the axes did not move
        why = d.reset("test")
        assert why.startswith("measured joints outside eq. 17") and d.safety.state == "FAULT"
        axes.offset[0] = 0.0
        assert d.reset("test") == ""
        assert d.safety.state == DriverState.DISABLED
        d.on_command(JointCommand(q=Q0 + 0.1 * ALPHA1, tick=2, t_sim=0.1))
        _wait(lambda: len(joints) == 4, what="tick 2")
    assert joints[3].state == DriverState.ENABLED
    np.testing.assert_allclose(joints[3].q, Q0 + 0.1 * ALPHA1, atol=1e-15)
    assert len(d.faults) == 1


def test_following_error_latches_fault_on_a_board_whose_axis_cannot_keep_up():
    """The emulated board's alpha_1 turns at 0.3 rad/s while the driver's set-point moves at
    3 rad/s: the axis falls behind and the driver stops it."""
    emu = FirmwareEmulator(max_speed_alpha_rad_s=0.3).start()
    axes = SerialAxes(SerialMotorBackend(KHADEM), emu.device_path, 115200)
    try:
        d, joints, _ = _driver(axes, lockstep=False, watchdog_s=1.0)   # reach: 3 rad
        with Running(d):
            _wait(lambda: len(joints) > 0, what="the initial state")
            d.on_command(JointCommand(q=Q0 + 1.0 * ALPHA1, tick=0))
            _wait(lambda: d.safety.state == DriverState.FAULT, what="the FAULT")
            reason = d.safety.reason
            held = d.safety.q.copy()
            _wait(lambda: emu.velocities_counts() == (0,) * 6, what="the axes to stop")
            sent = emu.received_total
            time.sleep(0.05)
            assert emu.received_total == sent      # FAULT: READ_STATE only, no target
        assert reason.startswith("following error: alpha_1 measured")
        assert "limit 0.1 rad" in reason
        np.testing.assert_array_equal(d.safety.target, held)
        assert emu.targets_counts() == axes.backend.last_sent_counts   # it holds there
        np.testing.assert_allclose(axes.backend.scales.to_q(axes.backend.last_sent_counts),
                                   held, atol=1e-4)
        assert len(d.faults) == 1
    finally:
        axes.close()
        emu.stop()


# ------------------------------------------------------------------ the latch
def test_watchdog_fault_is_latched_a_valid_command_does_not_re_enable_reset_does():
    d, joints, statuses = _driver(SimAxes(Q0), lockstep=False, watchdog_s=0.2)
    target = Q0 + np.array([0, 0, 0.002, 0.1, 0, 0])
    d.on_command(JointCommand(q=target, tick=0))
    d._period(1, 0)
    assert d.safety.state == DriverState.ENABLED
    time.sleep(0.3)                               # no command for longer than the watchdog
    d._period(2, 1)
    assert d.safety.state == DriverState.FAULT and "watchdog" in d.safety.reason
    held = d.safety.q.copy()
    d.on_command(JointCommand(q=held, tick=1))    # valid, but FAULT is latched
    d._period(3, 2)
    assert d.safety.state == DriverState.FAULT
    (refused,) = d.safety.command(held, d.now())
    assert refused.kind == LimitKind.REFUSED
    assert str(refused).startswith("refused: FAULT latched: no valid command for")
    assert str(refused).endswith("; reset needed")
    np.testing.assert_array_equal(joints[-1].q, held)
    assert d.reset("test") == ""
    assert d.safety.state == DriverState.DISABLED and statuses[-1].state == "DISABLED"
    d.on_command(JointCommand(q=held + 0.01 * ALPHA1, tick=2))
    d._period(4, 3)
    assert d.safety.state == DriverState.ENABLED and joints[-1].state == DriverState.ENABLED
    assert len(d.faults) == 1 and "watchdog" in d.faults[0][1]
    assert {f.name for f in fields(d.status())} == {
        "seq", "stamp", "mono", "host", "run_id", "source",  # every message's
        "state", "reason", "last_command_age_s", "hold_since_s", "last_command_s", "limited",
        "rejected"}


# ------------------------------------------------------------------ a board lost and back
def _moving(d: MotorDriver, joints: list, emu: FirmwareEmulator, q: np.ndarray) -> None:
    """Wait for the running driver's first joint state, command ``q`` (tick 0), and wait
    until the board has a target."""
    _wait(lambda: len(joints) > 0, what="the initial state")
    d.on_command(JointCommand(q=q, tick=0))
    _wait(lambda: emu.received_total > 0, what="a target on the board")


def test_board_killed_and_back_stays_fault_not_enabled_until_reset():
    emu = FirmwareEmulator().start()
    axes = SerialAxes(SerialMotorBackend(KHADEM), emu.device_path, 115200)
    emu2 = None
    try:
        d, joints, _ = _driver(axes, lockstep=False, watchdog_s=2.0)
        with Running(d):
            _moving(d, joints, emu, Q0 + 0.2 * ALPHA1)
            emu.stop()                                        # the board is gone
            _wait(lambda: d.safety.reason.startswith("axes: "), what="the link FAULT")
            assert d.safety.state == DriverState.FAULT
            assert d.reset("test").startswith("axes unreachable: ")
            here = joints[-1].q
            emu2 = FirmwareEmulator(q0=here).start()          # back, at another device
            axes.port = emu2.device_path
            _wait(lambda: "axes reconnected after: " in d.safety.reason, what="reconnect")
            assert d.safety.state == DriverState.FAULT
            assert d.safety.reason.endswith("; reset needed")
            time.sleep(0.05)
            assert Flags.ENABLED not in emu2.flags and emu2.requests["Enable"] == 0
            d.on_command(JointCommand(q=here, tick=1))         # does not re-enable
            time.sleep(0.05)
            assert d.safety.state == DriverState.FAULT and emu2.received_total == 0
            assert d.reset("test") == ""                      # ENABLE (and HOME) on the board
            assert Flags.ENABLED in emu2.flags and d.safety.state == DriverState.DISABLED
            d.on_command(JointCommand(q=d.safety.q + 0.05 * ALPHA1, tick=2))
            _wait(lambda: emu2.received_total > 0, what="a target on the new board")
            assert d.safety.state == DriverState.ENABLED
        assert [why.split(":")[0] for _t, why in d.faults] == ["axes"]
    finally:
        axes.close()
        emu.stop()
        if emu2 is not None:
            emu2.stop()


def test_a_power_cycled_board_is_found_again_by_its_link_and_must_be_reset(tmp_path):
    """The board reboots mid-motion (power off 0.3 s): its device goes, and comes back as
    another pty behind the same name (the emulator's ``link``, as a udev by-id name). The
    driver FAULTs, finds the board again by the name, and stays FAULT; the rebooted board is
    neither enabled nor homed, and its absolute encoders report where the axes stopped. Only
    reset() enables and homes it."""
    link = tmp_path / "board"
    emu = FirmwareEmulator(link=link).start()
    assert link.is_symlink() and str(link.resolve()) == emu.device_path
    axes = SerialAxes(SerialMotorBackend(KHADEM), str(link), 115200)
    try:
        d, joints, _ = _driver(axes, lockstep=False, watchdog_s=2.0)
        with Running(d):
            _moving(d, joints, emu, Q0 + 0.3 * ALPHA1)
            time.sleep(0.02)                                  # moving when the power goes
            assert Flags.HOMED in emu.flags and Flags.ENABLED in emu.flags
            asked = dict(emu.requests)                        # counted across the cycle
            cycle = threading.Thread(target=emu.power_cycle, kwargs={"off_s": 0.3})
            cycle.start()
            _wait(lambda: emu.power_cycles == 1, what="the power off")
            assert not link.is_symlink()                      # no name while it is off
            cycle.join(timeout=5)
            assert not cycle.is_alive()                       # (the pty number may be reused)
            assert str(link.resolve()) == emu.device_path
            assert emu.flags == Flags(0)                      # forgot enable and homing
            stood = emu.positions_q()
            assert 0 < stood[3] - Q0[3] < 0.3                 # stopped part way
            _wait(lambda: "axes reconnected after: " in d.safety.reason, what="reconnect")
            assert d.safety.state == DriverState.FAULT
            assert (emu.requests["Enable"], emu.requests["Home"]) == (asked["Enable"],
                                                                      asked["Home"])
            targets = emu.received_total
            d.on_command(JointCommand(q=Q0 + 0.3 * ALPHA1, tick=1))   # does not re-enable
            time.sleep(0.05)
            assert d.safety.state == DriverState.FAULT and emu.received_total == targets
            np.testing.assert_allclose(joints[-1].q, stood, atol=1e-4)  # same place
            assert d.reset("test") == ""
            assert emu.requests["Enable"] == asked["Enable"] + 1
            assert emu.requests["Home"] == asked["Home"] + 1
            assert Flags.HOMED in emu.flags and Flags.ENABLED in emu.flags
            d.on_command(JointCommand(q=Q0 + 0.3 * ALPHA1, tick=2))
            _wait(lambda: abs(emu.positions_q()[3] - Q0[3] - 0.3) < 1e-4,
                  what="the move finished after the reset")
        assert [why.split(":")[0] for _t, why in d.faults] == ["axes"]
    finally:
        axes.close()
        emu.stop()
    assert not link.exists() and not link.is_symlink()      # the name goes with the board


@pytest.mark.parametrize("how", ["request", "input"])
def test_reconnect_leaves_a_board_estop_latched_and_reset_reports_a_refusal(how):
    """ESTOP latched on the board while the driver moves: the next target is refused, FAULT;
    reconnecting does not clear the latch. ``request``: the ESTOP request (protocol) — an
    explicit reset's ENABLE clears it. ``input``: the board's emergency-stop input — while
    it is held the board refuses ENABLE, and reset says so."""
    emu = FirmwareEmulator().start()
    axes = SerialAxes(SerialMotorBackend(KHADEM), emu.device_path, 115200)
    try:
        d, joints, _ = _driver(axes, lockstep=False, watchdog_s=2.0)
        with Running(d):
            _moving(d, joints, emu, Q0 + 0.2 * ALPHA1)
            if how == "request":
                axes.backend.estop()
            else:
                emu.press_estop()
            _wait(lambda: "ESTOP_LATCHED" in d.safety.reason, what="the FAULT")
            assert d.safety.state == DriverState.FAULT
            _wait(lambda: "axes reconnected after: " in d.safety.reason, what="reconnect")
            time.sleep(0.05)
            assert Flags.ESTOP in emu.flags and Flags.ENABLED not in emu.flags
            held = emu.positions_counts()
            if how == "input":
                why = d.reset("test")
                assert "ENABLE refused: ESTOP_LATCHED" in why, why
                assert d.safety.state == DriverState.FAULT and Flags.ESTOP in emu.flags
                emu.release_estop()
            assert d.reset("test") == ""
            assert Flags.ESTOP not in emu.flags and Flags.ENABLED in emu.flags
            assert emu.positions_counts() == held and d.safety.state == DriverState.DISABLED
    finally:
        axes.close()
        emu.stop()


def test_the_tip_check_knows_the_springs_at_the_tip():
    """A robot held by a known 10 N/m spring: its tip agrees with the spring-loaded model at
    its joints, so the check passes; the unloaded model puts the tip more than 10 mm away,
    and a check without the spring would hold this healthy robot."""
    from ctr_common.hardware.tip_check import TipConsistency
    from ctr_common.model.mechanics import Model
    from ctr_common.model.springs import Spring, solve_with_springs

    model = Model(KHADEM)
    q = np.array(KHADEM.start_q, float)
    spring = (Spring(anchor_m=(0.12, 0.05, 0.12), stiffness_n_per_m=10.0),)
    held = solve_with_springs(model, q, spring)
    assert held.converged
    free = model.solve(q)
    assert np.linalg.norm(held.tip - free.tip) > 0.01
    with_spring = TipConsistency(model, warn_m=0.005, hold_m=0.01, springs=spring)
    without = TipConsistency(Model(KHADEM), warn_m=0.005, hold_m=0.01)
    for _ in range(3):
        ok = with_spring.check(q, held.tip)
        bad = without.check(q, held.tip)
    assert ok.action == "ok" and ok.distance_m < 1e-6
    assert bad.action == "hold" and bad.distance_m > 0.01


def test_the_set_point_accelerates_and_stops_within_the_limits():
    """Sent 40 mm and 2 rad away at once, the set-point (5 ms passes) changes its speed by at
    most a dt a pass (2 a dt on the pass that arrives), never exceeds the caps, never passes
    the target, and reaches it exactly; a target that turns back
    stops it where it is. In lockstep (one pass of a whole 50 ms period) a command of one
    period's motion is reached in that pass, as without the acceleration limit."""
    q0 = np.array(KHADEM.start_q, float)
    s = DriverSafety(KHADEM, q0, watchdog_s=2.0, clearance_m=0.0)
    far = q0 + np.array([0.0, 0.0, 0.04, 0.0, 2.0, 0.0])
    assert s.command(far, 0.0) == []
    a, cap, dt = s.accel, s.cap, 0.005
    v_prev, t = np.zeros(6), 0.0
    passed = False
    while not np.array_equal(s.q, far):
        before = s.q.copy()
        t += dt
        s.advance(dt, t)
        v = (s.q - before) / dt
        arrived = np.isclose(s.q, far, rtol=0.0, atol=1e-15)  # that pass may slow 2 a dt
        assert np.all(np.abs(v - v_prev) <= np.where(arrived, 2.0, 1.0) * a * dt * (1 + 1e-9)
                      + 1e-12)
        assert np.all(np.abs(v) <= cap * (1 + 1e-12))
        passed |= bool(np.any((s.q - far) * (far - q0) > 1e-15))
        v_prev = v
        assert t < 3.0
    assert not passed
    # the time: accelerate, cruise, decelerate (beta_3: 40 mm at 0.05 m/s, 2 m/s^2)
    assert 0.04 / 0.05 + 0.05 / 2.0 - 0.02 < t < 0.04 / 0.05 + 0.05 / 2.0 + 0.02
    # a target that turns back: the set-point stops where it is, and then goes back
    s.command(q0, t)
    s.advance(dt, t + dt)
    s.command(far, t + dt)
    here = s.q.copy()
    s.command(q0, t + 2 * dt)
    s.advance(dt, t + 3 * dt)
    assert np.all((s.q - here) * (q0 - far) >= -1e-15)
    # lockstep: one period's motion at the caps, in one pass of the period
    L = DriverSafety(KHADEM, q0, watchdog_s=2.0, clearance_m=0.0)
    step = q0 + 0.05 * np.concatenate([np.full(3, 0.0), np.full(3, 3.0)])
    step[2] = q0[2] + 0.05 * 0.05
    L.command(step, 0.0)
    assert np.array_equal(L.advance(0.05, 0.05), step)


def test_a_stream_of_commands_moves_the_set_point_at_its_own_speed():
    """Commands every 50 ms along a ramp (10 mm/s in beta_3, 0.3 rad/s in alpha_2), 5 ms
    passes: paced by the control period, the set-point moves at the stream's speed, within
    4 % in every pass after the first period, and never stops at a target; unpaced (as in
    lockstep, or before the pace), each target is reached at the acceleration limit and the
    set-point stands still until the next: 4 passes in 10, between pulses of 3x the
    commanded speed."""
    q0 = np.array(KHADEM.start_q, float)
    speed = np.array([0.0, 0.0, -0.01, 0.0, 0.3, 0.0])  # beta_3 back: away from the tip order
    T, dt = 0.05, 0.005

    def run(period_s: float) -> np.ndarray:
        s = DriverSafety(KHADEM, q0, watchdog_s=0.25, clearance_m=0.0)
        t, vs = 0.0, []
        for k in range(1, 21):
            s.command(q0 + speed * k * T, t, k, period_s)
            for _ in range(round(T / dt)):
                before = s.q.copy()
                t += dt
                s.advance(dt, t)
                vs.append((s.q - before) / dt)
        return np.array(vs)[round(T / dt):]  # after the first period (the start from rest)

    paced, unpaced = run(T), run(0.0)
    for v in (paced, unpaced):  # the same motion, every joint along the same segment
        assert np.allclose(v[:, [0, 1, 3, 5]], 0.0)
    ratio = paced[:, [2, 4]] / speed[[2, 4]]
    assert np.all(np.abs(ratio - 1.0) < 0.04), ratio.min()
    pulsed = unpaced[:, 2] / speed[2]
    assert pulsed.max() > 2.5 and np.sum(pulsed < 0.01) > 0.35 * pulsed.size
    # the pace never holds a pass that comes after the next command was due: it moves as
    # fast as without the pace
    late = DriverSafety(KHADEM, q0, watchdog_s=0.25, clearance_m=0.0)
    late.command(q0 + speed * T, 0.0, 1, T)
    late.advance(T + dt, T + dt)          # the period is up: no pace left
    fast = DriverSafety(KHADEM, q0, watchdog_s=0.25, clearance_m=0.0)
    fast.command(q0 + speed * T, 0.0, 1)
    assert np.array_equal(late.q, fast.advance(T + dt, T + dt))
    # a pace that is not a finite positive time is no pace (and never stalls the set-point)
    none = DriverSafety(KHADEM, q0, watchdog_s=0.25, clearance_m=0.0)
    none.command(q0 + speed * T / 4, 0.0, 1)   # (a step the acceleration limit allows)
    unpaced_q = none.advance(dt, dt).copy()
    for bad in (math.inf, math.nan, -1.0):
        b = DriverSafety(KHADEM, q0, watchdog_s=0.25, clearance_m=0.0)
        b.command(q0 + speed * T / 4, 0.0, 1, bad)
        assert np.array_equal(b.advance(dt, dt), unpaced_q), bad
    paced_q = DriverSafety(KHADEM, q0, watchdog_s=0.25, clearance_m=0.0)
    paced_q.command(q0 + speed * T / 4, 0.0, 1, T)
    assert not np.array_equal(paced_q.advance(dt, dt), unpaced_q)  # (the check can tell)


def test_the_board_follows_a_command_stream_smoothly_in_realtime():
    """HIL, realtime: the driver (5 ms passes) over the emulated board, sent a ramp every
    50 ms (10 mm/s in beta_3, 0.3 rad/s in alpha_2). The board's own encoders, sampled every
    5 ms, move at the stream's speed: over 20 ms windows, the 10th and 90th percentiles of
    their speed were 0.90-0.99x and 1.02-1.11x the commanded speed with a test suite running
    beside (asserted: 0.7-1.3x). Before the pace, each command was reached at the
    acceleration limit and the axes stood still until the next: 0.15-0.18x and 1.80-1.87x.
    Windows around a command that this test itself sent late are left out."""
    states: list[tuple[float, np.ndarray]] = []
    emu = FirmwareEmulator(on_state=lambda q: states.append((time.monotonic(), q.copy())),
                           watchdog_s=2.0).start()
    axes = SerialAxes(SerialMotorBackend(KHADEM), emu.device_path, 115200)
    speed = np.array([0.0, 0.0, -0.01, 0.0, 0.3, 0.0])
    T = 0.05
    try:
        d, joints, _ = _driver(axes, lockstep=False, watchdog_s=0.25)
        with Running(d):
            _wait(lambda: len(joints) > 0, what="the first joint state")
            q0 = joints[-1].setpoint.copy()
            t0 = time.monotonic()
            late = []  # (due, sent) of commands this test itself sent late (a stalled machine)
            for k in range(1, 31):
                time.sleep(max(0.0, t0 + k * T - time.monotonic()))
                sent = time.monotonic()
                d.on_command(JointCommand(q=q0 + speed * k * T, tick=k, t_sim=k * T))
                if sent - (t0 + k * T) > 0.003:
                    late.append((t0 + k * T, sent))
            t_end = time.monotonic()
            assert d.faults == [] and d.safety.state == DriverState.ENABLED
        t = np.array([s[0] for s in states])
        q = np.array([s[1] for s in states])
        keep = (t > t0 + 0.3) & (t < t_end)     # the stream, after its start from rest
        tw = np.arange(t[keep][0], t[keep][-1], 0.02)
        b3 = np.interp(tw, t, q[:, 2])
        ratio = np.diff(b3) / (0.02 * speed[2])
        # a command sent late holds the set-point from its due time, then hurries: leave out
        # the windows from then to a period after it was sent
        clean = np.ones(ratio.size, dtype=bool)
        for due, sent in late:
            clean &= (tw[1:] < due - 0.005) | (tw[:-1] > sent + T + 0.005)
        if clean.sum() < 30:
            pytest.skip(f"{len(late)} of the test's 30 commands went out late (a stalled "
                        "machine): too few regular windows to judge the motion")
        ratio = ratio[clean]
        # (the threads of the driver and the board, on a loaded machine, may hold or hurry
        # a window or two)
        lo, hi = np.percentile(ratio, [10, 90])
        assert lo > 0.7 and hi < 1.3, (lo, hi)
    finally:
        axes.close()
        emu.stop()


def test_results_count_one_fault_per_latch_whatever_its_reason_says_later():
    """The statuses' changes as the launcher keeps them: a FAULT whose reason changes (the
    board found again) is one FAULT with the later reason under ``then``; a new latch (its
    hold starts anew) is another, even when the statuses of the reset between were lost."""
    from ctr_common.runtime.messages import DriverStatus
    from ctr_common.sim.run_log import driver_faults

    def st(state, reason, hold):
        return DriverStatus(state=state, reason=reason, hold_since_s=hold)

    changes = [st("DISABLED", "", -1.0), st("ENABLED", "", -1.0),
               st("FAULT", "axes: link lost", 4.5),
               st("FAULT", "axes reconnected after: axes: link lost; reset needed", 4.5),
               st("FAULT", "watchdog: no command for 0.3 s", 9.0),    # the reset's were lost
               st("ENABLED", "", -1.0), st("FAULT", "following error", 12.0)]
    faults = driver_faults(changes)
    assert [f["reason"] for f in faults] == ["axes: link lost", "watchdog: no command for 0.3 s",
                                            "following error"]
    assert faults[0]["then"] == ["axes reconnected after: axes: link lost; reset needed"]
    assert [f["hold_since_s"] for f in faults] == [4.5, 9.0, 12.0]
