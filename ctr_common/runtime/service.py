"""What every service process shares: arguments, its bus session, liveliness, logging, stop.

A service module defines ``run(ctx)`` and calls ``main(name, run)``; ``ctx`` carries the
deploy spec, the open Zenoh session, the keys, a stop event (SIGTERM/SIGINT, the launcher's
death, its stop), a logger and, when the run is recorded, the service's own Rerun recorder
(``<run_dir>/<service>.rrd``, the run's recording id).

The session is a member of the run's bus (``--secrets``: credentials and access control,
docs/security.md); every message the service publishes carries the run id, the service's
source id and its sequence number, and the inboxes made by :meth:`Context.inbox` refuse
messages of other runs and replays.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ctr_common.model.robot import Robot
from ctr_common.runtime.bus import (
    BusConfig,
    Inbox,
    Sender,
    SenderGuard,
    open_session,
    service_bus,
)
from ctr_common.runtime.config import DeployConfig, check_against_robot, load_deploy
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import Message, RunControl
from ctr_common.runtime.security import RunSecrets, SecretsError
from ctr_common.runtime.supervision import (
    LAUNCHER_GRACE_S,
    die_with_parent,
    dump_stacks_later,
    watch_launcher,
)
from ctr_common.runtime.tls import tls_settings

START_POLL_S = 0.5  # s: how often a service waiting for the start asks for run/started


@dataclass
class Context:
    name: str
    service: str
    deploy: DeployConfig
    robot: Robot
    q0: np.ndarray  # where the run starts [beta (m), alpha (rad)]
    session: zenoh.Session
    keys: Keys
    stop: threading.Event
    log: logging.Logger
    mode: str
    run_dir: Path | None
    recording_id: str
    recorder: object | None = None
    run_id: str = ""
    started: threading.Event = field(default_factory=threading.Event)
    alive_key: str = ""
    # peer mode: the other services this one links to before ready(), name -> their Zenoh id
    # (None on an open bus, where ids are drawn by each session: then they are counted)
    peers: dict[str, str | None] = field(default_factory=dict)
    _pubs: dict = field(default_factory=dict)
    _token: object | None = None

    def __post_init__(self) -> None:
        self.sender = Sender(self.run_id)

    def publish(self, key: str, msg: Message, express: bool = True) -> None:
        """Publish a message stamped by this service (:class:`Sender`)."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, express=express)
            self._pubs[key] = pub
        self.sender.send(pub.put, msg)

    def reject(self, reason: str) -> None:
        self.log.warning(reason)

    def inbox(self, key: str, kind: type[Message], *, single_source: bool = False,
              **kw) -> Inbox:
        """A subscriber to ``key`` that takes only this run's messages, in sequence (and,
        with ``single_source``, from one sender only); rejections are logged."""
        kw.setdefault("on_reject", self.reject)
        return Inbox(self.session, key, kind,
                     guard=SenderGuard(self.run_id, single_source=single_source), **kw)

    def camera_models(self, ids: list[str], timeout_s: float = 60.0) -> list:
        """The calibrated model of each camera of ``ids`` (:class:`ctr_common.vision.camera.
        CameraModel`), asked of the camera services (``camera/<id>/info``) until all have
        answered; RuntimeError naming the silent ones after ``timeout_s``."""
        from ctr_common.runtime.bus import request
        from ctr_common.runtime.messages import CameraInfo, MessageError, decode
        from ctr_common.vision.camera import CameraModel

        models: dict = {}
        deadline = time.monotonic() + timeout_s
        while len(models) < len(ids) and not self.stop.is_set():
            for cam_id in ids:
                if cam_id in models:
                    continue
                for payload in request(self.session, self.keys.camera_info(cam_id), b"", 1.0):
                    try:
                        info = decode(payload, CameraInfo)
                        models[cam_id] = CameraModel.from_dict(json.loads(info.model_json),
                                                               f"camera {cam_id} info")
                        self.log.info("camera %s: %s", cam_id, info.calibration)
                    except (MessageError, ValueError) as exc:
                        self.reject(f"camera {cam_id} info rejected: {exc}")
            if time.monotonic() > deadline:
                raise RuntimeError("no calibrated model from cameras "
                                   f"{sorted(set(ids) - set(models))}")
            if len(models) < len(ids):
                time.sleep(0.2)
        if len(models) < len(ids):  # stopped first
            raise RuntimeError("stopped before every camera's model was in")
        return [models[i] for i in ids]

    def wait_for_start(self) -> bool:
        """Announce the service, then wait for the launcher's start; False if stopped first.

        The start is one ``run/control`` message. Should it not arrive (in one CI run the plant
        never had it while the other four services did, and the run stood still for 68 s until
        the launcher's time limit), the launcher's ``run/started`` token, which it declares
        with the message (and, on a secured bus, only it may declare: docs/security.md) and
        withdraws before the stop, says the same: it is asked for every
        :data:`START_POLL_S` while waiting, and a start taken from it is logged as a
        warning."""
        self.ready()
        t_ready = time.monotonic()
        next_poll = t_ready + START_POLL_S
        while not self.started.wait(0.05):
            if self.stop.is_set():
                return False
            if time.monotonic() >= next_poll:
                if self._launcher_started():
                    self.log.warning("the launcher's start message did not arrive; started "
                                     "from its run/started token %.2f s after announcing",
                                     time.monotonic() - t_ready)
                    self.started.set()
                    break
                next_poll = time.monotonic() + START_POLL_S
        return True

    def _launcher_started(self) -> bool:
        """Whether the launcher's ``run/started`` token is live (a liveliness query)."""
        try:
            replies = self.session.liveliness().get(self.keys.run_started, timeout=0.25)
            return any(r.ok is not None for r in replies)
        except zenoh.ZError as exc:
            self.log.warning("cannot ask for the launcher's run/started token: %s", exc)
            return False

    def ready(self) -> None:
        """Announce this service (liveliness token): call once its subscriptions exist, so
        that nothing published after the launcher's start is missed. In peer mode, first
        wait until the session links directly to the run's other services, ``peers`` (see
        :meth:`_wait_for_peers`)."""
        if self._token is None:
            self._wait_for_peers()
            # everything allocated so far lives for the whole run: freezing it keeps the
            # collector's full passes (tens of ms in a process with numba and numpy loaded)
            # out of the control loop
            gc.collect()
            gc.freeze()
            self._token = self.session.liveliness().declare_token(self.alive_key)
            linked = f", linked to {len(self._unlinked()[1])} peers" if self.peers else ""
            self.log.info("alive as %s (%s mode%s)", self.alive_key, self.mode, linked)

    def _unlinked(self) -> tuple[list[str], set[str]]:
        """The peers this session has no direct link to yet (their names; on an open bus,
        where ids are not known before, how many: "k of the n others"), and the ids of the
        peers it links to."""
        linked = {str(z) for z in self.session.info.peers_zid()}
        if all(z is not None for z in self.peers.values()):
            return [n for n, z in self.peers.items() if z not in linked], linked
        k = len(self.peers) - len(linked)
        return ([f"{k} of the {len(self.peers)} others"] if k > 0 else []), linked

    def _wait_for_peers(self) -> None:
        """Peer mode: wait until this session has a direct link to each of the other
        services the launcher starts beside it (``peers``; with the run's secrets, by their
        Zenoh ids, so that no other session counts), or the service is stopped. Two peers
        that gossip says should link, and did not, lost the messages between them: tick 0's
        tip in 1 of 16 lockstep runs with password authentication, whose crossing handshakes
        were refused (docs/architecture.md, "Bus"). So a service is announced only once it
        links to all the others; a pair that never links holds the start, and the launcher's
        start timeout names the services still waiting, instead of a run losing messages.
        Logs every 5 s while it waits, naming the peers it has no link to."""
        if not self.peers:
            return
        t0 = t_note = time.monotonic()
        while not self.stop.is_set():
            missing, linked = self._unlinked()
            if not missing:
                if time.monotonic() - t0 > 0.5:
                    self.log.info("linked to %d peers after %.1f s", len(linked),
                                  time.monotonic() - t0)
                return
            if time.monotonic() - t_note > 5.0:
                t_note = time.monotonic()
                self.log.warning("no direct link to %s after %.0f s; waiting before "
                                 "announcing this one", ", ".join(missing), t_note - t0)
            time.sleep(0.01)


