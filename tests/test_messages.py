"""Wire messages: round trip of every type, and clear rejection of every kind of bad payload."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from ctr_common.runtime import messages as m

SAMPLES = [
    m.JointCommand(q=np.array([-0.2, -0.1, -0.05, 1.0, 2.0, 3.0]), tick=3, t_sim=0.15),
    m.JointState(q=np.array([-0.2, -0.1, -0.05, 1.0, 2.0, 3.0]), tick=-1, state="FAULT",
                 setpoint=np.array([-0.2, -0.1, -0.05, 1.0, 2.0, 3.1]), cmd_tick=7),
    m.TipMeasurement(tip=np.array([0.07, 0.0, 0.1]), tick=2, capture_time=0.1, quality=0.9),
    m.PlantTruth(tip=np.ones(3), q=np.zeros(6), backbone=np.random.default_rng(0).random((40, 3)),
                 tube_ends=np.array([40, 30, 20]), tick=1, snapped=True, tip_jump_m=0.01),
    m.ControllerStatus(x_desired=np.ones(3), x_measured=np.full(3, np.nan), mu=np.eye(3),
                       limited=["beta_1 clamped"], limit_kinds=["joint_limit"], reason="x",
                       error_m=float("nan")),
    m.DriverStatus(state="FAULT", reason="watchdog", limited=["a", "b"], rejected=3),
    m.ClockTick(tick=7, t_sim=0.35),
    m.RunControl(command="stop", mode="realtime"),
    m.SolveRequest(Q=np.zeros((13, 6)), F=np.zeros((13, 3)), B=np.eye(5),
                   grid=np.arange(5), starts=np.ones((13, 5)), request_id="r"),
    m.SolveReply(tips=np.zeros((4, 3)), ok=np.array([True, False, True, True]),
                 Z=np.zeros((4, 5)), worker="w0", compute_ms=1.5),
    m.SolveRequest(Q=np.zeros((6, 6)), F=np.zeros((6, 3)), want="sensitivities"),
    m.SolveReply(tips=np.zeros((2, 3)), ok=np.array([True, False]), Z=np.zeros((2, 5)),
                 J=np.ones((2, 3, 6)), C=np.stack([np.eye(3), np.full((3, 3), np.nan)])),
    m.PoseReached(q=np.arange(6.0), q_measured=np.arange(6.0) + 1e-5, pose=3, tick=40,
                  until_tick=49, t_sim=2.0, reached=False, reason="off by 1 mm"),
    m.CameraCentreline(line_px=np.random.default_rng(1).random((17, 2)) * 1000,
                       marker_px=np.array([512.0, 300.5]), camera_id="1", pose=3, tick=41),
    m.CameraCentreline(status="NO_BACKGROUND", reason="a device camera"),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    msg.seq, msg.stamp = 42, 1234.5
    back = m.decode(m.encode(msg))
    assert type(back) is type(msg)
    for name, value in vars(msg).items():
        got = getattr(back, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got, value)
            assert got.flags.writeable
        elif isinstance(value, float) and np.isnan(value):
            assert np.isnan(got)
        else:
            assert got == value, name


def _header_of(payload: bytes) -> tuple[dict, bytes]:
    _, _, hlen = struct.unpack_from("<3sBI", payload)
    return json.loads(payload[8:8 + hlen]), payload[8 + hlen:]


def _with_header(payload: bytes, header: dict) -> bytes:
    _, body = _header_of(payload)
    head = json.dumps(header).encode()
    return struct.pack("<3sBI", b"CTR", m.FORMAT, len(head)) + head + body


GOOD = m.encode(m.JointCommand(q=np.zeros(6)))


@pytest.mark.parametrize(("payload", "why"), [
    (b"", "shorter than the header"),
    (b"XYZ\x01\x00\x00\x00\x00", "bad magic"),
    (b"CTR\x07\x00\x00\x00\x00", "wire format 7"),
    (GOOD[:12], "runs past the payload"),
    (_with_header(GOOD, {**_header_of(GOOD)[0], "v": 1}), "version 1 not supported"),
    (_with_header(GOOD, {**_header_of(GOOD)[0], "schema": "ctr.nope"}), "unknown schema"),
    (_with_header(GOOD, {**_header_of(GOOD)[0], "fields": {
        **_header_of(GOOD)[0]["fields"], "tick": "3"}}), "must be an integer"),
    (_with_header(GOOD, {**_header_of(GOOD)[0], "fields": {
        k: v for k, v in _header_of(GOOD)[0]["fields"].items() if k != "t_sim"}}),
     "missing t_sim"),
    (GOOD[:-8], "runs past the payload"),
    (m.encode(m.JointCommand(q=np.zeros(6))).replace(np.zeros(6).tobytes(),
                                                     np.full(6, np.nan).tobytes()),
     "non-finite"),
    (m.encode(m.JointCommand(q=np.zeros(6))).replace(b'"f8"', b'"i8"'), "dtype i8"),
])
def test_bad_payloads_are_rejected_with_the_reason(payload, why):
    with pytest.raises(m.MessageError, match=why):
        m.decode(payload)


def test_wrong_type_for_the_key_and_invalid_values():
    with pytest.raises(m.MessageError, match=r"expected 'ctr\.tip_measurement'"):
        m.decode(GOOD, m.TipMeasurement)
    with pytest.raises(m.MessageError, match="q must hold 2n values"):
        m.encode(m.JointCommand(q=np.zeros(5)))
    with pytest.raises(m.MessageError, match="setpoint must have the shape of q"):
        m.encode(m.JointState(q=np.zeros(6), setpoint=np.zeros(4)))
    with pytest.raises(m.MessageError, match="is not one of DISABLED, ENABLED, FAULT"):
        m.encode(m.DriverStatus(state="ON"))
    with pytest.raises(m.MessageError, match="F must be"):
        m.encode(m.SolveRequest(Q=np.zeros((3, 6)), F=np.zeros((2, 3))))
    with pytest.raises(m.MessageError, match="want 'jacobian' is not one of"):
        m.encode(m.SolveRequest(want="jacobian"))
    with pytest.raises(m.MessageError, match=r"J must be \(2, 3, 2n\)"):
        m.encode(m.SolveReply(tips=np.zeros((2, 3)), ok=np.ones(2, bool), Z=np.zeros((2, 5)),
                              J=np.zeros((1, 3, 6)), C=np.zeros((2, 3, 3))))
    with pytest.raises(m.MessageError, match="until_tick"):
        m.encode(m.PoseReached(tick=5, until_tick=4))
    with pytest.raises(m.MessageError, match="line_px is not finite"):
        m.encode(m.CameraCentreline(line_px=np.array([[1.0, np.nan], [2.0, 3.0]])))
    with pytest.raises(m.MessageError, match="fewer than 2 line points"):
        m.encode(m.CameraCentreline(line_px=np.zeros((1, 2))))
    # a row flagged ok whose J is not finite is refused (a worker with a broken model)
    with pytest.raises(m.MessageError, match="flagged ok carry non-finite"):
        m.encode(m.SolveReply(tips=np.zeros((1, 3)), ok=np.ones(1, bool), Z=np.zeros((1, 5)),
                              J=np.full((1, 3, 6), np.nan), C=np.zeros((1, 3, 3))))


def test_binary_arrays_beat_json_for_a_solve_batch():
    rng = np.random.default_rng(1)  # realistic values: full-precision floats
    req = m.SolveRequest(Q=rng.random((234, 6)), F=rng.random((234, 3)),
                         starts=rng.random((234, 5)))
    as_json = json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v)
                          for k, v in vars(req).items()})
    assert len(m.encode(req)) < 0.5 * len(as_json)
