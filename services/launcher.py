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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import zenoh

from ctr_common.app.compose import check_deploy, pose_schedule
from ctr_common.runtime.bus import BusConfig, Sender, live_names, open_session, service_bus
from ctr_common.runtime.config import SERVICES, DeployConfig, load_deploy
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import Message, RunControl
from ctr_common.runtime.security import RunSecrets
from ctr_common.runtime.service import with_tls
from ctr_common.sim.run_log import RunCollector, driver_faults, save_run_log, summarize

# exit codes of ``ctr launch`` (docs/architecture.md, "Exit codes")
EXIT_OK = 0          # every planned step ran; no FAULT, no watchdog hold
EXIT_FAILED = 1      # a service died, a FAULT (controller or driver), a timeout
EXIT_BAD_INPUT = 2   # bad deploy file, argument or run folder (services/cli.py, before a run)
EXIT_DEGRADED = 3    # stopped early, or more deadline misses than the deploy allows
EXIT_INTERRUPTED = 130

SERVICE_MODULES = {name: f"services.{name}" for name in SERVICES}

# waits of a run (s unless said)
ALIVE_QUERY_S = 0.5  # one liveliness query for the services' tokens
ALIVE_POLL_S = 0.2  # between those queries while the services start
WATCH_POLL_S = 0.25  # how often a running run is looked at (dead services, status line)
LOCKSTEP_SLOWDOWN = 40.0  # a lockstep run may take this many times its simulated duration
RUN_MARGIN_S = 60.0  # ... plus this, before the launcher calls it hung
DEATH_SETTLE_S = 0.5  # after a service died: the survivors' safety reactions are heard
STOP_SETTLE_S = 0.05  # after the stop: the services' last messages reach the collector
STOP_GRACE_S = 5.0  # SIGTERM to SIGKILL
KILL_WAIT_S = 5.0  # for a killed process to be reaped
DRAIN_QUEUE = 100_000  # samples a router subscriber holds: far more than a drain pass meets
DRAIN_IDLE_S = 0.005  # the drain thread's sleep when no sample waits
DRAIN_JOIN_S = 5.0  # for the drain thread's last pass
LOG_TAIL_LINES = 12  # of a dead service's log, in the launcher's message


