"""Versioned, validated messages of the bus, and their wire encoding.

Wire format of every payload::

    b"CTR" | format byte (1) | u32 little-endian header length | JSON header | array bytes

The JSON header carries ``schema`` (message type), ``v`` (its version), the scalar ``fields``
(the base's ``seq``, ``stamp``, ``mono``, ``host``, ``run_id``, ``source`` among them) and a
table of ``arrays`` (name, dtype, shape, offset); the arrays follow as raw little-endian
bytes. Small control messages stay readable in a packet dump, and the 234-row solve batches
of the controller travel without text conversion (sizes and costs: docs/benchmarks.md,
"Messages").

Decoding validates everything: magic, format, schema and version, required fields and their
types, array dtypes and shapes, finiteness. A bad payload raises :class:`MessageError` with the
reason; consumers log it and carry on.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar

import numpy as np

from ctr_common.runtime.states import ControllerState, DriverState

__all__ = [
    "CameraCentreline",
    "CameraDetection",
    "CameraInfo",
    "ClockTick",
    "ControllerStatus",
    "DriverReset",
    "DriverStatus",
    "JointCommand",
    "JointState",
    "Message",
    "MessageError",
    "PlantTruth",
    "PoseReached",
    "RunControl",
    "SolveReply",
    "SolveRequest",
    "TipMeasurement",
    "TipUnavailable",
    "decode",
    "encode",
]

MAGIC = b"CTR"
FORMAT = 3  # 2: run_id and source in every message; 3: mono and host
_HDR = struct.Struct("<3sBI")
_DTYPES = {"f8": np.dtype("<f8"), "i8": np.dtype("<i8"), "b1": np.dtype("bool")}
MAX_PAYLOAD = 64 * 1024 * 1024


class MessageError(ValueError):
    """A payload that is not a valid message; the text says why."""


@dataclass
class Message:
    """Base of all messages: the sender's sequence number and timestamp (``stamp``: s, wall
    clock, for the record), the sender's monotonic clock when it sent the message (``mono``, s)
    and the host whose monotonic clock that is (``host``, its boot id: a receiver on the same
    host knows how long the message has been on its way, whatever the wall clock does), the
    run it belongs to (``run_id``, the launcher's id of the run) and the sender (``source``, an
    id the sending process draws once at start). A receiver that guards its inputs
    (:class:`ctr_common.runtime.bus.SenderGuard`) refuses messages of another run, a second
    source, and sequence numbers that do not increase (replays)."""

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[dict[str, tuple[str, int]]] = {}  # name -> (dtype, ndim)
    FINITE: ClassVar[bool] = True  # reject NaN / inf in float arrays and fields

    seq: int = 0
    stamp: float = 0.0
    mono: float = 0.0
    host: str = ""
    run_id: str = ""
    source: str = ""

    def validate(self) -> None:
        """Type-specific checks beyond types and shapes (raise MessageError)."""


_SPECS: dict[type, list[tuple[str, str]]] = {}


def _spec(cls) -> list[tuple[str, str]]:
    """(field name, type name) of a message class, computed once."""
    spec = _SPECS.get(cls)
    if spec is None:
        spec = [(f.name, f.type if isinstance(f.type, str)
                 else getattr(f.type, "__name__", str(f.type))) for f in fields(cls)]
        _SPECS[cls] = spec
    return spec


def _field_names(cls) -> list[str]:
    return [name for name, _ in _spec(cls)]


def encode(msg: Message) -> bytes:
    """Serialise a message (validated first)."""
    _check(msg)
    header: dict[str, Any] = {"schema": msg.SCHEMA, "v": msg.VERSION, "fields": {},
                              "arrays": []}
    chunks: list[bytes] = []
    offset = 0
    for name in _field_names(type(msg)):
        value = getattr(msg, name)
        if name in msg.ARRAYS:
            code, _ndim = msg.ARRAYS[name]
            a = np.ascontiguousarray(value, dtype=_DTYPES[code])
            b = a.tobytes()
            header["arrays"].append([name, code, list(a.shape), offset])
            chunks.append(b)
            offset += len(b)
        else:
            header["fields"][name] = value
    head = json.dumps(header, separators=(",", ":")).encode()  # NaN only where FINITE=False
    return _HDR.pack(MAGIC, FORMAT, len(head)) + head + b"".join(chunks)


_REGISTRY: dict[str, type[Message]] = {}


def register(cls: type[Message]) -> type[Message]:
    _REGISTRY[cls.SCHEMA] = cls
    return cls


def decode(payload: bytes | bytearray | memoryview, expect: type[Message] | None = None
           ) -> Message:
    """Parse and validate a payload; ``expect`` the type the key carries."""
    buf = bytes(payload)
    if len(buf) < _HDR.size:
        raise MessageError(f"payload of {len(buf)} bytes is shorter than the header")
    if len(buf) > MAX_PAYLOAD:
        raise MessageError(f"payload of {len(buf)} bytes exceeds {MAX_PAYLOAD}")
    magic, fmt, hlen = _HDR.unpack_from(buf)
    if magic != MAGIC:
        raise MessageError(f"bad magic {magic!r} (not a ctr message)")
    if fmt != FORMAT:
        raise MessageError(f"wire format {fmt} not supported (this build reads {FORMAT})")
    if _HDR.size + hlen > len(buf):
        raise MessageError("header length runs past the payload")
    try:
        header = json.loads(buf[_HDR.size:_HDR.size + hlen])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MessageError(f"header is not JSON: {exc}") from exc
    if not isinstance(header, dict):
        raise MessageError("header is not an object")
    schema = header.get("schema")
    cls = _REGISTRY.get(schema) if isinstance(schema, str) else None
    if cls is None:
        raise MessageError(f"unknown schema {schema!r}")
    if expect is not None and cls is not expect:
        raise MessageError(f"expected {expect.SCHEMA!r}, got {schema!r}")
    if header.get("v") != cls.VERSION:
        raise MessageError(f"{schema} version {header.get('v')!r} not supported "
                           f"(this build speaks version {cls.VERSION})")
    body = buf[_HDR.size + hlen:]
    values: dict[str, Any] = {}
    flds = header.get("fields")
    arrs = header.get("arrays")
    if not isinstance(flds, dict) or not isinstance(arrs, list):
        raise MessageError("header lacks 'fields' or 'arrays'")
    names = set(_field_names(cls))
    for k, v in flds.items():
        if k not in names or k in cls.ARRAYS:
            raise MessageError(f"{schema}: unexpected field {k!r}")
        values[k] = v
    for entry in arrs:
        try:
            name, code, shape, off = entry
            dt = _DTYPES[code]
            shape = tuple(int(s) for s in shape)
            count = int(np.prod(shape)) if shape else 1
            off = int(off)
        except (ValueError, TypeError, KeyError) as exc:
            raise MessageError(f"{schema}: malformed array entry {entry!r}") from exc
        if name not in cls.ARRAYS:
            raise MessageError(f"{schema}: unexpected array {name!r}")
        if cls.ARRAYS[name][0] != code:
            raise MessageError(f"{schema}: array {name!r} has dtype {code}, "
                               f"expected {cls.ARRAYS[name][0]}")
        if off < 0 or any(s < 0 for s in shape) or off + count * dt.itemsize > len(body):
            raise MessageError(f"{schema}: array {name!r} runs past the payload")
        # a writable copy: read-only arrays would type differently in compiled code
        values[name] = np.frombuffer(body, dtype=dt, count=count, offset=off).reshape(shape).copy()
    missing = [n for n in names if n not in values]  # a sender always sends every field
    if missing:
        raise MessageError(f"{schema}: missing {', '.join(sorted(missing))}")
    try:
        msg = cls(**values)
    except TypeError as exc:
        raise MessageError(f"{schema}: {exc}") from exc
    _check(msg)
    return msg


def _check(msg: Message) -> None:
    cls = type(msg)
    where = cls.SCHEMA
    arrays = cls.ARRAYS
    for name, t in _spec(cls):
        v = getattr(msg, name)
        if name in arrays:
            code, ndim = arrays[name]
            a = np.asarray(v)
            if a.ndim != ndim:
                raise MessageError(f"{where}: {name} must have {ndim} dimensions, "
                                   f"got shape {a.shape}")
            if code == "f8":
                if not np.issubdtype(a.dtype, np.number):
                    raise MessageError(f"{where}: {name} must be numeric")
                if cls.FINITE and a.size and not np.isfinite(a).all():
                    raise MessageError(f"{where}: {name} has non-finite values")
            if a.dtype != _DTYPES[code]:
                a = a.astype(_DTYPES[code])
            setattr(msg, name, a)
            continue
        if t == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise MessageError(f"{where}: {name} must be an integer, got {v!r}")
        elif t == "float":
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise MessageError(f"{where}: {name} must be a number, got {v!r}")
            if cls.FINITE and not math.isfinite(v):
                raise MessageError(f"{where}: {name} is not finite")
            setattr(msg, name, float(v))
        elif t == "str":
            if not isinstance(v, str):
                raise MessageError(f"{where}: {name} must be a string, got {v!r}")
        elif t == "bool":
            if not isinstance(v, bool):
                raise MessageError(f"{where}: {name} must be true/false, got {v!r}")
        elif t == "list[str]" and (not isinstance(v, list)
                                   or not all(isinstance(x, str) for x in v)):
            raise MessageError(f"{where}: {name} must be a list of strings")
    if msg.seq < 0:
        raise MessageError(f"{where}: seq must be >= 0")
    msg.validate()


def _check_state(msg: Message, states: type[StrEnum]) -> None:
    if msg.state not in states.__members__:
        raise MessageError(f"{msg.SCHEMA}: state {msg.state!r} is not one of "
                           f"{', '.join(states.__members__)}")


# ---------------------------------------------------------------------------- types
@dataclass
class _Joints(Message):
    """Joint values q = [beta (m), alpha (rad)] of tick ``tick`` (base of the joint types)."""

    ARRAYS: ClassVar[dict] = {"q": ("f8", 1)}
    q: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tick: int = 0
    t_sim: float = 0.0

    def validate(self) -> None:
        if self.q.shape[0] % 2 or not 2 <= self.q.shape[0] <= 6:
            raise MessageError(f"{self.SCHEMA}: q must hold 2n values (n = 1..3), got "
                               f"{self.q.shape[0]}")


@register
@dataclass
class JointCommand(_Joints):
    """``joints/servo_jp``: joint set-point for tick ``tick``.

    ``meas_stamp``: when the measurement this command acts on was published (wall clock, s;
    0 if none); ``held_ms``: how long the controller held that measurement on purpose (waiting
    for its tick or for the step before to finish, and computing). A receiver's
    ``now - meas_stamp - held_ms`` is the messaging latency of the loop: measurement transport
    + the controller's overhead + command transport.
    """

    SCHEMA: ClassVar[str] = "ctr.joint_command"
    VERSION: ClassVar[int] = 2  # 2: meas_stamp, held_ms
    meas_stamp: float = 0.0
    held_ms: float = 0.0


@register
@dataclass
class JointState(_Joints):
    """``joints/measured_js``: where the axes are (m, rad), and the driver's state.

    ``setpoint``: where the driver is moving them (the last command as it accepted it, or the
    hold position; same layout as ``q``); ``cmd_tick``: the tick of that command (-1: none).
    A controller integrates its next command from the set-point, not from ``q``, which lags it
    while the axes move.
    """

    SCHEMA: ClassVar[str] = "ctr.joint_state"
    VERSION: ClassVar[int] = 2  # 2: setpoint, cmd_tick
    ARRAYS: ClassVar[dict] = {"q": ("f8", 1), "setpoint": ("f8", 1)}
    setpoint: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cmd_tick: int = -1
    state: str = DriverState.ENABLED

    def validate(self) -> None:
        super().validate()
        _check_state(self, DriverState)
        if self.setpoint.shape != self.q.shape:
            raise MessageError(f"{self.SCHEMA}: setpoint must have the shape of q "
                               f"{self.q.shape}, got {self.setpoint.shape}")


@register
@dataclass
class TipMeasurement(Message):
    """``tip/measured_cp``: measured tip (m, world frame) at ``capture_time`` (s), and the
    sensor that measured it ("ideal", or "cameras (paired | interpolated ...)")."""

    SCHEMA: ClassVar[str] = "ctr.tip_measurement"
    ARRAYS: ClassVar[dict] = {"tip": ("f8", 1)}
    tip: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tick: int = 0
    capture_time: float = 0.0
    quality: float = 1.0
    sensor: str = "ideal"  # (``source`` is the sender's id, Message)

    def validate(self) -> None:
        if self.tip.shape != (3,):
            raise MessageError(f"{self.SCHEMA}: tip must have 3 values, got {self.tip.shape}")


@register
@dataclass
class PlantTruth(Message):
    """``plant/truth``: the simulated robot's true state (world frame, m; ``force``: the tip
    force at equilibrium, N, springs included)."""

    SCHEMA: ClassVar[str] = "ctr.plant_truth"
    VERSION: ClassVar[int] = 2  # 2: force
    ARRAYS: ClassVar[dict] = {"tip": ("f8", 1), "q": ("f8", 1), "backbone": ("f8", 2),
                              "tube_ends": ("i8", 1), "force": ("f8", 1)}
    tip: np.ndarray = field(default_factory=lambda: np.zeros(3))
    q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    backbone: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tube_ends: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tick: int = 0
    t_sim: float = 0.0
    margin: float = 1.0
    snapped: bool = False
    tip_jump_m: float = 0.0
    fault: str = ""
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def validate(self) -> None:
        if (self.tip.shape != (3,) or self.force.shape != (3,)
                or (self.backbone.size and self.backbone.shape[1] != 3)):
            raise MessageError(f"{self.SCHEMA}: tip and force must be (3,), backbone (N, 3)")


@register
@dataclass
class ControllerStatus(Message):
    """``status/controller``: what the last step did and why a command was limited.

    ``state``: a :class:`ControllerState`; ``limited``: one human-readable reason per limit
    applied to the command, and ``limit_kinds`` the kind of each
    (the control layer's ``limits.LimitKind`` values: ``joint_limit``, ``speed``, ...).
    """

    SCHEMA: ClassVar[str] = "ctr.controller_status"
    # 2: due_stamp, lateness_ms; 3: limit_kinds, states enumerated; 4: isotropy_mm, isotropy_ume;
    # 5: robust_margin
    VERSION: ClassVar[int] = 5
    FINITE: ClassVar[bool] = False
    ARRAYS: ClassVar[dict] = {"x_desired": ("f8", 1), "x_measured": ("f8", 1),
                              "mu": ("f8", 2)}
    x_desired: np.ndarray = field(default_factory=lambda: np.zeros(3))
    x_measured: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mu: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    tick: int = 0
    t_sim: float = 0.0
    state: str = ControllerState.ENABLED
    error_m: float = 0.0
    isotropy: float = 0.0             # of J in SI units
    isotropy_mm: float = 0.0          # of J with lengths in mm
    isotropy_ume: float = 0.0         # of C^T Jc
    cost: float = 0.0
    margin: float = 0.0               # the controller's model's stability margin
    robust_margin: float = math.nan   # the least over it and the plausible plants (NaN: none)
    step_ms: float = 0.0
    meas_tick: int = 0                # the plant tick of the measurement used
    deadline_missed: bool = False     # no command, or published more than T after due_stamp
    due_stamp: float = 0.0            # wall clock (s) when this tick was due
    lateness_ms: float = 0.0          # command published - due (ms); NaN if none was sent
    limited: list[str] = field(default_factory=list)
    limit_kinds: list[str] = field(default_factory=list)
    reason: str = ""

    def validate(self) -> None:
        _check_state(self, ControllerState)
        if len(self.limit_kinds) != len(self.limited):
            raise MessageError(f"{self.SCHEMA}: {len(self.limited)} limits but "
                               f"{len(self.limit_kinds)} limit kinds")

    @classmethod
    def without_step(cls, state: ControllerState, reason: str, *, tick: int, t_sim: float,
                     x_measured: np.ndarray | None = None, meas_tick: int = -1,
                     deadline_missed: bool = False, due_stamp: float = 0.0
                     ) -> ControllerStatus:
        """A status for a tick on which no control step ran (held, stopped, done)."""
        nan3 = np.full(3, np.nan)
        return cls(x_desired=nan3, x_measured=nan3 if x_measured is None else x_measured,
                   mu=np.full((3, 3), np.nan), tick=tick, t_sim=t_sim, state=state,
                   error_m=math.nan, isotropy=math.nan, isotropy_mm=math.nan,
                   isotropy_ume=math.nan, cost=math.nan, margin=math.nan,
                   step_ms=0.0, meas_tick=meas_tick, deadline_missed=deadline_missed,
                   due_stamp=due_stamp, lateness_ms=math.nan, reason=reason)


@register
@dataclass
class DriverStatus(Message):
    """``status/motor_driver``: DISABLED / ENABLED / FAULT and why a command was changed."""

    SCHEMA: ClassVar[str] = "ctr.driver_status"
    state: str = DriverState.ENABLED
    reason: str = ""
    last_command_age_s: float = 0.0
    last_command_s: float = -1.0      # driver's own clock (s since it started)
    hold_since_s: float = -1.0        # same clock; -1 when not holding
    limited: list[str] = field(default_factory=list)
    rejected: int = 0

    def validate(self) -> None:
        _check_state(self, DriverState)


@register
@dataclass
class ClockTick(Message):
    """``clock``: simulated time of tick k (lockstep) or wall time (realtime)."""

    SCHEMA: ClassVar[str] = "ctr.clock"
    tick: int = 0
    t_sim: float = 0.0


@register
@dataclass
class RunControl(Message):
    """``run/control``: the launcher starts and stops a run."""

    SCHEMA: ClassVar[str] = "ctr.run_control"
    command: str = "start"
    mode: str = "lockstep"
    run_dir: str = ""
    recording_id: str = ""

    def validate(self) -> None:
        if self.command not in ("start", "stop"):
            raise MessageError(f"{self.SCHEMA}: command {self.command!r} is not start/stop")


@register
@dataclass
class DriverReset(Message):
    """``driver/reset``: clear the motor driver's latched FAULT (``ctr driver reset``, or the
    launcher). ``by`` names who asked, for the driver's log."""

    SCHEMA: ClassVar[str] = "ctr.driver_reset"
    by: str = ""


