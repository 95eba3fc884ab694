"""What every service process shares: arguments, its bus session, liveliness, logging, stop.

A service module defines ``run(ctx)`` and a :class:`ServiceSpec` (what the process needs of
this module beyond its ``run``: whether it holds hardware, how it is announced, whether its
recording carries the run's blueprint), and calls ``main(SERVICE, run)``; ``ctx`` carries the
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
    request,
    service_bus,
)
from ctr_common.runtime.config import DeployConfig, check_against_robot, load_deploy
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import CameraInfo, Message, MessageError, RunControl, decode
from ctr_common.runtime.security import RunSecrets, SecretsError
from ctr_common.runtime.supervision import (
    LAUNCHER_GRACE_S,
    die_with_parent,
    dump_stacks_later,
    watch_launcher,
)
from ctr_common.runtime.tls import tls_settings

START_POLL_S = 0.5  # s: how often a service waiting for the start asks for run/started
START_WAIT_S = 0.05  # s: how often the wait for the start looks at the stop event
STARTED_QUERY_S = 0.25  # s: a liveliness query for run/started: a reply on one host is faster
CAMERA_INFO_TIMEOUT_S = 60.0  # s: cameras calibrate at start-up (30 grid views) before they serve
CAMERA_INFO_REQUEST_S = 1.0  # s: one camera/<id>/info query
CAMERA_INFO_RETRY_S = 0.2  # s: between rounds of queries to cameras not yet answered
PEER_POLL_S = 0.01  # s: how often the wait for peer links looks at the session's links
PEER_NOTE_S = 5.0  # s: how often a service still waiting for peer links says which
PEER_SLOW_S = 0.5  # s: a wait for peer links longer than this is logged when it ends
JOIN_WAIT_S = 30.0  # s: default --join-wait: a remote worker may start before its launcher
JOIN_WAIT_MAX_S = 3600.0  # s: a longer --join-wait is a mistake (a unit slip), refused


@dataclass(frozen=True)
class ServiceSpec:
    """What a service process needs of :func:`main` beyond its ``run(ctx)``.

    Parameters
    ----------
    name : str
        The service (a module of ``services/``, a name of ``[services] start``); the process's
        name when the launcher gives none (``--name``).
    holds_hardware : bool
        The service holds hardware safe itself before it exits (the motor driver holds its
        axes): when the launcher dies it is stopped like by SIGTERM, not killed.
    worker : bool
        The service is a model worker: announced as ``alive/<run>/model_worker/<name>``, where
        worker pools look for workers, instead of ``alive/<run>/<name>``.
    blueprint : bool
        Its recording sends the run's default Rerun blueprint (one process of a run does),
        with the camera views when the deploy uses cameras.
    """

    name: str
    holds_hardware: bool = False
    worker: bool = False
    blueprint: bool = False


@dataclass
class Context:
    """What a service's ``run(ctx)`` is handed: its names, the deploy, robot and start
    configuration ``q0`` ([beta (m), alpha (rad)]), the open session and the run's keys, the
    stop event, its logger, the timing mode, the run folder and recording (None when the run
    is not recorded), and the calls that publish, subscribe and announce it."""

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

    def camera_infos(self, ids: list[str],
                     parse: Callable[[str, CameraInfo], object] | None = None,
                     timeout_s: float = CAMERA_INFO_TIMEOUT_S) -> list:
        """What each camera of ``ids`` serves on ``camera/<id>/info``, asked until all have
        answered.

        Parameters
        ----------
        ids : list of str
            The camera ids, in the order of the result.
        parse : callable, optional
            ``parse(camera_id, info)`` turns a camera's :class:`CameraInfo` into what the
            caller needs (e.g. the vision layer's ``camera.camera_from_info``); a
            ValueError from it rejects that answer (logged) and the camera is asked again.
            None: the messages themselves.
        timeout_s : float
            How long to ask (s, monotonic).

        Returns
        -------
        list
            One parsed answer per id, in the order of ``ids``. RuntimeError naming the silent
            cameras after ``timeout_s``, or when the service is stopped first.
        """
        got: dict = {}
        deadline = time.monotonic() + timeout_s
        while len(got) < len(ids) and not self.stop.is_set():
            for cam_id in ids:
                if cam_id in got:
                    continue
                for payload in request(self.session, self.keys.camera_info(cam_id), b"",
                                       CAMERA_INFO_REQUEST_S):
                    try:
                        info = decode(payload, CameraInfo)
                        got[cam_id] = info if parse is None else parse(cam_id, info)
                        self.log.info("camera %s: %s", cam_id, info.calibration)
                    except (MessageError, ValueError) as exc:
                        self.reject(f"camera {cam_id} info rejected: {exc}")
            if time.monotonic() > deadline:
                raise RuntimeError("no calibrated model from cameras "
                                   f"{sorted(set(ids) - set(got))}")
            if len(got) < len(ids):
                time.sleep(CAMERA_INFO_RETRY_S)
        if len(got) < len(ids):  # stopped first
            raise RuntimeError("stopped before every camera's model was in")
        return [got[i] for i in ids]

    def wait_for_start(self) -> bool:
        """Announce the service, then wait for the launcher's start; False if stopped first.

        The start is one ``run/control`` message. Should it not arrive, the launcher's
        ``run/started`` token, which it declares with the message (and, on a secured bus, only
        it may declare: docs/security.md) and withdraws before the stop, says the same: it is
        asked for every :data:`START_POLL_S` while waiting, and a start taken from it is
        logged as a warning."""
        self.ready()
        t_ready = time.monotonic()
        next_poll = t_ready + START_POLL_S
        while not self.started.wait(START_WAIT_S):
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
            replies = self.session.liveliness().get(self.keys.run_started,
                                                 timeout=STARTED_QUERY_S)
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
            # collector's full passes over it (numba's and numpy's objects) out of the loop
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
        that gossip says should link, and did not, lose the messages between them
        (docs/architecture.md, "Bus"); so a service is announced only once it links to all
        the others, and a pair that never links holds the start (the launcher's start timeout
        names the services still waiting) instead of a run losing messages. Logs every
        :data:`PEER_NOTE_S` while it waits, naming the peers it has no link to."""
        if not self.peers:
            return
        t0 = t_note = time.monotonic()
        while not self.stop.is_set():
            missing, linked = self._unlinked()
            if not missing:
                if time.monotonic() - t0 > PEER_SLOW_S:
                    self.log.info("linked to %d peers after %.1f s", len(linked),
                                  time.monotonic() - t0)
                return
            if time.monotonic() - t_note > PEER_NOTE_S:
                t_note = time.monotonic()
                self.log.warning("no direct link to %s after %.0f s; waiting before "
                                 "announcing this one", ", ".join(missing), t_note - t0)
            time.sleep(PEER_POLL_S)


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
    p.add_argument("--join-wait", type=float, default=JOIN_WAIT_S, metavar="SECONDS",
                   help="wait this long for the router to listen before joining the bus (a "
                        f"remote worker started before its launcher); default {JOIN_WAIT_S:g}")
    args = p.parse_args(argv)
    if not (args.join_wait >= 0.0 and args.join_wait < JOIN_WAIT_MAX_S):  # NaN fails both
        p.error(f"--join-wait {args.join_wait!r}: give seconds in [0, {JOIN_WAIT_MAX_S:g})")
    args.peers = [n for n in args.peers.split(",") if n] if args.peers else []
    if any(not n.replace("_", "").replace("-", "").isalnum() for n in args.peers):
        p.error(f"--peers {','.join(args.peers)!r}: give service names separated by commas")
    return args


@dataclass
class _Setup:
    """What a service's arguments and deploy file say, checked, before it joins the bus."""

    deploy: DeployConfig
    robot: Robot
    q0: np.ndarray
    bus: BusConfig
    peers: dict[str, str | None]


def _configure(args: argparse.Namespace, name: str) -> _Setup:
    """The deploy, robot and start, the bus (with TLS and the run's credentials) and the peers
    of the service ``name``; ValueError (a bad file or argument, a :class:`SecretsError`) or
    a JSON error when they do not hold together."""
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
    return _Setup(deploy, robot, q0, bus, peers)


def _recorder(spec: ServiceSpec, ctx: Context) -> object | None:
    """The service's own Rerun recorder (``<run_dir>/<name>.rrd``, the run's recording id), or
    None when the run is not recorded."""
    deploy = ctx.deploy
    if ctx.run_dir is None or not deploy.run.recording:
        return None
    from ctr_common.runtime.telemetry import SEGMENT_S_FILE, RunRecorder

    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    return RunRecorder(ctx.run_dir / f"{ctx.name}.rrd",
                       recording_id=ctx.recording_id or ctx.name, application_id="ctr",
                       tube_radii_m=[t.outer_diameter_m / 2 for t in ctx.robot.tubes],
                       send_blueprint=spec.blueprint,
                       camera_ids=(deploy.cameras.ids
                                   if spec.blueprint and deploy.uses_cameras else ()),
                       segment_s=SEGMENT_S_FILE)  # merged by the launcher


def _serve(spec: ServiceSpec, ctx: Context, run: Callable[[Context], int]) -> int:
    """Follow the launcher (its start and stop, its liveliness), record, and run ``run``; the
    exit status (1 when ``run`` raised)."""
    keys, log = ctx.keys, ctx.log

    def stop() -> None:
        ctx.stop.set()
        dump_stacks_later()  # should the service hang on its way out

    def on_control(msg: RunControl) -> None:
        if msg.command == "start":
            ctx.started.set()
        else:
            log.info("stop from the launcher")
            stop()

    def on_launcher_gone() -> None:
        if not ctx.stop.is_set():
            log.error("the launcher is gone (its token for %g s): stopping", LAUNCHER_GRACE_S)
            stop()

    ctl = ctx.inbox(keys.run_control, RunControl, single_source=True, on_message=on_control)
    watcher = watch_launcher(ctx.session, keys.launcher_alive, on_launcher_gone,
                             on_note=log.warning)
    recorder = None
    try:
        recorder = ctx.recorder = _recorder(spec, ctx)
        ctx.alive_key = (keys.worker_alive(ctx.name) if spec.worker
                         else keys.alive(ctx.name))
        try:
            rc = run(ctx)
        finally:
            if ctx._token is not None:
                ctx._token.undeclare()
    except Exception:
        log.exception("%s failed", ctx.name)
        rc = 1
    finally:
        ctl.close()
        watcher.undeclare()
        if recorder is not None:
            recorder.close()
    return rc


def main(service: ServiceSpec | str, run: Callable[[Context], int],
         argv: list[str] | None = None) -> int:
    """Run one service process: parse its arguments, join the run's bus, run ``run(ctx)``.

    Parameters
    ----------
    service : ServiceSpec or str
        What the service needs of this process (a name alone: a service that holds no
        hardware, is announced by its name and sends no blueprint).
    run : callable
        ``run(ctx)``, the service itself; returns its exit status.
    argv : list of str, optional
        The arguments (:func:`parse_args`); None: the command line's.

    Returns
    -------
    int
        The exit status: ``run``'s, 1 when it raised or the bus cannot be joined, 2 for a bad
        configuration.
    """
    spec = service if isinstance(service, ServiceSpec) else ServiceSpec(service)
    args = parse_args(argv)
    name = args.name or spec.name
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    log = logging.getLogger(name)
    stop = threading.Event()

    def on_signal(_sig, _frm):
        stop.set()
        dump_stacks_later()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    die_with_parent(args.launcher_pid, hard=not spec.holds_hardware)
    try:
        setup = _configure(args, name)
    except (ValueError, json.JSONDecodeError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    deploy = setup.deploy
    try:
        session_cm = open_session(setup.bus, wait_s=args.join_wait)
    except zenoh.ZError as exc:
        log.error("cannot join the run's bus: %s", str(exc).split(" at ")[0])
        return 1
    with session_cm as session:
        ctx = Context(name=name, service=spec.name, deploy=deploy, robot=setup.robot,
                      q0=setup.q0, session=session,
                      keys=Keys(deploy.run.robot_key, args.run_id), stop=stop, log=log,
                      mode=deploy.mode,
                      run_dir=Path(args.run_dir) if args.run_dir else None,
                      recording_id=args.recording_id, run_id=args.run_id,
                      peers=setup.peers if setup.bus.mode == "peer" else {})
        rc = _serve(spec, ctx, run)
    log.info("stopped (exit %d)", rc)
    return rc