@dataclass
class Child:
    name: str
    service: str
    proc: subprocess.Popen
    log_path: Path

    def tail(self, lines: int = LOG_TAIL_LINES) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class Launcher:
    """Starts, watches and stops the services of one run."""

    def __init__(self, deploy: DeployConfig, run_dir: Path, deploy_path: str | None,
                 status_line: bool = True):
        self.deploy = deploy
        self.run_dir = run_dir
        self.deploy_path = deploy_path
        self.robot, self.q0 = check_deploy(deploy)
        self.run_id = uuid.uuid4().hex
        self.keys = Keys(deploy.run.robot_key, self.run_id)
        self.children: list[Child] = []
        self.status_line = status_line
        self.recording_id = str(uuid.uuid4())
        self.secrets: RunSecrets | None = None
        self.sender = Sender(self.run_id)
        self.stopped_by = ""  # who ended the run early ("" when it ran to its end)
        self.interrupted = False
        self.lost_workers: list[str] = []
        self.warnings: list[str] = []
        self.log: dict | None = None  # the run log, once the run has ended
        self._started = None  # the run/started token while the run is started

    # ------------------------------------------------------------------ processes
    def _plan(self) -> list[tuple[str, str]]:
        start = self.deploy.services.start
        n_workers = self.deploy.services.model_workers or (os.cpu_count() or 1)
        plan: list[tuple[str, str]] = []
        for service in SERVICES:
            if service not in start:
                continue
            if service == "model_worker":
                plan += [(f"worker{i}", "model_worker") for i in range(n_workers)]
            elif service == "camera":
                plan += [(f"camera{i}", "camera") for i in self.deploy.cameras.ids]
            else:
                plan.append((service, service))
        return plan

    def _start_emulator(self) -> str | None:
        """With ``[motor_driver] backend = "serial"`` and ``port = "emulator"``: start the
        firmware emulator on a pseudo-terminal and return its device's name, the symlink
        ``<run dir>/board`` (it follows the device when the board is power-cycled)."""
        md = self.deploy.motor_driver
        if md.backend != "serial" or md.port != "emulator":
            return None
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        # (not resolved: a leftover link of an earlier run in this folder would be followed)
        link = str(self.run_dir.resolve() / "board")
        cmd = [sys.executable, "-m", "services.firmware_emulator", "--baud", str(md.baud),
               "--link", link, "--launcher-pid", str(os.getpid())]
        if self.deploy_path:
            cmd += ["--deploy", self.deploy_path]
        err = (logs / "firmware_emulator.log").open("w")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        err.close()
        self.children.append(Child("firmware_emulator", "firmware_emulator", proc,
                                   logs / "firmware_emulator.log"))
        line = proc.stdout.readline().strip() if proc.stdout else ""
        if line != link:
            raise RuntimeError(f"the firmware emulator did not start (said {line!r})")
        return line

    def _spawn(self, name: str, service: str, env: dict | None = None) -> Child:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        cmd = [sys.executable, "-m", SERVICE_MODULES[service], "--name", name,
               "--mode", self.deploy.mode,
               "--duration", str(self.deploy.run.duration_s),
               "--run-dir", str(self.run_dir), "--recording-id", self.recording_id,
               "--run-id", self.run_id, "--launcher-pid", str(os.getpid()),
               *service_bus(self.deploy.bus_config).to_args()]
        if self.secrets is not None:
            cmd += ["--secrets", str(self.secrets.folder)]
        if self.deploy.bus.mode == "peer":  # each links to every other before it is ready
            cmd += ["--peers", ",".join(n for n, _ in self._plan() if n != name)]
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
        warning) where the OS does not allow it. The launcher's own router threads keep their
        policy (docs/benchmarks.md, "Launcher")."""
        prio = self.deploy.run.realtime_priority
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

    def stop_all(self, grace_s: float = STOP_GRACE_S) -> None:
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
                    c.proc.wait(timeout=KILL_WAIT_S)
                if c.proc.stdout is not None:
                    c.proc.stdout.close()

    def _check_no_live_run(self) -> None:
        """Refuse a run folder whose earlier run still has live processes (by its
        ``pids.json``): their tokens and recordings would mix with this run's."""
        try:
            pids = json.loads((self.run_dir / "pids.json").read_text())
        except (OSError, json.JSONDecodeError):
            return
        live = []
        for name, pid in (pids.items() if isinstance(pids, dict) else ()):
            try:
                cmdline = Path(f"/proc/{int(pid)}/cmdline").read_bytes()
            except (OSError, ValueError, TypeError):
                continue
            if b"services." in cmdline:
                live.append(f"{name} (pid {pid})")
        if live:
            raise RuntimeError(f"{self.run_dir} belongs to a run that is still running: "
                               f"{', '.join(live)}; stop it first (kill those PIDs) or use "
                               "another --run-dir")

    def _send(self, session: zenoh.Session, key: str, msg: Message) -> None:
        """Publish as the launcher (run id, source, sequence number)."""
        self.sender.send(lambda payload: session.put(key, payload), msg)

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float) -> tuple[int, dict]:
        """Run; returns (exit status, results). SIGTERM stops it as Ctrl-C does (services
        stopped, results written, exit 130); a second signal while stopping is ignored."""
        if threading.current_thread() is threading.main_thread():
            def on_term(_sig, _frm):
                signal.signal(signal.SIGTERM, signal.SIG_IGN)
                raise KeyboardInterrupt("SIGTERM")

            signal.signal(signal.SIGTERM, on_term)
        try:
            return self._run(duration_s)
        finally:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def _run(self, duration_s: float) -> tuple[int, dict]:
        """The run's steps: its folder, its bus, the services started and alive, the start,
        the watch until it ends (or fails), the stop, the results."""
        self._prepare_folder()
        plan = self._plan()
        collector = RunCollector(n=self.robot.n)
        with self._open_router(plan) as session:
            drain = _Drain(session, ((self.keys.status("controller"), collector.on_status),
                                     (self.keys.truth, collector.on_truth),
                                     (self.keys.status("motor_driver"), collector.on_driver)))
            # services stop when this token goes (this process died, or its session ended)
            token = session.liveliness().declare_token(self.keys.launcher_alive)
            self._started = None
            try:
                self._start_services(plan)
                self._wait_alive(session, plan)
                self._realtime_priorities()  # now that their threads exist
                self._start_run(session)
                rc, message = self._watch(collector, duration_s)
            except _ServiceDiedError as exc:
                rc, message = self._died(exc.child)
            except KeyboardInterrupt as exc:
                rc, message, self.interrupted = EXIT_INTERRUPTED, "interrupted", True
                self.stopped_by = f"operator ({exc or 'Ctrl-C'})"
            except (RuntimeError, OSError) as exc:
                rc, message = EXIT_FAILED, str(exc)
                self.stopped_by = f"launcher: {exc}"
            finally:
                self._stop_run(session, token, drain)
        return self._results(collector, message, rc)

    def _prepare_folder(self) -> None:
        """The run folder, refused while an earlier run in it is alive, with the run's deploy
        as it ran (``ctr driver reset --run-dir`` finds the bus in it) and its ids."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._check_no_live_run()
        tls = self.deploy.tls_folder
        (self.run_dir / "deploy.toml").write_text(replace(  # its own paths, absolute
            self.deploy, bus=replace(self.deploy.bus, tls_dir=str(tls) if tls else "")
        ).to_toml())
        (self.run_dir / "run.json").write_text(json.dumps(
            {"run_id": self.run_id, "recording_id": self.recording_id}))

    def _open_router(self, plan: list[tuple[str, str]]):
        """The run's bus: this process's session as its router (with the deploy's TLS and,
        with ``security = "password"``, the run's secrets generated for ``plan``'s services
        and the remote workers). RuntimeError when it cannot listen."""
        bus = self.deploy.bus_config
        router = with_tls(BusConfig(mode="router", listen=bus.listen, connect=bus.connect,
                                    multicast=bus.multicast), self.deploy)
        if self.deploy.bus.security == "password":
            self.secrets = RunSecrets.generate(
                self.run_dir / "secrets", self.run_id, self.keys.robot,
                [n for n, _ in plan] + list(self.deploy.services.remote_workers),
                plant_measures=not self.deploy.uses_cameras)
            router = router.with_settings(self.secrets.zenoh_settings("launcher"))
        try:
            return open_session(router)
        except zenoh.ZError as exc:
            raise RuntimeError(f"cannot open the run's bus on {', '.join(bus.listen)} (is "
                               f"another run using it?): {str(exc).split(' at ')[0]}") from exc

    def _start_services(self, plan: list[tuple[str, str]]) -> None:
        """Compile the kernels, start the emulated board (if any) and every service of
        ``plan``, one at a time (a failed spawn stops the ones before it), their pids in
        ``pids.json``."""
        warm_compiled_code(self.robot, self.q0)
        port = self._start_emulator()
        env = {"CTR_MOTOR_PORT": port} if port else None
        for n, s in plan:
            self.children.append(self._spawn(n, s, env if s == "motor_driver" else None))
            (self.run_dir / "pids.json").write_text(json.dumps(
                {c.name: c.proc.pid for c in self.children}, indent=2))

    def _wait_alive(self, session: zenoh.Session, plan: list[tuple[str, str]]) -> None:
        """Wait until every service of ``plan`` has announced itself; _ServiceDiedError when
        one dies first, RuntimeError naming the silent ones after ``[run] start_timeout_s``."""
        expected = {self._alive_name(n, s) for n, s in plan}
        timeout = self.deploy.run.start_timeout_s
        t_wait = time.monotonic()
        while True:
            have = set(live_names(session, self.keys.alive_prefix, ALIVE_QUERY_S))
            if expected <= have:
                return
            d = self.dead()
            if d is not None:
                raise _ServiceDiedError(d)
            if time.monotonic() - t_wait > timeout:
                raise RuntimeError(f"services not alive after {timeout:.0f} s: "
                                   f"{sorted(expected - have)}")
            time.sleep(ALIVE_POLL_S)

    def _start_run(self, session: zenoh.Session) -> None:
        """Send the start, and declare it as a state (``run/started``) for a service that
        missed the message."""
        self._send(session, self.keys.run_control, RunControl(
            command="start", mode=self.deploy.mode, run_dir=str(self.run_dir),
            recording_id=self.recording_id))
        self._started = session.liveliness().declare_token(self.keys.run_started)

    def _watch(self, collector: RunCollector, duration_s: float) -> tuple[int, str]:
        """Watch the run until the controller's last status (a live status line meanwhile);
        its exit status and message. _ServiceDiedError when a service dies, RuntimeError
        when it runs longer than its time limit."""
        t0 = time.monotonic()
        slowdown = LOCKSTEP_SLOWDOWN if self.deploy.mode == "lockstep" else 1.0
        limit = duration_s * slowdown + RUN_MARGIN_S
        while not collector.done.wait(WATCH_POLL_S):
            d = self.dead()
            if d is not None:
                raise _ServiceDiedError(d)
            if time.monotonic() - t0 > limit:
                raise RuntimeError(f"run did not finish within {limit:.0f} s")
            self._show(collector, duration_s)
        final = collector.final
        if final is not None and final.state == "FAULT":
            self.stopped_by = "controller (FAULT)"
            return EXIT_FAILED, f"controller fault: {final.reason}"
        return EXIT_OK, final.reason if final else ""

    def _died(self, c: Child) -> tuple[int, str]:
        """The exit status and message of a run a service ``c`` ended by dying."""
        self.stopped_by = f"launcher: service {c.name} died"
        # let the survivors' own safety reactions (the driver's watchdog) happen and be heard
        # before they are stopped
        time.sleep(DEATH_SETTLE_S)
        return EXIT_FAILED, (f"service {c.name} died (exit {c.proc.returncode}); its last log "
                             f"lines:\n{c.tail()}")

    def _stop_run(self, session: zenoh.Session, token, drain: _Drain) -> None:
        """End the run, whatever ended it: withdraw the start (before the stop: nobody starts
        from it after), send the stop, stop every process, withdraw this launcher's token,
        and stop collecting once the last messages are in."""
        if self.status_line:
            sys.stderr.write("\n")
        if self._started is not None:
            self._started.undeclare()
        with contextlib.suppress(Exception):  # the stop is also sent by signals below
            self._send(session, self.keys.run_control, RunControl(command="stop"))
        self.stop_all()
        token.undeclare()
        time.sleep(STOP_SETTLE_S)
        drain.close()

    def _alive_name(self, name: str, service: str) -> str:
        """The liveliness name (under ``alive/<run>/``) process ``name`` announces itself by
        (runtime.service.ServiceSpec: workers under ``model_worker/``)."""
        return f"model_worker/{name}" if service == "model_worker" else name

    def _show(self, col: RunCollector, duration_s: float) -> None:
        if not self.status_line:
            return
        with col.lock:
            last = col.last_status
            if last is None:
                return
            drv = col.driver_last.state if col.driver_last else "?"
        sys.stderr.write(f"\rt = {last.t_sim:6.2f} / {duration_s:.1f} s  error "
                         f"{1e3 * last.error_m:7.3f} mm  isotropy {last.isotropy:.4f}  step "
                         f"{last.step_ms:6.2f} ms  driver {drv}   ")
        sys.stderr.flush()

    def _results(self, col: RunCollector, message: str, rc: int) -> tuple[int, dict]:
        """results.json, and the exit code it implies: what ran, who stopped it, every
        FAULT, hold and deadline miss (docs/architecture.md, "Exit codes")."""
        log = col.log(self.robot, self.deploy.mode == "realtime")
        summary = summarize(log)
        law = self.deploy.controller_name
        planned = round(self.deploy.run.duration_s / self.deploy.run.control_period_s)
        final = col.final
        steps_run = (final.tick if final is not None
                     else (col.last_status.tick + 1 if col.last_status is not None else 0))
        faults = driver_faults(col.driver)
        misses = summary["deadline_misses"]
        problems = []
        if rc == EXIT_OK:
            if faults:
                rc = EXIT_FAILED
                problems.append(f"motor driver FAULT: {faults[0]['reason']}"
                                + (f" (and {len(faults) - 1} more)" if len(faults) > 1 else ""))
            if steps_run < planned:
                rc = rc or EXIT_DEGRADED
                self.stopped_by = self.stopped_by or "the run was stopped before its end"
                problems.append(f"only {steps_run} of {planned} steps ran")
            allowed = self.deploy.run.max_deadline_miss_fraction * planned
            if self.deploy.mode == "realtime" and misses > allowed:
                rc = rc or EXIT_DEGRADED
                problems.append(f"{misses} deadline misses (the deploy allows "
                                f"{allowed:.0f})")
        if problems:
            message = "; ".join([*problems, *([message] if message else [])])
        res = {"controllers": {law: summary}, "mode": self.deploy.mode, "exit": rc,
               "message": message, "run_id": self.run_id, "recording_id": self.recording_id,
               "steps_planned": planned, "steps_run": steps_run,
               "completed": rc == EXIT_OK, "stopped_by": self.stopped_by,
               "controller_final": (None if final is None else
                                    {"state": final.state, "reason": final.reason}),
               "paused_steps": col.paused, "pause_reasons": col.pause_reasons,
               "measurement_rmse_mm": summary["measurement_rmse_mm"],
               "deadline_misses": misses,
               "driver_states": sorted({d.state for d in col.driver}),
               # the last watchdog hold of the run (with its own timestamps)
               "driver_fault": faults[-1] if faults else None,
               "driver_faults": len(faults), "driver_fault_list": faults[:100],
               "rejected_by_launcher": col.rejected,
               "driver_rejected": col.driver_last.rejected if col.driver_last else 0,
               "warnings": self.warnings}
        (self.run_dir / "results.json").write_text(json.dumps(res, indent=2, default=str))
        save_run_log(log, self.run_dir / "run_log.npz")
        self.log = log
        return rc, res


def warm_compiled_code(robot, q0) -> None:
    """Compile (or load from the disk cache) the model's kernels once, here, before the
    services start: on a fresh install they would otherwise all compile at the same time."""
    from ctr_common.model.kinematics import jacobian_and_compliance
    from ctr_common.model.mechanics import Model

    model = Model(robot)
    jacobian_and_compliance(model, q0)
    model.solve(q0, (0.01, 0.0, 0.0))


class _Drain:
    """The router session's subscribers: they queue samples in FIFO channels drained by a
    Python thread, so that routing never waits for the interpreter (a Python callback on the
    router delays the other services' messages: docs/architecture.md, "Measured facts").

    ``subs`` are ``(key, fn)`` pairs; each sample on ``key`` is handed to ``fn``, in order,
    from the drain thread. :meth:`close` drains what is queued and ends."""

    def __init__(self, session: zenoh.Session, subs) -> None:
        self._subs = [(session.declare_subscriber(key, zenoh.handlers.FifoChannel(DRAIN_QUEUE)),
                       fn) for key, fn in subs]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            idle = True
            for sub, fn in self._subs:
                sample = sub.try_recv()
                while sample is not None:
                    idle = False
                    fn(sample)
                    sample = sub.try_recv()
            if idle:
                time.sleep(DRAIN_IDLE_S)

    def close(self) -> None:
        """Stop the thread (after the pass it is in) and the subscribers."""
        self._stop.set()
        self._thread.join(timeout=DRAIN_JOIN_S)
        for sub, _fn in self._subs:
            sub.undeclare()


class _ServiceDiedError(Exception):
    def __init__(self, child: Child):
        super().__init__(child.name)
        self.child = child


def merge_run_recordings(run_dir: Path) -> Path | None:
    """Merge the services' .rrd files into run.rrd (if the recordings module is present)."""
    parts = sorted(p for p in run_dir.glob("*.rrd") if p.name != "run.rrd")
    if not parts:
        return None
    from ctr_common.runtime.recordings import merge_recordings

    return merge_recordings(parts, run_dir / "run.rrd")


# ------------------------------------------------------------------ experiments on the system
def _with_absolute_paths(base: DeployConfig) -> DeployConfig:
    """``base`` with its design file and TLS folder as absolute paths, so that it can be
    written anywhere."""
    tls = base.tls_folder
    return replace(base, robot=replace(base.robot, design=base.design_path),
                   bus=replace(base.bus, tls_dir=str(tls) if tls else ""))


def collection_deploy(base: DeployConfig, count: int, seed: int,
                      mode: str | None = None) -> DeployConfig:
    """``base`` set up to collect ``count`` backbone shapes through the system (``ctr
    calibrate collect``): the controller's poses task over ``[poses]`` ``count`` seeded
    (``seed``) configurations, the shape collector beside the cameras, and the run exactly as
    long as the pose schedule. ValueError when ``base`` has no cameras."""
    if "camera" not in base.services.start:
        raise ValueError(f"{base.source}: collecting shapes needs the cameras in [services] "
                         "start")
    start = (*(s for s in base.services.start if s != "shape_collector"), "shape_collector")
    spec = replace(_with_absolute_paths(base),
                   controller=replace(base.controller, task="poses"),
                   poses=replace(base.poses, count=count, seed=seed),
                   services=replace(base.services, start=start))
    sched = pose_schedule(spec)
    return replace(spec, run=replace(spec.run, duration_s=sched.duration_s,
                                     mode=mode or base.run.mode), source="<collect>")


def trial_deploy(base: DeployConfig, scenario, mode: str | None = None) -> DeployConfig:
    """``base`` with one experiment trial's settings (a :class:`ctr_common.sim.closed_loop.
    Scenario`): its duration and period, law and gains, force task, trajectory, plant seed,
    perturbation, sensor noise and springs; ``mode`` (lockstep | realtime) if given. Paths are
    made absolute so that the file can be written anywhere."""
    from ctr_common.control.steering import SteeringConfig
    from ctr_common.control.trajectories import trajectory_to_dict

    cfg = scenario.controller
    g = cfg.gains
    # what a deploy file cannot say is refused, not dropped
    plain = SteeringConfig()
    for name in ("safe", "k_c", "mu_scale", "penalise_tip_order", "steps", "outer",
                 "clearance_m"):  # (the service's clearance is the driver's)
        if getattr(cfg, name) != getattr(plain, name):
            raise ValueError(f"a trial with controller {name} = {getattr(cfg, name)!r} cannot "
                             "run through a deploy file (it has no such key)")
    if not np.allclose(g.K, g.K[0, 0] * np.eye(g.K.shape[0])):
        raise ValueError("a trial with a non-isotropic gain K cannot run through a deploy file")
    traj = trajectory_to_dict(scenario.trajectory)
    kind = traj.pop("type")
    base = _with_absolute_paths(base)
    robot = base.robot
    if scenario.q0 is not None:
        n = len(scenario.q0) // 2
        robot = replace(robot, start_beta_m=tuple(scenario.q0[:n]),
                        start_alpha_rad=tuple(scenario.q0[n:]))
    spec = replace(
        base,
        run=replace(base.run, duration_s=scenario.duration_s, control_period_s=cfg.period_s,
                    mode=mode or base.run.mode),
        robot=robot,
        controller=replace(base.controller, law=cfg.law, K=float(g.K[0, 0]),
                           upsilon=g.upsilon, dls_lambda=g.dls_lambda,
                           max_speed_beta_m_s=cfg.max_speed_beta_m_s,
                           max_speed_alpha_rad_s=cfg.max_speed_alpha_rad_s,
                           min_margin=cfg.min_margin,
                           force_direction=tuple(cfg.force_direction or ()), nu=cfg.nu,
                           stiffness_n_per_m=cfg.stiffness_n_per_m, kinematics=cfg.kinematics,
                           gradient=cfg.gradient, metric=cfg.metric),
        trajectory=replace(base.trajectory, type=kind, params=traj),
        plant=replace(base.plant, seed=scenario.plant_seed,
                      perturbation=scenario.perturbation, noise_std_m=scenario.noise_std_m,
                      sensor_seed=scenario.sensor_seed, springs=tuple(scenario.springs)),
    )
    return replace(spec, source="<trial>")


def run_trials_through(deploy: DeployConfig, trials, robot, run_dir: Path, *,
                       mode: str | None = None, progress: bool = True,
                       application_id: str = "", record: bool = True) -> dict[str, dict]:
    """Run each trial as a launch of ``deploy`` (its services, bus, cameras and driver) in
    ``<run_dir>/<trial>/``; returns the run logs by trial name, as the in-process runner
    does. A trial that does not complete is kept with what it ran (its log says why)."""
    logs: dict[str, dict] = {}
    for i, trial in enumerate(trials):
        folder = run_dir / trial.name
        folder.mkdir(parents=True, exist_ok=True)
        spec = trial_deploy(deploy, trial.scenario, mode)
        if not record:
            spec = replace(spec, run=replace(spec.run, recording=False))
        path = folder / "trial.toml"
        path.write_text(spec.to_toml())
        # what the services will read is what the launcher checks
        launcher = Launcher(load_deploy(path), folder, str(path), status_line=False)
        rc, res = launcher.run(spec.run.duration_s)
        if launcher.interrupted or rc == EXIT_INTERRUPTED:  # Ctrl-C / SIGTERM ends it all
            raise KeyboardInterrupt(f"stopped during trial {trial.name}")
        if spec.run.recording:
            try:
                merge_run_recordings(folder)
            except (RuntimeError, ImportError) as exc:
                print(f"{trial.name}: could not merge the recordings: {exc}", file=sys.stderr)
        log = launcher.log or {}
        # a run that did every step is complete, even if degraded (deadline misses: exit 3)
        if (res.get("steps_run", 0) < res.get("steps_planned", 0)
                or rc in (EXIT_FAILED, EXIT_BAD_INPUT)):
            log["stopped"] = log.get("stopped") or res.get("message") or f"launch exit {rc}"
        logs[trial.name] = log
        if progress:
            s = res["controllers"][spec.controller.law]
            print(f"{application_id} trial {i + 1}/{len(trials)} {trial.name}: exit {rc}, "
                  f"{s.get('steps', 0)} steps, RMSE {s.get('rmse_mm', float('nan')):.3f} mm",
                  file=sys.stderr, flush=True)
    return logs

