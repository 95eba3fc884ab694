"""A wall-clock jump in the middle of a realtime run, as an NTP step or an operator's ``date -s``
makes it: every process of the run sees ``time.time()`` leap by an hour, forward or back, at
the same moment, while the monotonic clock runs on.

The jump is real for the processes: tests/native/wall_clock_offset.c, compiled here with gcc,
is preloaded into the launcher, which every service inherits, and moves CLOCK_REALTIME (and
gettimeofday, time) by the offset the test writes into its file; CLOCK_MONOTONIC, sleeps and
timed waits are left alone, as when the kernel's clock is stepped. Changing the machine's own
clock would disturb everything else on it.

What must hold: nothing the system decides depends on the wall clock (deadlines, freshness,
the cameras' shutters and capture times, the set-point rule), so the run goes on as if nothing
happened: every step, no FAULT, no deadline counted missed for the jump, the tip on the circle.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.test_supervision import _started
from tests.test_system import _deploy, _finish, _no_process_left

SHIM = Path(__file__).parent / "native" / "wall_clock_offset.c"


@pytest.fixture(scope="module")
def wall_clock_shim(tmp_path_factory) -> Path:
    """The shim, compiled (the test skips, saying why, where there is no C compiler)."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (gcc) to build the wall-clock shim")
    so = tmp_path_factory.mktemp("shim") / "wall_clock_offset.so"
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(so), str(SHIM), "-ldl"],
                   check=True, capture_output=True)
    return so


@pytest.mark.parametrize("jump_s", [3600.0, -3600.0])
def test_a_wall_clock_jump_mid_run_changes_nothing_the_loop_decides(tmp_path, jump_s,
                                                                   wall_clock_shim):
    deploy, _ = _deploy(tmp_path, cameras=True, duration_s=8.0)
    run_dir = tmp_path / f"jump{jump_s:+.0f}"
    offset = tmp_path / "wall-offset"
    offset.write_text("0\n")
    env = {**os.environ, "LD_PRELOAD": str(wall_clock_shim),
           "CTR_WALL_OFFSET_FILE": str(offset)}
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "launch", str(deploy),
                             "--run-dir", str(run_dir), "--quiet", "--mode", "realtime"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        _started(run_dir)
        time.sleep(3.0)
        offset.write_text(f"{jump_s:+.0f}\n")
        t_jump = time.monotonic()
        rc, out, err = _finish(proc, timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    res = json.loads((run_dir / "results.json").read_text())
    r = res["controllers"]["reshaping"]
    print(f"jump {jump_s:+.0f} s: exit {rc}, {res['steps_run']} of {res['steps_planned']} "
          f"steps, {res['deadline_misses']} misses, pauses {res['pause_reasons']}, "
          f"RMSE {r['rmse_mm']:.3f} mm, driver faults {res['driver_fault_list']}")
    assert time.monotonic() - t_jump > 3.0  # the run went on well past the jump
    assert rc == 0, out + err
    assert res["completed"] and res["steps_run"] == res["steps_planned"] == 160
    assert res["driver_faults"] == 0, res["driver_fault_list"]
    # a few camera-gap holds happen in any realtime run; the jump must not add a second's worth
    assert res["deadline_misses"] <= 10, res["pause_reasons"]
    assert r["limit_violations"] == 0
    # steering, not standing still: the 20 mm circle is tracked to a few mm
    assert r["rmse_mm"] < 4.0
    log = np.load(run_dir / "run_log.npz")
    assert log["t"][-1] > 7.5
    _no_process_left(run_dir)
