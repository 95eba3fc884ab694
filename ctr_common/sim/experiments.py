"""The paper's Sec. VI experiments in simulation. This module holds the snapping experiment.

**snap** (``ctr experiment snap``). The paper steers the robot on a 3D trajectory near its
joint limits. It reports that the plain Jacobian law becomes unstable, that DLS violates
eq. 17, and that reshaping avoids the snap. Their isotropies were 0.0401 (reshaping),
0.0101 (Jacobian) and 0.007 (DLS).

The paper does not give its trajectory. This one really snaps the Jacobian law in this model
(checked open loop and closed loop):

- a horizontal circle about the insertion axis, through the tip at the paper's start, so the
  radius is the tip's distance from the axis (~70 mm);
- 20 s per lap, 2 laps.

Going round the axis needs the tubes to turn. The pseudo-inverse does not turn them as one
body: it splits the rotation by their Jacobian columns, so tube 2 winds up against tube 3.
Each row (safe and literal, as in the study) runs on ``trials`` plants (seeds ``seed`` ..
``seed + trials - 1``). The results are:

- ``results.json`` with ``summary``: ``jacobian_literal_snaps``, ``reshaping_snaps``,
  ``reshaping_rmse_mm`` and ``isotropy[row]`` beside the paper's values;
- ``results.md``;
- ``fig8_tracking.png`` / ``fig8_joints.png`` (like the paper's Fig. 8) for the first seed, with
  ``_literal`` variants;
- a Rerun recording per run (``<row>-seed<k>.rrd``).
"""

from __future__ import annotations

import json
import math
import uuid
from pathlib import Path

import numpy as np

from ctr_common.control.steering import PAPER_METRIC, SteeringConfig
from ctr_common.control.trajectories import Circle
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop, text_progress
from ctr_common.sim.run_log import summarize
from ctr_common.sim.study import CONTROLLERS, ROWS, row_law

__all__ = ["PAPER_SNAP_ISOTROPY", "run_snap_experiment", "snap_circle"]

#: the isotropy index the paper recorded in its snapping experiment (Sec. VI)
PAPER_SNAP_ISOTROPY = {"reshaping": 0.0401, "jacobian": 0.0101, "dls": 0.007}


def snap_circle(robot: Robot, q0=None, period_s: float = 20.0) -> Circle:
    """The snap experiment's trajectory: the horizontal circle about the insertion axis (the
    world z axis) through the tip at ``q0`` (default: the design's ``[start]``)."""
    x0 = Model(robot).solve(robot.start_q if q0 is None else q0).tip
    radius = math.hypot(x0[0], x0[1])
    if radius < 1e-3:
        raise ValueError("the start tip is on the insertion axis: no circle about it")
    return Circle(center=np.array([0.0, 0.0, x0[2]]), radius=radius,
                  normal=np.array([0.0, 0.0, 1.0]), period_s=period_s,
                  phase=math.atan2(x0[1], x0[0]))


