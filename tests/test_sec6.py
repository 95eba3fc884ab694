"""`ctr experiment step | track | force` as real processes: what they write, that their figures
of merit are the ones recomputed from the saved arrays, that they repeat bit for bit, and that
the springs act in the loop."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctr_common.control.trajectories import Step
from ctr_common.model.mechanics import Model
from ctr_common.runtime.telemetry import read_text_log
from ctr_common.sim.sec6 import run_experiment
from ctr_common.sim.trials import reachable
from tests.builders import KHADEM

SHORT = {"step": ["--trials", "2", "--duration", "1.5"],
         "track": ["--trials", "1", "--duration", "1.5"],
         "force": ["--trials", "1", "--levels", "2", "--hold", "1.0"]}
SUMMARY_KEYS = {"step": ("mean_error_mm",), "track": ("rmse_mm", "max_error_mm"),
                "force": ("improvement_pct", "trials")}


def _ctr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.mark.parametrize("which", ["step", "track", "force"])
def test_experiment_writes_its_results_figures_and_recordings(tmp_path: Path, which):
    run = tmp_path / which
    p = _ctr("experiment", which, "--run-dir", str(run), *SHORT[which])
    assert p.returncode == 0, p.stderr
    assert "100.0 %" in p.stderr  # the progress bar reached its end
    res = json.loads((run / "results.json").read_text())
    for key in SUMMARY_KEYS[which]:
        assert key in res["summary"] and isinstance(res["summary"][key], int | float)
    md = (run / "results.md").read_text()
    assert "| this model | paper |" in md
    figure = {"step": "fig6_step.png", "track": "fig7_tracking.png", "force": "fig9_force.png"}
    assert (run / figure[which]).stat().st_size > 10_000
    names = [t["name"] for t in res["trials"]]
    first = {"step": "final_error_mm", "track": "rmse_mm", "force": "capability_n"}[which]
    for t in res["trials"]:
        # each trial's recording ends with its metrics in the event log
        texts = [text for _tick, _level, text in read_text_log(run / f"{t['name']}.rrd")]
        value = t[first] if first in t else t["run"][first]
        assert f"{t['name']}: " in texts[-1] and f"{first} {value:.4g}" in texts[-1], texts
    arrays = np.load(run / "runs.npz")
    if which == "step":
        # the mean final error is the mean over trials of |x_d - x| at each trial's last step
        finals = [1e3 * np.linalg.norm(arrays[f"{n}/x_desired"][-1] - arrays[f"{n}/x_true"][-1])
                  for n in names]
        assert res["summary"]["mean_error_mm"] == pytest.approx(np.mean(finals), rel=1e-12)
        # a real step: the tip starts 10-25 mm from the target and ends much closer
        for n in names:
            start = np.linalg.norm(arrays[f"{n}/x_desired"][0] - arrays[f"{n}/x_true"][0])
            assert 0.010 <= start <= 0.025
        # (standing still would leave the whole step as the error)
        assert res["summary"]["mean_error_mm"] < 0.5 * min(t["step_mm"] for t in res["trials"])
    if which == "track":
        err = np.concatenate([np.linalg.norm(arrays[f"{n}/x_desired"] - arrays[f"{n}/x_true"],
                                             axis=1) for n in names])
        assert res["summary"]["rmse_mm"] == pytest.approx(1e3 * np.sqrt(np.mean(err**2)),
                                                          rel=1e-12)
        assert res["summary"]["max_error_mm"] == pytest.approx(1e3 * err.max(), rel=1e-12)
        # tracking, not standing still at the start tip
        still = np.concatenate([np.linalg.norm(arrays[f"{n}/x_desired"]
                                               - arrays[f"{n}/x_true"][0], axis=1)
                                for n in names])
        assert res["summary"]["rmse_mm"] < 0.3 * 1e3 * np.sqrt(np.mean(still**2))
        assert set(res["summary"]["kinds"]) == {"line", "sinusoid", "helix"}
    if which == "force":
        assert res["summary"]["trials"] == 1 and len(names) == 2
        anchor = 1e-3 * np.array(res["trials"][0]["anchor_mm"])
        for t in res["trials"]:
            f, x = arrays[f"{t['name']}/force"], arrays[f"{t['name']}/x_true"]
            # the spring acts in the loop: the plant's force is K (anchor - tip) at every step
            np.testing.assert_allclose(f, 154.0 * (anchor - x), rtol=0, atol=1e-9)
            # the capability is the largest force at the end of a level held (0.5 mm)
            k_ends = [round(i * 1.0 / 0.05) - 1 for i in (1, 2)]
            e = np.linalg.norm(arrays[f"{t['name']}/x_desired"] - x, axis=1)
            held = [float(np.linalg.norm(f[k])) for k in k_ends if e[k] <= 0.5e-3]
            assert t["capability_n"] == pytest.approx(max(held, default=0.0), rel=1e-12)
            # the staircase stretches the spring: more force at each level
            assert 0.0 < t["level_force_n"][0] < t["level_force_n"][1]
        jac, res_ = (t["capability_n"] for t in res["trials"])
        expected = 100.0 * (res_ / jac - 1.0) if jac > 0 else float("inf")
        assert res["summary"]["improvement_pct"] == pytest.approx(expected)


@pytest.mark.parametrize("which, kw", [
    ("step", {"trials": 1, "duration_s": 1.0}),
    ("track", {"trials": 1, "duration_s": 1.0}),
    ("force", {"trials": 1, "levels": 2, "hold_s": 0.5}),
])
def test_experiments_repeat_bit_for_bit(tmp_path: Path, which, kw):
    a = run_experiment(which, tmp_path / "a", record=False, figures=False, progress=False, **kw)
    b = run_experiment(which, tmp_path / "b", record=False, figures=False, progress=False, **kw)
    assert json.dumps(a["summary"]) == json.dumps(b["summary"])
    ra, rb = np.load(tmp_path / "a" / "runs.npz"), np.load(tmp_path / "b" / "runs.npz")
    timing = ("step_ms",)
    for key in ra.files:
        if key.split("/")[1] not in timing:
            np.testing.assert_array_equal(ra[key], rb[key], err_msg=key)


def test_the_metric_and_filter_reach_every_trial(tmp_path: Path):
    """--metric and --min-margin are every trial's: the same step trial in SI is another run
    (the speed metric is the default), and a bad floor is a one-line error."""
    kw = {"trials": 1, "duration_s": 1.0, "record": False, "figures": False, "progress": False}
    a = run_experiment("step", tmp_path / "a", **kw)
    b = run_experiment("step", tmp_path / "b", metric="si", min_margin=0.3, **kw)
    assert (a["scenario"]["metric"], a["scenario"]["min_margin"]) == ("speed", 0.1)
    assert (b["scenario"]["metric"], b["scenario"]["min_margin"]) == ("si", 0.3)
    qa = np.load(tmp_path / "a" / "runs.npz")["step-00/q"]
    qb = np.load(tmp_path / "b" / "runs.npz")["step-00/q"]
    assert np.abs(qa - qb).max() > 1e-4
    p = _ctr("experiment", "step", "--min-margin", "1.5", "--run-dir", str(tmp_path / "x"))
    assert p.returncode == 2 and "min_margin" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_reachability_of_drawn_targets():
    model = Model(KHADEM)
    q0 = np.array(KHADEM.start_q)
    x0 = model.solve(q0).tip
    near = Step(start=x0, target=x0 + np.array([0.0, 0.012, 0.0]))
    far = Step(start=x0, target=x0 + np.array([0.0, 0.0, 0.2]))  # beyond full insertion
    assert reachable(model, q0, near, 0.0)
    assert not reachable(model, q0, far, 0.0)


def test_bad_experiment_arguments_are_one_line_and_exit_2(tmp_path: Path):
    for args in (["step", "--trials", "0"], ["force", "--controller", "jacobian"],
                 ["track", "--duration", "-1"], ["force", "--levels", "0"],
                 ["snap", "--controller", "pid"]):
        p = _ctr("experiment", *args, "--run-dir", str(tmp_path / "x"))
        assert p.returncode == 2, (args, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr


@pytest.mark.parametrize("which, args, kw", [
    ("step", ["--trials", "1", "--duration", "1.0"], {"trials": 1, "duration_s": 1.0}),
    ("force", ["--trials", "1", "--levels", "1", "--hold", "1.0"],
     {"trials": 1, "levels": 1, "hold_s": 1.0}),
])
def test_a_trial_through_the_system_is_the_in_process_trial(tmp_path: Path, which, args, kw):
    """--deploy runs each trial as a launch of the deploy file (here: every service its own
    process on a Zenoh bus, the plant's ideal sensor): the same trial, bit for bit, springs
    and force task included."""
    from tests.test_system import _deploy, _no_process_left

    deploy, _ = _deploy(tmp_path)
    p = _ctr("experiment", which, "--run-dir", str(tmp_path / "sys"), "--deploy", str(deploy),
             *args)
    assert p.returncode == 0, p.stdout + p.stderr
    ref = run_experiment(which, tmp_path / "ref", record=False, figures=False, progress=False,
                         **kw)
    res = json.loads((tmp_path / "sys" / "results.json").read_text())
    sys_, inp = np.load(tmp_path / "sys" / "runs.npz"), np.load(tmp_path / "ref" / "runs.npz")
    for t in res["trials"]:
        for key in ("x_true", "x_desired", "x_measured", "q", "force"):
            np.testing.assert_array_equal(sys_[f"{t['name']}/{key}"], inp[f"{t['name']}/{key}"],
                                          err_msg=f"{t['name']}/{key}")
        folder = tmp_path / "sys" / t["name"]
        assert (folder / "run.rrd").exists() and (folder / "trial.toml").exists()
        _no_process_left(folder)
    for key in SUMMARY_KEYS[which]:
        assert res["summary"][key] == ref["summary"][key]
