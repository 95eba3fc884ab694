"""The paper's Sec. VI experiments on the perturbed plant: step response, trajectory tracking
and force capability against springs (``ctr experiment step | track | force``).

Every experiment starts at the design's ``[start]`` (the paper's start), runs its trials on
plants whose moduli are perturbed within +-10 % (seeds ``seed``, ``seed + 1``, ...; one per
trial), starts each trajectory at the tip where that plant is at the start (as a user of the
rig measures it; :func:`start_tip`), uses the paper's gains (K = 5 I, upsilon = 0.05,
T = 50 ms) and the law as a robot runs it (speed limits, eq. 17 clamps, the stability
filter), and writes into its run folder:

* ``results.json``: ``summary`` (the figures of merit, beside ``paper``), ``trials`` (one
  entry per trial: what defines it and its metrics) and ``scenario``;
* ``results.md``: the summary as a table with a column of the paper's numbers;
* PNG figures like the paper's (Fig. 6, 7, 9);
* ``<trial>.rrd``: a Rerun recording per trial; ``runs.npz``: the run logs.

Everything is seeded: the same arguments give the same numbers to the last bit.

**step** (Fig. 6; paper: mean final error 0.28 mm over 10 trials). A trial commands a 3D step
of 10-25 mm in a seeded random direction to a point the nominal model reaches inside eq. 17,
held for ``duration_s``. Metrics on the plant's true tip: the final error (at the last step),
the settling time (from which the error stays within 5 % of the step) and the overshoot (how
far the tip passes the target along the step, % of the step).

**track** (Fig. 7; paper: RMSE 0.85 mm, largest error 5.6 mm on a helix). ``trials``
trajectories of each kind, seeded and reachable by the nominal model: a line of 10-20 mm in
8 s then held, a sine of 4-8 mm amplitude and 5-8 s period drifting 8-12 mm sideways, and a
helix of 4-8 mm radius, 6-10 s period and 2-5 mm pitch about a random axis, all starting at
the start tip, 10 s each. RMSE over every sample of every trajectory (and per kind), and the
largest error.

**force** (Fig. 9; paper: +55 % force capability with reshaping). A spring of 154 N/m
(0.154 N/mm) is attached with its anchor at the start tip, so it is slack at the start; its
pull direction ``a`` is a seeded random unit vector. The desired tip climbs a staircase away
from the anchor, ``x0 - i d a`` for ``i = 1..levels`` (d = 1 mm, 12 levels), each level held
``hold_s`` (5 s).
The *force capability* of a trial is the largest spring force at the end of a level the robot
holds, a level being held when the tracking error at the end of its hold is <= 0.5 mm (0 if
none is); the stricter capability *in a row* counts only the levels held one after the other
from the first. The same trial is run with the plain
Jacobian law (eq. 6) and with manipulability reshaping for the force task of eq. 13
(nu = 0.15, Lambda = 0.0015 I, the force direction = the spring's pull ``a``); the
improvement is ``100 (mean capability reshaping / mean capability Jacobian - 1)`` %.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from ctr_common.control.laws import ControlGains
from ctr_common.control.steering import SteeringConfig
from ctr_common.control.trajectories import Helix, Line, Sinusoid, Step
from ctr_common.control.trajectories import Path as PathTrajectory
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from ctr_common.model.springs import Spring
from ctr_common.sim.closed_loop import Scenario
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import json_default
from ctr_common.sim.trials import Trial, reachable, run_trials, save_logs

__all__ = ["EXPERIMENTS", "PAPER_SEC6", "markdown", "run_experiment"]

#: what the paper reports for its Sec. VI experiments
PAPER_SEC6 = {
    "step": {"mean_error_mm": 0.28, "trials": 10},
    "track": {"rmse_mm": 0.85, "max_error_mm": 5.6, "max_error_kind": "helix",
              "trials_per_kind": 10},
    "force": {"improvement_pct": 55.0, "trials": 10, "spring_n_per_m": 154.0, "nu": 0.15,
              "stiffness_n_per_m": 0.0015},
}
EXPERIMENTS = ("step", "track", "force")
TRACK_KINDS = ("line", "sinusoid", "helix")
#: the paper's gains (Sec. VI): K = 5 I, upsilon = 0.05
PAPER_GAINS = ControlGains(K=5.0, upsilon=0.05, dls_lambda=0.5)
SETTLE_BAND = 0.05      # settling: within 5 % of the step
HOLD_TOL_M = 0.5e-3     # force: a level is held when its final error is at most this
FORCE_SPRING_N_PER_M = 154.0
FORCE_LEVEL_M = 1e-3


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _perpendicular(rng: np.random.Generator, n: np.ndarray) -> np.ndarray:
    v = _unit(rng)
    v -= (v @ n) * n
    return v / np.linalg.norm(v)


def _config(law: str, period_s: float, **kw) -> SteeringConfig:
    return SteeringConfig(law=law, gains=PAPER_GAINS, period_s=period_s, **kw)


def start_tip(robot: Robot, plant_seed: int, perturbation: float = 0.10) -> np.ndarray:
    """Where the tip of plant ``plant_seed`` is at the start (m): what a user of the rig
    measures before a trial, and where its trajectory starts (the nominal model's start tip
    is up to ~1.5 mm off, which would otherwise count as tracking error)."""
    true = robot.perturbed(plant_seed, perturbation) if perturbation > 0 else robot
    sol = Model(true).solve(np.array(robot.start_q))
    if not sol.converged:
        raise ValueError(f"plant {plant_seed} does not solve at the start: {sol.reason}")
    return sol.tip


def _draw(rng: np.random.Generator, make, model: Model, q0, duration_s: float,
          what: str, tries: int = 200, dt_s: float = 0.25):
    """The first drawn trajectory the nominal model reaches, checked every ``dt_s``
    (ValueError after ``tries``)."""
    for _ in range(tries):
        traj, info = make(rng)
        if reachable(model, q0, traj, duration_s, dt_s=dt_s):
            return traj, info
    raise ValueError(f"no reachable {what} found in {tries} draws")


# ------------------------------------------------------------------------------ the trials
def step_trials(robot: Robot, trials: int, seed: int, law: str, period_s: float = 0.05,
                duration_s: float = 5.0) -> list[Trial]:
    model = Model(robot)
    q0 = np.array(robot.start_q)
    rng = np.random.default_rng([seed, 6])
    out = []
    for i in range(trials):
        x0 = start_tip(robot, seed + i)

        def make(r, x0=x0):
            u, d = _unit(r), r.uniform(0.010, 0.025)
            return (Step(start=x0, target=x0 + d * u, t_step=0.0),
                    {"direction": u.tolist(), "step_mm": 1e3 * d,
                     "target_mm": (1e3 * (x0 + d * u)).tolist()})

        # a step is reachable when its target is: check the target alone
        traj, info = _draw(rng, make, model, q0, 0.0, "step target")
        sc = Scenario(trajectory=traj, controller=_config(law, period_s),
                      duration_s=duration_s, plant_seed=seed + i)
        out.append(Trial(f"step-{i:02d}", sc, {**info, "plant_seed": seed + i}))
    return out


def track_trials(robot: Robot, trials: int, seed: int, law: str, period_s: float = 0.05,
                 duration_s: float = 10.0) -> list[Trial]:
    model = Model(robot)
    q0 = np.array(robot.start_q)
    out = []
    for k, kind in enumerate(TRACK_KINDS):
        rng = np.random.default_rng([seed, 7, k])
        for i in range(trials):
            x0 = start_tip(robot, seed + i)

            def make(r, kind=kind, x0=x0):
                if kind == "line":
                    u, d = _unit(r), r.uniform(0.010, 0.020)
                    return (Line(start=x0, end=x0 + d * u, duration_s=8.0),
                            {"direction": u.tolist(), "length_mm": 1e3 * d})
                if kind == "sinusoid":
                    u = _unit(r)
                    v = _perpendicular(r, u)
                    amp, per, drift = (r.uniform(0.004, 0.008), r.uniform(5.0, 8.0),
                                       r.uniform(0.008, 0.012))
                    return (Sinusoid(center=x0, amplitude=amp * u, period_s=per,
                                     velocity=(drift / duration_s) * v),
                            {"amplitude_mm": 1e3 * amp, "period_s": per,
                             "drift_mm": 1e3 * drift, "direction": u.tolist()})
                n = _unit(r)
                rad, per, pitch = (r.uniform(0.004, 0.008), r.uniform(6.0, 10.0),
                                   r.uniform(0.002, 0.005))
                phase = r.uniform(-math.pi, math.pi)
                h0 = Helix(center=np.zeros(3), radius=rad, normal=n, period_s=per,
                           pitch=pitch, phase=phase)
                centre = x0 - h0.at(0.0)[0]  # so that it starts at the start tip
                return (Helix(center=centre, radius=rad, normal=n, period_s=per, pitch=pitch,
                              phase=phase),
                        {"radius_mm": 1e3 * rad, "period_s": per, "pitch_mm": 1e3 * pitch,
                         "axis": n.tolist()})

            traj, info = _draw(rng, make, model, q0, duration_s, f"{kind} trajectory")
            sc = Scenario(trajectory=traj, controller=_config(law, period_s),
                          duration_s=duration_s, plant_seed=seed + i)
            out.append(Trial(f"{kind}-{i:02d}", sc, {"kind": kind, **info,
                                                      "plant_seed": seed + i}))
    return out


def force_staircase(x0: np.ndarray, pull: np.ndarray, levels: int, hold_s: float,
                    level_m: float = FORCE_LEVEL_M, period_s: float = 0.05) -> PathTrajectory:
    """The force trial's desired tip: ``x0 - i level_m pull`` held for ``hold_s`` each,
    ``i = 1..levels``, each level reached in one control period."""
    ts, ps = [0.0], [x0]
    for i in range(1, levels + 1):
        t = (i - 1) * hold_s
        if i > 1:
            ts.append(t)
            ps.append(x0 - (i - 1) * level_m * pull)
        ts.append(t + period_s)
        ps.append(x0 - i * level_m * pull)
    ts.append(levels * hold_s)
    ps.append(x0 - levels * level_m * pull)
    return PathTrajectory(times_s=np.array(ts), points_m=np.array(ps))


def force_trials(robot: Robot, trials: int, seed: int, law: str, period_s: float = 0.05,
                 levels: int = 12, hold_s: float = 5.0) -> list[Trial]:
    """Each trial twice: the plain Jacobian law, and ``law`` (reshaping) with the force task
    along the spring's pull. A pull direction is kept only when the nominal model reaches the
    whole staircase unloaded inside eq. 17, so that what stops the robot is the spring."""
    if law == "jacobian":
        raise ValueError("the force experiment compares a law with the Jacobian law: give "
                         "another law (reshaping)")
    steps_per_level = hold_s / period_s
    if not (steps_per_level >= 2 and abs(steps_per_level - round(steps_per_level)) < 1e-9):
        raise ValueError(f"hold_s must be a whole number of control periods, at least 2 "
                         f"({2 * period_s:g} s), got {hold_s}")
    model = Model(robot)
    q0 = np.array(robot.start_q)
    rng = np.random.default_rng([seed, 9])
    out = []
    for i in range(trials):
        x0 = start_tip(robot, seed + i)

        def make(r, x0=x0):
            pull = _unit(r)
            return force_staircase(x0, pull, levels, hold_s, period_s=period_s), pull

        traj, pull = _draw(rng, make, model, q0, levels * hold_s, "force staircase",
                           dt_s=hold_s)
        spring = Spring(tuple(x0.tolist()), FORCE_SPRING_N_PER_M)
        info = {"pull": pull.tolist(), "anchor_mm": (1e3 * x0).tolist(),
                "stiffness_n_per_m": FORCE_SPRING_N_PER_M, "levels": levels,
                "hold_s": hold_s, "level_mm": 1e3 * FORCE_LEVEL_M, "plant_seed": seed + i}
        for name, cfg in (
            ("jacobian", _config("jacobian", period_s)),
            (law, _config(law, period_s, force_direction=tuple(pull.tolist()),
                          nu=PAPER_SEC6["force"]["nu"],
                          stiffness_n_per_m=PAPER_SEC6["force"]["stiffness_n_per_m"])),
        ):
            sc = Scenario(trajectory=traj, controller=cfg, duration_s=levels * hold_s,
                          plant_seed=seed + i, springs=(spring,))
            out.append(Trial(f"force-{i:02d}-{name}", sc, {**info, "controller": name}))
    return out


# ------------------------------------------------------------------------------ the metrics
def step_metrics(log: dict, trial: Trial) -> dict:
    n = log["steps_done"]
    if n == 0:
        nan = math.nan
        return {"final_error_mm": nan, "settling_time_s": nan, "overshoot_pct": nan,
                "step_mm": trial.info["step_mm"], "completed": False,
                "stopped": log.get("stopped") or "no step ran", "snaps": 0}
    t, x = log["t"][:n], log["x_true"][:n]
    target = np.array(trial.info["target_mm"]) * 1e-3
    x0 = x[0]
    d = float(np.linalg.norm(target - x0))
    u = (target - x0) / d
    err = np.linalg.norm(x - target, axis=1)
    outside = np.flatnonzero(err > SETTLE_BAND * d)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < n:
        settle = float(t[outside[-1] + 1])
    else:
        settle = math.nan  # not settled by the end
    along = (x - x0) @ u
    return {"final_error_mm": 1e3 * float(err[-1]), "settling_time_s": settle,
            "overshoot_pct": 100.0 * max(0.0, float(along.max()) - d) / d,
            "step_mm": 1e3 * d, "completed": not log["stopped"], "stopped": log["stopped"],
            "snaps": len(log["snap_events"])}


def force_capability(log: dict, levels: int, hold_s: float, period_s: float) -> dict:
    """Per level, the error (mm) and spring force (N) at its end; the capability (N): the
    largest spring force at the end of a level held (error <= 0.5 mm there), and the stricter
    one of the levels held in a row from the first (``capability_in_a_row_n``)."""
    errs, forces = [], []
    n = log["steps_done"]
    for i in range(1, levels + 1):
        k = round(i * hold_s / period_s) - 1
        if k >= n:
            break
        errs.append(1e3 * float(log["error_m"][k]))
        forces.append(float(np.linalg.norm(log["force"][k])))
    held = [e <= 1e3 * HOLD_TOL_M for e in errs]
    cap = max((f for f, h in zip(forces, held, strict=True) if h), default=0.0)
    row, cap_row = 0, 0.0
    for f, h in zip(forces, held, strict=True):
        if not h:
            break
        row, cap_row = row + 1, f
    return {"capability_n": cap, "capability_in_a_row_n": cap_row, "levels_held": sum(held),
            "levels_held_in_a_row": row, "level_error_mm": errs, "level_force_n": forces,
            "max_force_n": float(np.nanmax(np.linalg.norm(log["force"][:n], axis=1)))
            if n else 0.0,
            "completed": not log["stopped"], "stopped": log["stopped"],
            "snaps": len(log["snap_events"])}


# ------------------------------------------------------------------------------ the runner
def run_experiment(which: str, run_dir: str | Path, *, robot: Robot | None = None,
                   trials: int = 10, seed: int = 1, controller: str = "reshaping",
                   record: bool = True, figures: bool = True, progress: bool = True,
                   runner=None, metric: str | None = None, min_margin: float | None = None,
                   **kw) -> dict:
    """Run ``step``, ``track`` or ``force`` into ``run_dir``; returns what results.json holds.
    ``kw``: ``duration_s`` (step, track), ``levels`` and ``hold_s`` (force). ``metric`` and
    ``min_margin`` go to every trial's :class:`SteeringConfig` (None: its default). ``runner``: how
    the trials run, ``(trials, robot, run_dir, application_id=, record=, progress=) -> logs
    by name``; default :func:`run_trials` in this process (``ctr experiment --deploy`` passes
    one that launches the system of a deploy file per trial)."""
    from ctr_common.sim import figures as figs

    if which not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {which!r}; choose one of {', '.join(EXPERIMENTS)}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    robot = robot or Robot.default()
    if robot.start_q is None:
        raise ValueError(f"robot {robot.name!r} has no [start]")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    period = 0.05
    if which == "step":
        jobs = step_trials(robot, trials, seed, controller, period, **kw)
    elif which == "track":
        jobs = track_trials(robot, trials, seed, controller, period, **kw)
    else:
        jobs = force_trials(robot, trials, seed, controller, period, **kw)
    settings = {k: v for k, v in (("metric", metric), ("min_margin", min_margin))
                if v is not None}
    jobs = [replace(j, scenario=replace(j.scenario, controller=replace(j.scenario.controller,
                                                                       **settings)))
            for j in jobs]
    def metrics(job: Trial, log: dict) -> dict:
        if which == "step":
            return step_metrics(log, job)
        if which == "force":
            return force_capability(log, job.info["levels"], job.info["hold_s"], period)
        return {k: v for k, v in summarize(log).items() if k in ("rmse_mm", "max_error_mm")}

    if runner is None:
        logs = run_trials(jobs, robot, run_dir, application_id=f"ctr-experiment-{which}",
                          record=record, progress=progress, metrics=metrics)
    else:
        logs = runner(jobs, robot, run_dir, application_id=f"ctr-experiment-{which}",
                      record=record, progress=progress)
    per_trial = []
    for job in jobs:
        log = logs[job.name]
        entry = {"name": job.name, **job.info, "run": summarize(log)}
        if which != "track":
            entry.update(metrics(job, log))
        per_trial.append(entry)
    summary = _summary(which, jobs, logs, per_trial, controller)
    results = {"experiment": which, "summary": summary, "paper": PAPER_SEC6[which],
               "trials": per_trial,
               "scenario": {"robot": robot.name, "q0": list(robot.start_q),
                            "controller": controller, "seed": seed, "trials": trials,
                            "period_s": period, "K": 5.0, "upsilon": 0.05,
                            "metric": jobs[0].scenario.controller.metric,
                            "min_margin": jobs[0].scenario.controller.min_margin,
                            "perturbation": 0.10, **{k: v for k, v in kw.items()}}}
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    (run_dir / "results.md").write_text(markdown(results))
    save_logs(run_dir / "runs.npz", logs)
    if figures and all(logs[j.name]["steps_done"] for j in jobs):
        if which == "step":
            figs.figure_step({j.name: logs[j.name] for j in jobs}, run_dir / "fig6_step.png")
        elif which == "track":
            shown = {kind: logs[f"{kind}-00"] for kind in TRACK_KINDS}
            figs.figure_track(shown, run_dir / "fig7_tracking.png")
        else:
            figs.figure_force(logs[jobs[0].name], logs[jobs[1].name],
                              np.array(jobs[0].info["pull"]), run_dir / "fig9_force.png",
                              capabilities=[e["capability_n"] for e in per_trial],
                              labels=[e["controller"] for e in per_trial])
    return results


def _pooled_rmse_mm(logs: list[dict]) -> float:
    errs = np.concatenate([lg["error_m"][:lg["steps_done"]] for lg in logs])
    errs = errs[np.isfinite(errs)]
    return float(1e3 * np.sqrt(np.mean(errs**2))) if errs.size else math.nan


def _max_mm(logs: list[dict]) -> float:
    errs = np.concatenate([lg["error_m"][:lg["steps_done"]] for lg in logs])
    return float(1e3 * np.nanmax(errs)) if errs.size else math.nan


def _summary(which: str, jobs: list[Trial], logs: dict, per_trial: list[dict],
             controller: str) -> dict:
    every = [logs[j.name] for j in jobs]
    common = {"trials": len(per_trial) if which != "force" else len(per_trial) // 2,
              "snaps": int(sum(len(lg["snap_events"]) for lg in every)),
              "eq17_violation_steps": int(sum(np.sum(lg["limit_violation_mm"] > 0)
                                              for lg in every)),
              "completed": all(not lg["stopped"] for lg in every),
              "controller": controller}
    if which == "step":
        # the trials that ran to their end (a stopped one has no final error)
        done = [e for e in per_trial if e["completed"]]
        fe = np.array([e["final_error_mm"] for e in done] or [math.nan])
        st = np.array([e["settling_time_s"] for e in done] or [math.nan])
        ov = np.array([e["overshoot_pct"] for e in done] or [math.nan])
        return {**common, "mean_error_mm": float(fe.mean()), "max_final_error_mm":
                float(fe.max()), "settled_trials": int(np.isfinite(st).sum()),
                "completed_trials": len(done),
                "settling_time_s_median": float(np.nanmedian(st)) if np.isfinite(st).any()
                else math.nan, "overshoot_pct_mean": float(ov.mean()),
                "overshoot_pct_max": float(ov.max())}
    if which == "track":
        kinds = {}
        for kind in TRACK_KINDS:
            ks = [logs[j.name] for j in jobs if j.info["kind"] == kind]
            kinds[kind] = {"rmse_mm": _pooled_rmse_mm(ks), "max_error_mm": _max_mm(ks)}
        worst = max(kinds, key=lambda k: kinds[k]["max_error_mm"])
        return {**common, "rmse_mm": _pooled_rmse_mm(every), "max_error_mm": _max_mm(every),
                "max_error_kind": worst, "kinds": kinds,
                "trials_per_kind": len(per_trial) // len(TRACK_KINDS)}
    def pick(key: str, jacobian: bool) -> np.ndarray:
        return np.array([e[key] for e in per_trial if (e["controller"] == "jacobian")
                         == jacobian])

    def gain(a: np.ndarray, b: np.ndarray) -> float | None:
        # None: the Jacobian law held nothing, so no ratio is defined
        return float(100.0 * (b.mean() / a.mean() - 1.0)) if a.mean() > 0 else None

    jac, res = pick("capability_n", True), pick("capability_n", False)
    jac_row, res_row = pick("capability_in_a_row_n", True), pick("capability_in_a_row_n", False)
    return {**common, "improvement_pct": gain(jac, res),
            "improvement_in_a_row_pct": gain(jac_row, res_row),
            "capability_in_a_row_n_mean": {"jacobian": float(jac_row.mean()),
                                           controller: float(res_row.mean())},
            "capability_n_mean": {"jacobian": float(jac.mean()), controller: float(res.mean())},
            "capability_n": {"jacobian": jac.tolist(), controller: res.tolist()},
            "trials_improved": int(np.sum(res > jac)), "trials_worse": int(np.sum(res < jac)),
            "definition": "the largest spring force (N) at the end of a staircase level "
                          "held (tracking error <= 0.5 mm at the end of its hold); in a row: "
                          "only the levels held one after the other from the first"}


def markdown(results: dict) -> str:
    """results.md: the summary beside the paper's numbers, and one row per trial."""
    which, s, p = results["experiment"], results["summary"], results["paper"]
    sc = results["scenario"]
    head = [f"# Sec. VI experiment: {which}", "",
            f"Robot {sc['robot']}, start q0 = {sc['q0']}, controller {sc['controller']}, "
            f"K = 5 I, upsilon = 0.05, T = 50 ms, plant moduli perturbed within +-10 % (seeds "
            f"{sc['seed']}..{sc['seed'] + sc['trials'] - 1}). Snaps: {s['snaps']}; steps "
            f"outside eq. 17: {s['eq17_violation_steps']}; every trial completed: "
            f"{'yes' if s['completed'] else 'no'}.", "",
            "| figure of merit | this model | paper |", "|---|---|---|"]
    rows: list[str] = []
    if which == "step":
        rows = [f"| mean final error (mm) | {s['mean_error_mm']:.3f} | {p['mean_error_mm']} |",
                f"| largest final error (mm) | {s['max_final_error_mm']:.3f} | - |",
                f"| settling time, 5 % (s, median; settled trials) | "
                f"{s['settling_time_s_median']:.2f} ({s['settled_trials']}/{s['trials']}) | - |",
                f"| overshoot (% of the step, mean / max) | {s['overshoot_pct_mean']:.1f} / "
                f"{s['overshoot_pct_max']:.1f} | - |",
                f"| trials | {s['trials']} | {p['trials']} |"]
        trial_head = ["", "| trial | step (mm) | final error (mm) | settling (s) | overshoot "
                      "(%) | snaps |", "|---|---|---|---|---|---|"]
        trial_rows = [f"| {e['name']} | {e['step_mm']:.1f} | {e['final_error_mm']:.3f} | "
                      f"{e['settling_time_s']:.2f} | {e['overshoot_pct']:.1f} | {e['snaps']} |"
                      for e in results["trials"]]
    elif which == "track":
        rows = [f"| RMSE, all trajectories (mm) | {s['rmse_mm']:.3f} | {p['rmse_mm']} |",
                f"| largest error (mm) | {s['max_error_mm']:.3f} ({s['max_error_kind']}) | "
                f"{p['max_error_mm']} ({p['max_error_kind']}) |"]
        rows += [f"| {k}: RMSE / largest (mm) | {v['rmse_mm']:.3f} / {v['max_error_mm']:.3f} "
                 "| - |" for k, v in s["kinds"].items()]
        rows.append(f"| trajectories per kind | {s['trials_per_kind']} | "
                    f"{p['trials_per_kind']} |")
        trial_head = ["", "| trial | RMSE (mm) | largest (mm) | snaps | clamps |",
                      "|---|---|---|---|---|"]
        trial_rows = [f"| {e['name']} | {e['run']['rmse_mm']:.3f} | "
                      f"{e['run']['max_error_mm']:.3f} | {e['run']['snaps']} | "
                      f"{e['run']['limit_clamps']} |" for e in results["trials"]]
    else:
        c = sc["controller"]
        def pct(v):
            return "undefined (the Jacobian law held nothing)" if v is None else f"{v:.1f}"

        rows = [f"| force capability improvement (%) | {pct(s['improvement_pct'])} | "
                f"{p['improvement_pct']} |",
                f"| mean capability, Jacobian / {c} (N) | "
                f"{s['capability_n_mean']['jacobian']:.3f} / {s['capability_n_mean'][c]:.3f} "
                "| - |",
                f"| improvement, levels held in a row (%) | "
                f"{pct(s['improvement_in_a_row_pct'])} | - |",
                f"| trials improved / worse | {s['trials_improved']} / {s['trials_worse']} "
                "| - |", f"| trials | {s['trials']} | {p['trials']} |"]
        trial_head = ["", f"Capability: {s['definition']}.", "",
                      "| trial | controller | capability (N) | in a row (N) | levels held (in a "
                      "row) | largest force (N) | snaps |", "|---|---|---|---|---|---|---|"]
        trial_rows = [f"| {e['name']} | {e['controller']} | {e['capability_n']:.3f} | "
                      f"{e['capability_in_a_row_n']:.3f} | {e['levels_held']} "
                      f"({e['levels_held_in_a_row']}) | {e['max_force_n']:.3f} | {e['snaps']} |"
                      for e in results["trials"]]
    return "\n".join(head + rows + trial_head + trial_rows + [""])
