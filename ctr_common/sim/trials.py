"""Batches of closed-loop trials, as the Sec. VI experiments run them: reachability of the
trajectories they draw, one progress bar over the batch, a Rerun recording per trial, and the
run logs saved beside the results.

Reachability: a trajectory is kept only when the *nominal* model (what a user of the rig knows)
reaches every one of its points sampled every ``dt`` s with the joints inside eq. 17 and the
tip order, by damped least squares warm-started along the path; the plant, whose moduli are
perturbed, may still fall a little short, which the trial then shows.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ctr_common.control.limits import enforce_limits
from ctr_common.control.trajectories import Trajectory
from ctr_common.model.kinematics import KinematicsError, jacobian_and_compliance
from ctr_common.model.mechanics import Model, Solution
from ctr_common.model.robot import Robot
from ctr_common.sim.closed_loop import Scenario, run_closed_loop, text_progress

__all__ = ["Trial", "reachable", "run_trials", "save_logs"]


@dataclass(frozen=True)
class Trial:
    """One closed-loop run of an experiment: its name (file stem of its recording), its
    scenario and what defines it (JSON-ready, SI units)."""

    name: str
    scenario: Scenario
    info: dict = field(default_factory=dict)


def _reach_point(model: Model, sol: Solution, target: np.ndarray, robot: Robot,
                 tol_m: float, max_iter: int) -> Solution | None:
    """DLS from ``sol`` to the joints whose nominal tip is ``target`` (None: not reached)."""
    lam = 1e-3  # m: damping, a tenth of the Jacobian's beta scale
    for _ in range(max_iter):
        err = target - sol.tip
        if float(np.linalg.norm(err)) <= tol_m:
            return sol
        try:
            J, _, _ = jacobian_and_compliance(model, sol.q, sol.force, sol=sol)
        except KinematicsError:
            return None
        dq = J.T @ np.linalg.solve(J @ J.T + lam**2 * np.eye(3), err)
        step = float(np.linalg.norm(err))
        if step > 2e-3:  # m: walk in short steps so the branch is followed
            dq *= 2e-3 / step
        q, _ = enforce_limits(sol.q + dq, sol.q, robot)
        new = model.solve(q, guess=sol.guess)
        if not new.converged or new.snapped or not (new.margin > 0.05):
            return None
        if np.allclose(new.q, sol.q, rtol=0.0, atol=1e-12):
            return None  # held at a limit: the point lies beyond it
        sol = new
    return None


def reachable(model: Model, q0, trajectory: Trajectory, duration_s: float, *,
              dt_s: float = 0.25, tol_m: float = 1e-4, max_iter: int = 60) -> bool:
    """Does the nominal model reach every point of ``trajectory`` on ``[0, duration_s]``
    (every ``dt_s``) from ``q0``, inside eq. 17, without snapping (tolerance ``tol_m``)?"""
    sol = model.solve(q0)
    if not sol.converged:
        return False
    for t in np.arange(0.0, duration_s + 1e-9, dt_s):
        got = _reach_point(model, sol, trajectory.at(float(t))[0], model.robot, tol_m, max_iter)
        if got is None:
            return False
        sol = got
    return True


def run_trials(trials: Sequence[Trial], robot: Robot, run_dir: Path | None, *,
               application_id: str, record: bool = True, progress: bool = True,
               metrics: Callable[[Trial, dict], dict] | None = None,
               record_every: int = 2) -> dict[str, dict]:
    """Run the trials one after the other; returns their run logs by name. With ``record``
    each writes ``<run_dir>/<name>.rrd`` (every ``record_every``-th step whole: at 2, the
    recording costs a reshaping trial ~20 % instead of ~45 %), ending with the trial's
    ``metrics`` (a dict of
    numbers from its trial and log) in the recording's event log; with ``progress`` one bar
    on stderr counts the steps of the whole batch."""
    from ctr_common.runtime.telemetry import RunRecorder

    total = sum(t.scenario.steps for t in trials)
    bar = text_progress(application_id) if progress else None
    done = [0]
    shown = [0]
    rec_id = str(uuid.uuid4())
    logs: dict[str, dict] = {}
    for trial in trials:
        recorder = None
        if record and run_dir is not None:
            recorder = RunRecorder(run_dir / f"{trial.name}.rrd",
                                   recording_id=f"{rec_id}-{trial.name}",
                                   application_id=application_id,
                                   tube_radii_m=[t.outer_diameter_m / 2 for t in robot.tubes])

        def show(k: int, _total: int, info: dict) -> None:
            if bar is not None:
                shown[0] = done[0] + k
                bar(shown[0], total, info)

        try:
            log = run_closed_loop(trial.scenario, robot, recorder=recorder, progress=show,
                                  record_every=record_every)
            if recorder is not None and metrics is not None:
                found = metrics(trial, log)
                text = ", ".join(f"{k} {v:.4g}" for k, v in found.items()
                                 if isinstance(v, int | float) and not isinstance(v, bool))
                last = max(log["steps_done"] - 1, 0)
                recorder.log_step(last, last * trial.scenario.controller.period_s,
                                  events=[("INFO", f"{trial.name}: {text}")])
        finally:
            if recorder is not None:
                recorder.close()
        done[0] += trial.scenario.steps
        logs[trial.name] = log
    if bar is not None and total and shown[0] < total:  # a trial stopped early: close the bar
        bar(total, total, {})
    return logs


def save_logs(path: Path, logs: dict[str, dict]) -> None:
    """The run logs' arrays in one ``.npz`` (``<trial>/<key>``)."""
    arrays = {f"{name}/{key}": v for name, log in logs.items() for key, v in log.items()
              if isinstance(v, np.ndarray)}
    np.savez_compressed(path, **arrays)
