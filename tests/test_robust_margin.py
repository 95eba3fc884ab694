"""The robust stability margin: the ensemble of plausible plants, its members and bounds, the
stability filter on the least margin over them, and ``[controller] uncertainty``.

Real models throughout: the snap experiment's circle, on the plant that snaps every safe law
today (seed 3, moduli within +-15 %; ``ctr experiment snap --perturbation 0.15``)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from ctr_common.control.ensemble import DIRECTIONS, MemberModels, PlantEnsemble
from ctr_common.control.limits import LimitKind
from ctr_common.control.steering import Steering, SteeringConfig
from ctr_common.model.mechanics import Model
from ctr_common.runtime.config import DeployConfig, parse_deploy
from ctr_common.runtime.settings import ControllerConfig
from ctr_common.sim.closed_loop import Scenario, run_closed_loop
from ctr_common.sim.experiments import snap_circle
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM

N = KHADEM.n
#: run logs of main (615bd01), before the robust margin: the keys compared bit for bit
MAIN_RUNS = Path(__file__).parent / "data" / "runs_main_615bd01.npz"
SNAPPING_SEED, SNAPPING_PERTURBATION = 3, 0.15


# ------------------------------------------------------------------------------- members
def test_default_members_lie_on_the_bounds_of_the_declared_uncertainty():
    u = 0.15
    ens = PlantEnsemble.from_uncertainty(N, u)
    assert ens.size == 4 * N + 2 * N == 18 and len(set(ens.names)) == 18
    e, g = ens.multipliers()
    f = np.hstack([e, g])
    assert np.all(f >= 1 - u - 1e-12) and np.all(f <= 1 + u + 1e-12)
    moved = np.abs(f - 1) > 1e-12
    # axes: one modulus at an end of its range; ratios: E_i and G_i of one tube, apart
    for k, name in enumerate(ens.names):
        if "/" in name:
            i = int(name[1]) - 1
            assert moved[k].sum() == 2 and moved[k, i] and moved[k, N + i]
            assert (e[k, i] - 1) * (g[k, i] - 1) < 0
        else:
            assert moved[k].sum() == 1
        assert np.allclose(np.abs(f[k][moved[k]] - 1), u, atol=1e-12)
    # no member along the uniform scale (it leaves an unloaded margin unchanged)
    assert not any(np.ptp(t) < 1e-12 for t in ens.thetas)
    assert PlantEnsemble.from_uncertainty(N, 0.0) is None
    assert PlantEnsemble.from_uncertainty(N, u, ("ratios",)).size == 2 * N
    assert set(DIRECTIONS) == {"axes", "ratios"}


def test_uniform_scale_leaves_the_margin_unchanged():
    """Why no member scales every modulus: at an unloaded, twisted configuration (margin
    0.876) the margin of every modulus times 1.15 is the nominal one to round-off, where the
    tube-1 ratio member moves it by 0.0086 and the E_3 member by 0.0005."""
    q = np.array(KHADEM.start_q)
    q[N:] = [math.pi / 2, 0.3, -0.6]
    m0 = Model(KHADEM).solve(q).margin
    assert 0.8 < m0 < 0.95
    assert abs(Model(KHADEM.with_moduli(1.15, 1.15)).solve(q).margin - m0) < 1e-12
    ens = PlantEnsemble.from_uncertainty(N, 0.15)
    by_name = dict(zip(ens.names, ens.robots(KHADEM), strict=True))
    assert Model(by_name["E1/G1-"]).solve(q).margin - m0 < -0.008
    assert abs(Model(by_name["E3+"]).solve(q).margin - m0) > 1e-4


def test_members_from_an_estimate():
    theta = np.array([0.05, -0.02, 0.0, 0.01, 0.03, -0.04])
    P = np.diag([1e-4, 4e-4, 0.0, 1e-4, 1e-4, 9e-4])
    ens = PlantEnsemble.from_estimate(theta, P, sigmas=2.0)
    assert ens.size == 10  # the known direction (variance 0) gets no member
    assert np.allclose(ens.thetas.mean(axis=0), theta)
    d = np.sort(np.abs(ens.thetas - theta).max(axis=1))[::-1]
    assert d[0] == pytest.approx(2 * 0.03) and d[-1] == pytest.approx(2 * 0.01)
    clipped = PlantEnsemble.from_estimate(theta, 100 * P, bounds=0.15)
    e, g = clipped.multipliers()
    assert np.all(np.hstack([e, g]) >= 0.85 - 1e-12) and np.all(np.hstack([e, g]) <= 1.15 + 1e-12)
    only = PlantEnsemble.from_estimate(theta, np.zeros((6, 6)))
    assert only.names == ("estimate",) and np.array_equal(only.thetas[0], theta)


@pytest.mark.parametrize(("call", "why"), [
    (lambda: PlantEnsemble.from_uncertainty(N, float("nan")), "uncertainty"),
    (lambda: PlantEnsemble.from_uncertainty(N, -0.1), "uncertainty"),
    (lambda: PlantEnsemble.from_uncertainty(N, 0.1, ("diagonal",)), "directions"),
    (lambda: PlantEnsemble(np.zeros((0, 6)), ()), "at least one member"),
    (lambda: PlantEnsemble(np.full((1, 6), np.nan), ("x",)), "finite"),
    (lambda: PlantEnsemble.from_estimate(np.zeros(6), -np.eye(6)), "positive semi-definite"),
    (lambda: PlantEnsemble.from_estimate(np.zeros(6), np.eye(5)), "P"),
    (lambda: SteeringConfig(uncertainty=float("nan")), "uncertainty"),
    (lambda: SteeringConfig(uncertainty=-0.05), "uncertainty"),
    (lambda: Steering(Model(KHADEM)).set_ensemble(PlantEnsemble(np.zeros((1, 4)), ("x",))),
     "2 tubes"),
])
def test_bad_ensembles_and_uncertainties_are_refused(call, why):
    with pytest.raises(ValueError, match=why):
        call()


# ------------------------------------------------------------------- today's behaviour
@pytest.mark.parametrize("case", ["study_reshaping", "snap_jacobian"])
def test_without_uncertainty_a_run_is_main_s_bit_for_bit(case):
    """uncertainty 0: the run log of main's code (the snap case has 123 steps held by the
    filter at min_margin 0.3), every key compared exactly; the robust margin is the model's."""
    robot = KHADEM
    if case == "study_reshaping":
        sc = Scenario(trajectory=study_circle(robot), duration_s=2.0,
                      controller=SteeringConfig(uncertainty=0.0))
    else:
        sc = Scenario(trajectory=snap_circle(robot), duration_s=40.0, plant_seed=2,
                      controller=SteeringConfig(law="jacobian", min_margin=0.3,
                                                uncertainty=0.0))
    log = run_closed_loop(sc, robot)
    main = np.load(MAIN_RUNS)
    keys = [k.split("/")[1] for k in main.files if k.startswith(case + "/")]
    assert int(main[f"{case}/steps_done"]) == log["steps_done"]
    done = log["steps_done"]
    for key in keys:
        if key != "steps_done":
            assert np.array_equal(main[f"{case}/{key}"], log[key][:done], equal_nan=True), key
    if case == "snap_jacobian":
        assert int(log["stability_limited"].sum()) == 123
    assert np.array_equal(log["robust_margin"], log["model_margin"], equal_nan=True)


