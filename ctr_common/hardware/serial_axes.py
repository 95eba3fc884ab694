"""The ``serial`` motor backend: the driver side of docs/serial-protocol.md over pyserial.

:class:`SerialMotorBackend` talks to the motor-controller board (or to
:class:`ctr_common.hardware.firmware_emulator.FirmwareEmulator` on a pty). Every request waits
for its reply (``response_timeout_s``) and is retransmitted with a fresh sequence number at most
``retries`` times; a port that closes or fails, or a board that stops answering, ends in a
:class:`SerialLinkError` and state FAULT, and :meth:`SerialMotorBackend.reconnect` brings the
link back when the port is there again, without enabling the board: a latch on the board
(ESTOP, link watchdog) stays until an explicit :meth:`SerialMotorBackend.enable`.

Safety: the only ways to move an axis are :meth:`SerialMotorBackend.command` and
:meth:`SerialMotorBackend.step`, which put every set-point through
:class:`ctr_common.hardware.safety.DriverSafety` (eq. 17 and tip order with clearance, reach,
speed limits, 100 ms command watchdog), send the position it approved (``safety.q``) and have
it check the positions the board reports (eq. 17, following error), and
:meth:`SerialMotorBackend.send_targets`, which refuses (:class:`UnsafeTargetError`, nothing
sent) any configuration that violates eq. 17 or the tip order after rounding to counts. So
no target outside the limits reaches the wire, whoever calls.

``find_ports()`` and ``list_ports()`` (behind ``ctr find-port``) list the serial ports and can
probe them for a board; :class:`SerialAxes` is the driver loop's backend on this link.
"""

from __future__ import annotations

import contextlib
import itertools
import select
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import serial
import serial.tools.list_ports

from ctr_common.hardware.driver import AxesError
from ctr_common.hardware.protocol import (
    SEQ_MOD,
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
    SetTargets,
    State,
    decode_message,
    encode_message,
)
from ctr_common.hardware.safety import DriverSafety
from ctr_common.model.robot import Robot

__all__ = [
    "BoardRefusedError",
    "BoardState",
    "CommandResult",
    "LinkStats",
    "SerialAxes",
    "SerialLinkError",
    "SerialMotorBackend",
    "UnsafeTargetError",
    "find_ports",
    "list_ports",
    "probe_port",
]


class SerialLinkError(RuntimeError):
    """The serial link is gone or the board does not answer; the backend is in FAULT."""


class BoardRefusedError(RuntimeError):
    """The board NAKed a request; ``code`` is the :class:`ErrorCode`."""

    def __init__(self, nak: Nak) -> None:
        super().__init__(nak.reason)
        self.nak = nak
        try:
            self.code: ErrorCode | int = ErrorCode(nak.code)
        except ValueError:
            self.code = nak.code


class UnsafeTargetError(ValueError):
    """A target violating eq. 17 or the tip order (after rounding to counts): not sent."""


@dataclass
class LinkStats:
    """Counters of the link (since the backend was made)."""

    requests: int = 0        # requests completed (a reply with the right seq arrived)
    frames_sent: int = 0     # every transmission, retries included
    timeouts: int = 0        # attempts without a reply in response_timeout_s
    retries: int = 0         # retransmissions
    naks: int = 0
    stale_replies: int = 0   # valid frames with another seq (late replies), ignored
    bad_replies: int = 0     # valid CRC, undecodable payload
    link_errors: int = 0     # port lost / failed
    reconnects: int = 0
    crc_errors: int = 0      # from the frame parser (summed over reconnects)
    resyncs: int = 0
    garbage_bytes: int = 0


