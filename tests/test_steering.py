"""The controller step and the closed loop: convergence, null space, limits, stops, determinism."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from ctr_common.control import manipulability as um
from ctr_common.control.laws import ControlGains, ControlStop
from ctr_common.control.limits import LimitKind
from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.control.trajectories import Step
from ctr_common.model.kinematics import jacobian_and_compliance
from ctr_common.model.mechanics import Model
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM

Q0 = np.array(KHADEM.start_q)


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(KHADEM)


def _target(model: Model) -> np.ndarray:
    """A reachable target: the model's tip at a nearby configuration."""
    q = Q0 + np.array([0.004, 0.002, -0.003, 0.05, 0.3, -0.2])
    return model.solve(q, guess=model.solve(Q0).guess).tip


@pytest.mark.parametrize(("law", "steps", "dls_lambda"), [
    ("reshaping", 120, 0.5), ("jacobian", 120, 0.5),
    # the paper's lambda = 0.5 is large against this robot's singular values (0.01-1): DLS then
    # crawls along the weak directions; with 0.05 it converges like the others
    ("dls", 300, 0.05)])
def test_each_law_drives_the_error_to_zero_on_a_perfect_plant(model, law, steps, dls_lambda):
    target = _target(model)
    x0 = model.solve(Q0).tip
    sc = Scenario(trajectory=Step(start=x0, target=target, t_step=0.0),
                  controller=SteeringConfig(law=law, gains=ControlGains(dls_lambda=dls_lambda)),
                  duration_s=steps * 0.05, perturbation=0.0)
    log = run_closed_loop(sc, KHADEM)
    err = log["error_m"][: log["steps_done"]]
    assert not log["stopped"]
    assert err[0] > 5e-3  # the step is real
    assert err[-1] < 1e-6  # 1 um


def test_nullspace_term_does_not_move_the_tip_to_first_order(model):
    x = model.solve(Q0).tip
    xd = x + np.array([0.001, -0.001, 0.0005])
    reshaping = Steering(model, SteeringConfig(law="reshaping", metric="si"))
    jac = Steering(model, SteeringConfig(law="jacobian", metric="si"))
    r = reshaping.step(Q0, x, xd, np.zeros(3))
    j = jac.step(Q0, x, xd, np.zeros(3))
    assert np.linalg.norm(r.q_dot - j.q_dot) > 1e-3  # the null-space motion is there
    assert np.linalg.norm(r.J @ (r.q_dot - j.q_dot)) < 1e-10 * np.linalg.norm(r.q_dot - j.q_dot)


def test_cost_gradient_matches_differences_of_the_cost(model):
    """The whole gradient (gradient="joints") against differences of the cost; the default
    (along J's null space) is its projection on that null space, which is all eq. 7 uses."""
    q = np.array([-0.2858, -0.2025, -0.0945, 1.57, 2.07, 1.17])
    st = Steering(model, SteeringConfig(law="reshaping", gradient="joints"))
    x = model.solve(q).tip
    rep = st.step(q, x, x, np.zeros(3))
    projected = Steering(model, SteeringConfig(law="reshaping")).step(q, x, x, np.zeros(3))
    lim = KHADEM.translation_bounds
    mu_d = st.mu_desired

    def cost(qq):  # floored by 1e-6 of mu's own mean eigenvalue, which moves with q
        J, C, _ = jacobian_and_compliance(model, qq)
        mu = um.ume(um.constrained_jacobian(J, qq, lim), C, um.PAPER_LAMBDA)
        return um.cost(mu + 1e-6 * np.trace(mu) / 3 * np.eye(3), mu_d)

    h = np.array([2e-4] * 3 + [2e-3] * 3)
    fd = np.array([(cost(q + h[k] * e) - cost(q - h[k] * e)) / (2 * h[k])
                   for k, e in enumerate(np.eye(6))])
    np.testing.assert_allclose(rep.cost_grad, fd, rtol=1e-2, atol=1e-2 * np.abs(fd).max())
    P = np.eye(6) - np.linalg.pinv(rep.J) @ rep.J
    np.testing.assert_allclose(projected.cost_grad, P @ fd, rtol=0,
                               atol=1e-2 * np.abs(P @ fd).max())
    np.testing.assert_allclose(projected.q_cmd, rep.q_cmd, rtol=0, atol=1e-5)


