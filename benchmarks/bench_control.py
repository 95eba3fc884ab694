"""Speed of one control step (issue 12 target: reshaping step <= 2.5 ms median on one core,
at least 3x faster than the differences path measured in the same run).

    python benchmarks/bench_control.py [--steps N]

Runs each law along the study's circle on the perturbed plant (as `ctr study` does) and prints
the median compute time per step with its breakdown: nominal solve, kinematics (J and C, and
for reshaping J and C around q for the derivative of mu), manipulability (mu, cost, d mu/d q,
gradient), the law (pseudo-inverse, limits) and the stability filter (one model solve).
Reshaping runs three ways: analytic J and C with the gradient along J's null space (the
default: 7 sensitivity rows), analytic along every joint (13 rows), and the central-difference
reference along every joint (252 solves).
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
    cases = {
        "reshaping": SteeringConfig(law="reshaping"),
        "reshaping/joints": SteeringConfig(law="reshaping", gradient="joints"),
        "reshaping/differences": SteeringConfig(law="reshaping", gradient="joints",
                                                kinematics="differences"),
        "jacobian": SteeringConfig(law="jacobian"),
        "dls": SteeringConfig(law="dls"),
    }
    for law, config in cases.items():
        timings: list[dict] = []
        orig = Steering.step

        def timed(self, *a, _orig=orig, timings=timings, **kw):
            rep = _orig(self, *a, **kw)
            timings.append(rep.timings_ms)
            return rep

        Steering.step = timed  # collect the per-step breakdown of a real run
        try:
            sc = Scenario(trajectory=study_circle(robot), duration_s=args.steps * 0.05,
                          controller=config)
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
        print(f"{law:<22} total {r['total']:6.2f} ms (p99 {r['total_p99']:6.2f})  = model "
              f"{r['model']:.2f} + kinematics {r['kinematics']:.2f} + manipulability "
              f"{r['manipulability']:.2f} + law {r['law']:.2f} + stability "
              f"{r['stability']:.2f}")
    ratio = out["reshaping/differences"]["total"] / out["reshaping"]["total"]
    print(f"reshaping: differences / default = {ratio:.2f}x; target: default <= 2.5 ms median "
          "and >= 3x faster")


if __name__ == "__main__":
    main()