def run_snap_experiment(run_dir: str | Path, *, robot: Robot | None = None, trials: int = 3,
                        seed: int = 1, rows=ROWS, laps: float = 2.0, period_s: float = 20.0,
                        control_period_s: float = 0.05, record: bool = True,
                        figures: bool = True, progress: bool = True, metric: str | None = None,
                        min_margin: float | None = None, perturbation: float | None = None,
                        uncertainty: float | None = None) -> dict:
    """Run the snap experiment into ``run_dir``; returns what results.json holds. ``metric``
    (the safe rows'; the literal rows are the paper's laws as published, in its metric),
    ``min_margin`` and ``uncertainty`` (the robust margin's, docs/model.md §3.7) go to the
    rows' :class:`SteeringConfig` (None: its default); ``perturbation``: the plants' E and G
    lie within +- this fraction of the design's (None: the :class:`Scenario` default)."""
    from ctr_common.runtime.telemetry import RunRecorder
    from ctr_common.sim import figures as figs

    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    pert = Scenario.perturbation if perturbation is None else float(perturbation)
    if not (0.0 <= pert <= 0.5):  # (NaN too)
        raise ValueError(f"perturbation must be a fraction in [0, 0.5], got {perturbation}")
    unc = SteeringConfig.uncertainty if uncertainty is None else float(uncertainty)
    robot = robot or Robot.default()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    traj = snap_circle(robot, period_s=period_s)
    duration = laps * period_s
    rec_id = str(uuid.uuid4())
    runs: dict[str, dict[int, dict]] = {}
    per_run: dict[str, dict[str, dict]] = {}
    for name in rows:
        law, safe = row_law(name)
        runs[name], per_run[name] = {}, {}
        for s in range(seed, seed + trials):
            cfg = SteeringConfig(law=law, safe=safe, period_s=control_period_s,
                                 metric=(metric or SteeringConfig().metric) if safe
                                 else PAPER_METRIC,
                                 min_margin=(SteeringConfig().min_margin if min_margin is None
                                             else min_margin), uncertainty=unc)
            sc = Scenario(trajectory=traj, duration_s=duration, plant_seed=s, controller=cfg,
                          perturbation=pert)
            recorder = (RunRecorder(run_dir / f"{name}-seed{s}.rrd",
                                    recording_id=f"{rec_id}-{name}-{s}",
                                    application_id="ctr-experiment-snap",
                                    tube_radii_m=[t.outer_diameter_m / 2 for t in robot.tubes])
                        if record else None)
            try:
                log = run_closed_loop(sc, robot, recorder=recorder, progress=text_progress(
                    f"{name} {s}") if progress else None)
            finally:
                if recorder is not None:
                    recorder.close()
            runs[name][s] = log
            per_run[name][str(s)] = {**summarize(log),
                                     "margin_gap_lap2": margin_gap(log, period_s)}
    rows_out = {name: _aggregate(list(per_run[name].values())) for name in rows}
    summary = {
        "jacobian_literal_snaps": rows_out.get("jacobian_literal", {}).get("snaps"),
        "reshaping_snaps": rows_out.get("reshaping", {}).get("snaps"),
        "reshaping_rmse_mm": rows_out.get("reshaping", {}).get("rmse_mm"),
        "isotropy": {name: r["isotropy_mean"] for name, r in rows_out.items()},
        "paper_isotropy": PAPER_SNAP_ISOTROPY,
        "trials": trials,
    }
    c = traj
    results = {
        "experiment": "snap", "summary": summary, "rows": rows_out, "runs": per_run,
        "scenario": {"robot": robot.name, "q0": list(robot.start_q), "seeds": list(
            range(seed, seed + trials)), "duration_s": duration, "laps": laps,
            "control_period_s": control_period_s,
            "metric": {"safe": metric or SteeringConfig().metric, "literal": PAPER_METRIC},
            "min_margin": SteeringConfig().min_margin if min_margin is None else min_margin,
            "perturbation": pert, "uncertainty": unc,
            "circle": {"center_mm": (1e3 * c.center).tolist(), "radius_mm": 1e3 * c.radius,
                       "period_s": c.period_s}},
    }
    if figures:
        for suffix, names in (("", CONTROLLERS), ("_literal", [f"{n}_literal"
                                                              for n in CONTROLLERS])):
            shown = {n.removesuffix("_literal"): runs[n][seed] for n in names if n in runs}
            if shown:
                figs.figure_tracking(shown, run_dir / f"fig8_tracking{suffix}.png")
                figs.figure_joints(shown, run_dir / f"fig8_joints{suffix}.png")
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (run_dir / "results.md").write_text(snap_markdown(results))
    return results


def margin_gap(log: dict, period_s: float) -> float:
    """The median gap between the controller's model and the plant, ``|model_margin -
    margin|``, over the steps from ``t = period_s`` on (the second lap and after).

    Parameters
    ----------
    log : dict
        A run log (:func:`ctr_common.sim.run_log.new_run_log`).
    period_s : float
        The lap's period (s).

    Returns
    -------
    float
        The median gap (dimensionless), NaN when no step of the second lap has both margins.
    """
    done = log["steps_done"]
    t = log["t"][:done]
    gap = np.abs(log["model_margin"][:done] - log["margin"][:done])[t >= period_s]
    gap = gap[np.isfinite(gap)]
    return float(np.median(gap)) if gap.size else float("nan")


