"""`ctr calibrate model`: moduli recovered from noisy synthetic shapes of a robot with known,
different moduli; the scale flagged when no sample is loaded; bad files named."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctr_common.model.calibration import SHAPES_FORMAT, ShapeFileError, load_shapes
from ctr_common.model.mechanics import Model
from ctr_common.model.robot import Robot
from tests.builders import KHADEM

TRUE = KHADEM.perturbed(7, 0.10)  # the "real" tubes: E and G off by up to 10 %


def _random_q(rng, robot: Robot) -> np.ndarray:
    L = robot.lengths
    while True:
        b1 = rng.uniform(-0.29, -0.20)
        b2 = rng.uniform(b1 + 0.01, min(b1 + L[0] - L[1], -0.02))
        b3 = rng.uniform(b2 + 0.01, min(b2 + L[1] - L[2], -0.001))
        if b1 + L[0] >= b2 + L[1] >= b3 + L[2]:
            return np.array([b1, b2, b3, *rng.uniform(-math.pi, math.pi, 3)])


def _shapes(count: int, loaded_every: int | None, seed: int = 3, noise_m: float = 3e-4) -> dict:
    """ctr-shapes/1 of TRUE: points at random arc lengths (the tip always), 0.3 mm noise."""
    rng = np.random.default_rng(seed)
    model = Model(TRUE, step_m=5e-4)
    samples = []
    while len(samples) < count:
        q = _random_q(rng, TRUE)
        loaded = loaded_every is not None and len(samples) % loaded_every == 0
        f = rng.normal(size=3) * 0.15 if loaded else np.zeros(3)
        sol = model.solve(q, f)
        if not sol.converged:
            continue
        idx = np.sort(rng.choice(len(sol.backbone), size=30, replace=False))
        idx[-1] = len(sol.backbone) - 1
        pts = sol.backbone[idx] + rng.normal(0.0, noise_m, (30, 3))
        samples.append({"q": q.tolist(), "force_n": f.tolist(), "backbone_m": pts.tolist()})
    return {"format": SHAPES_FORMAT, "robot": "khadem2019", "samples": samples}


def _ctr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, timeout=300)


def _truth() -> list[float]:
    return [t.young_modulus_pa for t in TRUE.tubes] + [t.shear_modulus_pa for t in TRUE.tubes]


def test_fit_recovers_every_modulus_from_noisy_loaded_and_unloaded_shapes(tmp_path: Path):
    shapes = tmp_path / "shapes.json"
    shapes.write_text(json.dumps(_shapes(25, loaded_every=5)))
    out, report = tmp_path / "fitted.toml", tmp_path / "report.json"
    p = _ctr("calibrate", "model", str(shapes), "--out", str(out), "--report", str(report))
    assert p.returncode == 0, p.stderr
    fitted = Robot.from_toml(out)
    rep = json.loads(report.read_text())
    got = [t.young_modulus_pa for t in fitted.tubes] + [t.shear_modulus_pa for t in fitted.tubes]
    start = [t.young_modulus_pa for t in KHADEM.tubes] + [t.shear_modulus_pa for t in KHADEM.tubes]
    for j, (g, true, s0, par) in enumerate(zip(got, _truth(), start, rep["parameters"],
                                                strict=True)):
        assert par["identifiable"], par
        assert g == pytest.approx(true, rel=0.03), (j, g / true)
        assert abs(g / true - 1) < 0.5 * abs(s0 / true - 1) + 0.005  # it moved towards the truth
        lo, hi = par["interval_95"]
        assert lo < par["value"] < hi and hi / lo < 1.2
    # the geometry is the design's
    assert [t.precurvature_per_m for t in fitted.tubes] == [t.precurvature_per_m
                                                            for t in KHADEM.tubes]
    assert rep["after"]["max_tip_error_mm"] < rep["before"]["max_tip_error_mm"]
    # the residual is the noise: 0.3 mm per axis, seen across the curve (two axes)
    assert rep["residual_rms_mm"] == pytest.approx(0.3 * math.sqrt(2), rel=0.15)
    assert len(rep["sample_errors"]) == 25 and rep["paper"]["max_tip_error_mm"] == 17.4


def test_unloaded_shapes_leave_the_scale_undetermined():
    from ctr_common.model.calibration import fit_moduli

    _, samples, _ = load_shapes(_shapes(12, loaded_every=None))
    _, rep = fit_moduli(KHADEM, samples)
    assert not any(p["identifiable"] for p in rep["parameters"])
    assert all(p["value"] is None and p["interval_95"] is None for p in rep["parameters"])
    assert any("scale" in note for note in rep["notes"])
    (direction,) = rep["undetermined_directions"]
    # scaling every E and G together: the unloaded shape does not change
    np.testing.assert_allclose(np.abs(direction), 1 / math.sqrt(6), atol=0.01)


@pytest.mark.parametrize("mutate, what", [
    (lambda d: d.update(format="shapes/0"), "'format' must be 'ctr-shapes/1'"),
    (lambda d: d["samples"][2].update(backbone_m=[[0, 0, 0], [0, 0, 0.01]]),
     r"samples\[2\]\.backbone_m must hold at least 3 points"),
    (lambda d: d["samples"][1]["backbone_m"][4].__setitem__(0, float("nan")),
     r"samples\[1\]\.backbone_m has non-finite values"),
    (lambda d: d["samples"][0].update(force_n=[0, 1]), r"samples\[0\]\.force_n must be 3"),
    (lambda d: d["samples"][3].pop("q"), r"samples\[3\]: needs 'q'"),
])
def test_malformed_shapes_name_the_sample_and_field(tmp_path: Path, mutate, what):
    data = _shapes(4, loaded_every=None)
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ShapeFileError, match=what):
        load_shapes(path)
    p = _ctr("calibrate", "model", str(path), "--out", str(tmp_path / "x.toml"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "x.toml").exists()


def test_skip_bad_leaves_a_sample_out_with_a_warning(tmp_path: Path):
    data = _shapes(6, loaded_every=3)
    data["samples"][4]["backbone_m"] = [[0, 0, 0]]
    data["samples"][5]["q"] = [0.01, -0.2, -0.1, 0, 0, 0]  # tube 1's base past the entry
    path = tmp_path / "shapes.json"
    path.write_text(json.dumps(data))
    p = _ctr("calibrate", "model", str(path), "--out", str(tmp_path / "f.toml"))
    assert p.returncode == 2 and "samples[4].backbone_m" in p.stderr
    p = _ctr("calibrate", "model", str(path), "--out", str(tmp_path / "f.toml"), "--skip-bad",
             "--report", str(tmp_path / "r.json"))
    assert p.returncode == 0, p.stderr
    assert "skipped" in p.stderr and "samples[4].backbone_m" in p.stderr
    assert "samples[5]" in p.stderr and "beta_1" in p.stderr
    assert json.loads((tmp_path / "r.json").read_text())["samples"] == 4


def test_collect_then_fit_recovers_the_plant_moduli(tmp_path: Path):
    """The simulated rig: the deploy's perturbed plant posed at seeded configurations, both
    rendered cameras (calibrated from the grid), the backbone found in the frames; the fit
    of those shapes moves every modulus towards the plant's."""
    shapes, fitted = tmp_path / "shapes.json", tmp_path / "fitted.toml"
    p = _ctr("calibrate", "collect", "--in-process", "--configs", "12", "--load", "0",
             "-0.15", "0", "--loaded-every", "3", "--out", str(shapes))
    assert p.returncode == 0, p.stderr
    doc = json.loads(shapes.read_text())
    assert doc["format"] == SHAPES_FORMAT and len(doc["samples"]) >= 6
    assert sum(any(s["force_n"]) for s in doc["samples"]) >= 2
    p = _ctr("calibrate", "model", str(shapes), "--out", str(fitted))
    assert p.returncode == 0, p.stderr
    plant = KHADEM.perturbed(1, 0.10)  # deploy/sim.toml: [plant] seed 1, perturbation 0.1
    got = Robot.from_toml(fitted)
    errs, starts = [], []
    for t_fit, t_plant, t_start in zip(got.tubes, plant.tubes, KHADEM.tubes, strict=True):
        for key in ("young_modulus_pa", "shear_modulus_pa"):
            errs.append(abs(getattr(t_fit, key) / getattr(t_plant, key) - 1))
            starts.append(abs(getattr(t_start, key) / getattr(t_plant, key) - 1))
    # within a few % each (measured: at most 7.3 %, tube 3's G, the least seen), and closer
    # than the design's values on the whole (measured with these 7 shapes: 2.8 % against 5.0 %
    # on average; 25 configurations give 18 shapes and 1.1-1.9 %, README)
    assert max(errs) < 0.09, errs
    assert np.mean(errs) < 0.7 * np.mean(starts), (errs, starts)


