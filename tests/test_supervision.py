"""Every run ends cleanly or says why: the launcher killed, a failed spawn, a run folder in
use, a stop before the end, outsiders on the bus. Real launcher, real service processes."""

from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest
import zenoh

from ctr_common.runtime.bus import BusConfig, open_session
from tests.test_system import _deploy, _finish, _launch, _no_process_left, _wait_for


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


def _end(proc) -> None:
    """Stop a launcher that a failed assertion left running (SIGTERM: it stops its
    services)."""
    if proc.poll() is None:
        proc.terminate()
        _finish(proc, timeout=60)


def _started(run_dir) -> None:
    log = run_dir / "logs" / "controller.log"
    _wait_for(lambda: log.exists() and "running" in log.read_text(), 180, "the run to start")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_no_service_outlives_its_launcher(tmp_path, sig):
    deploy, port = _deploy(tmp_path, duration_s=60.0)
    run_dir = tmp_path / f"killed-{sig.name}"
    proc = _launch(deploy, run_dir, "--mode", "realtime")
    _started(run_dir)
    time.sleep(1.0)
    # the launcher (`python -m services.cli launch`) is proc itself
    pids = json.loads((run_dir / "pids.json").read_text())
    assert len(pids) >= 5
    t0 = time.monotonic()
    proc.send_signal(sig)
    rc, out, err = _finish(proc, timeout=60)
    try:
        _wait_for(lambda: not any(_alive(p) for p in pids.values()), 20,
                  "every service to stop")
    finally:  # a service that outlived its launcher fails the test, and is ended here
        for pid in pids.values():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    gone_s = time.monotonic() - t0
    print(f"{sig.name}: every service gone {gone_s:.2f} s after the signal")
    _no_process_left(run_dir)
    if sig == signal.SIGTERM:  # a stop, not a crash: results say so
        assert rc == 130, out + err
        res = json.loads((run_dir / "results.json").read_text())
        assert res["completed"] is False and res["stopped_by"] == "operator (SIGTERM)"
        assert 0 < res["steps_run"] < res["steps_planned"] == 1200
        assert res["controllers"]["reshaping"]["limit_violations"] == 0
    # the bus is free again: a new run on the same port can open it
    with open_session(BusConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))):
        pass


_CHILD = """
import signal, sys, threading
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a main thread that never acts on SIGTERM
from ctr_common.runtime.supervision import die_with_parent
assert die_with_parent(int(sys.argv[1]), hard=sys.argv[2] == "hard")
print("ready", flush=True)
threading.Event().wait()  # blocked in a futex wait for ever
"""

