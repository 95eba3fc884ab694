"""Deploy configuration: which services run, how they meet on the bus, and their settings.

A deploy file is TOML with one table per dataclass below. Every key has a type, a unit (in its
name: ``_s``, ``_m``, ``_hz``, ...) and a range, all declared once, here, with its default;
``deploy/sim.toml`` writes out exactly these defaults (a test keeps them equal). Loading
checks every table and key, and an error names the file, the table, the key, the value and the
allowed range or choices (:class:`DeployError`). The shipped files are package data
(``ctr_common.deploys``): ``load_deploy("sim")`` finds one by name wherever ctr-steer is
installed; any other argument is a path.

    cfg = load_deploy("sim")
    cfg.run.control_period_s, cfg.controller.law, cfg.robot_design().n, cfg.start_q()
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ctr_common.model.springs import Spring, springs_from_config
from ctr_common.runtime.bus import BusConfig, service_bus

__all__ = [
    "BUILTIN_DEPLOYS",
    "SERVICES",
    "BusTable",
    "CamerasConfig",
    "ControllerConfig",
    "DeployConfig",
    "DeployError",
    "MotorDriverConfig",
    "PlantConfig",
    "RobotTable",
    "RunConfig",
    "ServicesConfig",
    "TrajectoryConfig",
    "load_deploy",
]

#: the services a deploy file may start, in the order the launcher starts them
SERVICES = ("model_worker", "motor_driver", "plant", "camera", "triangulation",
            "shape_collector", "controller")
#: deploy files shipped as package data, by name
BUILTIN_DEPLOYS = ("sim", "hil", "multihost")


_NAME = re.compile(r"[A-Za-z0-9_-]+")


class DeployError(ValueError):
    """A deploy file is malformed; the message names the file, table, key and allowed range."""


def _key(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False, choices: tuple | None = None, length: int | None = None,
         item: type | tuple[type, ...] | None = None) -> Any:
    """A deploy key: its default, what it means (with its unit), and what values it allows
    (a closed range ``[lo, hi]``, ``(lo, hi]`` with ``lo_open``, a set of ``choices``; lists:
    a ``length`` and an ``item`` type, the range applying to each item)."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices,
            "length": length, "item": item}
    if isinstance(default, list | tuple):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    if isinstance(default, dict):
        return field(default_factory=lambda d=default: dict(d), metadata=meta)
    return field(default=default, metadata=meta)


# ---------------------------------------------------------------------------------- tables
@dataclass(frozen=True)
class RunConfig:
    """``[run]``: the run as a whole."""

    robot_key: str = _key("ctr1", "key space ctr/<robot_key>/...")
    mode: str = _key("lockstep", "lockstep (deterministic, simulated time) or realtime "
                     "(wall clock)", choices=("lockstep", "realtime"))
    duration_s: float = _key(18.0, "length of the run (s)", lo=0.0, hi=86400.0, lo_open=True)
    control_period_s: float = _key(0.05, "control period T (s)", lo=0.0, hi=1.0, lo_open=True)
    start_timeout_s: float = _key(90.0, "time every service has to come alive (s; a fresh "
                                  "install compiles the model first)",
                                  lo=0.0, hi=3600.0, lo_open=True)
    recording: bool = _key(True, "each service writes <run_dir>/<service>.rrd")
    max_deadline_miss_fraction: float = _key(0.05, "realtime: a run that misses more of its "
                                             "deadlines than this fraction exits 3 (degraded)",
                                             lo=0.0, hi=1.0)
    realtime_priority: int = _key(10, "realtime: SCHED_FIFO priority of the controller, driver "
                                  "and workers (0: normal scheduling)", lo=0, hi=99)


@dataclass(frozen=True)
class BusTable:
    """``[bus]``: how the processes meet (the launcher's session is the router)."""

    mode: str = _key("client", "all through the router (client) or services link directly "
                     "(peer)", choices=("peer", "client"))
    listen: tuple[str, ...] = _key(("tcp/127.0.0.1:7447",), "the launcher's router endpoints",
                                   item=str)
    connect: tuple[str, ...] = _key((), "endpoints the services dial (default: listen)",
                                    item=str)
    multicast: bool = _key(False, "multicast scouting (loopback has none)")
    tls_dir: str = _key("", "folder of ctr keys generate (relative to the deploy file): "
                        "mutual TLS on every link, with tls/ endpoints")
    tls_host: str = _key("", "this host's certificate name in tls_dir (services started "
                         "elsewhere pass --tls-host)")
    security: str = _key("password", "password: per-run credentials and access control on "
                         "every link (docs/security.md); none: an open bus, for debugging",
                         choices=("password", "none"))