#: what a SolveRequest asks of a worker
SOLVE_WANTS: tuple[str, ...] = ("tips", "sensitivities")


@register
@dataclass
class SolveRequest(Message):
    """``model/<worker>/solve`` query: the rows Q (B, 2n), F (B, 3) near a guess, solved for
    their tips (``want = "tips"``: central differences) or for their tips, J and C
    (``"sensitivities"``: docs/model.md §4.2)."""

    SCHEMA: ClassVar[str] = "ctr.solve_request"
    VERSION: ClassVar[int] = 2  # 2: want
    ARRAYS: ClassVar[dict] = {"Q": ("f8", 2), "F": ("f8", 2), "z": ("f8", 1),
                              "guess_q": ("f8", 1), "guess_force": ("f8", 1),
                              "B": ("f8", 2), "grid": ("i8", 1), "starts": ("f8", 2)}
    Q: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    F: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    z: np.ndarray = field(default_factory=lambda: np.zeros(5))
    guess_q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    guess_force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    B: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    grid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    starts: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    request_id: str = ""
    want: str = "tips"

    def validate(self) -> None:
        if self.want not in SOLVE_WANTS:
            raise MessageError(f"{self.SCHEMA}: want {self.want!r} is not one of "
                               f"{list(SOLVE_WANTS)}")
        b = self.Q.shape[0]
        if self.F.shape != (b, 3):
            raise MessageError(f"{self.SCHEMA}: F must be ({b}, 3), got {self.F.shape}")
        if self.starts.size and self.starts.shape[0] != b:
            raise MessageError(f"{self.SCHEMA}: starts must have {b} rows")


