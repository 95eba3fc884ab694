"""Cost of one online-estimation update (docs/benchmarks.md, Estimation).

    python benchmarks/bench_estimation.py [--repeat N]

Feeds a ModuliEstimator the joints and measured tips of closed-loop runs (the study circle,
18 s, and the snap circle, 40 s; plant 1 at +-10 %, tip noise 0.5 mm) and prints the median
and 90th percentile wall time of an update, the part spent in the sensitivity batch
(solve_rows) and the solves per update. Each run is fed once to warm up, then ``repeat``
times timed.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ctr_common.control.estimation import EstimatorConfig, ModuliEstimator, solve_rows_in_process
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.experiments import snap_circle
from ctr_common.sim.study import study_circle


def time_updates(robot: Robot, log: dict, repeat: int) -> dict:
    """Median and p90 update time (ms) over ``repeat`` feeds of one run log."""
    batch_ms: list[float] = []

    def timed_rows(rows):
        t0 = time.perf_counter()
        out = solve_rows_in_process(rows)
        batch_ms.append(1e3 * (time.perf_counter() - t0))
        return out

    total, solves = [], []
    K = int(log["steps_done"])
    for r in range(repeat + 1):
        est = ModuliEstimator(robot, EstimatorConfig(), solve_rows=timed_rows)
        batch_ms.clear()
        times = []
        for k in range(K):
            t0 = time.perf_counter()
            u = est.update(log["q"][k], log["x_measured"][k], k)
            times.append(1e3 * (time.perf_counter() - t0))
            solves.append(u.solves)
        if r:
            total += times
    return {"update_ms_median": float(np.median(total)),
            "update_ms_p90": float(np.percentile(total, 90)),
            "batch_ms_median": float(np.median(batch_ms)),
            "solves_median": float(np.median(solves)), "updates": len(total)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    robot = Robot.default()
    out = {}
    for name, traj, dur in (("study", study_circle(robot), 18.0),
                            ("snap", snap_circle(robot), 40.0)):
        log = run_closed_loop(Scenario(trajectory=traj, duration_s=dur, noise_std_m=5e-4),
                              robot)
        out[name] = time_updates(robot, log, args.repeat)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
