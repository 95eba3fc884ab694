"""The run log: one schema for every closed-loop run, single-process (``ctr simulate``,
``ctr study``) or multiprocess (``ctr launch``), and the figures of merit computed from it.

A run log is a dict. Per control step (arrays of length K, SI units, world frame):

    t            simulated time of the step (s)          tick          the step's tick
    x_desired    desired tip (m, K x 3)                   x_true        the plant's true tip
    x_measured   measured tip the step acted on           q             joints at the step's start
    isotropy     sigma_min / sigma_max of J (SI)          cost          manipulability cost (eq. 12)
    isotropy_mm  the same with lengths in mm              isotropy_ume  of C^T Jc (the UME's axes)
    limit_violation_mm  how far the joints at the step's start are outside eq. 17 (0 inside)
    margin       the plant's stability margin             model_margin  the nominal model's margin
    error_m      |x_desired - x_true| (m)                 step_ms       controller compute (ms)
    clamps       joint-limit clamps of the command        speed_limited velocity scaled to the caps
    stability_limited  the step shortened or held for the model's stability margin
    snapped      the plant snapped on its way to the step
    wall_stamp   when the step's status was published (wall clock, s; NaN single-process)
    due_stamp    when the tick was due (wall clock, s)    lateness_ms   published - due (ms)
    deadline_missed  the command came later than T after due (realtime only)

and for the run: ``steps_done``, ``events`` ((t, level, text) tuples), ``snap_events``,
``stopped`` (why the run ended early, or ""), ``deadline_misses`` (every tick up to the last
one reached that had no command in time; 0 in lockstep). ``snap_events`` are
:class:`ctr_common.sim.plant.SnapEvent` (time, tip jump, joints, tip before and after).

:class:`RunCollector` builds the same log from the messages a multiprocess run publishes.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ctr_common.control.limits import LimitKind, eq17_violation_m
from ctr_common.model.robot import Robot
from ctr_common.runtime.messages import (
    ControllerStatus,
    DriverStatus,
    MessageError,
    PlantTruth,
    decode,
)
from ctr_common.runtime.states import ControllerState

__all__ = ["RunCollector", "new_run_log", "save_run_log", "summarize"]


def new_run_log(steps: int, n_joints: int) -> dict:
    """An empty run log for ``steps`` control steps of a robot with ``n_joints`` joints."""
    K = steps
    return {
        "t": np.full(K, np.nan), "tick": np.arange(K, dtype=np.int64),
        "x_desired": np.full((K, 3), np.nan), "x_true": np.full((K, 3), np.nan),
        "x_measured": np.full((K, 3), np.nan), "q": np.full((K, n_joints), np.nan),
        "isotropy": np.full(K, np.nan), "cost": np.full(K, np.nan),
        "isotropy_mm": np.full(K, np.nan), "isotropy_ume": np.full(K, np.nan),
        "limit_violation_mm": np.zeros(K),
        "margin": np.full(K, np.nan), "model_margin": np.full(K, np.nan),
        "error_m": np.full(K, np.nan), "step_ms": np.full(K, np.nan),
        "clamps": np.zeros(K, dtype=int), "speed_limited": np.zeros(K, dtype=bool),
        "stability_limited": np.zeros(K, dtype=bool),
        "snapped": np.zeros(K, dtype=bool), "wall_stamp": np.full(K, np.nan),
        "due_stamp": np.full(K, np.nan), "lateness_ms": np.full(K, np.nan),
        "deadline_missed": np.zeros(K, dtype=bool),
        "steps_done": 0, "events": [], "snap_events": [], "stopped": "", "deadline_misses": 0,
    }


def summarize(log: dict) -> dict:
    """The figures of merit of one run (the keys of results.json)."""
    done = log["steps_done"]
    err = log["error_m"][:done]
    iso = log["isotropy"][:done]
    ms = log["step_ms"][:done]
    ok = np.isfinite(err)
    viol = log["limit_violation_mm"][:done]

    def stat(key: str, fn) -> float:
        a = log[key][:done]
        return float(fn(a)) if done and np.isfinite(a).any() else float("nan")

    seen = np.isfinite(log["x_true"][:done]).all(axis=1)
    dm = log["x_measured"][:done][seen] - log["x_true"][:done][seen]
    ws = log["wall_stamp"][:done]
    return {
        "rmse_mm": float(1e3 * np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else float("nan"),
        "max_error_mm": float(1e3 * np.max(err[ok])) if ok.any() else float("nan"),
        "isotropy_min": float(np.nanmin(iso)) if done else float("nan"),
        "isotropy_mean": float(np.nanmean(iso)) if done else float("nan"),
        "snaps": len(log["snap_events"]),
        "snap_times_s": [float(e.t_s) for e in log["snap_events"]],
        "snap_jumps_mm": [1e3 * float(e.tip_jump_m) for e in log["snap_events"]],
        # the least stability margin of the plant's truth and of the controller's model
        "min_margin": stat("margin", np.nanmin),
        "min_model_margin": stat("model_margin", np.nanmin),
        # steps whose joints were outside eq. 17, and how far at most
        "limit_violations": int(np.sum(viol > 0)),
        "max_violation_mm": float(np.max(viol)) if done else 0.0,
        "isotropy_mm_min": stat("isotropy_mm", np.nanmin),
        "isotropy_mm_mean": stat("isotropy_mm", np.nanmean),
        "isotropy_ume_min": stat("isotropy_ume", np.nanmin),
        "isotropy_ume_mean": stat("isotropy_ume", np.nanmean),
        "cost_mean": stat("cost", np.nanmean),
        "limit_clamps": int(np.sum(log["clamps"][:done] > 0)),
        "speed_limited_steps": int(np.sum(log["speed_limited"][:done])),
        "stability_limited_steps": int(np.sum(log["stability_limited"][:done])),
        "step_ms_median": float(np.nanmedian(ms)) if done else float("nan"),
        "steps": int(done),
        "completed": not log["stopped"],
        "stopped": log["stopped"],
        # the sensor (cameras or ideal) against the plant's truth
        "measurement_rmse_mm": (float(1e3 * np.sqrt(np.mean(np.sum(dm**2, axis=1))))
                                if seen.any() else float("nan")),
        "deadline_misses": int(log["deadline_misses"]),
        # steps per second of wall clock (NaN without wall stamps: single-process runs)
        "achieved_rate_hz": (float((done - 1) / (ws[-1] - ws[0]))
                             if done > 1 and ws[-1] > ws[0] else float("nan")),
    }


def save_run_log(log: dict, path: str | Path) -> None:
    """The per-step arrays of a run log as a compressed ``.npz``."""
    np.savez_compressed(path, **{k: v for k, v in log.items() if isinstance(v, np.ndarray)})


@dataclass
class RunCollector:
    """What a multiprocess run publishes, gathered into a run log: the controller's statuses,
    the plant's truth and the driver's states. The ``on_*`` methods take Zenoh samples and
    count the ones they cannot decode in ``rejected``."""

    statuses: dict[int, ControllerStatus] = field(default_factory=dict)
    truth: dict[int, PlantTruth] = field(default_factory=dict)  # without their backbones
    driver: list[DriverStatus] = field(default_factory=list)   # each change of state/reason
    driver_last: DriverStatus | None = None
    done: threading.Event = field(default_factory=threading.Event)
    final: ControllerStatus | None = None
    paused: int = 0          # controller ticks held (no tip, driver FAULT, stale input)
    pause_reasons: dict[str, int] = field(default_factory=dict)
    rejected: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def _decode(self, sample, kind):
        try:
            return decode(sample.payload.to_bytes(), kind)
        except MessageError:
            self.rejected += 1
            return None

    def on_status(self, sample) -> None:
        st = self._decode(sample, ControllerStatus)
        if st is None:
            return
        with self.lock:
            if st.state in (ControllerState.DONE, ControllerState.FAULT):
                self.final = st
                self.done.set()
            elif st.state == ControllerState.ENABLED:
                self.statuses[st.tick] = st
            elif st.state == ControllerState.PAUSED:
                self.paused += 1
                why = st.reason.split(":")[0]
                self.pause_reasons[why] = self.pause_reasons.get(why, 0) + 1

    def on_truth(self, sample) -> None:
        tr = self._decode(sample, PlantTruth)
        if tr is not None:
            tr.backbone = tr.backbone[:0]  # the run log keeps tips and joints only
            with self.lock:
                self.truth[tr.tick] = tr

    def on_driver(self, sample) -> None:
        st = self._decode(sample, DriverStatus)
        if st is not None:
            with self.lock:
                last = self.driver[-1] if self.driver else None
                if last is None or (last.state, last.reason) != (st.state, st.reason):
                    self.driver.append(st)
                self.driver_last = st

    def log(self, robot: Robot, realtime: bool) -> dict:
        """The run log of the steps the controller reported (in tick order)."""
        from ctr_common.sim.plant import SnapEvent

        with self.lock:
            ticks = sorted(self.statuses)
            log = new_run_log(len(ticks), 2 * robot.n)
            log["steps_done"] = len(ticks)
            truths = [self.truth[k] for k in sorted(self.truth)]
            log["snap_events"] = [
                SnapEvent(tr.t_sim, tr.tip_jump_m, tuple(tr.q.tolist()),
                          tuple((tr.tip if i == 0 else truths[i - 1].tip).tolist()),
                          tuple(tr.tip.tolist()))
                for i, tr in enumerate(truths) if tr.snapped]
            for i, k in enumerate(ticks):
                st = self.statuses[k]
                log["t"][i] = st.t_sim
                log["tick"][i] = k
                log["wall_stamp"][i] = st.stamp
                log["due_stamp"][i] = st.due_stamp
                log["lateness_ms"][i] = st.lateness_ms
                log["deadline_missed"][i] = st.deadline_missed
                log["x_desired"][i] = st.x_desired
                log["x_measured"][i] = st.x_measured
                log["isotropy"][i] = st.isotropy
                log["isotropy_mm"][i] = st.isotropy_mm
                log["isotropy_ume"][i] = st.isotropy_ume
                log["cost"][i] = st.cost
                log["model_margin"][i] = st.margin
                log["step_ms"][i] = st.step_ms
                log["clamps"][i] = sum(kind in (LimitKind.JOINT_LIMIT, LimitKind.MEASURED_OUTSIDE)
                                       for kind in st.limit_kinds)
                log["speed_limited"][i] = LimitKind.SPEED in st.limit_kinds
                log["stability_limited"][i] = LimitKind.STABILITY in st.limit_kinds
                tr = self.truth.get(st.meas_tick)
                if tr is not None:
                    log["x_true"][i] = tr.tip
                    log["q"][i] = tr.q
                    log["margin"][i] = tr.margin
                    log["limit_violation_mm"][i] = 1e3 * eq17_violation_m(robot, tr.q[:robot.n])
                    log["snapped"][i] = tr.snapped
                    log["error_m"][i] = float(np.linalg.norm(st.x_desired - tr.tip))
            if self.final is not None and self.final.state == ControllerState.FAULT:
                log["stopped"] = f"controller fault: {self.final.reason}"
            # every tick up to the last one reached is due a command within T: those without
            # one (skipped, held, late) are misses
            met = int(np.sum(~log["deadline_missed"]))
            reached = (self.final.tick if self.final is not None
                       else (ticks[-1] + 1 if ticks else 0))
            log["deadline_misses"] = max(0, reached - met) if realtime else 0
        return log
