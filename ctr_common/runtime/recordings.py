"""Rerun recordings of a run on disk: merge the per-process parts, look at them headless.

Merging
-------
Every process of a run saves its own ``.rrd`` with the run's ``recording_id``
(:class:`ctr_common.runtime.telemetry.RunRecorder`); :func:`merge_recordings` joins them into one
file with the ``rerun rrd merge`` command of the installed rerun-sdk. The same command repairs a
part whose process was killed (SIGKILL leaves no footer, maybe half a message at the end): its
complete messages are kept. A missing, empty or unreadable part is skipped with a logged
warning; the merge fails (RuntimeError) only when nothing readable is left or the command
itself fails.

Screenshots
-----------
:func:`screenshot` starts the viewer of the installed rerun-sdk headless (``rerun --headless``,
no window, no display needed) on a private port bound to 127.0.0.1, waits until the file is
loaded, puts the time cursor at the end of the ``tick`` timeline (else the recording's active
one), and saves a PNG of the whole viewer through :class:`rerun.experimental.ViewerClient`.
The viewer needs a Vulkan driver; on a machine without a GPU that is Mesa's software driver
lavapipe (Debian/Ubuntu: ``apt-get install libvulkan1 mesa-vulkan-drivers``, or
``.ci/install-system-deps``). :func:`headless_env` gives the environment used.

``ctr view RUN_DIR [--screenshot PNG]`` (services/cli.py) uses :func:`run_recording` and
:func:`screenshot`.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import importlib.util
import logging
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "VULKAN_HINT",
    "headless_env",
    "lavapipe_icd",
    "merge_recordings",
    "recording_ids",
    "rerun_executable",
    "run_recording",
    "screenshot",
    "vulkan_available",
]

_log = logging.getLogger(__name__)

VULKAN_HINT = (
    "the Rerun viewer needs a Vulkan driver; without a GPU install Mesa's software driver "
    "(lavapipe): `apt-get install -y libvulkan1 mesa-vulkan-drivers` (Debian/Ubuntu; the "
    "repository's .ci/install-system-deps does it)"
)
"""What to install when the headless viewer finds no graphics adapter."""

_ICD_DIRS = (
    "/usr/share/vulkan/icd.d",
    "/usr/local/share/vulkan/icd.d",
    "/etc/vulkan/icd.d",
)
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_MERGE_TIMEOUT_S = 120.0
_STOP_WAIT_S = 5.0
_RUN_FILE = "run.rrd"
_MAX_SHOTS = 6


# ------------------------------------------------------------------------------ the rerun CLI


def rerun_executable() -> str | None:
    """The ``rerun`` CLI/viewer of the installed rerun-sdk, or None.

    In order: the native binary inside the ``rerun_cli`` package (what the venv's ``rerun``
    script starts; calling it directly saves a Python process and lets signals reach the
    viewer itself), the ``rerun`` script next to ``sys.executable``, ``rerun`` on PATH.
    """
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            native = Path(loc) / ("rerun.exe" if os.name == "nt" else "rerun")
            if native.is_file() and os.access(native, os.X_OK):
                return str(native)
    beside = Path(sys.executable).with_name("rerun")
    if beside.is_file():
        return str(beside)
    return shutil.which("rerun")


def _require_executable() -> str:
    exe = rerun_executable()
    if exe is None:
        raise RuntimeError(
            "the `rerun` CLI was not found (neither in the rerun_cli package, next to "
            f"{sys.executable}, nor on PATH): pip install 'rerun-sdk>=0.41,<0.42'"
        )
    return exe


def _clean(text: str) -> str:
    return _ANSI.sub("", text)


_BACKTRACE = re.compile(r"^(\s+\d+: |\s+at |stack backtrace:|note: run with `RUST_BACKTRACE)")


def _tail(text: str, n: int = 25) -> str:
    """Last ``n`` non-empty lines of a CLI's stderr, without colours and backtrace frames."""
    lines = [ln for ln in _clean(text).splitlines() if ln.strip() and not _BACKTRACE.match(ln)]
    return "\n".join(lines[-n:])


def _kill_group(proc: subprocess.Popen[Any], sig: int) -> None:
    """Send ``sig`` to the process group ``proc`` leads (started with a new session)."""
    try:
        if os.name == "posix":
            os.killpg(proc.pid, sig)
        elif sig == getattr(signal, "SIGKILL", None):
            proc.kill()
        else:
            proc.terminate()
    except (ProcessLookupError, PermissionError):
        pass


