"""The online estimate of the moduli over closed-loop runs (``ctr experiment estimate``).

Two parts (docs/model.md §9):

- :func:`observability`: the tip's sensitivity to the log multipliers of E and G along a
  run's joints, stacked over the run: its singular values and directions (which combinations
  the tip tells apart), and how much each direction moves the stability margin;
- :func:`run_estimate_experiment`: on seeded plants, the closed loop on the study circle with
  the default safe law, and the estimator fed step by step with the run log's joints and
  measured tip. Against time: the error of each observable combination, the model's tip
  prediction error with the nominal and the estimated moduli, and the margin prediction error.
  It writes ``results.json``, ``results.md`` and ``estimate.png``.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from ctr_common.control.estimation import (
    EstimatorConfig,
    ModuliEstimator,
    stack_sensitivities,
    tip_sensitivity,
)
from ctr_common.control.steering import SteeringConfig
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop, text_progress
from ctr_common.sim.experiments import snap_circle
from ctr_common.sim.study import study_circle

__all__ = ["TRAJECTORIES", "estimate_markdown", "observability", "run_estimate_experiment",
           "true_theta"]

#: the trajectories the experiment runs on, and their default durations (s)
TRAJECTORIES = {"study": 18.0, "snap": 40.0}

#: the sensitivities' central-difference step (log multiplier)
_STEP = 1e-3


def true_theta(nominal: Robot, plant: Robot) -> np.ndarray:
    """A plant's log multipliers of E and G on the nominal design, shape (2n,)."""
    e = [p.young_modulus_pa / t.young_modulus_pa for p, t in zip(plant.tubes, nominal.tubes,
                                                                 strict=True)]
    g = [p.shear_modulus_pa / t.shear_modulus_pa for p, t in zip(plant.tubes, nominal.tubes,
                                                                 strict=True)]
    return np.log(np.array(e + g))


def observability(robot: Robot, Q: np.ndarray, every: int = 5) -> dict:
    """Stacked sensitivities of the nominal model's tip and margin along joints Q.

    Parameters
    ----------
    robot : Robot
        The design (theta = 0).
    Q : numpy.ndarray, shape (K, 2n)
        A run's joints (m, rad), followed warm in order.
    every : int
        Use every ``every``-th configuration.

    Returns
    -------
    dict
        ``singular_mm`` (RMS tip motion, mm per unit log multiplier, largest first),
        ``relative`` (to the largest), ``directions`` (rows: unit vectors over
        ``(ln e_1..n, ln g_1..n)``), ``margin_rms`` and ``margin_max`` (|d margin / d
        direction| over the run, per unit log multiplier), ``configurations``.
    """
    model = Model(robot)
    p = 2 * robot.n
    guess = None
    Hs, Ms = [], []
    for k, q in enumerate(Q):
        sol = model.solve(q, guess=guess)
        if not sol.converged:
            guess = None
            continue
        guess = sol.guess
        if k % every:
            continue
        H, dm, ok = tip_sensitivity(robot, q, np.zeros(p), sol.guess, np.eye(p), _STEP,
                                    margins=True)
        if ok:
            Hs.append(H)
            Ms.append(dm)
    s, Vt = stack_sensitivities(Hs)
    dmv = np.abs(np.array(Ms) @ Vt.T)
    return {"singular_mm": (1e3 * s).tolist(), "relative": (s / s[0]).tolist(),
            "directions": Vt.tolist(), "margin_rms": np.sqrt(np.mean(dmv**2, axis=0)).tolist(),
            "margin_max": dmv.max(axis=0).tolist(), "configurations": len(Hs)}


