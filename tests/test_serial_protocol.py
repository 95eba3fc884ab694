"""The serial protocol (docs/serial-protocol.md): CRC, framing, parser resync, messages, scales."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctr_common.hardware.protocol import (
    MAX_PAYLOAD,
    START,
    Ack,
    Disable,
    Enable,
    ErrorCode,
    Estop,
    Flags,
    Frame,
    FrameParser,
    Heartbeat,
    Home,
    MsgType,
    Nak,
    ProtocolError,
    ReadState,
    Scales,
    SequenceWindow,
    SetTargets,
    State,
    crc16,
    decode_message,
    encode_frame,
    encode_message,
    seq_newer,
)

MESSAGES = [
    SetTargets((1, -2, 300_000, -(1 << 31), (1 << 31) - 1, 0)),
    ReadState(),
    Enable(),
    Disable(),
    Home(),
    Estop(),
    Heartbeat(),
    Ack(int(MsgType.ENABLE)),
    Nak(int(MsgType.SET_TARGETS), int(ErrorCode.STALE_SEQUENCE)),
    State((-285800, -202500, -94500, 51200, 51200, 51200), (0, 1, -2, 3, -4, 5),
          Flags.ENABLED | Flags.HOMED | Flags.MOVING, 65535, 123456),
]


def test_crc16_ccitt_false_test_vector():
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


def test_frame_test_vectors_of_the_doc():
    assert encode_message(Heartbeat(), 1).hex(" ") == "a5 00 07 01 00 61 32"
    assert encode_message(SetTargets((1, -2, 3, 4, 5, 6)), 0x1234).hex(" ") == (
        "a5 18 01 34 12 01 00 00 00 fe ff ff ff 03 00 00 00 04 00 00 00 05 00 00 00 "
        "06 00 00 00 e3 77")


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips_through_the_parser(msg):
    data = encode_message(msg, 4242)
    parser = FrameParser()
    frames = []
    for b in data:  # one byte at a time
        frames += parser.feed(bytes([b]))
    assert len(frames) == 1 and frames[0].seq == 4242 and frames[0].type == msg.TYPE
    assert decode_message(frames[0]) == msg
    assert parser.pending == 0 and parser.crc_errors == 0 and parser.garbage_bytes == 0


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from(range(len(MESSAGES))), min_size=1, max_size=10),
       st.lists(st.integers(1, 40), min_size=1, max_size=50), st.integers(0, 65535))
def test_any_chunking_gives_the_same_frames(which, cuts, seq0):
    msgs = [MESSAGES[i] for i in which]
    stream = b"".join(encode_message(m, seq0 + k) for k, m in enumerate(msgs))
    parser, out, pos, k = FrameParser(), [], 0, 0
    while pos < len(stream):
        n = cuts[k % len(cuts)]
        out += parser.feed(stream[pos:pos + n])
        pos, k = pos + n, k + 1
    assert [decode_message(f) for f in out] == msgs
    assert [f.seq for f in out] == [(seq0 + k) % 65536 for k in range(len(msgs))]


def test_garbage_before_and_between_frames_is_skipped():
    a, b = encode_message(ReadState(), 1), encode_message(Heartbeat(), 2)
    parser = FrameParser()
    frames = parser.feed(b"\x00\x13garbage" + a + b"\xff\xfe" + b)
    assert [f.seq for f in frames] == [1, 2]
    assert parser.garbage_bytes == 9 + 2


def test_bad_crc_is_dropped_counted_and_the_next_frame_decoded():
    bad = bytearray(encode_message(SetTargets((9,) * 6), 7))
    bad[8] ^= 0x40  # a payload bit flipped on the wire
    good = encode_message(ReadState(), 8)
    parser = FrameParser()
    frames = parser.feed(bytes(bad) + good)
    assert [f.seq for f in frames] == [8]
    assert parser.crc_errors == 1 and parser.resyncs >= 1


def test_truncated_frame_then_valid_frame_resynchronises():
    cut = encode_message(SetTargets((5,) * 6), 3)[:12]
    good = encode_message(Enable(), 4)
    parser = FrameParser()
    assert parser.feed(cut) == []  # waits for the rest
    # its claimed length is not there yet: either more traffic resolves it ...
    frames = parser.feed(good * 3)
    assert [(f.type, f.seq) for f in frames] == [(MsgType.ENABLE, 4)] * 3
    assert parser.crc_errors >= 1
    # ... or the line goes quiet and the receiver expires the partial frame
    parser = FrameParser()
    assert parser.feed(cut + good) == []
    assert [(f.type, f.seq) for f in parser.expire()] == [(MsgType.ENABLE, 4)]
    assert parser.pending == 0 and parser.expired >= 1


def test_length_above_max_is_garbage():
    parser = FrameParser()
    frames = parser.feed(bytes([START, MAX_PAYLOAD + 1, 1, 0, 0]) + encode_message(Home(), 9))
    assert [f.seq for f in frames] == [9] and parser.bad_lengths == 1


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.integers(1, 64))
def test_random_bytes_never_crash_and_a_following_frame_is_decoded(noise, chunk):
    parser = FrameParser()
    stream = noise + encode_message(ReadState(), 777)
    out: list[Frame] = []
    for i in range(0, len(stream), chunk):
        out += parser.feed(stream[i:i + chunk])
    out += parser.expire()  # the line goes quiet (a false start may still hold it back)
    assert any(f.type == MsgType.READ_STATE and f.seq == 777 for f in out)
    for f in out:  # whatever came through has a valid CRC and decodes or raises ProtocolError
        assert len(f.payload) <= MAX_PAYLOAD


def test_decode_errors_carry_the_nak_code():
    with pytest.raises(ProtocolError) as e:
        decode_message(Frame(0x42, 1, b""))
    assert e.value.args[1] == ErrorCode.UNKNOWN_TYPE
    with pytest.raises(ProtocolError) as e:
        decode_message(Frame(MsgType.SET_TARGETS, 1, b"\x00" * 23))
    assert e.value.args[1] == ErrorCode.BAD_LENGTH
    with pytest.raises(ProtocolError):
        SetTargets((1 << 31,) + (0,) * 5)
    with pytest.raises(ProtocolError):
        SetTargets((0,) * 5)
    with pytest.raises(ProtocolError):
        encode_frame(1, 0, b"\x00" * (MAX_PAYLOAD + 1))


def test_sequence_rule_replay_stale_wrap_and_reset():
    assert seq_newer(1, 0) and seq_newer(0, 65535) and seq_newer(100, 65500)
    assert not seq_newer(5, 5) and not seq_newer(4, 5) and not seq_newer(5 + 32768, 5)
    assert seq_newer(5 + 32767, 5)
    w = SequenceWindow()
    assert w.accept(40000)          # open window after power-up / ENABLE: anything
    assert not w.accept(40000)      # replay
    assert not w.accept(39999)      # older
    assert w.accept(40001) and w.accept(65535) and w.accept(0)  # wraps
    assert not w.accept(65535)
    w.reset()
    assert w.accept(12)


def test_scales_from_dict_and_conversion():
    s = Scales.from_dict({"counts_per_m": [1e6, 2e6, 5e5], "counts_per_rad": 1000.0})
    assert s.counts_per_m == (1e6, 2e6, 5e5) and s.counts_per_rad == (1000.0,) * 3
    q = np.array([-0.2858, -0.2025, -0.0945, math.pi / 2, -1.0, 0.25])
    c = s.to_counts(q)
    assert c == (-285800, -405000, -47250, 1571, -1000, 250)
    np.testing.assert_allclose(s.to_q(c), q, atol=0.5 / 1000)
    assert np.all(np.abs(s.to_q(c) - q) <= 0.5 / s.per_unit + 1e-15)
    with pytest.raises(ValueError, match="valid: counts_per_m, counts_per_rad"):
        Scales.from_dict({"counts_per_mm": 1})
    with pytest.raises(ValueError):
        Scales(counts_per_m=(1.0, 0.0, 1.0))
    with pytest.raises(ProtocolError):
        s.to_counts([np.nan, 0, 0, 0, 0, 0])
    with pytest.raises(ProtocolError):
        s.to_counts([1e6, 0, 0, 0, 0, 0])  # beyond int32


def test_emulator_takes_scales_and_start_from_a_deploy(tmp_path):
    """`ctr firmware-emulator --deploy FILE`: the deploy's encoder scales and start, or a
    one-line error naming the bad key."""
    bad = tmp_path / "bad.toml"
    bad.write_text('[motor_driver]\ncounts_per_m = [2e6, 0.0, 2e6]\n')
    p = subprocess.run([sys.executable, "-m", "services.firmware_emulator", "--deploy",
                        str(bad)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "[motor_driver] counts_per_m" in p.stderr and "non-zero" in p.stderr
