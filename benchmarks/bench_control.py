"""Speed of one control step (issue 12 target: reshaping step <= 2.5 ms median on one core,
at least 3x faster than the differences path measured in the same run).

    python benchmarks/bench_control.py [--steps N]

Runs each law along the study's circle on the perturbed plant (as `ctr study` does) and prints
the median compute time per step with its breakdown: nominal solve, kinematics (J and C, and
for reshaping J and C around q for the derivative of mu), manipulability (mu, cost, d mu/d q,
gradient), the law (pseudo-inverse, limits) and the stability filter (one model solve).
Reshaping runs three ways: analytic J and C with the gradient along J's null space (the
default: 7 sensitivity rows), analytic along every joint (13 rows), and the central-difference
reference along every joint (252 solves). Each law also runs without the robust margin
(``/nominal``: ``uncertainty`` 0, the nominal model's margin alone); the stability part holds
the ensemble's solves (members at q and at the candidates), counted per step.
``--trajectory snap`` runs along the snap experiment's circle, near folds, where the filter
shortens and slides steps.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.experiments import snap_circle
from ctr_common.sim.study import study_circle


def run_case(robot: Robot, config: SteeringConfig, steps: int,
             trajectory: str = "study") -> list[dict]:
    """The per-step timings (and member solves) of one closed-loop run along the study's
    circle (or the snap experiment's)."""
    timings: list[dict] = []
    orig = Steering.step

    def timed(self, *a, _orig=orig, **kw):
        rep = _orig(self, *a, **kw)
        timings.append({**rep.timings_ms, "solves": rep.ensemble_solves})
        return rep

    Steering.step = timed  # collect the per-step breakdown of a real run
    traj = study_circle(robot) if trajectory == "study" else snap_circle(robot)
    try:
        sc = Scenario(trajectory=traj, duration_s=steps * 0.05, controller=config)
        run_closed_loop(sc, robot)
    finally:
        Steering.step = orig
    return timings[10:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100, help="steps per case and round")
    ap.add_argument("--rounds", type=int, default=3,
                    help="the cases run in turn this many times (this VM's speed drifts over "
                         "tens of seconds; interleaving keeps the ratios honest)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--trajectory", choices=("study", "snap"), default="study")
    args = ap.parse_args()
    robot = Robot.default()
    cases = {
        "reshaping": SteeringConfig(law="reshaping"),
        "reshaping/joints": SteeringConfig(law="reshaping", gradient="joints"),
        "reshaping/differences": SteeringConfig(law="reshaping", gradient="joints",
                                                kinematics="differences"),
        "jacobian": SteeringConfig(law="jacobian"),
        "dls": SteeringConfig(law="dls"),
        "reshaping/nominal": SteeringConfig(law="reshaping", uncertainty=0.0),
        "jacobian/nominal": SteeringConfig(law="jacobian", uncertainty=0.0),
        "dls/nominal": SteeringConfig(law="dls", uncertainty=0.0),
    }
    run_case(robot, cases["reshaping"], 20)  # warm-up: the first run of a process is slower
    timings: dict[str, list[dict]] = {name: [] for name in cases}
    ratios = []
    for _ in range(args.rounds):
        for name, config in cases.items():
            timings[name] += run_case(robot, config, args.steps, args.trajectory)
        last = {name: np.median([t["total"] for t in timings[name][-(args.steps - 10):]])
                for name in ("reshaping", "reshaping/differences")}
        ratios.append(last["reshaping/differences"] / last["reshaping"])
    out = {}
    for name, ts in timings.items():
        out[name] = {k: float(np.median([t[k] for t in ts])) for k in ts[0]}
        out[name]["total_p99"] = float(np.percentile([t["total"] for t in ts], 99))
    out["ratio_differences_over_default"] = [float(r) for r in ratios]
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for law, r in out.items():
        if law.startswith("ratio"):
            continue
        print(f"{law:<22} total {r['total']:6.2f} ms (p99 {r['total_p99']:6.2f})  = model "
              f"{r['model']:.2f} + kinematics {r['kinematics']:.2f} + manipulability "
              f"{r['manipulability']:.2f} + law {r['law']:.2f} + stability "
              f"{r['stability']:.2f} ({r['solves']:.0f} member solves)")
    print("reshaping: differences / default per round = "
          + ", ".join(f"{r:.2f}x" for r in ratios)
          + "; target: default <= 2.5 ms median and >= 3x faster")


if __name__ == "__main__":
    main()
