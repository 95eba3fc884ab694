"""Control laws (eqs. 6-8, 16), joint-limit enforcement (eq. 17) and trajectories."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ctr_common.control.laws import (
    LAWS,
    ControlGains,
    ControlStop,
    dls_law,
    get_law,
    jacobian_law,
    reshaping_law,
)
from ctr_common.control.limits import LimitKind, enforce_limits
from ctr_common.control.trajectories import (
    TRAJECTORIES,
    Circle,
    Helix,
    Line,
    Sinusoid,
    Step,
    trajectory_from_dict,
)
from ctr_common.model.robot import Robot

ROBOT = Robot.default()
Q_START = np.array([-0.2858, -0.2025, -0.0945, math.pi / 2, math.pi / 2, math.pi / 2])
T = 0.05  # control period (s), the paper's


def plant(rng: np.random.Generator):
    """A perfect linear plant x = x0 + A q, A random 3x6 of full rank (m, world frame)."""
    A = rng.normal(size=(3, 6))
    assert np.linalg.svd(A, compute_uv=False)[-1] > 0.3
    x0 = rng.normal(scale=0.05, size=3)
    return A, x0


def satisfies_limits(q: np.ndarray, robot: Robot = ROBOT) -> bool:
    beta = q[: robot.n]
    lo, hi = robot.limits.bounds(beta)
    tips = beta + robot.lengths
    return bool(np.all(lo <= beta) and np.all(beta <= hi) and np.all(tips[:-1] >= tips[1:]))


# ------------------------------------------------------------------------------- gains
def test_gains_defaults_are_the_papers_and_are_validated() -> None:
    g = ControlGains()
    np.testing.assert_array_equal(g.K, 5.0 * np.eye(3))
    assert (g.upsilon, g.dls_lambda) == (0.05, 0.5)
    K = np.diag([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(ControlGains(K=K).K, K)
    for bad in (dict(K=-1.0), dict(K=np.array([[1.0, 2.0, 0], [0, 1, 0], [0, 0, 1]])),
                dict(K=np.diag([1.0, 0.0, 1.0])), dict(K=np.nan), dict(K=np.eye(2)),
                dict(upsilon=-0.1), dict(upsilon=True), dict(dls_lambda=math.inf)):
        with pytest.raises(ValueError):
            ControlGains(**bad)
    with pytest.raises(ValueError, match="upsilon"):
        ControlGains(upsilon=-1.0)


# ------------------------------------------------------------------------------- laws
@pytest.mark.parametrize("name", sorted(LAWS))
def test_each_law_regulates_a_static_target(name: str) -> None:
    rng = np.random.default_rng(sorted(LAWS).index(name) + 1)
    A, x0 = plant(rng)
    law, gains = LAWS[name], ControlGains()
    q = rng.normal(scale=0.1, size=6)
    q_ref = rng.normal(scale=0.1, size=6)   # null-space task: a quadratic cost 1/2 |q - q_ref|^2
    xd = x0 + A @ rng.normal(scale=0.1, size=6)
    e0 = np.linalg.norm(xd - (x0 + A @ q))
    assert e0 > 0.05
    for _ in range(200):
        x = x0 + A @ q
        q = q + T * law(A, x, xd, np.zeros(3), gains, cost_grad=q - q_ref)
    assert np.linalg.norm(xd - (x0 + A @ q)) < 1e-6 * e0


@pytest.mark.parametrize("name", ["reshaping", "jacobian"])
def test_pseudo_inverse_laws_give_first_order_error_dynamics(name: str) -> None:
    # On a perfect plant e_{k+1} = (I - K T) e_k exactly, also while tracking a line, with any
    # null-space motion.
    rng = np.random.default_rng(20)
    A, x0 = plant(rng)
    K = np.diag([5.0, 3.0, 8.0])
    gains = ControlGains(K=K)
    line = Line(x0 + np.array([0.01, 0.0, 0.0]), x0 + np.array([0.02, 0.03, -0.01]), 10.0)
    q = rng.normal(scale=0.1, size=6)
    for k in range(20):
        xd, xd_dot = line.at(k * T)
        e = xd - (x0 + A @ q)
        q = q + T * LAWS[name](A, x0 + A @ q, xd, xd_dot, gains, cost_grad=rng.normal(size=6))
        e_next = line.at((k + 1) * T)[0] - (x0 + A @ q)
        np.testing.assert_allclose(e_next, (np.eye(3) - K * T) @ e, atol=1e-13)


def test_null_space_term_does_not_move_the_tip_and_descends_the_cost() -> None:
    rng = np.random.default_rng(21)
    gains = ControlGains()
    for _ in range(20):
        J = rng.normal(size=(3, 6)) * np.r_[0.3, 0.3, 0.3, 0.01, 0.01, 0.01]  # m/m and m/rad
        grad = rng.normal(size=6) * 100.0
        x = rng.normal(size=3)
        q_dot = reshaping_law(J, x, x, np.zeros(3), gains, cost_grad=grad)
        q0_dot = -gains.upsilon * grad
        assert np.linalg.norm(q_dot) > 0.1 * np.linalg.norm(q0_dot)          # it does move
        assert np.linalg.norm(J @ q_dot) <= 1e-12 * np.linalg.norm(J) * np.linalg.norm(q0_dot)
        assert q_dot @ grad < -0.01 * np.linalg.norm(q0_dot) * np.linalg.norm(grad)
        # the primary task is the Jacobian law's, whatever the gradient
        xd, xd_dot = x + rng.normal(scale=0.01, size=3), rng.normal(scale=0.01, size=3)
        with_grad = reshaping_law(J, x, xd, xd_dot, gains, cost_grad=grad)
        np.testing.assert_allclose(J @ with_grad, J @ jacobian_law(J, x, xd, xd_dot, gains),
                                   rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(
            reshaping_law(J, x, xd, xd_dot, gains, cost_grad=np.zeros(6)),
            jacobian_law(J, x, xd, xd_dot, gains),
        )


def test_dls_matches_eq16_and_tends_to_the_pseudo_inverse_law() -> None:
    rng = np.random.default_rng(22)
    J = rng.normal(size=(3, 6))
    x, xd, xd_dot = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    v = xd_dot + 5.0 * (xd - x)
    lam = 0.5
    eq16 = np.linalg.solve(J.T @ J + lam**2 * np.eye(6), J.T @ v)
    dls = dls_law(J, x, xd, xd_dot, ControlGains(dls_lambda=lam))
    np.testing.assert_allclose(dls, eq16, rtol=1e-10)
    pinv = jacobian_law(J, x, xd, xd_dot, ControlGains())
    assert np.linalg.norm(dls - pinv) > 1e-3 * np.linalg.norm(pinv)       # damping does act
    near = dls_law(J, x, xd, xd_dot, ControlGains(dls_lambda=1e-7))
    np.testing.assert_allclose(near, pinv, rtol=1e-10)
    np.testing.assert_allclose(dls_law(J, x, xd, xd_dot, ControlGains(dls_lambda=0.0)), pinv,
                               rtol=1e-14)


def test_laws_registry_and_errors() -> None:
    assert set(LAWS) == {"reshaping", "jacobian", "dls"}
    assert get_law("dls") is dls_law
    with pytest.raises(ValueError, match="reshaping, jacobian, dls"):
        get_law("pid")
    J, x = np.ones((3, 6)), np.zeros(3)
    with pytest.raises(ControlStop, match="cost_grad"):
        reshaping_law(np.eye(3, 6), x, x, x, ControlGains())
    with pytest.raises(ValueError, match="shape"):
        jacobian_law(J, np.zeros(2), x, x, ControlGains())


@pytest.mark.parametrize("name", sorted(LAWS))
@pytest.mark.parametrize(
    ("arg", "match"),
    [("x", "measured tip"), ("xd", "desired tip"), ("xd_dot", "desired tip velocity"),
     ("J", "model Jacobian"), ("cost_grad", "manipulability cost gradient")],
)
def test_non_finite_inputs_stop(name: str, arg: str, match: str) -> None:
    rng = np.random.default_rng(23)
    args = dict(J=rng.normal(size=(3, 6)), x=rng.normal(size=3), xd=rng.normal(size=3),
                xd_dot=rng.normal(size=3), cost_grad=rng.normal(size=6))
    bad = args[arg].copy()
    bad.flat[1] = np.nan if arg != "J" else np.inf
    args[arg] = bad
    where = r"\[0, 1\] = inf" if arg == "J" else r"\[1\] = nan"
    with pytest.raises(ControlStop, match=rf"non-finite {arg} \({match}\): {arg}{where}") as info:
        LAWS[name](args["J"], args["x"], args["xd"], args["xd_dot"], ControlGains(),
                   cost_grad=args["cost_grad"])
    assert info.value.reason == str(info.value)


# ------------------------------------------------------------------------------- limits
def _feasible_beta(rng: np.random.Generator) -> np.ndarray:
    """A random beta satisfying eq. 17 and the tip order (rejection sampling)."""
    while True:
        beta = np.sort(rng.uniform(-ROBOT.limits.beta_min_m, 0.0, ROBOT.n))
        q = np.r_[beta, np.zeros(ROBOT.n)]
        if satisfies_limits(q):
            return beta


def test_command_inside_limits_is_unchanged() -> None:
    rng = np.random.default_rng(30)
    for _ in range(200):
        q = np.r_[_feasible_beta(rng), rng.normal(scale=10.0, size=3)]
        out, reasons = enforce_limits(q, Q_START, ROBOT)
        assert np.array_equal(out, q) and reasons == []
    out, reasons = enforce_limits(Q_START, Q_START, ROBOT)
    assert np.array_equal(out, Q_START) and reasons == []
    eps = ROBOT.limits.eps_m
    for edge in (np.r_[-0.3, -0.3 + eps, -0.2, 0.0, 0.0, 0.0],     # on two limits: still inside
                 np.r_[-0.15, -0.1, 0.0, 0.0, 0.0, 0.0]):         # at the entry point
        out, reasons = enforce_limits(edge, Q_START, ROBOT)
        assert np.array_equal(out, edge) and reasons == []


finite = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False, allow_infinity=False)
near = st.floats(min_value=-0.6, max_value=0.3, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    beta=st.lists(st.one_of(finite, near), min_size=3, max_size=3),
    alpha=st.lists(finite, min_size=3, max_size=3),
    beta_now=st.lists(near, min_size=3, max_size=3),
)
def test_enforce_limits_always_returns_a_safe_configuration(beta, alpha, beta_now) -> None:
    q_cmd = np.array(beta + alpha, dtype=float)
    q_now = np.array([*beta_now, 0.0, 0.0, 0.0])
    out, reasons = enforce_limits(q_cmd, q_now, ROBOT)
    assert satisfies_limits(out)
    assert np.array_equal(out[3:], q_cmd[3:])                            # rotations untouched
    changed = [i for i in range(3) if out[i] != q_cmd[i]]
    clamp_reasons = [r for r in reasons if r.kind == LimitKind.JOINT_LIMIT]
    assert [int(r.joint.removeprefix("beta_")) - 1 for r in clamp_reasons] == changed
    for i in changed:
        r = clamp_reasons[changed.index(i)]
        assert r.applied == out[i] and r.requested == q_cmd[i]
        assert f"clamped to {out[i]:.6g} m" in str(r)
    assert (any(r.kind == LimitKind.MEASURED_OUTSIDE for r in reasons)
            == (not satisfies_limits(q_now)))
    again, more = enforce_limits(out, Q_START, ROBOT)                     # idempotent
    assert np.array_equal(again, out) and more == []


def test_enforce_limits_is_the_nearest_safe_configuration() -> None:
    # For commands within each joint's absolute range, the result is the Euclidean projection:
    # no safe configuration is closer to the command.
    rng = np.random.default_rng(31)
    feasible = np.array([_feasible_beta(rng) for _ in range(3000)])
    for _ in range(100):
        c = rng.uniform([-0.3, -0.29, -0.28], [-0.02, -0.01, 0.0])
        out, _ = enforce_limits(np.r_[c, 0.0, 0.0, 0.0], Q_START, ROBOT)
        d = np.linalg.norm(out[:3] - c)
        assert np.all(np.linalg.norm(feasible - c, axis=1) >= d - 1e-9)


def test_the_projection_ignores_a_bound_at_infinity_and_limits_must_be_finite() -> None:
    """A constraint bounded by +inf is never active: the projection onto the others is the
    projection (0 * inf gave NaN on every face that leaves that row out, and no result). The
    robot's own limits must be finite numbers >= 0, named when they are not."""
    from ctr_common.control.limits import _project_polytope, beta_constraints
    from ctr_common.model.robot import JointLimits

    A, b, _ = beta_constraints(ROBOT, 1e-12)
    rng = np.random.default_rng(3)
    for _ in range(200):
        c = rng.uniform(-0.35, 0.02, 3)
        k = int(rng.integers(len(b)))
        b_inf, b_big = b.copy(), b.copy()
        b_inf[k], b_big[k] = math.inf, 1e3  # 1 km: never active either
        x_inf, x_big = _project_polytope(c, A, b_inf), _project_polytope(c, A, b_big)
        assert x_inf is not None and x_big is not None
        np.testing.assert_allclose(x_inf, x_big, rtol=0, atol=1e-15)
    for bad in (math.inf, math.nan, -0.1):
        with pytest.raises(ValueError, match="beta_min_m must be a finite number"):
            JointLimits(beta_min_m=bad, eps_m=0.01)