def _estimate_run(robot: Robot, log: dict, cfg: EstimatorConfig, dirs: np.ndarray) -> dict:
    """Feed one run log to a fresh estimator; per step the errors against the plant."""
    K = int(log["steps_done"])
    est = ModuliEstimator(robot, cfg)
    nominal = Model(robot)
    th_true = true_theta(robot, log["true_robot"])
    comb_err = np.full((K, dirs.shape[0]), np.nan)
    tip_est = np.full(K, np.nan)
    tip_nom = np.full(K, np.nan)
    m_est = np.full(K, np.nan)
    m_nom = np.full(K, np.nan)
    std = np.full(K, np.nan)
    confident = np.zeros(K, dtype=bool)
    accepted = np.zeros(K, dtype=bool)
    guess = None
    for k in range(K):
        q, x_meas, x_true = log["q"][k], log["x_measured"][k], log["x_true"][k]
        sol = nominal.solve(q, guess=guess)
        guess = sol.guess if sol.converged else None
        tip_nom[k] = np.linalg.norm(sol.tip - x_true)
        m_nom[k] = abs(sol.margin - log["margin"][k])
        u = est.update(q, x_meas, k)
        accepted[k] = u.accepted
        tip_est[k] = np.linalg.norm(u.predicted_tip_m - x_true)
        m_est[k] = abs(u.predicted_margin - log["margin"][k])
        comb_err[k] = np.abs(dirs @ (est.theta - th_true))
        std[k] = math.sqrt(np.linalg.eigvalsh(est.basis.T @ est.covariance @ est.basis).max())
        confident[k] = est.confident
    half = K // 2
    first_conf = int(np.argmax(confident)) if confident.any() else None
    return {
        "t": log["t"][:K], "comb_err": comb_err, "tip_est_mm": 1e3 * tip_est,
        "tip_nom_mm": 1e3 * tip_nom, "margin_est": m_est, "margin_nom": m_nom, "std": std,
        "summary": {
            "theta_true": th_true.tolist(), "theta_final": est.theta.tolist(),
            "comb_err_start": comb_err[0].tolist(), "comb_err_final": comb_err[-1].tolist(),
            "tip_nominal_mm_2nd_half": float(np.median(1e3 * tip_nom[half:])),
            "tip_estimated_mm_2nd_half": float(np.median(1e3 * tip_est[half:])),
            "margin_nominal_2nd_half": float(np.median(m_nom[half:])),
            "margin_estimated_2nd_half": float(np.median(m_est[half:])),
            "accepted": int(accepted.sum()), "steps": K,
            "confident_from_s": None if first_conf is None else float(log["t"][first_conf]),
            "final_std": float(std[-1]), "warnings": [e for e in est.events if e[0] == "WARN"],
            "snaps": len(log["snap_events"]),
        },
    }


