"""The motor-controller serial protocol: framing, CRC, messages, unit scales.

See docs/serial-protocol.md. Pure code, no I/O: the driver (:mod:`ctr_common.hardware.serial_axes`)
and the board emulator (:mod:`ctr_common.hardware.firmware_emulator`) both build on it.

Frame (all multi-byte fields little-endian)::

    0xA5 | len (u8, payload bytes) | type (u8) | seq (u16) | payload (len bytes) | crc (u16)

``crc`` is CRC-16/CCITT-FALSE over ``len .. payload`` (everything but the start byte and the
CRC itself). Axis order everywhere: ``beta_1, beta_2, beta_3, alpha_1, alpha_2, alpha_3``;
positions in integer encoder counts, velocities in counts/s; :class:`Scales` converts to SI
(m, rad).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "AXES",
    "MAX_PAYLOAD",
    "SEQ_MOD",
    "START",
    "Ack",
    "Disable",
    "Enable",
    "ErrorCode",
    "Estop",
    "Flags",
    "Frame",
    "FrameParser",
    "Heartbeat",
    "Home",
    "Message",
    "MsgType",
    "Nak",
    "ProtocolError",
    "ReadState",
    "Scales",
    "SequenceWindow",
    "SetTargets",
    "State",
    "crc16",
    "decode_message",
    "encode_frame",
    "encode_message",
    "seq_newer",
]

START = 0xA5
"""Start byte of every frame."""
MAX_PAYLOAD = 64
"""Longest payload (bytes) of any message; a length byte above it is garbage (resync)."""
AXES = 6
"""Number of axes: beta_1..3 (m), alpha_1..3 (rad)."""
SEQ_MOD = 1 << 16
"""Sequence numbers are u16 and wrap."""
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
_HEADER = struct.Struct("<BBH")  # len, type, seq
_CRC = struct.Struct("<H")


class ProtocolError(ValueError):
    """A frame or payload does not follow the protocol (bad length, unknown type, range)."""


# ------------------------------------------------------------------------------- CRC
def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0).

    Test vector: ``crc16(b"123456789") == 0x29B1``.
    """
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


# ------------------------------------------------------------------------------- frames
class MsgType(IntEnum):
    """Message type byte. Requests (driver -> board) < 0x80 <= replies (board -> driver)."""

    SET_TARGETS = 0x01
    READ_STATE = 0x02
    ENABLE = 0x03
    DISABLE = 0x04
    HOME = 0x05
    ESTOP = 0x06
    HEARTBEAT = 0x07
    ACK = 0x80
    NAK = 0x81
    STATE = 0x82


class ErrorCode(IntEnum):
    """Why the board refused a request (payload of NAK)."""

    BAD_LENGTH = 1        # payload size wrong for the type
    UNKNOWN_TYPE = 2      # type byte not a request the board knows
    STALE_SEQUENCE = 3    # SET_TARGETS seq replayed or older than the last accepted one
    NOT_ENABLED = 4       # SET_TARGETS / HOME while disabled
    ESTOP_LATCHED = 5     # ESTOP latched: only ENABLE clears it
    WATCHDOG_TRIPPED = 6  # the link watchdog tripped: only ENABLE re-arms
    NOT_HOMED = 7         # SET_TARGETS before HOME
    OUT_OF_RANGE = 8      # a target outside the board's travel range (counts)


class Flags(IntFlag):
    """Status flags bitfield of STATE (u16)."""

    ENABLED = 1 << 0
    MOVING = 1 << 1
    FAULT = 1 << 2       # a latched condition (watchdog or estop) that needs ENABLE
    WATCHDOG = 1 << 3    # the link watchdog tripped
    HOMED = 1 << 4
    ESTOP = 1 << 5