def test_enforce_limits_reasons_name_joint_values_and_constraint() -> None:
    q_now = np.r_[-0.2, -0.15, -0.01, 0.0, 0.0, 0.0]
    q = q_now.copy()
    q[2] = 0.004                                                          # past the entry point
    out, reasons = enforce_limits(q, q_now, ROBOT)
    np.testing.assert_array_equal(out, q_now * [1, 1, 0, 1, 1, 1])
    assert [str(r) for r in reasons] == [
        "beta_3 requested 0.004 m, clamped to 0 m (beta_3 <= 0 (entry point))"]
    assert (reasons[0].kind, reasons[0].joint, reasons[0].requested, reasons[0].applied) == (
        LimitKind.JOINT_LIMIT, "beta_3", 0.004, 0.0)
    q[2] = -0.005                                                         # beyond tube 2's tip
    q[1] = -0.17
    out, reasons = enforce_limits(q, q_now, ROBOT)
    assert satisfies_limits(out)
    tip2, tip3 = out[1] + ROBOT.lengths[1], out[2] + ROBOT.lengths[2]
    assert tip3 == pytest.approx(tip2, abs=1e-11)                         # moved until flush
    assert out[1] > -0.17 and out[2] < -0.005                             # both moved, equally
    assert out[1] - (-0.17) == pytest.approx(-0.005 - out[2], abs=1e-11)
    assert len(reasons) == 2 and all("tip order beta_2 + L_2 >= beta_3 + L_3" in str(r)
                                     for r in reasons)
    assert [r.joint for r in reasons] == ["beta_2", "beta_3"]
    q = Q_START.copy()
    q[0] = -0.35                                                          # behind beta_min
    out, reasons = enforce_limits(q, Q_START, ROBOT)
    assert out[0] == -0.3 and len(reasons) == 1
    assert str(reasons[0]).startswith("beta_1 requested -0.35 m, clamped to -0.3 m")
    assert "beta_1 >= -beta_min" in str(reasons[0])