@dataclass(frozen=True)
class RobotTable:
    """``[robot]``: the design and where the run starts."""

    design: str = _key("khadem2019", "a built-in design or a path to a design .toml "
                       "(relative to the deploy file)")
    start_beta_m: tuple[float, ...] = _key((), "start translations beta_1..n (m); empty: the "
                                           "design's [start]", item=float, lo=-10.0, hi=0.0)
    start_alpha_rad: tuple[float, ...] = _key((), "start rotations alpha_1..n (rad); empty: "
                                              "the design's [start]", item=float,
                                              lo=-1e4, hi=1e4)


@dataclass(frozen=True)
class ServicesConfig:
    """``[services]``: which processes the launcher starts."""

    start: tuple[str, ...] = _key(("plant", "model_worker", "controller", "motor_driver",
                                   "camera", "triangulation"),
                                  "services to start (camera and triangulation go together; "
                                  "without them the plant's ideal sensor measures the tip)",
                                  item=str, choices=SERVICES)
    model_workers: int = _key(0, "model worker processes (0: one per core)", lo=0, hi=256)
    remote_workers: tuple[str, ...] = _key((), "names of workers other hosts start "
                                           "(worker-...): the run draws their credentials, "
                                           "does not start them nor wait for them", item=str)


@dataclass(frozen=True)
class PlantConfig:
    """``[plant]``: the simulated robot that replaces the hardware."""

    seed: int = _key(1, "seed of the E and G perturbation", lo=0, hi=2**63 - 1)
    perturbation: float = _key(0.10, "E and G perturbed within +- this fraction", lo=0.0,
                               hi=0.5)
    noise_std_m: float = _key(0.0, "ideal tip sensor noise (std, m)", lo=0.0, hi=0.01)
    sensor_seed: int = _key(2, "seed of the ideal sensor's noise", lo=0, hi=2**63 - 1)
    rate_hz: float = _key(100.0, "realtime: plant update rate (Hz)", lo=0.0, hi=1000.0,
                          lo_open=True)
    springs: tuple[Spring, ...] = _key((), "linear springs at the tip, solved with the "
                                       "equilibrium: [{anchor_m = [x, y, z] (m, world frame), "
                                       "stiffness_n_per_m = K (N/m)}, ...]", item=Spring)