def test_collect_through_the_system_equals_the_in_process_rig_and_the_fit_improves(
        tmp_path: Path):
    """`ctr calibrate collect` through the services in lockstep (the controller's poses task,
    both camera services, the shape collector): the shapes it writes are those of the in-process
    rig at the same configurations (the plant, cameras and noise seeds are the deploy's), the
    same configurations are skipped, and the fit of those shapes makes the model's tips closer
    to the measured ones."""
    from tests.test_system import _deploy

    # T = 0.1 s and the driver's full speed: fewer lockstep ticks between the poses
    deploy, _ = _deploy(tmp_path, cameras=True, control_period_s=0.1,
                        controller__max_speed_beta_m_s=0.05,
                        controller__max_speed_alpha_rad_s=3.0)
    system, local = tmp_path / "system.json", tmp_path / "local.json"
    p = _ctr("calibrate", "collect", "--deploy", str(deploy), "--configs", "6", "--run-dir",
             str(tmp_path / "collect"), "--out", str(system))
    assert p.returncode == 0, p.stdout + p.stderr
    q = _ctr("calibrate", "collect", "--in-process", "--deploy", str(deploy), "--configs", "6",
             "--out", str(local))
    assert q.returncode == 0, q.stderr
    got, ref = json.loads(system.read_text()), json.loads(local.read_text())
    assert got["format"] == SHAPES_FORMAT and got["source"]["through"] == "system"
    assert len(got["samples"]) >= 3
    assert len(got["samples"]) == len(ref["samples"])
    assert len(got["skipped"]) == len(ref["skipped"]) == 6 - len(ref["samples"])
    res = json.loads((tmp_path / "collect" / "results.json").read_text())
    assert res["completed"] and res["controllers"]["poses"]["limit_violations"] == 0
    for i, s, r in zip(got["source"]["poses"], got["samples"], ref["samples"], strict=True):
        dq = np.array(s["q"]) - np.array(r["q"])
        dq[3:] = (dq[3:] + math.pi) % (2 * math.pi) - math.pi  # the same angle, turned round
        assert np.abs(dq).max() < 1e-6, (i, dq)
        a, b = np.array(s["backbone_m"]), np.array(r["backbone_m"])
        # the same robot seen by the same cameras; only the sensor noise differs
        assert np.linalg.norm(a[-1] - b[-1]) < 5e-5
        assert len(a) > 20 and abs(len(a) - len(b)) <= 3
    fitted, report = tmp_path / "fitted.toml", tmp_path / "report.json"
    p = _ctr("calibrate", "model", str(system), "--out", str(fitted), "--report", str(report))
    assert p.returncode == 0, p.stderr
    rep = json.loads(report.read_text())
    before, after = rep["before"]["max_tip_error_mm"], rep["after"]["max_tip_error_mm"]
    print(f"through the system: {len(got['samples'])} shapes; max tip error {before:.2f} mm "
          f"with the design's moduli, {after:.2f} mm fitted")
    assert after < 0.7 * before