@dataclass(frozen=True, slots=True)
class Frame:
    """One valid frame: type byte, sequence number (u16) and raw payload."""

    type: int
    seq: int
    payload: bytes


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """The bytes of one frame (start, len, type, seq, payload, CRC-16 LE)."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes > MAX_PAYLOAD {MAX_PAYLOAD}")
    if not 0 <= msg_type <= 0xFF:
        raise ProtocolError(f"type {msg_type} is not a byte")
    body = _HEADER.pack(len(payload), msg_type, seq % SEQ_MOD) + bytes(payload)
    return bytes((START,)) + body + _CRC.pack(crc16(body))


@dataclass
class FrameParser:
    """Streaming frame decoder: ``feed(chunk)`` returns the complete valid frames so far.

    Takes arbitrary chunks (split anywhere). Bytes before a start byte are skipped
    (``garbage_bytes``); a length above :data:`MAX_PAYLOAD` (``bad_lengths``) or a CRC
    mismatch (``crc_errors``; a truncated frame followed by more data shows up as one)
    discards only the start byte and the search for the next start byte resumes there
    (``resyncs`` counts every such discard), so a valid frame that follows garbage is still
    decoded. An incomplete frame at the end of a chunk is kept for the next one; when the
    line has gone quiet (the receiver's inter-frame gap, or before the driver sends a new
    request), :meth:`expire` gives up on it: a false start byte whose length claims more bytes
    than ever came would otherwise hold back the frames behind it.
    """

    crc_errors: int = 0
    bad_lengths: int = 0
    garbage_bytes: int = 0
    resyncs: int = 0
    frames: int = 0
    expired: int = 0
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Append ``data`` and return every complete valid frame in it, in order."""
        buf = self._buf
        buf += data
        out: list[Frame] = []
        while buf:
            start = buf.find(START)
            if start < 0:
                self.garbage_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.garbage_bytes += start
                del buf[:start]
            if len(buf) < 2:
                break
            n = buf[1]
            if n > MAX_PAYLOAD:
                self.bad_lengths += 1
                self._resync()
                continue
            total = 1 + _HEADER.size + n + _CRC.size
            if len(buf) < total:
                break
            body = bytes(buf[1:1 + _HEADER.size + n])
            (crc,) = _CRC.unpack_from(buf, total - _CRC.size)
            if crc != crc16(body):
                self.crc_errors += 1
                self._resync()
                continue
            _, msg_type, seq = _HEADER.unpack_from(body)
            out.append(Frame(msg_type, seq, body[_HEADER.size:]))
            self.frames += 1
            del buf[:total]
        return out

    def expire(self) -> list[Frame]:
        """The line went quiet: drop the partial frame's start byte and decode whatever
        complete frames follow it (repeatedly, until nothing is held back)."""
        out: list[Frame] = []
        while self._buf:
            self.expired += 1
            self._resync()
            out += self.feed(b"")
        return out

    def _resync(self) -> None:
        self.resyncs += 1
        self.garbage_bytes += 1
        del self._buf[:1]

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop any partial frame (the counters are kept)."""
        self._buf.clear()


# ------------------------------------------------------------------------------- sequence
def seq_newer(seq: int, last: int) -> bool:
    """Serial-number order (RFC 1982, u16): ``seq`` is after ``last`` iff
    ``0 < (seq - last) mod 65536 < 32768``. Equal (a replay) and older numbers are not."""
    d = (seq - last) % SEQ_MOD
    return 0 < d < SEQ_MOD // 2


@dataclass
class SequenceWindow:
    """The board's SET_TARGETS sequence rule (docs/serial-protocol.md, "Sequence numbers").

    After power-up and after every ENABLE the window is open: the next SET_TARGETS is accepted
    whatever its number. After that a SET_TARGETS is accepted only if its seq is newer than
    the last accepted one (:func:`seq_newer`); a replay (same seq) or an older seq is NAKed
    with STALE_SEQUENCE and changes nothing. Other request types do not touch the window.
    """

    last: int | None = None

    def accept(self, seq: int) -> bool:
        """True (and remember ``seq``) if a SET_TARGETS with ``seq`` may be applied."""
        if self.last is not None and not seq_newer(seq, self.last):
            return False
        self.last = seq % SEQ_MOD
        return True

    def reset(self) -> None:
        self.last = None


# ------------------------------------------------------------------------------- messages
_I32X6 = struct.Struct("<6i")
_STATE = struct.Struct("<6i6iHHI")
_ACK = struct.Struct("<B")
_NAK = struct.Struct("<BB")


def _counts(values: Iterable[int], what: str) -> tuple[int, ...]:
    vals = tuple(int(v) for v in values)
    if len(vals) != AXES:
        raise ProtocolError(f"{what}: {len(vals)} values, expected {AXES}")
    for v in vals:
        if not INT32_MIN <= v <= INT32_MAX:
            raise ProtocolError(f"{what}: {v} does not fit an int32")
    return vals


class Message:
    """Base of the message dataclasses: ``TYPE``, ``payload()``, ``from_payload(bytes)``."""

    TYPE: ClassVar[MsgType]
    SIZE: ClassVar[int] = 0

    def payload(self) -> bytes:
        return b""

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        _expect_len(cls, payload)
        return cls()


def _expect_len(cls: type[Message], payload: bytes) -> None:
    if len(payload) != cls.SIZE:
        raise ProtocolError(f"{cls.TYPE.name}: payload of {len(payload)} bytes, "
                            f"expected {cls.SIZE}")


@dataclass(frozen=True, slots=True)
class SetTargets(Message):
    """Target positions of the six axes (integer counts). Reply: STATE, or NAK."""

    TYPE: ClassVar[MsgType] = MsgType.SET_TARGETS
    SIZE: ClassVar[int] = _I32X6.size
    counts: tuple[int, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "counts", _counts(self.counts, "SET_TARGETS counts"))

    def payload(self) -> bytes:
        return _I32X6.pack(*self.counts)

    @classmethod
    def from_payload(cls, payload: bytes) -> SetTargets:
        _expect_len(cls, payload)
        return cls(_I32X6.unpack(payload))


@dataclass(frozen=True, slots=True)
class ReadState(Message):
    """Ask for the board's state. Reply: STATE."""

    TYPE: ClassVar[MsgType] = MsgType.READ_STATE