def test_the_cost_floor_is_relative_to_mu_whatever_the_desired_size(model):
    """The floor keeps the cost finite where the penalty zeroes columns; it is 1e-6 of mu's
    own mean eigenvalue, so it changes the cost by under 0.1 % whatever the desired size. A
    floor sized from mu_d would swamp mu with mu_d at the paper's unit scale (mu_scale 1,
    some 1e4 times mu here): it changes the cost by more than 10 %."""
    q = np.array([-0.2858, -0.2025, -0.0945, 1.57, 2.07, 1.17])
    x = model.solve(q).tip
    for scale in (None, 1.0):
        st = Steering(model, SteeringConfig(law="reshaping", mu_scale=scale))
        rep = st.step(q, x, x, np.zeros(3))
        mu, mu_d = rep.mu, st.mu_desired
        floored = um.cost(mu + 1e-6 * np.trace(mu) / 3 * np.eye(3), mu_d)
        assert rep.cost == pytest.approx(floored, rel=1e-12)
        assert rep.cost == pytest.approx(um.cost(mu, mu_d), rel=1e-3)
    assert np.trace(mu_d) > 1e4 * np.trace(mu)
    from_desired = um.cost(mu + 1e-6 * np.trace(mu_d) / 3 * np.eye(3), mu_d)
    assert abs(from_desired - um.cost(mu, mu_d)) > 0.1 * um.cost(mu, mu_d)


def test_nan_measurement_stops_without_commanding(model):
    st = Steering(model, SteeringConfig())
    with pytest.raises(ControlStop, match="non-finite x_measured"):
        st.step(Q0, [np.nan, 0.0, 0.1], [0.07, 0.0, 0.1], np.zeros(3))
    with pytest.raises(ControlStop, match="invalid joint state"):
        st.step(np.array([-0.2, -0.1, 0.05, 0, 0, 0]), [0.07, 0, 0.1], [0.07, 0, 0.1],
                np.zeros(3))


def test_commands_outside_the_limits_are_never_sent(model):
    """Drive towards an unreachable target: every command still satisfies eq. 17 + tip order."""
    x0 = model.solve(Q0).tip
    sc = Scenario(trajectory=Step(start=x0, target=x0 + np.array([0.0, 0.0, 0.2]), t_step=0.0),
                  controller=SteeringConfig(law="jacobian"), duration_s=4.0, perturbation=0.0)
    log = run_closed_loop(sc, KHADEM)
    q = log["q"][: log["steps_done"]]
    assert log["clamps"].sum() > 0  # the limits were reached
    lim, L = KHADEM.limits, KHADEM.lengths
    for row in q:
        lo, hi = lim.bounds(row[:3])
        assert np.all(row[:3] >= lo - 1e-12) and np.all(row[:3] <= hi + 1e-12)
        tips = row[:3] + L
        assert tips[0] >= tips[1] - 1e-12 and tips[1] >= tips[2] - 1e-12


def test_closed_loop_is_deterministic_to_the_last_bit():
    traj = study_circle(KHADEM)
    sc = Scenario(trajectory=traj, duration_s=1.0, noise_std_m=1e-4,
                  controller=SteeringConfig(law="reshaping"))
    a, b = run_closed_loop(sc, KHADEM), run_closed_loop(sc, KHADEM)
    for key in ("x_true", "x_measured", "q", "cost", "isotropy"):
        assert np.array_equal(a[key], b[key]), key
    other = run_closed_loop(replace(sc, plant_seed=5), KHADEM)
    assert not np.array_equal(a["x_true"], other["x_true"])


def test_speed_limits_keep_the_task_first(model):
    cfg = SteeringConfig(law="reshaping", gains=ControlGains(upsilon=50.0), metric="si",
                         max_speed_beta_m_s=0.01, max_speed_alpha_rad_s=0.5)
    st = Steering(model, cfg)
    x = model.solve(Q0).tip
    xd = x + np.array([0.0005, 0.0, 0.0])
    rep = st.step(Q0, x, xd, np.zeros(3))
    q_dot = (rep.q_cmd - Q0) / cfg.period_s
    assert np.all(np.abs(q_dot[:3]) <= 0.01 + 1e-12) and np.all(np.abs(q_dot[3:]) <= 0.5 + 1e-9)
    assert rep.speed_limited and rep.speed_limited[0].kind == LimitKind.SPEED
    assert "null-space" in str(rep.speed_limited[0])
    # the tip still moves as the task asks, to first order
    v = rep.J @ q_dot
    np.testing.assert_allclose(v, 5.0 * (xd - x), rtol=1e-6, atol=1e-9)


