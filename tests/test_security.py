"""Who may join a run's bus and what each member may do: real Zenoh sessions over loopback
with the run's credentials and access control, and the application-level sender guard."""

from __future__ import annotations

import gc
import logging
import socket
import stat
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ctr_common.runtime.bus import BusConfig, Inbox, SenderGuard, live_names, open_session
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import JointCommand, RunControl, encode
from ctr_common.runtime.security import RunSecrets, SecretsError
from ctr_common.runtime.service import START_POLL_S, Context

RUN = "0123456789abcdef0123456789abcdef"
MEMBERS = ["controller", "motor_driver", "plant", "camera0", "worker0"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmd(seq: int, run_id: str = RUN, source: str = "ctl", tick: int = 0) -> JointCommand:
    return JointCommand(q=np.array([-0.1, -0.05, -0.02, 0.0, 0.0, 0.0]), tick=tick, seq=seq,
                        run_id=run_id, source=source)


@pytest.fixture
def secrets(tmp_path) -> RunSecrets:
    return RunSecrets.generate(tmp_path / "secrets", RUN, "sec", MEMBERS, plant_measures=True)


def test_secrets_are_private_and_read_back(secrets, tmp_path):
    folder = tmp_path / "secrets"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    for f in folder.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    back = RunSecrets.load(folder)
    assert back.members == secrets.members and back.run_id == RUN
    # a password never repeats between members, nor between runs
    again = RunSecrets.generate(tmp_path / "other", RUN, "sec", MEMBERS, plant_measures=True)
    pw = [m.password for m in secrets.members.values()]
    assert len(set(pw)) == len(pw)
    assert not set(pw) & {m.password for m in again.members.values()}
    (folder / "members.json").chmod(0o644)
    with pytest.raises(SecretsError, match="readable by others"):
        RunSecrets.load(folder)
    with pytest.raises(SecretsError, match="cannot read"):
        RunSecrets.load(tmp_path / "nowhere")


def test_only_the_controller_may_put_commands(secrets):
    """The access rules give joints/servo_jp to the controller alone, run/control to the
    launcher alone, and a worker's solve key to that worker alone."""
    acl = secrets.access_control()
    keys = Keys("sec", RUN)
    by_subject = {p["subjects"][0]: p["rules"] for p in acl["policies"]
                  if p["subjects"][0] != "router"}  # the router forwards what it checked
    rules = {r["id"]: r for r in acl["rules"]}

    def who_may(message: str, key: str) -> set[str]:
        return {s for s, ids in by_subject.items() for i in ids
                if message in rules[i]["messages"] and "ingress" in rules[i]["flows"]
                and key in rules[i]["key_exprs"]}

    assert acl["default_permission"] == "deny"
    assert who_may("put", keys.servo_jp) == {"controller"}
    assert who_may("put", keys.measured_js) == {"motor_driver"}
    assert who_may("put", keys.run_control) == {"launcher"}
    assert who_may("liveliness_token", keys.run_started) == {"launcher"}
    assert who_may("put", keys.driver_reset) == {"launcher", "operator"}
    assert who_may("reply", keys.solve("worker0")) == {"worker0"}
    assert who_may("put", keys.detection("0")) == {"camera0"}


def _member(secrets: RunSecrets, name: str, port: int, mode: str = "peer") -> zenoh.Session:
    router = f"tcp/127.0.0.1:{port}"
    if name == "launcher":
        cfg = BusConfig(mode="router", listen=(router,))
    else:
        cfg = BusConfig(mode=mode, connect=(router,),
                        listen=("tcp/127.0.0.1:0",) if mode == "peer" else ())
    return open_session(cfg.with_settings(secrets.zenoh_settings(name)))


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_the_bus_refuses_outsiders_and_keeps_members_to_their_keys(secrets, mode):
    port = _port()
    keys = Keys("sec", RUN)
    got: list[bytes] = []
    with _member(secrets, "launcher", port) as _router, \
            _member(secrets, "motor_driver", port, mode) as driver, \
            _member(secrets, "controller", port, mode) as ctl, \
            _member(secrets, "camera0", port, mode) as cam:
        sub = driver.declare_subscriber(keys.servo_jp, lambda s: got.append(s.payload.to_bytes()))
        time.sleep(1.0)  # the declarations reach every node
        # an anonymous client, or one with a wrong password, cannot even connect
        anon = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        with pytest.raises(zenoh.ZError):
            open_session(anon)
        wrong = dict(secrets.zenoh_settings("controller"))
        wrong["transport/auth/usrpwd"] = {**wrong["transport/auth/usrpwd"], "password": "x"}
        wrong.pop("id")
        with pytest.raises(zenoh.ZError):
            open_session(anon.with_settings(wrong))
        # a member puts only its own keys: the camera's command never reaches the driver
        cam.put(keys.servo_jp, b"from the camera")
        ctl.put(keys.servo_jp, b"from the controller")
        deadline = time.monotonic() + 3.0
        while b"from the controller" not in got and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        sub.undeclare()
    assert got == [b"from the controller"]


def test_a_peer_is_announced_only_once_it_links_directly_to_the_others(secrets):
    """Peer mode with the run's passwords: a service that expects the driver waits until
    the driver's session links to it (not merely to the router; not any other session), and
    returns at once when stopped while waiting."""
    port = _port()
    stop = threading.Event()
    waiting = None
    with _member(secrets, "launcher", port), _member(secrets, "controller", port) as ctl:
        try:
            ctx = Context(name="controller", service="controller", deploy=None, robot=None,
                          q0=None, session=ctl, keys=Keys("sec", RUN), stop=stop,
                          log=logging.getLogger("test-peers"), mode="lockstep", run_dir=None,
                          recording_id="", run_id=RUN,
                          peers={"motor_driver": secrets.member("motor_driver").zid})
            waiting = threading.Thread(target=ctx._wait_for_peers)
            waiting.start()
            time.sleep(0.5)
            assert waiting.is_alive() and ctl.info.routers_zid()  # on the bus, not linked
            with _member(secrets, "plant", port):   # another session links: still waiting
                time.sleep(1.0)
                assert len(ctl.info.peers_zid()) == 1 and waiting.is_alive()
                assert ctx._unlinked()[0] == ["motor_driver"]
                with _member(secrets, "motor_driver", port):
                    waiting.join(5.0)
                    assert not waiting.is_alive()
                    assert ctx._unlinked()[0] == []
            # the two peers have closed; their links go down asynchronously (a CI run saw one
            # still listed right after the close)
            deadline = time.monotonic() + 5.0
            while ctl.info.peers_zid() and time.monotonic() < deadline:
                time.sleep(0.05)
            open_bus = replace(ctx, peers={"a": None, "b": None})  # no ids: links counted
            assert open_bus._unlinked()[0] == ["2 of the 2 others"]
            ctx.peers["worker0"] = secrets.member("worker0").zid   # never comes: waits,
            waiting = threading.Thread(target=ctx._wait_for_peers)  # until stopped
            waiting.start()
            time.sleep(0.2)
            assert waiting.is_alive()
        finally:
            stop.set()
            if waiting is not None:
                waiting.join(1.0)
    assert waiting is not None and not waiting.is_alive()


def test_a_service_that_missed_the_start_message_starts_from_the_launchers_token(
        secrets, caplog):
    """The start is one run/control message. A service that did not get it (in one CI run
    the plant, while the four others did: the run stood still until the launcher's time
    limit) asks for the launcher's run/started token while it waits. Real secured sessions,
    and no start message is ever sent: the same token declared by another member is refused
    by the access rules and starts nothing; the launcher's starts the service within
    START_POLL_S, with a warning saying how it started."""
    port = _port()
    keys = Keys("sec", RUN)
    stop = threading.Event()
    result: list[bool] = []
    waiting = None
    with _member(secrets, "launcher", port) as launcher, \
            _member(secrets, "plant", port, "client") as plant, \
            _member(secrets, "controller", port, "client") as ctl:
        ctx = Context(name="plant", service="plant", deploy=None, robot=None, q0=None,
                      session=plant, keys=keys, stop=stop, log=logging.getLogger("test-start"),
                      mode="realtime", run_dir=None, recording_id="", run_id=RUN)
        ctx.alive_key = keys.alive("plant")
        waiting = threading.Thread(target=lambda: result.append(ctx.wait_for_start()))
        try:
            forged = ctl.liveliness().declare_token(keys.run_started)
            waiting.start()
            time.sleep(3 * START_POLL_S + 0.5)  # three polls: the forged token is not seen
            assert waiting.is_alive() and not ctx.started.is_set()
            assert live_names(launcher, keys.alive_prefix) == ["plant"]  # announced, waiting
            t0 = time.monotonic()
            token = launcher.liveliness().declare_token(keys.run_started)
            waiting.join(5.0)
            took = time.monotonic() - t0
            assert not waiting.is_alive() and result == [True]
            assert took < START_POLL_S + 1.0, took
            token.undeclare()
            forged.undeclare()
        finally:
            stop.set()
            if waiting.is_alive():
                waiting.join(2.0)
            gc.unfreeze()  # ready() froze this process's objects, as a service's
    assert "start message did not arrive" in caplog.text


def test_the_guard_refuses_other_runs_replays_and_a_second_source():
    g = SenderGuard(RUN, single_source=True)
    assert g.check(_cmd(5)) == ""
    assert "not of this run" in g.check(_cmd(6, run_id="f" * 32))
    assert "replayed" in g.check(_cmd(5))
    assert "replayed" in g.check(_cmd(2))
    assert "second source" in g.check(_cmd(7, source="rogue"))
    assert "without a source" in g.check(_cmd(8, source=""))
    assert g.check(_cmd(6)) == "" and g.source == "ctl"


def test_a_flood_does_not_delay_the_newest_command():
    """10 000 commands, then the real one: a newest-only inbox acts on the real one next,
    having decoded only a few of the flood."""
    port = _port()
    key = "ctr/flood/joints/servo_jp"
    seen: list[int] = []
    with open_session(BusConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",))) as rx, \
            open_session(BusConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))) as tx:
        inbox = Inbox(rx, key, JointCommand, guard=SenderGuard(RUN, single_source=True),
                      newest_only=True, on_message=lambda m: (seen.append(m.tick),
                                                              time.sleep(0.001)))
        time.sleep(0.5)
        pub = tx.declare_publisher(key)
        for i in range(1, 10_001):
            pub.put(encode(_cmd(i, tick=i)))
        pub.put(encode(_cmd(10_001, tick=-7)))  # the real one, last
        got = inbox.wait(lambda m: m.tick == -7, 10.0)
        inbox.close()
    assert got is not None and seen[-1] == -7
    assert len(seen) < 10_000 and inbox.dropped > 0
    assert seen == [*sorted(seen[:-1]), -7]  # never an older one after a newer one


def test_a_valid_payload_pushed_out_while_the_inbox_thread_waits_is_acted_on():
    """A newest-only inbox keeps the newest 4 payloads; one pushed out before the inbox's
    thread saw it is checked as it leaves and, if valid, set aside. Had the thread meanwhile
    emptied the kept ones and gone back to waiting, the payload set aside waited for the next
    arrival: in a lockstep run flooded with garbage (test_system's garbage test, in CI) the
    driver's command for tick 7 was never acted on and the run stood still. Thread
    interleavings cannot be caused from outside, so this one is forced: the inbox's thread is
    held on the first payload, the valid command is pushed out by four garbage ones, and its
    check is held until the thread waits again."""
    port = _port()
    valid = encode(_cmd(1, tick=5))
    held_drain, held_feed = threading.Event(), threading.Event()
    acted: list[int] = []

    class Held(Inbox):
        def _checked(self, raw):
            if raw == b"\x00g1":
                held_drain.wait(5.0)          # the inbox's thread, on the first payload
            elif raw == valid and threading.current_thread().name == "feeder":
                held_feed.wait(5.0)           # the check of the pushed-out command
            return super()._checked(raw)

    class Sample:
        def __init__(self, raw: bytes):
            self.payload = self
            self._raw = raw

        def to_bytes(self) -> bytes:
            return self._raw

    with open_session(BusConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",))) as rx:
        inbox = Held(rx, "ctr/held/joints/servo_jp", JointCommand, newest_only=True,
                     guard=SenderGuard(RUN, single_source=True),
                     on_message=lambda m: acted.append(m.tick))
        try:
            inbox._keep_newest(Sample(b"\x00g1"))
            time.sleep(0.2)                   # the thread took g1 and is held on it
            for raw in (valid, b"\x00g2", b"\x00g3", b"\x00g4"):
                inbox._keep_newest(Sample(raw))
            feeder = threading.Thread(target=inbox._keep_newest, args=(Sample(b"\x00g5"),),
                                      name="feeder")
            feeder.start()                    # pushes the command out, held in its check
            time.sleep(0.2)
            held_drain.set()                  # the thread rejects g1 .. g5 and waits again
            time.sleep(0.3)
            assert acted == []
            held_feed.set()                   # the command is set aside
            feeder.join(5.0)
            deadline = time.monotonic() + 2.0
            while not acted and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            held_drain.set()
            held_feed.set()
            inbox.close()
    assert acted == [5]
    assert inbox.rejected == 5


def test_run_control_of_another_run_is_refused(tmp_path):
    port = _port()
    key = "ctr/other/run/control"
    with open_session(BusConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",))) as rx, \
            open_session(BusConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))) as tx:
        stops, why = [], []
        inbox = Inbox(rx, key, RunControl, guard=SenderGuard(RUN, single_source=True),
                      on_message=stops.append, on_reject=why.append)
        time.sleep(0.5)
        tx.put(key, encode(RunControl(command="stop", seq=1, run_id="e" * 32, source="old")))
        tx.put(key, encode(RunControl(command="stop", seq=1, run_id=RUN, source="launcher")))
        inbox.wait(lambda m: True, 5.0)
        inbox.close()
    assert len(stops) == 1 and stops[0].source == "launcher"
    assert any("not of this run" in w for w in why)


def test_a_service_without_the_runs_secrets_does_not_start(tmp_path):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "services.plant", "--run-id", RUN,
                        "--secrets", str(tmp_path / "none")], capture_output=True, text=True,
                       timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert p.returncode == 2
    assert "cannot read the run's secrets" in p.stderr