def test_enforce_limits_with_violating_q_now_still_safe() -> None:
    q_now = np.r_[-0.1, -0.3, 0.2, 0.0, 0.0, 0.0]
    out, reasons = enforce_limits(q_now, q_now, ROBOT)
    assert satisfies_limits(out)
    assert reasons[0].kind == LimitKind.MEASURED_OUTSIDE and str(reasons[0]).startswith("q_now")
    assert len(reasons) > 1 and {r.kind for r in reasons[1:]} == {LimitKind.JOINT_LIMIT}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_enforce_limits_non_finite_stops(bad: float) -> None:
    q = Q_START.copy()
    q[1] = bad
    with pytest.raises(ControlStop, match=r"non-finite q_cmd \(commanded joints\): q_cmd\[1\]"):
        enforce_limits(q, Q_START, ROBOT)
    with pytest.raises(ControlStop, match="non-finite q_now"):
        enforce_limits(Q_START, q, ROBOT)


def test_enforce_limits_two_tube_robot() -> None:
    data = {
        "name": "two",
        "tubes": [
            {"length_m": 0.4, "curved_length_m": 0.1, "inner_diameter_m": 0.0007,
             "outer_diameter_m": 0.0011, "young_modulus_pa": 6e10, "shear_modulus_pa": 2.5e10,
             "precurvature_per_m": 10.0},
            {"length_m": 0.2, "curved_length_m": 0.1, "inner_diameter_m": 0.0014,
             "outer_diameter_m": 0.0018, "young_modulus_pa": 5e10, "shear_modulus_pa": 2e10,
             "precurvature_per_m": 5.0},
        ],
        "limits": {"beta_min_m": 0.25, "eps_m": 0.01},
    }
    robot = Robot.from_dict(data)
    rng = np.random.default_rng(32)
    for _ in range(200):
        q = np.r_[rng.uniform(-1.0, 1.0, 2), rng.normal(size=2)]
        out, _ = enforce_limits(q, q, robot)
        assert satisfies_limits(out, robot)


