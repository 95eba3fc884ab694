"""Robot design files: the shipped design, and clear errors for bad files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ctr_common.model.robot import Robot, RobotFileError

GOOD = Path(__file__).resolve().parents[1] / "ctr_common" / "model" / "designs" / "khadem2019.toml"


def test_default_is_khadem2019_table_i():
    r = Robot.default()
    assert r.name == "khadem2019" and r.n == 3
    assert [t.length_m for t in r.tubes] == [0.431, 0.332, 0.174]
    assert [t.precurvature_per_m for t in r.tubes] == [21.3, 13.108, 3.5]
    # I = pi (OD^4 - ID^4) / 64, J = 2 I, kb = E I, kt = G J
    i1 = math.pi * (0.0011**4 - 0.0007**4) / 64
    assert r.kb[0] == pytest.approx(6.4359738368e10 * i1, rel=1e-12)
    assert r.kt[0] == pytest.approx(2.5091302912e10 * 2 * i1, rel=1e-12)
    assert r.limits.beta_min_m == 0.3 and r.limits.eps_m == 0.01


def test_from_toml_equals_builtin():
    assert Robot.from_toml(GOOD) == Robot.default()


def test_joint_limits_eq17():
    r = Robot.default()
    beta = np.array([-0.2858, -0.2025, -0.0945])
    lo, hi = r.limits.bounds(beta)
    np.testing.assert_allclose(lo, [-0.3, -0.2758, -0.1925])
    np.testing.assert_allclose(hi, [-0.2125, -0.1045, 0.0])


def test_perturbed_is_seeded_and_bounded():
    r = Robot.default()
    a, b = r.perturbed(7), r.perturbed(7)
    assert a == b and a != r.perturbed(8)
    e_a = np.array([t.young_modulus_pa for t in a.tubes])
    ratio_e = e_a / [t.young_modulus_pa for t in r.tubes]
    assert np.all(np.abs(ratio_e - 1) <= 0.1) and np.any(ratio_e != 1)


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


def _mutate(key: str, value) -> str:
    text = GOOD.read_text()
    lines = text.splitlines()
    # change the key in the second [[tubes]] table
    seen = 0
    for i, line in enumerate(lines):
        if line.startswith("[[tubes]]"):
            seen += 1
        if seen == 2 and line.split("=")[0].strip() == key:
            lines[i] = f"{key} = {value}" if value is not None else ""
            break
    return "\n".join(lines)


@pytest.mark.parametrize(
    ("key", "value", "expect"),
    [
        ("length_m", -0.3, "'length_m' must be > 0"),
        ("curved_length_m", 0.5, "longer than the tube"),
        ("inner_diameter_m", 0.0019, "must be smaller than 'outer_diameter_m'"),
        ("inner_diameter_m", 0.0010, "tubes not nested"),
        ("young_modulus_pa", '"hard"', "must be a finite number"),
        ("precurvature_per_m", None, "missing key 'precurvature_per_m'"),
    ],
)
def test_bad_file_names_file_tube_and_key(tmp_path, key, value, expect):
    p = _write(tmp_path, _mutate(key, value))
    with pytest.raises(RobotFileError) as ei:
        Robot.from_toml(p)
    msg = str(ei.value)
    assert str(p) in msg and expect in msg
    if expect != "tubes not nested":
        assert "tube 2" in msg


def test_unknown_key_and_missing_limits(tmp_path):
    p = _write(tmp_path, GOOD.read_text().replace("precurvature_per_m = 3.5",
                                                  "precurvature_per_m = 3.5\ncolour = 1"))
    with pytest.raises(RobotFileError, match=r"tube 3: unknown key\(s\) \['colour'\]"):
        Robot.from_toml(p)
    p = _write(tmp_path, GOOD.read_text().split("[limits]")[0])
    with pytest.raises(RobotFileError, match=r"missing '\[limits\]'"):
        Robot.from_toml(p)
    with pytest.raises(RobotFileError, match="not valid TOML"):
        Robot.from_toml(_write(tmp_path, "name = [unclosed"))
    with pytest.raises(RobotFileError, match="cannot open"):
        Robot.from_toml(tmp_path / "nope.toml")


def test_bounds_of_a_stack_are_the_bounds_of_each_row():
    robot = Robot.default()
    rng = np.random.default_rng(5)
    betas = np.array([-0.2858, -0.2025, -0.0945]) + rng.uniform(-0.02, 0.02, size=(7, 3))
    for limits in (robot.limits, robot.translation_bounds):
        lo, hi = limits.bounds(betas)
        assert lo.shape == hi.shape == (7, 3)
        for b, lo_row, hi_row in zip(betas, lo, hi, strict=True):
            lo1, hi1 = limits.bounds(b)
            np.testing.assert_array_equal(lo_row, lo1)
            np.testing.assert_array_equal(hi_row, hi1)
    # the tip order binds: beta_2 can go no further out than tube 1's tip allows
    L = robot.lengths
    lo, hi = robot.translation_bounds.bounds(betas[0])
    assert hi[1] == min(betas[0][2] - robot.limits.eps_m, betas[0][0] + L[0] - L[1])
