"""The paper's Section V simulation study: three controllers, safe and literal, on one
perturbed plant, a circle.

``run_study`` runs manipulability reshaping (eq. 7-8), the plain Jacobian law (eq. 6) and damped
least squares (eq. 16) from the paper's start (beta = [-0.2858, -0.2025, -0.0945] m,
alpha = pi/2) with K = 5 I, upsilon = 0.05, lambda = 0.5, T = 50 ms, for 18 s, on the same
perturbed plant (E, G within +-10 %, seeded), and writes to the run folder:

* ``results.json`` / ``results.md``: per controller RMSE and max tip error, min and mean
  isotropy, snap count, joint-limit clamps and compute time per step, beside the paper;
* ``fig3_tracking.png`` and ``fig4_joints.png`` (the paper's Fig. 3 and 4);
* ``<controller>.rrd``: a Rerun recording of each run.

The circle: it starts at the robot's initial tip (so no controller starts with an error),
lies in the horizontal plane of that tip, has a radius of 20 mm and its centre 20 mm to the
side (+y). Going round it needs the tube bases to sweep towards the tip-order limit of tubes
1 and 2 and towards tube 3's entry limit: it lies at the edge of the reachable workspace
(a tighter circle is tracked by every controller, a wider one by none).
"""

from __future__ import annotations

import json
import math
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np

from ctr_common.control.laws import ControlGains
from ctr_common.control.steering import SteeringConfig
from ctr_common.control.trajectories import Circle
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop, text_progress
from ctr_common.sim.run_log import summarize

__all__ = ["PAPER", "ROWS", "STUDY_LAP_S", "row_law", "run_study", "study_circle"]

CONTROLLERS = ("reshaping", "jacobian", "dls")
#: one lap of the study's circle (s): the trajectory's own period, whatever a run's length
STUDY_LAP_S = 18.0
#: the rows of the study: each law as a robot runs it (speed limits, eq. 17 clamps) and as
#: the paper publishes it (``_literal``: no speed limits, no eq. 17; see SteeringConfig.safe)
ROWS = (*CONTROLLERS, *(f"{c}_literal" for c in CONTROLLERS))


def row_law(name: str) -> tuple[str, bool]:
    """``(law, safe)`` of a study row name such as ``"jacobian_literal"``."""
    law = name.removesuffix("_literal")
    if law not in CONTROLLERS:
        raise ValueError(f"unknown study row {name!r}; rows: {', '.join(ROWS)}")
    return law, law == name

# what the paper reports for its Section V study (qualitative) and Section VI experiments
PAPER = {
    "reshaping": "tracks the circle without snapping or joint-limit violation",
    "jacobian": "unable to track; snaps; tubes 2 and 3 collide (joint limits violated)",
    "dls": "unable to track; snaps; tubes 2 and 3 collide (joint limits violated)",
    "experiment_isotropy": {"reshaping": 0.0401, "jacobian": 0.0101, "dls": 0.007},
}


def study_circle(robot: Robot, q0=None, radius_m: float = 0.020, period_s: float = STUDY_LAP_S,
                 offset=(0.0, 1.0, 0.0)) -> Circle:
    """The study's circle: through the tip at ``q0`` (default: the design's ``[start]``), centre
    ``radius_m`` along ``offset``, period ``period_s``."""
    x0 = Model(robot).solve(robot.start_q if q0 is None else q0).tip
    d = np.asarray(offset, dtype=float)
    d /= np.linalg.norm(d)
    center = x0 + radius_m * d
    normal = np.array([0.0, 0.0, 1.0])
    # phase such that the circle starts at x0 (u = x, v = y for a z normal)
    rel = x0 - center
    phase = math.atan2(rel[1], rel[0])
    return Circle(center=center, radius=radius_m, normal=normal, period_s=period_s, phase=phase)


def run_study(run_dir: str | Path, *, robot: Robot | None = None, duration_s: float = 18.0,
              period_s: float = 0.05, plant_seed: int = 1, noise_std_m: float = 0.0,
              upsilon: float = 0.05, controllers=ROWS, radius_m: float = 0.020,
              record: bool = True, figures: bool = True, progress: bool = True,
              extra_upsilon: tuple[float, ...] = (), lap_s: float = STUDY_LAP_S,
              metric: str | None = None) -> dict:
    """Run the study into ``run_dir``; returns the results dict written to results.json.
    The circle takes ``lap_s`` for one lap whatever ``duration_s`` is: a shorter run is the
    same circle cut short. ``metric``: the safe rows' (None: SteeringConfig's default); the
    literal rows are the paper's laws as published, in its SI metric."""
    from ctr_common.runtime.telemetry import RunRecorder
    from ctr_common.sim import figures as figs

    robot = robot or Robot.default()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    traj = study_circle(robot, radius_m=radius_m, period_s=lap_s)
    base = Scenario(trajectory=traj, duration_s=duration_s, plant_seed=plant_seed,
                    noise_std_m=noise_std_m,
                    controller=SteeringConfig(period_s=period_s,
                                              gains=ControlGains(K=5.0, upsilon=upsilon,
                                                                 dls_lambda=0.5)))
    if metric is not None:
        base = replace(base, controller=replace(base.controller, metric=metric))
    runs: dict[str, dict] = {}
    results: dict = {"controllers": {}, "scenario": _describe(base, robot)}
    rec_id = str(uuid.uuid4())
    jobs = [(name, base.with_law(*row_law(name))) for name in controllers]
    for u in extra_upsilon:
        sc = base.with_law("reshaping")
        sc = replace(sc, controller=replace(sc.controller, gains=replace(sc.controller.gains,
                                                                         upsilon=u)))
        jobs.append((f"reshaping_upsilon_{u:g}", sc))
    for name, sc in jobs:
        recorder = None
        if record:
            recorder = RunRecorder(run_dir / f"{name}.rrd", recording_id=f"{rec_id}-{name}",
                                   application_id="ctr-study",
                                   tube_radii_m=[t.outer_diameter_m / 2 for t in robot.tubes])
        t0 = time.perf_counter()
        try:
            log = run_closed_loop(sc, robot, recorder=recorder,
                                  progress=text_progress(name) if progress else None)
        finally:
            if recorder is not None:
                recorder.close()
        summary = summarize(log)
        summary["wall_s"] = time.perf_counter() - t0
        summary["upsilon"] = sc.controller.gains.upsilon
        summary["safe"] = sc.controller.safe
        results["controllers"][name] = summary
        runs[name] = log
    results["paper"] = PAPER
    if figures:  # the paper's Fig. 3 and 4, for the safe laws and for the literal ones
        for suffix, names in (("", CONTROLLERS), ("_literal", [f"{c}_literal" for c in
                                                              CONTROLLERS])):
            shown = {k.removesuffix("_literal"): runs[k] for k in names if k in runs}
            if shown:
                figs.figure_tracking(shown, run_dir / f"fig3_tracking{suffix}.png")
                figs.figure_joints(shown, run_dir / f"fig4_joints{suffix}.png")
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=json_default))
    (run_dir / "results.md").write_text(results_markdown(results))
    _save_logs(run_dir / "runs.npz", runs)
    return results


