"""A long realtime run: does every service's memory stay flat, and what do deadlines and
latency look like over it? (issue target: < 5 MB growth per service over 10 min)

    python benchmarks/soak.py [--minutes 10] [--cameras] [--period 0.05]

Runs `ctr launch` in realtime with recording on (the default deploy, cameras optional), samples
every process's resident memory (VmRSS, /proc) every 5 s by the PIDs the launcher writes, and
reports per process: RSS after the first minute (warm-up: compilation, caches, first
allocations), at the run's end (the last sample while the controller lives: after it the
launcher stops the services and merges the recordings, a peak printed apart), the growth
between, and the slope (MB/min, least squares over the samples after warm-up). Then the run's
deadline misses and the driver's messaging latency, and the machine's own stops
(platform_stalls.py's SCHED_FIFO probes run beside it): the longest gaps between two published
commands, each with how much of it the machine was stopped, so that a watchdog FAULT can be
told apart from the system's own slowness. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import math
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


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--period", type=float, default=0.05, help="control period (s)")
    ap.add_argument("--cameras", action="store_true", help="close the loop through cameras")
    ap.add_argument("--every", type=float, default=5.0, help="sampling interval (s)")
    ap.add_argument("--no-recording", action="store_true", help="services record no .rrd")
    args = ap.parse_args()
    cfg = load_deploy("sim")
    start = cfg.services.start if args.cameras else tuple(
        s for s in cfg.services.start if s not in ("camera", "triangulation"))
    duration = 60.0 * args.minutes
    # the circle goes round again: a 10 min run is 33 laps of the study's 18 s circle
    cfg = replace(cfg, run=replace(cfg.run, control_period_s=args.period, duration_s=duration,
                                   recording=not args.no_recording),
                  services=replace(cfg.services, start=start))
    tmp = Path(tempfile.mkdtemp(prefix="ctr-soak-"))
    deploy = tmp / "soak.toml"
    deploy.write_text(cfg.to_toml())
    run_dir = tmp / "run"
    probes = ps.start(tmp / "stalls")
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "launch", str(deploy),
                             "--mode", "realtime", "--run-dir", str(run_dir), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples: dict[str, list[tuple[float, float]]] = {}
    t_start = None
    try:
        while proc.poll() is None:
            time.sleep(args.every)
            log = run_dir / "logs" / "controller.log"
            if t_start is None:
                if log.exists() and "running" in log.read_text():
                    t_start = time.monotonic()
                continue
            try:
                pids = json.loads((run_dir / "pids.json").read_text())
            except (OSError, json.JSONDecodeError):
                continue
            pids["launcher"] = proc.pid
            t = time.monotonic() - t_start
            # "during the run": while the controller lives; the launcher then stops the
            # services and merges the recordings, which is no growth of the run's
            running = not math.isnan(rss_mb(pids.get("controller", -1)))  # (a zombie: NaN)
            for name, pid in pids.items():
                m = rss_mb(pid)
                if m == m:
                    samples.setdefault(name, []).append((t, m, running))
        proc.communicate()
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)
        ps.stop(probes)
    print(f"soak: {args.minutes:g} min realtime, T = {1e3 * args.period:g} ms, "
          f"{'cameras' if args.cameras else 'ideal sensor'}, recording "
          f"{'off' if args.no_recording else 'on'}; exit {proc.returncode}")
    print(f"{'process':<16}{'RSS @1 min':>12}{'RSS end':>10}{'growth':>9}{'MB/min':>9}")
    worst = 0.0
    for name, rows in sorted(samples.items()):
        a = np.array(rows, dtype=float)
        # after the first minute and while the controller runs (the launcher then merges the
        # recordings, which the run's growth is not; its peak is printed apart)
        warm = a[(a[:, 0] >= 60.0) & (a[:, 2] > 0)]
        after = a[(a[:, 0] >= 60.0) & (a[:, 2] == 0)]
        if len(warm) < 3:
            continue
        slope = np.polyfit(warm[:, 0] / 60.0, warm[:, 1], 1)[0]
        growth = warm[-1, 1] - warm[0, 1]
        worst = max(worst, growth)
        print(f"{name:<16}{warm[0, 1]:>10.1f}MB{warm[-1, 1]:>8.1f}MB{growth:>7.2f}MB"
              f"{slope:>9.3f}" + (f"   (after the run: up to {after[:, 1].max():.1f} MB)"
                                  if len(after) else ""))
    res = json.loads((run_dir / "results.json").read_text())
    s = next(iter(res["controllers"].values()))
    print(f"largest growth after warm-up: {worst:.2f} MB")
    print(f"steps {res['steps_run']} of {res['steps_planned']}, deadline misses "
          f"{res['deadline_misses']}, RMSE {s['rmse_mm']:.3f} mm, driver faults "
          f"{res['driver_faults']}, message: {res['message']}")
    drv = (run_dir / "logs" / "motor_driver.log").read_text().splitlines()
    print("\n".join(line.split(" INFO ")[-1] for line in drv if "latency" in line
                    or "transport" in line))
    stops, fifo = ps.machine_stops(tmp / "stalls")
    log = np.load(run_dir / "run_log.npz")
    wall = np.sort(log["wall_stamp"][np.isfinite(log["wall_stamp"])])
    if wall.size > 1:
        stopped = ps.stopped_within(stops, wall[0], wall[-1])
        longest = 1e3 * float((stops[:, 1] - stops[:, 0]).max()) if stops.size else 0.0
        print(f"machine stopped (every CPU at once{'' if fifo else '; probes not FIFO'}): "
              f"{stopped:.2f} s of {wall[-1] - wall[0]:.0f} s, longest {longest:.0f} ms")
        gaps = np.diff(wall)
        for k in np.argsort(gaps)[::-1][:3]:
            print(f"  gap of {1e3 * gaps[k]:.0f} ms between steered commands (holds are not "
                  f"in the run log) at "
                  f"{wall[k] - wall[0]:.1f} s: machine stopped "
                  f"{1e3 * ps.stopped_within(stops, wall[k], wall[k + 1]):.0f} ms of it")
    print(f"run folder: {run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
