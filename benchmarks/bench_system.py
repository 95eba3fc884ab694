"""The multiprocess system in realtime (issue 12 targets: reshaping at T = 10 ms with >= 99 %
of deadlines met over 3 runs of 20 s, loop messaging latency p99 <= 3 ms, RMSE no worse than at
T = 50 ms; T = 5 ms and 4 ms reported).

    python benchmarks/bench_system.py [--runs 3] [--quick] [--cases a,b,...]

Runs `ctr launch` (recording off, the plant's ideal sensor) with the probes of
platform_stalls.py watching the machine, and reports every figure twice: on the wall clock,
and not counting the time the machine itself was stopped (every CPU stalled at once: a
virtual machine descheduled by its host). The second is what the software achieves; the
first is what this machine allowed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import platform_stalls as ps

from ctr_common.runtime.config import load_deploy


def launch(period: float, duration: float, workers: int, tmp: Path, tag: str,
           law: str = "reshaping", bus: str | None = None, priority: int = 10,
           min_remote_rows: int | None = None) -> dict:
    cfg = load_deploy("sim")
    bus = bus or cfg.bus.mode  # the shipped default (client mode); secured either way
    # the plant's ideal sensor: the control path alone (the rendered cameras are measured apart)
    start = tuple(s for s in cfg.services.start if s not in ("camera", "triangulation")
                  and (workers or s != "model_worker"))
    cfg = replace(cfg, bus=replace(cfg.bus, mode=bus),
                  run=replace(cfg.run, realtime_priority=priority, recording=False,
                              control_period_s=period),
                  controller=replace(cfg.controller, law=law, min_remote_rows=(
                      min_remote_rows or cfg.controller.min_remote_rows)),
                  services=replace(cfg.services, start=start, model_workers=workers),
                  # the plant measures at least once a period, the driver twice a period
                  plant=replace(cfg.plant, rate_hz=max(cfg.plant.rate_hz, 1.0 / period)),
                  motor_driver=replace(cfg.motor_driver, loop_period_s=min(
                      cfg.motor_driver.loop_period_s, 0.5 * period)))
    text = cfg.to_toml()
    deploy = tmp / f"{tag}.toml"
    deploy.write_text(text)
    run_dir = tmp / tag
    probe_dir = tmp / f"{tag}-stalls"
    probes = ps.start(probe_dir)
    try:
        p = subprocess.run([sys.executable, "-m", "services.cli", "launch", str(deploy),
                            "--mode", "realtime", "--duration", str(duration), "--run-dir",
                            str(run_dir), "--quiet"], capture_output=True, text=True,
                           timeout=600)
        if p.returncode not in (0, 1, 3):  # 1: a FAULT; 3: more deadline misses than allowed
            raise RuntimeError(f"{tag}: ctr launch exited {p.returncode}: {p.stderr[-2000:]}")
    finally:
        ps.stop(probes)
    res = json.loads((run_dir / "results.json").read_text())
    log = np.load(run_dir / "run_log.npz")
    stops, fifo = ps.machine_stops(probe_dir)
    if not fifo:
        print("warning: the stall probes could not run at SCHED_FIFO (not root?): the net "
              "figures also discount scheduling delays inside the machine", file=sys.stderr)
    # every planned tick: due on the wall clock, and when its command was published (NaN: none)
    steps = round(duration / period)
    wall0 = float(np.median(log["due_stamp"] - log["tick"] * period))
    due = wall0 + period * np.arange(steps)
    done = np.full(steps, np.nan)
    acted = log["tick"] < steps
    done[log["tick"][acted]] = due[log["tick"][acted]] + 1e-3 * log["lateness_ms"][acted]
    lat = np.load(run_dir / "loop_latency.npy")
    lat_net = lat[:, 1] - 1e3 * np.array([ps.stopped_within(stops, t - 1e-3 * v, t)
                                          for t, v in lat])
    t_run = (due[0], due[-1] + period)
    return {"steps_planned": steps, "steps_acted": int(acted.sum()),
            "met": ps.deadlines_met(due, done, period),
            "met_net": ps.deadlines_met(due, done, period, stops),
            "stopped_s": ps.stopped_within(stops, *t_run),
            "stops_over_T": int(np.sum((stops[:, 1] - stops[:, 0] > period)
                                       & (stops[:, 0] > t_run[0]) & (stops[:, 1] < t_run[1]))),
            "step_ms_median": float(np.median(log["step_ms"])),
            "step_ms_p99": float(np.percentile(log["step_ms"], 99)),
            "latency_ms": (float(np.median(lat[:, 1])), float(np.percentile(lat[:, 1], 99))),
            "latency_net_ms": (float(np.median(lat_net)), float(np.percentile(lat_net, 99))),
            "rate_hz": res["controllers"][law]["achieved_rate_hz"],
            "rmse_mm": res["controllers"][law]["rmse_mm"],
            "driver_faults": res["driver_faults"], "exit": p.returncode,
            "message": res.get("message", "")}


#: name -> (law, control period T (s), duration (s), model workers, min_remote_rows (None:
#: the deploy's; 1 spreads every batch over the workers), bus mode (None: the deploy's,
#: client; "peer": services linked directly), secured as the deploy (password))
CASES = {
    "reshaping-10ms": ("reshaping", 0.01, 20.0, 0, None, None),
    "reshaping-10ms-peer": ("reshaping", 0.01, 20.0, 0, None, "peer"),
    "reshaping-10ms-spread": ("reshaping", 0.01, 20.0, 2, 1, None),
    "reshaping-50ms": ("reshaping", 0.05, 20.0, 0, None, None),
    "reshaping-5ms": ("reshaping", 0.005, 20.0, 0, None, None),
    "reshaping-4ms": ("reshaping", 0.004, 20.0, 0, None, None),
    "jacobian-10ms": ("jacobian", 0.01, 20.0, 0, None, None),
}


def machine_speed_us() -> float:
    """Median warm solve (us) on this machine now: a yardstick for the figures, since this
    VM's speed drifts by 2x over minutes (106 us on a fast hour, 210 us on a slow one)."""
    from ctr_common.model.mechanics import Model
    model = Model()
    q = np.array(model.robot.start_q, dtype=float)
    sol = model.solve(q)
    ts = []
    for k in range(400):
        t0 = time.perf_counter()
        model.solve(q + 1e-6 * (k % 7), guess=sol.guess)
        ts.append(time.perf_counter() - t0)
    return 1e6 * float(np.median(ts))