@dataclass(frozen=True, slots=True)
class Enable(Message):
    """Enable the axes; clears ESTOP and WATCHDOG latches, opens the sequence window. ACK."""

    TYPE: ClassVar[MsgType] = MsgType.ENABLE


@dataclass(frozen=True, slots=True)
class Disable(Message):
    """Stop the axes (decelerate) and disable them. ACK."""

    TYPE: ClassVar[MsgType] = MsgType.DISABLE


@dataclass(frozen=True, slots=True)
class Home(Message):
    """Run the homing sequence; sets HOMED. ACK (NAK if disabled or ESTOP latched)."""

    TYPE: ClassVar[MsgType] = MsgType.HOME


@dataclass(frozen=True, slots=True)
class Estop(Message):
    """Emergency stop: axes stop at once, ESTOP latches until ENABLE. Always ACKed."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """Keeps the link watchdog fed when there is nothing else to send. ACK."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT


@dataclass(frozen=True, slots=True)
class Ack(Message):
    """Request ``of`` (its type byte) accepted; the frame's seq echoes the request's."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    SIZE: ClassVar[int] = _ACK.size
    of: int

    def payload(self) -> bytes:
        return _ACK.pack(self.of)

    @classmethod
    def from_payload(cls, payload: bytes) -> Ack:
        _expect_len(cls, payload)
        return cls(*_ACK.unpack(payload))


@dataclass(frozen=True, slots=True)
class Nak(Message):
    """Request ``of`` (its type byte) refused with ``code`` (:class:`ErrorCode`)."""

    TYPE: ClassVar[MsgType] = MsgType.NAK
    SIZE: ClassVar[int] = _NAK.size
    of: int
    code: int

    def payload(self) -> bytes:
        return _NAK.pack(self.of, self.code)

    @classmethod
    def from_payload(cls, payload: bytes) -> Nak:
        _expect_len(cls, payload)
        return cls(*_NAK.unpack(payload))

    @property
    def reason(self) -> str:
        try:
            name = ErrorCode(self.code).name
        except ValueError:
            name = f"code {self.code}"
        try:
            of = MsgType(self.of).name
        except ValueError:
            of = f"type 0x{self.of:02x}"
        return f"{of} refused: {name}"


@dataclass(frozen=True, slots=True)
class State(Message):
    """The board's state: positions (counts), velocities (counts/s), flags, last accepted
    SET_TARGETS seq (0 if none) and the board clock (ms since power-up, u32, wraps)."""

    TYPE: ClassVar[MsgType] = MsgType.STATE
    SIZE: ClassVar[int] = _STATE.size
    positions: tuple[int, ...]
    velocities: tuple[int, ...]
    flags: Flags
    last_target_seq: int = 0
    board_time_ms: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions", _counts(self.positions, "STATE positions"))
        object.__setattr__(self, "velocities", _counts(self.velocities, "STATE velocities"))
        object.__setattr__(self, "flags", Flags(int(self.flags) & 0xFFFF))

    def payload(self) -> bytes:
        return _STATE.pack(*self.positions, *self.velocities, int(self.flags),
                           self.last_target_seq % SEQ_MOD, self.board_time_ms & 0xFFFFFFFF)

    @classmethod
    def from_payload(cls, payload: bytes) -> State:
        _expect_len(cls, payload)
        v = _STATE.unpack(payload)
        return cls(v[0:6], v[6:12], Flags(v[12]), v[13], v[14])


_BY_TYPE: dict[int, type[Message]] = {
    c.TYPE: c for c in (SetTargets, ReadState, Enable, Disable, Home, Estop, Heartbeat,
                        Ack, Nak, State)
}


def encode_message(msg: Message, seq: int) -> bytes:
    """The frame carrying ``msg`` with sequence number ``seq`` (taken mod 65536)."""
    return encode_frame(int(msg.TYPE), seq, msg.payload())


def decode_message(frame: Frame) -> Message:
    """The message in a valid frame; ProtocolError (with an :class:`ErrorCode` in
    ``args[1]``) if the type is unknown or the payload size is wrong."""
    cls = _BY_TYPE.get(frame.type)
    if cls is None:
        raise ProtocolError(f"unknown message type 0x{frame.type:02x}", ErrorCode.UNKNOWN_TYPE)
    try:
        return cls.from_payload(frame.payload)
    except ProtocolError as exc:
        raise ProtocolError(str(exc), ErrorCode.BAD_LENGTH) from exc


# ------------------------------------------------------------------------------- scales
DEFAULT_COUNTS_PER_M = 1.0e6                      # 1 µm per count (lead screw + encoder)
DEFAULT_COUNTS_PER_RAD = 4096 * 50 / (2 * math.pi)  # 4096-count encoder, 50:1 gearbox


@dataclass(frozen=True)
class Scales:
    """Encoder counts per unit of each axis: ``counts_per_m`` for beta_1..3 (counts/m),
    ``counts_per_rad`` for alpha_1..3 (counts/rad). Positive and finite; a negative sign of
    an axis direction is wiring, give it here as a negative scale (allowed, non-zero)."""

    counts_per_m: tuple[float, float, float] = (DEFAULT_COUNTS_PER_M,) * 3
    counts_per_rad: tuple[float, float, float] = (DEFAULT_COUNTS_PER_RAD,) * 3

    def __post_init__(self) -> None:
        for name in ("counts_per_m", "counts_per_rad"):
            raw = getattr(self, name)
            vals = (raw,) * 3 if isinstance(raw, int | float) else tuple(raw)
            if len(vals) != 3 or not all(
                isinstance(v, int | float) and not isinstance(v, bool)
                and math.isfinite(v) and v != 0 for v in vals
            ):
                raise ValueError(f"Scales.{name} must be 3 finite non-zero numbers "
                                 f"(counts per unit), got {raw!r}")
            object.__setattr__(self, name, tuple(float(v) for v in vals))

    @property
    def per_unit(self) -> np.ndarray:
        """Counts per SI unit of each axis, shape (6,): counts/m then counts/rad."""
        return np.array(self.counts_per_m + self.counts_per_rad)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scales:
        """From ``{"counts_per_m": x or [x1, x2, x3], "counts_per_rad": ...}`` (missing keys
        take the defaults); other keys are an error that lists the valid ones."""
        valid = ("counts_per_m", "counts_per_rad")
        bad = sorted(set(d) - set(valid))
        if bad:
            raise ValueError(f"unknown scale key(s) {bad}; valid: {', '.join(valid)}")
        return cls(**{k: d[k] for k in valid if k in d})

    def to_counts(self, q: Sequence[float] | np.ndarray) -> tuple[int, ...]:
        """q (m, rad; shape (6,)) -> nearest integer counts. ProtocolError if not finite or
        outside int32."""
        q = np.asarray(q, dtype=float)
        if q.shape != (AXES,) or not np.all(np.isfinite(q)):
            raise ProtocolError(f"q must be 6 finite numbers (m, rad), got {q!r}")
        c = np.rint(q * self.per_unit)
        return _counts((int(v) for v in c), "counts")

    def to_q(self, counts: Sequence[int] | np.ndarray) -> np.ndarray:
        """Counts (or counts/s) -> SI (m, rad; or m/s, rad/s), shape (6,)."""
        return np.asarray(counts, dtype=float) / self.per_unit