def json_default(o):
    """``json.dumps(default=)`` for numpy scalars and arrays (anything else as text)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _describe(sc: Scenario, robot: Robot) -> dict:
    c: Circle = sc.trajectory  # type: ignore[assignment]
    g = sc.controller.gains
    return {
        "robot": robot.name, "q0": list(robot.start_q if sc.q0 is None else sc.q0),
        "duration_s": sc.duration_s,
        "period_s": sc.controller.period_s, "K": float(g.K[0, 0]), "upsilon": g.upsilon,
        "dls_lambda": g.dls_lambda, "plant_seed": sc.plant_seed,
        "perturbation": sc.perturbation, "noise_std_m": sc.noise_std_m,
        "circle": {"center_mm": (1e3 * c.center).tolist(), "radius_mm": 1e3 * c.radius,
                   "normal": list(map(float, c.normal)), "period_s": c.period_s},
        "max_speed": {"beta_m_s": sc.controller.max_speed_beta_m_s,
                      "alpha_rad_s": sc.controller.max_speed_alpha_rad_s},
        "penalise_tip_order": sc.controller.penalise_tip_order,
        "metric": {"safe": sc.controller.metric, "literal": sc.with_law("reshaping",
                                                                         False).controller.metric},
        "min_margin": sc.controller.min_margin,
    }


def _save_logs(path: Path, runs: dict[str, dict]) -> None:
    arrays = {}
    for name, log in runs.items():
        for key, v in log.items():
            if isinstance(v, np.ndarray):
                arrays[f"{name}/{key}"] = v
    np.savez_compressed(path, **arrays)


def results_markdown(results: dict) -> str:
    rows = [
        "| controller | RMSE (mm) | max error (mm) | isotropy min / mean (SI) | isotropy min / "
        "mean (mm) | isotropy of C^T Jc min / mean | least margin plant / model | snaps | "
        "eq. 17 violations (max mm) | limit clamps | speed-limited | mean cost | step (ms, "
        "median) | completed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["controllers"].items():
        rows.append(
            f"| {name} | {r['rmse_mm']:.2f} | {r['max_error_mm']:.2f} | "
            f"{r['isotropy_min']:.4f} / {r['isotropy_mean']:.4f} | "
            f"{r['isotropy_mm_min']:.4f} / {r['isotropy_mm_mean']:.4f} | "
            f"{r['isotropy_ume_min']:.2g} / {r['isotropy_ume_mean']:.4f} | "
            f"{r['min_margin']:.3f} / {r['min_model_margin']:.3f} | {r['snaps']} | "
            f"{r['limit_violations']} ({r['max_violation_mm']:.2f}) | {r['limit_clamps']} | "
            f"{r['speed_limited_steps']} | {r['cost_mean']:.4f} | {r['step_ms_median']:.2f} | "
            f"{'yes' if r['completed'] else 'no: ' + r['stopped']} |")
    sc = results["scenario"]
    c = sc["circle"]
    paper = results["paper"]
    lines = [
        "# Section V simulation study: circle near the workspace limits",
        "",
        f"Robot {sc['robot']}, plant moduli perturbed within +-{100 * sc['perturbation']:.0f} % "
        f"(seed {sc['plant_seed']}), start q0 = {sc['q0']}, T = {1e3 * sc['period_s']:.0f} ms, "
        f"{sc['duration_s']:.0f} s, K = {sc['K']:g} I, upsilon = {sc['upsilon']:g}, "
        f"lambda = {sc['dls_lambda']:g}. Circle: centre {np.round(c['center_mm'], 2).tolist()} "
        f"mm, radius {c['radius_mm']:.0f} mm, horizontal, starting at the initial tip.",
        "",
        *rows,
        "",
        "Paper (Sec. V, qualitative): " + "; ".join(
            f"{k}: {paper[k]}" for k in ("reshaping", "jacobian", "dls")) + ".",
        "Paper (Sec. VI, snapping-avoidance experiment, isotropy): " + ", ".join(
            f"{k} {v}" for k, v in paper["experiment_isotropy"].items()) + ".",
        "",
    ]
    return "\n".join(lines)
