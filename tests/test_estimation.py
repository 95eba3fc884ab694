"""Online estimation of the moduli (docs/model.md §9): convergence on a real closed-loop run,
and every kind of bad data (a camera glitch, a stalled sensor, a snapped plant, a plant outside
the bounds, inconsistent data, malformed input)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ctr_common.control.estimation import (
    EstimatorConfig,
    ModuliEstimator,
    scale_free_basis,
    solve_rows_in_process,
)
from ctr_common.model.mechanics import Model
from ctr_common.runtime.settings import ControllerConfig, EstimatorTable
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.estimate_experiment import observability, true_theta
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM, two_tube_robot

NOISE_M = 5e-4


@pytest.fixture(scope="module")
def run():
    """A lap of the study circle on plant 1 (+-10 %), tip noise 0.5 mm: the estimate
    experiment's first plant."""
    sc = Scenario(trajectory=study_circle(KHADEM), duration_s=18.0, plant_seed=1,
                  perturbation=0.10, noise_std_m=NOISE_M, sensor_seed=1001)
    log = run_closed_loop(sc, KHADEM)
    K = log["steps_done"]
    assert K == 360 and not log["snap_events"]
    return log


def _feed(est, log, upto=None):
    K = log["steps_done"] if upto is None else upto
    return [est.update(log["q"][k], log["x_measured"][k], k) for k in range(K)]


def test_the_estimate_converges_on_a_seeded_plant(run):
    obs = observability(KHADEM, run["q"][:run["steps_done"]], every=10)
    dirs = np.array(obs["directions"])
    assert obs["relative"][-1] < 1e-6                      # the uniform scale: unobservable
    np.testing.assert_allclose(np.abs(dirs[-1]), 1 / math.sqrt(6), atol=1e-4)
    th = true_theta(KHADEM, run["true_robot"])
    est = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M))
    before = dirs[:4] @ (est.theta - th)
    ups = _feed(est, run)
    after = dirs[:4] @ (est.theta - th)
    assert np.linalg.norm(before[:3]) > 0.05
    # the three strong combinations to a tenth, the fourth (10x weaker) included to a quarter
    assert np.linalg.norm(after[:3]) < np.linalg.norm(before[:3]) / 10, (before, after)
    assert np.linalg.norm(after) < np.linalg.norm(before) / 4, (before, after)
    assert sum(u.accepted for u in ups) >= 350
    half = len(ups) // 2
    nominal, guess, nom_err, est_err = Model(KHADEM), None, [], []
    for k in range(half, len(ups)):
        sol = nominal.solve(run["q"][k], guess=guess)
        guess = sol.guess
        nom_err.append(np.linalg.norm(sol.tip - run["x_true"][k]))
        est_err.append(np.linalg.norm(ups[k].predicted_tip_m - run["x_true"][k]))
    assert np.median(est_err) < 0.25 * np.median(nom_err), (np.median(est_err),
                                                             np.median(nom_err))
    e, g = est.multipliers()
    assert e.shape == g.shape == (3,)
    assert est.robot().tubes[0].young_modulus_pa == pytest.approx(
        KHADEM.tubes[0].young_modulus_pa * e[0])
    np.testing.assert_allclose(est.predicted_tip(run["q"][-1]), ups[-1].predicted_tip_m,
                               atol=2e-3)
    assert abs(np.ones(6) @ est.theta) < 1e-12            # the scale held at the prior
    assert not [ev for ev in est.events if ev[0] == "WARN"]


def test_a_50_mm_camera_glitch_is_rejected_and_the_estimate_does_not_move(run):
    est = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M))
    _feed(est, run, upto=40)
    theta = est.theta.copy()
    k = 40
    u = est.update(run["q"][k], run["x_measured"][k] + np.array([0.05, 0.0, 0.0]), k)
    assert not u.accepted and u.reason == "jump"
    assert u.innovation_m[0] > 0.045
    assert "glitch" in est.events[-1][1]
    np.testing.assert_array_equal(est.theta, theta)
    u = est.update(run["q"][k + 1], run["x_measured"][k + 1], k + 1)
    assert u.accepted                                      # the next good one is taken
    fresh = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M))
    u = fresh.update(run["q"][0], run["x_measured"][0] + np.array([0.0, 0.05, 0.0]), 0)
    assert not u.accepted and u.reason == "outlier" and u.nis > 1e3   # no track yet: the gate
    np.testing.assert_array_equal(fresh.theta, np.zeros(6))