def test_a_realtime_collection_takes_each_shape_while_its_pose_is_held(tmp_path: Path):
    """Realtime, cameras at 2 fps (a frame every 0.5 s) and poses held 0.3 s: a camera whose
    first frame after an announcement comes after the hold has ended drops that pose (the robot
    is then on its way to the next), so every shape written is the robot at its pose: its tip
    within 1 mm of the in-process rig's shape at the same configuration. The controller is
    also stalled once for 0.15 s (SIGSTOP) with no deadline miss allowed: the run is degraded,
    and the collection says so (exit 3, ``run_degraded``) while keeping its shapes."""
    import os
    import signal
    import time

    from tests.test_supervision import _started
    from tests.test_system import _deploy

    deploy, _ = _deploy(tmp_path, cameras=True, control_period_s=0.05, cameras__fps=2.0,
                        poses__hold_s=0.3, poses__settle_s=0.2,
                        controller__max_speed_beta_m_s=0.05,
                        controller__max_speed_alpha_rad_s=3.0,
                        run__max_deadline_miss_fraction=0.0,
                        motor_driver__watchdog_s=0.5)  # the stall must not trip it
    system, local = tmp_path / "system.json", tmp_path / "local.json"
    run_dir = tmp_path / "collect"
    collect = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "calibrate", "collect", "--deploy", str(deploy),
         "--configs", "16", "--mode", "realtime", "--run-dir", str(run_dir), "--out",
         str(system)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _started(run_dir)
        time.sleep(3.0)
        controller = json.loads((run_dir / "pids.json").read_text())["controller"]
        os.kill(controller, signal.SIGSTOP)
        time.sleep(0.15)
        os.kill(controller, signal.SIGCONT)
        out, err = collect.communicate(timeout=300)
    finally:
        if collect.poll() is None:
            collect.kill()
    q = _ctr("calibrate", "collect", "--in-process", "--deploy", str(deploy), "--configs", "16",
             "--out", str(local))
    assert q.returncode == 0, q.stderr
    got, ref = json.loads(system.read_text()), json.loads(local.read_text())
    late = sum((run_dir / "logs" / f"camera{i}.log").read_text().count(
        "no frame while it was held") for i in (0, 1))
    print(f"realtime collection: {len(got['samples'])} of 16 shapes kept "
          f"(in process: {len(ref['samples'])}); {late} camera-poses without a frame in the "
          f"hold; exit {collect.returncode}")
    assert collect.returncode == 3, out + err
    assert "deadline misses" in got["source"]["run_degraded"], got["source"]
    assert "run_failed" not in got["source"] and "was degraded" in err
    assert got["samples"], got["skipped"]
    ref_q = np.array([r["q"] for r in ref["samples"]])
    errs = []
    for s in got["samples"]:
        dq = ref_q - np.array(s["q"])
        dq[:, 3:] = (dq[:, 3:] + math.pi) % (2 * math.pi) - math.pi
        j = int(np.argmin(np.abs(dq).max(axis=1)))
        assert np.abs(dq[j]).max() < 2e-3, "a kept pose the in-process rig does not have"
        errs.append(np.linalg.norm(np.array(s["backbone_m"][-1])
                                   - np.array(ref["samples"][j]["backbone_m"][-1])))
    print(f"kept shapes' tips off the in-process rig's by at most {1e3 * max(errs):.3f} mm")
    assert max(errs) < 1e-3


