"""Deploy files: typed, one set of defaults, every key checked at load with an error that names
the file, the table, the key and what it allows; what needs the layers above the runtime (the
trajectory's params) checked by ctr_common.app.compose.check_deploy."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctr_common.app.compose import check_deploy, desired_trajectory
from ctr_common.runtime.config import (
    BUILTIN_DEPLOYS,
    DeployConfig,
    DeployError,
    check_against_robot,
    load_deploy,
    parse_deploy,
)
from tests.builders import KHADEM

ROOT = Path(__file__).resolve().parents[1]


def _same(a: DeployConfig, b: DeployConfig) -> bool:
    return dataclasses.replace(a, source="") == dataclasses.replace(b, source="")


def test_deploy_sim_toml_is_the_defaults():
    """The shipped deploy/sim.toml writes out exactly the declared defaults, and the built-in
    "sim" (package data) is that file."""
    assert not (ROOT / "deploy" / "sim.toml").is_symlink()
    assert _same(load_deploy(ROOT / "deploy" / "sim.toml"), DeployConfig())
    assert _same(load_deploy("sim"), DeployConfig())
    assert _same(load_deploy(None), DeployConfig())
    assert load_deploy("sim").source == "<built-in deploy sim>"


def test_every_shipped_deploy_loads_by_name_and_by_path():
    for name in BUILTIN_DEPLOYS:
        by_name, by_path = load_deploy(name), load_deploy(ROOT / "deploy" / f"{name}.toml")
        assert _same(by_name, by_path), name
        robot, q0 = check_against_robot(by_name)
        assert robot.name == "khadem2019" and np.array_equal(q0, KHADEM.start_q)
    hil = load_deploy("hil")
    assert hil.motor_driver.backend == "serial" and hil.motor_driver.port == "emulator"
    assert not hil.uses_cameras and load_deploy("sim").uses_cameras
    assert load_deploy("multihost").run.mode == "realtime"


def test_to_toml_round_trips():
    cfg = dataclasses.replace(DeployConfig(), run=dataclasses.replace(
        DeployConfig().run, duration_s=4.0, mode="realtime"))
    again = parse_deploy(cfg.to_toml(), "<round trip>")
    assert _same(again, cfg) and again.run.duration_s == 4.0


def test_springs_table_loads_and_round_trips():
    cfg = parse_deploy("[plant]\nsprings = [{anchor_m = [0.07, 0.02, 0.1], stiffness_n_per_m = "
                       "154}, {anchor_m = [0, 0, 0.2], stiffness_n_per_m = 10.5}]\n")
    assert [s.stiffness_n_per_m for s in cfg.plant.springs] == [154.0, 10.5]
    assert cfg.plant.springs[0].anchor_m == (0.07, 0.02, 0.1)
    again = parse_deploy(cfg.to_toml(), "<round trip>")
    assert again.plant.springs == cfg.plant.springs


@pytest.mark.parametrize(("text", "why"), [
    # values out of their range, named with the range and the key's meaning
    ("[cameras]\nfps = 0\n", r"\[cameras\] fps = 0.0: must be in \(0, 240\] \(realtime frame"),
    ("[controller]\nK = -5\n", r"\[controller\] K = -5.0: must be in \(0, 1000\]"),
    ("[motor_driver]\nmax_speed_beta_m_s = -1\n",
     r"\[motor_driver\] max_speed_beta_m_s = -1.0: must be in \(0, 1\]"),
    ("[motor_driver]\nmax_speed_alpha_rad_s = 0\n", r"max_speed_alpha_rad_s = 0.0: must be in"),
    ("[services]\nmodel_workers = -3\n", r"\[services\] model_workers = -3: must be in \[0, 256\]"),
    ("[plant]\nperturbation = 7.0\n", r"\[plant\] perturbation = 7.0: must be in \[0, 0.5\]"),
    ("[run]\nstart_timeout_s = -1\n", r"\[run\] start_timeout_s = -1.0: must be in \(0, 3600\]"),
    ("[run]\ncontrol_period_s = 0\n", r"\[run\] control_period_s = 0.0: must be in \(0, 1\]"),
    ("[run]\nduration_s = nan\n", r"\[run\] duration_s = nan: must be finite"),
    ("[run]\nrealtime_priority = 100\n", r"realtime_priority = 100: must be in \[0, 99\]"),
    ("[motor_driver]\nwatchdog_s = 0\n", r"\[motor_driver\] watchdog_s = 0.0: must be in"),
    ("[cameras]\nphase_s = [0.0, 2.0]\n", r"\[cameras\] phase_s = \[0.0, 2.0\]: must be in"),
    # types, choices, lengths
    ("[run]\nmode = 'fast'\n", r"\[run\] mode = 'fast': must be one of lockstep, realtime"),
    ("[run]\ncontrol_period_s = 'x'\n", r"\[run\] control_period_s = 'x': must be a number"),
    ("[services]\nmodel_workers = 2.5\n", r"model_workers = 2.5: must be an integer"),
    ("[run]\nrecording = 1\n", r"\[run\] recording = 1: must be true or false"),
    ("[motor_driver]\nbackend = 'can'\n", r"backend = 'can': must be one of sim, serial"),
    ("[services]\nstart = ['plant', 'camera9']\n", r"\[services\] start = .*must be among"),
    ("[services]\nstart = ['plant', 'camera']\n", "camera and triangulation go together"),
    ("[controller]\nlaw = 'pid'\n", r"\[controller\] law = 'pid': must be one of"),
    ("[cameras]\nids = ['0']\n", r"\[cameras\] ids = \['0'\]: must have 2 entries"),
    ("[cameras]\nids = ['0', '0']\n", "must name two different cameras"),
    ("[motor_driver]\ncounts_per_m = [1e6, 0, 1e6]\n", r"counts_per_m = .*must be non-zero"),
    ("[motor_driver]\nbackend = 'serial'\n", r"\[motor_driver\] port = '': must name"),
    ("[bus]\nmode = 'mesh'\n", r"\[bus\] mode = 'mesh': must be one of peer, client"),
    ("[bus]\nlisten = ['localhost']\n", "is not like 'tcp/127.0.0.1:7447'"),
    ("[robot]\nstart_beta_m = [-0.2, -0.1, 0.0]\n", r"start_alpha_rad = \[\]: must have as many"),
    # unknown, renamed and removed keys and tables
    ("[runn]\n", r"unknown table\(s\) \['runn'\]"),
    ("[plant]\nseeds = 3\n", r"\[plant\] unknown key\(s\) \['seeds'\]; valid: seed,"),
    ("[run]\nperiod_s = 0.05\n", r"\[run\] period_s is now called control_period_s"),
    ("[controller]\nworkers = 2\n", r"\[controller\] workers is now called max_workers"),
    ("[cameras]\nnoise_std = 2.0\n", r"\[cameras\] noise_std is now called noise_std_grey"),
    ("[plant]\nideal_sensor = true\n", r"\[plant\] ideal_sensor is gone"),
    ("not toml [", "not valid TOML"),
    # springs at the plant's tip
    ("[plant]\nsprings = 3\n", r"\[plant\] springs = 3: must be a list"),
    ("[plant]\nsprings = [{anchor_m = [0, 0], stiffness_n_per_m = 154.0}]\n",
     r"\[plant\] springs: springs\[0\]: spring anchor_m must be 3"),
    ("[plant]\nsprings = [{anchor_m = [0, 0, 0.1], stiffness_n_per_m = -1}]\n",
     r"\[plant\] springs: springs\[0\]: spring stiffness_n_per_m must be .* >= 0"),
    ("[plant]\nsprings = [{anchor_m = [0, 0, 0.1], k = 1}]\n", r"springs\[0\]: .*unknown k"),
    ("[plant]\nsprings = ['x']\n", r"springs\[0\]: a spring must be a table"),
])
def test_bad_deploy_files(tmp_path, text, why):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(DeployError, match=why) as ei:
        load_deploy(p)
    assert str(ei.value).startswith(f"{p}: ")


def test_start_configuration_is_checked_against_the_robot(tmp_path):
    p = tmp_path / "start.toml"
    p.write_text("[robot]\nstart_beta_m = [-0.2, -0.1]\nstart_alpha_rad = [0.0, 0.0]\n")
    with pytest.raises(DeployError, match=r"4 values for a 3-tube robot"):
        check_against_robot(load_deploy(p))
    # tube 3's base in front of tube 2's: eq. 17
    p.write_text("[robot]\nstart_beta_m = [-0.2, -0.05, -0.1]\nstart_alpha_rad = [0, 0, 0]\n")
    with pytest.raises(DeployError, match=r"\[robot\] start_beta_m / start_alpha_rad.*eq\. 17"):
        check_against_robot(load_deploy(p))
    p.write_text("[robot]\nstart_beta_m = [-0.25, -0.2, -0.1]\nstart_alpha_rad = [1, 2, 3]\n")
    _robot, q0 = check_against_robot(load_deploy(p))
    np.testing.assert_array_equal(q0, [-0.25, -0.2, -0.1, 1, 2, 3])


def test_missing_file_and_unknown_name():
    with pytest.raises(DeployError, match="cannot read deploy file"):
        load_deploy("/nonexistent/deploy.toml")
    with pytest.raises(DeployError, match=r"no built-in deploy of that name.*sim, hil"):
        load_deploy("simm")


def test_ctr_launch_refuses_a_bad_deploy_with_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[services]\nmodel_workers = -3\n")
    r = subprocess.run([sys.executable, "-m", "services.cli", "launch", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"ctr launch: error: {p}: [services] model_workers = -3: must "
                                "be in [0, 256] (model worker processes (0: one per core))")


def test_run_folder_that_is_a_file_is_one_line_and_exit_2(tmp_path):
    f = tmp_path / "taken"
    f.write_text("x")
    for cmd in (["launch"], ["study", "circle"], ["simulate", "--duration", "0.1"],
                ["experiment", "snap"]):
        r = subprocess.run([sys.executable, "-m", "services.cli", *cmd, "--run-dir", str(f)],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (cmd, r.stderr)
        assert r.stderr.strip().splitlines() == [
            f"ctr {cmd[0]}: error: run folder {f} is a file, not a folder"], cmd


@pytest.mark.parametrize(("text", "why"), [
    ("[run]\nrobot_key = 'ctr/1'\n", r"\[run\] robot_key = 'ctr/1': must be names of letters"),
    ("[cameras]\nids = ['0', '*']\n", r"\[cameras\] ids = \['0', '\*'\]: must be names"),
    ("[bus]\nlisten = []\n", r"\[bus\] listen = \[\]: must give the launcher's router"),
    ("[controller]\nmin_margin = 1.0\n", r"min_margin = 1.0: must be in \[0, 0.99\]"),
    ("[trajectory]\nperiod_s = 0\n", r"\[trajectory\] period_s = 0.0: must be in \(0, 86400\]"),
])
def test_names_on_the_bus_and_new_keys_are_checked(tmp_path, text, why):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(DeployError, match=why):
        load_deploy(p)


def test_trajectory_params_are_checked_with_the_layers_above(tmp_path):
    """load_deploy checks the keys; check_deploy (launcher, CLI) also builds the trajectory
    that params give, and names the key when it cannot."""
    p = tmp_path / "line.toml"
    p.write_text('[trajectory]\ntype = "line"\n'
                 "params = {start = [0, 0, 0.1], end = [0, 0], duration_s = 2.0}\n")
    deploy = load_deploy(p)
    with pytest.raises(DeployError, match=rf"^{p}: \[trajectory\] params: trajectory 'line'"):
        check_deploy(deploy)
    r = subprocess.run([sys.executable, "-m", "services.cli", "launch", str(p)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().startswith(
        f"ctr launch: error: {p}: [trajectory] params: "), r.stderr
    p.write_text('[trajectory]\ntype = "line"\n'
                 "params = {start = [0, 0, 0.1], end = [0.01, 0, 0.1], duration_s = 2.0}\n")
    good = load_deploy(p)
    robot, q0 = check_deploy(good)
    assert robot.name == "khadem2019" and np.array_equal(q0, KHADEM.start_q)
    np.testing.assert_array_equal(desired_trajectory(good).at(2.0)[0], [0.01, 0.0, 0.1])
