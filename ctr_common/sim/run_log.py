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
    robust_margin  the least margin over the nominal model and the plausible plants the
                 stability filter sees (docs/model.md §3.7; NaN where no law ran)
    error_m      |x_desired - x_true| (m)                 step_ms       controller compute (ms)
    clamps       joint-limit clamps of the command        speed_limited velocity scaled to the caps
    stability_limited  the step shortened or held for the model's stability margin
    snapped      the plant snapped on its way to the step
    wall_stamp   when the step's status was published (wall clock, s; NaN single-process)
    due_stamp    when the tick was due (wall clock, s)    lateness_ms   published - due (ms)
    deadline_missed  the command came later than T after due (realtime only)
    force        the tip force at the plant's equilibrium (N, K x 3; springs included)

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
from ctr_common.runtime.buffers import RowTable
from ctr_common.runtime.messages import (
    ControllerStatus,
    DriverStatus,
    MessageError,
    PlantTruth,
    decode,
)
from ctr_common.runtime.states import ControllerState

__all__ = ["RunCollector", "driver_faults", "new_run_log", "save_run_log", "summarize"]


def driver_faults(changes: list[DriverStatus]) -> list[dict]:
    """The driver's FAULTs from its statuses' changes of state or reason, one per FAULT: its
    cause (the reason it latched with), its times (s, monotonic, the driver's), and ``then``,
    what its reason said later while it stayed latched (e.g. "axes reconnected after: ...;
    reset needed"): a FAULT whose reason changes is still one FAULT."""
    faults: list[dict] = []
    before = None
    for d in changes:
        if d.state == "FAULT":
            # a new latch (its hold starts anew) is a new FAULT, even when the statuses of the
            # reset between were lost on the way
            if before != "FAULT" or d.hold_since_s != faults[-1]["hold_since_s"]:
                faults.append({"reason": d.reason, "hold_since_s": d.hold_since_s,
                               "last_command_s": d.last_command_s, "then": []})
            else:
                faults[-1]["then"].append(d.reason)
        before = d.state
    return faults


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
        "robust_margin": np.full(K, np.nan),
        "error_m": np.full(K, np.nan), "step_ms": np.full(K, np.nan),
        "clamps": np.zeros(K, dtype=int), "speed_limited": np.zeros(K, dtype=bool),
        "stability_limited": np.zeros(K, dtype=bool),
        "snapped": np.zeros(K, dtype=bool), "wall_stamp": np.full(K, np.nan),
        "due_stamp": np.full(K, np.nan), "lateness_ms": np.full(K, np.nan),
        "deadline_missed": np.zeros(K, dtype=bool), "force": np.full((K, 3), np.nan),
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
        # (a poses run has no law, and no isotropy)
        "isotropy_min": float(np.nanmin(iso)) if np.isfinite(iso).any() else float("nan"),
        "isotropy_mean": float(np.nanmean(iso)) if np.isfinite(iso).any() else float("nan"),
        "snaps": len(log["snap_events"]),
        "snap_times_s": [float(e.t_s) for e in log["snap_events"]],
        "snap_jumps_mm": [1e3 * float(e.tip_jump_m) for e in log["snap_events"]],
        # the least stability margin of the plant's truth and of the controller's model
        "min_margin": stat("margin", np.nanmin),
        "min_model_margin": stat("model_margin", np.nanmin),
        "min_robust_margin": stat("robust_margin", np.nanmin),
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


# the columns of one controller step as the collector keeps it (one float64 row)
_STEP = ("t", "tick", "wall_stamp", "due_stamp", "lateness_ms", "deadline_missed",
         "isotropy", "isotropy_mm", "isotropy_ume", "cost", "model_margin", "step_ms",
         "clamps", "speed_limited", "stability_limited", "meas_tick", "robust_margin")
# the plant's truth kept per tick: t_sim, margin, snapped, tip (3), q (2n)
_TRUTH_KEEP = 4096  # plant ticks kept for joining (40 s at 100 Hz; statuses follow in ms)


