"""Fault injection with real processes and real Zenoh: a member of the run that misbehaves
(here a model worker answering NaN), on top of tests/test_supervision.py and the system tests.
The faulty member is a real session with the run's credentials, started by the test: the one
way to make a worker lie without changing the worker's code."""

from __future__ import annotations

import json
import re
import time

import numpy as np

from ctr_common.runtime.bus import BusConfig, open_session
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import SolveReply, SolveRequest, decode, encode
from ctr_common.runtime.security import RunSecrets
from tests.test_supervision import _started
from tests.test_system import _deploy, _finish, _launch, _no_process_left


def _nan_reply(req: SolveRequest, name: str) -> bytes:
    b = req.Q.shape[0]
    sens = req.want == "sensitivities"  # answered in kind: J and C beside the tips
    good = encode(SolveReply(tips=np.zeros((b, 3)), ok=np.ones(b, bool), Z=np.zeros((b, 5)),
                             J=np.zeros((b if sens else 0, 3, 6)),
                             C=np.zeros((b if sens else 0, 3, 3)),
                             request_id=req.request_id, worker=name, seq=1,
                             stamp=time.time()))
    # every row flagged ok, every tip NaN: what a worker with a broken model would send
    return good.replace(np.zeros((b, 3)).tobytes(), np.full((b, 3), np.nan).tobytes(), 1)