def run_estimate_experiment(run_dir: str | Path, *, robot: Robot | None = None,
                            plants: int = 10, seed: int = 1, perturbation: float = 0.10,
                            trajectory: str = "study", duration_s: float | None = None,
                            noise_std_m: float | None = None,
                            config: EstimatorConfig | None = None, figures: bool = True,
                            progress: bool = True) -> dict:
    """Run the estimate experiment into ``run_dir``; returns what results.json holds.

    Parameters
    ----------
    run_dir : str or Path
        Output folder.
    robot : Robot, optional
        The nominal design (default :meth:`Robot.default`).
    plants : int
        Plants, seeds ``seed .. seed + plants - 1``.
    seed : int
        First plant seed (the sensor seed is the plant's + 1000).
    perturbation : float
        The plants' E and G within +- this fraction.
    trajectory : str
        "study" (:func:`~ctr_common.sim.study.study_circle`) or "snap" (the snap
        experiment's circle about the insertion axis).
    duration_s : float, optional
        Seconds per run (default: one lap of the study circle, 18 s; two of the snap
        circle, 40 s).
    noise_std_m : float, optional
        The tip sensor's noise, m (default: the estimator's declared noise).
    config : EstimatorConfig, optional
        The estimator's settings (default: the declared ones).
    figures, progress : bool
        Write ``estimate.png``; show progress bars.
    """
    if trajectory not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {', '.join(TRAJECTORIES)}, got "
                         f"{trajectory!r}")
    if plants < 1 or not 0.0 <= perturbation < 1.0:
        raise ValueError(f"plants must be >= 1 and perturbation in [0, 1), got {plants}, "
                         f"{perturbation}")
    robot = robot or Robot.default()
    cfg = config or EstimatorConfig()
    noise = cfg.noise_std_m if noise_std_m is None else noise_std_m
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    traj = study_circle(robot) if trajectory == "study" else snap_circle(robot)
    duration_s = TRAJECTORIES[trajectory] if duration_s is None else float(duration_s)
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    base = Scenario(trajectory=traj, duration_s=duration_s, perturbation=perturbation,
                    noise_std_m=noise).with_law(SteeringConfig().law)
    per: dict[int, dict] = {}
    obs = None
    for s in range(seed, seed + plants):
        sc = replace(base, plant_seed=s, sensor_seed=s + 1000)
        log = run_closed_loop(sc, robot, progress=text_progress(f"plant {s}")
                              if progress else None)
        if obs is None:
            obs = observability(robot, log["q"][:log["steps_done"]])
        dirs = np.array(obs["directions"])[: 2 * robot.n - (1 if cfg.hold_scale else 0)]
        per[s] = _estimate_run(robot, log, cfg, dirs)
    results = _results(robot, per, obs, cfg, perturbation, duration_s, noise, seed)
    results["scenario"]["trajectory"] = trajectory
    if figures:
        _figure(per, run_dir / "estimate.png")
    (run_dir / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (run_dir / "results.md").write_text(estimate_markdown(results))
    return results


def _results(robot, per, obs, cfg, perturbation, duration_s, noise, seed) -> dict:
    rows = {str(s): r["summary"] for s, r in per.items()}
    keys = ("tip_nominal_mm_2nd_half", "tip_estimated_mm_2nd_half", "margin_nominal_2nd_half",
            "margin_estimated_2nd_half")
    start = np.array([r["comb_err_start"] for r in rows.values()])
    final = np.array([r["comb_err_final"] for r in rows.values()])
    summary = {k: {"median": float(np.median([r[k] for r in rows.values()])),
                   "worst": float(np.max([r[k] for r in rows.values()]))} for k in keys}
    summary["comb_err_start"] = {"median": np.median(start, axis=0).tolist(),
                                 "worst": start.max(axis=0).tolist()}
    summary["comb_err_final"] = {"median": np.median(final, axis=0).tolist(),
                                 "worst": final.max(axis=0).tolist()}
    summary["warnings"] = int(sum(len(r["warnings"]) for r in rows.values()))
    summary["confident_runs"] = int(sum(r["confident_from_s"] is not None
                                        for r in rows.values()))
    summary["snaps"] = int(sum(r["snaps"] for r in rows.values()))
    return {"experiment": "estimate", "summary": summary, "plants": rows,
            "observability": obs, "scenario": {
                "robot": robot.name, "seeds": list(per), "first_seed": seed,
                "perturbation": perturbation, "duration_s": duration_s,
                "sensor_noise_m": noise, "law": SteeringConfig().law,
                "estimator": {
                    k: getattr(cfg, k) for k in cfg.__dataclass_fields__}}}


def _figure(per: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    runs = list(per.values())
    t = runs[0]["t"]
    K = min(len(r["t"]) for r in runs)
    t = t[:K]
    comb = np.median(np.array([r["comb_err"][:K] for r in runs]), axis=0)
    for j in range(comb.shape[1]):
        ax[0].semilogy(t, comb[:, j], label=f"v{j + 1}")
    ax[0].set_ylabel("|v . (theta_hat - theta)|\n(median over plants)")
    ax[0].legend(ncol=5, fontsize=8)
    for key, label in (("tip_nom_mm", "nominal"), ("tip_est_mm", "estimated")):
        ax[1].semilogy(t, np.median([r[key][:K] for r in runs], axis=0), label=label)
    ax[1].set_ylabel("tip prediction error (mm)\n(median)")
    ax[1].legend()
    for key, label in (("margin_nom", "nominal"), ("margin_est", "estimated")):
        ax[2].semilogy(t, np.median([r[key][:K] for r in runs], axis=0), label=label)
    ax[2].set_ylabel("|model margin - plant margin|\n(median)")
    ax[2].set_xlabel("t (s)")
    ax[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def estimate_markdown(results: dict) -> str:
    """The results as a Markdown table (per plant, then median and worst)."""
    sc, summ = results["scenario"], results["summary"]
    lines = [
        "# Online estimation of the moduli",
        "",
        f"Robot {sc['robot']}, {sc['trajectory']} circle, {sc['duration_s']:g} s, law "
        f"{sc['law']} (safe), "
        f"plants perturbed within +-{100 * sc['perturbation']:g} %, seeds {sc['seeds']}, tip "
        f"noise {1e3 * sc['sensor_noise_m']:g} mm. Second half of each run: median tip "
        "prediction error and median |model margin - plant margin|; |v_j . (theta_hat - "
        "theta)| at the start and the end (v_j: the observable directions, largest first).",
        "",
        "| plant | tip error nominal (mm) | tip error estimated (mm) | margin error nominal | "
        "margin error estimated | combinations' error start | end | confident from (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def fmt(v):
        return " ".join(f"{x:.3f}" for x in v)

    for s, r in results["plants"].items():
        conf = "-" if r["confident_from_s"] is None else f"{r['confident_from_s']:.2f}"
        lines.append(
            f"| {s} | {r['tip_nominal_mm_2nd_half']:.3f} | {r['tip_estimated_mm_2nd_half']:.3f}"
            f" | {r['margin_nominal_2nd_half']:.4f} | {r['margin_estimated_2nd_half']:.4f} | "
            f"{fmt(r['comb_err_start'])} | {fmt(r['comb_err_final'])} | {conf} |")
    for agg in ("median", "worst"):
        lines.append(
            f"| **{agg}** | {summ['tip_nominal_mm_2nd_half'][agg]:.3f} | "
            f"{summ['tip_estimated_mm_2nd_half'][agg]:.3f} | "
            f"{summ['margin_nominal_2nd_half'][agg]:.4f} | "
            f"{summ['margin_estimated_2nd_half'][agg]:.4f} | "
            f"{fmt(summ['comb_err_start'][agg])} | {fmt(summ['comb_err_final'][agg])} | |")
    lines += ["", f"Plant snaps: {summ['snaps']}; estimator WARN events: {summ['warnings']}; "
              "runs confident: "
              f"{summ['confident_runs']}/{len(results['plants'])}.", ""]
    return "\n".join(lines)