@dataclass(frozen=True)
class BoardState:
    """The board's STATE, in counts and in SI. ``q`` (m, rad), ``q_dot`` (m/s, rad/s);
    ``host_time_s``: ``time.monotonic()`` when the reply arrived."""

    positions_counts: tuple[int, ...]
    velocities_counts: tuple[int, ...]
    flags: Flags
    q: np.ndarray
    q_dot: np.ndarray
    last_target_seq: int
    board_time_ms: int
    host_time_s: float

    @property
    def enabled(self) -> bool:
        return Flags.ENABLED in self.flags

    @property
    def moving(self) -> bool:
        return Flags.MOVING in self.flags

    @property
    def fault(self) -> bool:
        return Flags.FAULT in self.flags

    @property
    def watchdog(self) -> bool:
        return Flags.WATCHDOG in self.flags

    @property
    def homed(self) -> bool:
        return Flags.HOMED in self.flags

    @property
    def estop(self) -> bool:
        return Flags.ESTOP in self.flags

    def age_s(self, now_s: float | None = None) -> float:
        """How old this state is (s, on ``time.monotonic()``)."""
        return (time.monotonic() if now_s is None else now_s) - self.host_time_s


@dataclass(frozen=True)
class CommandResult:
    """What one :meth:`SerialMotorBackend.command` / ``step`` did: the board's state after it,
    why DriverSafety changed the set-point, and the approved position sent (None: none sent,
    only READ_STATE, because DriverSafety is not ENABLED)."""

    state: BoardState
    reasons: list[str] = field(default_factory=list)
    sent_q: np.ndarray | None = None