@register
@dataclass
class SolveReply(Message):
    """Reply to a SolveRequest: tips (B, 3) m, ok (B,), unknowns (B, n+2), and for
    ``want = "sensitivities"`` J (B, 3, 2n) and C (B, 3, 3) m/N (empty otherwise)."""

    SCHEMA: ClassVar[str] = "ctr.solve_reply"
    VERSION: ClassVar[int] = 2  # 2: J, C
    FINITE: ClassVar[bool] = False  # a failed row carries NaN, flagged by ok
    ARRAYS: ClassVar[dict] = {"tips": ("f8", 2), "ok": ("b1", 1), "Z": ("f8", 2),
                              "J": ("f8", 3), "C": ("f8", 3)}
    tips: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ok: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    Z: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    J: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 6)))
    C: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    request_id: str = ""
    worker: str = ""
    compute_ms: float = 0.0

    def validate(self) -> None:
        b = self.tips.shape[0]
        if self.ok.shape != (b,) or self.Z.shape[0] != b:
            raise MessageError(f"{self.SCHEMA}: tips, ok and Z must have the same rows")
        finite = np.isfinite(self.tips).all(axis=1) & np.isfinite(self.Z).all(axis=1)
        if self.J.shape[0] or self.C.shape[0]:
            if self.J.shape[:2] != (b, 3) or self.C.shape != (b, 3, 3):
                raise MessageError(f"{self.SCHEMA}: J must be ({b}, 3, 2n) and C ({b}, 3, 3), "
                                   f"got {self.J.shape} and {self.C.shape}")
            finite &= np.isfinite(self.J).all(axis=(1, 2)) & np.isfinite(self.C).all(axis=(1, 2))
        bad = self.ok & ~finite
        if bad.any():
            raise MessageError(f"{self.SCHEMA}: {int(bad.sum())} row(s) flagged ok carry "
                               "non-finite values")
        if not math.isfinite(self.compute_ms):
            raise MessageError(f"{self.SCHEMA}: compute_ms is not finite")


