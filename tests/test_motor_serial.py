"""The serial motor backend against the board emulator on a real pty (hardware in the loop).

Every test closes what it opens: emulators (thread + pty fds), ports, subprocesses.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from ctr_common.control.limits import enforce_limits
from ctr_common.hardware.firmware_emulator import FirmwareEmulator
from ctr_common.hardware.protocol import (
    Ack,
    Enable,
    ErrorCode,
    FrameParser,
    Home,
    Message,
    MsgType,
    Nak,
    ReadState,
    Scales,
    SetTargets,
    State,
    decode_message,
    encode_message,
)
from ctr_common.hardware.safety import DriverSafety
from ctr_common.hardware.serial_axes import (
    BoardRefusedError,
    SerialLinkError,
    SerialMotorBackend,
    UnsafeTargetError,
    find_ports,
    list_ports,
    probe_port,
)
from tests.builders import KHADEM

ALPHA3 = np.array([0, 0, 0, 0, 0, 1.0])


def _safe(q: np.ndarray) -> bool:
    """Eq. 17 and the tip order, exactly (a float tolerance of 1e-12 m)."""
    beta = np.asarray(q)[:3]
    lo, hi = KHADEM.limits.bounds(beta)
    tips = beta + KHADEM.lengths
    return bool(np.all(beta >= lo - 1e-12) and np.all(beta <= hi + 1e-12)
                and tips[0] >= tips[1] - 1e-12 and tips[1] >= tips[2] - 1e-12)


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def _emulator_threads() -> int:
    return sum(t.name == "firmware-emulator" for t in threading.enumerate())


@pytest.fixture(autouse=True)
def no_leaks():
    """Every test closes the threads and fds it opened (module fixtures are set up before)."""
    fds, threads = _open_fds(), _emulator_threads()
    yield
    assert _emulator_threads() == threads
    assert _open_fds() <= fds, "a test left file descriptors open"


@pytest.fixture
def emu():
    e = FirmwareEmulator().start()
    try:
        yield e
    finally:
        e.stop()


@pytest.fixture
def backend(emu):
    b = SerialMotorBackend(KHADEM)
    try:
        b.open(emu.device_path)
        b.enable()
        yield b
    finally:
        b.close()


class RawLink:
    """A hand-driven link to the emulator, to send it anything at all."""

    def __init__(self, path: str) -> None:
        self.ser = serial.Serial(path, 115200, timeout=0.01)
        self.parser = FrameParser()

    def send(self, data: bytes) -> None:
        self.ser.write(data)

    def request(self, msg: Message, seq: int, timeout_s: float = 0.5) -> Message:
        self.ser.write(encode_message(msg, seq))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for f in self.parser.feed(self.ser.read(max(1, self.ser.in_waiting))):
                if f.seq == seq and f.type >= 0x80:
                    return decode_message(f)
        raise AssertionError(f"no reply to {msg} seq {seq}")

    def close(self) -> None:
        self.ser.close()


# ------------------------------------------------------------------ board robustness
def test_noise_bad_frames_and_replays_never_move_an_axis():
    emu = FirmwareEmulator(watchdog_s=5.0).start()  # (a scheduling stall must not trip it)
    link = RawLink(emu.device_path)
    try:
        assert link.request(Enable(), 1) == Ack(int(MsgType.ENABLE))
        assert link.request(Home(), 2) == Ack(int(MsgType.HOME))
        here = emu.positions_counts()
        assert isinstance(link.request(SetTargets(here), 10), State)  # hold where it is
        far = tuple(c + 50_000 for c in here)
        frame = encode_message(SetTargets(far), 11)
        bad = bytearray(frame)
        bad[12] ^= 0x01                                    # bit error in the payload
        link.send(np.random.default_rng(0).bytes(3000))    # line noise
        link.send(bytes(bad))
        link.send(frame[:17])                              # truncated
        time.sleep(0.03)                                   # the line goes quiet
        replay = link.request(SetTargets(far), 10)
        older = link.request(SetTargets(far), 9)
        assert replay == older == Nak(int(MsgType.SET_TARGETS), int(ErrorCode.STALE_SEQUENCE))
        st_ = link.request(ReadState(), 12)                # a valid frame is still decoded
        assert isinstance(st_, State) and st_.positions == here
        time.sleep(0.02)
        assert emu.positions_counts() == here and emu.targets_counts() == here
        assert [r.seq for r in emu.received] == [10]
        assert emu.parser.crc_errors >= 1 and emu.parser.garbage_bytes > 1000
        # and a newer seq is accepted and does move the axis
        assert isinstance(link.request(SetTargets(far), 13), State)
        assert emu.targets_counts() == far
    finally:
        link.close()
        emu.stop()


def test_targets_refused_before_enable_and_home(emu):
    link = RawLink(emu.device_path)
    try:
        here = emu.positions_counts()
        assert link.request(SetTargets(here), 1) == Nak(1, int(ErrorCode.NOT_ENABLED))
        link.request(Enable(), 2)
        assert link.request(SetTargets(here), 3) == Nak(1, int(ErrorCode.NOT_HOMED))
        assert emu.received == []
    finally:
        link.close()


# ------------------------------------------------------------------ safety on the wire
@pytest.fixture(scope="module")
def rig():
    e = FirmwareEmulator(watchdog_s=2.0).start()  # the property is safety, not the watchdog
    b = SerialMotorBackend(KHADEM)
    try:
        b.open(e.device_path)
        yield e, b
    finally:
        b.close()
        e.stop()


_joint = st.one_of(st.floats(-1.0, 1.0), st.sampled_from(
    [math.nan, math.inf, -math.inf, 0.0, -0.3, -0.01, -0.2858, -0.1, 0.005]))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.lists(_joint, min_size=6, max_size=6), min_size=1, max_size=8),
       st.integers(0, 3))
def test_backend_never_sends_a_target_outside_the_limits(rig, commands, extra_steps):
    e, b = rig
    state = b.enable()
    safety = DriverSafety(KHADEM, state.q)
    start = len(e.received)
    t = 0.0
    for k, cmd in enumerate(commands):
        t += 0.005
        # from the set-point in units of the watchdog time's reach (as a controller's), or
        # anywhere at all (refused, FAULT latched: nothing more is sent)
        q_cmd = safety.q + np.array(cmd) * safety.reach if k % 2 == 0 else np.array(cmd)
        b.command(q_cmd, t, safety, 0.005)
        for _ in range(extra_steps):
            t += 0.005
            b.step(t, safety, 0.005)
        with contextlib.suppress(UnsafeTargetError):   # a direct attempt: refused or safe
            b.send_targets(np.array(cmd))
    for r in e.received[start:]:  # (a stream of refused commands sends nothing at all)
        q = b.scales.to_q(r.counts)
        assert _safe(q), f"emulator received an unsafe target {q}"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-0.4, 0.05), min_size=3, max_size=3),
       st.floats(1e4, 3e6), st.floats(10.0, 1e5))
def test_whole_count_rounding_stays_inside_the_limits(beta, per_m, per_rad):
    scales = Scales(counts_per_m=per_m, counts_per_rad=per_rad)
    b = SerialMotorBackend(KHADEM, scales)
    q, _ = enforce_limits(np.r_[beta, 0.1, 0.2, 0.3], np.array(
        [-0.2858, -0.2025, -0.0945, 0, 0, 0]), KHADEM)  # often exactly on a limit
    counts = b.safe_counts(q)
    assert _safe(scales.to_q(counts))
    off = np.abs(np.array(counts) - q * scales.per_unit)
    assert np.all(off[:3] <= 3.0) and np.all(off[3:] <= 0.5)  # betas moved inwards <= 3 counts


def test_unsafe_direct_targets_are_refused_and_not_sent(emu, backend):
    n0 = len(emu.received)
    q = backend.last.q.copy()
    for bad in (q + np.array([0.2, 0, 0, 0, 0, 0]),       # beta_1 past beta_2 - eps
                q + np.array([0, 0, 0.2, 0, 0, 0]),       # beta_3 past the entry point
                np.r_[q[:5], math.nan]):
        with pytest.raises(UnsafeTargetError):
            backend.send_targets(bad)
    assert len(emu.received) == n0


# ------------------------------------------------------------------ watchdogs
def test_board_watchdog_stops_the_axes_200_ms_after_the_last_frame(emu, backend):
    q = backend.last.q
    backend.send_targets(q + 20.0 * ALPHA3)     # a long rotation: still moving at the trip
    time.sleep(0.03)
    assert emu.velocities_counts()[5] != 0
    last = emu.last_valid_frame_s()
    time.sleep(0.35)                            # the driver goes silent
    trips = emu.event_times("watchdog")
    assert len(trips) == 1 and trips[0] - last == pytest.approx(0.2, abs=1e-9)
    stops = [s for s in emu.event_times("stopped") if s > last]
    assert stops and stops[0] - last <= 0.2 + 1e-9
    held = emu.positions_counts()
    assert emu.velocities_counts() == (0,) * 6
    time.sleep(0.03)
    assert emu.positions_counts() == held
    state = backend.read_state()
    assert state.watchdog and state.fault and not state.enabled and backend.state == "FAULT"
    with pytest.raises(BoardRefusedError) as exc:
        backend.send_targets(state.q)
    assert exc.value.code == ErrorCode.WATCHDOG_TRIPPED and emu.positions_counts() == held
    backend.enable()                             # re-arms
    assert backend.state == "ENABLED"
    backend.send_targets(backend.last.q)


def test_driver_safety_watchdog_holds_within_100_ms_and_feeds_the_board(emu, backend):
    safety = DriverSafety(KHADEM, backend.last.q, watchdog_s=0.1)
    target = backend.last.q + 0.2 * ALPHA3        # within the reach of the watchdog time
    t, dt = 0.0, 0.005                           # DriverSafety's clock: one step per period
    for _ in range(10):
        t += dt
        backend.command(target, t, safety, dt)
        time.sleep(dt)
    last_cmd = safety.last_command_s
    sent_before = len(emu.received)
    while t - last_cmd < 0.3:                    # no more commands; the loop keeps stepping
        t += dt
        res = backend.step(t, safety, dt)
        time.sleep(dt)
    assert safety.state == "FAULT" and "watchdog" in safety.reason
    assert 0.1 < safety.hold_since_s - last_cmd <= 0.1 + dt + 1e-9
    # targets were sent only until the hold; afterwards READ_STATE only, the board holds
    n_after_hold = len(emu.received) - sent_before
    assert n_after_hold <= round((safety.hold_since_s - last_cmd) / dt)
    assert res.sent_q is None and res.state.enabled and not res.state.watchdog
    assert emu.targets_counts() == backend.last_sent_counts
    time.sleep(0.05)
    held = emu.positions_counts()
    backend.step(t + dt, safety, dt)
    assert emu.positions_counts() == held and emu.event_times("watchdog") == []


def test_estop_latches_until_enable(emu, backend):
    backend.send_targets(backend.last.q + 5.0 * ALPHA3)
    time.sleep(0.02)
    backend.estop()
    assert backend.state == "FAULT"
    held = emu.positions_counts()
    with pytest.raises(BoardRefusedError) as exc:
        backend.send_targets(backend.read_state().q)
    assert exc.value.code == ErrorCode.ESTOP_LATCHED
    assert emu.positions_counts() == held and emu.velocities_counts() == (0,) * 6
    backend.enable()
    assert backend.state == "ENABLED"
    backend.send_targets(backend.last.q)


def test_heartbeats_keep_the_board_enabled_and_disable_stops_it(emu, backend):
    for _ in range(8):                           # 400 ms of heartbeats only
        backend.heartbeat()
        time.sleep(0.05)
    assert emu.event_times("watchdog") == [] and backend.read_state().enabled
    backend.send_targets(backend.last.q + 5.0 * ALPHA3)
    time.sleep(0.02)
    state = backend.disable()
    assert not state.enabled and backend.state == "DISABLED"
    time.sleep(0.1)                              # decelerated to rest at the accel limit
    assert emu.velocities_counts() == (0,) * 6
    with pytest.raises(BoardRefusedError) as exc:
        backend.send_targets(backend.last.q)
    assert exc.value.code == ErrorCode.NOT_ENABLED


def test_command_without_dt_uses_the_time_since_the_last_step(emu, backend):
    safety = DriverSafety(KHADEM, backend.last.q, max_speed_alpha_rad_s=3.0,
                          max_accel_alpha_rad_s2=1e6)  # the speed cap alone sets the step
    q0 = safety.q.copy()
    backend.command(q0 + 0.2 * ALPHA3, 1.0, safety)    # first step: dt 0, nothing moves yet
    assert np.array_equal(safety.q, q0)
    res = backend.command(q0 + 0.2 * ALPHA3, 1.01, safety)   # 10 ms at 3 rad/s
    assert res.sent_q[5] - q0[5] == pytest.approx(0.03, abs=1e-12)


# ------------------------------------------------------------------ link faults
def test_lost_request_is_retried_with_a_fresh_sequence_number(emu, backend):
    backend.response_timeout_s = 0.1  # (only the dropped attempt may time out)
    before = backend.link_stats()
    emu.drop_requests = 1
    backend.read_state()
    after = backend.link_stats()
    assert after.timeouts - before.timeouts == 1 and after.retries - before.retries == 1
    assert after.frames_sent - before.frames_sent == 2


def test_silent_port_times_out_after_bounded_retries():
    master, slave = os.openpty()
    b = SerialMotorBackend(KHADEM, response_timeout_s=0.01, retries=2)
    try:
        with pytest.raises(SerialLinkError, match="no reply"):
            b.open(os.ttyname(slave))
        s = b.link_stats()
        assert (s.frames_sent, s.timeouts, s.retries) == (3, 3, 2) and b.state == "FAULT"
        time.sleep(0.01)
        os.set_blocking(master, False)
        frames = FrameParser().feed(os.read(master, 4096))
        assert [f.type for f in frames] == [MsgType.READ_STATE] * 3
        assert len({f.seq for f in frames}) == 3
    finally:
        b.close()
        os.close(master)
        os.close(slave)


def test_pty_closed_mid_run_faults_cleanly_then_reconnect_works():
    emu = FirmwareEmulator().start()
    b = SerialMotorBackend(KHADEM)
    killer = threading.Timer(0.05, emu.stop)
    errors: list[SerialLinkError] = []
    try:
        b.open(emu.device_path)
        state = b.enable()
        safety = DriverSafety(KHADEM, state.q)
        killer.start()
        t = 0.0
        for _ in range(400):
            t += 0.005
            try:
                b.command(state.q + 0.2 * ALPHA3, t, safety, 0.005)
            except SerialLinkError as exc:
                errors.append(exc)
                break
            time.sleep(0.002)
    finally:
        killer.cancel()
        killer.join()
        emu.stop()
    assert errors and b.state == "FAULT" and "lost" in b.reason and not b.is_open
    assert b.link_stats().link_errors == 1
    with pytest.raises(SerialLinkError):
        b.read_state()
    with pytest.raises(SerialLinkError):
        b.reconnect("/dev/does-not-exist", attempts=2, delay_s=0.01)
    assert b.state == "FAULT"
    emu2 = FirmwareEmulator(q0=safety.q).start()
    try:
        state2 = b.reconnect(emu2.device_path)   # the link only: the board stays disabled
        assert b.state == "DISABLED" and not state2.enabled and not state2.homed
        assert emu2.event_times("enable") == [] and emu2.requests["Enable"] == 0
        state2 = b.enable()                      # on purpose
        assert b.state == "ENABLED" and state2.enabled and state2.homed
        safety2 = DriverSafety(KHADEM, state2.q)
        res = b.command(state2.q + 0.1 * ALPHA3, 0.005, safety2, 0.005)
        assert res.sent_q is not None and len(emu2.received) == 1
    finally:
        b.close()
        emu2.stop()


# ------------------------------------------------------------------ plant hook, CLI
def test_on_state_reports_si_positions():
    seen: list[np.ndarray] = []
    with FirmwareEmulator(on_state=seen.append, state_period_s=0.005) as e:
        time.sleep(0.05)
        expected = e.positions_q()
    assert len(seen) >= 3 and seen[-1].shape == (6,)
    np.testing.assert_allclose(seen[-1], expected, atol=1e-12)


def test_stop_is_idempotent_and_closes_the_pty():
    e = FirmwareEmulator().start()
    path = e.device_path
    e.stop()
    e.stop()
    assert not e.running
    b = SerialMotorBackend(KHADEM, response_timeout_s=0.01, retries=0)
    with pytest.raises(SerialLinkError):
        b.open(path)
    b.close()


def test_emulator_cli_prints_the_device_path_and_stops_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "services.firmware_emulator", "--baud",
                             "115200"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        with SerialMotorBackend(KHADEM) as b:
            assert b.open(path).q.shape == (6,)
            assert b.enable().enabled
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_find_ports_and_probe(emu, capsys):
    """`ctr find-port PORT... --probe`: every given port is listed, the emulated board's marked
    as a board and a bare pseudo-terminal's not (this machine may have no real port)."""
    from services.cli import main as ctr

    assert all(isinstance(p, str) for p in find_ports())
    master, slave = os.openpty()
    try:
        bare = os.ttyname(slave)
        rows = {r["device"]: r for r in list_ports([emu.device_path, bare], probe_baud=115200)}
        assert rows[emu.device_path]["board"] is True
        assert rows[bare]["board"] is False
        assert not probe_port(bare, timeout_s=0.02)
        assert ctr(["find-port", emu.device_path, "--probe"]) == 0
        assert f"{emu.device_path}\tgiven\t  BOARD" in capsys.readouterr().out
        assert ctr(["find-port", bare, "--probe"]) == 1  # no board among the given ports
    finally:
        os.close(master)
        os.close(slave)