def _aggregate(summaries: list[dict]) -> dict:
    """One row over its trials: snaps and violations summed, RMSE over all steps (and each
    trial's), the least margins (the plant's, the model's, the robust one), mean isotropies,
    the median model-plant margin gap over the second lap, the steps the filter held or
    shortened."""
    steps = np.array([s["steps"] for s in summaries], dtype=float)
    rmse = np.array([s["rmse_mm"] for s in summaries])
    return {
        "trials": len(summaries),
        "snaps": int(sum(s["snaps"] for s in summaries)),
        "snapped_trials": int(sum(s["snaps"] > 0 for s in summaries)),
        "first_snap_s": [s["snap_times_s"][0] if s["snap_times_s"] else None
                         for s in summaries],
        "rmse_mm": float(np.sqrt(np.sum(steps * rmse**2) / np.sum(steps))),
        "max_error_mm": float(max(s["max_error_mm"] for s in summaries)),
        "min_margin": float(min(s["min_margin"] for s in summaries)),
        "min_model_margin": float(min(s["min_model_margin"] for s in summaries)),
        "min_robust_margin": float(min(s["min_robust_margin"] for s in summaries)),
        "margin_gap_lap2": float(np.nanmedian([s["margin_gap_lap2"] for s in summaries]))
        if any(np.isfinite(s["margin_gap_lap2"]) for s in summaries) else float("nan"),
        "rmse_mm_trials": [float(r) for r in rmse],
        "rmse_mm_median": float(np.median(rmse)),
        "stability_limited_steps": int(sum(s["stability_limited_steps"] for s in summaries)),
        "limit_violations": int(sum(s["limit_violations"] for s in summaries)),
        "max_violation_mm": float(max(s["max_violation_mm"] for s in summaries)),
        "isotropy_mean": float(np.mean([s["isotropy_mean"] for s in summaries])),
        "isotropy_min": float(min(s["isotropy_min"] for s in summaries)),
        "isotropy_mm_mean": float(np.mean([s["isotropy_mm_mean"] for s in summaries])),
        "completed": all(s["completed"] for s in summaries),
    }


def snap_markdown(results: dict) -> str:
    sc, summ = results["scenario"], results["summary"]
    lines = [
        "# Snapping experiment (Sec. VI): a circle about the insertion axis",
        "",
        f"Robot {sc['robot']}, start q0 = {sc['q0']}, circle radius "
        f"{sc['circle']['radius_mm']:.1f} mm about the z axis at z = "
        f"{sc['circle']['center_mm'][2]:.1f} mm, {sc['circle']['period_s']:.0f} s per lap, "
        f"{sc['laps']:g} laps, T = {1e3 * sc['control_period_s']:.0f} ms, plant seeds "
        f"{sc['seeds']}, moduli within +-{sc.get('perturbation', 0.1):g}, the safe rows' "
        f"uncertainty {sc.get('uncertainty', 0.0):g}.",
        "",
        "| row | snaps (trials snapped) | first snap (s) | RMSE (mm; median of trials) | max "
        "error (mm) | least margin: plant / model / robust | median model-plant gap, lap 2 | "
        "steps held or shortened | eq. 17 violations (deepest mm) | isotropy mean (paper) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["rows"].items():
        paper = PAPER_SNAP_ISOTROPY.get(name)
        first = ", ".join("-" if t is None else f"{t:.1f}" for t in r["first_snap_s"])
        lines.append(
            f"| {name} | {r['snaps']} ({r['snapped_trials']}/{r['trials']}) | {first} | "
            f"{r['rmse_mm']:.2f} ({r['rmse_mm_median']:.2f}) | {r['max_error_mm']:.2f} | "
            f"{r['min_margin']:.3f} / {r['min_model_margin']:.3f} / "
            f"{r['min_robust_margin']:.3f} | {r['margin_gap_lap2']:.3f} | "
            f"{r['stability_limited_steps']} | "
            f"{r['limit_violations']} ({r['max_violation_mm']:.2f}) | "
            f"{r['isotropy_mean']:.4f}" + (f" ({paper})" if paper is not None else "") + " |")
    lines += ["", f"Summary: {json.dumps(summ)}", ""]
    return "\n".join(lines)
