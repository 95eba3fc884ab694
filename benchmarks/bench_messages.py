"""Wire encoding: size and encode+decode time of the envelope against plain JSON.

    python benchmarks/bench_messages.py
"""

from __future__ import annotations

import json
import time

import numpy as np

from ctr_common.runtime import messages as m


def _json_round_trip(msg: m.Message) -> int:
    d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in vars(msg).items()}
    text = json.dumps(d)
    back = json.loads(text)
    for k, v in vars(msg).items():
        if isinstance(v, np.ndarray):
            np.asarray(back[k], dtype=v.dtype)
    return len(text)


def main() -> None:
    rng = np.random.default_rng(0)
    cases = {
        "joint command": m.JointCommand(q=rng.random(6), tick=1, t_sim=0.05),
        "tip measurement": m.TipMeasurement(tip=rng.random(3), tick=1),
        "solve request (234 rows)": m.SolveRequest(Q=rng.random((234, 6)),
                                                    F=rng.random((234, 3)),
                                                    starts=rng.random((234, 5)),
                                                    B=rng.random((5, 5))),
    }
    for name, msg in cases.items():
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            payload = m.encode(msg)
            m.decode(payload)
        size = len(payload)
        tb = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            size_j = _json_round_trip(msg)
        tj = (time.perf_counter() - t0) / n
        print(f"{name:<26} envelope {size:7d} B {1e6 * tb:8.1f} us   JSON {size_j:7d} B "
              f"{1e6 * tj:8.1f} us   ({size_j / size:.1f}x smaller, {tj / tb:.1f}x faster)")


if __name__ == "__main__":
    main()