def with_tls(bus: BusConfig, deploy: DeployConfig, host: str | None = None) -> BusConfig:
    """``bus`` with the deploy's mutual TLS (``[bus] tls_dir``) as ``host`` (default
    ``[bus] tls_host``), or unchanged without TLS."""
    folder = deploy.tls_folder
    if folder is None:
        return bus
    return bus.with_settings(tls_settings(folder, host or deploy.bus.tls_host))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    p.add_argument("--deploy", default=None, help="deploy TOML (default: embedded sim)")
    p.add_argument("--bus", default=None, help="bus config as JSON (overrides the deploy's)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    p.add_argument("--name", default=None, help="instance name (model workers)")
    p.add_argument("--run-dir", default=None)
    p.add_argument("--recording-id", default="")
    p.add_argument("--run-id", default="", help="the launcher's id of the run")
    p.add_argument("--secrets", default=None,
                   help="the run's secrets folder (bus credentials and access control)")
    p.add_argument("--tls-host", default=None,
                   help="this host's certificate name in [bus] tls_dir (default: tls_host)")
    p.add_argument("--launcher-pid", type=int, default=None,
                   help="stop when this process (the launcher) dies")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--peers", default="", metavar="NAME,...",
                   help="peer mode: announce this service only once it links directly to "
                        "these services (the launcher passes those it starts beside it)")
    p.add_argument("--join-wait", type=float, default=30.0, metavar="SECONDS",
                   help="wait this long for the router to listen before joining the bus (a "
                        "remote worker started before its launcher); default 30")
    args = p.parse_args(argv)
    if not (args.join_wait >= 0.0 and args.join_wait < 3600.0):  # NaN fails both
        p.error(f"--join-wait {args.join_wait!r}: give seconds in [0, 3600)")
    args.peers = [n for n in args.peers.split(",") if n] if args.peers else []
    if any(not n.replace("_", "").replace("-", "").isalnum() for n in args.peers):
        p.error(f"--peers {','.join(args.peers)!r}: give service names separated by commas")
    return args


