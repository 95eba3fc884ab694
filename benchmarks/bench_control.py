"""Speed of one control step (issue target: reshaping step <= 10 ms median on one core).

    python benchmarks/bench_control.py [--steps N]

Runs each law along the study's circle on the perturbed plant (as `ctr study` does) and prints
the median compute time per step with its breakdown: nominal solve, kinematics (the batch of
perturbed solves: 18 rows for J and C, 234 with the exact UME gradient), manipulability
(mu, cost, d mu/d q, gradient) and the law (pseudo-inverse, limits).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.study import study_circle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    robot = Robot.default()
    out = {}
    for law in ("reshaping", "jacobian", "dls"):
        timings: list[dict] = []
        orig = Steering.step

        def timed(self, *a, _orig=orig, timings=timings, **kw):
            rep = _orig(self, *a, **kw)
            timings.append(rep.timings_ms)
            return rep

        Steering.step = timed  # collect the per-step breakdown of a real run
        try:
            sc = Scenario(trajectory=study_circle(robot), duration_s=args.steps * 0.05,
                          controller=SteeringConfig(law=law))
            run_closed_loop(sc, robot)
        finally:
            Steering.step = orig
        keys = timings[0].keys()
        out[law] = {k: float(np.median([t[k] for t in timings[10:]])) for k in keys}
        out[law]["total_p99"] = float(np.percentile([t["total"] for t in timings[10:]], 99))
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for law, r in out.items():
        print(f"{law:<10} total {r['total']:6.2f} ms (p99 {r['total_p99']:6.2f})  = model "
              f"{r['model']:.2f} + kinematics {r['kinematics']:.2f} + manipulability "
              f"{r['manipulability']:.2f} + law {r['law']:.2f}")
    print("target: reshaping total <= 10 ms median (paper: 50 ms period with BFGS)")


if __name__ == "__main__":
    main()
