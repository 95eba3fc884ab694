"""Analytic J and C (shooting sensitivities) against central differences and against physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.kinematics import (
    KinematicsError,
    jacobian_and_compliance,
    jacobians_around,
    jacobians_at,
)
from ctr_common.model.mechanics import Model
from ctr_common.model.springs import Spring, solve_with_springs, spring_kinematics
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM, robot_from_tubes, tube_dict

START = np.array(KHADEM.start_q, dtype=float)


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(KHADEM)


def configurations(model: Model, count: int, seed: int):
    """Seeded configurations inside eq. 17 and the tip order, on the start's branch."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        q = START.copy()
        q[:3] += rng.uniform(-0.012, 0.004, 3)
        q[3:] += rng.uniform(-1.2, 1.2, 3)
        if not model.robot.within_limits(q[:3]):
            continue
        out.append(q)
    return out


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("loaded", [False, True], ids=["unloaded", "tip_force"])
def test_analytic_matches_differences_on_50_configurations(model, loaded):
    """Every column of J (beta columns move segment bounds: the dh terms) and of C, to 1e-6
    relative, on 50 seeded configurations; the differences' own truncation is ~1e-8."""
    rng = np.random.default_rng(7)
    worst_J = worst_C = 0.0
    for q in configurations(model, 50, seed=11 if loaded else 12):
        f = rng.normal(0.0, 0.15, 3) if loaded else np.zeros(3)
        sol = model.solve(q, f)
        assert sol.converged, sol.reason
        Ja, Ca, _ = jacobian_and_compliance(model, q, f, sol=sol, method="analytic")
        Jd, Cd, _ = jacobian_and_compliance(model, q, f, sol=sol, method="differences")
        worst_J = max(worst_J, rel(Ja, Jd))
        worst_C = max(worst_C, rel(Ca, Cd))
    assert worst_J < 1e-6, worst_J
    assert worst_C < 1e-6, worst_C


@pytest.mark.parametrize(("offset", "chord_scale"), [(2e-5, 1.0), (5e-3, 1.0), (2e-5, 1.5)],
                         ids=["first_order_starts", "far_rows", "inexact_chord"])
def test_rows_solved_with_their_sensitivities_equal_a_solve_then_the_sensitivities(
        model, offset, chord_scale):
    """``solve_sensitivities`` takes a row that converges in one chord step in two
    integrations (the step, and the sensitivities whose integration gives the residual
    there) and any other row through ``solve_one``: both give, bit for bit, what solving the
    rows (``solve_tips``) and then integrating their sensitivities gives. Rows 2e-5 from the
    solution started from its first-order prediction (a reshaping step's rows: about one
    chord step each), rows 5e-3 away started from the solution's unknowns (several steps,
    never tried in two integrations), and near rows whose chord matrix is 1.5 times the exact
    one (the two-integration attempt is made, rejected, and its outputs overwritten), with
    and without tip forces."""
    from dataclasses import replace

    rng = np.random.default_rng(5)
    moved = 0
    for k, q in enumerate(configurations(model, 12, seed=21)):
        f = rng.normal(0.0, 0.15, 3) if k % 2 else np.zeros(3)
        sol = model.solve(q, f)
        assert sol.converged, sol.reason
        sens = model._solution_sensitivities(sol)
        guess = replace(sol.guess, B=chord_scale * sens.B[0],
                        z=model._loaded_unknowns(sol.guess))
        D = rng.normal(size=(6, 6))
        Q = q[None, :] + offset * D / np.linalg.norm(D, axis=1)[:, None]
        F = np.tile(f, (6, 1))
        starts = (guess.z[None, :] + (Q - q[None, :]) @ sens.dz[0][:, :6].T
                  if offset < 1e-3 else None)
        tips, J, C, ok, z_out = model.solve_sensitivities(Q, F, guess, grid=sol.grid,
                                                          starts=starts)
        _, ok_r, Z_r = model.solve_tips(Q, F, guess, grid=sol.grid, starts=starts)
        ref = model._sensitivities(Q, F, Z_r, sol.grid)
        assert ok.all() and ok_r.all()
        assert np.array_equal(z_out, Z_r)
        assert np.array_equal(tips, ref.tips) and np.array_equal(J, ref.J)
        assert np.array_equal(C, ref.C)
        z0 = starts if starts is not None else np.tile(guess.z, (6, 1))
        moved += int((z_out != z0).any(axis=1).sum())
    assert moved >= 60  # rows took steps (of the near ones, 4 of 72 converge where they start)