class SerialMotorBackend:
    """The motor-controller board over a serial port (six axes, counts, docs/serial-protocol.md).

    ``robot``: its limits are re-checked on every target; ``scales``: counts per m / rad;
    ``response_timeout_s``: wait for each reply (s); ``retries``: retransmissions after a
    timeout. ``state`` is DISABLED / ENABLED / FAULT (CRTK), ``reason`` says why.
    Thread-safe: one lock serialises the transactions.
    """

    def __init__(self, robot: Robot, scales: Scales | None = None, *,
                 response_timeout_s: float = 0.02, retries: int = 2) -> None:
        if robot.n != 3:
            raise ValueError(f"the serial protocol drives 3 tubes (6 axes); robot has {robot.n}")
        if not response_timeout_s > 0 or retries < 0:
            raise ValueError("response_timeout_s must be > 0 and retries >= 0")
        self.robot = robot
        self.scales = scales or Scales()
        self.response_timeout_s = float(response_timeout_s)
        self.retries = int(retries)
        self.port = ""
        self.baud = 115200
        self.stats = LinkStats()
        self.state = "DISABLED"
        self.reason = "not connected"
        self.last: BoardState | None = None
        self.last_sent_counts: tuple[int, ...] | None = None
        self._ser: serial.Serial | None = None
        self._parser = FrameParser()
        self._seq = 0
        self._lock = threading.RLock()
        self._link_fault = False
        self._last_step_s: float | None = None

    # ------------------------------------------------------------------ link
    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self, port: str, baud: int = 115200) -> BoardState:
        """Open ``port`` at ``baud`` and read the board's state; SerialLinkError (and the port
        closed again) if either fails. The axes stay as they are until :meth:`enable`."""
        with self._lock:
            self.close()
            self.port, self.baud = port, int(baud)
            try:
                self._ser = serial.Serial(port, self.baud, timeout=0, write_timeout=0.5,
                                          exclusive=True)
            except (serial.SerialException, OSError, ValueError) as exc:
                self._fault(f"cannot open {port}: {exc}")
                raise SerialLinkError(self.reason) from exc
            self._parser = FrameParser()
            self._link_fault = False
            self.reason = "connected, not enabled"
            try:
                return self.read_state()
            except (SerialLinkError, BoardRefusedError):
                ser, self._ser = self._ser, None
                if ser is not None:
                    with contextlib.suppress(Exception):
                        ser.close()
                raise

    def close(self) -> None:
        """Close the port (idempotent). The board's watchdog stops the axes 200 ms later."""
        with self._lock:
            ser, self._ser = self._ser, None
            self._fold_parser_stats()
            if ser is not None:
                with contextlib.suppress(Exception):
                    ser.close()
                if not self._link_fault:
                    self.state, self.reason = "DISABLED", "port closed"

    def reconnect(self, port: str | None = None, baud: int | None = None, *,
                  attempts: int = 1, delay_s: float = 0.1) -> BoardState:
        """Close, reopen (``port`` or the last one) and read the board's state; tries
        ``attempts`` times ``delay_s`` apart, then raises the last SerialLinkError.

        The board is not enabled: whatever it latched while the link was down (ESTOP, its
        link watchdog) stays latched, and it stays disabled, until :meth:`enable` is called
        on purpose."""
        last_exc: Exception | None = None
        for k in range(max(1, attempts)):
            if k:
                time.sleep(delay_s)
            try:
                state = self.open(port or self.port, baud or self.baud)
                self.stats.reconnects += 1
                return state
            except (SerialLinkError, BoardRefusedError) as exc:
                last_exc = exc
        assert last_exc is not None
        if isinstance(last_exc, SerialLinkError):
            raise last_exc
        raise SerialLinkError(f"reconnect: {last_exc}") from last_exc

    def __enter__(self) -> SerialMotorBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ board commands
    def read_state(self) -> BoardState:
        """READ_STATE -> STATE (also feeds the board's watchdog)."""
        return self._expect_state(self._transact(ReadState()))

    def heartbeat(self) -> None:
        """HEARTBEAT -> ACK: keeps the board's 200 ms link watchdog fed."""
        self._expect_ack(self._transact(Heartbeat()), MsgType.HEARTBEAT)

    def enable(self) -> BoardState:
        """ENABLE (clears ESTOP / watchdog latches, opens the sequence window), HOME if the
        board is not homed, then READ_STATE. Clears a link FAULT if all of it succeeds.
        BoardRefusedError if the board NAKs (ESTOP_LATCHED while its emergency-stop input
        is active)."""
        with self._lock:
            self._expect_ack(self._transact(Enable()), MsgType.ENABLE)
            state = self.read_state()
            if not state.homed:
                self._expect_ack(self._transact(Home()), MsgType.HOME)
                state = self.read_state()
            self._link_fault = False
            self._update_state(state)
            return state

    def disable(self) -> BoardState:
        """DISABLE: the board decelerates the axes and disables them."""
        with self._lock:
            self._expect_ack(self._transact(Disable()), MsgType.DISABLE)
            return self.read_state()

    def home(self) -> None:
        """HOME (the board must be enabled)."""
        self._expect_ack(self._transact(Home()), MsgType.HOME)

    def estop(self) -> None:
        """ESTOP: the axes stop at once; latched until :meth:`enable`."""
        with self._lock:
            self._expect_ack(self._transact(Estop()), MsgType.ESTOP)
            self._fault("ESTOP sent")

    def send_targets(self, q_safe: Sequence[float] | np.ndarray) -> BoardState:
        """SET_TARGETS with ``q_safe`` (m, rad; shape (6,)) rounded to counts -> STATE.

        ``q_safe`` must already be approved by DriverSafety (use :meth:`command` or
        :meth:`step`); this re-checks eq. 17 and the tip order on the value actually sent
        (rounded to whole counts, each beta rounded inwards if nearest rounding would leave
        the limits) and raises UnsafeTargetError, sending nothing, if they fail.
        BoardRefusedError on a NAK, SerialLinkError if the link fails."""
        counts = self.safe_counts(q_safe)
        with self._lock:
            reply = self._transact(SetTargets(counts))
            state = self._expect_state(reply)
            self.last_sent_counts = counts
            return state

    def safe_counts(self, q: Sequence[float] | np.ndarray) -> tuple[int, ...]:
        """``q`` (m, rad) as whole counts that still satisfy eq. 17 and the tip order (in SI,
        via the scales): nearest rounding, else the nearest floor/ceil combination of the
        betas that does. UnsafeTargetError if ``q`` itself violates them or is not finite."""
        q = np.asarray(q, dtype=float)
        n = self.robot.n
        if q.shape != (2 * n,) or not np.all(np.isfinite(q)):
            raise UnsafeTargetError(f"target must be {2 * n} finite numbers, got {q!r}")
        if not self.robot.within_limits(q[:n]):
            raise UnsafeTargetError(
                f"target beta {np.array2string(q[:n], precision=6)} m violates eq. 17 / the tip "
                "order: refused, not sent (commands go through DriverSafety)")
        try:
            counts = np.array(self.scales.to_counts(q), dtype=np.int64)
        except ProtocolError as exc:
            raise UnsafeTargetError(str(exc)) from exc
        if self.robot.within_limits(self.scales.to_q(counts)[:n]):
            return tuple(int(c) for c in counts)
        raw = q[:n] * self.scales.per_unit[:n]
        # nearest rounding left the limits (a limit between two counts, or eps not a whole
        # number of counts): the nearest whole-count betas within +-3 counts that satisfy them
        offsets = np.array(list(itertools.product(range(-3, 4), repeat=n)), dtype=float)
        cands = np.rint(raw) + offsets
        ok = self.robot.within_limits(cands / self.scales.per_unit[:n])
        if not np.any(ok):
            raise UnsafeTargetError(f"no whole-count target within the limits near {q!r}")
        d = np.sum((cands - raw) ** 2, axis=1)
        d[~ok] = np.inf
        best = cands[int(np.argmin(d))]
        if not self.robot.within_limits(best / self.scales.per_unit[:n]):  # belt and braces
            raise UnsafeTargetError(f"no whole-count target within the limits near {q!r}")
        counts[:n] = best.astype(np.int64)
        return tuple(int(c) for c in counts)

    # ------------------------------------------------------------------ safe motion
    def command(self, q_cmd: Sequence[float] | np.ndarray, now_s: float,
                safety: DriverSafety, dt_s: float | None = None,
                period_s: float = 0.0) -> CommandResult:
        """Accept a set-point: ``safety.command(q_cmd, now_s, period_s=period_s)`` (eq. 17,
        tip order; ``period_s``: when the next command is due, the pace, 0: none), then
        :meth:`step` (``safety.advance`` at the speed limits, send ``safety.q``).

        ``now_s``: the clock DriverSafety runs on (s); ``dt_s``: time since the last step (s;
        default: ``now_s`` minus the previous step's ``now_s``, at most ``safety.watchdog_s``,
        0 on the first)."""
        reasons = safety.command(np.asarray(q_cmd, dtype=float), now_s, period_s=period_s)
        res = self.step(now_s, safety, dt_s)
        return CommandResult(res.state, reasons, res.sent_q)

    def step(self, now_s: float, safety: DriverSafety,
             dt_s: float | None = None) -> CommandResult:
        """One driver period: ``safety.advance(dt_s, now_s)``; if DriverSafety is ENABLED send
        its approved position ``safety.q`` (SET_TARGETS), otherwise (DISABLED: no command
        yet; FAULT: latched, holding) only READ_STATE, so the board keeps the last approved
        target and its link watchdog stays fed; then ``safety.check_measured`` on the
        positions the board answered with (a failure latches FAULT). Call it every driver
        period. ``dt_s`` as in :meth:`command`."""
        if dt_s is None:  # time since the last step, never more than the watchdog time
            dt_s = (0.0 if self._last_step_s is None
                    else min(max(0.0, now_s - self._last_step_s), safety.watchdog_s))
        self._last_step_s = now_s
        q = safety.advance(dt_s, now_s)
        if safety.state == "ENABLED":
            q_sent = np.array(q, dtype=float)
            res = CommandResult(self.send_targets(q_sent), [], q_sent)
        else:
            res = CommandResult(self.read_state(), [], None)
        safety.check_measured(res.state.q, now_s)
        return res

    # ------------------------------------------------------------------ internals
    def _fault(self, reason: str) -> None:
        self._link_fault = True
        self.state, self.reason = "FAULT", reason

    def _fold_parser_stats(self) -> None:
        p = self._parser
        self.stats.crc_errors += p.crc_errors
        self.stats.resyncs += p.resyncs
        self.stats.garbage_bytes += p.garbage_bytes
        p.crc_errors = p.resyncs = p.garbage_bytes = 0

    def link_stats(self) -> LinkStats:
        """A copy of the counters, parser counters included."""
        with self._lock:
            self._fold_parser_stats()
            return LinkStats(**asdict(self.stats))

    def _lost(self, what: str, exc: BaseException) -> SerialLinkError:
        self.stats.link_errors += 1
        self._fault(f"serial link to {self.port} lost ({what}): {exc}")
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()
        return SerialLinkError(self.reason)

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % SEQ_MOD
        return self._seq

    def _transact(self, msg: Message) -> Message:
        """Send ``msg``, wait for the reply with its seq; retry with a fresh seq on timeout."""
        with self._lock:
            if self._ser is None:
                if not self._link_fault:
                    self._fault(f"port {self.port or '(none)'} is not open")
                raise SerialLinkError(f"{msg.TYPE.name}: port {self.port or '(none)'} is not "
                                      f"open ({self.reason})")
            for attempt in range(self.retries + 1):
                if attempt:
                    self.stats.retries += 1
                seq = self._next_seq()
                # bytes still held back belong to earlier replies or noise: give up on them
                self.stats.stale_replies += len(self._parser.expire())
                try:
                    self._ser.write(encode_message(msg, seq))
                except (serial.SerialException, OSError) as exc:
                    raise self._lost("write", exc) from exc
                self.stats.frames_sent += 1
                reply = self._await(seq)
                if reply is not None:
                    self.stats.requests += 1
                    return reply
                self.stats.timeouts += 1
            self._fault(f"no reply to {msg.TYPE.name} from {self.port} after "
                        f"{self.retries + 1} attempts of {1e3 * self.response_timeout_s:.0f} ms")
            raise SerialLinkError(self.reason)

    def _await(self, seq: int) -> Message | None:
        assert self._ser is not None
        ser = self._ser
        deadline = time.monotonic() + self.response_timeout_s
        try:
            fd = ser.fileno()
        except Exception:
            fd = None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                if fd is not None:
                    ready, _, _ = select.select([fd], [], [], remaining)
                    if not ready:
                        return None
                    data = ser.read(max(1, ser.in_waiting))
                else:  # pragma: no cover (non-posix)
                    ser.timeout = remaining
                    data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                raise self._lost("read", exc) from exc
            for frame in self._parser.feed(data):
                if frame.seq != seq or frame.type < 0x80:
                    self.stats.stale_replies += 1
                    continue
                try:
                    return decode_message(frame)
                except ProtocolError:
                    self.stats.bad_replies += 1

    def _expect_state(self, reply: Message) -> BoardState:
        if isinstance(reply, Nak):
            self._on_nak(reply)
        if not isinstance(reply, State):
            self.stats.bad_replies += 1
            raise SerialLinkError(f"expected STATE, got {type(reply).__name__}")
        st = BoardState(reply.positions, reply.velocities, reply.flags,
                        self.scales.to_q(reply.positions), self.scales.to_q(reply.velocities),
                        reply.last_target_seq, reply.board_time_ms, time.monotonic())
        self.last = st
        self._update_state(st)
        return st

    def _expect_ack(self, reply: Message, of: MsgType) -> None:
        if isinstance(reply, Nak):
            self._on_nak(reply)
        if not (isinstance(reply, Ack) and reply.of == of):
            self.stats.bad_replies += 1
            raise SerialLinkError(f"expected ACK of {of.name}, got {reply!r}")

    def _on_nak(self, nak: Nak) -> None:
        self.stats.naks += 1
        if nak.code in (ErrorCode.ESTOP_LATCHED, ErrorCode.WATCHDOG_TRIPPED):
            self.state, self.reason = "FAULT", f"board: {nak.reason}"
        raise BoardRefusedError(nak)

    def _update_state(self, st: BoardState) -> None:
        if self._link_fault:
            return
        if st.estop:
            self.state, self.reason = "FAULT", "board: ESTOP latched (enable() clears it)"
        elif st.watchdog:
            self.state, self.reason = "FAULT", ("board: link watchdog tripped (no valid frame "
                                                "for 200 ms); enable() re-arms")
        elif st.enabled:
            self.state, self.reason = "ENABLED", ""
        else:
            self.state, self.reason = "DISABLED", "board not enabled"


