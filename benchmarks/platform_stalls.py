"""How often the machine itself stops running: a probe for the realtime benchmarks.

A virtual machine's vCPUs can be descheduled by the host, so a wall-clock deadline can be
missed by a program that was not running at all. This probe tells such stalls apart from the
program's own slowness: one tiny process per CPU, pinned to it at SCHED_FIFO priority (so that
no task of the guest can delay its wake-ups), sleeps 2 ms at a time and records every gap
between wake-ups longer than ``--threshold-ms``. A gap seen on *every* CPU at once is a time
when the whole machine was stopped; nothing inside it could have run. (Every wake-up costs
the programs under test a little: at 1 ms the system benchmark's control step took ~20 %
longer.)

    python benchmarks/platform_stalls.py [--seconds 20]    # probe an idle machine, print stats

Used by bench_system.py (:func:`start`, :func:`machine_stops`, :func:`stopped_within`).
Needs root (or CAP_SYS_NICE) for SCHED_FIFO; without it the probe runs at normal priority and
says so (its gaps then include scheduling delays inside the guest).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

THRESHOLD_MS = 4.0
SLEEP_S = 0.002


def probe(cpu: int, out: Path, seconds: float, threshold_ms: float) -> None:
    """Run on ``cpu`` for ``seconds`` (or until SIGTERM), write [[end, length_s], ...]."""
    import signal

    os.sched_setaffinity(0, {cpu})
    fifo = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except PermissionError:
        fifo = False
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    thr = threshold_ms * 1e-3
    gaps = []
    end = time.time() + seconds
    last = time.time()
    while not stop[0] and last < end:
        time.sleep(SLEEP_S)
        now = time.time()
        if now - last > thr + SLEEP_S:
            gaps.append((now, now - last - SLEEP_S))
        last = now
    out.write_text(json.dumps({"cpu": cpu, "fifo": fifo, "gaps": gaps}))


def start(out_dir: Path, seconds: float = 3600.0,
          threshold_ms: float = THRESHOLD_MS) -> list[subprocess.Popen]:
    """One probe process per CPU, writing ``out_dir/stalls_cpu<i>.json`` when stopped."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [subprocess.Popen([sys.executable, __file__, "--probe-cpu", str(c), "--out",
                              str(out_dir / f"stalls_cpu{c}.json"), "--seconds", str(seconds),
                              "--threshold-ms", str(threshold_ms)])
            for c in sorted(os.sched_getaffinity(0))]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        p.wait(timeout=10)


def machine_stops(out_dir: Path) -> tuple[np.ndarray, bool]:
    """Intervals (start, end) in wall-clock seconds when every CPU was stalled at once, and
    whether all probes ran at SCHED_FIFO."""
    runs = [json.loads(p.read_text()) for p in sorted(out_dir.glob("stalls_cpu*.json"))]
    if not runs:
        return np.zeros((0, 2)), False
    per_cpu = [np.array([(e - d, e) for e, d in r["gaps"]]).reshape(-1, 2) for r in runs]
    common = per_cpu[0]
    for other in per_cpu[1:]:
        common = _intersect(common, other)
    return common, all(r["fifo"] for r in runs)


def _intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = []
    for s, e in a:
        for s2, e2 in b:
            lo, hi = max(s, s2), min(e, e2)
            if hi > lo:
                out.append((lo, hi))
    return np.array(out).reshape(-1, 2)


def stopped_within(stops: np.ndarray, t0: float, t1: float) -> float:
    """Seconds of [t0, t1] during which the machine was stopped."""
    if stops.shape[0] == 0:
        return 0.0
    return float(np.clip(np.minimum(stops[:, 1], t1) - np.maximum(stops[:, 0], t0), 0.0,
                         None).sum())


def periodic_floor(period_s: float, work_s: float, seconds: float) -> np.ndarray:
    """A bare periodic loop: sleep until tick k, spin ``work_s``; returns (due, done) wall
    times of every tick. The share done before tick k + 1 is the best any controller with that
    much work can do here (:func:`deadlines_met`)."""
    n = int(seconds / period_s)
    t0 = time.monotonic()
    offset = time.time() - t0
    out = np.zeros((n, 2))
    for k in range(n):
        due = t0 + k * period_s
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        s = time.perf_counter()
        while time.perf_counter() - s < work_s:
            pass
        out[k] = due + offset, time.monotonic() + offset
    return out


def machine_time(t: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """Wall-clock times (s) on the machine's own clock: the time it was stopped before each
    is taken out (a time inside a stop maps to the stop's start)."""
    t = np.asarray(t, dtype=float)
    if stops.shape[0] == 0:
        return t.copy()
    out = np.full(t.shape, np.nan)
    ok = np.isfinite(t)
    out[ok] = [x - stopped_within(stops, -np.inf, x) for x in t[ok]]
    return out


def deadlines_met(due: np.ndarray, done: np.ndarray, period_s: float,
                  stops: np.ndarray | None = None) -> float:
    """Share (%) of ticks done within one period of being due (``done`` NaN: never done).

    With ``stops``, on the machine's own clock (:func:`machine_time`): the time it was stopped
    is not counted against a tick, and the ticks that fell due while it was stopped are one
    tick (the machine saw them come due at one instant; one command serves them all)."""
    due, done = np.asarray(due, float), np.asarray(done, float)
    if stops is None:
        return 100.0 * float(np.mean(done - due <= period_s))
    md, mc = machine_time(due, stops), machine_time(done, stops)
    ok = mc - md <= period_s
    group = np.concatenate([[0], np.cumsum(np.diff(md) > 1e-6)])
    met = np.zeros(group[-1] + 1, dtype=bool)
    np.logical_or.at(met, group, ok)
    return 100.0 * float(np.mean(met))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--threshold-ms", type=float, default=THRESHOLD_MS)
    ap.add_argument("--probe-cpu", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe_cpu is not None:
        probe(args.probe_cpu, Path(args.out), args.seconds, args.threshold_ms)
        return
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        t0 = time.time()
        procs = start(out, args.seconds, args.threshold_ms)
        # a bare 50 ms loop with 8 ms of work (the reshaping step) while the probes watch
        ticks = periodic_floor(0.05, 0.008, args.seconds - 1.0)
        for p in procs:
            p.wait()
        t1 = time.time()
        stops, fifo = machine_stops(out)
        lengths = 1e3 * (stops[:, 1] - stops[:, 0])
        print(f"machine stopped (every CPU at once, probes at "
              f"{'SCHED_FIFO' if fifo else 'normal priority'}): {len(lengths)} times in "
              f"{t1 - t0:.0f} s, {stopped_within(stops, t0, t1):.2f} s in all; longer than "
              f"10 / 30 / 50 / 100 ms: {(lengths > 10).sum()} / {(lengths > 30).sum()} / "
              f"{(lengths > 50).sum()} / {(lengths > 100).sum()}; longest "
              f"{lengths.max() if len(lengths) else 0:.0f} ms")
        print(f"a bare 50 ms loop with 8 ms of work met "
              f"{deadlines_met(ticks[:, 0], ticks[:, 1], 0.05):.1f} % of its deadlines, "
              f"{deadlines_met(ticks[:, 0], ticks[:, 1], 0.05, stops):.1f} % not counting "
              "the time the machine was stopped")


if __name__ == "__main__":
    main()