def test_beta_columns_across_a_segment_bound(model):
    """Moving tube 3 so that its curved part's start crosses tube 2's changes the segments'
    order; the analytic beta columns follow the differences on both sides."""
    q = START.copy()
    for d in (-2e-3, -1e-4, 1e-4, 2e-3):
        qq = q.copy()
        qq[2] += d
        sol = model.solve(qq)
        Ja, _, _ = jacobian_and_compliance(model, qq, sol=sol)
        Jd, _, _ = jacobian_and_compliance(model, qq, sol=sol, method="differences")
        assert rel(Ja, Jd) < 1e-6


def test_straight_cantilever_compliance_and_insertion():
    """A straight tube of length l: C is the cantilever's l^3/3EI laterally and 0 axially; J's
    beta column is the insertion axis (the tip moves one for one with the base)."""
    t = tube_dict(KHADEM.tubes[0], precurvature_per_m=0.0, curved_length_m=0.0)
    robot = robot_from_tubes([t])
    model = Model(robot)
    q = np.array([-0.2, 0.3])
    J, C, _ = jacobian_and_compliance(model, q)
    ell = robot.lengths[0] - 0.2
    c = ell ** 3 / (3.0 * robot.kb[0])
    np.testing.assert_allclose(np.diag(C)[:2], [c, c], rtol=2e-3)
    assert abs(C[2, 2]) < 1e-9 * c
    np.testing.assert_allclose(J[:, 0], [0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(J[:, 1], 0.0, atol=1e-9)  # turning a straight tube moves nothing


def test_single_arc_jacobian_is_the_circle():
    """One curved tube exposed by l: a circular arc of curvature k bending about the material
    x axis (turned by alpha about z), so dx/dbeta is the arc's tangent at the tip,
    Rz(alpha) (0, -sin kl, cos kl), and dx/dalpha the rotation of the tip about z."""
    t = tube_dict(KHADEM.tubes[0], precurvature_per_m=10.0, curved_length_m=0.43,
                  length_m=0.43)
    model = Model(robot_from_tubes([t]))
    k, a = 10.0, 0.4
    q = np.array([-0.33, a])
    ell = 0.1
    J, _, sol = jacobian_and_compliance(model, q)
    tangent = np.array([math.sin(k * ell) * math.sin(a), -math.sin(k * ell) * math.cos(a),
                        math.cos(k * ell)])
    np.testing.assert_allclose(J[:, 0], tangent, atol=1e-6)
    np.testing.assert_allclose(J[:, 1], np.cross([0.0, 0.0, 1.0], sol.tip), atol=1e-7)


def test_spring_held_tip_matches_differences_of_the_spring_solve(model):
    """With a spring the force follows the tip: (I + C K)^-1 J against central differences of
    solve_with_springs, on 5 configurations (tips held by a 200 N/m spring)."""
    for q in configurations(model, 5, seed=3):
        free = model.solve(q)
        spring = Spring(anchor_m=tuple(free.tip + np.array([0.004, -0.003, 0.002])),
                        stiffness_n_per_m=200.0)
        sol = solve_with_springs(model, q, [spring])
        assert sol.converged, sol.reason
        Js, Cs = spring_kinematics(model, sol, [spring])
        h = np.array([2e-5] * 3 + [2e-4] * 3)
        cols = []
        for k in range(6):
            e = np.zeros(6)
            e[k] = 0.5 * h[k]
            xp = solve_with_springs(model, q + e, [spring], sol.guess).tip
            xm = solve_with_springs(model, q - e, [spring], sol.guess).tip
            cols.append((xp - xm) / h[k])
        Jfd = np.array(cols).T
        assert rel(Js, Jfd) < 1e-5
        # an extra force beside the spring
        hf = 2e-4
        Cfd = np.array([(solve_with_springs(model, q, [spring], sol.guess, force=0.5 * hf * e).tip
                         - solve_with_springs(model, q, [spring], sol.guess,
                                              force=-0.5 * hf * e).tip) / hf
                        for e in np.eye(3)]).T
        assert rel(Cs, Cfd) < 1e-5
        # the spring stiffens the tip: every direction is at least as stiff as without
        _, C, _ = jacobian_and_compliance(model, q, sol.force, sol=sol)
        assert np.linalg.eigvalsh(0.5 * (Cs + Cs.T)).max() < np.linalg.eigvalsh(
            0.5 * (C + C.T)).max()


def test_gradient_centres_match_differences(model):
    """J and C at the 13 configurations of the mu derivative, both methods."""
    sol = model.solve(configurations(model, 1, seed=5)[0])
    a = jacobians_around(model, sol, method="analytic")
    d = jacobians_around(model, sol, method="differences")
    for x, y in zip(a[:6], d[:6], strict=True):
        assert rel(x, y) < 1e-6
    for x, y in zip(a[6:], d[6:], strict=True):
        np.testing.assert_array_equal(x, y)


def test_cost_gradient_within_one_percent_of_differences(model):
    """The default reshaping step (analytic J and C, mu differentiated along J's null space)
    against the reference (central differences along every joint, 252 solves), at 10
    configurations: the null-space projection of the gradient, which is what eq. 7 uses, within
    1 %; the analytic whole gradient too; and the commands agree to 10 um (urad)."""
    worst = worst_joints = 0.0
    for q in configurations(model, 10, seed=9):
        tip = model.solve(q).tip
        xd = tip + np.array([1e-3, -5e-4, 2e-4])

        def step(q=q, tip=tip, xd=xd, **kw):
            return Steering(model, SteeringConfig(**kw)).step(q, tip, xd, np.zeros(3))

        ref = step(kinematics="differences", gradient="joints")
        fast = step()
        joints = step(gradient="joints")
        P = np.eye(6) - np.linalg.pinv(ref.J) @ ref.J
        g_ref = P @ ref.cost_grad
        worst = max(worst, float(np.linalg.norm(fast.cost_grad - g_ref) / np.linalg.norm(g_ref)))
        worst_joints = max(worst_joints, float(np.linalg.norm(joints.cost_grad - ref.cost_grad)
                                               / np.linalg.norm(ref.cost_grad)))
        np.testing.assert_allclose(fast.q_cmd, ref.q_cmd, rtol=0, atol=1e-5)
    assert worst < 1e-2, worst
    assert worst_joints < 1e-4, worst_joints


def test_unknown_method_is_named(model):
    with pytest.raises(ValueError, match="kinematics method 'exact'"):
        jacobian_and_compliance(model, START, method="exact")
    with pytest.raises(ValueError, match="unknown kinematics 'exact'"):
        SteeringConfig(kinematics="exact")


def test_unconverged_rows_are_refused(model):
    """A row the solver reports as not converged raises, instead of giving a J; so does a
    solution whose residual Jacobian is singular."""
    sol = model.solve(START)

    class Failing:
        def solve_sensitivities(self, Q, F, guess, *, grid=None, starts=None):
            out = model.solve_sensitivities(Q, F, guess, grid=grid, starts=starts)
            ok = out[3].copy()
            ok[0] = False
            return (*out[:3], ok, out[4])

    with pytest.raises(KinematicsError, match="did not converge"):
        jacobians_at(model, sol, START[None, :] + 1e-5, rows=Failing())
    with pytest.raises(ValueError, match="unsolved configuration"):
        model._solution_sensitivities(model._unsolved(START, np.zeros(3), "test"))


def test_invariants_hold_to_round_off(model):
    """Physics, not a reference: C is symmetric (Maxwell-Betti: a dead load has the potential
    -F . x) to the discretisation's order (RK4 is not symplectic: measured 1e-7 relative at
    4 mm steps); and, unloaded, turning every base together turns the robot rigidly about z
    (the scheme is exactly equivariant), so the alpha columns sum to e3 x tip to round-off."""
    rng = np.random.default_rng(2)
    for q in configurations(model, 10, seed=21):
        f = rng.normal(0.0, 0.1, 3)
        _, Ca, _ = jacobian_and_compliance(model, q, f)
        assert np.abs(Ca - Ca.T).max() < 1e-6 * np.abs(Ca).max()
        J0, _, sol = jacobian_and_compliance(model, q)
        rigid = np.cross([0.0, 0.0, 1.0], sol.tip)
        np.testing.assert_allclose(J0[:, 3:].sum(axis=1), rigid, rtol=0,
                                   atol=1e-9 * np.abs(rigid).max())


def test_default_reshaping_tracks_the_study_circle_like_the_reference():
    """A whole run, not single steps: the study's circle reaches the joint limits, where the
    floored cost is stiff (a forward-difference gradient went wrong there, 5.0 mm RMSE). The
    default step (analytic, along the null space) tracks as the 252-solve reference does. In
    SI, where the null-space motion is largest (it runs at the speed caps)."""
    def run(**kw):
        sc = Scenario(trajectory=study_circle(KHADEM), duration_s=18.0,
                      controller=SteeringConfig(metric="si", **kw))
        return summarize(run_closed_loop(sc, KHADEM))

    fast = run()
    ref = run(kinematics="differences", gradient="joints")
    assert ref["rmse_mm"] < 1.2  # the reference itself tracks (standing still: ~28 mm)
    assert abs(fast["rmse_mm"] - ref["rmse_mm"]) < 0.05, (fast["rmse_mm"], ref["rmse_mm"])
    assert abs(fast["max_error_mm"] - ref["max_error_mm"]) < 0.5