@register
@dataclass
class CameraDetection(Message):
    """``camera/<id>/detection``: the marker in one frame (pixels), or why there is none."""

    SCHEMA: ClassVar[str] = "ctr.camera_detection"
    FINITE: ClassVar[bool] = False  # no centroid (NaN) unless status is OK
    ARRAYS: ClassVar[dict] = {"centroid_px": ("f8", 1)}
    centroid_px: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    camera_id: str = "0"
    tick: int = 0
    frame: int = 0
    capture_time: float = 0.0
    status: str = "OK"
    area_px: float = 0.0
    confidence: float = 0.0
    reason: str = ""

    def validate(self) -> None:
        if self.centroid_px.shape != (2,):
            raise MessageError(f"{self.SCHEMA}: centroid_px must have 2 values")
        if self.status == "OK" and not np.isfinite(self.centroid_px).all():
            raise MessageError(f"{self.SCHEMA}: status OK with a non-finite centroid")
        if not math.isfinite(self.capture_time):
            raise MessageError(f"{self.SCHEMA}: capture_time is not finite")


@register
@dataclass
class CameraInfo(Message):
    """``camera/<id>/info``: the camera's calibrated model (JSON of CameraModel.to_dict)."""

    SCHEMA: ClassVar[str] = "ctr.camera_info"
    camera_id: str = "0"
    model_json: str = "{}"
    calibration: str = ""