def test_a_plant_that_cannot_follow_ends_the_collection_and_keeps_its_shapes(tmp_path: Path):
    """Unguarded (``[controller] min_margin = 0``), a 3 N/m spring pulls the simulated robot
    across a fold on the way to the third pose, onto a branch with no spring equilibrium: the
    plant stops the run within 1 s of simulated time (exit 1, the plant named), and the shapes
    taken before are written, the run's failure beside them."""
    from ctr_common.model.springs import Spring
    from tests.test_system import _deploy

    spring = Spring(anchor_m=(0.05, 0.0, 0.16), stiffness_n_per_m=3.0)
    deploy, _ = _deploy(tmp_path, cameras=True, plant__springs=(spring,),
                        controller__min_margin=0.0)
    out, run_dir = tmp_path / "shapes.json", tmp_path / "collect"
    p = _ctr("calibrate", "collect", "--deploy", str(deploy), "--configs", "6", "--run-dir",
             str(run_dir), "--out", str(out))
    assert p.returncode == 1, p.stdout + p.stderr
    assert "service plant died" in p.stderr and "cannot follow its joints" in p.stderr
    doc = json.loads(out.read_text())
    assert doc["source"]["run_failed"] and 1 <= len(doc["samples"]) < 6
    assert all(np.linalg.norm(s["force_n"]) > 0.01 for s in doc["samples"])  # the spring's
    assert any("never announced" in why for why in doc["skipped"])
    res = json.loads((run_dir / "results.json").read_text())
    assert res["exit"] == 1 and "plant" in res["stopped_by"]
    assert res["controllers"]["poses"]["limit_violations"] == 0
    log = (run_dir / "logs" / "plant.log").read_text()
    fails = [ln for ln in log.splitlines() if "plant fault" in ln]
    assert 1 <= len(fails) <= 25  # stopped after 1 s of simulated time (20 ticks), not later


def test_the_pose_guard_keeps_the_robot_off_the_fold_the_spring_would_pull_it_across(
        tmp_path: Path):
    """The same spring and poses with the shipped guard (``min_margin`` 0.1): the nominal
    model, walked along the schedule with the known spring, finds the margin falling below
    the floor on the way to poses 2 and 4, so the robot never goes there. The run completes
    (exit 0), the plant never fails, and the two poses are listed as not visited, with the
    margin the model predicted."""
    from ctr_common.model.springs import Spring
    from tests.test_system import _deploy

    spring = Spring(anchor_m=(0.05, 0.0, 0.16), stiffness_n_per_m=3.0)
    deploy, _ = _deploy(tmp_path, cameras=True, plant__springs=(spring,))
    out, run_dir = tmp_path / "shapes.json", tmp_path / "collect"
    p = _ctr("calibrate", "collect", "--deploy", str(deploy), "--configs", "6", "--run-dir",
             str(run_dir), "--out", str(out))
    assert p.returncode == 0, p.stdout + p.stderr
    doc = json.loads(out.read_text())
    guarded = [why for why in doc["skipped"] if "not visited" in why]
    print(f"guarded collection: {len(doc['samples'])} shapes; {guarded}")
    assert [why.split(":")[0] for why in guarded] == ["pose 2", "pose 4"], doc["skipped"]
    assert all("stability margin falls to 0.0" in why for why in guarded)
    assert doc["samples"] and "run_failed" not in doc["source"]
    res = json.loads((run_dir / "results.json").read_text())
    assert res["completed"] and res["controllers"]["poses"]["limit_violations"] == 0
    assert "plant fault" not in (run_dir / "logs" / "plant.log").read_text()
    ctl = (run_dir / "logs" / "controller.log").read_text()
    assert "pose 2 skipped: the model's stability margin" in ctl
