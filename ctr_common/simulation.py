"""Deterministic single-process closed loop: controller, perturbed plant, tip sensor.

Each period T the sensor reads the plant's tip, the controller (:class:`Steering`, nominal
model) computes a joint command for the end of the period, and the plant follows it. Nothing
here reads the wall clock except the per-step compute time that is reported; the same scenario
and seed give the same numbers to the last bit.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from ctr_common.control import ControlStop, Trajectory
from ctr_common.mechanics import Model
from ctr_common.plant import SimulatedPlant, TipSensor
from ctr_common.robot import Robot
from ctr_common.steering import Steering, SteeringConfig

__all__ = ["Scenario", "run_closed_loop", "summarize"]

PAPER_Q0 = (-0.2858, -0.2025, -0.0945, np.pi / 2, np.pi / 2, np.pi / 2)


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run. Times in s, lengths in m."""

    trajectory: Trajectory
    controller: SteeringConfig = field(default_factory=SteeringConfig)
    duration_s: float = 18.0
    q0: tuple[float, ...] = PAPER_Q0
    plant_seed: int = 1
    perturbation: float = 0.10
    noise_std_m: float = 0.0
    sensor_seed: int = 2

    def with_law(self, law: str) -> Scenario:
        return replace(self, controller=replace(self.controller, law=law))

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.controller.period_s)


def run_closed_loop(scenario: Scenario, robot: Robot | None = None, *, recorder=None,
                    progress: Callable[[int, int, dict], None] | None = None) -> dict:
    """Run the scenario; returns the run log (arrays over the K control steps, SI units).

    The log holds ``t``, ``x_desired``, ``x_true``, ``x_measured``, ``q`` (the joints at the
    start of each period), ``isotropy``, ``cost``, ``margin`` (plant), ``model_margin``,
    ``error_m`` (|xd - x_true|), ``step_ms`` (controller compute), ``clamps`` (joint-limit
    clamps of the command), ``speed_limited``, ``snapped``, plus ``events`` (snaps, limits,
    stops as text) and ``stopped`` (why the run ended early, or "").
    """
    robot = robot or Robot.default()
    cfg = scenario.controller
    model = Model(robot)
    steering = Steering(model, cfg)
    plant = SimulatedPlant(robot, np.array(scenario.q0), seed=scenario.plant_seed,
                           perturbation=scenario.perturbation)
    sensor = TipSensor(scenario.noise_std_m, scenario.sensor_seed)
    K = scenario.steps
    T = cfg.period_s
    n = robot.n
    log = {
        "t": np.full(K, np.nan), "x_desired": np.full((K, 3), np.nan),
        "x_true": np.full((K, 3), np.nan), "x_measured": np.full((K, 3), np.nan),
        "q": np.full((K, 2 * n), np.nan), "isotropy": np.full(K, np.nan),
        "cost": np.full(K, np.nan), "margin": np.full(K, np.nan),
        "model_margin": np.full(K, np.nan), "error_m": np.full(K, np.nan),
        "step_ms": np.full(K, np.nan), "clamps": np.zeros(K, dtype=int),
        "speed_limited": np.zeros(K, dtype=bool),
        "snapped": np.zeros(K, dtype=bool), "events": [], "stopped": "",
    }
    if recorder is not None:
        ts = np.arange(K) * T
        recorder.log_static_path(np.array([scenario.trajectory.at(t)[0] for t in ts]))
    q = np.array(scenario.q0, dtype=float)
    k_done = 0
    for k in range(K):
        t = k * T
        state = plant.state
        x_meas = sensor.measure(state)
        xd, xd_dot = scenario.trajectory.at(t)
        events: list[tuple[str, str]] = []
        if state.snapped:
            msg = f"snap at t = {t:.2f} s: tip jumped {1e3 * state.tip_jump_m:.2f} mm"
            events.append(("WARN", msg))
        if state.fault:
            events.append(("ERROR", f"plant: {state.fault}"))
        try:
            rep = steering.step(q, x_meas, xd, xd_dot)
        except ControlStop as exc:
            log["stopped"] = f"controller stopped at t = {t:.2f} s: {exc.reason}"
            log["events"].append((t, "ERROR", log["stopped"]))
            if recorder is not None:
                recorder.log_step(k, t, events=[("ERROR", log["stopped"])])
            break
        log["t"][k] = t
        log["x_desired"][k] = xd
        log["x_true"][k] = state.tip
        log["x_measured"][k] = x_meas
        log["q"][k] = q
        log["isotropy"][k] = rep.isotropy
        log["cost"][k] = rep.cost
        log["margin"][k] = state.margin
        log["model_margin"][k] = rep.margin
        log["error_m"][k] = float(np.linalg.norm(xd - state.tip))
        log["step_ms"][k] = rep.timings_ms["total"]
        log["clamps"][k] = len(rep.clamped)
        log["speed_limited"][k] = bool(rep.speed_limited)
        log["snapped"][k] = state.snapped
        for r in rep.clamped:
            events.append(("INFO", f"limit: {r}"))
        for r in rep.speed_limited:
            events.append(("INFO", r))
        log["events"].extend((t, lvl, msg) for lvl, msg in events)
        if recorder is not None:
            recorder.log_step(
                k, t, tip_true=state.tip, tip_measured=x_meas, tip_desired=xd,
                backbones=state.backbones, mu=rep.mu,
                scalars={"tip_error_mm": 1e3 * log["error_m"][k], "isotropy": rep.isotropy,
                         "cost": rep.cost, "margin": state.margin,
                         "step_ms": rep.timings_ms["total"]},
                joints=q, events=events)
        q = rep.q_cmd
        plant.move_to(q, t + T)
        k_done = k + 1
        if progress is not None:
            progress(k_done, K, {"t": t, "error_mm": 1e3 * log["error_m"][k]})
    log["steps_done"] = k_done
    log["snap_events"] = list(plant.events)
    log["true_robot"] = plant.true_robot
    return log


