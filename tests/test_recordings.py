"""Recordings on disk: merging the parts of a run, repairing killed parts, headless screenshots."""

from __future__ import annotations

import argparse
import logging
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest
from rerun.chunk import RrdReader

import ctr_common.runtime.recordings as recordings
from ctr_common.runtime.recordings import (
    merge_recordings,
    recording_ids,
    screenshot,
    vulkan_available,
)
from ctr_common.runtime.telemetry import (
    ENTITY,
    RunRecorder,
    read_entities,
    read_timelines,
    tube_entity,
)

RID = "test-run-0001"
SCENE_TICKS = 12
INSTALL_HINT = (
    "the headless Rerun viewer needs a Vulkan driver: install the Vulkan loader and Mesa's "
    "software driver with `apt-get install -y libvulkan1 mesa-vulkan-drivers` "
    "(or run .ci/install-system-deps)"
)
_TUBE_RGB = ((220, 70, 60), (60, 160, 220), (240, 200, 50))


@pytest.fixture(autouse=True)
def no_leftover_processes():
    """Every process a test starts (rerun CLI, viewer, writer) is gone when it ends."""
    yield
    me = psutil.Process()
    left = [p for p in me.children(recursive=True) if p.is_running()]
    left = [p for p in left if p.status() != psutil.STATUS_ZOMBIE]
    for p in left:  # do not leak into the next test, but still fail this one
        p.kill()
    assert not left, f"processes left running: {[(p.pid, p.name()) for p in left]}"


def _require_vulkan() -> None:
    if not vulkan_available():
        pytest.fail(f"no Vulkan loader/driver found: {INSTALL_HINT}")


def _backbones(k: int) -> list[np.ndarray]:
    s = np.linspace(0.0, 1.0, 40)[:, None]
    bend = 0.002 * k
    return [
        np.hstack([bend * s**2 * (4 - i), 0.004 * i * s, (0.05 + 0.03 * (3 - i)) * s])
        for i in (1, 2, 3)
    ]


def write_scene(path: Path, recording_id: str = RID) -> Path:
    """Part written by 'the plant': tips, backbones, ellipsoid, path, and the blueprint."""
    t = np.linspace(0.0, 2 * np.pi, 60)
    circle = np.c_[0.01 * np.cos(t), 0.01 * np.sin(t), np.full_like(t, 0.1)]
    with RunRecorder(path, recording_id, tube_radii_m=(0.0006, 0.0009, 0.0012)) as rec:
        rec.log_static_path(circle)
        for k in range(SCENE_TICKS):
            bbs = _backbones(k)
            rec.log_step(k, 0.05 * k, tip_true=bbs[0][-1], tip_desired=circle[k],
                         backbones=bbs, mu=np.diag([1.0, 2.0, 4.0]))
    return path


def write_scalars(path: Path, recording_id: str = RID, ticks: int = 30) -> Path:
    """Part written by 'the controller': scalars and joints only, no blueprint."""
    with RunRecorder(path, recording_id, send_blueprint=False) as rec:
        for k in range(ticks):
            rec.log_step(k, 0.05 * k, scalars={"margin": 0.9 - 0.01 * k, "step_ms": 2.0},
                         joints=np.zeros(6), events=[("INFO", f"step {k}")] if k == 3 else ())
    return path


_KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    from ctr_common.runtime.telemetry import RunRecorder
    rec = RunRecorder(sys.argv[1], sys.argv[2], send_blueprint=False)
    k = 0
    while True:
        rec.log_step(k, 0.01 * k, scalars={"tip_error_mm": 0.5, "cost": 1.0 + k})
        if k == 40:
            rec.flush(timeout_s=10.0)
            print("flushed", flush=True)
        k += 1
        time.sleep(0.002)
    """
)


def write_killed_part(path: Path, recording_id: str = RID) -> Path:
    """A part whose writer is SIGKILLed while logging (no footer, maybe half a message)."""
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path), recording_id],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.strip() == "flushed", f"writer failed: {line!r}"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    return path


# ------------------------------------------------------------------------------ merging


def test_merge_joins_the_entities_of_both_parts(tmp_path):
    a = write_scene(tmp_path / "plant.rrd")
    b = write_scalars(tmp_path / "controller.rrd")
    out = merge_recordings([a, b], tmp_path / "run.rrd")

    assert out == tmp_path / "run.rrd"
    ents = read_entities(out, static=False)
    for e in (ENTITY["tip_true"], ENTITY["tip_desired"], ENTITY["ume"], tube_entity(3)):
        assert ents.get(e) == SCENE_TICKS, e
    for e in (ENTITY["margin"], ENTITY["step_ms"], "plots/joints/beta_1"):
        assert ents.get(e) == 30, e
    assert ents.get(ENTITY["events"]) == 1
    assert ENTITY["desired_path"] in read_entities(out, static=True)
    assert {"tick", "sim_time"} <= read_timelines(out)[ENTITY["margin"]]
    assert recording_ids(out) == {RID}
    assert RrdReader(out).blueprints(), "the blueprint of the first part is kept"


def test_merge_repairs_a_part_whose_writer_was_killed(tmp_path):
    killed = write_killed_part(tmp_path / "killed.rrd")
    b = write_scalars(tmp_path / "controller.rrd")
    with pytest.warns(Warning, match="footer"):
        RrdReader(killed)  # no footer: the writer never closed it

    out = merge_recordings([killed, b], tmp_path / "run.rrd")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the merged file has its footer again
        ents = read_entities(out, static=False)
    assert ents.get(ENTITY["tip_error_mm"], 0) >= 41  # everything flushed before the kill
    assert ents.get(ENTITY["cost"], 0) >= 41
    assert ents.get(ENTITY["margin"]) == 30
    assert recording_ids(out) == {RID}


def test_merge_repairs_a_part_cut_inside_a_message(tmp_path):
    a = write_scene(tmp_path / "plant.rrd")
    full = write_scalars(tmp_path / "full.rrd", ticks=400)
    full_ents = read_entities(full, static=False)
    cut = tmp_path / "cut.rrd"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with warnings.catch_warnings(), pytest.raises(RuntimeError):
        warnings.simplefilter("ignore")  # "no footer"
        read_entities(cut)  # not readable as it is

    out = merge_recordings([a, cut], tmp_path / "run.rrd")
    ents = read_entities(out, static=False)
    assert ents.get(tube_entity(1)) == SCENE_TICKS
    kept = [e for e in full_ents if ents.get(e) == full_ents[e]]
    assert 0 < len(kept) < len(full_ents), "the complete messages before the cut are kept"


def test_merge_skips_empty_missing_and_garbage_parts_with_a_warning(tmp_path, caplog):
    a = write_scene(tmp_path / "plant.rrd")
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(np.random.default_rng(0).bytes(2000))
    missing = tmp_path / "missing.rrd"

    with caplog.at_level(logging.WARNING, logger="ctr_common.runtime.recordings"):
        out = merge_recordings([empty, a, garbage, missing], tmp_path / "run.rrd")
    assert read_entities(out, static=False).get(ENTITY["tip_true"]) == SCENE_TICKS
    text = caplog.text
    for p in (empty, garbage, missing):
        assert f"part {p} skipped" in text, text


def test_merge_with_nothing_readable_fails_naming_the_files(tmp_path):
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"not a rerun file at all" * 50)
    with pytest.raises(RuntimeError, match=r"garbage\.rrd") as exc:
        merge_recordings([empty, garbage], tmp_path / "run.rrd")
    assert "RRF2" in str(exc.value), "the CLI's stderr is quoted"
    assert not (tmp_path / "run.rrd").exists()
    assert not list(tmp_path.glob(".*tmp")), "no temporary file left behind"
    with pytest.raises(RuntimeError, match=r"empty\.rrd"):
        merge_recordings([empty], tmp_path / "run.rrd")
    with pytest.raises(ValueError):
        merge_recordings([], tmp_path / "run.rrd")


def test_merge_may_write_over_one_of_its_parts(tmp_path):
    run = write_scene(tmp_path / "run.rrd")
    b = write_scalars(tmp_path / "late.rrd")
    merge_recordings([run, b], run)
    ents = read_entities(run, static=False)
    assert ents.get(ENTITY["tip_true"]) == SCENE_TICKS and ents.get(ENTITY["margin"]) == 30


def test_missing_cli_is_a_clear_error(tmp_path, monkeypatch):
    a = write_scene(tmp_path / "plant.rrd")
    monkeypatch.setattr(recordings, "rerun_executable", lambda: None)
    with pytest.raises(RuntimeError, match="pip install"):
        merge_recordings([a], tmp_path / "run.rrd")


# ------------------------------------------------------------------------------ screenshots


def _assert_rendered_scene(png: Path, width: int, height: int) -> None:
    img = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert img is not None, f"{png} is not a readable PNG"
    assert img.shape == (height, width, 3)
    colours = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colours) > 200, f"only {len(colours)} distinct colours: blank?"
    assert float(img.std()) > 10.0
    # the backbones are drawn in the 3D view: long runs of the tubes' colours (the plots'
    # legends and flat joint lines in the same colours give only ~100 pixels each)
    rgb = img[:, :, ::-1].astype(int)
    drawn = []
    for c in _TUBE_RGB:
        ys = np.nonzero(np.abs(rgb - np.array(c)).max(axis=2) < 30)[0]
        span = float(np.percentile(ys, 99) - np.percentile(ys, 1)) if ys.size else 0.0
        drawn.append(ys.size > 300 and span > 0.2 * height)
    assert sum(drawn) >= 2, f"tubes not visible in the 3D view (per tube: {drawn})"


def test_screenshot_of_a_3d_scene_is_not_blank(tmp_path):
    _require_vulkan()
    rrd = merge_recordings([write_scene(tmp_path / "plant.rrd"),
                            write_scalars(tmp_path / "controller.rrd")], tmp_path / "run.rrd")
    out = screenshot(rrd, tmp_path / "shots" / "run.png", width=960, height=540)
    assert out == tmp_path / "shots" / "run.png"
    _assert_rendered_scene(out, 960, 540)


def test_screenshot_without_a_vulkan_driver_says_what_to_install(tmp_path, monkeypatch):
    rrd = write_scene(tmp_path / "run.rrd")
    monkeypatch.setenv("VK_ICD_FILENAMES", str(tmp_path / "no_such_icd.json"))
    monkeypatch.delenv("VK_DRIVER_FILES", raising=False)
    with pytest.raises(RuntimeError, match="libvulkan1 mesa-vulkan-drivers"):
        screenshot(rrd, tmp_path / "x.png")  # found before starting the viewer
    # and when the cheap check passes but the viewer finds no adapter
    monkeypatch.setattr(recordings, "vulkan_available", lambda: True)
    with pytest.raises(RuntimeError, match="libvulkan1 mesa-vulkan-drivers") as exc:
        screenshot(rrd, tmp_path / "x.png", timeout_s=60)
    assert "exited with status" in str(exc.value)
    assert not (tmp_path / "x.png").exists()


def test_screenshot_timeout_stops_the_viewer(tmp_path):
    _require_vulkan()
    rrd = write_scene(tmp_path / "run.rrd")
    with pytest.raises(RuntimeError, match="timed out"):
        screenshot(rrd, tmp_path / "x.png", timeout_s=0.3)
    assert not (tmp_path / "x.png").exists()


def test_screenshot_rejects_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError):
        screenshot(tmp_path / "none.rrd", tmp_path / "x.png")
    rrd = write_scalars(tmp_path / "run.rrd", ticks=2)
    with pytest.raises(ValueError, match="width"):
        screenshot(rrd, tmp_path / "x.png", width=0)


# ------------------------------------------------------------------------------ ctr view


def _parse(argv: list[str]) -> argparse.Namespace:
    from services.cli import build_parser

    return build_parser().parse_args(["view", *argv])


def view_command(args: argparse.Namespace) -> int:
    from services.cli import _COMMANDS

    return _COMMANDS["view"][0](args)


def test_view_args():
    args = _parse(["runs/x", "--screenshot", "x.png", "--width", "640", "--height", "480"])
    assert (args.run_dir, args.screenshot, args.width, args.height) == (
        "runs/x", "x.png", 640, 480)
    args = _parse(["runs/x"])
    assert args.screenshot is None and (args.width, args.height) == (1600, 900)


def test_view_merges_the_parts_then_renders_to_png(tmp_path, capsys):
    _require_vulkan()
    run = tmp_path / "run-1"
    write_scene(run / "plant.rrd")
    write_scalars(run / "controller.rrd")
    png = tmp_path / "view.png"
    rc = view_command(_parse([str(run), "--screenshot", str(png), "--width", "800",
                              "--height", "450"]))
    assert rc == 0
    assert capsys.readouterr().out.strip() == str(png)
    ents = read_entities(run / "run.rrd", static=False)
    assert ENTITY["tip_true"] in ents and ENTITY["margin"] in ents
    _assert_rendered_scene(png, 800, 450)


def test_view_bad_run_dir_is_a_value_error(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="does not exist"):
        view_command(_parse([str(tmp_path / "nope"), "--screenshot", "x.png"]))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no run\.rrd"):
        view_command(_parse([str(tmp_path / "empty")]))
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a Rerun recording"):
        view_command(_parse([str(tmp_path / "notes.txt")]))
    study = tmp_path / "study"
    write_scalars(study / "jacobian.rrd", recording_id="s-jacobian", ticks=2)
    write_scalars(study / "reshaping.rrd", recording_id="s-reshaping", ticks=2)
    with pytest.raises(ValueError, match="2 different runs"):
        view_command(_parse([str(study), "--screenshot", str(tmp_path / "x.png")]))
    assert not (study / "run.rrd").exists()
    if sys.platform == "linux":  # the interactive viewer needs a display
        for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
            monkeypatch.delenv(var, raising=False)
        with pytest.raises(ValueError, match="--screenshot"):
            view_command(_parse([str(study / "jacobian.rrd")]))