@register
@dataclass
class TipUnavailable(Message):
    """``tip/unavailable``: no tip for this tick, and why (lockstep: the controller holds)."""

    SCHEMA: ClassVar[str] = "ctr.tip_unavailable"
    tick: int = 0
    capture_time: float = 0.0
    reason: str = ""


@register
@dataclass
class PoseReached(Message):
    """``calibration/pose``: the controller holds pose ``pose`` (``q``, as commanded) from
    control tick ``tick`` to ``until_tick``; ``q_measured`` is what the driver read at
    ``tick``. ``reached`` is False (with ``reason``) when the measured joints are not at the
    pose: its shape must not be taken."""

    SCHEMA: ClassVar[str] = "ctr.pose_reached"
    ARRAYS: ClassVar[dict] = {"q": ("f8", 1), "q_measured": ("f8", 1)}
    q: np.ndarray = field(default_factory=lambda: np.zeros(6))
    q_measured: np.ndarray = field(default_factory=lambda: np.zeros(6))
    pose: int = 0
    tick: int = 0
    until_tick: int = 0
    t_sim: float = 0.0
    reached: bool = True
    reason: str = ""

    def validate(self) -> None:
        if self.q.shape != self.q_measured.shape or self.q.size % 2:
            raise MessageError(f"{self.SCHEMA}: q and q_measured must be the same (2n,)")
        if not (self.pose >= 0 and 0 <= self.tick <= self.until_tick):
            raise MessageError(f"{self.SCHEMA}: needs pose >= 0 and 0 <= tick <= until_tick")


