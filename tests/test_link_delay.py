"""Delayed messages: every service of a realtime run reaches the launcher's router through
tests/delay_proxy.py, a TCP proxy whose latency the test sets while the run goes on.

A message's age is the time since it was sent, not since it arrived: a command or a
measurement that spent longer on the link than the loop allows must not be acted on, however
regularly such late messages keep coming (a uniformly slow link keeps every watchdog that
counts arrivals quiet). A short delay, on the other hand, must change nothing but the
latency the driver measures.
"""

from __future__ import annotations

import json
import time

import numpy as np

from tests.delay_proxy import DelayProxy
from tests.test_supervision import _started
from tests.test_system import _deploy, _finish, _launch, _no_process_left


def _run_through_proxy(tmp_path, tag: str, delay_s: float, after_s: float,
                       ramp_s: float = 0.0, duration_s: float = 8.0, cut_s: float = 0.0):
    """A realtime run (ideal sensor) whose services dial the router through a DelayProxy;
    ``after_s`` seconds into the run the delay starts growing to ``delay_s``, in steps of
    10 ms over ``ramp_s`` (0: at once). Every message crosses the proxy twice (sender to
    router, router to receiver). Returns (run folder, exit code, stdout, stderr, results,
    bytes forwarded). With ``cut_s``, the link is cut for that long instead, at ``after_s``."""
    deploy, port = _deploy(tmp_path, duration_s=duration_s)
    proxy = DelayProxy(("127.0.0.1", port))
    try:
        text = deploy.read_text().replace("connect = []",
                                          f'connect = ["tcp/127.0.0.1:{proxy.port}"]')
        assert f"127.0.0.1:{proxy.port}" in text
        deploy.write_text(text)
        run_dir = tmp_path / tag
        proc = _launch(deploy, run_dir, "--mode", "realtime")
        _started(run_dir)
        time.sleep(after_s)
        if cut_s > 0:
            proxy.cut(cut_s)
        else:
            steps = max(1, round(delay_s / 0.01)) if ramp_s > 0 else 1
            for i in range(1, steps + 1):
                proxy.delay_s = delay_s * i / steps
                time.sleep(ramp_s / steps)
        rc, out, err = _finish(proc, timeout=240)
    finally:
        proxy.close()
    res = json.loads((run_dir / "results.json").read_text())
    return run_dir, rc, out, err, res, proxy.forwarded


def test_a_link_slower_than_the_watchdog_is_a_fault_not_a_late_loop(tmp_path):
    """The link's delay grows from 0 to 0.2 s per crossing between 2 and 4 s into the run,
    10 ms at a time, so that messages never stop arriving for longer than ~20 ms: each is
    0.4 s old when it arrives, over the driver's 0.25 s watchdog and the controller's 0.1 s
    measurement age. The controller finds its joint states (and tips) too old to act on and
    sends nothing (a command that did arrive that late the driver would refuse:
    tests/test_bus.py); the driver's watchdog latches FAULT and holds. The run exits 1 naming
    the fault, and no joint left eq. 17. (Before messages carried their monotonic send time,
    ages ran from arrival: this run steered all its 160 steps on 0.4 s old measurements with
    no deadline missed, until the driver's tip check found the camera 20.9 mm from the model
    at the encoders.)"""
    run_dir, rc, out, err, res, fwd = _run_through_proxy(tmp_path, "slow-link", 0.2, 2.0,
                                                         ramp_s=2.0)
    r = res["controllers"]["reshaping"]
    print(f"0.4 s link age: exit {rc}, {res['steps_run']} of {res['steps_planned']} steps, "
          f"pauses {res['pause_reasons']}, driver faults {res['driver_fault_list']}, "
          f"message {res['message']!r}, {fwd / 1e6:.1f} MB through the proxy")
    assert fwd > 0
    assert rc == 1, out + err
    assert not res["completed"]
    reasons = [f["reason"] for f in res["driver_fault_list"]]
    assert reasons and "watchdog" in reasons[0], reasons
    # the controller stopped acting on what came late: held or sent nothing
    stale = sum(v for k, v in res["pause_reasons"].items() if k.startswith("stale"))
    assert stale >= 10, res["pause_reasons"]
    assert r["limit_violations"] == 0
    _no_process_left(run_dir)


def test_a_short_link_delay_changes_only_the_latency(tmp_path):
    """15 ms on the link for the whole run: a loop (tip to the controller, command to the
    driver) crosses it four times. The run completes with no FAULT, and the driver's measured
    loop latency is about the 60 ms the proxy adds, which shows the delay was really there."""
    run_dir, rc, out, err, res, _fwd = _run_through_proxy(tmp_path, "short-delay", 0.015, 0.0)
    assert rc in (0, 3), out + err  # complete; degraded only if misses pass the allowance
    assert res["completed"] and res["steps_run"] == res["steps_planned"], res["message"]
    r = res["controllers"]["reshaping"]
    lat = np.load(run_dir / "loop_latency.npy")[:, 1]
    med = float(np.median(lat[len(lat) // 4:]))
    print(f"15 ms link: exit {rc}, {res['steps_run']} steps, misses {res['deadline_misses']}, "
          f"RMSE {r['rmse_mm']:.3f} mm, loop latency median {med:.1f} ms")
    assert res["driver_faults"] == 0, res["driver_fault_list"]
    assert 55.0 < med < 120.0
    assert r["rmse_mm"] < 4.0 and r["limit_violations"] == 0
    _no_process_left(run_dir)


def test_a_link_cut_latches_a_fault_and_the_run_goes_on_to_its_end(tmp_path):
    """Every connection to the router severed, and refused for 0.3 s, 2 s into the run: what
    was on its way is lost, and the services reconnect (first retry after 0.1 s). No command
    for longer than the watchdog: the driver latches FAULT and holds. The launcher's token
    went with the link and came back, so no service stopped (each waits
    supervision.LAUNCHER_GRACE_S, 1 s, for it; before, a 0.5 s cut ended every service at
    once, and the run's message blamed the driver for dying). The run ends at its end with
    exit 1 naming the FAULT, nothing is left running, and no joint left eq. 17."""
    run_dir, rc, out, err, res, _ = _run_through_proxy(tmp_path, "cut", 0.0, 2.0, cut_s=0.3)
    r = res["controllers"]["reshaping"]
    print(f"link cut 0.3 s: exit {rc}, {res['steps_run']} of {res['steps_planned']} steps, "
          f"pauses {res['pause_reasons']}, driver faults {res['driver_fault_list']}, "
          f"stopped by {res.get('stopped_by')!r}")
    assert rc == 1, out + err
    reasons = [f["reason"] for f in res["driver_fault_list"]]
    assert reasons and "watchdog" in reasons[0], reasons
    assert "motor driver FAULT" in res["message"], res["message"]
    assert res["steps_run"] == res["steps_planned"]  # nobody stopped: the run went on
    assert res["pause_reasons"].get("driver FAULT", 0) > 50  # held, latched, to the end
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    assert "the launcher's token is back after" in drv, drv[-2000:]
    assert r["limit_violations"] == 0
    _no_process_left(run_dir)