@dataclass
class RunCollector:
    """What a multiprocess run publishes, aggregated into a run log as it arrives: one compact
    row per controller step (joined with the plant's truth of the tick it acted on), the snap
    events, and the driver's changes of state. Memory grows by one row per control step and
    nothing else (23 + 9 + 2n floats in :class:`RowTable` blocks, 304 bytes a step for three
    tubes; one numpy array a step cost twice that); the truth is kept for the latest plant
    ticks only. ``n`` is the robot's number of tubes. The ``on_*`` methods take Zenoh samples
    and count the ones they cannot decode in ``rejected``."""

    n: int
    steps: RowTable = field(init=False)      # rows of _STEP + x_d + x_m
    truth_of: RowTable = field(init=False)   # per step: its truth (NaN until it arrives)
    truth: dict[int, np.ndarray] = field(default_factory=dict)
    snap_events: list = field(default_factory=list)
    driver: list[DriverStatus] = field(default_factory=list)   # each change of state/reason
    driver_last: DriverStatus | None = None
    last_status: ControllerStatus | None = None
    done: threading.Event = field(default_factory=threading.Event)
    final: ControllerStatus | None = None
    paused: int = 0          # controller ticks held (no tip, driver FAULT, stale input)
    held: int = 0            # of those, held on purpose in time (no tip, driver FAULT)
    pause_reasons: dict[str, int] = field(default_factory=dict)
    rejected: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)
    _waiting: dict[int, list[int]] = field(default_factory=dict)  # meas_tick -> step rows
    _last_tip: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.steps = RowTable(len(_STEP) + 6)
        self.truth_of = RowTable(9 + 2 * self.n)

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
                kinds = st.limit_kinds
                row = np.array([
                    st.t_sim, st.tick, st.stamp, st.due_stamp, st.lateness_ms,
                    st.deadline_missed, st.isotropy, st.isotropy_mm, st.isotropy_ume, st.cost,
                    st.margin, st.step_ms,
                    sum(k in (LimitKind.JOINT_LIMIT, LimitKind.MEASURED_OUTSIDE) for k in kinds),
                    LimitKind.SPEED in kinds, LimitKind.STABILITY in kinds, st.meas_tick,
                    st.robust_margin, *st.x_desired, *st.x_measured], dtype=float)
                i = self.steps.append(row)
                tr = self.truth.get(st.meas_tick)
                self.truth_of.append(np.nan if tr is None else tr)
                if tr is None:
                    self._waiting.setdefault(st.meas_tick, []).append(i)
                self.last_status = st
            elif st.state == ControllerState.PAUSED:
                self.paused += 1
                self.held += not st.deadline_missed  # held on purpose, in time
                why = st.reason.split(":")[0]
                self.pause_reasons[why] = self.pause_reasons.get(why, 0) + 1

    def on_truth(self, sample) -> None:
        from ctr_common.sim.plant import SnapEvent

        tr = self._decode(sample, PlantTruth)
        if tr is None:
            return
        row = np.concatenate([[tr.t_sim, tr.margin, tr.snapped], tr.tip, tr.force, tr.q])
        with self.lock:
            if tr.snapped:
                before = tr.tip if self._last_tip is None else self._last_tip
                self.snap_events.append(SnapEvent(tr.t_sim, tr.tip_jump_m, tuple(tr.q.tolist()),
                                                  tuple(before.tolist()), tuple(tr.tip.tolist())))
            self._last_tip = tr.tip
            self.truth[tr.tick] = row
            for i in self._waiting.pop(tr.tick, ()):
                self.truth_of.set(i, row)
            while len(self.truth) > _TRUTH_KEEP:
                del self.truth[next(iter(self.truth))]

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
        n = robot.n
        with self.lock:
            steps, truths = self.steps.array(), self.truth_of.array()
            order = np.argsort(steps[:, 1], kind="stable")  # tick order
            rows = [(steps[i], None if np.isnan(truths[i, 0]) else truths[i]) for i in order]
            log = new_run_log(len(rows), 2 * n)
            log["steps_done"] = len(rows)
            log["snap_events"] = list(self.snap_events)
            c = {name: i for i, name in enumerate(_STEP)}
            for i, (st, tr) in enumerate(rows):
                for name in ("t", "wall_stamp", "due_stamp", "lateness_ms", "isotropy",
                             "isotropy_mm", "isotropy_ume", "cost", "step_ms"):
                    log[name][i] = st[c[name]]
                log["tick"][i] = int(st[c["tick"]])
                log["deadline_missed"][i] = bool(st[c["deadline_missed"]])
                log["model_margin"][i] = st[c["model_margin"]]
                log["robust_margin"][i] = st[c["robust_margin"]]
                log["clamps"][i] = int(st[c["clamps"]])
                log["speed_limited"][i] = bool(st[c["speed_limited"]])
                log["stability_limited"][i] = bool(st[c["stability_limited"]])
                x_d, x_m = st[len(_STEP):len(_STEP) + 3], st[len(_STEP) + 3:len(_STEP) + 6]
                log["x_desired"][i], log["x_measured"][i] = x_d, x_m
                if tr is not None:
                    tip, q = tr[3:6], tr[9:9 + 2 * n]
                    log["x_true"][i] = tip
                    log["force"][i] = tr[6:9]
                    log["q"][i] = q
                    log["margin"][i] = tr[1]
                    log["limit_violation_mm"][i] = 1e3 * eq17_violation_m(robot, q[:n])
                    log["snapped"][i] = bool(tr[2])
                    log["error_m"][i] = float(np.linalg.norm(x_d - tip))
            if self.final is not None and self.final.state == ControllerState.FAULT:
                log["stopped"] = f"controller fault: {self.final.reason}"
            # every tick up to the last one reached is due a command within T: those without
            # one (skipped, stale input, late) are misses; a tick held on purpose in time (no
            # tip, the driver in FAULT) is not
            met = int(np.sum(~log["deadline_missed"])) + self.held
            reached = (self.final.tick if self.final is not None
                       else (int(rows[-1][0][1]) + 1 if rows else 0))
            log["deadline_misses"] = max(0, reached - met) if realtime else 0
        return log