_PARENT = """
import os, subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], str(os.getpid()), sys.argv[2]],
                         stdout=open(sys.argv[3], "w"), stderr=subprocess.STDOUT)
print(child.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.parametrize("mode", ["hard", "orderly"])
def test_a_child_that_never_handles_sigterm_still_ends_with_its_parent(tmp_path, mode):
    """A service whose main thread never acts on SIGTERM (ignored here; in a soak, a plant
    stuck in a futex wait) still ends when its parent is SIGKILLed: by the kernel's SIGKILL
    ("hard", every service but the driver), or by faulthandler's C watchdog one second after
    a thread saw the parent gone ("orderly", the driver, whose SIGTERM would hold the axes)."""
    import subprocess
    import sys

    out = tmp_path / "child.txt"
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _CHILD, mode, str(out)],
                              stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
    child = int(parent.stdout.readline())
    try:
        _wait_for(lambda: out.exists() and "ready" in out.read_text(), 60, "the child")
        t0 = time.monotonic()
        parent.kill()
        parent.wait(10)
        _wait_for(lambda: not _alive(child), 10, "the child to end")
        print(f"{mode}: the child ended {time.monotonic() - t0:.2f} s after its parent")
    finally:
        parent.kill()
        parent.wait(10)
        if _alive(child):
            os.kill(child, signal.SIGKILL)
    text = out.read_text()
    if mode == "orderly":  # the fallback ended it, and said where its threads were
        assert "is gone: this process ends in 1 s" in text, text
        assert "Timeout (0:00:01)!" in text and "Thread 0x" in text, text
    else:
        assert "Timeout" not in text, text


def test_a_service_that_does_not_stop_in_time_says_where_it_is(tmp_path):
    """A stop asked of a process that then stays blocked: 0.5 s later its threads' stacks are
    in its log (the blocked call named), and it is not ended by that (the launcher's SIGKILL
    does that, at 5 s)."""
    import subprocess
    import sys

    code = ("import threading\n"
            "from ctr_common.runtime.supervision import dump_stacks_later\n"
            "def stuck_in_a_native_wait():\n"
            "    threading.Event().wait()\n"
            "dump_stacks_later(0.5)\n"
            "print('ready', flush=True)\n"
            "stuck_in_a_native_wait()\n")
    out = tmp_path / "log.txt"
    with open(out, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=fh,
                                stderr=subprocess.STDOUT, cwd=os.getcwd())
    try:
        _wait_for(lambda: "stuck_in_a_native_wait" in out.read_text(), 30, "the stacks")
        time.sleep(0.5)
        assert proc.poll() is None  # dumped, not ended
    finally:
        proc.kill()
        proc.wait(10)
    text = out.read_text()
    assert "Timeout (0:00:00.500000)!" in text and "in wait" in text, text


def test_a_failed_spawn_stops_what_it_started(tmp_path):
    deploy, _ = _deploy(tmp_path, duration_s=1.5)
    run_dir = tmp_path / "bad-spawn"
    (run_dir / "logs" / "controller.log").mkdir(parents=True)  # the controller cannot start
    rc, out, err = _finish(_launch(deploy, run_dir), timeout=120)
    assert rc == 1 and "controller.log" in err, out + err
    pids = json.loads((run_dir / "pids.json").read_text())
    assert "plant" in pids and "controller" not in pids  # started before it, then stopped
    _no_process_left(run_dir)


def test_a_run_folder_in_use_is_refused_and_outsiders_cannot_join(tmp_path):
    # on the wall clock, so that the run is still going when the second launch and the
    # outsider try (a lockstep run of 300 steps ends in about 3 s)
    deploy, port = _deploy(tmp_path, duration_s=15.0, max_deadline_miss_fraction=1.0)
    run_dir = tmp_path / "busy"
    first = _launch(deploy, run_dir, "--mode", "realtime")
    try:
        _started(run_dir)
        other, _ = _deploy(tmp_path, duration_s=1.0)
        rc, out, err = _finish(_launch(other, run_dir), timeout=60)
        assert rc == 1 and "still running" in err, out + err
        # an anonymous session cannot join the running run's bus
        with pytest.raises(zenoh.ZError):
            open_session(BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
        rc, out, err = _finish(first)
    finally:
        _end(first)
    assert rc == 0, out + err
    res = json.loads((run_dir / "results.json").read_text())
    assert res["completed"] and res["steps_run"] == res["steps_planned"] == 300
    _no_process_left(run_dir)


def test_a_remote_worker_joins_with_the_runs_secrets_and_not_without(tmp_path):
    """A worker started by hand (as on another host) with the run's copied secrets serves the
    controller; the same worker with the secrets of another run is refused at connect.

    The run does not wait for remote workers, so it runs on the wall clock (20 s, deadlines
    not judged): a lockstep run of 400 steps ends in about 4 s, before a worker started by hand
    has imported and loaded the model."""
    import subprocess
    import sys

    deploy, port = _deploy(tmp_path, duration_s=20.0, services__model_workers=1,
                           services__remote_workers=("worker-box1",),
                           max_deadline_miss_fraction=1.0,
                           controller__min_remote_rows=1)  # every batch to the workers
    run_dir = tmp_path / "remote"
    proc = _launch(deploy, run_dir, "--mode", "realtime")
    try:
        _started(run_dir)
        bus = ["--bus", json.dumps({"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]})]
        base = [sys.executable, "-m", "services.cli", "service", "model_worker",
                "--name", "worker-box1", "--deploy", str(deploy), *bus]
        remote = subprocess.Popen([*base, "--secrets", str(run_dir / "secrets")],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            other = tmp_path / "other-run"
            from ctr_common.runtime.security import RunSecrets

            RunSecrets.generate(other / "secrets", "9" * 32, "ctr1", ["worker-box1"], True)
            refused = subprocess.run([*base, "--secrets", str(other / "secrets")],
                                     capture_output=True, text=True, timeout=120)
            assert refused.returncode == 1 and "cannot join the run's bus" in refused.stderr
            rc, out, err = _finish(proc, timeout=300)
        finally:
            remote.terminate()
            text, _ = remote.communicate(timeout=30)
    finally:
        _end(proc)
    assert rc == 0, out + err
    served = int(re.search(r"served (\d+) batches", text).group(1))
    assert served > 0, text
    print(f"remote worker served {served} batches")
    _no_process_left(run_dir)
