"""The tip-loaded Cosserat model against analytic cases, invariants and the bifurcation theory.

Every expected number here comes from closed-form mechanics (arcs, Euler-Bernoulli beams, the
two-tube bifurcation threshold, energy theorems), never from an earlier run of the model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from tests.builders import KHADEM, robot_from_tubes, tube_dict, two_tube_robot

START = np.array([-0.2858, -0.2025, -0.0945, math.pi / 2, math.pi / 2, math.pi / 2])
TWISTED = np.array([-0.25, -0.18, -0.08, 0.3, 1.4, -0.9])


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(KHADEM)


def random_valid_q(rng, robot: Robot, count: int) -> np.ndarray:
    """Random joint values inside eq. 17 with ordered tips."""
    out = []
    L = robot.lengths
    while len(out) < count:
        b1 = rng.uniform(-0.29, -0.20)
        b2 = rng.uniform(b1 + 0.01, min(b1 + L[0] - L[1], -0.02))
        b3 = rng.uniform(b2 + 0.01, min(b2 + L[1] - L[2], -0.001))
        if not (b1 + L[0] >= b2 + L[1] >= b3 + L[2]):
            continue
        out.append([b1, b2, b3, *rng.uniform(-math.pi, math.pi, 3)])
    return np.array(out)


# ---------------------------------------------------------------- analytic cases
def test_zero_precurvature_is_straight_for_any_alpha():
    straight = robot_from_tubes([tube_dict(t, precurvature_per_m=0.0) for t in KHADEM.tubes])
    m = Model(straight)
    rng = np.random.default_rng(1)
    for q in random_valid_q(rng, straight, 5):
        sol = m.solve(q)
        assert sol.converged
        np.testing.assert_allclose(sol.tip, [0.0, 0.0, q[0] + straight.lengths[0]], atol=1e-12)
        np.testing.assert_allclose(sol.backbone[:, :2], 0.0, atol=1e-12)
        np.testing.assert_allclose(sol.backbone[:, 2], sol.s, atol=1e-12)
        assert sol.margin == pytest.approx(1.0)


@pytest.mark.parametrize("alpha", [0.0, 0.7, -2.4])
def test_one_tube_tip_on_circular_arc(alpha):
    kappa, L, Lc, beta = 15.0, 0.2, 0.08, -0.05
    one = robot_from_tubes([tube_dict(KHADEM.tubes[0], length_m=L, curved_length_m=Lc,
                                      precurvature_per_m=kappa)])
    sol = Model(one).solve([beta, alpha])
    assert sol.converged
    a = L + beta - Lc  # exposed straight part
    th = kappa * Lc
    # precurvature about the tube's x axis bends the tangent toward -y of its frame Rz(alpha)
    local = np.array([0.0, -(1.0 - math.cos(th)) / kappa, a + math.sin(th) / kappa])
    c, s = math.cos(alpha), math.sin(alpha)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(sol.tip, Rz @ local, atol=1e-7)  # 1e-4 mm
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(th), -math.sin(th)],
                   [0.0, math.sin(th), math.cos(th)]])
    np.testing.assert_allclose(sol.tip_rotation, Rz @ Rx, atol=1e-7)
    # every backbone point of the curved part lies on the circle of radius 1/kappa
    centre = Rz @ np.array([0.0, -1.0 / kappa, a])
    curved = sol.backbone[sol.s >= a - 1e-12]
    np.testing.assert_allclose(np.linalg.norm(curved - centre, axis=1), 1.0 / kappa, atol=1e-7)


def test_small_tip_force_on_straight_tubes_matches_cantilever():
    ell = 0.1  # all three tips at s = ell, so the exposed beam has EI = sum EI
    straight = robot_from_tubes([tube_dict(t, precurvature_per_m=0.0) for t in KHADEM.tubes])
    m = Model(straight)
    q = np.array([*(ell - straight.lengths), 0.4, -1.0, 2.0])
    ei = straight.kb.sum()
    F = 0.004  # N: deflection ~ 0.035 mm, geometric nonlinearity ~1e-7
    for direction in (np.array([1.0, 0.0, 0.0]), np.array([0.6, -0.8, 0.0])):
        sol = m.solve(q, F * direction)
        assert sol.converged
        expected = F * ell**3 / (3.0 * ei)
        lateral = sol.tip[:2] @ direction[:2]
        assert lateral == pytest.approx(expected, rel=5e-3)
        perp = np.array([-direction[1], direction[0]])
        assert abs(sol.tip[:2] @ perp) < 1e-6 * expected


def test_axial_load_margin_vanishes_at_euler_buckling_load():
    ell = 0.1
    straight = robot_from_tubes([tube_dict(t, precurvature_per_m=0.0) for t in KHADEM.tubes])
    m = Model(straight)
    q = np.array([*(ell - straight.lengths), 0.0, 0.0, 0.0])
    f_cr = math.pi**2 * straight.kb.sum() / (4.0 * ell**2)  # clamped-free column
    loads = f_cr * np.linspace(0.95, 1.05, 41)
    straight_guess = m.solve(q).guess
    margins = []
    for p in loads:
        # the straight column is an equilibrium at every load; study it past its stability
        sol = m.solve(q, [0.0, 0.0, -p], guess=straight_guess, newton_only=True)
        assert sol.converged
        np.testing.assert_allclose(sol.tip, [0, 0, ell], atol=1e-12)
        margins.append(sol.margin)
    margins = np.array(margins)
    assert margins[0] > 0.0
    k = int(np.argmin(np.abs(margins)))
    assert loads[k] == pytest.approx(f_cr, rel=0.01)
    assert abs(margins[k]) < 1e-3 * abs(m.solve(q, [0.0, 0.0, -0.5 * f_cr]).margin)
    # Both lateral modes of a round column buckle at once, so det(B) touches zero without
    # changing sign here: a determinant margin cannot tell this symmetric, doubly degenerate
    # fold from a stable state (CTR configurations with precurvature have simple folds).


# ---------------------------------------------------------------- bifurcation and snapping
def _sweep(m: Model, alphas: np.ndarray, sol):
    tips, margins, snaps = [], [], []
    for k, a in enumerate(alphas):
        sol = m.solve([0.0, 0.0, 0.0, a], guess=sol.guess)
        assert sol.converged, sol.reason
        tips.append(sol.tip)
        margins.append(sol.margin)
        if sol.snapped:
            snaps.append((k, sol.tip_jump))
    return np.array(tips), np.array(margins), snaps, sol


def test_two_tube_below_threshold_rotates_without_snapping():
    m = Model(two_tube_robot(0.9 * math.pi**2 / 4))
    alphas = np.linspace(0.0, 2.0 * math.pi, 721)
    sol0 = m.solve([0.0, 0.0, 0.0, 0.0])
    tips, margins, snaps, _ = _sweep(m, alphas, sol0)
    assert snaps == []
    assert np.all(margins > 0.0)
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert steps.max() < 10 * np.median(steps)  # continuous: no jump (a snap here is ~50x)
    np.testing.assert_allclose(tips[-1], tips[0], atol=1e-9)  # back to aligned after 2 pi


def test_two_tube_above_threshold_snaps_with_hysteresis():
    m = Model(two_tube_robot(1.2 * math.pi**2 / 4))
    alphas = np.linspace(0.0, 2.0 * math.pi, 721)
    sol0 = m.solve([0.0, 0.0, 0.0, 0.0])
    tips, margins, snaps, end = _sweep(m, alphas, sol0)
    assert len(snaps) == 1
    k, jump = snaps[0]
    assert math.pi < alphas[k] < 2 * math.pi - 0.1  # the fold lies past alpha = pi
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert jump > 20 * np.median(steps)  # a real jump, not a drift
    assert np.min(margins[max(0, k - 10):k]) < 0.05  # margin collapses before the snap
    back, _, back_snaps, _ = _sweep(m, alphas[::-1], end)
    back = back[::-1]
    assert len(back_snaps) == 1
    # hysteresis: past pi the way back is on the other branch
    assert np.max(np.linalg.norm(back - tips, axis=1)) > 0.05 * np.linalg.norm(tips[0])
    assert alphas[::-1][back_snaps[0][0]] < math.pi


def test_lost_branch_without_recovery_reports_instead_of_jumping():
    m = Model(two_tube_robot(1.2 * math.pi**2 / 4), recover=False)
    sol = m.solve([0.0, 0.0, 0.0, 3.0])
    assert sol.converged
    lost = m.solve([0.0, 0.0, 0.0, 3.6], guess=sol.guess)
    assert not lost.converged and "lost the stable branch" in lost.reason
    assert np.all(np.isnan(lost.tip))


# ---------------------------------------------------------------- invariants
def test_body_twisting_moment_equals_sum_of_torsions(model):
    sol = model.solve(TWISTED, [0.03, -0.02, 0.01])
    assert sol.converged
    tips = TWISTED[:3] + KHADEM.lengths
    present = sol.s[:, None] <= tips[None, :] + 1e-12
    total = (sol.torsion * KHADEM.kt * present).sum(axis=1)
    scale = np.max(np.abs(total))
    assert scale > 1e-4
    np.testing.assert_allclose(sol.moment_body[:, 2], total, atol=1e-9 * scale)
    # free tip: no moment at the tip, no torsion at each tube's distal end
    assert np.max(np.abs(sol.moment_body[-1])) < 1e-9 * scale
    for i, e in enumerate(sol.tube_end_index):
        assert abs(sol.torsion[e, i]) < 1e-8


def test_energy_theorems(model):
    """Envelope theorem: dV/dalpha_i = -kt_i uz_i(0) (base torque), dV/dF = -tip."""
    F = np.array([0.03, -0.02, 0.01])
    sol = model.solve(TWISTED, F)
    h = 1e-5
    for i in range(3):
        qp, qm = TWISTED.copy(), TWISTED.copy()
        qp[3 + i] += h
        qm[3 + i] -= h
        dv = (model.solve(qp, F, guess=sol.guess).potential
              - model.solve(qm, F, guess=sol.guess).potential) / (2 * h)
        assert dv == pytest.approx(-KHADEM.kt[i] * sol.torsion[0, i], rel=1e-5)
    for k in range(3):
        fp, fm = F.copy(), F.copy()
        fp[k] += h
        fm[k] -= h
        dv = (model.solve(TWISTED, fp, guess=sol.guess).potential
              - model.solve(TWISTED, fm, guess=sol.guess).potential) / (2 * h)
        assert dv == pytest.approx(-sol.tip[k], rel=1e-5)


@pytest.mark.parametrize("force", [(0.0, 0.0, 0.0), (0.05, 0.02, -0.03)])
def test_halving_the_step_moves_the_tip_less_than_1e_4_mm(force):
    rng = np.random.default_rng(3)
    coarse, fine = Model(KHADEM), Model(KHADEM, step_m=Model(KHADEM).step_m / 2)
    for q in [START, TWISTED, *random_valid_q(rng, KHADEM, 3)]:
        a, b = coarse.solve(q, force), fine.solve(q, force)
        assert a.converged and b.converged
        assert np.linalg.norm(a.tip - b.tip) < 1e-7


def test_warm_and_cold_agree_on_the_stable_branch(model):
    rng = np.random.default_rng(5)
    for q in random_valid_q(rng, KHADEM, 5):
        cold = model.solve(q)
        near = q + rng.normal(0.0, [1e-3] * 3 + [0.05] * 3)
        warm = model.solve(q, guess=model.solve(near, guess=cold.guess).guess)
        assert cold.converged and warm.converged and cold.margin > 0
        np.testing.assert_allclose(warm.tip, cold.tip, atol=1e-10)


def test_batch_equals_one_by_one(model):
    base = model.solve(TWISTED, [0.01, 0.0, 0.02])
    rng = np.random.default_rng(11)
    Q = TWISTED + rng.normal(0.0, 1e-3, (13, 6))
    Fs = np.tile([0.01, 0.0, 0.02], (13, 1))
    Fs[::3] = 0.0
    batch = model.solve_batch(Q, Fs, guess=base.guess)
    assert len(batch) == 13 and batch.converged.all()
    for b in range(13):
        one = model.solve(Q[b], Fs[b], guess=base.guess)
        assert np.array_equal(one.tip, batch[b].tip)
        assert np.array_equal(one.backbone, batch[b].backbone)
        assert one.margin == batch[b].margin
    np.testing.assert_array_equal(batch.tips, np.array([s.tip for s in batch]))


def test_backbones_per_tube(model):
    sol = model.solve(START)
    tips = START[:3] + KHADEM.lengths
    for i in range(3):
        bb = sol.tube_backbone(i)
        assert sol.s[len(bb) - 1] == pytest.approx(tips[i], abs=1e-9)
    np.testing.assert_array_equal(sol.tube_backbone(0), sol.backbone)
    # arc length: consecutive nodes are (nearly) as far apart as their s-spacing
    chord = np.linalg.norm(np.diff(sol.backbone, axis=0), axis=1)
    ds = np.diff(sol.s)
    assert np.all(chord <= ds + 1e-12) and np.all(chord > 0.999 * ds)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("q", "match"),
    [
        ([-0.2, -0.1, -0.05, 0.0, 0.0], "has 5 values"),
        ([-0.2, -0.1, float("nan"), 0.0, 0.0, 0.0], r"non-finite values: q\[2\]"),
        ([-0.2, -0.1, 0.01, 0.0, 0.0, 0.0], "beta_3 = 0.01 m > 0"),
        ([-0.2, -0.01, -0.05, 0.0, 0.0, 0.0], "tips out of order: tube 2"),
        ([-0.45, -0.4, -0.3, 0.0, 0.0, 0.0], "behind the entry point"),
        ("abc", "q must be"),
    ],
)
def test_bad_q_raises_value_error_naming_the_problem(model, q, match):
    with pytest.raises(ValueError, match=match):
        model.solve(q)


def test_bad_force_and_batch_shapes(model):
    with pytest.raises(ValueError, match="force has 2 values"):
        model.solve(START, (0.0, 1.0))
    with pytest.raises(ValueError, match="non-finite"):
        model.solve(START, (0.0, math.inf, 0.0))
    with pytest.raises(ValueError, match=r"shape \(B, 6\)"):
        model.solve_batch(np.zeros((3, 5)))


def test_unsolvable_configuration_reports_instead_of_raising(model):
    sol = model.solve(TWISTED, [0.0, 0.0, -50.0])  # far beyond the column's buckling load
    assert not sol.converged
    assert "no stable equilibrium" in sol.reason
    assert np.all(np.isnan(sol.tip)) and sol.backbone.shape == (0, 3)


@pytest.mark.parametrize("force", [(0.0, 0.0, 0.0), (0.03, -0.02, 0.01), (0.0, 0.05, -0.02)])
def test_agrees_with_independent_world_frame_scipy_model(model, force):
    """Same physics, other formulation (world-frame m, adaptive DOP853, MINPACK): 1e-4 mm."""
    from ctr_common.model.reference import ReferenceModel

    ref = ReferenceModel(KHADEM)
    for q in (TWISTED, np.array([-0.2858, -0.2025, -0.0945, 1.57, 2.5, 0.0])):
        sol = model.solve(q, force)
        # start the reference a little off the solution so that it really solves
        r = ref.solve(q, force, sol.guess.z[:3] + 0.05)
        assert sol.converged and r.converged
        assert np.linalg.norm(r.tip - sol.tip) < 1e-7


@pytest.mark.parametrize("loaded", [False, True], ids=["n_unknowns", "loaded_form"])
def test_aligned_reference_b_equals_the_integrated_one(model, loaded):
    """The margin's reference B, integrated as tangent rows only at the uniform aligned state
    (shooting.aligned_b), equals the full integration of that configuration (alpha_i =
    alpha_1, z = 0, F = 0, same grid and formulation) to round-off, on 42 configurations and
    the segments their betas make."""
    from ctr_common.model import shooting as k

    rng = np.random.default_rng(17)
    n = model.n
    nz = n + 2 if loaded else n
    qs = [*random_valid_q(rng, KHADEM, 40), START, TWISTED]
    grid = np.empty(0, dtype=np.int64)
    for q in qs:
        beta = q[:n].copy()
        y, Y, KS, T, TY, TK, bounds, steps, present, keff = k._scratch(n, nz, 2 * n + 6)
        nseg = k.segments(model._tubes, beta, model.step_m, grid, bounds, steps, present, keff)
        mp = k.max_points(beta[0] + KHADEM.lengths[0], model.step_m, n)
        rec = (np.empty(mp), np.empty((mp, 3)), np.empty((mp, 2 * n + 3)))
        ref_int, ref_fast = np.empty((nz, nz)), np.empty((nz, nz))
        k.integrate(model._tubes, np.full(n, q[n]), beta, np.zeros(3), loaded, np.zeros(nz),
                    nz, nz, nseg, bounds, steps, present, keff, False, *rec,
                    np.zeros(n, dtype=np.int64), np.empty(nz), ref_int, y, Y, KS, T, TY, TK, 0,
                    k.NO_DH, k.NO_U)
        k.aligned_b(model._tubes, beta, loaded, nz, nseg, bounds, steps, present, keff,
                    ref_fast, T, TY, TK)
        scale = np.abs(ref_int).max()
        assert scale > 1e-3
        np.testing.assert_allclose(ref_fast, ref_int, rtol=0, atol=1e-12 * scale)
        assert math.isclose(np.linalg.det(ref_fast), np.linalg.det(ref_int), rel_tol=1e-11)


@pytest.mark.parametrize("tubes", [3, 2, 1])
@pytest.mark.parametrize("tangents", [True, False], ids=["newton", "quasi_newton"])
@pytest.mark.parametrize("loaded", [False, True], ids=["unloaded", "tip_force"])
def test_residuals_only_integration_and_its_shape_equal_the_full_one_bit_for_bit(loaded,
                                                                                 tangents, tubes):
    """Newton's integrations leave r, R and the energy out and keep each stage's curvature;
    shooting.shape_from integrates those afterwards. Backbone, tip frame, residuals and B
    (with tangent rows; the quasi-Newton steps integrate none) equal one integration with
    everything along, bit for bit, on 30 configurations with unknowns off the solution (so
    that nothing is zero by accident), for robots of 3, 2 and 1 of the default's tubes. So
    does the energy with tangent rows; without (the residuals-only pass that holds the state
    in registers, shooting._lean_residuals) it is left out, NaN. The psi, uz and mb recorded
    at the nodes are the full integration's, bit for bit, either way."""
    from ctr_common.model import shooting as k

    robot = KHADEM if tubes == 3 else robot_from_tubes(
        [tube_dict(t) for t in KHADEM.tubes[:tubes]])
    model = Model(robot)
    rng = np.random.default_rng(23)
    n = model.n
    nz = n + 2 if loaded else n
    for q3 in [*random_valid_q(rng, KHADEM, 28), START, TWISTED]:
        q = np.r_[q3[:n], q3[3:3 + n]]
        beta, alpha = q[:n].copy(), q[n:].copy()
        F = rng.normal(0.0, 0.2, 3) if loaded else np.zeros(3)
        z = rng.normal(0.0, 2.0, nz)
        runs = []
        for lean in (False, True):
            y, Y, KS, T, TY, TK, bounds, steps, present, keff = k._scratch(n, nz, 2 * n + 6)
            nseg = k.segments(model._tubes, beta, model.step_m, np.empty(0, dtype=np.int64),
                              bounds, steps, present, keff)
            mp = k.max_points(beta[0] + robot.lengths[0], model.step_m, n)
            rec = (np.zeros(mp), np.zeros((mp, 3)), np.zeros((mp, 2 * n + 3)))
            ends, res, B = np.zeros(n, dtype=np.int64), np.empty(nz), np.zeros((nz, nz))
            U = np.empty((int(steps[:nseg].sum()), 4, 4)) if lean else k.NO_U
            npts = k.integrate(model._tubes, alpha, beta, F, loaded, z, nz,
                               nz if tangents else 0, nseg, bounds,
                               steps, present, keff, True, *rec, ends, res, B, y, Y, KS, T, TY,
                               TK, 0, k.NO_DH, U)
            if lean:
                assert np.all(rec[1][1:npts] == 0.0)  # r was not integrated
                assert k.shape_from(model._tubes, beta, nseg, bounds, steps, U, y, True,
                                    rec[0], rec[1], ends) == npts
            runs.append((npts, *(a[:npts].copy() for a in rec), ends.copy(), res.copy(),
                         B.copy(), y[2 * n + 6:2 * n + 18].copy(), y[2 * n + 18]))
        full, lean_run = runs
        assert full[0] > 20
        assert (np.abs(full[6]).max() > 0.1) == tangents  # B is filled iff tangents ran
        assert np.abs(full[3][:, :2 * n]).max() > 0.1  # psi, uz recorded
        assert math.isfinite(full[8]) and full[8] > 0.0
        if not tangents:
            assert math.isnan(lean_run[8])  # the energy is left out of Newton's iterates
            full, lean_run = full[:8], lean_run[:8]
        for a, b in zip(full, lean_run, strict=True):
            assert np.array_equal(a, b)


@pytest.mark.parametrize("grid", [[10, -1, 5, 4, 3], [10, 0, 5, 4, 3], [4.5, 3, 2, 2, 2],
                                  [[4, 3]]], ids=["negative", "zero", "fraction", "2d"])
def test_a_grid_that_is_not_steps_per_segment_is_refused_by_name(model, grid):
    """A reused grid holds RK4 steps per segment, integers >= 1: anything else is a ValueError
    naming the grid (a zero or negative entry would have skipped a segment)."""
    sol = model.solve(START)
    with pytest.raises(ValueError, match="grid must be the RK4 steps per segment"):
        model.solve(START, grid=grid)
    with pytest.raises(ValueError, match="grid must be"):
        model.solve_tips(START[None, :], np.zeros((1, 3)), sol.guess, grid=grid)
    again = model.solve(START, grid=sol.grid)
    assert again.converged and np.array_equal(again.tip, sol.tip)