@dataclass(frozen=True)
class CamerasConfig:
    """``[cameras]``: the two cameras that measure the tip marker."""

    ids: tuple[str, ...] = _key(("0", "1"), "one process per camera", item=str, length=2)
    source: str = _key("rendered", "rendered (from the plant's truth), device or video",
                       choices=("rendered", "device", "video"))
    fps: float = _key(30.0, "realtime frame rate (Hz)", lo=0.0, hi=240.0, lo_open=True)
    phase_s: tuple[float, ...] = _key((0.0, 0.0137), "each shutter's phase (s): "
                                      "unsynchronised, as in the paper", item=float, length=2,
                                      lo=0.0, hi=1.0)
    noise_std_grey: float = _key(2.0, "rendered sensor noise (std, grey levels)", lo=0.0,
                                 hi=64.0)
    seed: int = _key(3, "seed of the rendered noise", lo=0, hi=2**63 - 1)
    marker: str = _key("green", "colour of the tip marker",
                       choices=("green", "red", "blue", "orange"))
    calibrate_at_start: bool = _key(True, "world pose from the circle grid at start-up")
    calibration_poses: int = _key(30, "grid poses averaged at start-up", lo=1, hi=1000)
    max_age_s: float = _key(0.1, "the other camera's detection may be this old (s)", lo=0.0,
                            hi=10.0, lo_open=True)
    interpolate: bool = _key(True, "bring it to the new frame's capture time")
    devices: tuple[int | str, ...] = _key((0, 1), "device: cv2.VideoCapture index or URL; "
                                          "video: file paths", item=(int, str), length=2)
    record_every_n: int = _key(5, "record every n-th frame in the run's recording (0: none)",
                               lo=0, hi=100000)
    record_jpeg_quality: int = _key(75, "JPEG quality of recorded frames (1-100)", lo=1,
                                    hi=100)
    width_px: int = _key(1920, "frame width (px)", lo=16, hi=16384)
    height_px: int = _key(1080, "frame height (px)", lo=16, hi=16384)
    camera_dir: str = _key("", "device/video: folder of camera_<id>.json (ctr calibrate)")


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: the control law and its gains."""

    law: str = _key("reshaping", "reshaping (eq. 7-8), jacobian (eq. 6) or dls (eq. 16)",
                    choices=("reshaping", "jacobian", "dls"))
    task: str = _key("track", "track: the law follows [trajectory]; poses: the robot is taken "
                     "through [poses] in joint space (no law; ctr calibrate collect)",
                     choices=("track", "poses"))
    K: float = _key(5.0, "proportional gain K (1/s)", lo=0.0, hi=1000.0, lo_open=True)
    upsilon: float = _key(0.05, "null-space gain of eq. 8", lo=0.0, hi=1e6)
    dls_lambda: float = _key(0.5, "damping of eq. 16", lo=0.0, hi=1e3)
    max_speed_beta_m_s: float = _key(0.025, "translation speed limit (m/s)", lo=0.0, hi=1.0,
                                     lo_open=True)
    max_speed_alpha_rad_s: float = _key(1.5, "rotation speed limit (rad/s)", lo=0.0, hi=100.0,
                                        lo_open=True)
    max_measurement_age_s: float = _key(0.1, "realtime: older measurements are not acted on "
                                        "(s)", lo=0.0, hi=10.0, lo_open=True)
    max_blind_s: float = _key(1.0, "realtime: the controller holds while its tip is stale, and "
                              "FAULTs once it has been for this long (s)", lo=0.0, hi=60.0,
                              lo_open=True)
    first_input_timeout_s: float = _key(90.0, "realtime: the first tip measurement and joint "
                                        "state must come within this of the start, else FAULT "
                                        "(s)", lo=0.0, hi=3600.0, lo_open=True)
    min_margin: float = _key(0.1, "a step the model predicts below this stability margin is "
                             "shortened or held (0: off)", lo=0.0, hi=0.99)
    query_timeout_s: float = _key(2.0, "a worker's share is re-sent after this (s)", lo=0.0,
                                  hi=60.0, lo_open=True)
    max_workers: int = _key(0, "most model workers a step is spread over (0: all live)",
                            lo=0, hi=256)
    min_remote_rows: int = _key(256, "a batch is spread over the workers from this much work "
                                "on, in rows solved for their tip (a row with J and C counts "
                                "8); smaller batches are solved in the controller", lo=1,
                                hi=100000)
    metric: str = _key("speed", "the laws' joint metric: speed (joint speeds in units of the "
                       "speed limits; upsilon is the null-space motion's largest share of them, "
                       "dls_lambda relative to J's largest singular value) or si (the paper: "
                       "1 m counts as 1 rad)", choices=("si", "speed"))
    kinematics: str = _key("analytic", "J and C: analytic (the shooting sensitivities) or "
                           "differences (central differences, the reference)",
                           choices=("analytic", "differences"))
    gradient: str = _key("null_space", "the reshaping cost's derivatives: along the null space "
                         "of J (what eq. 7 uses) or along every joint",
                         choices=("null_space", "joints"))
    force_direction: tuple[float, ...] = _key((), "force task of eq. 13 along this world "
                                              "direction (empty: the isotropic ellipsoid)",
                                              item=float, lo=-1e6, hi=1e6)
    nu: float = _key(0.15, "minor axis of the force task's ellipsoid (eq. 13; below 1)",
                     lo=0.0, hi=0.999, lo_open=True)
    stiffness_n_per_m: float = _key(0.0015, "Lambda = s I of eq. 10 (N/m)", lo=0.0, hi=1e6,
                                    lo_open=True)


@dataclass(frozen=True)
class TrajectoryConfig:
    """``[trajectory]``: the desired tip path."""

    type: str = _key("study_circle", "study_circle: the circle of the Sec. V study; circle, "
                     "line, sinusoid, helix, step, path: the trajectory of that kind given by "
                     "params", choices=("study_circle", "circle", "line", "sinusoid", "helix",
                                        "step", "path"))
    params: dict = _key({}, "the trajectory's fields for a type other than study_circle "  # noqa: RUF009 (a default_factory)
                        "(an inline table: vectors in m, times in s, angles in rad)")
    radius_m: float = _key(0.02, "circle radius (m)", lo=0.0, hi=0.2, lo_open=True)
    period_s: float = _key(18.0, "one lap of the circle (s; the study's STUDY_LAP_S); a shorter "
                           "run is this circle cut "
                           "short, a longer one goes round again", lo=0.0, hi=86400.0,
                           lo_open=True)


@dataclass(frozen=True)
class PosesConfig:
    """``[poses]``: with ``[controller] task = "poses"``, the configurations the robot is
    taken through (ctr_common/control/poses.py), at the controller's speed limits."""

    count: int = _key(25, "configurations, seeded, spread inside eq. 17", lo=1, hi=10_000)
    seed: int = _key(1, "seed of the configurations", lo=0, hi=2**63 - 1)
    clearance_m: float = _key(0.005, "each configuration this far inside eq. 17 and the tip "
                              "order (m)", lo=0.0, hi=0.05)
    settle_s: float = _key(0.5, "wait at each configuration before it is announced (s)",
                           lo=0.0, hi=60.0)
    hold_s: float = _key(0.5, "then hold it this long while the cameras take its shape (s)",
                         lo=0.0, hi=60.0, lo_open=True)


