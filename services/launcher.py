"""The launcher: starts every service of a deploy file as its own process, runs, stops them.

``ctr launch deploy/sim.toml [--mode lockstep|realtime] [--duration S] [--run-dir DIR]``

It opens the session the others connect to, starts the services, waits until each has
announced itself with a liveliness token, starts the run, shows a live status line, and stops
everything cleanly at the end, on Ctrl-C, or as soon as a service dies (exit status 1, naming
the dead service and its last log lines). It collects the controller's and the plant's
messages itself and writes ``results.json`` (the keys of ``ctr study`` for the controller that
ran, plus ``measurement_rmse_mm`` and ``deadline_misses``), and merges the services' Rerun
recordings into ``run.rrd``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ctr_common.bus import BusConfig, Keys, live_names, open_session, service_bus
from ctr_common.deploy import SERVICES, DeploySpec
from ctr_common.messages import (
    ControllerStatus,
    DriverStatus,
    MessageError,
    PlantTruth,
    RunControl,
    decode,
    encode,
)
from ctr_common.simulation import summarize

SERVICE_MODULES = {name: f"services.{name}" for name in SERVICES}


@dataclass
class Child:
    name: str
    service: str
    proc: subprocess.Popen
    log_path: Path

    def tail(self, lines: int = 12) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


@dataclass
class Collector:
    """What the launcher hears of the run: controller statuses, plant truth, driver state."""

    statuses: dict[int, ControllerStatus] = field(default_factory=dict)
    truth: dict[int, PlantTruth] = field(default_factory=dict)
    driver: list[DriverStatus] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    final: ControllerStatus | None = None
    rejected: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_status(self, sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), ControllerStatus)
        except MessageError:
            self.rejected += 1
            return
        with self.lock:
            if st.state in ("DONE", "FAULT"):
                self.final = st
                self.done.set()
            elif st.state == "ENABLED":
                self.statuses[st.tick] = st

    def on_truth(self, sample) -> None:
        try:
            tr = decode(sample.payload.to_bytes(), PlantTruth)
        except MessageError:
            self.rejected += 1
            return
        with self.lock:
            self.truth[tr.tick] = tr

    def on_driver(self, sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), DriverStatus)
        except MessageError:
            self.rejected += 1
            return
        with self.lock:
            self.driver.append(st)

    def log(self, n_joints: int, realtime: bool) -> dict:
        """The run log in the form of :func:`ctr_common.simulation.run_closed_loop`."""
        with self.lock:
            ticks = sorted(self.statuses)
            K = len(ticks)
            log = {"t": np.full(K, np.nan), "x_desired": np.full((K, 3), np.nan),
                   "x_true": np.full((K, 3), np.nan), "x_measured": np.full((K, 3), np.nan),
                   "q": np.full((K, n_joints), np.nan), "isotropy": np.full(K, np.nan),
                   "cost": np.full(K, np.nan), "error_m": np.full(K, np.nan),
                   "step_ms": np.full(K, np.nan), "clamps": np.zeros(K, dtype=int),
                   "speed_limited": np.zeros(K, dtype=bool), "deadline_missed": 0,
                   "wall_stamp": np.full(K, np.nan), "due_stamp": np.full(K, np.nan),
                   "lateness_ms": np.full(K, np.nan), "tick": np.zeros(K, dtype=np.int64),
                   "snap_events": [t for t in self.truth.values() if t.snapped],
                   "stopped": "", "steps_done": K}
            met = 0
            for i, k in enumerate(ticks):
                st = self.statuses[k]
                tr = self.truth.get(st.meas_tick)
                log["t"][i] = st.t_sim
                log["wall_stamp"][i] = st.stamp
                log["due_stamp"][i] = st.due_stamp
                log["lateness_ms"][i] = st.lateness_ms
                log["tick"][i] = k
                log["x_desired"][i] = st.x_desired
                log["x_measured"][i] = st.x_measured
                log["isotropy"][i] = st.isotropy
                log["cost"][i] = st.cost
                log["step_ms"][i] = st.step_ms
                log["clamps"][i] = sum(1 for r in st.limited if not r.startswith("speed:"))
                log["speed_limited"][i] = any(r.startswith("speed:") for r in st.limited)
                met += int(not st.deadline_missed)
                if tr is not None:
                    log["x_true"][i] = tr.tip
                    log["q"][i] = tr.q
                    log["error_m"][i] = float(np.linalg.norm(st.x_desired - tr.tip))
            if self.final is not None and self.final.state == "FAULT":
                log["stopped"] = f"controller fault: {self.final.reason}"
            # every tick up to the last one reached is due a command within T: those without
            # one (skipped, held, late) are misses
            reached = (self.final.tick if self.final is not None
                       else (ticks[-1] + 1 if ticks else 0))
            log["deadline_missed"] = max(0, reached - met) if realtime else 0
        return log


class Launcher:
    """Starts, watches and stops the services of one run."""

    def __init__(self, deploy: DeploySpec, run_dir: Path, deploy_path: str | None,
                 status_line: bool = True):
        self.deploy = deploy
        self.run_dir = run_dir
        self.deploy_path = deploy_path
        self.keys = Keys(deploy.tables["run"]["robot_key"])
        self.children: list[Child] = []
        self.status_line = status_line
        self.recording_id = str(uuid.uuid4())
        self.interrupted = False
        self.lost_workers: list[str] = []
        self.warnings: list[str] = []

    # ------------------------------------------------------------------ processes
    def _plan(self) -> list[tuple[str, str]]:
        start = self.deploy.tables["services"]["start"]
        n_workers = self.deploy.tables["services"]["model_workers"] or (os.cpu_count() or 1)
        plan: list[tuple[str, str]] = []
        for service in ("model_worker", "motor_driver", "plant", "camera", "triangulation",
                        "controller"):
            if service not in start:
                continue
            if service == "model_worker":
                plan += [(f"worker{i}", "model_worker") for i in range(n_workers)]
            elif service == "camera":
                plan += [(f"camera{i}", "camera") for i in self.deploy.tables["cameras"]["ids"]]
            else:
                plan.append((service, service))
        return plan

    def _start_emulator(self) -> str | None:
        """With ``[motor_driver] backend = "serial"`` and ``port = "emulator"``: start the
        firmware emulator on a pseudo-terminal and return its device path."""
        md = self.deploy.tables["motor_driver"]
        if md["backend"] != "serial" or md["port"] != "emulator":
            return None
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "ctr_common.cli", "firmware-emulator", "--baud",
               str(md["baud"])]
        if self.deploy_path:
            cmd += ["--scales-from", self.deploy_path]
        err = (logs / "firmware_emulator.log").open("w")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        err.close()
        self.children.append(Child("firmware_emulator", "firmware_emulator", proc,
                                   logs / "firmware_emulator.log"))
        line = proc.stdout.readline().strip() if proc.stdout else ""
        if not line.startswith("/dev/"):
            raise RuntimeError(f"the firmware emulator did not start (said {line!r})")
        return line

    def _spawn(self, name: str, service: str, env: dict | None = None) -> Child:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        cmd = [sys.executable, "-m", SERVICE_MODULES[service], "--name", name,
               "--mode", self.deploy.mode,
               "--duration", str(self.deploy.tables["run"]["duration_s"]),
               "--run-dir", str(self.run_dir), "--recording-id", self.recording_id,
               *service_bus(self.deploy.bus).to_args()]
        if self.deploy_path:
            cmd += ["--deploy", self.deploy_path]
        fh = log_path.open("w")
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, **(env or {})})
        fh.close()
        return Child(name, service, proc, log_path)

    def _realtime_priorities(self) -> None:
        """In realtime runs, put the control path (controller, driver, workers) under the
        SCHED_FIFO policy at ``[run] realtime_priority`` so that the plant simulation and
        everything else on the machine cannot delay a control period; skipped (with a
        warning) where the OS does not allow it."""
        prio = self.deploy.tables["run"]["realtime_priority"]
        if self.deploy.mode != "realtime" or prio <= 0 or not hasattr(os, "sched_setscheduler"):
            return
        for c in self.children:
            if c.service in ("plant", "camera", "triangulation"):
                continue
            try:  # every thread of the process: Zenoh's delivery threads too
                for tid in os.listdir(f"/proc/{c.proc.pid}/task"):
                    os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(prio))
            except (PermissionError, OSError) as exc:
                msg = f"could not give {c.name} realtime priority {prio}: {exc}"
                self.warnings.append(msg)
                sys.stderr.write(f"ctr launch: {msg}\n")
                return

    def dead(self) -> Child | None:
        """An essential service that has exited; a dead model worker is only reported (the
        controller moves its share of the solves to the others)."""
        for c in self.children:
            if c.proc.poll() is None:
                continue
            if c.service == "model_worker":
                if c.name not in self.lost_workers:
                    self.lost_workers.append(c.name)
                    msg = (f"model worker {c.name} died (exit {c.proc.returncode}); its work "
                           "moves to the other workers")
                    self.warnings.append(msg)
                    sys.stderr.write(f"\nctr launch: {msg}\n")
                continue
            return c
        return None

    def stop_all(self, grace_s: float = 5.0) -> None:
        """SIGTERM (then SIGKILL after ``grace_s``) to every child; the emulated board goes
        last so that the driver does not see its port vanish while it is stopping."""
        services = [c for c in self.children if c.service != "firmware_emulator"]
        boards = [c for c in self.children if c.service == "firmware_emulator"]
        for group in (services, boards):
            for c in group:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            for c in group:
                left = max(0.0, deadline - time.monotonic())
                try:
                    c.proc.wait(timeout=left)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait(timeout=5)
                if c.proc.stdout is not None:
                    c.proc.stdout.close()

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float) -> tuple[int, dict]:
        """Run; returns (exit status, results)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        bus = self.deploy.bus
        collector = Collector()
        rc = 0
        message = ""
        router = BusConfig(mode="router", listen=bus.listen, connect=bus.connect,
                           multicast=bus.multicast)
        try:
            session_cm = open_session(router)
        except zenoh.ZError as exc:
            raise RuntimeError(f"cannot open the run's bus on {', '.join(bus.listen)} (is "
                               f"another run using it?): {str(exc).split(' at ')[0]}") from exc
        with session_cm as session:
            # This session routes everybody's traffic: its subscribers queue samples in
            # channels drained by a Python thread, so that routing never waits for the GIL
            # (a Python callback here delayed other services' messages by tens of ms).
            subs = [(session.declare_subscriber(key, zenoh.handlers.FifoChannel(100_000)), fn)
                    for key, fn in ((self.keys.status("controller"), collector.on_status),
                                    (self.keys.truth, collector.on_truth),
                                    (self.keys.status("motor_driver"), collector.on_driver))]
            draining = threading.Event()

            def drain() -> None:
                while not draining.is_set():
                    idle = True
                    for sub, fn in subs:
                        sample = sub.try_recv()
                        while sample is not None:
                            idle = False
                            fn(sample)
                            sample = sub.try_recv()
                    if idle:
                        time.sleep(0.005)

            drainer = threading.Thread(target=drain, daemon=True)
            drainer.start()
            try:
                warm_compiled_code(self.deploy)
                plan = self._plan()
                port = self._start_emulator()
                env = {"CTR_MOTOR_PORT": port} if port else None
                self.children += [self._spawn(n, s, env if s == "motor_driver" else None)
                                  for n, s in plan]
                (self.run_dir / "pids.json").write_text(json.dumps(
                    {c.name: c.proc.pid for c in self.children}, indent=2))
                expected = {self._alive_name(n, s) for n, s in plan}
                timeout = self.deploy.tables["run"]["start_timeout_s"]
                t_wait = time.monotonic()
                while True:
                    have = set(live_names(session, f"ctr/{self.keys.robot}/alive", 0.5))
                    if expected <= have:
                        break
                    d = self.dead()
                    if d is not None:
                        raise _ServiceDiedError(d)
                    if time.monotonic() - t_wait > timeout:
                        raise RuntimeError(f"services not alive after {timeout:.0f} s: "
                                           f"{sorted(expected - have)}")
                    time.sleep(0.2)
                self._realtime_priorities()  # now that their threads exist
                session.put(self.keys.run_control, encode(RunControl(
                    command="start", mode=self.deploy.mode, run_dir=str(self.run_dir),
                    recording_id=self.recording_id)))
                t0 = time.monotonic()
                limit = duration_s * (40.0 if self.deploy.mode == "lockstep" else 1.0) + 60.0
                while not collector.done.wait(0.25):
                    d = self.dead()
                    if d is not None:
                        raise _ServiceDiedError(d)
                    if time.monotonic() - t0 > limit:
                        raise RuntimeError(f"run did not finish within {limit:.0f} s")
                    self._show(collector, duration_s)
                if collector.final is not None and collector.final.state == "FAULT":
                    rc, message = 1, f"controller fault: {collector.final.reason}"
                else:
                    message = collector.final.reason if collector.final else ""
            except _ServiceDiedError as exc:
                c = exc.child
                rc = 1
                # let the survivors' own safety reactions (the driver's watchdog) happen and
                # be heard before they are stopped
                time.sleep(0.5)
                message = (f"service {c.name} died (exit {c.proc.returncode}); its last log "
                           f"lines:\n{c.tail()}")
            except KeyboardInterrupt:
                rc, message, self.interrupted = 130, "interrupted", True
            except RuntimeError as exc:
                rc, message = 1, str(exc)
            finally:
                if self.status_line:
                    sys.stderr.write("\n")
                with contextlib.suppress(Exception):  # the stop is also sent by signals below
                    session.put(self.keys.run_control, encode(RunControl(command="stop")))
                self.stop_all()
                time.sleep(0.05)
                draining.set()
                drainer.join(timeout=5)
                for sub, _fn in subs:
                    sub.undeclare()
        results = self._results(collector, message, rc)
        return rc, results

    def _alive_name(self, name: str, service: str) -> str:
        if service == "model_worker":
            return f"model_worker/{name}"
        return name if service == "camera" else service

    def _show(self, col: Collector, duration_s: float) -> None:
        if not self.status_line:
            return
        with col.lock:
            if not col.statuses:
                return
            last = col.statuses[max(col.statuses)]
            drv = col.driver[-1].state if col.driver else "?"
        sys.stderr.write(f"\rt = {last.t_sim:6.2f} / {duration_s:.1f} s  error "
                         f"{1e3 * last.error_m:7.3f} mm  isotropy {last.isotropy:.4f}  step "
                         f"{last.step_ms:6.2f} ms  driver {drv}   ")
        sys.stderr.flush()

    def _results(self, col: Collector, message: str, rc: int) -> dict:
        n = self.deploy.robot.n
        log = col.log(2 * n, self.deploy.mode == "realtime")
        summary = summarize(log) if log["steps_done"] else {"steps": 0}
        ok = np.isfinite(log["x_true"]).all(axis=1)
        dm = log["x_measured"][ok] - log["x_true"][ok]
        summary["measurement_rmse_mm"] = (float(1e3 * np.sqrt(np.mean(np.sum(dm**2, axis=1))))
                                          if ok.any() else float("nan"))
        summary["deadline_misses"] = int(log["deadline_missed"])
        ws = log["wall_stamp"]
        summary["achieved_rate_hz"] = (float((ws.shape[0] - 1) / (ws[-1] - ws[0]))
                                       if ws.shape[0] > 1 and ws[-1] > ws[0] else float("nan"))
        law = self.deploy.tables["controller"]["law"]
        res = {"controllers": {law: summary}, "mode": self.deploy.mode, "exit": rc,
               "message": message, "recording_id": self.recording_id,
               "measurement_rmse_mm": summary["measurement_rmse_mm"],
               "deadline_misses": summary["deadline_misses"],
               "driver_states": sorted({d.state for d in col.driver}),
               # the last watchdog hold of the run (with its own timestamps)
               "driver_fault": next(({"reason": d.reason, "last_command_s": d.last_command_s,
                                      "hold_since_s": d.hold_since_s}
                                     for d in reversed(col.driver) if d.state == "FAULT"), None),
               "driver_faults": len({d.hold_since_s for d in col.driver if d.state == "FAULT"}),
               "rejected_by_launcher": col.rejected, "warnings": self.warnings}
        (self.run_dir / "results.json").write_text(json.dumps(res, indent=2, default=str))
        np.savez_compressed(self.run_dir / "run_log.npz",
                            **{k: v for k, v in log.items() if isinstance(v, np.ndarray)})
        return res


def warm_compiled_code(deploy: DeploySpec) -> None:
    """Compile (or load from the disk cache) the model's kernels once, here, before the
    services start: on a fresh install they would otherwise all compile at the same time."""
    from ctr_common.kinematics import jacobian_and_compliance
    from ctr_common.mechanics import Model
    from ctr_common.simulation import PAPER_Q0

    model = Model(deploy.robot)
    jacobian_and_compliance(model, PAPER_Q0)
    model.solve(PAPER_Q0, (0.01, 0.0, 0.0))


class _ServiceDiedError(Exception):
    def __init__(self, child: Child):
        super().__init__(child.name)
        self.child = child


def merge_run_recordings(run_dir: Path) -> Path | None:
    """Merge the services' .rrd files into run.rrd (if the recordings module is present)."""
    parts = sorted(p for p in run_dir.glob("*.rrd") if p.name != "run.rrd")
    if not parts:
        return None
    from ctr_common.recordings import merge_recordings

    return merge_recordings(parts, run_dir / "run.rrd")