# ------------------------------------------------------------------------------ ports
def find_ports() -> list[str]:
    """Device names of the serial ports the OS lists (USB, on-board UARTs); ptys are not
    listed (the emulator prints its own path)."""
    return sorted(p.device for p in serial.tools.list_ports.comports())


def probe_port(port: str, baud: int = 115200, timeout_s: float = 0.1) -> bool:
    """True if a board answering READ_STATE is on ``port`` (nothing is moved)."""
    try:
        ser = serial.Serial(port, baud, timeout=timeout_s, write_timeout=timeout_s)
    except (serial.SerialException, OSError, ValueError):
        return False
    try:
        ser.reset_input_buffer()
        ser.write(encode_message(ReadState(), 1))
        parser = FrameParser()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for frame in parser.feed(ser.read(max(1, ser.in_waiting))):
                if frame.type == MsgType.STATE and frame.seq == 1:
                    return True
        return False
    except (serial.SerialException, OSError):
        return False
    finally:
        with contextlib.suppress(Exception):
            ser.close()


def list_ports(extra: Sequence[str] = (), probe_baud: int | None = None) -> list[dict]:
    """The serial ports the OS lists, then ``extra`` ones (e.g. an emulator's pty), each as
    ``{"device", "description", "hwid"}``; with ``probe_baud``, also ``"board"``: whether a
    board answers READ_STATE there (nothing is moved)."""
    rows = [{"device": i.device, "description": i.description, "hwid": i.hwid}
            for i in sorted(serial.tools.list_ports.comports(), key=lambda i: i.device)]
    rows += [{"device": d, "description": "given", "hwid": ""} for d in extra]
    if probe_baud is not None:
        for r in rows:
            r["board"] = probe_port(r["device"], probe_baud)
    return rows