def summarize(log: dict) -> dict:
    """The study's figures of merit for one run (the keys of results.json)."""
    done = log["steps_done"]
    err = log["error_m"][:done]
    iso = log["isotropy"][:done]
    ms = log["step_ms"][:done]
    ok = np.isfinite(err)
    return {
        "rmse_mm": float(1e3 * np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan"),
        "max_error_mm": float(1e3 * np.max(err[ok])) if ok.any() else float("nan"),
        "isotropy_min": float(np.nanmin(iso)) if done else float("nan"),
        "isotropy_mean": float(np.nanmean(iso)) if done else float("nan"),
        "snaps": len(log["snap_events"]),
        "limit_clamps": int(np.sum(log["clamps"][:done] > 0)),
        "speed_limited_steps": int(np.sum(log["speed_limited"][:done])),
        "step_ms_median": float(np.nanmedian(ms)) if done else float("nan"),
        "steps": int(done),
        "completed": not log["stopped"],
        "stopped": log["stopped"],
    }


def text_progress(label: str, stream=sys.stderr) -> Callable[[int, int, dict], None]:
    """A progress bar on stderr, redrawn at most 10 times a second."""
    last = [0.0]

    def show(k: int, total: int, info: dict) -> None:
        now = time.monotonic()
        if k < total and now - last[0] < 0.1:
            return
        last[0] = now
        width = 30
        fill = int(width * k / max(total, 1))
        bar = "#" * fill + "-" * (width - fill)
        stream.write(f"\r{label:<10} [{bar}] {100 * k / max(total, 1):5.1f} %  "
                     f"t = {info.get('t', 0.0):5.2f} s  error {info.get('error_mm', 0.0):7.3f} mm")
        if k >= total:
            stream.write("\n")
        stream.flush()

    return show
