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

from ctr_common.control.laws import ControlStop
from ctr_common.control.limits import eq17_violation_m
from ctr_common.control.steering import PAPER_METRIC, Steering, SteeringConfig
from ctr_common.control.trajectories import Trajectory
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from ctr_common.model.springs import Spring
from ctr_common.runtime.settings import PlantConfig, RunConfig, mirror
from ctr_common.sim.plant import SimulatedPlant, TipSensor
from ctr_common.sim.run_log import new_run_log

__all__ = ["Scenario", "run_closed_loop", "text_progress"]


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run. Times in s, lengths in m."""

    trajectory: Trajectory
    controller: SteeringConfig = field(default_factory=SteeringConfig)
    duration_s: float = mirror(RunConfig, "duration_s")
    q0: tuple[float, ...] | None = None   # None: the robot design's [start]
    plant_seed: int = mirror(PlantConfig, "seed")
    perturbation: float = mirror(PlantConfig, "perturbation")
    noise_std_m: float = mirror(PlantConfig, "noise_std_m")
    sensor_seed: int = mirror(PlantConfig, "sensor_seed")
    # at the plant's tip (docs/model.md §3.8)
    springs: tuple[Spring, ...] = mirror(PlantConfig, "springs")

    def with_law(self, law: str, safe: bool = True) -> Scenario:
        """The same run with another law: safe (speed limits, eq. 17, the controller's
        metric) or literal (the paper's law as published, so in the paper's SI metric, whatever
        metric the controller had; a safe law made from a literal scenario keeps SI)."""
        metric = self.controller.metric if safe else PAPER_METRIC
        return replace(self, controller=replace(self.controller, law=law, safe=safe,
                                                metric=metric))

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.controller.period_s)


def _log_step(log: dict, k: int, t: float, robot: Robot, state, x_meas: np.ndarray,
              xd: np.ndarray, q: np.ndarray, rep) -> None:
    """Row ``k`` (at ``t``, s) of the run log: the plant's state, the measurement and the
    step's report."""
    log["t"][k] = t
    log["x_desired"][k] = xd
    log["x_true"][k] = state.tip
    log["force"][k] = state.force_n
    log["x_measured"][k] = x_meas
    log["q"][k] = q
    log["isotropy"][k] = rep.isotropy
    log["isotropy_mm"][k] = rep.isotropy_mm
    log["isotropy_ume"][k] = rep.isotropy_ume
    log["limit_violation_mm"][k] = 1e3 * eq17_violation_m(robot, q[:robot.n])
    log["cost"][k] = rep.cost
    log["margin"][k] = state.margin
    log["model_margin"][k] = rep.margin
    log["robust_margin"][k] = rep.robust_margin
    log["error_m"][k] = float(np.linalg.norm(xd - state.tip))
    log["step_ms"][k] = rep.timings_ms["total"]
    log["clamps"][k] = len(rep.clamped)
    log["speed_limited"][k] = bool(rep.speed_limited)
    log["stability_limited"][k] = bool(rep.stability)
    log["snapped"][k] = state.snapped


def _step_events(t: float, state, rep) -> list[tuple[str, str]]:
    """The events of the step at ``t`` (s): the plant's snap or fault, then the limits the
    step met, as (level, text)."""
    events: list[tuple[str, str]] = []
    if state.snapped:
        events.append(("WARN", f"snap at t = {t:.2f} s: tip jumped "
                               f"{1e3 * state.tip_jump_m:.2f} mm"))
    if state.fault:
        events.append(("ERROR", f"plant: {state.fault}"))
    events.extend(("INFO", f"limit: {r}") for r in rep.clamped)
    events.extend(("INFO", f"speed: {r}") for r in rep.speed_limited)
    events.extend(("WARN", f"stability: {r}") for r in rep.stability)
    events.extend(("WARN", f"ensemble: plant {name} lost its branch at the measured joints "
                           "(solved again from the aligned configuration)")
                  for name in rep.ensemble_lost)
    return events


def run_closed_loop(scenario: Scenario, robot: Robot | None = None, *, recorder=None,
                    progress: Callable[[int, int, dict], None] | None = None,
                    record_every: int = 1) -> dict:
    """Run the scenario; returns the run log (arrays over the K control steps, SI units).
    With a ``recorder``, every ``record_every``-th step is recorded whole (shape, ellipsoid,
    scalars, joints), and the steps between only their events.

    The log has the schema of :func:`ctr_common.sim.run_log.new_run_log` (``q``: the
    joints at the start of each period), plus ``true_robot`` (the plant's perturbed design).
    ValueError if neither the scenario nor the robot design gives a start configuration.
    """
    robot = robot or Robot.default()
    cfg = scenario.controller
    model = Model(robot)
    steering = Steering(model, cfg)
    if scenario.q0 is None and robot.start_q is None:
        raise ValueError(f"robot {robot.name!r} has no [start]; give the scenario a q0")
    q0 = np.array(robot.start_q if scenario.q0 is None else scenario.q0, dtype=float)
    steering.prime(q0)  # as the controller service does: the runs stay equal bit for bit
    plant = SimulatedPlant(robot, q0, seed=scenario.plant_seed,
                           perturbation=scenario.perturbation, springs=scenario.springs)
    sensor = TipSensor(scenario.noise_std_m, scenario.sensor_seed)
    K = scenario.steps
    T = cfg.period_s
    log = new_run_log(K, 2 * robot.n)
    if recorder is not None:
        ts = np.arange(K) * T
        recorder.log_static_path(np.array([scenario.trajectory.at(t)[0] for t in ts]))
    q = q0.copy()
    k_done = 0
    for k in range(K):
        t = k * T
        state = plant.state
        x_meas = sensor.measure(state)
        xd, xd_dot = scenario.trajectory.at(t)
        try:
            rep = steering.step(q, x_meas, xd, xd_dot)
        except ControlStop as exc:
            log["stopped"] = f"controller stopped at t = {t:.2f} s: {exc.reason}"
            log["events"].append((t, "ERROR", log["stopped"]))
            if recorder is not None:
                recorder.log_step(k, t, events=[("ERROR", log["stopped"])])
            break
        _log_step(log, k, t, robot, state, x_meas, xd, q, rep)
        events = _step_events(t, state, rep)
        log["events"].extend((t, lvl, msg) for lvl, msg in events)
        if recorder is not None and k % record_every and events:
            recorder.log_step(k, t, events=events)
        elif recorder is not None and not k % record_every:
            recorder.log_step(
                k, t, tip_true=state.tip, tip_measured=x_meas, tip_desired=xd,
                backbones=state.backbones, mu=rep.mu,
                scalars={"tip_error_mm": 1e3 * log["error_m"][k], "isotropy": rep.isotropy,
                         "isotropy_mm": rep.isotropy_mm, "isotropy_ume": rep.isotropy_ume,
                         "cost": rep.cost, "margin": state.margin, "model_margin": rep.margin,
                         "robust_margin": rep.robust_margin,
                         "limit_violation_mm": log["limit_violation_mm"][k],
                         "step_ms": rep.timings_ms["total"],
                         "tip_force_n": float(np.linalg.norm(state.force_n))},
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