def test_a_stalled_sensor_makes_no_update(run):
    est = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M))
    _feed(est, run, upto=10)
    theta, cov = est.theta.copy(), est.covariance.copy()
    u = est.update(run["q"][10], run["x_measured"][9], 9)
    assert not u.accepted and u.reason == "stalled" and u.solves == 0
    assert "stalled" in est.events[-1][1]
    np.testing.assert_array_equal(est.theta, theta)
    np.testing.assert_array_equal(est.covariance, cov)


def test_a_snapped_plants_jump_is_rejected():
    """A two-tube plant past its bifurcation (lambda 1.2) snaps on a full turn; the model,
    bounded within 2 % of a design below it (lambda 0.95), cannot."""
    nominal = two_tube_robot(0.95 * math.pi**2 / 4)
    plant = Model(nominal.with_moduli([1.0, 1.0], [0.79, 0.79]))
    cfg = EstimatorConfig(uncertainty=0.02, max_deviation=0.02, gate_nis=1e6,
                          diverged_nis=1e6)
    est = ModuliEstimator(nominal, cfg)
    sol = plant.solve([0.0, 0.0, 0.0, 0.0])
    reasons, snap_k = [], None
    for k, a in enumerate(np.linspace(0.0, 2 * math.pi, 181)[:110]):
        sol = plant.solve([0.0, 0.0, 0.0, a], guess=sol.guess)
        if sol.snapped:
            snap_k = k
            assert sol.tip_jump > 0.015
        reasons.append(est.update([0.0, 0.0, 0.0, a], sol.tip, k).reason)
    assert snap_k is not None
    assert reasons[snap_k] == "jump" and reasons[snap_k + 1] == "snap"
    assert set(reasons[:snap_k]) <= {"accepted", "model"}
    assert any(lvl == "WARN" and "snapped" in text for lvl, text in est.events)
    lo, hi = cfg.bounds
    assert np.all(est.theta >= lo) and np.all(est.theta <= hi)


def test_the_estimate_never_leaves_its_bounds_on_a_plant_40_percent_off(run):
    cfg = EstimatorConfig(noise_std_m=NOISE_M, max_deviation=0.3)
    lo, hi = cfg.bounds
    plant = Model(KHADEM.with_moduli([1.4, 0.6, 1.4], [0.6, 1.4, 1.0]))
    est = ModuliEstimator(KHADEM, cfg)
    guess, seen_edge = None, False
    for k in range(0, run["steps_done"], 2):
        sol = plant.solve(run["q"][k], guess=guess)
        assert sol.converged
        guess = sol.guess
        est.update(run["q"][k], sol.tip, k)
        assert np.all(est.theta >= lo) and np.all(est.theta <= hi), est.theta
        e, g = est.multipliers()
        assert np.all(e > 0) and np.all(g > 0)
        seen_edge |= bool(np.any(np.isclose(est.theta, lo, atol=1e-3)
                                 | np.isclose(est.theta, hi, atol=1e-3)))
    assert seen_edge                                        # the box did hold it