# ----------------------------------------------------------------------- the filter
@pytest.fixture(scope="module")
def snapping_runs():
    """The safe DLS law on the plant that snaps it: nominal filter and robust filter."""
    traj = snap_circle(KHADEM)
    out = {}
    for u in (0.0, 0.15):
        sc = Scenario(trajectory=traj, duration_s=40.0, plant_seed=SNAPPING_SEED,
                      perturbation=SNAPPING_PERTURBATION,
                      controller=SteeringConfig(law="dls", uncertainty=u))
        out[u] = run_closed_loop(sc, KHADEM)
    return out


def test_a_plant_the_nominal_filter_lets_snap_is_held_by_the_robust_one(snapping_runs):
    nominal, robust = snapping_runs[0.0], snapping_runs[0.15]
    # today: the nominal filter lets the plant snap (by more than 50 mm)
    assert len(nominal["snap_events"]) >= 1 and nominal["snap_events"][0].tip_jump_m > 0.05
    k_nominal = (int(np.argmax(nominal["stability_limited"]))
                 if nominal["stability_limited"].any() else nominal["steps_done"])
    # robust: no snap, the filter acts, and where it first does the nominal model alone would
    # have let the step go (its margin well above the floor): a member set it
    assert robust["snap_events"] == [] and robust["stopped"] == ""
    k = int(np.argmax(robust["stability_limited"]))
    assert robust["stability_limited"][k]
    assert robust["model_margin"][k] > 0.2 and robust["robust_margin"][k] < 0.12
    assert k < k_nominal  # long before the nominal filter would act
    first = next(m for t, lvl, m in robust["events"] if m.startswith("stability:"))
    assert "(E" in first or "(G" in first  # named after the member, not the nominal model
    done = robust["steps_done"]
    assert np.nanmin(robust["robust_margin"][:done]) >= 0.1 - 1e-9
    assert np.all(robust["robust_margin"][:done] <= robust["model_margin"][:done] + 1e-12)
    assert np.nanmin(robust["margin"][:done]) > 0.1  # the plant stayed far from its fold
    # slid, shortened or held, no step is faster than the speed limits
    cfg = SteeringConfig()
    cap = np.array([cfg.max_speed_beta_m_s] * N + [cfg.max_speed_alpha_rad_s] * N)
    speed = np.abs(np.diff(robust["q"][:done], axis=0)) / cfg.period_s / cap
    assert speed.max() <= 1.0 + 1e-9