def main(service: str, run: Callable[[Context], int], argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    name = args.name or service
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    log = logging.getLogger(name)
    stop = threading.Event()

    def on_signal(_sig, _frm):
        stop.set()
        dump_stacks_later()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # the driver holds its axes before it exits; nothing else holds hardware
    die_with_parent(args.launcher_pid, hard=service != "motor_driver")
    try:
        deploy = load_deploy(args.deploy).with_run(mode=args.mode, duration_s=args.duration)
        robot, q0 = check_against_robot(deploy)
        bus = (BusConfig.from_dict(json.loads(args.bus)) if args.bus
               else service_bus(deploy.bus_config))
        bus = with_tls(bus, deploy, args.tls_host)
        peers: dict[str, str | None] = {n: None for n in args.peers}  # ids: with secrets
        if args.secrets:
            secrets = RunSecrets.load(Path(args.secrets))
            args.run_id = args.run_id or secrets.run_id  # a remote worker: the folder says
            if secrets.run_id != args.run_id:
                raise SecretsError(f"{args.secrets} holds run {secrets.run_id}, not "
                                   f"{args.run_id}")
            bus = bus.with_settings(secrets.zenoh_settings(name))
            peers = {n: secrets.member(n).zid for n in args.peers}
        elif deploy.bus.security != "none":
            raise SecretsError("[bus] security = \"password\" needs --secrets (the launcher "
                               "passes its run's)")
    except (ValueError, json.JSONDecodeError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    keys = Keys(deploy.run.robot_key, args.run_id)
    run_dir = Path(args.run_dir) if args.run_dir else None
    try:
        session_cm = open_session(bus, wait_s=args.join_wait)
    except zenoh.ZError as exc:
        log.error("cannot join the run's bus: %s", str(exc).split(" at ")[0])
        return 1
    with session_cm as session:
        ctx = Context(name=name, service=service, deploy=deploy, robot=robot, q0=q0,
                      session=session, keys=keys, stop=stop, log=log, mode=deploy.mode,
                      run_dir=run_dir, recording_id=args.recording_id, run_id=args.run_id,
                      peers=peers if bus.mode == "peer" else {})
        alive_key = (keys.worker_alive(name) if service == "model_worker"
                     else keys.alive(name if service == "camera" else service))

        def on_control(msg: RunControl) -> None:
            if msg.command == "start":
                ctx.started.set()
            else:
                log.info("stop from the launcher")
                stop.set()
                dump_stacks_later()

        def on_launcher_gone() -> None:
            if not stop.is_set():
                log.error("the launcher is gone (its token for %g s): stopping",
                          LAUNCHER_GRACE_S)
                stop.set()
                dump_stacks_later()

        ctl = ctx.inbox(keys.run_control, RunControl, single_source=True,
                        on_message=on_control)
        watcher = watch_launcher(session, keys.launcher_alive, on_launcher_gone,
                                 on_note=log.warning)
        recorder = None
        try:
            if run_dir is not None and deploy.run.recording:
                from ctr_common.runtime.telemetry import SEGMENT_S_FILE, RunRecorder

                run_dir.mkdir(parents=True, exist_ok=True)
                recorder = RunRecorder(run_dir / f"{name}.rrd",
                                       recording_id=args.recording_id or name,
                                       application_id="ctr",
                                       tube_radii_m=[t.outer_diameter_m / 2 for t in robot.tubes],
                                       send_blueprint=(service == "controller"),
                                       camera_ids=(deploy.cameras.ids if deploy.uses_cameras
                                                   else ()),
                                       segment_s=SEGMENT_S_FILE)  # merged by the launcher
                ctx.recorder = recorder
            ctx.alive_key = alive_key
            try:
                rc = run(ctx)
            finally:
                if ctx._token is not None:
                    ctx._token.undeclare()
        except Exception:
            log.exception("%s failed", name)
            rc = 1
        finally:
            ctl.close()
            watcher.undeclare()
            if recorder is not None:
                recorder.close()
    log.info("stopped (exit %d)", rc)
    return rc
