"""Springs at the tip: the equilibrium against its definition, a fixed-force solve, a
cantilever in closed form, the unloaded limit, and snapping with a spring attached."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctr_common.model.kinematics import compliance
from ctr_common.model.mechanics import Model
from ctr_common.model.springs import Spring, solve_with_springs, spring_force, springs_from_config
from tests.builders import KHADEM, robot_from_tubes, tube_dict, two_tube_robot

START = np.array(KHADEM.start_q)
PAPER_K = 154.0  # N/m, the paper's 0.154 N/mm


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(KHADEM)


@pytest.fixture(scope="module")
def free(model):
    return model.solve(START)


@pytest.mark.parametrize("offset_mm", [(0.0, 20.0, 0.0), (-12.0, 0.0, 15.0), (5.0, -8.0, -6.0)])
def test_spring_equilibrium_is_its_force_and_a_fixed_force_solve(model, free, offset_mm):
    spring = Spring(tuple(free.tip + 1e-3 * np.array(offset_mm)), PAPER_K)
    sol = solve_with_springs(model, START, [spring])
    assert sol.converged, sol.reason
    # F = K (anchor - tip) at the tip the solution has, to 1e-9 N
    np.testing.assert_allclose(sol.force, spring.force_on(sol.tip), rtol=0, atol=1e-9)
    np.testing.assert_allclose(sol.details["springs"]["force_n"], sol.force, atol=1e-15)
    # a real load: the tip moved towards the anchor, by much more than the tolerance
    assert np.linalg.norm(sol.tip - free.tip) > 1e-3
    assert (sol.tip - free.tip) @ (np.asarray(spring.anchor_m) - free.tip) > 0
    fixed = model.solve(START, sol.force)
    np.testing.assert_allclose(fixed.tip, sol.tip, rtol=0, atol=1e-11)
    # the spring-loaded margin is det of the whole system's Jacobian over its value at the
    # aligned, unloaded robot: dead-load margin x det(I + K C) / det(I + K C_aligned)
    # (docs/model.md §3.8; START is aligned, so C_aligned is C at START unloaded)
    c_here = compliance(model, START, sol.force)
    c_aligned = compliance(model, START)
    eye = np.eye(3)
    expected = sol.details["springs"]["dead_load_margin"] * (
        np.linalg.det(eye + PAPER_K * c_here) / np.linalg.det(eye + PAPER_K * c_aligned))
    assert sol.margin == pytest.approx(expected, rel=1e-5) and sol.margin > 0
    # the potential counts the spring's energy, not the dead load's work
    stretch = np.asarray(spring.anchor_m) - sol.tip
    assert sol.potential == pytest.approx(sol.energy + 0.5 * PAPER_K * stretch @ stretch,
                                          rel=1e-12)


def test_several_springs_add_up(model, free):
    a, b = free.tip + np.array([0.0, 0.015, 0.0]), free.tip + np.array([0.0, -0.005, 0.01])
    springs = [Spring(tuple(a), 100.0), Spring(tuple(b), 54.0)]
    sol = solve_with_springs(model, START, springs)
    assert sol.converged
    np.testing.assert_allclose(sol.force, spring_force(springs, sol.tip), atol=1e-9)
    # two springs act as one of the summed stiffness at the weighted anchor
    one = solve_with_springs(model, START, [Spring(tuple((100 * a + 54 * b) / 154), 154.0)])
    np.testing.assert_allclose(one.tip, sol.tip, atol=1e-11)


def test_weak_spring_gives_the_unloaded_solution(model, free):
    for k in (0.0, 1e-9):
        anchor = tuple(free.tip + np.array([0.0, 0.02, 0.0]))
        sol = solve_with_springs(model, START, [Spring(anchor, k)])
        assert sol.converged
        np.testing.assert_allclose(sol.tip, free.tip, rtol=0, atol=1e-12)
        assert np.abs(sol.force).max() < 1e-10


def test_lateral_spring_on_a_straight_cantilever_matches_beam_theory():
    # tip deflection d under F = K (offset - d) with d = F l^3 / (3 EI):
    # d = K offset / (K + 3 EI / l^3)
    ell = 0.1
    straight = robot_from_tubes([tube_dict(t, precurvature_per_m=0.0) for t in KHADEM.tubes])
    m = Model(straight)
    q = np.array([*(ell - straight.lengths), 0.4, -1.0, 2.0])
    k_beam = 3.0 * straight.kb.sum() / ell**3
    offset = 2e-5  # m: geometric nonlinearity ~1e-7
    for k in (0.2 * k_beam, k_beam, 5.0 * k_beam):
        sol = solve_with_springs(m, q, [Spring((offset, 0.0, ell), k)])
        assert sol.converged
        assert sol.tip[0] == pytest.approx(k * offset / (k + k_beam), rel=5e-3)


def test_warm_start_follows_the_spring_loaded_branch(model, free):
    spring = Spring(tuple(free.tip + np.array([0.0, 0.02, 0.0])), PAPER_K)
    sol = solve_with_springs(model, START, [spring])
    q = START.copy()
    for _ in range(10):
        q[4] += 0.02
        warm = solve_with_springs(model, q, [spring], guess=sol.guess)
        cold = solve_with_springs(model, q, [spring])
        assert warm.converged and not warm.snapped
        np.testing.assert_allclose(warm.tip, cold.tip, atol=1e-10)
        assert warm.margin == pytest.approx(cold.margin, rel=1e-6) and warm.margin > 0
        sol = warm


def test_two_tube_robot_with_a_spring_snaps_once():
    # above the bifurcation threshold, rotating the inner tube once round snaps the robot; a
    # soft spring at the aligned tip does not stop it, and each step is still the spring's
    # equilibrium
    m = Model(two_tube_robot(1.2 * math.pi**2 / 4))
    tip0 = m.solve([0.0, 0.0, 0.0, 0.0]).tip
    spring = Spring(tuple(tip0), 2.0)
    sol = solve_with_springs(m, [0.0, 0.0, 0.0, 0.0], [spring])
    snaps = []
    for a in np.linspace(0.0, 2.0 * math.pi, 241)[1:]:
        sol = solve_with_springs(m, [0.0, 0.0, 0.0, a], [spring], guess=sol.guess)
        assert sol.converged, sol.reason
        np.testing.assert_allclose(sol.force, spring.force_on(sol.tip), atol=1e-9)
        if sol.snapped:
            snaps.append((a, sol.tip_jump))
    assert len(snaps) == 1
    a, jump = snaps[0]
    assert math.pi < a < 2 * math.pi and jump > 0.01


@pytest.mark.parametrize("bad, what", [
    ({"anchor_m": [0.0, 0.0], "stiffness_n_per_m": 1.0}, "anchor_m"),
    ({"anchor_m": [0.0, 0.0, float("nan")], "stiffness_n_per_m": 1.0}, "anchor_m"),
    ({"anchor_m": [0.0, 0.0, 0.1], "stiffness_n_per_m": -1.0}, "stiffness"),
    ({"anchor_m": [0.0, 0.0, 0.1], "stiffness_n_per_m": "stiff"}, "stiffness"),
    ({"anchor_m": [0.0, 0.0, 0.1]}, "missing stiffness_n_per_m"),
    ({"anchor_m": [0.0, 0.0, 0.1], "stiffness_n_per_m": 1.0, "rest_m": 0.1}, "unknown rest_m"),
])
def test_bad_springs_are_refused_by_name(bad, what):
    with pytest.raises(ValueError, match=r"springs\[1\].*" + what):
        springs_from_config([{"anchor_m": [0.0, 0.0, 0.1], "stiffness_n_per_m": 1.0}, bad])


def test_a_spring_holds_the_robot_where_the_same_dead_load_would_not(model, free):
    # 1000 N/m pulling the tip 16 mm down and in: the robot settles a few mm from the anchor
    # under ~4 N, which as a dead load is past a fold (dead-load margin < 0); the spring's own
    # stiffness keeps the equilibrium stable (spring-loaded margin > 0)
    spring = Spring(tuple(free.tip - np.array([0.0, 0.0, 0.016])), 1e3)
    sol = solve_with_springs(model, START, [spring])
    assert sol.converged, sol.reason
    np.testing.assert_allclose(sol.force, spring.force_on(sol.tip), atol=1e-9)
    assert np.linalg.norm(sol.force) > 2.0
    assert sol.details["springs"]["dead_load_margin"] < 0.0 < sol.margin


def test_a_lost_branch_without_recovery_is_reported_not_raised():
    m = Model(two_tube_robot(1.2 * math.pi**2 / 4))
    spring = Spring(tuple(m.solve([0.0, 0.0, 0.0, 0.0]).tip), 2.0)
    sol = solve_with_springs(m, [0.0, 0.0, 0.0, 0.0], [spring])
    for a in np.linspace(0.0, 2.0 * math.pi, 241)[1:]:
        new = solve_with_springs(m, [0.0, 0.0, 0.0, a], [spring], guess=sol.guess, recover=False)
        if not new.converged:
            assert "branch ends" in new.reason and math.pi < a < 2 * math.pi
            return
        sol = new
    pytest.fail("the branch never ended")


def test_ctr_fk_with_springs_prints_the_equilibrium_force(free):
    import json
    import subprocess
    import sys

    # (argparse takes "-4e-15" for an option: plain decimals, as a user types them)
    a = np.round(free.tip + np.array([0.0, 0.02, 0.0]), 9)
    b = np.round(free.tip + np.array([-0.01, 0.0, 0.0]), 9)
    q = [f"{v:.9f}" for v in START]
    p = subprocess.run([sys.executable, "-m", "services.cli", "fk", "--q", *q,
                        "--spring", *(f"{v:.9f}" for v in a), "154", "--spring",
                        *(f"{v:.9f}" for v in b), "50",
                        "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    tip = 1e-3 * np.array(out["tip_mm"])
    np.testing.assert_allclose(out["force_n"], 154.0 * (a - tip) + 50.0 * (b - tip), atol=1e-9)
    assert np.linalg.norm(out["force_n"]) > 0.1
    bad = subprocess.run([sys.executable, "-m", "services.cli", "fk", "--q", *q, "--spring",
                          "0", "0", "nan", "154"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "anchor_m" in bad.stderr and len(bad.stderr.splitlines()) == 1