def test_a_worker_answering_nan_is_ignored_and_its_share_moves(tmp_path):
    deploy, port = _deploy(tmp_path, duration_s=6.0, services__model_workers=1,
                           services__remote_workers=("worker-liar",),
                           controller__min_remote_rows=1)  # every batch goes to the workers
    run_dir = tmp_path / "nan-worker"
    proc = _launch(deploy, run_dir)
    secrets_dir = run_dir / "secrets"
    deadline = time.monotonic() + 120
    while not (secrets_dir / "members.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    sec = RunSecrets.load(secrets_dir)
    keys = Keys("ctr1", sec.run_id)
    bus = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    answered = [0]
    # members.json is written before the launcher's router listens: wait for the router
    with open_session(bus.with_settings(sec.zenoh_settings("worker-liar")), wait_s=60) as s:
        def on_query(query):
            req = decode(query.payload.to_bytes(), SolveRequest)
            query.reply(keys.solve("worker-liar"), _nan_reply(req, "worker-liar"))
            answered[0] += 1

        q = s.declare_queryable(keys.solve("worker-liar"), on_query)
        token = s.liveliness().declare_token(keys.worker_alive("worker-liar"))
        try:
            _started(run_dir)
            rc, out, err = _finish(proc, timeout=300)
        finally:
            token.undeclare()
            q.undeclare()
    assert rc == 0, out + err
    assert answered[0] > 0
    ctl = (run_dir / "logs" / "controller.log").read_text()
    assert "worker-liar did not answer" in ctl
    res = json.loads((run_dir / "results.json").read_text())
    r = res["controllers"]["reshaping"]
    assert res["completed"] and r["steps"] == 120 and r["rmse_mm"] < 2.0
    assert r["limit_violations"] == 0
    print(f"NaN worker: asked {answered[0]} times, run RMSE {r['rmse_mm']:.3f} mm")
    _no_process_left(run_dir)


def test_a_watchdog_fault_latches_until_ctr_driver_reset(tmp_path):
    """The controller frozen for 0.5 s (SIGSTOP): the driver's watchdog FAULTs and holds; the
    controller, back, holds with it instead of re-enabling it; `ctr driver reset` clears it
    and the run goes on. The run then says what happened, and exits 1."""
    import os
    import signal
    import subprocess
    import sys

    deploy, _ = _deploy(tmp_path, duration_s=14.0)
    run_dir = tmp_path / "latched"
    proc = _launch(deploy, run_dir, "--mode", "realtime")
    _started(run_dir)
    time.sleep(3.0)
    pids = json.loads((run_dir / "pids.json").read_text())
    os.kill(pids["controller"], signal.SIGSTOP)
    time.sleep(0.5)
    os.kill(pids["controller"], signal.SIGCONT)
    time.sleep(2.0)
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "watchdog" in drv, drv
    ctl = (run_dir / "logs" / "controller.log").read_text()
    reset = subprocess.run([sys.executable, "-m", "services.cli", "driver", "reset",
                            "--run-dir", str(run_dir)], capture_output=True, text=True,
                           timeout=60)
    assert reset.returncode == 0, reset.stdout + reset.stderr
    assert "motor driver" in reset.stdout
    rc, out, err = _finish(proc, timeout=120)
    assert rc == 1, out + err
    res = json.loads((run_dir / "results.json").read_text())
    assert res["driver_faults"] >= 1 and "watchdog" in res["driver_fault_list"][0]["reason"]
    assert res["pause_reasons"].get("driver FAULT", 0) > 0
    assert "motor driver FAULT" in res["message"] and not res["completed"]
    assert res["controllers"]["reshaping"]["limit_violations"] == 0  # eq. 17 held throughout
    # motion resumed after the reset: commands were obeyed again until the end
    log = np.load(run_dir / "run_log.npz")
    assert log["t"][-1] > 12.0
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "FAULT cleared" in drv, drv
    print(f"latched FAULT: {res['pause_reasons']['driver FAULT']} ticks held, "
          f"{res['controllers']['reshaping']['steps']} steps commanded; {ctl.count('WARN')} "
          "controller warnings")
    _no_process_left(run_dir)


def _run_with_the_tip_frozen(tmp_path, seconds: float):
    """An 8 s realtime run on the ideal sensor whose plant is SIGSTOPped for ``seconds`` after
    2 s: (run folder, exit code, stdout, stderr, results)."""
    import os
    import signal

    deploy, _ = _deploy(tmp_path, duration_s=8.0)
    run_dir = tmp_path / f"tip-frozen-{seconds:g}s"
    proc = _launch(deploy, run_dir, "--mode", "realtime")
    _started(run_dir)
    time.sleep(2.0)
    pids = json.loads((run_dir / "pids.json").read_text())
    os.kill(pids["plant"], signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pids["plant"], signal.SIGCONT)
    rc, out, err = _finish(proc, timeout=120)
    return run_dir, rc, out, err, json.loads((run_dir / "results.json").read_text())


def test_a_blind_controller_holds_and_the_watchdog_stays_for_a_dead_one(tmp_path):
    """The tip sensor (the plant's ideal sensor) frozen for 0.6 s (SIGSTOP), longer than the
    driver's 250 ms watchdog: the controller, blind but alive, holds the driver's set-point
    every tick, so the watchdog does not fire and the run goes on when the tip is back; the
    held ticks are named, and counted as deadline misses. (In the soaks a camera's 250 ms gap
    latched the watchdog's FAULT, as the controller sent nothing while its tip was stale.)"""
    run_dir, rc, out, err, res = _run_with_the_tip_frozen(tmp_path, 0.6)
    assert res["driver_faults"] == 0, res["driver_fault_list"]
    held = res["pause_reasons"].get("stale tip measurement", 0)
    assert held >= 8, res["pause_reasons"]  # 0.6 s at T = 50 ms, less the 0.1 s of age
    assert res["deadline_misses"] >= held and res["steps_run"] == res["steps_planned"]
    assert rc in (0, 3), out + err  # complete; degraded if the misses pass the allowance
    log = np.load(run_dir / "run_log.npz")
    assert log["t"][-1] > 7.5  # it steered again after the tip came back
    # the robot stayed put while held: across the held ticks q moved no more than the
    # commands on either side of them can (one period at the speed limits, each)
    gap = int(np.argmax(np.diff(log["tick"])))
    assert log["tick"][gap + 1] - log["tick"][gap] >= held
    step = np.array([0.025] * 3 + [1.5] * 3) * 0.05
    assert np.all(np.abs(log["q"][gap + 1] - log["q"][gap]) <= 2 * step + 1e-9)
    assert res["controllers"]["reshaping"]["limit_violations"] == 0
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "watchdog" not in drv, drv
    _no_process_left(run_dir)


def test_a_controller_blind_for_longer_than_max_blind_s_faults(tmp_path):
    """The tip sensor frozen for 1.6 s, over [controller] max_blind_s (1 s): the controller
    holds, then FAULTs naming the blindness; the run exits 1 and says so, and the driver holds
    the robot inside eq. 17."""
    run_dir, rc, out, err, res = _run_with_the_tip_frozen(tmp_path, 1.6)
    assert rc == 1, out + err
    assert "no fresh tip measurement for" in res["message"], res["message"]
    assert res["pause_reasons"].get("stale tip measurement", 0) >= 15
    assert res["steps_run"] < res["steps_planned"] and not res["completed"]
    assert res["controllers"]["reshaping"]["limit_violations"] == 0
    _no_process_left(run_dir)


def test_a_tip_that_disagrees_with_the_encoders_holds_the_robot(tmp_path):
    """The driver compares each measured tip with the model's tip at the joints it reads. The
    plant's moduli are 10 % off the design's, so the two differ by about 1.5 mm: with bounds
    of 0.5 mm (warn) and 1 mm (hold) that is a lasting disagreement, and the driver FAULTs;
    with the default bounds (10 and 20 mm) the same run goes through (the system tests)."""
    deploy, _ = _deploy(tmp_path, duration_s=1.5, motor_driver__tip_warn_m=0.0005,
                        motor_driver__tip_hold_m=0.001)
    run_dir = tmp_path / "tip-check"
    rc, out, err = _finish(_launch(deploy, run_dir), timeout=300)
    assert rc == 1, out + err
    res = json.loads((run_dir / "results.json").read_text())
    reasons = [f["reason"] for f in res["driver_fault_list"]]
    assert reasons and "camera and encoders disagree" in reasons[0], reasons
    assert res["pause_reasons"].get("driver FAULT", 0) > 0
    assert res["controllers"]["reshaping"]["limit_violations"] == 0
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "tip check" in drv
    _no_process_left(run_dir)



def _signal_the_board(tmp_path, name: str, duration_s: float, after_s: float, sig):
    """A realtime HIL run of ``duration_s`` whose emulated board process gets ``sig`` (SIGKILL:
    it loses power for good; SIGHUP: it reboots) ``after_s`` into it: (launcher, run folder)."""
    import os

    deploy, _ = _deploy(tmp_path, base="hil", duration_s=duration_s)
    run_dir = tmp_path / name
    proc = _launch(deploy, run_dir, "--mode", "realtime")
    _started(run_dir)
    time.sleep(after_s)
    pids = json.loads((run_dir / "pids.json").read_text())
    os.kill(pids["firmware_emulator"], sig)
    return proc, run_dir


def test_the_board_killed_mid_run_latches_a_fault_and_the_run_says_so(tmp_path):
    """HIL in realtime: the emulated board's process is killed (a board that loses power).
    The driver loses the link and latches FAULT; the launcher stops the run naming the dead
    board; nothing is left running, and no joint state was outside eq. 17."""
    import signal

    proc, run_dir = _signal_the_board(tmp_path, "board-killed", 20.0, 2.0, signal.SIGKILL)
    rc, out, err = _finish(proc, timeout=120)
    assert rc == 1 and "firmware_emulator died" in out + err, out + err
    res = json.loads((run_dir / "results.json").read_text())
    assert not res["completed"] and "firmware_emulator" in res["stopped_by"]
    assert res["controllers"]["reshaping"]["limit_violations"] == 0
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "FAULT" in drv, drv
    _no_process_left(run_dir)


def test_the_board_power_cycled_mid_run_is_found_again_and_the_run_resumes_after_reset(
        tmp_path):
    """HIL in realtime: the emulated board reboots (SIGHUP: 1 s without power). The driver
    loses the link and latches FAULT; the board comes back behind the same name
    (``<run dir>/board``), and the driver finds it but stays FAULT, the controller holding
    with it. ``ctr driver reset`` enables and homes the board, and the run goes on to its
    end. The run says what happened (exit 1, the axes FAULT named), the joints measured across
    the reboot do not jump, and no joint state was outside eq. 17."""
    import signal
    import subprocess
    import sys

    proc, run_dir = _signal_the_board(tmp_path, "board-rebooted", 16.0, 3.0, signal.SIGHUP)
    drv_log = run_dir / "logs" / "motor_driver.log"
    deadline = time.monotonic() + 30
    while "axes back" not in drv_log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "axes back" in drv_log.read_text(), drv_log.read_text()
    reset = subprocess.run([sys.executable, "-m", "services.cli", "driver", "reset",
                            "--run-dir", str(run_dir)], capture_output=True, text=True,
                           timeout=60)
    assert reset.returncode == 0, reset.stdout + reset.stderr
    rc, out, err = _finish(proc, timeout=120)
    assert rc == 1, out + err
    res = json.loads((run_dir / "results.json").read_text())
    assert res["driver_faults"] == 1, res["driver_fault_list"]
    assert res["driver_fault_list"][0]["reason"].startswith("axes: ")
    assert any("reconnected" in r for r in res["driver_fault_list"][0]["then"])  # same FAULT
    assert "motor driver FAULT" in res["message"] and not res["completed"]
    assert res["pause_reasons"].get("driver FAULT", 0) > 0
    assert res["controllers"]["reshaping"]["limit_violations"] == 0
    emu_log = (run_dir / "logs" / "firmware_emulator.log").read_text()
    assert "power off for 1 s" in emu_log and "power on" in emu_log, emu_log
    assert "FAULT cleared" in drv_log.read_text()
    stood = re.search(r"stood at \[([^\]]*)\] at power off and read \[([^\]]*)\]", emu_log)
    assert stood and stood.group(1).split() == stood.group(2).split(), emu_log  # encoders
    log = np.load(run_dir / "run_log.npz")
    assert log["t"][-1] > 14.0                       # commanded again after the reset
    held = int(np.argmax(np.diff(log["t"])))          # the rows either side of the hold
    gap_s = log["t"][held + 1] - log["t"][held]
    dq = np.abs(log["q"][held + 1] - log["q"][held])
    print(f"board rebooted: {res['pause_reasons']['driver FAULT']} ticks held over "
          f"{gap_s:.2f} s; the joints across the hold moved beta {1e3 * dq[:3].max():.3f} mm, "
          f"alpha {dq[3:].max():.4f} rad")
    assert gap_s > 1.0                               # the hold: the board was off for 1 s
    assert dq[:3].max() < 0.05 * 0.05 + 1e-4          # at most one tick at the speed limit
    _no_process_left(run_dir)
