"""The paper's laws as published (literal) beside the safe ones, and the metrics every run
reports: eq. 17 violations with their depth, isotropy in SI and mm units, of C^T Jc, margins."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ctr_common.control import manipulability as um
from ctr_common.control.limits import eq17_violation_m, model_only_limits
from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.kinematics import jacobian
from ctr_common.model.mechanics import Model
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM

Q0 = np.array(KHADEM.start_q)


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(KHADEM)


def test_isotropy_in_mm_is_the_si_isotropy_of_a_jacobian_differenced_in_mm(model):
    """J differenced directly in mm (tip in mm, translations stepped in mm, rotations in rad)
    has the isotropy that isotropy_mm computes from the SI Jacobian."""
    q = Q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.8, -0.6])
    J = jacobian(model, q)
    h_mm, h_rad = 0.02, 2e-4
    sol = model.solve(q)
    cols = []
    for i in range(6):
        step = np.zeros(6)
        step[i] = 1e-3 * h_mm if i < 3 else h_rad
        tp = 1e3 * model.solve(q + step, guess=sol.guess).tip
        tm = 1e3 * model.solve(q - step, guess=sol.guess).tip
        cols.append((tp - tm) / (2 * (h_mm if i < 3 else h_rad)))
    J_mm = np.array(cols).T
    assert um.isotropy_mm(J) == pytest.approx(um.isotropy(J_mm), rel=1e-4)
    assert abs(um.isotropy_mm(J) - um.isotropy(J)) > 0.01  # the units really matter


def test_lambda_scales_the_ume_and_nothing_else(model):
    """A scalar Lambda scales mu by Lambda^2. With the desired size frozen from mu at the
    start (the default), the cost, its gradient and the command cannot depend on it; with a
    given size they do. Isotropies and J, C never do."""
    x = model.solve(Q0).tip
    xd = x + np.array([0.001, 0.0, 0.0])
    reps = {}
    for lam in (0.0015, 1.0, 100.0):
        st = Steering(model, SteeringConfig(stiffness_n_per_m=lam))
        reps[lam] = st.step(Q0, x, xd, np.zeros(3))
    a, b = reps[1.0], reps[100.0]
    np.testing.assert_allclose(b.mu, 1e4 * a.mu, rtol=1e-12)
    np.testing.assert_array_equal(a.J, b.J)
    assert a.isotropy_ume == pytest.approx(b.isotropy_ume, rel=1e-12)
    assert a.cost == pytest.approx(b.cost, abs=1e-12)
    np.testing.assert_allclose(a.q_cmd, reps[0.0015].q_cmd, rtol=0, atol=1e-10)
    fixed = {lam: Steering(model, SteeringConfig(stiffness_n_per_m=lam, mu_scale=1e-6)).step(
        Q0, x, xd, np.zeros(3)) for lam in (1.0, 100.0)}
    assert abs(fixed[1.0].cost - fixed[100.0].cost) > 1.0


def test_model_only_limits_keep_what_the_model_needs_and_drop_eq17():
    relaxed = model_only_limits(KHADEM)
    beta = np.array([-0.2858, -0.2025, -0.0945])
    assert KHADEM.within_limits(beta) and relaxed.within_limits(beta)
    touching = np.array([-0.2858, -0.2025, -0.2025])  # bases 2 and 3 touch: eq. 17 says no
    assert not KHADEM.within_limits(touching) and relaxed.within_limits(touching)
    assert eq17_violation_m(KHADEM, touching) == pytest.approx(0.010)
    assert not relaxed.within_limits(np.array([-0.2, -0.25, -0.1]))  # bases out of order
    assert not relaxed.within_limits(np.array([-0.2, -0.1, 0.001]))  # past the entry point
    assert eq17_violation_m(KHADEM, beta) == 0.0


@pytest.fixture(scope="module")
def circle_runs():
    """The study's circle (18 s) by the plain Jacobian law, literal and safe, both in SI (the
    safe law then runs at its speed caps)."""
    traj = study_circle(KHADEM)
    base = Scenario(trajectory=traj, duration_s=18.0, controller=SteeringConfig(metric="si"))
    return {safe: run_closed_loop(base.with_law("jacobian", safe=safe), KHADEM)
            for safe in (True, False)}


def test_a_literal_run_counts_its_eq17_violations_and_a_safe_one_makes_none(circle_runs):
    for safe, log in circle_runs.items():
        s = summarize(log)
        done = log["steps_done"]
        depth_mm = np.array([1e3 * eq17_violation_m(KHADEM, q[:3]) for q in log["q"][:done]])
        assert s["limit_violations"] == int(np.sum(depth_mm > 0))
        assert s["max_violation_mm"] == pytest.approx(float(depth_mm.max()), abs=1e-12)
        if safe:
            assert s["limit_violations"] == 0 and s["speed_limited_steps"] > 0
        else:
            assert s["limit_violations"] > 0 and s["max_violation_mm"] > 0.5
            assert s["speed_limited_steps"] == 0
        assert s["min_margin"] == pytest.approx(float(np.nanmin(log["margin"][:done])))
        assert 0 < s["isotropy_ume_min"] <= s["isotropy_ume_mean"] < 1


def test_safe_and_literal_commands_differ_only_where_a_limit_acts(model):
    """Away from every limit and below the speed caps, the literal law commands exactly what
    the safe one does."""
    x = model.solve(Q0).tip
    xd = x + np.array([0.0002, 0.0, 0.0])
    cfg = SteeringConfig(law="jacobian")
    safe = Steering(model, cfg).step(Q0, x, xd, np.zeros(3))
    literal = Steering(model, replace(cfg, safe=False)).step(Q0, x, xd, np.zeros(3))
    assert not safe.clamped and not safe.speed_limited
    np.testing.assert_array_equal(safe.q_cmd, literal.q_cmd)


def test_experiment_snap_the_literal_jacobian_law_really_snaps(tmp_path):
    """`ctr experiment snap` on one plant: the literal Jacobian law winds tube 2 against tube 3
    going round the insertion axis and the plant snaps (a real jump of its tip)."""
    import json
    import subprocess
    import sys

    run = tmp_path / "snap"
    p = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "snap", "--trials",
                        "1", "--controller", "jacobian_literal", "--no-record", "--no-progress",
                        "--run-dir", str(run)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    res = json.loads((run / "results.json").read_text())
    summary, row = res["summary"], res["rows"]["jacobian_literal"]
    assert summary["jacobian_literal_snaps"] == row["snaps"] >= 1
    assert summary["reshaping_snaps"] is None  # not run
    assert summary["paper_isotropy"] == {"reshaping": 0.0401, "jacobian": 0.0101, "dls": 0.007}
    one = res["runs"]["jacobian_literal"]["1"]
    assert one["snap_jumps_mm"][0] > 10.0 and 20.0 < one["snap_times_s"][0] < 40.0
    assert row["min_margin"] < 0.1  # the margin warned of it: it fell towards the fold
    assert (run / "fig8_tracking_literal.png").stat().st_size > 20_000


def test_safe_reshaping_does_not_snap_on_the_snap_circle():
    from ctr_common.sim.experiments import snap_circle

    sc = Scenario(trajectory=snap_circle(KHADEM), duration_s=40.0,
                  controller=SteeringConfig(law="reshaping"))
    s = summarize(run_closed_loop(sc, KHADEM))
    assert s["steps"] == 800 and s["snaps"] == 0 and s["limit_violations"] == 0
    assert s["min_margin"] > 0.05
    # with the defaults (the speed metric, the filter at 0.1) it also follows the circle (in
    # SI it ended 62 mm off); the literal law of the same scenario is the paper's, in SI
    assert s["rmse_mm"] < 2.0, s["rmse_mm"]
    assert sc.controller.metric == "speed"
    assert sc.with_law("jacobian", safe=False).controller.metric == "si"


def test_the_stability_filter_stops_the_safe_jacobian_law_short_of_the_snap():
    """Beyond the paper: a safe law that sees the model's margin. Without the filter the safe
    Jacobian law in SI snaps on the snap circle (plant seed 1); with it the model's margin
    stays at the floor, the plant's stays clear of zero, and nothing snaps. (In the speed
    metric this law does not snap there, filter or not: test_in_the_speed_metric_...)"""
    from ctr_common.sim.experiments import snap_circle

    traj = snap_circle(KHADEM)
    out = {}
    for floor in (0.0, 0.3):
        sc = Scenario(trajectory=traj, duration_s=40.0,
                      controller=SteeringConfig(law="jacobian", min_margin=floor, metric="si"))
        out[floor] = summarize(run_closed_loop(sc, KHADEM))
    assert out[0.0]["snaps"] >= 1 and out[0.0]["stability_limited_steps"] == 0
    held = out[0.3]
    assert held["snaps"] == 0 and held["stability_limited_steps"] > 0
    assert held["min_model_margin"] >= 0.3 - 1e-9 and held["min_margin"] > 0.1


def test_the_stability_filter_only_ever_commands_within_eq17(model):
    """Shortened or held, the filtered command satisfies eq. 17, even when the set-point it
    starts from does not: the nominal model's filter (uncertainty 0), and the robust one,
    which also slides the step, and keeps the least margin over its plausible plants."""
    q_twisted = Q0 + np.array([0.0, 0.0, 0.0, 0.0, 2.6, 0.0])  # margin well below 1
    x = model.solve(q_twisted).tip
    xd = x + np.array([0.004, 0.004, 0.0])  # a step that would lower the margin
    bad_set = q_twisted.copy()
    bad_set[2] = bad_set[1] + 0.005  # tube 3's base only 5 mm from tube 2's: outside eq. 17
    reps = {}
    for name, q_set in (("held", q_twisted), ("bad set-point", bad_set)):
        st = Steering(model, SteeringConfig(law="jacobian", min_margin=0.99, metric="si",
                                            uncertainty=0.0))
        reps[name] = rep = st.step(q_twisted, x, xd, np.zeros(3), q_set=q_set)
        assert KHADEM.within_limits(rep.q_cmd[:3]), name
        assert rep.predicted_margin >= min(0.99, rep.margin) - 1e-12, name
        robust = Steering(model, SteeringConfig(law="jacobian", min_margin=0.99, metric="si"))
        r = robust.step(q_twisted, x, xd, np.zeros(3), q_set=q_set)
        assert KHADEM.within_limits(r.q_cmd[:3]), name
        assert r.robust_margin < r.margin
        assert r.predicted_robust_margin >= min(0.99, r.robust_margin) - 1e-12, name
    held = reps["held"]
    assert [e.kind.value for e in held.stability] == ["stability"]
    assert str(held.stability[0]).startswith("held") and np.array_equal(held.q_cmd, q_twisted)


def test_in_the_speed_metric_the_null_space_motion_is_a_share_of_the_speed_limits():
    """With joint speeds in units of the speed limits (SteeringConfig metric "speed"), the
    reshaping law's null-space part never takes more than upsilon of a joint's limit, moves
    the tip by nothing to first order, and vanishes with upsilon (then the law is the
    Jacobian law of the same metric)."""
    from ctr_common.control.laws import ControlGains, jacobian_law, reshaping_law

    model = Model(KHADEM)
    q = np.array(KHADEM.start_q, float)
    J = jacobian(model, q)
    D = (0.025,) * 3 + (1.5,) * 3
    rng = np.random.default_rng(5)
    x = model.solve(q).tip
    for _ in range(5):
        grad = rng.normal(size=6) * 10.0 ** rng.uniform(-3, 3)
        xd = x + rng.normal(size=3) * 1e-3
        for ups in (0.05, 0.5):
            g = ControlGains(upsilon=ups, joint_scale=D)
            task = jacobian_law(J, x, xd, np.zeros(3), g)
            null = reshaping_law(J, x, xd, np.zeros(3), g, grad) - task
            assert np.max(np.abs(null) / np.array(D)) <= ups * (1 + 1e-9)
            assert np.linalg.norm(J @ null) <= 1e-9 * np.linalg.norm(null) + 1e-15
        g0 = ControlGains(upsilon=0.0, joint_scale=D)
        assert np.allclose(reshaping_law(J, x, xd, np.zeros(3), g0, grad),
                           jacobian_law(J, x, xd, np.zeros(3), g0), atol=1e-15)


def test_the_literal_reshaping_law_in_the_speed_metric_needs_no_caps():
    """The study circle, 6 s: in SI the literal reshaping law asks for hundreds of times the
    speed limits and runs its bases into each other (10 mm inside eq. 17's spacing, as far as
the model allows); in the speed
    metric its joints stay under
    half their limits, inside eq. 17, and it tracks within 2 mm (measured: 18 s, RMSE 59.9 mm
    in SI against 1.48 mm)."""
    cap = np.array([0.025] * 3 + [1.5] * 3)
    out = {}
    for metric in ("si", "speed"):
        cfg = SteeringConfig(law="reshaping", safe=False, metric=metric)
        sc = Scenario(trajectory=study_circle(KHADEM), duration_s=6.0, plant_seed=1,
                      controller=cfg)
        log = run_closed_loop(sc, KHADEM)
        q = log["q"][: log["steps_done"]]
        share = np.max(np.abs(np.diff(q, axis=0)) / (cap * cfg.period_s))
        out[metric] = (share, summarize(log))
    share, s = out["si"]
    assert share > 10.0 and s["max_violation_mm"] > 5.0
    share, s = out["speed"]
    assert share < 0.5 and s["limit_violations"] == 0 and s["rmse_mm"] < 2.0
    print(f"literal reshaping, 6 s: SI {out['si'][0]:.0f}x the caps, RMSE "
          f"{out['si'][1]['rmse_mm']:.1f} mm; speed metric {share:.2f}x, {s['rmse_mm']:.2f} mm")


def test_in_the_speed_metric_the_snap_circle_is_tracked_without_a_snap():
    """The snap experiment's circle (2 laps, plant seed 1), where the literal Jacobian law
    snaps in SI: in the speed metric the safe reshaping law (filter at 0.1) and the literal
    Jacobian law both go round within 2 mm and never snap (measured with this seed: 0.33 and
    0.31 mm); the plant's margin comes down to 0.11 on the way (0.04-0.05 with seeds 2, 3).
    The safe law with the robust margin (the default uncertainty 0.15) keeps the plant's
    margin above 0.2, sliding along the fold of its plausible plants (0.47 mm)."""
    from ctr_common.sim.experiments import snap_circle

    for law, safe in (("reshaping", True), ("jacobian", False)):
        cfg = SteeringConfig(law=law, safe=safe, metric="speed", min_margin=0.1)
        sc = Scenario(trajectory=snap_circle(KHADEM), duration_s=40.0, plant_seed=1,
                      controller=cfg)
        s = summarize(run_closed_loop(sc, KHADEM))
        assert s["snaps"] == 0 and s["rmse_mm"] < 2.0 and s["limit_violations"] == 0, (law, s)
        if safe:  # the robust margin kept it away from the fold
            assert s["min_margin"] > 0.2 and s["stability_limited_steps"] > 0
        else:  # it did pass near a fold (the study circle: >= 0.98)
            assert s["min_margin"] < 0.2
