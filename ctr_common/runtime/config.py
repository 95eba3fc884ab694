"""Deploy configuration: loading, parsing and checking a deploy file.

A deploy file is TOML with one table per dataclass of :mod:`ctr_common.runtime.settings`,
where every key is declared once with its type, default, unit (in its name: ``_s``, ``_m``,
``_hz``, ...) and range; ``deploy/sim.toml`` writes out exactly these defaults (a test keeps
them equal). Loading checks every table and key, and an error names the file, the table, the
key, the value and the allowed range or choices (:class:`DeployError`). The shipped files are
package data (``ctr_common.deploys``): ``load_deploy("sim")`` finds one by name wherever
ctr-steer is installed; any other argument is a path. What a run builds from a deploy (the
desired trajectory, the pose schedule) and the checks that build it are in
:mod:`ctr_common.app.compose`, above the control and simulation layers.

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
from ctr_common.runtime.settings import (
    SERVICES,
    BusTable,
    CamerasConfig,
    ControllerConfig,
    EstimatorTable,
    MotorDriverConfig,
    PlantConfig,
    PosesConfig,
    RobotTable,
    RunConfig,
    ServicesConfig,
    TrajectoryConfig,
)
from ctr_common.runtime.settings import TABLES as _TABLES

__all__ = [
    "BUILTIN_DEPLOYS",
    "SERVICES",
    "BusTable",
    "CamerasConfig",
    "ControllerConfig",
    "DeployConfig",
    "DeployError",
    "EstimatorTable",
    "MotorDriverConfig",
    "PlantConfig",
    "PosesConfig",
    "RobotTable",
    "RunConfig",
    "ServicesConfig",
    "TrajectoryConfig",
    "check_against_robot",
    "load_deploy",
    "parse_deploy",
]

#: deploy files shipped as package data, by name
BUILTIN_DEPLOYS = ("sim", "hil", "multihost")


_NAME = re.compile(r"[A-Za-z0-9_-]+")


class DeployError(ValueError):
    """A deploy file is malformed; the message names the file, table, key and allowed range."""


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
    estimator: EstimatorTable = field(default_factory=EstimatorTable)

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
    """Load and validate a deploy file, every table and key.

    Parameters
    ----------
    where : str or Path, optional
        A built-in name (``"sim"``, ``"hil"``, ``"multihost"``; None is ``"sim"``) or a path.

    Returns
    -------
    DeployConfig
        The validated deploy (``source`` names the file). The checks that need the layers
        above the runtime are :func:`ctr_common.app.compose.check_deploy`'s.

    Raises
    ------
    DeployError
        Naming the file, the table, the key, the value and what it allows.
    """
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
    """Validate the text of a deploy file.

    Parameters
    ----------
    text : str
        The TOML text.
    source : str
        What names it in errors (a path, or ``<...>``).

    Returns
    -------
    DeployConfig

    Raises
    ------
    DeployError
        Naming ``source``, the table, the key, the value and what it allows.
    """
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
    """The deploy's robot design loaded, and the start configuration checked against it.

    Parameters
    ----------
    cfg : DeployConfig
        A loaded deploy.

    Returns
    -------
    robot : ctr_common.model.robot.Robot
        The design of ``[robot] design``.
    q0 : numpy.ndarray
        The start ``[beta (m), alpha (rad)]``: right number of joints, within eq. 17 and the
        tip order.

    Raises
    ------
    DeployError
        Naming the key (or the design's ``[start]``) that is wrong.
    """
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
