"""One default per setting: the library's dataclasses take their defaults from the deploy's
declaration (ctr_common/runtime/settings.py), the choices a key allows are the control
registries, and the runtime's configuration imports nothing from the layers above it."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctr_common.control.estimation import EstimatorConfig
from ctr_common.control.laws import LAWS, ControlGains
from ctr_common.control.steering import GRADIENTS, METRICS, SteeringConfig
from ctr_common.hardware.driver import MotorDriver
from ctr_common.hardware.safety import SAFETY_SETTINGS, DriverSafety
from ctr_common.hardware.sim_axes import SimAxes
from ctr_common.model.kinematics import METHODS
from ctr_common.runtime import settings
from ctr_common.runtime.settings import (
    TABLES,
    ControllerConfig,
    MotorDriverConfig,
    PlantConfig,
    RunConfig,
    TrajectoryConfig,
    declared_default,
    mirrored_key,
)
from ctr_common.sim.closed_loop import Scenario
from ctr_common.sim.study import study_circle
from tests.builders import KHADEM

ROOT = Path(__file__).resolve().parents[1]
Q0 = np.array(KHADEM.start_q)

#: the library dataclasses whose fields mirror deploy keys (with mirror())
MIRRORING = (SteeringConfig, ControlGains, DriverSafety, EstimatorConfig)


def _default(f: dataclasses.Field):
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def _equal(a, b) -> bool:
    if isinstance(a, ControlGains):
        return all(_equal(getattr(a, f.name), getattr(b, f.name))
                   for f in dataclasses.fields(ControlGains))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("cls", MIRRORING, ids=lambda c: c.__name__)
def test_every_mirrored_field_defaults_to_the_declared_default(cls):
    mirrored = [f for f in dataclasses.fields(cls) if mirrored_key(f)]
    assert mirrored
    for f in mirrored:
        table, key = mirrored_key(f)
        assert table in TABLES.values()
        assert _equal(_default(f), declared_default(table, key)), (cls.__name__, f.name)


@pytest.mark.parametrize("cls", MIRRORING, ids=lambda c: c.__name__)
def test_a_field_named_like_a_key_of_its_table_mirrors_it(cls):
    """A field of the same name as a key of the table the class mirrors takes it from there;
    only SteeringConfig.force_direction differs, on purpose (None, not an empty list, is its
    isotropic ellipsoid), and from_table maps it."""
    tables = {mirrored_key(f)[0] for f in dataclasses.fields(cls) if mirrored_key(f)}
    keys = {f.name for t in tables for f in dataclasses.fields(t)}
    for f in dataclasses.fields(cls):
        if f.name in keys and (cls, f.name) != (SteeringConfig, "force_direction"):
            assert mirrored_key(f) is not None, f"{cls.__name__}.{f.name} has its own default"


def test_the_deploy_defaults_build_the_library_defaults():
    """A deploy's default tables give, through from_table, every default of the library."""
    steering = SteeringConfig.from_table(ControllerConfig(),
                                         period_s=declared_default(RunConfig, "control_period_s"))
    plain = SteeringConfig()
    for f in dataclasses.fields(SteeringConfig):
        assert _equal(getattr(steering, f.name), getattr(plain, f.name)), f.name
    safety = DriverSafety.from_table(KHADEM, Q0, MotorDriverConfig())
    plain_safety = DriverSafety(KHADEM, Q0)
    for name in SAFETY_SETTINGS:
        assert _equal(getattr(safety, name), getattr(plain_safety, name)), name
    driver = MotorDriver(KHADEM, SimAxes(Q0), control_period_s=0.05, loop_period_s=0.005,
                         lockstep=True, publish_joints=lambda m: None,
                         publish_status=lambda m: None, log=logging.getLogger("test-settings"))
    driver.open()
    for name in SAFETY_SETTINGS:
        assert _equal(getattr(driver.safety, name), getattr(plain_safety, name)), name
    assert DriverSafety(KHADEM, Q0).watchdog_s == MotorDriverConfig().watchdog_s == 0.25


