"""The `ctr study` and `ctr simulate` commands, run as real processes, and what they write."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ctr_common.telemetry import read_entities, read_timelines

KEYS = ("rmse_mm", "max_error_mm", "isotropy_min", "isotropy_mean", "snaps", "limit_clamps",
        "step_ms_median")


def _ctr(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ctr_common.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_study_writes_results_figures_and_recordings(tmp_path: Path):
    run = tmp_path / "study"
    p = _ctr("study", "circle", "--duration", "1.0", "--run-dir", str(run), "--also-upsilon")
    assert p.returncode == 0, p.stderr
    res = json.loads((run / "results.json").read_text())
    for name in ("reshaping", "jacobian", "dls"):
        for key in KEYS:
            assert key in res["controllers"][name], (name, key)
        assert res["controllers"][name]["steps"] == 20
    assert "| reshaping |" in (run / "results.md").read_text()
    for fig in ("fig3_tracking.png", "fig4_joints.png"):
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
