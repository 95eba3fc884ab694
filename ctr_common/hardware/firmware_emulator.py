"""An emulator of the motor-controller board on a real serial device (a pseudo-terminal).

:class:`FirmwareEmulator` opens a pty pair in raw mode, and a thread of its own speaks the
protocol of docs/serial-protocol.md on the master side while the driver opens the slave
(``.device_path``) with pyserial, exactly as it would open the board's USB serial port. It
simulates six axes in encoder counts (per-axis velocity and acceleration limits; reported
positions are integer counts), the board's link watchdog (no valid frame for 200 ms: the
axes stop, WATCHDOG is flagged, ENABLE re-arms), ESTOP (latched until ENABLE), and the
board's emergency-stop input (:meth:`FirmwareEmulator.press_estop`: the operator's button,
which latches ESTOP like the ESTOP request and, while it is held, makes the board NAK ENABLE
with ESTOP_LATCHED, so no host can re-enable the axes), and a power cycle
(:meth:`FirmwareEmulator.power_cycle`: the board reboots; its device goes away and comes back,
and it must be enabled and homed again, while the unpowered axes stay where they were).
With ``link``, a symlink of that name always points at the current device, as a udev
``/dev/serial/by-id/...`` name does for a USB board.

Time is the emulator's own ``time.monotonic()``; the motion is integrated in sub-steps up to
each event (a frame's arrival, the watchdog deadline), so event times in :attr:`events` and
:attr:`received` are exact on that clock whatever the thread's scheduling jitter.

``services/firmware_emulator.py`` serves one as a process (``ctr firmware-emulator``).
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import termios
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ctr_common.hardware.protocol import (
    AXES,
    Ack,
    Disable,
    Enable,
    ErrorCode,
    Estop,
    Flags,
    FrameParser,
    Heartbeat,
    Home,
    Message,
    MsgType,
    Nak,
    ProtocolError,
    ReadState,
    Scales,
    SequenceWindow,
    SetTargets,
    State,
    decode_message,
    encode_message,
)

__all__ = ["FirmwareEmulator", "ReceivedTarget"]

_BAUDS = {b: getattr(termios, f"B{b}") for b in (9600, 19200, 38400, 57600, 115200, 230400,
                                                  460800, 921600, 1000000, 2000000)
          if hasattr(termios, f"B{b}")}


@dataclass(frozen=True, slots=True)
class ReceivedTarget:
    """A SET_TARGETS the board accepted: emulator time (s), sequence number, counts."""

    t_s: float
    seq: int
    counts: tuple[int, ...]


class FirmwareEmulator:
    """The board on a pty: protocol, six simulated axes, link watchdog, ESTOP latch.

    ``scales``: counts per unit (defaults of :class:`Scales`); ``q0``: power-up positions
    (m, rad; default: the default robot design's ``[start]``); ``max_speed_beta_m_s`` /
    ``max_speed_alpha_rad_s``: per-axis velocity limits,
    ``max_accel_beta_m_s2`` / ``max_accel_alpha_rad_s2``: acceleration limits (the board's
    own, applied in counts); ``watchdog_s``: link watchdog (s, 0.2); ``stop_decel_factor``:
    on a watchdog trip the axes decelerate at this multiple of the acceleration limit
    (``math.inf``, the default: they stop at once, standing still at the trip instant; on
    DISABLE they decelerate at the acceleration limit, on ESTOP they stop at once);
    ``require_home``: SET_TARGETS is NAKed (NOT_HOMED) before HOME; ``on_state(q)``: called
    from the emulator thread with the axis positions in SI (from the integer counts) every
    ``state_period_s``; ``tick_s``: longest sleep of the thread (s); ``substep_s``: motion
    integration step (s); ``frame_gap_s``: a partial frame is dropped after this long without
    a byte (s); ``max_log``: most entries kept in :attr:`received` and :attr:`events` (the
    oldest half is dropped beyond it); ``baud``: set on the pty (the data rate of a pty is
    not limited by it); ``link``: a path kept as a symlink to the current device (replaced
    on a power cycle, removed by :meth:`stop`).
    """

    def __init__(
        self,
        scales: Scales | None = None,
        q0: Sequence[float] | None = None,
        *,
        max_speed_beta_m_s: float = 0.1,
        max_speed_alpha_rad_s: float = 6.0,
        max_accel_beta_m_s2: float = 2.0,
        max_accel_alpha_rad_s2: float = 100.0,
        watchdog_s: float = 0.2,
        stop_decel_factor: float = math.inf,
        require_home: bool = True,
        on_state: Callable[[np.ndarray], None] | None = None,
        state_period_s: float = 0.005,
        tick_s: float = 0.005,
        substep_s: float = 0.001,
        frame_gap_s: float = 0.01,
        max_log: int = 100_000,
        baud: int = 115200,
        link: str | os.PathLike[str] | None = None,
    ) -> None:
        self.scales = scales or Scales()
        per = self.scales.per_unit
        if q0 is None:  # the start of the default robot design
            from ctr_common.model.robot import Robot

            q0 = Robot.default().start_q
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (AXES,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0 must be 6 finite numbers (m, rad), got {q0!r}")
        self._pos = np.rint(q0 * per)           # counts (float, integer-valued at rest)
        self._vel = np.zeros(AXES)              # counts/s
        self._target = self._pos.copy()         # counts
        self._vmax = np.abs(per) * np.array([max_speed_beta_m_s] * 3 + [max_speed_alpha_rad_s] * 3)
        self._amax = np.abs(per) * np.array([max_accel_beta_m_s2] * 3
                                            + [max_accel_alpha_rad_s2] * 3)
        if not (np.all(self._vmax > 0) and np.all(self._amax > 0)):
            raise ValueError("velocity and acceleration limits must be > 0")
        self.watchdog_s = float(watchdog_s)
        self.stop_decel_factor = float(stop_decel_factor)
        self.require_home = require_home
        self.on_state = on_state
        self.state_period_s = float(state_period_s)
        self.tick_s = float(tick_s)
        self.substep_s = float(substep_s)
        self.frame_gap_s = float(frame_gap_s)
        self.baud = int(baud)
        self.link = os.fspath(link) if link is not None else None
        self.power_cycles = 0
        self.off_counts: tuple[int, ...] | None = None   # where the axes stood at power off

        self.flags = Flags(0)
        self.window = SequenceWindow()
        self.parser = FrameParser()
        self.received: list[ReceivedTarget] = []     # accepted SET_TARGETS (newest kept)
        self.events: list[tuple[float, str]] = []    # (emulator time s, what)
        self.max_log = int(max_log)                  # beyond it the oldest half is dropped
        self.received_total = 0
        self.naks: Counter[str] = Counter()          # by ErrorCode name
        self.requests: Counter[str] = Counter()      # valid frames by type name
        self.dropped_replies = 0
        self.drop_requests = 0                       # fault injection: ignore the next N
        self.last_valid_s = -math.inf
        self.stopped_at_s = -math.inf                # axes last came to rest (s)
        self._stopping = False                       # decelerating to rest (watchdog/disable)
        self.estop_input = False                     # the emergency-stop input is held
        self._stop_factor = 1.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.device_path = ""
        self._t_sim = 0.0
        self._t0 = 0.0
        self._next_state_s = 0.0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> FirmwareEmulator:
        """Open the pty (raw mode) and start the thread; ``.device_path`` is then valid."""
        if self._thread is not None:
            return self
        master, slave = os.openpty()
        try:
            tty.setraw(slave, termios.TCSANOW)
            tty.setraw(master, termios.TCSANOW)
            attrs = termios.tcgetattr(slave)
            speed = _BAUDS.get(self.baud)
            if speed is not None:
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(slave, termios.TCSANOW, attrs)
            os.set_blocking(master, False)
            self.device_path = os.ttyname(slave)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self._master, self._slave = master, slave
        if self.link is not None:
            try:
                self._point_link()
            except OSError:
                self._master = self._slave = None
                os.close(master)
                os.close(slave)
                raise
        self._t0 = time.monotonic()
        self._t_sim = self._t0
        self._next_state_s = self._t0
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="firmware-emulator", daemon=True)
        self._thread.start()
        return self

    def _point_link(self) -> None:
        """``link`` -> the current device, replaced atomically."""
        assert self.link is not None
        tmp = f"{self.link}.{os.getpid()}.tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.device_path, tmp)
        os.replace(tmp, self.link)

    def stop(self) -> None:
        """Stop the thread, close both pty fds and remove ``link`` if it still points at this
        device (idempotent). A driver that has the device open sees the link go away (EIO),
        as when a USB board is unplugged."""
        self._close_device()
        self._unlink()

    def _unlink(self) -> None:
        """Remove ``link`` if it still points at this emulator's device."""
        if self.link is not None and self.device_path:
            with contextlib.suppress(OSError):
                if os.readlink(self.link) == self.device_path:
                    os.unlink(self.link)

    def power_cycle(self, off_s: float = 1.0) -> str:
        """The board loses power for ``off_s`` seconds and boots again; returns the new device.

        Off: the device goes away with ``link`` (a driver that has it open sees EIO; as a udev
        by-id name, the link is gone while the board is), and the axes, unpowered, stop where
        they are. On: a new device and ``link`` to it; the board forgets its latches, its
        sequence window and its homing (ENABLE and HOME again; ESTOP stays flagged while the
        emergency-stop input is held), and reports the same positions, since its encoders are
        absolute. Its clock (emulator
        time, :meth:`now`) starts again at 0. Do not call it from :attr:`on_state`."""
        if not math.isfinite(off_s) or off_s < 0:
            raise ValueError(f"off_s must be a finite number >= 0, got {off_s!r}")
        self._close_device()
        self._unlink()
        with self._lock:
            self._pos = np.rint(self._pos)
            self._vel[:] = 0.0
            self._target = self._pos.copy()
            self._stopping = False
            self.off_counts = tuple(int(v) for v in self._pos)
            self.flags = Flags.ESTOP | Flags.FAULT if self.estop_input else Flags(0)
            self.window = SequenceWindow()
            self.parser = FrameParser()
            self.last_valid_s = -math.inf
            self.power_cycles += 1
        time.sleep(off_s)
        self.start()
        with self._lock:
            self._event(time.monotonic(), "power on")
        return self.device_path

    def _close_device(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for name in ("_master", "_slave"):
            fd = getattr(self, name)
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, name, None)

    def __enter__(self) -> FirmwareEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ the ESTOP input
    def press_estop(self) -> None:
        """The emergency-stop input goes active (the operator presses the button): the axes
        stop at once and ESTOP latches, as on an ESTOP request; while the input stays active
        ENABLE is NAKed ESTOP_LATCHED."""
        with self._lock:
            now = time.monotonic()
            self._advance_to(now)
            self.estop_input = True
            self.flags = (self.flags | Flags.ESTOP | Flags.FAULT) & ~Flags.ENABLED
            self._event(now, "estop input")
            self._begin_stop(now, math.inf)

    def release_estop(self) -> None:
        """The emergency-stop input is released; ESTOP stays latched until ENABLE."""
        with self._lock:
            self.estop_input = False
            self._event(time.monotonic(), "estop input released")

    # ------------------------------------------------------------------ observation
    def now(self) -> float:
        """Emulator time (s since start)."""
        return time.monotonic() - self._t0

    def positions_counts(self) -> tuple[int, ...]:
        """Encoder positions (integer counts)."""
        with self._lock:
            return tuple(int(v) for v in np.rint(self._pos))

    def positions_q(self) -> np.ndarray:
        """Axis positions in SI (m, rad), from the integer counts."""
        return self.scales.to_q(self.positions_counts())

    def targets_counts(self) -> tuple[int, ...]:
        with self._lock:
            return tuple(int(v) for v in np.rint(self._target))

    def velocities_counts(self) -> tuple[int, ...]:
        with self._lock:
            return tuple(int(v) for v in np.rint(self._vel))

    def last_valid_frame_s(self) -> float:
        """Emulator time (s since start) of the last valid frame (-inf if none)."""
        with self._lock:
            return self.last_valid_s - self._t0

    def event_times(self, what: str) -> list[float]:
        """Emulator times (s since start) of the events named ``what``."""
        with self._lock:
            return [t for t, w in self.events if w == what]

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        assert self._master is not None
        fd = self._master
        last_rx = time.monotonic()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], self.tick_s)
            except (OSError, ValueError):
                break
            now = time.monotonic()
            data = b""
            if ready:
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:
                    data = b""  # EIO while no one has the slave open: nothing to read
                    time.sleep(self.tick_s)
            with self._lock:
                self._advance_to(now)
                if data:
                    last_rx = now
                    for frame in self.parser.feed(data):
                        self._handle(frame, now)
                elif self.parser.pending and now - last_rx > self.frame_gap_s:
                    for frame in self.parser.expire():  # a partial frame on a quiet line
                        self._handle(frame, now)
                report = now >= self._next_state_s and self.on_state is not None
                if report:
                    self._next_state_s = now + self.state_period_s
                    q = self.scales.to_q(np.rint(self._pos))
            if report and self.on_state is not None:
                try:
                    self.on_state(q)
                except Exception as exc:  # a broken plant must not kill the board
                    self._event(now, f"on_state failed: {exc!r}")

    def _event(self, t_abs: float, what: str) -> None:
        self.events.append((t_abs - self._t0, what))
        if len(self.events) > self.max_log:
            del self.events[: self.max_log // 2]

    # ------------------------------------------------------------------ motion
    def _advance_to(self, t: float) -> None:
        """Integrate the axes from the last simulated instant to ``t`` (s, monotonic),
        tripping the watchdog at its exact deadline on the way."""
        deadline = self.last_valid_s + self.watchdog_s
        if Flags.ENABLED in self.flags and self._t_sim < deadline <= t:
            self._integrate(deadline)
            self.flags = (self.flags | Flags.WATCHDOG | Flags.FAULT) & ~Flags.ENABLED
            self._event(deadline, "watchdog")
            self._begin_stop(deadline, self.stop_decel_factor)
        self._integrate(t)

    def _begin_stop(self, t: float, factor: float) -> None:
        if math.isinf(factor):
            self._vel[:] = 0.0
            self._pos = np.rint(self._pos)
            self._target = self._pos.copy()
            self._stopping = False
            self._mark_rest(t)
        else:
            self._stopping = True
            self._stop_factor = factor

    def _mark_rest(self, t: float) -> None:
        self.stopped_at_s = t - self._t0
        self._event(t, "stopped")

    def _integrate(self, t: float) -> None:
        span = t - self._t_sim
        if span <= 0:
            return
        moving = bool(np.any(self._vel != 0.0) or np.any(self._pos != self._target))
        if not moving or not (Flags.ENABLED in self.flags or self._stopping):
            self._t_sim = t
            return
        n = max(1, math.ceil(span / self.substep_s))
        dt = span / n
        for k in range(n):
            if self._stopping:
                a = self._amax * self._stop_factor
                dv = np.clip(-self._vel, -a * dt, a * dt)
                self._vel += dv
                self._pos += self._vel * dt
                if not np.any(self._vel):
                    self._stopping = False
                    self._pos = np.rint(self._pos)
                    self._target = self._pos.copy()
                    self._mark_rest(self._t_sim + (k + 1) * dt)
                    break
                continue
            e = self._target - self._pos
            v_des = np.sign(e) * np.minimum(self._vmax, np.sqrt(2.0 * self._amax * np.abs(e)))
            a = self._amax * dt
            self._vel += np.clip(v_des - self._vel, -a, a)
            new = self._pos + self._vel * dt
            crossed = (self._target - new) * e <= 0.0
            new[crossed] = self._target[crossed]
            self._vel[crossed] = 0.0
            self._pos = new
            if np.all(crossed):
                self._mark_rest(self._t_sim + (k + 1) * dt)
                break
        self._t_sim = t

    # ------------------------------------------------------------------ protocol
    def _reply(self, msg: Message, seq: int) -> None:
        if self._master is None:
            return
        try:
            os.write(self._master, encode_message(msg, seq))
        except (BlockingIOError, OSError):
            self.dropped_replies += 1

    def _nak(self, of: int, code: ErrorCode, seq: int) -> None:
        self.naks[code.name] += 1
        self._reply(Nak(of, int(code)), seq)

    def _state_msg(self) -> State:
        flags = self.flags
        if np.any(self._vel != 0.0) or np.any(self._pos != self._target):
            flags |= Flags.MOVING
        else:
            flags &= ~Flags.MOVING
        last = self.window.last if self.window.last is not None else 0
        return State(tuple(int(v) for v in np.rint(self._pos)),
                     tuple(int(v) for v in np.rint(self._vel)), flags, last,
                     int(1e3 * (self._t_sim - self._t0)))

    def _handle(self, frame, now: float) -> None:
        try:
            msg = decode_message(frame)
        except ProtocolError as exc:
            code = exc.args[1] if len(exc.args) > 1 else ErrorCode.BAD_LENGTH
            self._nak(frame.type, code, frame.seq)
            return  # a malformed request does not feed the watchdog
        if frame.type >= 0x80:  # a reply type sent to the board: not a request
            self._nak(frame.type, ErrorCode.UNKNOWN_TYPE, frame.seq)
            return
        if self.drop_requests > 0:  # fault injection: the request is lost on the wire
            self.drop_requests -= 1
            return
        self.last_valid_s = now
        self.requests[type(msg).__name__] += 1
        seq = frame.seq
        if isinstance(msg, SetTargets):
            self._set_targets(msg, seq, now)
        elif isinstance(msg, ReadState):
            self._reply(self._state_msg(), seq)
        elif isinstance(msg, Enable) and self.estop_input:
            self._nak(frame.type, ErrorCode.ESTOP_LATCHED, seq)
        elif isinstance(msg, Enable):
            self.flags = (self.flags | Flags.ENABLED) & ~(Flags.ESTOP | Flags.WATCHDOG
                                                          | Flags.FAULT)
            self.window.reset()
            self._stopping = False
            self._target = np.rint(self._pos)
            self._event(now, "enable")
            self._reply(Ack(int(MsgType.ENABLE)), seq)
        elif isinstance(msg, Disable):
            self.flags &= ~Flags.ENABLED
            self._event(now, "disable")
            self._begin_stop(now, 1.0)
            self._reply(Ack(int(MsgType.DISABLE)), seq)
        elif isinstance(msg, Home):
            if Flags.ESTOP in self.flags:
                self._nak(frame.type, ErrorCode.ESTOP_LATCHED, seq)
            elif Flags.ENABLED not in self.flags:
                self._nak(frame.type, ErrorCode.NOT_ENABLED, seq)
            else:
                self.flags |= Flags.HOMED  # absolute encoders: homing is instantaneous here
                self._event(now, "home")
                self._reply(Ack(int(MsgType.HOME)), seq)
        elif isinstance(msg, Estop):
            self.flags = (self.flags | Flags.ESTOP | Flags.FAULT) & ~Flags.ENABLED
            self._event(now, "estop")
            self._begin_stop(now, math.inf)
            self._reply(Ack(int(MsgType.ESTOP)), seq)
        elif isinstance(msg, Heartbeat):
            self._reply(Ack(int(MsgType.HEARTBEAT)), seq)

    def _set_targets(self, msg: SetTargets, seq: int, now: float) -> None:
        of = int(MsgType.SET_TARGETS)
        if Flags.ESTOP in self.flags:
            return self._nak(of, ErrorCode.ESTOP_LATCHED, seq)
        if Flags.WATCHDOG in self.flags:
            return self._nak(of, ErrorCode.WATCHDOG_TRIPPED, seq)
        if Flags.ENABLED not in self.flags:
            return self._nak(of, ErrorCode.NOT_ENABLED, seq)
        if self.require_home and Flags.HOMED not in self.flags:
            return self._nak(of, ErrorCode.NOT_HOMED, seq)
        if not self.window.accept(seq):
            return self._nak(of, ErrorCode.STALE_SEQUENCE, seq)
        self._target = np.array(msg.counts, dtype=float)
        self.received.append(ReceivedTarget(now - self._t0, seq, msg.counts))
        self.received_total += 1
        if len(self.received) > self.max_log:  # a long CLI run must not grow without bound
            del self.received[: self.max_log // 2]
        self._reply(self._state_msg(), seq)
        return None