@register
@dataclass
class CameraCentreline(Message):
    """``camera/<id>/centreline``: the robot's centreline in one frame taken while pose
    ``pose`` was held, ordered from the entry point (distorted pixels, (M, 2)), and the tip
    marker's centre (NaN when not seen); ``status`` is ``OK`` or says why there is none
    (``reason``)."""

    SCHEMA: ClassVar[str] = "ctr.camera_centreline"
    FINITE: ClassVar[bool] = False  # no marker: NaN
    ARRAYS: ClassVar[dict] = {"line_px": ("f8", 2), "marker_px": ("f8", 1)}
    line_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    marker_px: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    camera_id: str = "0"
    pose: int = 0
    tick: int = 0
    frame: int = 0
    capture_time: float = 0.0
    status: str = "OK"
    reason: str = ""

    def validate(self) -> None:
        if self.line_px.ndim != 2 or (self.line_px.size and self.line_px.shape[1] != 2):
            raise MessageError(f"{self.SCHEMA}: line_px must be (M, 2)")
        if not np.isfinite(self.line_px).all():
            raise MessageError(f"{self.SCHEMA}: line_px is not finite")
        if self.marker_px.shape != (2,) or np.isinf(self.marker_px).any():
            raise MessageError(f"{self.SCHEMA}: marker_px must be 2 finite values or NaN")
        if self.status == "OK" and len(self.line_px) < 2:
            raise MessageError(f"{self.SCHEMA}: status OK with fewer than 2 line points")
