"""Deploy files: the shipped one loads; bad ones fail at load naming file, table and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from ctr_common.deploy import DeployError, load_deploy

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_deploy_files_load():
    embedded = load_deploy(None)
    sim = load_deploy(ROOT / "deploy" / "sim.toml")
    assert embedded.tables == sim.tables
    assert sim.mode == "lockstep" and sim.bus.listen == ("tcp/127.0.0.1:7447",)
    assert sim.robot.name == "khadem2019"
    for p in (ROOT / "deploy").glob("*.toml"):
        load_deploy(p)


@pytest.mark.parametrize(("text", "why"), [
    ("[run]\nmode = 'fast'\n", r"\[run\] mode must be one of lockstep, realtime"),
    ("[run]\nperiod_s = -1\n", r"\[run\] period_s must be > 0"),
    ("[run]\nperiod_s = 'x'\n", r"\[run\] period_s must be float"),
    ("[runn]\n", r"unknown table\(s\) \['runn'\]"),
    ("[plant]\nseeds = 3\n", r"\[plant\] unknown key\(s\) \['seeds'\]"),
    ("[motor_driver]\nbackend = 'can'\n", r"backend must be one of sim, serial"),
    ("[services]\nstart = ['plant', 'camera9']\n", r"unknown service\(s\) \['camera9'\]"),
    ("[controller]\nlaw = 'pid'\n", r"\[controller\] law must be one of"),
    ("[bus]\nmode = 'mesh'\n", "bus mode 'mesh' is not one of"),
    ("[bus]\nmode = 'router'\n", "services join as 'peer' or 'client'"),
    ("[bus]\nlisten = ['localhost']\n", "is not like 'tcp/127.0.0.1:7447'"),
    ("not toml [", "not valid TOML"),
])
def test_bad_deploy_files(tmp_path, text, why):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(DeployError, match=why) as ei:
        load_deploy(p)
    assert str(p) in str(ei.value)


def test_missing_file():
    with pytest.raises(DeployError, match="cannot read deploy file"):
        load_deploy("/nonexistent/deploy.toml")