def test_summary_reports_the_run():
    traj = study_circle(KHADEM)
    # (in SI: in the speed metric DLS at the paper's relative damping takes longer than 0.5 s
    # to close the start error)
    sc = Scenario(trajectory=traj, duration_s=0.5,
                  controller=SteeringConfig(law="dls", metric="si"))
    log = run_closed_loop(sc, KHADEM)
    s = summarize(log)
    assert sc.steps == 10 and s["steps"] == log["steps_done"] == 10
    assert s["completed"] and s["stopped"] == "" and s["snaps"] == 0
    # the log's error is |x_desired - x_true| along the scenario's trajectory
    x_d = np.array([traj.at(k * sc.controller.period_s)[0] for k in range(sc.steps)])
    np.testing.assert_allclose(log["x_desired"], x_d, rtol=0, atol=1e-15)
    err = np.linalg.norm(x_d - log["x_true"], axis=1)
    np.testing.assert_allclose(log["error_m"], err, rtol=0, atol=1e-15)
    # the summary's figures are those of this log
    assert s["rmse_mm"] == pytest.approx(1e3 * math.sqrt(np.mean(err**2)), rel=1e-12)
    assert s["max_error_mm"] == pytest.approx(1e3 * err.max(), rel=1e-12)
    assert s["isotropy_min"] == log["isotropy"].min() and 0 < s["isotropy_min"] < 1
    assert s["isotropy_mean"] == pytest.approx(log["isotropy"].mean(), rel=1e-12)
    assert s["limit_clamps"] == int(np.sum(log["clamps"] > 0)) == 0
    assert s["speed_limited_steps"] == int(np.sum(log["speed_limited"]))
    assert s["step_ms_median"] == pytest.approx(np.median(log["step_ms"]), rel=1e-12)
    assert s["step_ms_median"] > 0
    # the loop tracks: the start error (the plant is perturbed, the model is not) shrinks, and
    # the RMS error is well below that of a tip that stood still at its start
    still = np.linalg.norm(x_d - log["x_true"][0], axis=1)
    assert err[0] > 1e-3 and err[-1] < 0.5 * err[0]
    assert s["rmse_mm"] < 0.6 * 1e3 * math.sqrt(np.mean(still**2))


def test_command_is_integrated_from_the_set_point_over_the_time_it_covers(model):
    """Moving axes lag their set-point: the command is the set-point plus the law's (limited)
    velocity times the time covered, while the model is evaluated where the joints are."""
    x = model.solve(Q0).tip
    xd = x + np.array([0.0005, -0.0005, 0.0002])
    steering = Steering(model, SteeringConfig(law="jacobian"))
    plain = steering.step(Q0, x, xd, np.zeros(3))
    q_set = Q0 + np.array([0.001, 0.0005, 0.0002, 0.01, -0.02, 0.03])
    moved = steering.step(Q0, x, xd, np.zeros(3), q_set=q_set, dt_s=0.1)
    assert not plain.clamped and not moved.clamped
    np.testing.assert_allclose(moved.q_dot, plain.q_dot, rtol=0, atol=1e-12)  # same q_now
    np.testing.assert_allclose(moved.q_cmd - q_set, 2.0 * (plain.q_cmd - Q0), rtol=1e-12,
                               atol=1e-15)
    with pytest.raises(ControlStop, match="dt_s must be > 0"):
        steering.step(Q0, x, xd, np.zeros(3), dt_s=0.0)
    with pytest.raises(ControlStop, match="q_set has shape"):
        steering.step(Q0, x, xd, np.zeros(3), q_set=q_set[:4])


@pytest.mark.parametrize("law", ["jacobian", "reshaping"])
def test_a_safe_law_keeps_the_drivers_clearance_so_the_driver_changes_nothing(law):
    """Driven at an unreachable target 20 cm along the insertion axis, a safe law with the
    driver's 0.5 mm clearance stops every base and tip 0.5 mm inside eq. 17 and the tip
    order, and the driver's own clamp (the same rule, from the driver's set-point) leaves
    every one of its commands as it is."""
    from ctr_common.control.limits import beta_constraints, clearance_limits

    c = 5e-4
    x0 = Model(KHADEM).solve(Q0).tip
    sc = Scenario(trajectory=Step(start=x0, target=x0 + np.array([0.0, 0.0, 0.2]), t_step=0.0),
                  controller=SteeringConfig(law=law, clearance_m=c), duration_s=4.0,
                  perturbation=0.0)
    log = run_closed_loop(sc, KHADEM)
    q = log["q"][: log["steps_done"]]
    assert log["clamps"].sum() > 0  # the limits were reached
    A, b, _ = beta_constraints(KHADEM, 0.0)
    slack = (b - q[:, :3] @ A.T).min(axis=1)
    start = float((b - A @ np.asarray(Q0[:3])).min())
    assert start > c and slack.min() >= c - 1e-12  # never closer than the clearance
    assert slack.min() < c + 1e-6                  # and it went right up to it
    for prev, row in itertools.pairwise(q):  # the driver's clamp: nothing to do
        same, events = clearance_limits(row, prev, KHADEM, c)
        assert events == [] and np.array_equal(same, row)
