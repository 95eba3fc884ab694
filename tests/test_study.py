"""The `ctr study` and `ctr simulate` commands, run as real processes, and what they write."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ctr_common.runtime.telemetry import read_entities, read_timelines
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import ROWS

KEYS = ("rmse_mm", "max_error_mm", "isotropy_min", "isotropy_mean", "snaps", "limit_clamps",
        "step_ms_median")


def _ctr(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_study_writes_results_figures_and_recordings(tmp_path: Path):
    run = tmp_path / "study"
    p = _ctr("study", "circle", "--duration", "1.0", "--run-dir", str(run), "--also-upsilon")
    assert p.returncode == 0, p.stderr
    res = json.loads((run / "results.json").read_text())
    sc = res["scenario"]
    assert sc["duration_s"] == 1.0 and sc["period_s"] == 0.05
    assert sc["circle"]["radius_mm"] == 20.0
    # the safe rows in the default metric, the literal rows (the paper's laws) in SI
    assert sc["metric"] == {"safe": "speed", "literal": "si"} and sc["min_margin"] == 0.1
    steps = round(sc["duration_s"] / sc["period_s"])
    assert steps == 20
    assert set(res["controllers"]) == set(ROWS)  # no extra upsilon run
    runs = np.load(run / "runs.npz")
    md = (run / "results.md").read_text()
    for name in ROWS:
        r = res["controllers"][name]
        assert r["safe"] == (not name.endswith("_literal"))
        assert r["steps"] == steps and r["completed"] and r["stopped"] == ""
        arrays = {k.split("/", 1)[1]: runs[k] for k in runs.files if k.startswith(f"{name}/")}
        assert arrays["error_m"].shape == (steps,) and np.all(np.isfinite(arrays["error_m"]))
        np.testing.assert_allclose(arrays["t"], np.arange(steps) * sc["period_s"], atol=1e-12)
        # the logged error is the distance between the desired and the true tip
        np.testing.assert_allclose(
            arrays["error_m"], np.linalg.norm(arrays["x_desired"] - arrays["x_true"], axis=1),
            rtol=0, atol=1e-12)
        # results.json holds the figures of merit of the saved run, not other numbers
        snaps = [SimpleNamespace(t_s=t, tip_jump_m=1e-3 * j)
                 for t, j in zip(r["snap_times_s"], r["snap_jumps_mm"], strict=True)]
        log = {**arrays, "steps_done": r["steps"], "snap_events": snaps,
               "stopped": r["stopped"], "deadline_misses": 0}  # none in a lockstep run
        again = summarize(log)
        assert set(KEYS) | {"speed_limited_steps", "steps", "completed"} <= set(again)
        for key, value in again.items():
            both_nan = (isinstance(value, float) and math.isnan(value)
                        and isinstance(r[key], float) and math.isnan(r[key]))
            assert value == r[key] or both_nan, (name, key, r[key], value)
        assert r["rmse_mm"] == pytest.approx(1e3 * np.sqrt(np.mean(arrays["error_m"] ** 2)),
                                             rel=1e-12)
        assert r["snaps"] == len(r["snap_times_s"]) == len(r["snap_jumps_mm"])
        assert all(0 < s < sc["duration_s"] for s in r["snap_times_s"])
        if r["safe"]:  # (a literal law may snap even in this short run)
            assert r["snaps"] == 0 and r["limit_clamps"] == 0
        assert 0 < r["isotropy_min"] <= r["isotropy_mean"] < 1
        # the circle starts at the initial tip: only the plant's perturbation separates them
        assert arrays["error_m"][0] < 2e-3
        # results.md shows those numbers
        assert (f"| {name} | {r['rmse_mm']:.2f} | {r['max_error_mm']:.2f} | "
                f"{r['isotropy_min']:.4f} / {r['isotropy_mean']:.4f} | ") in md
        assert (f"| {r['min_margin']:.3f} / {r['min_model_margin']:.3f} | {r['snaps']} | "
                f"{r['limit_violations']} ({r['max_violation_mm']:.2f}) | {r['limit_clamps']} | "
                f"{r['speed_limited_steps']} | {r['cost_mean']:.4f} | "
                f"{r['step_ms_median']:.2f} | yes |") in md
        # a safe law never leaves eq. 17; the margins are those of the saved arrays
        if r["safe"]:
            assert r["limit_violations"] == 0 and r["max_violation_mm"] == 0.0
        assert r["min_margin"] == np.nanmin(arrays["margin"]) > 0
    # 1 s of the 18 s circle (the lap is the trajectory's own, a shorter run only cuts it
    # short): the first ~7 mm of it. A tip that stood still would be ~4 mm off (RMS); every
    # controller follows it to a fraction of that
    assert sc["circle"]["period_s"] == 18.0
    ref = runs["reshaping/x_desired"]
    still_mm = 1e3 * np.sqrt(np.mean(np.sum((ref - runs["reshaping/x_true"][0]) ** 2, axis=1)))
    assert 3.0 < still_mm < 5.0
    for name in ROWS:
        # DLS at the paper's damping (relative to sigma_max in the speed metric) crawls along
        # J's weak directions: it closes the start error more slowly than the others
        share = 0.75 if name == "dls" else 0.3
        assert res["controllers"][name]["rmse_mm"] < share * still_mm, name
    for fig in ("fig3_tracking.png", "fig4_joints.png", "fig3_tracking_literal.png",
                "fig4_joints_literal.png"):
        assert (run / fig).stat().st_size > 20_000
    ents = read_entities(run / "reshaping.rrd")
    for e in ("world/tip/true", "world/tip/desired", "world/tubes/1", "world/tubes/3",
              "world/ume", "plots/isotropy", "plots/tip_error_mm", "plots/joints/beta_1"):
        assert e in ents, e
    assert ents["world/tip/true"] >= 20
    assert {"tick", "sim_time"} <= read_timelines(run / "reshaping.rrd")["world/tip/true"]


def test_simulate_runs_and_rejects_bad_arguments(tmp_path: Path):
    p = _ctr("simulate", "--controller", "jacobian", "--duration", "0.5", "--no-progress",
             "--run-dir", str(tmp_path / "sim"))
    assert p.returncode == 0, p.stderr
    assert "jacobian: RMSE" in p.stdout
    assert "jacobian" in json.loads((tmp_path / "sim" / "results.json").read_text())[
        "controllers"]
    bad = _ctr("simulate", "--duration", "-1")
    assert bad.returncode == 2 and "must be > 0" in bad.stderr
    bad = _ctr("simulate", "--controller", "pid")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
