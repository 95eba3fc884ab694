"""The multiprocess system: real processes, real Zenoh sessions over loopback, no mocks."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ctr_common.control.laws import ControlGains
from ctr_common.control.steering import SteeringConfig
from ctr_common.runtime.config import load_deploy
from ctr_common.runtime.telemetry import read_entities, read_timelines
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CAMERAS = ("camera", "triangulation")


def _deploy(tmp: Path, cameras: bool = False, base: str = "sim", start: tuple | None = None,
            **run) -> tuple[Path, int]:
    """A shipped deploy (built-in ``base``) on a free port with two model workers; by default
    without the cameras (the plant's ideal sensor); ``run`` and ``start`` replace [run] keys
    and the services started; keys of other tables as ``table__key=value``."""
    port = _free_port()
    cfg = load_deploy(base)
    services = cfg.services.start if cameras else tuple(
        s for s in cfg.services.start if s not in CAMERAS)
    tables = {}
    for key in [k for k in run if "__" in k]:
        table, name = key.split("__")
        tables.setdefault(table, {})[name] = run.pop(key)
    cfg = replace(cfg, bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{port}",)),
                  services=replace(cfg.services, start=start or services, model_workers=2),
                  run=replace(cfg.run, **run))
    cfg = replace(cfg, **{t: replace(getattr(cfg, t), **kv) for t, kv in tables.items()})
    path = tmp / f"deploy-{port}.toml"
    path.write_text(cfg.to_toml())
    assert load_deploy(path) == replace(cfg, source=str(path))  # the file says what we meant
    return path, port


def _launch(deploy: Path, run_dir: Path, *extra: str, timeout: float = 240):
    return subprocess.Popen([sys.executable, "-m", "services.cli", "launch", str(deploy),
                             "--run-dir", str(run_dir), "--quiet", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 240) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out, err


def _no_process_left(run_dir: Path) -> None:
    pids = json.loads((run_dir / "pids.json").read_text())
    for name, pid in pids.items():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        # a zombie is not running; anything else is left behind
        stat = Path(f"/proc/{pid}/stat").read_text().split()[2]
        assert stat == "Z", f"{name} (pid {pid}) is still running"


def _wait_for(pred, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    """Two lockstep runs (1.5 s, 30 control steps): the shipped settings, where every batch
    of a step is small enough to solve in the controller, and the same run with every batch
    spread over the two model workers (``min_remote_rows = 1``)."""
    tmp = tmp_path_factory.mktemp("lockstep")
    dirs = []
    for i in range(2):
        spread = {"controller__min_remote_rows": 1} if i else {}
        deploy, _ = _deploy(tmp, duration_s=1.5, **spread)
        run_dir = tmp / f"run{i}"
        rc, out, err = _finish(_launch(deploy, run_dir))
        assert rc == 0, out + err
        _no_process_left(run_dir)
        dirs.append(run_dir)
    return dirs


def test_lockstep_equals_single_process_and_repeats_bit_for_bit(lockstep_runs):
    """The run spread over the workers repeats the local one bit for bit (each row is solved
    on its own, wherever), and both equal the single-process run to 1e-9."""
    a, b = (np.load(d / "run_log.npz") for d in lockstep_runs)
    ctl = (lockstep_runs[1] / "logs" / "controller.log").read_text()
    assert "worker shares" in ctl and "no shares sent" not in ctl, ctl[-2000:]
    # the shipped threshold keeps a reshaping step's batches (J and C: 8 tip rows; the
    # gradient's 6 null-space rows: 48) in the controller: a round trip costs more
    ctl = (lockstep_runs[0] / "logs" / "controller.log").read_text()
    assert "no shares sent to workers" in ctl, ctl[-2000:]
    for key in ("x_true", "x_measured", "q", "isotropy", "cost", "error_m"):
        assert np.array_equal(a[key], b[key]), key
    sc = Scenario(trajectory=study_circle(KHADEM, period_s=18.0), duration_s=1.5,
                  controller=SteeringConfig(law="reshaping", gains=ControlGains(
                      K=5.0, upsilon=0.05, dls_lambda=0.5)))
    single = run_closed_loop(sc, KHADEM)
    assert a["x_true"].shape == single["x_true"].shape == (30, 3)
    np.testing.assert_allclose(a["x_true"], single["x_true"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["q"], single["q"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a["isotropy"], single["isotropy"], rtol=0, atol=1e-9)
    res = json.loads((lockstep_runs[0] / "results.json").read_text())
    s = summarize(single)
    r = res["controllers"]["reshaping"]
    for key in ("rmse_mm", "max_error_mm", "isotropy_min", "isotropy_mean"):
        assert abs(r[key] - s[key]) < 1e-9, key
    assert r["snaps"] == s["snaps"] and r["limit_clamps"] == s["limit_clamps"]
    assert r["steps"] == 30 and res["exit"] == 0


def test_merged_recording_and_headless_screenshot(lockstep_runs, tmp_path):
    rrd = lockstep_runs[0] / "run.rrd"
    ents = read_entities(rrd)
    for e in ("world/tip/true", "world/tip/measured", "world/tip/desired", "world/tubes/1",
              "world/ume", "plots/tip_error_mm", "plots/isotropy", "plots/cost",
              "plots/joints/beta_1", "plots/step_ms"):
        assert e in ents, e
    assert {"tick", "sim_time"} <= read_timelines(rrd)["world/tip/true"]
    png = tmp_path / "shot.png"
    p = subprocess.run([sys.executable, "-m", "services.cli", "view", str(lockstep_runs[0]),
                        "--screenshot", str(png), "--width", "800", "--height", "600"],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stdout + p.stderr
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[:2] == (600, 800)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 200  # not a blank frame


def test_realtime_run_counts_deadline_misses(tmp_path):
    deploy, _ = _deploy(tmp_path, duration_s=10.0)
    run_dir = tmp_path / "rt"
    rc, out, err = _finish(_launch(deploy, run_dir, "--mode", "realtime"))
    # on a slow phase of this VM (a reshaping step at 28 ms median, seen in CI) the run misses
    # more deadlines than the deploy allows and exits 3, saying so: the count is what is tested
    assert rc == 0 or (rc == 3 and "deadline misses (the deploy allows" in out + err), out + err
    res = json.loads((run_dir / "results.json").read_text())
    r = res["controllers"]["reshaping"]
    log = np.load(run_dir / "run_log.npz")
    assert r["steps"] == log["t"].shape[0] > 150  # of 200 periods (a stale one is not acted on)
    # every one of the 200 ticks that had no command within T of its due time is a miss
    on_time = int(np.sum(log["lateness_ms"] <= 1e3 * 0.05))
    assert res["deadline_misses"] == 200 - on_time
    # it tracks: a robot standing still on this 20 mm circle would be ~28 mm off (RMS)
    assert r["rmse_mm"] < 3.0
    _no_process_left(run_dir)


def test_realtime_controller_without_a_sensor_faults_naming_it(tmp_path):
    """No plant, so no tip is ever measured: the controller commands nothing and stops the
    run with a FAULT that says what never came."""
    deploy, _ = _deploy(tmp_path, start=("model_worker", "controller", "motor_driver"),
                        duration_s=5.0, controller__first_input_timeout_s=3.0)
    run_dir = tmp_path / "no-sensor"
    rc, out, err = _finish(_launch(deploy, run_dir, "--mode", "realtime"))
    assert rc == 1
    assert "no tip measurement within 3 s" in out + err
    res = json.loads((run_dir / "results.json").read_text())
    assert res["controllers"]["reshaping"]["steps"] == 0
    assert res["driver_states"] == ["DISABLED"]  # never commanded
    _no_process_left(run_dir)


def test_killed_model_worker_work_moves_to_the_others(tmp_path):
    # 200 lockstep steps (a few seconds); the worker dies early in the run; every batch of a
    # step is spread over the workers
    deploy, _ = _deploy(tmp_path, duration_s=10.0, controller__min_remote_rows=1)
    run_dir = tmp_path / "kill-worker"
    proc = _launch(deploy, run_dir)
    log = run_dir / "logs" / "controller.log"
    _wait_for(lambda: log.exists() and "running" in log.read_text(), 120, "the run to start")
    time.sleep(0.2)
    pids = json.loads((run_dir / "pids.json").read_text())
    os.kill(pids["worker0"], signal.SIGKILL)
    rc, out, err = _finish(proc)
    res = json.loads((run_dir / "results.json").read_text())
    assert rc == 0, out + err
    assert res["controllers"]["reshaping"]["steps"] == 200
    text = log.read_text()
    assert "worker0" in text and ("re-sending" in text or "is gone" in text)
    _no_process_left(run_dir)


def test_killed_controller_driver_holds_and_launcher_names_it(tmp_path):
    deploy, _ = _deploy(tmp_path, duration_s=20.0)
    run_dir = tmp_path / "kill-controller"
    proc = _launch(deploy, run_dir, "--mode", "realtime")
    log = run_dir / "logs" / "controller.log"
    _wait_for(lambda: log.exists() and "running" in log.read_text(), 120, "the run to start")
    time.sleep(3.0)
    pids = json.loads((run_dir / "pids.json").read_text())
    os.kill(pids["controller"], signal.SIGKILL)
    rc, out, err = _finish(proc)
    assert rc != 0
    assert "service controller died" in out + err
    res = json.loads((run_dir / "results.json").read_text())
    fault = res["driver_fault"]
    assert fault is not None and "watchdog" in fault["reason"]
    period = 0.005
    watchdog = load_deploy(str(deploy)).motor_driver.watchdog_s
    assert 0.0 < fault["hold_since_s"] - fault["last_command_s"] <= watchdog + period + 0.002
    _no_process_left(run_dir)


def test_garbage_on_every_key_is_rejected_while_the_run_goes_on(tmp_path, lockstep_runs):
    import zenoh

    from ctr_common.runtime.bus import BusConfig, open_session
    from ctr_common.runtime.keys import Keys
    from ctr_common.runtime.messages import JointState, TipMeasurement, encode

    # an open bus ([bus] security = "none"): with the run's credentials on, an outsider
    # cannot connect at all (tests/test_security.py); here the services' own checks are tried
    deploy, port = _deploy(tmp_path, duration_s=1.5, bus__security="none")
    run_dir = tmp_path / "garbage"
    proc = _launch(deploy, run_dir)
    log = run_dir / "logs" / "controller.log"
    _wait_for(lambda: log.exists() and "alive" in log.read_text(), 120, "the services")
    keys = Keys("ctr1")
    # a joint state: the plant and the controller decode every one they get (the driver's
    # command inbox decodes only the newest of a burst, so most of a flood is dropped unread)
    good_js = encode(JointState(q=np.zeros(6), setpoint=np.zeros(6)))
    wrong_version = good_js.replace(b'"v":2', b'"v":9')
    nan_tip = encode(TipMeasurement(tip=np.zeros(3))).replace(
        np.zeros(3).tobytes(), np.full(3, np.nan).tobytes())
    payloads = [b"", b"\x00garbage\xff", wrong_version, nan_tip, b"CTR\x01" + b"\xff" * 40]
    cfg = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    with open_session(cfg) as s:
        for _ in range(20):
            for key in (keys.servo_jp, keys.measured_js, keys.measured_cp, keys.run_control):
                for p in payloads:
                    s.put(key, p)
            for w in ("worker0", "worker1"):
                for p in payloads[:3]:
                    list(s.get(keys.solve(w), payload=p, timeout=1.0,
                               target=zenoh.QueryTarget.ALL))
            time.sleep(0.05)
    rc, out, err = _finish(proc)
    assert rc == 0, out + err
    logs = {p.stem: p.read_text() for p in (run_dir / "logs").glob("*.log")}
    for service in ("controller", "plant", "motor_driver", "worker0"):
        assert "rejected" in logs[service], service
    assert "version 9 not supported" in "".join(logs.values())
    assert "non-finite" in "".join(logs.values())
    # the run is not disturbed: same numbers as the clean lockstep run
    a, b = np.load(run_dir / "run_log.npz"), np.load(lockstep_runs[0] / "run_log.npz")
    assert np.array_equal(a["x_true"], b["x_true"])
    _no_process_left(run_dir)


def test_hil_lockstep_through_the_emulator_matches_the_sim_backend(tmp_path, lockstep_runs):
    """`ctr launch deploy/hil.toml`: the serial driver on the emulated board over a real pty."""
    deploy, _ = _deploy(tmp_path, base="hil", duration_s=1.5)
    run_dir = tmp_path / "hil"
    rc, out, err = _finish(_launch(deploy, run_dir))
    assert rc == 0, out + err
    hil_log = np.load(run_dir / "run_log.npz")
    sim_log = np.load(lockstep_runs[0] / "run_log.npz")
    # the joints the plant followed are the board's encoder readings: quantised to 1 um and
    # 3e-5 rad, so the runs agree to the quantisation, not to the bit
    dq = np.abs(hil_log["q"] - sim_log["q"])
    assert dq[:, :3].max() < 2e-5 and dq[:, 3:].max() < 2e-3
    assert not np.array_equal(hil_log["q"], sim_log["q"])
    r_hil = json.loads((run_dir / "results.json").read_text())["controllers"]["reshaping"]
    r_sim = json.loads((lockstep_runs[0] / "results.json").read_text())["controllers"][
        "reshaping"]
    assert abs(r_hil["rmse_mm"] - r_sim["rmse_mm"]) < 0.05
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "FAULT" not in drv, drv
    _no_process_left(run_dir)


def test_lockstep_through_the_rendered_cameras(tmp_path, lockstep_runs):
    """The default deploy: the loop closes through two rendered cameras and triangulation;
    run again with the services as peers (same passwords and access rules), bit for bit the
    same, each service announced once linked directly to the 7 others."""
    dirs = []
    for i in range(2):
        deploy, _ = _deploy(tmp_path, cameras=True, duration_s=4.0,
                            **({"bus__mode": "peer"} if i else {}))
        run_dir = tmp_path / f"cams{i}"
        rc, out, err = _finish(_launch(deploy, run_dir))
        assert rc == 0, out + err
        _no_process_left(run_dir)
        dirs.append(run_dir)
    logs = sorted((dirs[1] / "logs").glob("*.log"))
    assert len(logs) == 8
    for log in logs:
        assert re.search(r"alive as \S+ \(lockstep mode, linked to 7 peers\)",
                         log.read_text()), log.name
    assert "linked to" not in (dirs[0] / "logs" / "controller.log").read_text()  # client mode
    a, b = (np.load(d / "run_log.npz") for d in dirs)
    for key in ("x_true", "x_measured", "q"):
        assert np.array_equal(a[key], b[key]), key  # seeded rendering noise: bit for bit
    res = json.loads((dirs[0] / "results.json").read_text())
    ideal = json.loads((lockstep_runs[0] / "results.json").read_text())
    r, ri = res["controllers"]["reshaping"], ideal["controllers"]["reshaping"]
    assert r["steps"] == 80
    assert res["measurement_rmse_mm"] < 0.3  # camera measurement against the true tip
    # a 4 s run is the study's 18 s circle cut short, and tracks as the long run does (the
    # circle's period is the trajectory's, not the run's: before, 4 s raced round it at 4.5x)
    assert r["rmse_mm"] < 2.0
    n = ri["steps"]  # the ideal-sensor run's 1.5 s are the first 30 ticks of this one
    np.testing.assert_allclose(a["x_desired"][:n], np.load(
        lockstep_runs[0] / "run_log.npz")["x_desired"], rtol=0, atol=1e-12)
    print(f"cameras: tracking RMSE {r['rmse_mm']:.3f} mm (ideal sensor, 1.5 s: "
          f"{ri['rmse_mm']:.3f}), measurement RMSE {res['measurement_rmse_mm']:.3f} mm")
    tri = (dirs[0] / "logs" / "triangulation.log").read_text()
    m = re.search(r"published (\d+) tips, refused (\d+)", tri)
    # the 80 ticks of the run (and the plant's state after the last command, if it is
    # rendered before the stop), none refused
    assert m is not None and int(m.group(1)) >= 80 and int(m.group(2)) == 0, tri
    assert (dirs[0] / "camera_0.json").exists() and (dirs[0] / "camera_1.json").exists()
    # the merged recording opens with both camera images in its layout
    from rerun.chunk import RrdReader

    reader = RrdReader(dirs[0] / "run.rrd")
    origins = set()
    for bp in reader.blueprints():
        for c in reader.stream(store=bp):
            batch = c.to_record_batch()
            for name in batch.schema.names:
                if name.endswith(":origin") or name.endswith("space_origin"):
                    origins.update(str(v) for v in batch.column(name).to_pylist()[0])
    assert {"/cameras/0", "/cameras/1"} <= origins, origins


def test_the_tip_check_stays_quiet_on_a_healthy_run(lockstep_runs):
    drv = (lockstep_runs[0] / "logs" / "motor_driver.log").read_text()
    m = re.search(r"tip check: (\d+) tips, the farthest ([\d.]+) mm", drv)
    assert m is not None and int(m.group(1)) >= 29, drv
    assert 0.0 < float(m.group(2)) < 10.0  # the model's own error, far below the bounds
    print(f"healthy run: {m.group(1)} tips, the farthest {m.group(2)} mm from the model")