def test_a_member_that_loses_its_branch_rejects_the_candidate(snapping_runs):
    """A strongly wrong member (E_1 x 0.6, G_1 x 1.4) walked along today's path loses its
    branch where the nominal model is fine: the filter, with the floor out of the way, still
    refuses that step; without the member it takes it."""
    path = snapping_runs[0.0]["q"][:snapping_runs[0.0]["steps_done"]]
    theta = np.zeros((1, 2 * N))
    theta[0, 0], theta[0, N] = math.log(0.6), math.log(1.4)
    ens = PlantEnsemble(theta, ("soft-bending",))
    walker = MemberModels(KHADEM, ens)
    nominal = Model(KHADEM)
    prev = None
    for k in range(path.shape[0]):
        s = walker.solve_at(0, path[k], walker.guesses[0])
        if s.solution is None:
            break
        walker.guesses[0], prev = s.solution.guess, k
    else:
        pytest.fail("the member never lost its branch along the path")
    q_a, q_b = path[prev], path[prev + 1]
    cfg = SteeringConfig(law="dls", min_margin=1e-6)
    st = Steering(nominal, cfg, ensemble=ens)
    st._members.guesses[0] = walker.guesses[0]  # the branch it followed to q_a
    sol = st.nominal(q_a)
    assert Model(KHADEM).solve(q_b, guess=sol.guess).margin > 0.1  # the nominal is fine
    members, robust, who, lost = st._robust_now(sol, q_a)
    assert who == "soft-bending" or robust == sol.margin
    assert members[0].solution is not None and lost == []
    q, _, r, _, events = st._stability_filter(sol, q_a, q_b, members, robust)
    assert not np.array_equal(q, q_b) and events and events[0].kind == LimitKind.STABILITY
    assert "soft-bending" in events[0].message and r >= min(1e-6, robust)
    alone = Steering(Model(KHADEM), dataclasses.replace(cfg, uncertainty=0.0))
    sol2 = alone.nominal(q_a)
    q2, *_, events2 = alone._stability_filter(sol2, q_a, q_b, [], sol2.margin)
    assert np.array_equal(q2, q_b) and events2 == []
    # were the joints at q_b anyway (a service whose axes went on), the member is reported
    # lost there and solved again from the aligned configuration
    _, lost_b = st._members.follow(q_b)
    assert lost_b == ["soft-bending"]


def test_in_lockstep_each_member_is_solved_once_a_step():
    """The members' solutions at the last command are their solutions at the joints now: after
    the first step (every member at q_now and at the command, 36 solves) a step that keeps its
    command solves each of the 18 members once; the robust margin is the least one."""
    traj = study_circle(KHADEM)
    st = Steering(Model(KHADEM), SteeringConfig(law="jacobian"))
    q = np.array(KHADEM.start_q)
    model = Model(KHADEM)
    guess = None
    counts = []
    for k in range(6):
        tip = model.solve(q, guess=guess)
        guess = tip.guess
        xd, xd_dot = traj.at(0.05 * k)
        rep = st.step(q, tip.tip, xd, xd_dot)
        counts.append(rep.ensemble_solves)
        assert rep.robust_margin <= rep.margin and rep.stability == []
        q = rep.q_cmd
    assert counts[0] == 36 and counts[1:] == [18] * 5


# ------------------------------------------------------------------------- settings
def test_uncertainty_round_trips_through_the_deploy_file():
    assert ControllerConfig().uncertainty == SteeringConfig().uncertainty == 0.15
    cfg = parse_deploy("[controller]\nuncertainty = 0.05\n")
    assert cfg.controller.uncertainty == 0.05
    again = parse_deploy(cfg.to_toml(), "<round trip>")
    assert again.controller.uncertainty == 0.05
    st = SteeringConfig.from_table(again.controller, period_s=0.05)
    assert st.uncertainty == 0.05
    assert DeployConfig().controller.uncertainty == 0.15
    with pytest.raises(ValueError, match=r"uncertainty = -0.1: must be in \[0, 0.5\]"):
        parse_deploy("[controller]\nuncertainty = -0.1\n")


def test_the_multiprocess_run_log_carries_the_robust_margin():
    """The controller's status carries the robust margin, and the run log a launch collects
    (RunCollector) has it per step beside the model's margin."""
    from types import SimpleNamespace

    from ctr_common.runtime.messages import ControllerStatus, decode, encode
    from ctr_common.sim.run_log import RunCollector

    st = ControllerStatus(tick=3, t_sim=0.15, margin=0.61, robust_margin=0.42,
                          x_desired=np.array([0.0, 0.01, 0.2]),
                          x_measured=np.array([0.0, 0.011, 0.2]))
    wire = encode(st)
    assert decode(wire, ControllerStatus).robust_margin == 0.42
    col = RunCollector(N)
    col.on_status(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: wire)))
    log = col.log(KHADEM, realtime=False)
    assert log["steps_done"] == 1 and col.rejected == 0
    assert log["robust_margin"][0] == 0.42 and log["model_margin"][0] == 0.61