def _med(rows: list[dict], key: str, i: int | None = None) -> float:
    return float(np.median([r[key] if i is None else r[key][i] for r in rows]))


def _each(rows: list[dict], key: str) -> str:
    return ", ".join(f"{r[key]:.1f}" for r in rows)


def _mean(rows: list[dict], key: str) -> float:
    """Mean over the runs: for the wall-clock deadlines, whose runs all plan the same ticks,
    the share of all the runs' ticks together (the issue's "over 3 runs")."""
    return float(np.mean([r[key] for r in rows]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="only the first case")
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all): "
                    + ", ".join(CASES))
    args = ap.parse_args()
    names = [c for c in args.cases.split(",") if c] or list(CASES)
    unknown = [c for c in names if c not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; choose from {list(CASES)}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for name in names[: 1 if args.quick else None]:
            law, period, duration, workers, spread, bus = CASES[name]
            speed = machine_speed_us()
            rows = [launch(period, duration, workers, tmp, f"{name}-{i}", law, bus=bus,
                           min_remote_rows=spread) for i in range(args.runs)]
            print(f"{name}: {law} T = {1e3 * period:.0f} ms, {workers} workers"
                  f"{' (every batch spread)' if spread == 1 else ''}, {args.runs} runs of "
                  f"{duration:.0f} s (medians unless said; each run in brackets); machine: a "
                  f"warm solve takes {speed:.0f} us now:")
            for r in rows:
                if r["exit"] != 0:
                    print(f"  a run exited {r['exit']}: {r['message'][:300]}")
            print(f"  deadlines met {_mean(rows, 'met'):.1f} % of all runs' ticks on the wall "
                  f"clock (median run {_med(rows, 'met'):.1f} %) [{_each(rows, 'met')}], "
                  f"{_mean(rows, 'met_net'):.1f} % not counting machine stops (mean of the runs) "
                  f"[{_each(rows, 'met_net')}]; the machine stopped "
                  f"{_med(rows, 'stopped_s'):.2f} s per run, "
                  f"{_med(rows, 'stops_over_T'):.0f} times longer than T")
            print(f"  rate {_med(rows, 'rate_hz'):.1f} Hz, step "
                  f"{_med(rows, 'step_ms_median'):.1f} ms median, p99 "
                  f"{_med(rows, 'step_ms_p99'):.1f} ms; RMSE {_med(rows, 'rmse_mm'):.2f} mm; "
                  f"driver watchdog holds {_med(rows, 'driver_faults'):.0f}")
            print(f"  loop messaging latency {_med(rows, 'latency_ms', 0):.2f} ms median, "
                  f"{_med(rows, 'latency_ms', 1):.2f} ms p99; not counting machine stops "
                  f"{_med(rows, 'latency_net_ms', 0):.2f} / "
                  f"{_med(rows, 'latency_net_ms', 1):.2f} ms", flush=True)


if __name__ == "__main__":
    main()