# ------------------------------------------------------------------------------- trajectories
SAMPLES = {
    "circle": dict(center=[0.01, -0.02, 0.1], radius=0.015, normal=[0.2, -0.3, 1.0],
                   period_s=8.0, phase=0.4),
    "line": dict(start=[0.0, 0.01, 0.1], end=[0.02, -0.01, 0.12], duration_s=5.0),
    "sinusoid": dict(center=[0.0, 0.0, 0.1], amplitude=[0.01, 0.0, 0.005], period_s=4.0,
                     phase=1.0, velocity=[0.0, 0.002, 0.0]),
    "helix": dict(center=[0.0, 0.0, 0.1], radius=0.01, normal=[0.0, 1.0, 1.0], period_s=6.0,
                  pitch=-0.004, phase=0.0),
    "step": dict(start=[0.0, 0.0, 0.1], target=[0.01, 0.015, 0.09], t_step=1.0),
}


@pytest.mark.parametrize("kind", sorted(SAMPLES))
def test_trajectory_velocity_is_the_derivative_of_position(kind: str) -> None:
    traj = trajectory_from_dict({"type": kind, **SAMPLES[kind]})
    assert isinstance(traj, TRAJECTORIES[kind])
    h = 1e-6
    for t in np.linspace(0.013, 4.9, 37):
        if kind == "step" and abs(t - 1.0) < 2 * h:
            continue
        x, x_dot = traj.at(t)
        fd = (traj.at(t + h)[0] - traj.at(t - h)[0]) / (2 * h)
        assert x.shape == (3,) and x_dot.shape == (3,)
        np.testing.assert_allclose(x_dot, fd, rtol=1e-6, atol=1e-10)
    if kind != "step":
        assert np.linalg.norm(traj.at(0.5)[1]) > 1e-3                     # it does move