class SerialAxes:
    """The ``serial`` backend of the motor driver
    (:class:`~ctr_common.hardware.driver.AxesBackend`) on a :class:`SerialMotorBackend`: one
    transaction a period, SET_TARGETS when there is a target and READ_STATE when the driver
    holds; both answer with the board's STATE, which :meth:`read` returns. Link failures and
    refused targets raise :class:`~ctr_common.hardware.driver.AxesError`."""

    def __init__(self, backend: SerialMotorBackend, port: str, baud: int) -> None:
        self.backend, self.port, self.baud = backend, port, baud
        # a set-point is reached within 1.5 encoder counts of each axis
        self.reach_tolerance = 1.5 / np.abs(backend.scales.per_unit)
        self._state: BoardState | None = None

    def _io(self, fn, *args):
        try:
            return fn(*args)
        except (SerialLinkError, BoardRefusedError, ValueError) as exc:
            raise AxesError(f"serial link on {self.port}: {exc}") from exc

    def open(self) -> np.ndarray:
        """Open the port; the board stays disabled (its link watchdog is not armed yet)."""
        return self._io(self.backend.open, self.port, self.baud).q

    def enable(self) -> np.ndarray:
        """ENABLE (and HOME if needed): from here on the board expects a frame every < 200 ms.
        AxesError if the board refuses (its emergency-stop input is active)."""
        return self._io(self.backend.enable).q

    def write(self, q: np.ndarray | None) -> None:
        self._state = (self._io(self.backend.send_targets, q) if q is not None
                       else self._io(self.backend.read_state))

    def read(self) -> np.ndarray:
        state, self._state = self._state, None
        if state is None:
            state = self._io(self.backend.read_state)
        return state.q

    def reconnect(self) -> np.ndarray:
        """Re-open ``port`` and read the board; it is not enabled (see :meth:`enable`)."""
        return self._io(self.backend.reconnect, self.port, self.baud).q

    def close(self) -> None:
        self.backend.close()

    def summary(self) -> str:
        return str(self.backend.link_stats())
