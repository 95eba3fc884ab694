"""Bus helpers over real Zenoh sessions on loopback: typed inboxes, staleness, queries."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from ctr_common.bus import BusConfig, Inbox, Keys, live_names, open_session, request
from ctr_common.messages import JointCommand, TipMeasurement, encode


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
    cfg = BusConfig(listen=("tcp/127.0.0.1:7447",))
    assert threading.active_count() >= 1 and '"multicast": false' in " ".join(cfg.to_args())