def test_circle_geometry() -> None:
    c = Circle(center=[0.0, 0.0, 0.1], radius=0.02, normal=[0.0, 0.0, 2.0], period_s=4.0)
    x, x_dot = c.at(0.0)
    np.testing.assert_allclose(x, [0.02, 0.0, 0.1], atol=1e-15)
    np.testing.assert_allclose(x_dot, [0.0, 0.02 * 2 * math.pi / 4.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(c.at(1.0)[0], [0.0, 0.02, 0.1], atol=1e-15)   # counter-clockwise
    tilted = Circle(**SAMPLES["circle"])
    n = np.array(SAMPLES["circle"]["normal"]) / np.linalg.norm(SAMPLES["circle"]["normal"])
    for t in np.linspace(0, 8, 17):
        x, x_dot = tilted.at(t)
        assert np.linalg.norm(x - tilted.center) == pytest.approx(0.015, rel=1e-12)
        assert abs((x - tilted.center) @ n) < 1e-15
        assert np.linalg.norm(x_dot) == pytest.approx(2 * math.pi * 0.015 / 8.0, rel=1e-12)
    np.testing.assert_allclose(tilted.at(8.0)[0], tilted.at(0.0)[0], atol=1e-15)


def test_helix_advances_one_pitch_per_turn() -> None:
    h = Helix(**SAMPLES["helix"])
    n = np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)
    np.testing.assert_allclose(h.at(6.0)[0] - h.at(0.0)[0], -0.004 * n, atol=1e-15)


def test_line_and_step_endpoints() -> None:
    line = Line(**SAMPLES["line"])
    np.testing.assert_array_equal(line.at(0.0)[0], line.start)
    np.testing.assert_allclose(line.at(2.5)[0], (line.start + line.end) / 2, atol=1e-15)
    for t in (-1.0, 5.0, 7.0):
        x, v = line.at(t)
        np.testing.assert_array_equal(x, line.start if t < 0 else line.end)
        np.testing.assert_array_equal(v, np.zeros(3))
    step = Step(**SAMPLES["step"])
    np.testing.assert_array_equal(step.at(0.999)[0], step.start)
    np.testing.assert_array_equal(step.at(1.0)[0], step.target)
    s = Sinusoid(**SAMPLES["sinusoid"])
    np.testing.assert_allclose(s.at(4.0)[0] - s.at(0.0)[0], [0.0, 0.008, 0.0], atol=1e-15)


def test_trajectory_from_dict_errors() -> None:
    with pytest.raises(ValueError, match="valid types: circle, line, sinusoid, helix, step"):
        trajectory_from_dict({"type": "spiral"})
    with pytest.raises(ValueError, match="valid types"):
        trajectory_from_dict({"radius": 1.0})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['radius_m'\]; valid keys: center"):
        trajectory_from_dict({"type": "circle", **SAMPLES["circle"], "radius_m": 0.01})
    with pytest.raises(ValueError, match=r"missing key\(s\) \['duration_s'\]"):
        trajectory_from_dict({"type": "line", "start": [0, 0, 0], "end": [1, 0, 0]})
    with pytest.raises(ValueError, match="radius must be > 0"):
        trajectory_from_dict({"type": "circle", **SAMPLES["circle"], "radius": -0.01})
    with pytest.raises(ValueError, match="normal must be non-zero"):
        trajectory_from_dict({"type": "helix", **SAMPLES["helix"], "normal": [0, 0, 0]})
    with pytest.raises(ValueError, match="center must be a finite 3-vector"):
        trajectory_from_dict({"type": "circle", **SAMPLES["circle"], "center": [0, 0]})
    with pytest.raises(ValueError, match="period_s must be a finite number"):
        trajectory_from_dict({"type": "sinusoid", **SAMPLES["sinusoid"], "period_s": "4"})
    with pytest.raises(ValueError, match="finite"):
        Line(**SAMPLES["line"]).at(math.nan)


def test_a_pose_schedule_keeps_eq17_and_the_speeds_and_reaches_every_pose():
    """The poses task's schedule (ctr_common/control/poses.py): every tick's command is inside
    eq. 17 and the tip order, moves no joint faster than the speeds, ends each pose at the
    requested angles modulo 2 pi, and holds it from its announcement on."""
    from ctr_common.control.poses import pose_schedule, spread_configurations
    from tests.builders import KHADEM

    robot = KHADEM
    poses = spread_configurations(robot, 5, seed=4)
    q0 = np.array(robot.start_q, float)
    T, vb, va = 0.05, 0.025, 1.5
    s = pose_schedule(robot, q0, poses, period_s=T, max_speed_beta_m_s=vb,
                      max_speed_alpha_rad_s=va, settle_s=0.3, hold_s=0.5)
    n = robot.n
    assert all(robot.within_limits(q[:n]) for q in s.q)
    steps = np.abs(np.diff(np.vstack([q0, s.q]), axis=0))
    assert steps[:, :n].max() <= vb * T * (1 + 1e-9)
    assert steps[:, n:].max() <= va * T * (1 + 1e-9)
    assert s.hold_ticks == 10 and s.duration_s == pytest.approx(len(s.q) * T)
    for i, (k, want) in enumerate(zip(s.announce, poses, strict=True)):
        assert s.pose_announced_at(int(k)) == i
        held = s.q[k - 6:k + s.hold_ticks]  # 6 settle ticks, then the hold
        assert np.all(held == s.targets[i])
        d = s.targets[i] - want
        d[n:] = (d[n:] + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(d).max() < 1e-12
    # before a pose is turned to, the tubes are aligned (the cold solve's path to it)
    k = s.announce[1] - 7
    while not np.allclose(s.q[k, n:], s.q[k, n]):
        k -= 1
    assert np.allclose(s.q[k, :n], poses[1, :n])
    bad = poses.copy()
    bad[2, 0] = 0.01  # beta_1 > 0: outside eq. 17
    with pytest.raises(ValueError, match="pose 2"):
        pose_schedule(robot, q0, bad, period_s=T, max_speed_beta_m_s=vb,
                      max_speed_alpha_rad_s=va, settle_s=0.3, hold_s=0.5)


def _margins_along(model, rows) -> np.ndarray:
    sol, out = model.solve(rows[0]), []
    for q in rows:
        sol = model.solve(q, guess=sol.guess)
        assert sol.converged and not sol.snapped
        out.append(sol.margin)
    return np.array(out)


def test_the_pose_guard_skips_a_pose_whose_path_the_model_finds_unstable():
    """Two fully overlapping tubes just below their snapping threshold (lambda = 0.9 pi^2/4):
    the margin falls towards 0 as their relative angle nears pi (0.057 at 3.1 rad). Asked for
    relative angles 1.0, 3.1 and -1.0 rad, the unguarded schedule turns to 3.1 rad through
    margins below the 0.1 floor; the guarded one skips that pose, names the margin it would
    reach, and goes from the first pose straight to the third, never below the floor."""
    from ctr_common.control.poses import pose_schedule
    from ctr_common.model.mechanics import Model
    from tests.builders import two_tube_robot

    robot = two_tube_robot(0.9 * np.pi**2 / 4)
    model = Model(robot)
    q0 = np.zeros(4)
    poses = np.array([[0, 0, 0, 1.0], [0, 0, 0, 3.1], [0, 0, 0, -1.0]])
    kw = dict(period_s=0.05, max_speed_beta_m_s=0.02, max_speed_alpha_rad_s=2.0,
              settle_s=0.1, hold_s=0.1)
    free = pose_schedule(robot, q0, poses, **kw)
    assert free.skipped == {} and _margins_along(model, free.q).min() < 0.06  # 0.057
    s = pose_schedule(robot, q0, poses, model=model, min_margin=0.1, **kw)
    assert list(s.skipped) == [1], s.skipped
    assert "stability margin falls to 0.057 on its path (floor 0.1)" in s.skipped[1]
    assert s.announce[1] == -1 and s.announce[0] >= 0 and s.announce[2] > s.announce[0]
    assert s.pose_announced_at(-1) is None
    assert _margins_along(model, s.q).min() >= 0.1
    np.testing.assert_array_equal(s.targets[2], poses[2])
    np.testing.assert_array_equal(s.targets[1], s.targets[0])  # where the robot stayed
    assert len(s.q) < len(free.q)
    with pytest.raises(ValueError, match="min_margin"):
        pose_schedule(robot, q0, poses, model=model, min_margin=1.0, **kw)
