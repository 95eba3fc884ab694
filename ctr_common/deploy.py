"""Deploy files: which services run, how they meet on the bus, and their settings (TOML).

Every table and key is checked when the file is loaded; an error names the file, the table and
the key, and lists the valid choices. ``deploy/sim.toml`` is the default run.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ctr_common.bus import BusConfig, service_bus
from ctr_common.robot import Robot

__all__ = ["DeployError", "DeploySpec", "load_deploy"]

MODES = ("lockstep", "realtime")
BACKENDS = ("sim", "serial")
SERVICES = ("plant", "model_worker", "controller", "motor_driver", "camera", "triangulation")


class DeployError(ValueError):
    """A deploy file is malformed; the message names the file, table and key."""


_SCHEMA: dict[str, dict[str, tuple[type | tuple, Any]]] = {
    "run": {"robot_key": (str, "ctr1"), "mode": (str, "lockstep"), "duration_s": (float, 18.0),
            "period_s": (float, 0.05), "start_timeout_s": (float, 90.0),
            "recording": (bool, True), "realtime_priority": (int, 0)},
    "bus": {"mode": (str, "peer"), "listen": (list, ["tcp/127.0.0.1:7447"]),
            "connect": (list, []), "multicast": (bool, False)},
    "robot": {"design": (str, "khadem2019")},
    # without a [services] table: the ideal tip sensor, no cameras (deploy/sim.toml has them)
    "services": {"start": (list, ["plant", "model_worker", "controller", "motor_driver"]),
                 "model_workers": (int, 0)},
    "plant": {"seed": (int, 1), "perturbation": (float, 0.10), "noise_std_m": (float, 0.0),
              "sensor_seed": (int, 2), "rate_hz": (float, 100.0), "ideal_sensor": (bool, True)},
    "cameras": {"ids": (list, ["0", "1"]), "source": (str, "rendered"), "fps": (float, 30.0),
                "phase_s": (list, [0.0, 0.0137]), "noise_std": (float, 2.0), "seed": (int, 3),
                "devices": (list, [0, 1]), "width": (int, 1920), "height": (int, 1080),
                "calibrate_at_start": (bool, True), "calibration_poses": (int, 30),
                "marker": (str, "green"), "max_age_s": (float, 0.1),
                "interpolate": (bool, True), "camera_dir": (str, "")},
    "controller": {"law": (str, "reshaping"), "K": (float, 5.0), "upsilon": (float, 0.05),
                   "dls_lambda": (float, 0.5), "max_speed_beta_m_s": (float, 0.025),
                   "max_speed_alpha_rad_s": (float, 1.5), "max_measurement_age_s": (float, 0.1),
                   "query_timeout_s": (float, 2.0), "workers": (int, 0)},
    "trajectory": {"type": (str, "study_circle"), "radius_m": (float, 0.02)},
    "motor_driver": {"backend": (str, "sim"), "period_s": (float, 0.005),
                     "watchdog_s": (float, 0.1), "max_speed_beta_m_s": (float, 0.05),
                     "max_speed_alpha_rad_s": (float, 3.0), "port": (str, ""),
                     "baud": (int, 460800), "counts_per_m": (list, [1e6, 1e6, 1e6]),
                     "counts_per_rad": (list, [32594.93, 32594.93, 32594.93]),
                     "response_timeout_s": (float, 0.02), "retries": (int, 2)},
}


@dataclass(frozen=True)
class DeploySpec:
    """A validated deploy file. ``section(name)`` gives a table with defaults filled in."""

    path: str
    tables: dict[str, dict[str, Any]] = field(default_factory=dict)

    def section(self, name: str) -> dict[str, Any]:
        return dict(self.tables[name])

    @property
    def bus(self) -> BusConfig:
        return BusConfig.from_dict(self.tables["bus"])

    @property
    def mode(self) -> str:
        return self.tables["run"]["mode"]

    @property
    def robot(self) -> Robot:
        design = self.tables["robot"]["design"]
        if design.endswith(".toml"):
            p = Path(design)
            if not p.is_absolute():
                p = Path(self.path).parent / p
            return Robot.from_toml(p)
        return Robot.builtin(design)

    def with_overrides(self, **run: Any) -> DeploySpec:
        tables = {k: dict(v) for k, v in self.tables.items()}
        for k, v in run.items():
            if v is not None:
                tables["run"][k] = v
        _check_values(tables, self.path)
        return DeploySpec(self.path, tables)


def load_deploy(path: str | Path | None = None) -> DeploySpec:
    """Load a deploy file; ``None`` loads the embedded ``deploy/sim.toml``."""
    if path is None:
        ref = resources.files("ctr_common") / "deploy_sim.toml"
        text, where = ref.read_text(), "<embedded deploy/sim.toml>"
    else:
        p = Path(path)
        try:
            text, where = p.read_text(), str(p)
        except OSError as exc:
            raise DeployError(f"{p}: cannot read deploy file: {exc.strerror}") from exc
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DeployError(f"{where}: not valid TOML: {exc}") from exc
    unknown = set(raw) - set(_SCHEMA)
    if unknown:
        raise DeployError(f"{where}: unknown table(s) {sorted(unknown)}; valid: "
                          f"{', '.join(_SCHEMA)}")
    tables: dict[str, dict[str, Any]] = {}
    for name, keys in _SCHEMA.items():
        given = raw.get(name, {})
        if not isinstance(given, dict):
            raise DeployError(f"{where}: [{name}] must be a table")
        bad = set(given) - set(keys)
        if bad:
            raise DeployError(f"{where}: [{name}] unknown key(s) {sorted(bad)}; valid: "
                              f"{', '.join(keys)}")
        out = {}
        for key, (typ, default) in keys.items():
            v = given.get(key, default)
            if typ is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
                raise DeployError(f"{where}: [{name}] {key} must be {typ.__name__}, got {v!r}")
            out[key] = v
        tables[name] = out
    _check_values(tables, where)
    return DeploySpec(where, tables)


def _check_values(t: dict[str, dict[str, Any]], where: str) -> None:
    def fail(table: str, key: str, why: str) -> None:
        raise DeployError(f"{where}: [{table}] {key} {why}")

    if t["run"]["mode"] not in MODES:
        fail("run", "mode", f"must be one of {', '.join(MODES)}, got {t['run']['mode']!r}")
    for table, key in (("run", "duration_s"), ("run", "period_s"), ("plant", "rate_hz"),
                       ("motor_driver", "period_s"), ("motor_driver", "watchdog_s"),
                       ("controller", "max_measurement_age_s"),
                       ("controller", "query_timeout_s"), ("trajectory", "radius_m")):
        v = t[table][key]
        if not (math.isfinite(v) and v > 0):
            fail(table, key, f"must be > 0, got {v}")
    cams = t["cameras"]
    if cams["source"] not in ("rendered", "device", "video"):
        fail("cameras", "source", "must be one of rendered, device, video")
    if len(cams["ids"]) != 2 or len(set(map(str, cams["ids"]))) != 2:
        fail("cameras", "ids", f"must name two different cameras, got {cams['ids']!r}")
    if cams["marker"] not in ("green", "red", "blue", "orange"):
        fail("cameras", "marker", "must be one of green, red, blue, orange")
    if len(cams["phase_s"]) != 2:
        fail("cameras", "phase_s", "must give one phase per camera")
    uses_cameras = "camera" in t["services"]["start"]
    if uses_cameras != ("triangulation" in t["services"]["start"]):
        fail("services", "start", "camera and triangulation go together")
    if uses_cameras and t["plant"]["ideal_sensor"]:
        fail("plant", "ideal_sensor", "must be false when the cameras measure the tip")
    if t["motor_driver"]["backend"] not in BACKENDS:
        fail("motor_driver", "backend", f"must be one of {', '.join(BACKENDS)}")
    for key in ("counts_per_m", "counts_per_rad"):
        v = t["motor_driver"][key]
        if (len(v) != 3 or not all(isinstance(x, int | float) and not isinstance(x, bool)
                                   and math.isfinite(x) and x != 0 for x in v)):
            fail("motor_driver", key, f"must be 3 finite non-zero numbers, got {v!r}")
    if t["motor_driver"]["backend"] == "serial" and not t["motor_driver"]["port"]:
        fail("motor_driver", "port", "must name the serial device (or 'emulator') for the "
             "serial backend")
    bad = [s for s in t["services"]["start"] if s not in SERVICES]
    if bad:
        fail("services", "start", f"has unknown service(s) {bad}; valid: {', '.join(SERVICES)}")
    from ctr_common.control import LAWS

    if t["controller"]["law"] not in LAWS:
        fail("controller", "law", f"must be one of {', '.join(sorted(LAWS))}")
    if t["trajectory"]["type"] not in ("study_circle",):
        fail("trajectory", "type", "must be 'study_circle'")
    try:
        service_bus(BusConfig.from_dict(t["bus"]))
    except ValueError as exc:
        raise DeployError(f"{where}: {exc}") from exc
