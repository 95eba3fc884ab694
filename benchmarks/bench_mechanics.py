"""Speed of the mechanics model (issue targets in brackets). Run by hand, on an idle machine:

    python benchmarks/bench_mechanics.py [--repeats N]

Prints medians (and p99) over many solves of control-like warm starts: each solve is
warm-started from the previous equilibrium of a random walk of the joints at the size of one
control step (0.2 mm, 0.01 rad), along a path that stays away from folds (margin > 0.2).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

import numpy as np

from ctr_common.model.mechanics import Model
from ctr_common.model.reference import ReferenceModel

START = np.array([-0.2858, -0.2025, -0.0945, math.pi / 2, math.pi / 2 + 0.8, math.pi / 2 - 0.6])
FORCE = np.array([0.05, -0.03, 0.02])


def walk(model: Model, steps: int, force: np.ndarray, seed: int = 0) -> list[np.ndarray]:
    """A random walk of control-step size that stays on the stable branch, away from folds."""
    rng = np.random.default_rng(seed)
    q = START.copy()
    sol = model.solve(q, force)
    path = []
    while len(path) < steps:
        dq = np.concatenate([rng.normal(0, 2e-4, 3), rng.normal(0, 1e-2, 3)])
        qn = q + dq
        try:
            s = model.solve(qn, force, guess=sol.guess)
        except ValueError:
            continue
        if not s.converged or s.margin < 0.2 or s.snapped:
            continue
        q, sol = qn, s
        path.append(q)
    return path


def time_warm(model: Model, path: list[np.ndarray], force: np.ndarray) -> np.ndarray:
    sol = model.solve(path[0], force)
    out = np.empty(len(path))
    for k, q in enumerate(path):
        t0 = time.perf_counter()
        sol = model.solve(q, force, guess=sol.guess)
        out[k] = time.perf_counter() - t0
    return out


def first_solve_seconds() -> float:
    code = ("import time; t=time.perf_counter(); from ctr_common.model.mechanics import Model; "
            "Model().solve([-0.2858,-0.2025,-0.0945,1.57,1.57,1.57]); "
            "print(time.perf_counter()-t)")
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout) for _ in range(5)]
    return float(np.median(runs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    model = Model()
    results: dict[str, float] = {}

    for name, force in (("unloaded", np.zeros(3)), ("loaded", FORCE)):
        path = walk(model, args.repeats, force)
        time_warm(model, path[:200], force)  # warm caches
        t = time_warm(model, path, force)
        results[f"warm_{name}_median_us"] = 1e6 * float(np.median(t))
        results[f"warm_{name}_p99_us"] = 1e6 * float(np.percentile(t, 99))

    # batch of 13: the Jacobian's central differences around one configuration
    base = model.solve(START)
    h = np.array([1e-5] * 3 + [1e-4] * 3)
    Q = np.vstack([START] + [START + s * h[k] * np.eye(6)[k] for k in range(6) for s in (1, -1)])
    model.solve_batch(Q, guess=base.guess)
    tb = []
    for _ in range(300):
        t0 = time.perf_counter()
        model.solve_batch(Q, guess=base.guess)
        tb.append(time.perf_counter() - t0)
    results["batch13_median_ms"] = 1e3 * float(np.median(tb))

    # the same warm-started solves with scipy solve_ivp + root (independent implementation)
    ref = ReferenceModel(model.robot, rtol=1e-8, atol=1e-10)
    path = walk(model, 20, np.zeros(3), seed=1)
    sols = [model.solve(q) for q in path]
    tr = []
    for k in range(1, len(path)):
        t0 = time.perf_counter()
        ref.solve(path[k], (0, 0, 0), sols[k - 1].guess.z)
        tr.append(time.perf_counter() - t0)
    results["scipy_warm_unloaded_median_ms"] = 1e3 * float(np.median(tr))
    results["speedup_vs_scipy"] = (results["scipy_warm_unloaded_median_ms"] * 1e3
                                   / results["warm_unloaded_median_us"])
    results["first_solve_new_process_s"] = first_solve_seconds()

    if args.json:
        print(json.dumps(results, indent=2))
        return
    r = results
    print(f"warm solve, unloaded  median {r['warm_unloaded_median_us']:7.1f} us  "
          f"p99 {r['warm_unloaded_p99_us']:7.1f} us   [<= 100 us, p99 <= 5x]")
    print(f"warm solve, tip force median {r['warm_loaded_median_us']:7.1f} us  "
          f"p99 {r['warm_loaded_p99_us']:7.1f} us   [<= 200 us, p99 <= 5x]")
    print(f"batch of 13           median {r['batch13_median_ms']:7.3f} ms               "
          "[<= 1.5 ms]")
    print(f"scipy solve_ivp+root  median {r['scipy_warm_unloaded_median_ms']:7.1f} ms  "
          f"-> speed-up x{r['speedup_vs_scipy']:.0f}")
    print(f"new process, first solve (cache warm) {r['first_solve_new_process_s']:.2f} s   "
          "[<= 1.5 s]")


if __name__ == "__main__":
    main()
