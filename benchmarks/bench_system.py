"""The multiprocess system in realtime (issue targets: >= 99 % of 50 ms deadlines met; the
rate reached at T = 10 ms; measurement -> command transport p99 <= 5 ms).

    python benchmarks/bench_system.py [--runs 3]

Runs `ctr launch` (recording off) and reads results.json and the services' logs.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def launch(period: float, duration: float, workers: int, tmp: Path, tag: str,
           law: str = "reshaping") -> dict:
    text = (ROOT / "deploy" / "sim.toml").read_text()
    text = text.replace('law = "reshaping"', f'law = "{law}"')
    text = text.replace("recording = true", "recording = false")
    # the plant's ideal sensor: the control path alone (the rendered cameras are measured apart)
    text = text.replace('"motor_driver", "camera", "triangulation"]', '"motor_driver"]')
    text = text.replace("ideal_sensor = false", "ideal_sensor = true")
    text = text.replace("period_s = 0.05 ", f"period_s = {period} ")
    text = text.replace("model_workers = 0 ", f"model_workers = {workers} ")
    if workers == 0:
        text = text.replace('"plant", "model_worker", "controller"', '"plant", "controller"')
    deploy = tmp / f"{tag}.toml"
    deploy.write_text(text)
    run_dir = tmp / tag
    subprocess.run([sys.executable, "-m", "ctr_common.cli", "launch", str(deploy), "--mode",
                    "realtime", "--duration", str(duration), "--run-dir", str(run_dir),
                    "--quiet"], check=True, capture_output=True, timeout=600)
    res = json.loads((run_dir / "results.json").read_text())
    log = np.load(run_dir / "run_log.npz")
    ctrl = (run_dir / "logs" / "controller.log").read_text()
    drv = (run_dir / "logs" / "motor_driver.log").read_text()
    m1 = re.search(r"measurement transport ([\d.]+) ms median, ([\d.]+) ms p99", ctrl)
    m2 = re.search(r"command transport ([\d.]+) ms median, ([\d.]+) ms p99", drv)
    m3 = re.search(r"excluding compute ([\d.]+) ms median, ([\d.]+) ms p99", ctrl)
    steps = round(duration / period)
    done = int(log["step_ms"].shape[0])
    return {"period_ms": 1e3 * period, "steps_planned": steps, "steps_acted": done,
            "deadline_misses": res["deadline_misses"],
            "deadlines_met_pct": 100.0 * (1 - (res["deadline_misses"] + steps - done) / steps),
            "step_ms_median": float(np.median(log["step_ms"])),
            "step_ms_p99": float(np.percentile(log["step_ms"], 99)),
            "meas_transport_ms": (float(m1.group(1)), float(m1.group(2))) if m1 else None,
            "cmd_transport_ms": (float(m2.group(1)), float(m2.group(2))) if m2 else None,
            "pipeline_ms": (float(m3.group(1)), float(m3.group(2))) if m3 else None,
            "rate_hz": res["controllers"][law]["achieved_rate_hz"],
            "rmse_mm": res["controllers"][law]["rmse_mm"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="only T = 50 ms with workers")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for law, period, duration, workers in (
                ("reshaping", 0.05, 10.0, 2), ("reshaping", 0.05, 10.0, 0),
                ("reshaping", 0.01, 5.0, 2), ("reshaping", 0.01, 5.0, 0),
                ("jacobian", 0.01, 5.0, 2))[: 1 if args.quick else None]:
            rows = [launch(period, duration, workers, tmp, f"{law}-p{period}-w{workers}-{i}",
                           law) for i in range(args.runs)]
            met = [r["deadlines_met_pct"] for r in rows]
            print(f"{law:<9} T = {1e3 * period:4.0f} ms, {workers} workers: rate "
                  f"{np.median([r['rate_hz'] for r in rows]):5.1f} Hz, deadlines met "
                  f"{np.median(met):5.1f} % (runs {', '.join(f'{v:.1f}' for v in met)}), "
                  f"step {np.median([r['step_ms_median'] for r in rows]):.1f} ms median, "
                  f"p99 {np.median([r['step_ms_p99'] for r in rows]):.1f} ms; transport "
                  f"meas {rows[0]['meas_transport_ms']} cmd {rows[0]['cmd_transport_ms']}, "
                  f"measurement->command excl. compute {rows[0]['pipeline_ms']} "
                  f"(median, p99 ms); RMSE {np.median([r['rmse_mm'] for r in rows]):.2f} mm")


if __name__ == "__main__":
    main()