def _stop(proc: subprocess.Popen[Any]) -> None:
    """Stop ``proc`` and everything in its process group: TERM, then KILL; always reaped."""
    _kill_group(proc, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=_STOP_WAIT_S)
    # leader gone or not: take down anything left in the group, then reap the leader
    _kill_group(proc, getattr(signal, "SIGKILL", signal.SIGTERM))
    try:
        proc.wait(timeout=_STOP_WAIT_S)
    except subprocess.TimeoutExpired:
        _log.error("recordings: rerun process %d did not exit after SIGKILL", proc.pid)


def _run_cli(args: Sequence[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run the rerun CLI with ``args`` in its own process group; killed at ``timeout_s``."""
    cmd = [_require_executable(), *args]
    env = dict(os.environ, NO_COLOR="1", RERUN_APP_ONLY="true")
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        errors="replace",
        env=env,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _stop(proc)
        out, err = proc.communicate()
        raise RuntimeError(
            f"`rerun {' '.join(args[:2])}` timed out after {timeout_s:g} s and was killed: "
            f"{' '.join(cmd)}\n{_tail(err)}"
        ) from None
    except BaseException:
        _stop(proc)
        raise
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


# ------------------------------------------------------------------------------ merging


def recording_ids(path: str | Path) -> set[str] | None:
    """Recording ids (not blueprints) in the ``.rrd`` at ``path``; None when it cannot be read.

    A file without footer (killed writer) is scanned whole; one cut inside a message is not
    readable here (``rerun rrd merge`` still repairs it).
    """
    from rerun.chunk import RrdReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer/manifest" RerunWarning
            return {str(s.recording_id) for s in RrdReader(Path(path)).recordings()}
    except Exception:
        return None


def _count_chunks(path: Path) -> int:
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sum(1 for _ in RrdReader(path).stream())


def merge_recordings(
    parts: Sequence[str | Path], out: str | Path, *, timeout_s: float = _MERGE_TIMEOUT_S
) -> Path:
    """Merge the ``.rrd`` files ``parts`` (one run, written by several processes) into ``out``.

    Runs ``rerun rrd merge --continue-on-error PARTS -o TMP`` and moves TMP onto ``out``
    (written atomically, so ``out`` may be one of the parts). Parts without footer or cut
    mid-message (a process killed with SIGKILL) are repaired: their complete messages are
    kept. A part that is missing, empty or unreadable is skipped and a warning naming it is
    logged (logger ``ctr_common.runtime.recordings``); so is a merge of more than one recording id.

    Raises ValueError when ``parts`` is empty; RuntimeError (naming the files and quoting the
    CLI's stderr) when no part is readable, the CLI fails, is missing, or runs longer than
    ``timeout_s`` seconds (it is killed then). Returns ``out``.
    """
    paths = [Path(p) for p in parts]
    out = Path(out)
    if not paths:
        raise ValueError("merge_recordings: no parts given")
    if not (timeout_s > 0):
        raise ValueError(f"merge_recordings: timeout_s must be > 0, got {timeout_s!r}")

    usable: list[Path] = []
    for p in paths:
        if not p.is_file():
            _log.warning("recordings: part %s skipped: no such file", p)
        elif p.stat().st_size == 0:
            _log.warning("recordings: part %s skipped: empty file", p)
        else:
            usable.append(p)
    if not usable:
        raise RuntimeError(
            "merge_recordings: no readable part among " + ", ".join(str(p) for p in paths)
        )

    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.stem}-", suffix=".rrd.tmp", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        args = ["rrd", "merge", "--continue-on-error", *map(str, usable), "-o", str(tmp)]
        res = _run_cli(args, timeout_s)
        names = ", ".join(str(p) for p in usable)
        if res.returncode != 0:
            raise RuntimeError(
                f"`rerun rrd merge` of {names} failed (exit {res.returncode}):\n"
                f"{_tail(res.stderr)}"
            )
        skipped = _report_cli_errors(res.stderr, usable)
        try:
            n_chunks = _count_chunks(tmp)
        except Exception as e:
            raise RuntimeError(
                f"`rerun rrd merge` of {names} wrote an unreadable {tmp}: {e}\n"
                f"{_tail(res.stderr)}"
            ) from e
        if n_chunks == 0:
            bad = ", ".join(str(p) for p in (skipped or usable))
            raise RuntimeError(
                f"merge_recordings: nothing readable in {bad} (not Rerun recordings, or "
                f"empty):\n{_tail(res.stderr)}"
            )
        ids = recording_ids(tmp) or set()
        if len(ids) > 1:
            _log.warning(
                "recordings: %s holds %d recordings (%s): the parts are not all of one run; "
                "readers such as telemetry.read_entities see only the first",
                out, len(ids), ", ".join(sorted(ids)),
            )
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _report_cli_errors(stderr: str, parts: Sequence[Path]) -> list[Path]:
    """Log the ERROR/WARN lines of ``rerun rrd merge``; return the parts it says it skipped."""
    skipped: list[Path] = []
    for raw in _clean(stderr).splitlines():
        line = raw.strip()
        if not re.search(r"\b(ERROR|WARN)\b", line):
            continue
        msg = re.sub(r"^\S+\s+(ERROR|WARN)\s+", "", line)
        named = [p for p in parts if f'"{p}"' in line or f'\\"{p}\\"' in line]
        for p in named:
            if "skipping" in line and p not in skipped:
                skipped.append(p)
                _log.warning("recordings: part %s skipped: %s", p, msg)
        if not named:
            _log.warning("recordings: merge: %s", msg)
    return skipped


# ------------------------------------------------------------------------------ graphics


def lavapipe_icd() -> Path | None:
    """The Vulkan ICD manifest of Mesa's software driver lavapipe (``lvp_icd*.json``), or None."""
    arch = platform.machine()
    found: list[Path] = []
    for d in _ICD_DIRS:
        found += [Path(f) for f in sorted(glob.glob(os.path.join(d, "lvp_icd*.json")))]
    for f in found:  # prefer this machine's architecture (lvp_icd.x86_64.json)
        if arch and arch in f.name:
            return f
    return found[0] if found else None


def _icd_files() -> list[Path]:
    env = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if env:
        return [Path(f) for f in env.split(os.pathsep) if f and Path(f).is_file()]
    files: list[Path] = []
    for d in _ICD_DIRS:
        files += [Path(f) for f in sorted(glob.glob(os.path.join(d, "*.json")))]
    return files


def vulkan_available() -> bool:
    """True when the Vulkan loader (``libvulkan.so.1``) loads and a driver manifest exists.

    On Linux without a GPU that driver is lavapipe (:func:`lavapipe_icd`); install both with
    ``apt-get install libvulkan1 mesa-vulkan-drivers``. This is a cheap check: it does not
    create a Vulkan instance, so a broken driver is only found by the viewer itself.
    """
    libname = {"win32": "vulkan-1.dll", "darwin": "libvulkan.1.dylib"}.get(
        sys.platform, "libvulkan.so.1"
    )
    try:
        ctypes.CDLL(libname)
    except OSError:
        return False
    return bool(_icd_files()) or sys.platform != "linux"


def _has_gpu_node() -> bool:
    return bool(glob.glob("/dev/dri/renderD*"))


def headless_env(
    base: Mapping[str, str] | None = None, *, runtime_dir: str | None = None
) -> dict[str, str]:
    """Environment for the headless viewer: ``base`` (default ``os.environ``) plus

    * ``WGPU_BACKEND=vulkan`` (unless set): fail clearly instead of trying OpenGL/EGL;
    * ``VK_ICD_FILENAMES=<lvp_icd json>`` when neither it nor ``VK_DRIVER_FILES`` is set, the
      machine has no GPU render node (``/dev/dri/renderD*``) and lavapipe is installed: the
      loader then does not probe hardware drivers that cannot work;
    * ``RUST_LOG=error``: no startup notifications ("software rasterizer detected", ...) drawn
      over the views in the screenshot; errors and panics still reach stderr;
    * ``XDG_RUNTIME_DIR=runtime_dir`` when unset or not a folder (silences Mesa's complaint);
    * ``RERUN_APP_ONLY=true`` as ``rerun.spawn`` sets it (no analytics prompt).
    """
    env = dict(os.environ if base is None else base)
    if sys.platform == "linux":
        env.setdefault("WGPU_BACKEND", "vulkan")
        if not (env.get("VK_ICD_FILENAMES") or env.get("VK_DRIVER_FILES")) and not _has_gpu_node():
            icd = lavapipe_icd()
            if icd is not None:
                env["VK_ICD_FILENAMES"] = str(icd)
        xdg = env.get("XDG_RUNTIME_DIR")
        if runtime_dir is not None and not (xdg and Path(xdg).is_dir()):
            env["XDG_RUNTIME_DIR"] = runtime_dir
    env["RUST_LOG"] = "error"
    env["RERUN_APP_ONLY"] = "true"
    return env


# ------------------------------------------------------------------------------ screenshots


class _PortTakenError(Exception):
    """Another viewer answered on the chosen port (ours handed its file over and exited)."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _viewer_failure(proc: subprocess.Popen[Any], err_path: Path) -> RuntimeError:
    err = _tail(err_path.read_text(errors="replace"))
    text = err.lower()
    gfx = any(
        k in text
        for k in ("render context", "graphics adapter", "adapter", "vulkan", "wgpu", "libvulkan")
    )
    hint = f"\n{VULKAN_HINT}" if gfx else ""
    return RuntimeError(
        f"the headless Rerun viewer exited with status {proc.returncode} before the "
        f"screenshot{hint}\nviewer stderr:\n{err}"
    )


def _cursor_to_end(client: Any, rec: Any) -> None:
    """Pause the time cursor at the end of ``tick`` (else the active timeline) of ``rec``."""
    import numpy as np

    timelines = {t.name: t for t in rec.timelines if t.end is not None}
    name = "tick" if "tick" in timelines else rec.current_timeline
    tl = timelines.get(name) if name else None
    if tl is None:
        return
    if tl.time_type == "sequence":
        client.set_time(tl.name, sequence=int(tl.end), play_state="paused", recording=rec.store_id)
    elif tl.time_type == "duration":
        client.set_time(tl.name, duration=np.timedelta64(int(tl.end), "ns"), play_state="paused",
                        recording=rec.store_id)
    elif tl.time_type == "timestamp":
        client.set_time(tl.name, timestamp=np.datetime64(int(tl.end), "ns"),
                        play_state="paused", recording=rec.store_id)


def _drive_viewer(
    proc: subprocess.Popen[Any], port: int, err_path: Path, deadline: float, max_size: int
) -> bytes:
    """Wait for the viewer on ``port`` to load its file, then return a PNG of it."""
    from rerun.experimental import ViewerClient

    url = f"rerun+http://127.0.0.1:{port}/proxy"
    client = None
    last: Exception | None = None
    while client is None:
        if proc.poll() is not None:
            if proc.returncode == 0:
                raise _PortTakenError
            raise _viewer_failure(proc, err_path)
        if time.monotonic() > deadline:
            raise TimeoutError(f"viewer did not answer on {url}: {last}")
        try:
            c = ViewerClient.connect(url)
            c.get_state()
            client = c
        except Exception as e:  # not listening yet
            last = e
            time.sleep(0.1)
    if proc.poll() is not None:  # somebody else's viewer answered
        raise _PortTakenError

    rec = None
    while True:
        st = client.get_state()
        if st.recordings and not st.loading:
            active = [r for r in st.recordings if r.store_id == st.active_recording]
            rec = (active or st.recordings)[0]
            if st.views or time.monotonic() > deadline - 1.0:
                break
        if proc.poll() is not None:
            raise _viewer_failure(proc, err_path)
        if time.monotonic() > deadline:
            raise TimeoutError(f"viewer still loading: {[s.status for s in st.loading]}")
        time.sleep(0.1)
    _cursor_to_end(client, rec)
    # the first frames after loading still move (plot bounds, on-demand chunks): capture until
    # two consecutive screenshots are the same, at most _MAX_SHOTS, while time is left
    png = b""
    for _ in range(_MAX_SHOTS):
        prev, png = png, client.take_screenshot(max_size=max_size)
        if png == prev or time.monotonic() > deadline - 2.0:
            break
        time.sleep(0.05)
    if proc.poll() is not None:  # the answer came from somebody else's viewer
        raise _PortTakenError
    if not png.startswith(b"\x89PNG"):
        raise RuntimeError(f"the viewer returned no PNG ({len(png)} bytes)")
    return png


def screenshot(
    rrd: str | Path,
    out_png: str | Path,
    *,
    width: int = 1600,
    height: int = 900,
    timeout_s: float = 120.0,
) -> Path:
    """Render the recording ``rrd`` in the headless Rerun viewer and save a PNG at ``out_png``.

    The viewer (``rerun --headless --window-size WxH``) gets a free port on 127.0.0.1, loads
    the file with its blueprint, the time cursor is paused at the end of the ``tick`` timeline
    (else of the active timeline), and the whole viewer is captured: a ``width`` x ``height``
    pixel image (the viewer renders at its own pixel density, scaled down to fit). The
    environment is :func:`headless_env`. Every viewer process started is stopped (TERM, then
    KILL, whole process group) before returning, also on error, timeout or interrupt.

    Raises FileNotFoundError when ``rrd`` is missing, ValueError for bad sizes, RuntimeError
    when there is no Vulkan driver (the message says what to install), the viewer fails (its
    stderr is quoted) or it takes longer than ``timeout_s`` seconds in all. Returns ``out_png``.
    """
    rrd = Path(rrd)
    out_png = Path(out_png)
    if not rrd.is_file():
        raise FileNotFoundError(f"no recording at {rrd}")
    for name, v in (("width", width), ("height", height)):
        if not (isinstance(v, int) and 64 <= v <= 8192):
            raise ValueError(f"{name} must be an integer in [64, 8192] pixels, got {v!r}")
    if not (timeout_s > 0):
        raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
    exe = _require_executable()
    if sys.platform == "linux" and not vulkan_available():
        raise RuntimeError(f"no Vulkan loader or driver found: {VULKAN_HINT}")

    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory(prefix="ctr-screenshot-") as tmpdir:
        runtime_dir = Path(tmpdir) / "xdg"
        runtime_dir.mkdir(mode=0o700)
        env = headless_env(runtime_dir=str(runtime_dir))
        err_path = Path(tmpdir) / "viewer.stderr"
        for _attempt in range(3):
            port = _free_port()
            cmd = [
                exe, "--headless", "--window-size", f"{width}x{height}",
                "--port", str(port), "--bind", "127.0.0.1", "--hide-welcome-screen",
                str(rrd.resolve()),
            ]
            with open(err_path, "wb") as err_file:
                proc = subprocess.Popen(
                    cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err_file,
                    env=env, start_new_session=True, cwd=tmpdir,
                )
            timed_out = threading.Event()

            def _watchdog(proc: subprocess.Popen[Any] = proc,
                          timed_out: threading.Event = timed_out) -> None:
                timed_out.set()  # a blocked viewer call fails once the viewer is gone
                _kill_group(proc, getattr(signal, "SIGKILL", signal.SIGTERM))

            timer = threading.Timer(max(0.0, deadline - time.monotonic()), _watchdog)
            timer.daemon = True
            timer.start()
            try:
                png = _drive_viewer(proc, port, err_path, deadline, max(width, height))
            except _PortTakenError:
                continue
            except Exception as e:
                if timed_out.is_set() or isinstance(e, TimeoutError):
                    raise RuntimeError(
                        f"screenshot of {rrd} timed out after {timeout_s:g} s ({e}); viewer "
                        f"stderr:\n{_tail(err_path.read_text(errors='replace'))}"
                    ) from e
                if isinstance(e, RuntimeError):
                    raise
                raise RuntimeError(
                    f"screenshot of {rrd} failed: {type(e).__name__}: {e}; viewer stderr:\n"
                    f"{_tail(err_path.read_text(errors='replace'))}"
                ) from e
            finally:
                timer.cancel()
                _stop(proc)
            out_png.parent.mkdir(parents=True, exist_ok=True)
            out_png.write_bytes(png)
            return out_png
    raise RuntimeError("screenshot: every port tried was taken by another Rerun viewer")


# ------------------------------------------------------------------------------ ctr view


def run_recording(run: str | Path) -> Path:
    """The recording to show for ``run``: an ``.rrd`` file, or a run folder's ``run.rrd``.

    A folder without ``run.rrd`` but with ``*.rrd`` parts of one run (one recording id) gets
    them merged into ``run.rrd`` first. Raises ValueError (with what was found) otherwise.
    """
    p = Path(run)
    if p.is_file():
        if p.suffix != ".rrd":
            raise ValueError(f"{p} is not a Rerun recording (.rrd) nor a run folder")
        return p
    if not p.exists():
        raise ValueError(f"run folder {p} does not exist")
    if not p.is_dir():
        raise ValueError(f"{p} is not a run folder")
    target = p / _RUN_FILE
    if target.is_file():
        return target
    parts = sorted(f for f in p.glob("*.rrd") if f.is_file() and f.name != _RUN_FILE)
    if not parts:
        subs = sorted(str(f.parent) for f in p.glob(f"*/{_RUN_FILE}"))
        more = f"; run folders inside: {', '.join(subs[:5])}" if subs else ""
        raise ValueError(f"no {_RUN_FILE} and no .rrd parts in {p}{more}")
    by_id: dict[str, list[str]] = {}
    for f in parts:
        for rid in recording_ids(f) or ():
            by_id.setdefault(rid, []).append(f.name)
    if len(by_id) > 1:
        listing = "; ".join(f"{rid}: {', '.join(n)}" for rid, n in sorted(by_id.items()))
        raise ValueError(
            f"{p} holds recordings of {len(by_id)} different runs ({listing}): "
            f"view one file, e.g. `ctr view {parts[0]}`"
        )
    print(f"merging {len(parts)} part(s) of {p} into {target}", file=sys.stderr)
    try:
        return merge_recordings(parts, target)
    except RuntimeError as e:
        raise ValueError(f"could not merge the parts in {p}: {e}") from e