def test_from_table_takes_every_key_it_mirrors():
    """Each mirrored [controller] key reaches the steering, and so does the force task."""
    table = dataclasses.replace(ControllerConfig(), law="dls", K=2.0, upsilon=0.5, dls_lambda=0.1,
                                max_speed_beta_m_s=0.01, max_speed_alpha_rad_s=1.0,
                                min_margin=0.2, metric="si", kinematics="differences",
                                gradient="joints", nu=0.3, stiffness_n_per_m=0.01,
                                force_direction=(0.0, 0.0, 1.0))
    cfg = SteeringConfig.from_table(table, period_s=0.02, clearance_m=0.001)
    for cls, obj in ((SteeringConfig, cfg), (ControlGains, cfg.gains)):
        for f in dataclasses.fields(cls):
            if mirrored_key(f) and mirrored_key(f)[0] is ControllerConfig:
                given = getattr(table, mirrored_key(f)[1])
                if cls is ControlGains:  # as the gains store it (K: a 3x3 matrix)
                    given = getattr(ControlGains(**{f.name: given}), f.name)
                assert _equal(getattr(obj, f.name), given), f.name
    assert cfg.period_s == 0.02 and cfg.clearance_m == 0.001
    assert cfg.force_direction == (0.0, 0.0, 1.0)
    md = dataclasses.replace(MotorDriverConfig(), watchdog_s=0.5, clearance_m=0.001)
    s = DriverSafety.from_table(KHADEM, Q0, md)
    assert s.watchdog_s == 0.5 and s.clearance_m == 0.001
    assert set(DriverSafety.settings_from_table(md)) == set(SAFETY_SETTINGS)
    with pytest.raises(TypeError, match="unknown safety settings"):
        MotorDriver(KHADEM, SimAxes(Q0), control_period_s=0.05, loop_period_s=0.005,
                    lockstep=True, publish_joints=print, publish_status=print,
                    log=logging.getLogger("test-settings"), watchdog=0.1)


def test_the_simulation_defaults_are_the_deploy_defaults():
    """Scenario and the study circle, which a deploy's [plant], [run] and [trajectory] also
    set, default to the same values (the fields of the same name; Scenario.plant_seed is
    [plant] seed)."""
    checked = 0
    for f in dataclasses.fields(Scenario):
        key = f.name.removeprefix("plant_")
        for table in (PlantConfig, RunConfig):
            if key in {g.name for g in dataclasses.fields(table)}:
                assert _equal(_default(f), declared_default(table, key)), f.name
                checked += 1
    assert checked >= 5
    params = inspect.signature(study_circle).parameters
    for g in dataclasses.fields(TrajectoryConfig):
        if g.name in params:
            assert params[g.name].default == declared_default(TrajectoryConfig, g.name), g.name
            checked += 1
    assert checked >= 7


def test_the_choices_are_the_control_registries():
    assert tuple(LAWS) == settings.LAW_CHOICES
    assert tuple(METRICS) == settings.METRIC_CHOICES
    assert tuple(GRADIENTS) == settings.GRADIENT_CHOICES
    assert tuple(METHODS) == settings.KINEMATICS_CHOICES
    choices = {f.name: f.metadata["choices"] for f in dataclasses.fields(ControllerConfig)}
    assert choices["law"] == tuple(LAWS)
    assert choices["metric"] == tuple(METRICS)
    assert choices["gradient"] == tuple(GRADIENTS)
    assert choices["kinematics"] == tuple(METHODS)


def test_the_deploy_configuration_imports_no_upper_layer():
    """runtime/config.py and runtime/settings.py import only the runtime and the model, and
    loading and checking a deploy brings in nothing of control, sim or vision."""
    for name in ("config.py", "settings.py"):
        tree = ast.parse((ROOT / "ctr_common" / "runtime" / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert node.module.split(".")[:2] in (["ctr_common", "runtime"],
                                                      ["ctr_common", "model"]) or \
                    not node.module.startswith("ctr_common"), (name, node.module)
            elif isinstance(node, ast.Import):
                assert not any(a.name.startswith("ctr_common") for a in node.names), name
    code = ("import sys\n"
            "from ctr_common.runtime.config import check_against_robot, load_deploy\n"
            "for n in ('sim', 'hil', 'multihost'):\n"
            "    check_against_robot(load_deploy(n))\n"
            "up = [m for m in sys.modules if m.startswith(('ctr_common.control', "
            "'ctr_common.sim', 'ctr_common.vision'))]\n"
            "assert not up, up\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