@dataclass(frozen=True)
class MotorDriverConfig:
    """``[motor_driver]``: the axes' driver and its safety limits."""

    backend: str = _key("sim", "sim (ideal axes) or serial (the board of "
                        "docs/serial-protocol.md)", choices=("sim", "serial"))
    loop_period_s: float = _key(0.005, "realtime driver loop period (s)", lo=0.0, hi=0.1,
                                lo_open=True)
    watchdog_s: float = _key(0.25, "no valid command for this long: hold, FAULT (latched) "
                             "(s; 5 control periods)", lo=0.0,
                             hi=10.0, lo_open=True)
    max_speed_beta_m_s: float = _key(0.05, "translation speed limit (m/s)", lo=0.0, hi=1.0,
                                     lo_open=True)
    max_speed_alpha_rad_s: float = _key(3.0, "rotation speed limit (rad/s)", lo=0.0, hi=100.0,
                                        lo_open=True)
    max_accel_beta_m_s2: float = _key(2.0, "set-point acceleration limit of the translations "
                                      "(m/s^2; the emulated board's)", lo=0.0, hi=100.0,
                                      lo_open=True)
    max_accel_alpha_rad_s2: float = _key(100.0, "set-point acceleration limit of the rotations "
                                         "(rad/s^2; the emulated board's)", lo=0.0, hi=1e4,
                                         lo_open=True)
    clearance_m: float = _key(0.0005, "set-points stay this far inside eq. 17 and the tip "
                              "order (m)", lo=0.0, hi=0.01)
    following_error_m: float = _key(0.002, "measured translation this far from the driver's "
                                    "set-point: FAULT (m)", lo=0.0, hi=0.1, lo_open=True)
    following_error_rad: float = _key(0.1, "measured rotation this far from the driver's "
                                      "set-point: FAULT (rad)", lo=0.0, hi=10.0, lo_open=True)
    tip_warn_m: float = _key(0.01, "the measured tip this far from the model's tip at the "
                             "measured joints: warn (m)", lo=0.0, hi=1.0, lo_open=True)
    tip_hold_m: float = _key(0.02, "... this far for 3 measurements in a row: FAULT (m; 0: no "
                             "check)", lo=0.0, hi=1.0)
    port: str = _key("", "serial: the board's device, or 'emulator'")
    baud: int = _key(460800, "serial baud rate", lo=1200, hi=20_000_000)
    counts_per_m: tuple[float, ...] = _key((1e6, 1e6, 1e6), "encoder counts per metre of each "
                                           "translation axis (negative flips an axis)",
                                           item=float, length=3)
    counts_per_rad: tuple[float, ...] = _key((32594.93,) * 3, "encoder counts per radian of "
                                             "each rotation axis", item=float, length=3)
    response_timeout_s: float = _key(0.02, "serial: wait for a reply (s)", lo=0.0, hi=5.0,
                                     lo_open=True)
    retries: int = _key(2, "serial: retransmissions of a request", lo=0, hi=20)


