"""Bus helpers over real Zenoh sessions on loopback: typed inboxes, staleness, queries."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
import zenoh

from ctr_common.runtime.bus import (
    HOST,
    BusConfig,
    Inbox,
    Sender,
    SenderGuard,
    age_s,
    live_names,
    open_session,
    request,
)
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import JointCommand, TipMeasurement, encode


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def pair():
    port = _port()
    router = open_session(BusConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",)))
    client = open_session(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    time.sleep(0.2)
    yield router, client
    client.close()
    router.close()


def test_inbox_keeps_good_messages_and_reports_bad_ones(pair):
    router, client = pair
    key = Keys("t").measured_cp
    reasons: list[str] = []
    inbox = Inbox(router, key, TipMeasurement, on_reject=reasons.append)
    time.sleep(0.2)
    client.put(key, b"junk-junk-junk")
    client.put(key, encode(JointCommand(q=np.zeros(6))))
    client.put(key, encode(TipMeasurement(tip=np.array([0.1, 0.2, 0.3]), tick=4)))
    msg = inbox.wait(lambda m: m.tick == 4, 3.0)
    assert msg is not None and np.array_equal(msg.tip, [0.1, 0.2, 0.3])
    assert inbox.rejected == 2 and any("bad magic" in r for r in reasons)
    assert any("expected 'ctr.tip_measurement'" in r for r in reasons)
    assert inbox.fresh(5.0) is msg
    time.sleep(0.15)
    assert inbox.fresh(0.1) is None  # stale: never acted on
    inbox.close()


def test_a_message_long_on_its_way_is_old_on_arrival_and_refused_past_max_transit(pair):
    """The age of a message sent from this host runs from its sending (its monotonic
    stamp), not from its arrival: one that spent 0.3 s on a slow link is 0.3 s old when it
    arrives. An inbox with ``max_transit_s`` refuses it, naming the time in transit; a
    message from another host (whose monotonic clock is not ours) is aged from its arrival."""
    router, client = pair
    key = Keys("t").servo_jp
    reasons: list[str] = []
    strict = Inbox(router, key, JointCommand, on_reject=reasons.append, max_transit_s=0.25)
    lax = Inbox(router, Keys("t").measured_cp, TipMeasurement)
    time.sleep(0.2)
    sender = Sender("run")

    def sent_ago(msg, seconds: float, host: str = HOST) -> bytes:
        sender.encode(msg)  # stamped now; then made to look as if sent earlier
        msg.mono, msg.host = msg.mono - seconds, host
        return encode(msg)

    client.put(key, sent_ago(JointCommand(q=np.zeros(6), tick=1), 0.3))
    client.put(key, sent_ago(JointCommand(q=np.zeros(6), tick=2), 0.1))
    msg = strict.wait(lambda m: m.tick == 2, 3.0)
    assert msg is not None and strict.latest.tick == 2 and strict.rejected == 1
    assert "ms in transit (more than 250 ms): too old to act on" in reasons[0], reasons
    assert 0.1 <= age_s(msg, strict.received_at) < 0.25
    assert strict.fresh(0.09) is None and strict.fresh(0.5) is msg
    # another host's monotonic stamp means nothing here: aged from its arrival
    client.put(Keys("t").measured_cp, sent_ago(TipMeasurement(tip=np.zeros(3), tick=7), 1e6,
                                               host="another-host"))
    tip = lax.wait(lambda m: m.tick == 7, 3.0)
    assert tip is not None and age_s(tip, lax.received_at) < 0.5 and lax.fresh(0.5) is tip
    strict.close()
    lax.close()


@pytest.mark.parametrize("burst", [3, 40])
def test_newest_only_inbox_acts_on_a_valid_command_before_any_burst_of_garbage(pair, burst):
    """A valid command, then a burst of bad payloads (longer than the inbox keeps, 40): the
    command is acted on, once, whatever came after it (seen in CI: 5 garbage payloads on the
    command key pushed a lockstep command out, and the run waited for it)."""
    from ctr_common.runtime.bus import NEWEST_KEPT

    router, client = pair
    key = Keys("t").servo_jp
    acted: list[JointCommand] = []
    gate = __import__("threading").Event()

    def slow(msg):  # the inbox's thread is busy while the burst arrives
        acted.append(msg)
        gate.wait(2.0)

    inbox = Inbox(router, key, JointCommand, on_message=slow, newest_only=True)
    time.sleep(0.2)
    client.put(key, encode(JointCommand(q=np.zeros(6), tick=1)))
    time.sleep(0.2)  # tick 1 is being acted on (slowly)
    client.put(key, encode(JointCommand(q=np.ones(6), tick=2)))
    for i in range(burst):
        client.put(key, b"junk" * (i + 1))
    time.sleep(0.5)
    gate.set()
    deadline = time.monotonic() + 3.0
    while len(acted) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert [m.tick for m in acted] == [1, 2]
    assert inbox.rejected == burst
    assert burst <= NEWEST_KEPT or inbox.dropped >= burst - NEWEST_KEPT
    inbox.close()


def test_a_sender_shared_by_threads_sends_in_sequence(pair):
    """Two threads publish through one sender, as the triangulation's two camera callbacks
    do: every message arrives in sequence and the receiver's guard refuses none (without the
    sender's lock, a soak's controller refused a tip every few seconds: "seq 64 after 65")."""
    import threading

    router, client = pair
    key = Keys("t").measured_cp
    reasons: list[str] = []
    inbox = Inbox(router, key, TipMeasurement, on_reject=reasons.append,
                  guard=SenderGuard("run-a"))
    time.sleep(0.2)
    sender = Sender("run-a")
    pub = client.declare_publisher(key)
    per_thread = 1500

    def burst(cam: int) -> None:
        for i in range(per_thread):
            sender.send(pub.put, TipMeasurement(tip=np.array([0.0, 0.0, 0.1]), tick=i,
                                                sensor=f"camera {cam}"))

    threads = [threading.Thread(target=burst, args=(c,)) for c in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    deadline = time.monotonic() + 5.0
    while inbox.count + inbox.rejected < 2 * per_thread and time.monotonic() < deadline:
        time.sleep(0.02)
    assert reasons == [] and inbox.count == 2 * per_thread
    assert sender.seq == 2 * per_thread
    pub.undeclare()
    inbox.close()


def test_request_collects_replies_and_times_out(pair):
    router, client = pair
    key = "t/q"

    def serve(query: zenoh.Query) -> None:
        query.reply(key, b"pong:" + query.payload.to_bytes())

    q = router.declare_queryable(key, serve)
    time.sleep(0.2)
    assert request(client, key, b"x", 2.0) == [b"pong:x"]
    t0 = time.monotonic()
    assert request(client, "t/nobody", b"x", 0.3) == []
    assert time.monotonic() - t0 < 2.0
    q.undeclare()


def test_liveliness_lists_live_names(pair):
    router, client = pair
    keys = Keys("t")
    token = client.liveliness().declare_token(keys.worker_alive("w7"))
    time.sleep(0.3)
    assert "model_worker/w7" in live_names(router, "ctr/t/alive", 1.0)
    token.undeclare()
    time.sleep(0.3)
    assert "model_worker/w7" not in live_names(router, "ctr/t/alive", 1.0)


def test_bus_config_is_checked():
    with pytest.raises(ValueError, match="bus mode 'mesh'"):
        BusConfig(mode="mesh")
    with pytest.raises(ValueError, match="unknown key"):
        BusConfig.from_dict({"mode": "peer", "port": 7447})
    with pytest.raises(ValueError, match=r"bus endpoint '127\.0\.0\.1:7447'"):
        BusConfig(connect=("127.0.0.1:7447",))
    # what the launcher passes to a service is read back by the service as the same config
    for cfg in (BusConfig(listen=("tcp/127.0.0.1:7447",)),
                BusConfig(mode="client", connect=("tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449"),
                          multicast=True)):
        flag, arg = cfg.to_args()
        assert flag == "--bus"
        assert BusConfig.from_dict(json.loads(arg)) == cfg
    # and the Zenoh config has what was asked for: multicast scouting off unless asked for
    z = BusConfig(listen=("tcp/127.0.0.1:7447",)).zenoh_config()
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(z.get_json("connect/endpoints")) == []
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    # of two peers, only the greater id dials (docs/architecture.md, "Bus")
    assert json.loads(z.get_json("scouting/gossip/autoconnect_strategy")) == {
        "peer": {"to_peer": "greater-zid", "to_router": "always"}}
    z = BusConfig(mode="client", connect=("tcp/127.0.0.1:7448",), multicast=True).zenoh_config()
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("scouting/multicast/enabled")) is True


def test_a_session_waits_for_a_router_that_starts_late_and_not_for_one_that_refuses():
    """``open_session(wait_s=)`` joins a router that starts listening 1 s after it began (a
    remote worker started before its launcher); with nothing listening it gives up after
    ``wait_s`` with Zenoh's error."""
    import threading

    from ctr_common.runtime.bus import wait_listening

    port = _port()
    ep = (f"tcp/127.0.0.1:{port}",)
    t0 = time.monotonic()
    assert not wait_listening(ep, 0.5)
    assert 0.4 < time.monotonic() - t0 < 3.0
    with pytest.raises(zenoh.ZError):
        open_session(BusConfig(mode="client", connect=ep), wait_s=0.5)
    box = {}
    late = threading.Timer(1.0, lambda: box.setdefault(
        "router", open_session(BusConfig(mode="router", listen=ep))))
    late.start()
    try:
        t0 = time.monotonic()
        with open_session(BusConfig(mode="client", connect=ep), wait_s=20.0) as s:
            assert time.monotonic() - t0 > 0.9
            assert str(s.zid())
    finally:
        late.join()
        box["router"].close()