def test_inconsistent_data_falls_back_to_nominal_with_a_warning(run):
    """An 8 mm offset along the insertion axis, which no moduli explain: rejections in a row
    reset the estimate; with the gate open, a tip alternating +-4 mm resets it through the
    mean NIS over the window."""
    offset = np.array([0.0, 0.0, 0.008])
    est = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M, max_rejections=10))
    reasons = [est.update(run["q"][k], run["x_measured"][k] + offset, k).reason
               for k in range(15)]
    assert reasons[:9] == ["outlier"] * 9 and reasons[9] == "diverged"
    assert "diverged" in reasons
    assert any(lvl == "WARN" and "rejections in a row" in text for lvl, text in est.events)
    np.testing.assert_array_equal(est.theta, np.zeros(6))
    est = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M, gate_nis=1e9, window=5,
                                                  diverged_nis=12.0))
    reasons = [est.update(run["q"][k], run["x_measured"][k] + 0.5 * offset * (-1) ** k,
                          k).reason for k in range(12)]
    assert "diverged" in reasons
    assert any(lvl == "WARN" and "mean NIS" in text for lvl, text in est.events)
    assert not est.confident


def test_a_pool_of_solvers_gives_the_same_numbers(run):
    """The sensitivity batches go through solve_rows: any solver with its signature (a pool
    of model workers) gives the same estimate."""
    batches = []

    def pool(rows):
        batches.append(rows.theta.shape)
        return solve_rows_in_process(rows)

    a = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M))
    b = ModuliEstimator(KHADEM, EstimatorConfig(noise_std_m=NOISE_M), solve_rows=pool)
    for k in range(5):
        ua = a.update(run["q"][k], run["x_measured"][k], k)
        ub = b.update(run["q"][k], run["x_measured"][k], k)
        assert ua.solves == ub.solves == 11
    np.testing.assert_array_equal(a.theta, b.theta)
    assert batches == [(10, 6)] * 5
    V = scale_free_basis(3)
    np.testing.assert_allclose(V.T @ V, np.eye(5), atol=1e-12)
    np.testing.assert_allclose(V.T @ np.ones(6), 0.0, atol=1e-12)


def test_bad_input_raises_a_clear_error():
    est = ModuliEstimator(KHADEM)
    q = np.array(KHADEM.start_q)
    with pytest.raises(ValueError, match="x_measured_m must be 3 finite"):
        est.update(q, [0.07, np.nan, 0.1], 0)
    with pytest.raises(ValueError, match="x_measured_m must be 3 finite"):
        est.update(q, [0.07, 0.1], 0)
    with pytest.raises(ValueError, match="q must be 6 finite"):
        est.update(q[:5], [0.07, 0.0, 0.1], 0)
    with pytest.raises(ValueError, match="uncertainty must be a finite number > 0"):
        EstimatorConfig(uncertainty=-0.1)
    with pytest.raises(ValueError, match="max_deviation must be < 1"):
        EstimatorConfig(max_deviation=1.2)
    with pytest.raises(ValueError, match="window must be >= 1"):
        EstimatorConfig(window=0)
    assert EstimatorConfig().prior_std == pytest.approx(0.15 / math.sqrt(3))


def test_the_deploy_table_builds_the_settings():
    assert EstimatorConfig.from_table(EstimatorTable()) == EstimatorConfig()
    cfg = EstimatorConfig.from_table(dataclasses.replace(EstimatorTable(), max_rejections=3),
                                     dataclasses.replace(ControllerConfig(), uncertainty=0.05))
    assert cfg.uncertainty == 0.05 and cfg.max_rejections == 3
    assert cfg.bounds == pytest.approx((math.log(0.7), math.log(1.3)))


def test_ctr_experiment_estimate_writes_its_results(tmp_path):
    run = tmp_path / "estimate"
    p = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "estimate",
                        "--trials", "1", "--duration", "2", "--run-dir", str(run),
                        "--no-record", "--no-progress"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    res = json.loads((run / "results.json").read_text())
    assert res["experiment"] == "estimate" and list(res["plants"]) == ["1"]
    s = res["summary"]
    assert s["tip_estimated_mm_2nd_half"]["median"] < s["tip_nominal_mm_2nd_half"]["median"]
    assert len(res["observability"]["singular_mm"]) == 6
    assert (run / "estimate.png").stat().st_size > 10_000
    assert "| **median** |" in (run / "results.md").read_text()
    p = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "estimate",
                        "--perturbation", "1.5", "--run-dir", str(tmp_path / "bad"),
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "perturbation in [0, 1)" in p.stderr