_TABLES: dict[str, type] = {
    "run": RunConfig, "bus": BusTable, "robot": RobotTable, "services": ServicesConfig,
    "plant": PlantConfig, "cameras": CamerasConfig, "controller": ControllerConfig,
    "trajectory": TrajectoryConfig, "motor_driver": MotorDriverConfig, "poses": PosesConfig,
}
# keys renamed since the first deploy files, with the new name (named in the error)
_RENAMED = {("run", "period_s"): "control_period_s",
            ("motor_driver", "period_s"): "loop_period_s",
            ("controller", "workers"): "max_workers",
            ("cameras", "noise_std"): "noise_std_grey",
            ("cameras", "width"): "width_px", ("cameras", "height"): "height_px"}
_REMOVED = {("plant", "ideal_sensor"): "the plant measures the tip itself exactly when no "
                                       "camera is started"}


@dataclass(frozen=True)
class DeployConfig:
    """A validated deploy file (``source`` names where it came from)."""

    source: str = "<defaults>"
    run: RunConfig = field(default_factory=RunConfig)
    bus: BusTable = field(default_factory=BusTable)
    robot: RobotTable = field(default_factory=RobotTable)
    services: ServicesConfig = field(default_factory=ServicesConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    motor_driver: MotorDriverConfig = field(default_factory=MotorDriverConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)

    def __post_init__(self) -> None:
        for name in _TABLES:
            _check_table(getattr(self, name), name, self.source)
        _check_across(self)

    # -------------------------------------------------------------- derived settings
    @property
    def mode(self) -> str:
        return self.run.mode

    @property
    def bus_config(self) -> BusConfig:
        """The run's bus (the launcher's router endpoints)."""
        b = self.bus
        return BusConfig(mode=b.mode, listen=b.listen, connect=b.connect,
                         multicast=b.multicast)

    @property
    def tls_folder(self) -> Path | None:
        """``[bus] tls_dir`` as a path (relative to the deploy file's folder), or None."""
        d = self.bus.tls_dir
        if not d:
            return None
        p = Path(d)
        if not p.is_absolute() and not self.source.startswith("<"):
            p = Path(self.source).parent / p
        return p.resolve()

    @property
    def controller_name(self) -> str:
        """What results.json files the run under: the law, or ``poses`` for that task."""
        return "poses" if self.controller.task == "poses" else self.controller.law

    @property
    def uses_cameras(self) -> bool:
        """The cameras measure the tip; otherwise the plant's ideal sensor does."""
        return "camera" in self.services.start

    @property
    def design_path(self) -> str:
        """``[robot] design``: a built-in name as it is, a design file as an absolute path
        (relative to the deploy file's folder)."""
        design = self.robot.design
        if design.endswith(".toml"):
            p = Path(design)
            if not p.is_absolute() and not self.source.startswith("<"):
                p = Path(self.source).parent / p
            return str(p.resolve())
        return design

    def robot_design(self):
        """The robot design (:class:`ctr_common.model.robot.Robot`)."""
        from ctr_common.model.robot import Robot

        design = self.design_path
        return Robot.from_toml(design) if design.endswith(".toml") else Robot.builtin(design)

    def desired_trajectory(self, robot=None, q0=None):
        """The desired tip trajectory (:class:`ctr_common.control.trajectories.Trajectory`,
        world frame, m): for ``study_circle`` the study's circle through the nominal tip at
        ``q0`` of ``robot`` (default: the deploy's design and start), else the one
        ``[trajectory] params`` give. ValueError naming a bad field."""
        from ctr_common.control.trajectories import trajectory_from_dict

        tr = self.trajectory
        if tr.type != "study_circle":
            return trajectory_from_dict({"type": tr.type, **tr.params})
        from ctr_common.sim.study import study_circle

        robot = robot or self.robot_design()
        return study_circle(robot, q0=self.start_q() if q0 is None else q0,
                            radius_m=tr.radius_m, period_s=tr.period_s)

    def pose_schedule(self, robot=None, q0=None):
        """The ``[poses]`` schedule from ``q0`` (default: the deploy's start) at the control
        period and the controller's speed limits, guarded by the nominal model with the known
        springs at ``[controller] min_margin`` (0: unguarded)
        (:class:`ctr_common.control.poses.PoseSchedule`; 0.6 s of solves for 25 poses, 1.7 s
        with springs)."""
        from ctr_common.control.poses import pose_schedule, spread_configurations
        from ctr_common.model.mechanics import Model

        robot = robot or self.robot_design()
        p, c = self.poses, self.controller
        configs = spread_configurations(robot, p.count, p.seed, clearance_m=p.clearance_m)
        return pose_schedule(robot, self.start_q() if q0 is None else q0, configs,
                             period_s=self.run.control_period_s,
                             max_speed_beta_m_s=c.max_speed_beta_m_s,
                             max_speed_alpha_rad_s=c.max_speed_alpha_rad_s,
                             settle_s=p.settle_s, hold_s=p.hold_s,
                             model=Model(robot) if c.min_margin > 0 else None,
                             min_margin=c.min_margin, springs=self.plant.springs)

    def start_q(self) -> np.ndarray:
        """Where the run starts, ``[beta (m), alpha (rad)]``: ``[robot] start_*`` if given,
        else the design's ``[start]``."""
        robot = self.robot_design()
        if self.robot.start_beta_m:
            return np.array(self.robot.start_beta_m + self.robot.start_alpha_rad, dtype=float)
        if robot.start_q is None:
            raise DeployError(f"{self.source}: robot {robot.name!r} has no [start] table; give "
                              "[robot] start_beta_m and start_alpha_rad")
        return np.array(robot.start_q, dtype=float)

    def with_run(self, **run: Any) -> DeployConfig:
        """The same deploy with ``[run]`` keys replaced (None leaves a key as it is);
        validated like a file."""
        given = {k: v for k, v in run.items() if v is not None}
        try:
            new_run = replace(self.run, **given)
        except TypeError as exc:
            raise DeployError(f"{self.source}: [run] {exc}") from exc
        return replace(self, run=new_run)

    def to_toml(self) -> str:
        """The configuration as a deploy file (every key written out)."""
        out: list[str] = []
        for name in _TABLES:
            out.append(f"[{name}]")
            table = getattr(self, name)
            for f in fields(table):
                out.append(f"{f.name} = {_toml_value(getattr(table, f.name))}")
            out.append("")
        return "\n".join(out)


# ---------------------------------------------------------------------------------- loading
def load_deploy(where: str | Path | None = None) -> DeployConfig:
    """Load and validate a deploy file: a built-in name (``"sim"``, ``"hil"``,
    ``"multihost"``; ``None`` is ``"sim"``) or a path."""
    if where is None or (isinstance(where, str) and where in BUILTIN_DEPLOYS):
        name = where or "sim"
        ref = resources.files("ctr_common.deploys") / f"{name}.toml"
        text, source = ref.read_text(), f"<built-in deploy {name}>"
    else:
        p = Path(where)
        if not p.suffix and not p.exists():
            raise DeployError(f"{p}: no such deploy file, and no built-in deploy of that name "
                              f"(built-in: {', '.join(BUILTIN_DEPLOYS)})")
        try:
            text, source = p.read_text(), str(p)
        except OSError as exc:
            raise DeployError(f"{p}: cannot read deploy file: {exc.strerror}") from exc
    return parse_deploy(text, source)


def parse_deploy(text: str, source: str = "<text>") -> DeployConfig:
    """Validate the text of a deploy file (``source`` names it in errors)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DeployError(f"{source}: not valid TOML: {exc}") from exc
    unknown = sorted(set(raw) - set(_TABLES))
    if unknown:
        raise DeployError(f"{source}: unknown table(s) {unknown}; valid: {', '.join(_TABLES)}")
    tables = {}
    for name, cls in _TABLES.items():
        given = raw.get(name, {})
        if not isinstance(given, dict):
            raise DeployError(f"{source}: [{name}] must be a table")
        valid = {f.name: f for f in fields(cls)}
        for key in given:
            if key in valid:
                continue
            if (name, key) in _RENAMED:
                raise DeployError(f"{source}: [{name}] {key} is now called "
                                  f"{_RENAMED[name, key]}")
            if (name, key) in _REMOVED:
                raise DeployError(f"{source}: [{name}] {key} is gone: {_REMOVED[name, key]}")
            raise DeployError(f"{source}: [{name}] unknown key(s) "
                              f"{sorted(set(given) - set(valid))}; valid: {', '.join(valid)}")
        values = {k: _coerce(v, valid[k], name, source) for k, v in given.items()}
        tables[name] = _construct(cls, values, name, source)
    return DeployConfig(source=source, **tables)


def _construct(cls: type, values: dict, table: str, source: str):
    obj = object.__new__(cls)
    for f in fields(cls):
        default = (f.default if f.default is not dataclasses.MISSING
                   else f.default_factory())  # type: ignore[misc]
        object.__setattr__(obj, f.name, values.get(f.name, default))
    _check_table(obj, table, source)
    return obj


def _type_of(f: dataclasses.Field) -> str:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    return t.split("[")[0]


def _coerce(v: Any, f: dataclasses.Field, table: str, source: str) -> Any:
    """TOML value -> the field's type (ints where floats are due, lists to tuples)."""
    t = _type_of(f)
    if t == "float" and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if t == "tuple" and isinstance(v, list):
        item = f.metadata["item"]
        if item is Spring:
            try:
                return springs_from_config(v)
            except ValueError as exc:
                raise DeployError(f"{source}: [{table}] {f.name}: {exc}") from None
        if item is float:
            v = [float(x) if isinstance(x, int) and not isinstance(x, bool) else x for x in v]
        return tuple(v)
    return v


def _fail(source: str, table: str, key: str, value: Any, why: str) -> None:
    raise DeployError(f"{source}: [{table}] {key} = {value!r}: {why}")


def _range_text(m: dict) -> str:
    left = "(" if m["lo_open"] else "["
    return f"must be in {left}{m['lo']:g}, {m['hi']:g}]"


def _check_number(v: Any, kind: type, m: dict, source: str, table: str, key: str,
                  shown: Any) -> None:
    ok_type = (isinstance(v, int) and not isinstance(v, bool)) if kind is int else (
        isinstance(v, int | float) and not isinstance(v, bool))
    if not ok_type:
        _fail(source, table, key, shown, f"must be {'an integer' if kind is int else 'a number'}")
    if not math.isfinite(v):
        _fail(source, table, key, shown, "must be finite")
    lo, hi = m["lo"], m["hi"]
    if lo is not None and (v < lo or (m["lo_open"] and v == lo) or v > hi):
        _fail(source, table, key, shown, f"{_range_text(m)} ({m['doc']})")


def _check_table(obj: Any, table: str, source: str) -> None:
    """Every key of one table: its type, range, choices and length."""
    for f in fields(obj):
        v, m, t = getattr(obj, f.name), f.metadata, _type_of(f)
        key = f.name
        if t == "bool":
            if not isinstance(v, bool):
                _fail(source, table, key, v, "must be true or false")
        elif t == "str":
            if not isinstance(v, str):
                _fail(source, table, key, v, "must be a string")
            if m["choices"] and v not in m["choices"]:
                _fail(source, table, key, v, f"must be one of {', '.join(m['choices'])}")
        elif t in ("int", "float"):
            _check_number(v, int if t == "int" else float, m, source, table, key, v)
        elif t == "dict":
            if not isinstance(v, dict):
                _fail(source, table, key, v, "must be a table")
        elif t == "tuple":
            if not isinstance(v, tuple):
                _fail(source, table, key, v, "must be a list")
            if m["length"] is not None and len(v) != m["length"]:
                _fail(source, table, key, list(v), f"must have {m['length']} entries")
            item = m["item"]
            for x in v:
                if item is float:
                    _check_number(x, float, m, source, table, key, list(v))
                elif item is Spring:
                    if not isinstance(x, Spring):
                        _fail(source, table, key, list(v), "entries must be springs "
                              "{anchor_m = [x, y, z], stiffness_n_per_m = K}")
                elif not isinstance(x, item) or isinstance(x, bool):
                    names = ("integer or string" if isinstance(item, tuple) else "string")
                    _fail(source, table, key, list(v), f"entries must be {names}s")
                elif m["choices"] and x not in m["choices"]:
                    _fail(source, table, key, list(v),
                          f"entries must be among {', '.join(m['choices'])}")


def _check_across(cfg: DeployConfig) -> None:
    """Rules that tie keys together."""
    src = cfg.source
    cams = cfg.cameras
    if len(set(cams.ids)) != len(cams.ids):
        _fail(src, "cameras", "ids", list(cams.ids), "must name two different cameras")
    start = cfg.services.start
    if ("camera" in start) != ("triangulation" in start):
        _fail(src, "services", "start", list(start), "camera and triangulation go together")
    if len(set(start)) != len(start):
        _fail(src, "services", "start", list(start), "names a service twice")
    if "shape_collector" in start and not (cfg.controller.task == "poses"
                                           and "camera" in start):
        _fail(src, "services", "start", list(start), "shape_collector needs the cameras and "
              "[controller] task = \"poses\"")
    md = cfg.motor_driver
    for key in ("counts_per_m", "counts_per_rad"):
        if any(x == 0 for x in getattr(md, key)):
            _fail(src, "motor_driver", key, list(getattr(md, key)), "entries must be non-zero")
    if md.backend == "serial" and not md.port:
        _fail(src, "motor_driver", "port", md.port, "must name the serial device (or "
              "'emulator') for the serial backend")
    for table, key, names in (("run", "robot_key", [cfg.run.robot_key]),
                              ("cameras", "ids", list(cams.ids))):
        if not all(_NAME.fullmatch(x) for x in names):
            _fail(src, table, key, names if table == "cameras" else names[0],
                  "must be names of letters, digits, '_' and '-' (they go into bus keys)")
    md = cfg.motor_driver
    if md.tip_hold_m and md.tip_hold_m < md.tip_warn_m:
        _fail(src, "motor_driver", "tip_hold_m", md.tip_hold_m,
              f"must be 0 (no check) or >= tip_warn_m ({md.tip_warn_m})")
    remote = cfg.services.remote_workers
    if any(not (_NAME.fullmatch(w) and w.startswith("worker-")) for w in remote) or len(
            set(remote)) != len(remote):
        _fail(src, "services", "remote_workers", list(remote),
              "must be distinct names 'worker-<host>...' of letters, digits, '_' and '-'")
    endpoints = (*cfg.bus.listen, *cfg.bus.connect)
    tls_eps = [ep for ep in endpoints if ep.startswith("tls/")]
    if cfg.bus.tls_dir and len(tls_eps) != len(endpoints):
        _fail(src, "bus", "listen", list(endpoints), "must all be tls/ endpoints when "
              "[bus] tls_dir is set (a tcp/ link would bypass TLS)")
    if tls_eps and not (cfg.bus.tls_dir and cfg.bus.tls_host):
        _fail(src, "bus", "tls_dir", cfg.bus.tls_dir, "tls/ endpoints need [bus] tls_dir "
              "and tls_host (ctr keys generate)")
    if not cfg.bus.listen:
        _fail(src, "bus", "listen", [], "must give the launcher's router at least one endpoint")
    tr = cfg.trajectory
    if tr.type == "study_circle" and tr.params:
        _fail(src, "trajectory", "params", tr.params, "is for the other types; the study "
              "circle takes radius_m and period_s")
    if tr.type != "study_circle":
        try:
            cfg.desired_trajectory()
        except ValueError as exc:
            raise DeployError(f"{src}: [trajectory] params: {exc}") from None
    fd = cfg.controller.force_direction
    if fd and (len(fd) != 3 or not any(fd)):
        _fail(src, "controller", "force_direction", list(fd), "must be empty or a non-zero "
              "3-vector")
    r = cfg.robot
    if len(r.start_beta_m) != len(r.start_alpha_rad):
        _fail(src, "robot", "start_alpha_rad", list(r.start_alpha_rad),
              f"must have as many entries as start_beta_m ({len(r.start_beta_m)})")
    try:
        service_bus(cfg.bus_config)
    except ValueError as exc:
        raise DeployError(f"{src}: {exc}") from exc


def check_against_robot(cfg: DeployConfig):
    """The deploy's robot design loaded, and the start configuration checked against it
    (right number of joints, eq. 17, tip order); returns ``(robot, q0)``. DeployError naming
    the key otherwise."""
    from ctr_common.model.robot import RobotFileError

    try:
        robot = cfg.robot_design()
    except RobotFileError as exc:
        raise DeployError(f"{cfg.source}: [robot] design: {exc}") from exc
    q0 = cfg.start_q()
    where = ("[robot] start_beta_m / start_alpha_rad" if cfg.robot.start_beta_m
             else f"the [start] of design {robot.name!r}")
    if q0.shape != (2 * robot.n,):
        raise DeployError(f"{cfg.source}: {where}: {q0.size} values for a {robot.n}-tube "
                          f"robot (needs {robot.n} + {robot.n})")
    if not robot.within_limits(q0[:robot.n]):
        raise DeployError(f"{cfg.source}: {where}: beta = {q0[:robot.n].tolist()} m violates "
                          "the joint limits (eq. 17) or the tip order")
    return robot, q0


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, Spring):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.to_dict().items()) + "}"
    return str(v)
