"""Rerun telemetry for one run: a recording per process, and reading recordings back.

The entity paths and timelines are :mod:`ctr_common.runtime.telemetry_paths`'s and the default
blueprint :mod:`ctr_common.runtime.telemetry_blueprint`'s; their names are importable from here.

Frames and units
----------------
* The 3D scene (everything under ``world/``) is in **metres**, in the robot base frame (the
  frame the model's backbones and the triangulated tip are expressed in).
* Scalars under ``plots/`` carry their unit in their name where it is not dimensionless:
  ``tip_error_mm`` (mm), ``step_ms`` (ms); ``isotropy`` (sigma_min/sigma_max of J), ``cost``
  (log-det UME cost) and ``margin`` (stability margin) are dimensionless.
* Joints ``q = [beta_1..beta_n, alpha_1..alpha_n]``: ``plots/joints/beta_i`` in m,
  ``plots/joints/alpha_i`` in rad. Tube 1 is the innermost tube.

Timelines
---------
Every step sets ``tick`` (sequence, the control step k) and ``sim_time`` (duration, seconds of
simulated or controller time). Rerun adds its own wall-clock ``log_time`` timeline.

One recording per run
---------------------
Every process of a run creates its own :class:`RunRecorder` with the run's ``recording_id`` and
its own ``.rrd`` file; ``rerun rrd merge a.rrd b.rrd -o run.rrd`` joins them into one recording.
No global recording is used: each recorder owns an explicit :class:`rerun.RecordingStream`.

Rows are sent in columns
------------------------
A control step logs some twenty items, and one ``rr.log`` call each would cost more than the
step itself (docs/benchmarks.md, "Telemetry"). :meth:`RunRecorder.log_step` therefore keeps
each entity's rows and sends them as one column chunk
(``RecordingStream.send_columns``) once the oldest is ``flush_s`` old. Each call sends at
most ``flush_budget_s`` worth of due entities (at least one), so the cost is spread over the
following steps instead of landing in one. :meth:`RunRecorder.flush` and
:meth:`RunRecorder.close` send everything. The file and the viewer hold the same rows as before,
on the same timelines (``tick``, ``sim_time`` and ``log_time``); a live viewer sees them up
to ``flush_s`` late, and a process killed with SIGKILL loses up to ``flush_s`` of rows
(besides the sink's last batch). Rows no later step sends (a process that logs rarely, or has
stopped logging) are sent by the recorder's own thread once they are ``2 flush_s`` old.

The SDK keeps a little memory per chunk sent until the file is closed: the index of the
file's chunks, which it writes as the file's footer. ``flush_s`` is therefore 5 s by default
for a file alone (few, large chunks), and 1 s when a live viewer is attached. Closing a file
frees its index, so the services' recorders also start a new file every ``segment_s``
(:data:`SEGMENT_S_FILE`, 120 s): ``<name>.rrd``, then ``<name>.part1.rrd``, ..., which the
launcher merges with the rest (every ``*.rrd`` of the run folder; an in-process run's single
recording, such as ``ctr study``'s, stays one file). The growth figures behind these
defaults are in docs/benchmarks.md, "Telemetry".

Reading back
------------
:func:`read_entities`, :func:`read_timelines` and :func:`read_text_log` read a saved file with
``rerun.chunk.RrdReader(path).stream()`` (first recording store; the blueprint is a separate
store, ``RrdReader(path).blueprints()``). Entity paths are returned without the leading ``/``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import Any

import numpy as np
import rerun as rr
from rerun.chunk import RrdReader

from ctr_common.runtime.telemetry_blueprint import default_blueprint
from ctr_common.runtime.telemetry_paths import (
    ENTITY,
    TIMELINE_SIM_TIME,
    TIMELINE_TICK,
    joint_entity,
    joint_names,
    scalar_entity,
    tube_entity,
)

__all__ = [
    "DEFAULT_MU_SCALE_M",
    "ENTITY",
    "FLUSH_S_FILE",
    "FLUSH_S_VIEWER",
    "SEGMENT_S_FILE",
    "TIMELINE_SIM_TIME",
    "TIMELINE_TICK",
    "RunRecorder",
    "ellipsoid_from_mu",
    "joint_entity",
    "joint_names",
    "read_entities",
    "read_text_log",
    "read_timelines",
    "scalar_entity",
    "tube_entity",
]

_log = logging.getLogger(__name__)

DEFAULT_MU_SCALE_M = 0.01
"""Default length (m) of the largest half-axis of the drawn manipulability ellipsoid."""

FLUSH_S_FILE = 5.0
"""Default age (s) at which kept rows are sent when recording to a file alone."""
FLUSH_S_VIEWER = 1.0
"""Default age (s) at which kept rows are sent when a live viewer is attached."""
SEGMENT_S_FILE = 120.0
"""How often (s) a recorder writing to a file alone starts a new file: the SDK frees a file's
chunk index when the file is closed."""

_N_TUBES_DEFAULT = 3
_DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"  # where spawn() puts the viewer

_COLOR_TRUE = (40, 180, 60)
_COLOR_MEASURED = (255, 140, 0)
_COLOR_DESIRED = (40, 110, 255)
_COLOR_PATH = (120, 120, 120)
_COLOR_UME = (200, 60, 200, 110)
_TUBE_COLORS = ((220, 70, 60), (60, 160, 220), (240, 200, 50), (150, 90, 200), (90, 200, 140))
_TIP_RADIUS_M = 0.0012
_PATH_RADIUS_M = 0.0003

_SCALAR_STYLE: Mapping[str, tuple[str, tuple[int, int, int]]] = MappingProxyType(
    {
        "tip_error_mm": ("tip error [mm]", (220, 60, 60)),
        "isotropy": ("isotropy index [-]", (40, 110, 255)),
        "cost": ("cost [-]", (150, 90, 200)),
        "margin": ("stability margin [-]", (40, 180, 60)),
        "step_ms": ("step [ms]", (120, 120, 120)),
        "tip_force_n": ("tip force [N]", (200, 120, 40)),
    }
)


def _as_point(value: Any) -> np.ndarray | None:
    """A finite (3,) float array, or None when ``value`` is not one."""
    try:
        p = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        return None
    return p


def _as_polyline(value: Any, min_points: int = 2) -> np.ndarray | None:
    """A finite (N, 3) float array with N >= ``min_points``, or None."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < min_points or not np.all(np.isfinite(a)):
        return None
    return a


def _describe(value: Any) -> str:
    """Short description of bad input for a WARN text: shape and whether it has non-finite."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return f"type {type(value).__name__}"
    bad = "" if np.all(np.isfinite(a)) else ", non-finite values"
    return f"shape {a.shape}{bad}"


def ellipsoid_from_mu(
    mu: np.ndarray, scale_m: float = DEFAULT_MU_SCALE_M
) -> tuple[np.ndarray, np.ndarray]:
    """Half-sizes (m) and orientation quaternion (x, y, z, w) of the ellipsoid of SPD ``mu``.

    ``mu`` (3, 3) is the unified manipulability ellipsoid matrix in the base frame; its
    half-axes are sqrt(eigenvalues) along the eigenvectors. They are scaled so the largest is
    ``scale_m``. The eigenvector matrix is made a proper rotation (det = +1) before conversion.

    Raises ValueError when ``mu`` is not a finite, symmetric positive semi-definite 3x3 matrix
    with a positive largest eigenvalue.
    """
    m = np.asarray(mu, dtype=float)
    if m.shape != (3, 3):
        raise ValueError(f"mu must be 3x3, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("mu has non-finite values")
    if np.linalg.norm(m - m.T) > 1e-6 * np.linalg.norm(m):
        raise ValueError("mu is not symmetric")
    if not (math.isfinite(scale_m) and scale_m > 0.0):
        raise ValueError(f"scale_m must be positive, got {scale_m}")
    w, V = np.linalg.eigh(0.5 * (m + m.T))
    w_max = float(w[-1])
    if w_max <= 0.0 or float(w[0]) < -1e-9 * w_max:
        raise ValueError(f"mu is not positive definite (eigenvalues {w})")
    half = np.sqrt(np.clip(w, 0.0, None) / w_max) * scale_m
    if np.linalg.det(V) < 0.0:
        V[:, 2] = -V[:, 2]
    return half, _quat_xyzw(V)


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of rotation matrix R (Shepperd's method)."""
    tr = float(np.trace(R))
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    qa = np.asarray(q, dtype=float)
    return qa / np.linalg.norm(qa)


@dataclass
class _Rows:
    """The rows of one entity (one archetype) waiting to be sent as a column chunk, each
    ``(tick, sim_time s (0 when the rows are not timed), wall-clock time s, value)``."""

    kind: str  # "scalar", "point", "strip", "ellipsoid", "text", "image" (JPEG), "marker" (2D)
    timed: bool  # every row has a sim_time (rows without one are kept apart)
    since: float  # time.monotonic() of the oldest row
    style: Mapping[str, Any]  # per-entity constants (radius, color) repeated on every row
    rows: list[tuple[int, float, float, Any]] = field(default_factory=list)

    @property
    def ticks(self) -> list[int]:
        return [r[0] for r in self.rows]

    @property
    def values(self) -> list[Any]:
        return [r[3] for r in self.rows]

    def indexes(self) -> list[Any]:
        """The rows' timelines: tick, sim_time (when timed) and Rerun's own log_time."""
        out = [rr.TimeColumn(TIMELINE_TICK, sequence=self.ticks),
               rr.TimeColumn("log_time", timestamp=[r[2] for r in self.rows])]
        if self.timed:
            out.append(rr.TimeColumn(TIMELINE_SIM_TIME, duration=[r[1] for r in self.rows]))
        return out

    def columns(self) -> Any:
        """The archetype's component columns, one entry a row (the style repeated on every
        row, as a row-wise log would have stored it)."""
        style = self.style
        values = self.values
        n = len(values)
        if self.kind == "scalar":
            return rr.Scalars.columns(scalars=np.asarray(values, dtype=float))
        if self.kind == "point":
            return rr.Points3D.columns(positions=np.asarray(values, dtype=float),
                                       radii=np.full(n, style["radius"]),
                                       colors=[style["color"]] * n)
        if self.kind == "strip":
            radius = style["radius"]
            return rr.LineStrips3D.columns(
                strips=values, colors=[style["color"]] * n,
                radii=None if radius is None else np.full(n, radius))
        if self.kind == "ellipsoid":
            centres, halves, quats = (np.asarray(v, dtype=float)
                                      for v in zip(*values, strict=True))
            return rr.Ellipsoids3D.columns(
                centers=centres, half_sizes=halves, quaternions=quats,
                colors=[_COLOR_UME] * n,
                fill_mode=[rr.components.FillMode.TransparentFillMajorWireframe] * n)
        if self.kind == "image":
            return rr.EncodedImage.columns(blob=values, media_type=["image/jpeg"] * n)
        if self.kind == "marker":
            return rr.Points2D.columns(positions=np.asarray(values, dtype=float),
                                       radii=np.full(n, style["radius"]))
        levels, texts = zip(*values, strict=True)
        return rr.TextLog.columns(text=list(texts), level=list(levels))


class RunRecorder:
    """Rerun recording of one run in one process, saved to an ``.rrd`` file.

    Parameters
    ----------
    path:
        Output ``.rrd`` file (overwritten; parent folder created).
    recording_id:
        The run's id, shared by every process of the run so their files merge into one recording.
    application_id:
        Rerun application id (blueprints are per application).
    tube_radii_m:
        Outer radius (OD/2, m) of tube 1..n, used as the line radius of each backbone strip;
        its length also sets the number of joint series in the blueprint (3 when empty).
    spawn_viewer:
        Also spawn a local Rerun viewer (port 9876) and stream to it.
    viewer_url:
        Also stream to a running viewer, e.g. ``"rerun+http://127.0.0.1:9876/proxy"``. An
        unreachable viewer delays the start and :meth:`close` by seconds (logged, not raised;
        docs/benchmarks.md, "Telemetry"); the file is complete either way.
    send_blueprint:
        Send the default blueprint (give False in all but one process of a multi-process run).
    flush_s:
        An entity's rows are sent once the oldest is this old (s, wall clock; > 0). None:
        :data:`FLUSH_S_VIEWER` with a live viewer, else :data:`FLUSH_S_FILE`.
    flush_budget_s:
        Time (s) one :meth:`log_step` may spend sending due entities; it always sends at least
        one when any is due.
    segment_s:
        Start a new file (``<stem>.part<k>.rrd`` beside ``path``) this often (s, > 0), so that
        the SDK's per-file index stays bounded; the files are one recording only once merged
        (the launcher merges every ``*.rrd`` of a run). None: one file. Not with a live
        viewer (whose link is one sink with the file's). The services of a run use
        :data:`SEGMENT_S_FILE`. :attr:`paths` lists the files written.

    Use as a context manager or call :meth:`close`. The methods may be called from any thread;
    the recorder's own lock orders them. Bad items (non-finite or misshaped
    arrays) are skipped and reported as a WARN entry on ``log/events``; the rest of the step is
    still logged.
    """

    def __init__(
        self,
        path: str | Path,
        recording_id: str,
        application_id: str = "ctr",
        *,
        tube_radii_m: Sequence[float] = (),
        spawn_viewer: bool = False,
        viewer_url: str | None = None,
        send_blueprint: bool = True,
        camera_ids: Sequence[str] = (),
        flush_s: float | None = None,
        flush_budget_s: float = 0.001,
        segment_s: float | None = None,
    ) -> None:
        viewer = spawn_viewer or viewer_url is not None
        segment_s = math.inf if segment_s is None else segment_s
        if viewer and math.isfinite(segment_s):
            raise ValueError("segment_s: new files are started only by a recorder without a "
                             "live viewer")
        if not (segment_s > 0.0):
            raise ValueError(f"segment_s must be a positive number of seconds, got {segment_s}")
        self.segment_s = float(segment_s)
        if flush_s is None:
            flush_s = FLUSH_S_VIEWER if viewer else FLUSH_S_FILE
        if not (math.isfinite(flush_s) and flush_s > 0.0):
            raise ValueError(f"flush_s must be a positive number of seconds, got {flush_s}")
        if not (math.isfinite(flush_budget_s) and flush_budget_s >= 0.0):
            raise ValueError(f"flush_budget_s must be >= 0 s, got {flush_budget_s}")
        self.flush_s = float(flush_s)
        self.flush_budget_s = float(flush_budget_s)
        self._rows: dict[tuple[str, bool], _Rows] = {}
        self._cursor: tuple[int, float | None] | None = None  # the step being logged
        self._lock = threading.RLock()
        self.path = Path(path)
        self.paths: list[Path] = [self.path]   # the files written, in order
        self._segment_since = time.monotonic()
        self.recording_id = str(recording_id)
        self.application_id = str(application_id)
        self.tube_radii_m: tuple[float, ...] = tuple(float(r) for r in tube_radii_m)
        self._n_tubes_bp = len(self.tube_radii_m) or _N_TUBES_DEFAULT
        self._camera_ids = tuple(str(c) for c in camera_ids)
        self._send_blueprint = bool(send_blueprint)
        self._closed = False

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if spawn_viewer:
            # the viewer binary ships in the venv; it is not on PATH unless the venv is active
            from ctr_common.runtime.recordings import rerun_executable

            rr.spawn(connect=False, executable_path=rerun_executable(), recording=self.rec)
            sinks.append(rr.GrpcSink(_DEFAULT_GRPC_URL))
        if viewer_url is not None and not (spawn_viewer and viewer_url == _DEFAULT_GRPC_URL):
            sinks.append(rr.GrpcSink(viewer_url))
        blueprint = (default_blueprint(self._n_tubes_bp, camera_ids=self._camera_ids)
                     if send_blueprint else None)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        self._log_styles()
        # rows nobody's log_step sends (a process that logs rarely, or stopped logging) are sent
        # by this thread once they are 2 flush_s old
        self._stop = threading.Event()
        self._sender = threading.Thread(target=self._send_stale, name="telemetry-sender",
                                        daemon=True)
        self._sender.start()

    # -- context manager -------------------------------------------------------------------

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def close(self) -> None:
        """Flush everything to the file (and viewer), write the footer, end. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._send_all()
            self._closed = True
        self._stop.set()
        self._sender.join(timeout=5.0)
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception as e:  # e.g. an unreachable viewer; the file sink is still flushed
            _log.warning("telemetry: flush of %s incomplete: %s", self.path, e)
        finally:
            self.rec.disconnect()

    def flush(self, timeout_s: float = 10.0) -> None:
        """Send every row kept so far and wait up to ``timeout_s`` (s) for the sinks to take
        them (after this a SIGKILL loses nothing logged before)."""
        with self._lock:
            self._check_open()
            self._send_all()
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as e:  # e.g. an unreachable viewer; telemetry never breaks the caller
            _log.warning("telemetry: flush of %s incomplete: %s", self.path, e)

    # -- logging ---------------------------------------------------------------------------

    def log_static_path(self, points_m: np.ndarray) -> None:
        """Log the desired trajectory, (M, 3) points in m in the base frame, as a static strip,
    and (the recorder that sends the blueprint) frame the 3D view on it and the base."""
        with self._lock:
            self._check_open()
            pts = _as_polyline(points_m)
            if pts is None:
                self._warn(f"desired_path skipped: {_describe(points_m)}, "
                           "expected finite (M>=2, 3)")
                return
            self._safe(
                "desired_path",
                lambda: self.rec.log(
                    ENTITY["desired_path"],
                    rr.LineStrips3D([pts], radii=_PATH_RADIUS_M, colors=_COLOR_PATH),
                    static=True,
                ),
            )
            if self._send_blueprint:  # now the scene's extent is known: frame it
                self._safe("blueprint", lambda: self.rec.send_blueprint(default_blueprint(
                    self._n_tubes_bp, camera_ids=self._camera_ids, frame_points_m=pts)))

    def log_camera_frame(self, camera_id: str, tick: int, image_bgr: np.ndarray,
                         marker_px: np.ndarray | None, scale: int = 4,
                         jpeg_quality: int = 75) -> int:
        """A camera frame at ``1/scale`` of its size (``cameras/<id>/image``), JPEG-compressed
        at ``jpeg_quality`` (1-100), on the ``tick`` timeline, with the detected marker
        (pixels of the full frame) if there is one. Returns the bytes recorded.

        Frames are kept and sent in columns like a step's rows, not one chunk per frame: the
        SDK keeps memory per chunk until the file closes (docs/benchmarks.md, "Telemetry")."""
        import cv2  # only the camera services log frames: the others need not load OpenCV

        self._check_open()
        small = cv2.resize(image_bgr, (image_bgr.shape[1] // scale,
                                       image_bgr.shape[0] // scale))
        ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError(f"camera {camera_id}: frame of shape {small.shape} does not "
                             "encode as JPEG")
        with self._lock:
            self._check_open()
            self._cursor = (int(tick), None)
            self._add(f"cameras/{camera_id}/image", "image", jpeg.tobytes())
            if marker_px is not None:
                m = np.asarray(marker_px, dtype=float).reshape(-1)
                if m.shape == (2,) and np.all(np.isfinite(m)):
                    self._add(f"cameras/{camera_id}/image/marker", "marker", m / scale,
                              radius=3.0)
                else:
                    self._warn(f"camera {camera_id} marker skipped: {_describe(marker_px)}, "
                               "expected finite (2,) pixels")
            self._send_due()
        return int(jpeg.nbytes)

    def log_step(
        self,
        k: int,
        t_s: float,
        *,
        tip_true: np.ndarray | None = None,
        tip_measured: np.ndarray | None = None,
        tip_desired: np.ndarray | None = None,
        backbones: Sequence[np.ndarray] = (),
        mu: np.ndarray | None = None,
        mu_scale_m: float | None = None,
        scalars: Mapping[str, float] = MappingProxyType({}),
        joints: np.ndarray | None = None,
        events: Sequence[tuple[str, str]] = (),
    ) -> None:
        """Log control step ``k`` at time ``t_s`` (s).

        Parameters
        ----------
        tip_true, tip_measured, tip_desired:
            Tip positions (3,) in m, base frame.
        backbones:
            Backbone of tube 1..n, each (N_i, 3) in m, base frame (tube 1 innermost).
        mu:
            (3, 3) SPD unified manipulability ellipsoid matrix; drawn at ``tip_true`` (else at
            ``tip_measured``) with half-axes sqrt(eigenvalues), scaled so the largest is
            ``mu_scale_m`` (m, default 0.01).
        scalars:
            ``name -> value`` logged under ``plots/<name>`` (e.g. ``tip_error_mm``,
            ``isotropy``, ``cost``, ``margin``, ``step_ms``).
        joints:
            q (2n,) = [beta_1..beta_n (m), alpha_1..alpha_n (rad)], under ``plots/joints/``.
        events:
            ``(level, text)`` pairs, level one of CRITICAL, ERROR, WARN, INFO, DEBUG, TRACE.
        """
        with self._lock:
            self._check_open()
            try:
                t: float | None = float(t_s)
            except (TypeError, ValueError):
                t = math.nan
            if not math.isfinite(t):
                t = None
            self._cursor = (int(k), t)
            if t is None:
                self._warn(f"sim_time not set at tick {k}: t_s={t_s!r}")
            self._log_items(tip_true, tip_measured, tip_desired, backbones, mu, mu_scale_m,
                            scalars, joints, events)
            self._send_due()

    # -- items -----------------------------------------------------------------------------

    def _log_items(self, tip_true: Any, tip_measured: Any, tip_desired: Any,
                   backbones: Sequence[Any], mu: Any, mu_scale_m: float | None,
                   scalars: Mapping[str, float], joints: Any,
                   events: Sequence[tuple[str, str]]) -> None:
        good_tips: dict[str, np.ndarray] = {}
        for name, value, color in (("tip_true", tip_true, _COLOR_TRUE),
                                   ("tip_measured", tip_measured, _COLOR_MEASURED),
                                   ("tip_desired", tip_desired, _COLOR_DESIRED)):
            if value is None:
                continue
            p = _as_point(value)
            if p is None:
                self._warn(f"{name} skipped: {_describe(value)}, expected finite (3,)")
                continue
            good_tips[name] = p
            self._add(ENTITY[name], "point", p, radius=_TIP_RADIUS_M, color=color)

        for i, bb in enumerate(backbones, start=1):
            self._log_backbone(i, bb)

        if mu is not None:
            centre = good_tips.get("tip_true", good_tips.get("tip_measured"))
            self._log_ume(mu, centre, mu_scale_m)

        for name, value in scalars.items():
            self._log_scalar(scalar_entity(str(name)), str(name), value)

        if joints is not None:
            self._log_joints(joints)

        for ev in events:
            self._log_event(ev)

    def _log_backbone(self, i: int, bb: Any) -> None:
        strip = _as_polyline(bb)
        name = f"tubes/{i}"
        if strip is None:
            self._warn(f"{name} skipped: {_describe(bb)}, expected finite (N>=2, 3)")
            return
        radius = self.tube_radii_m[i - 1] if i <= len(self.tube_radii_m) else None
        self._add(tube_entity(i), "strip", strip, radius=radius,
                  color=_TUBE_COLORS[(i - 1) % len(_TUBE_COLORS)])

    def _log_ume(self, mu: Any, centre: np.ndarray | None, mu_scale_m: float | None) -> None:
        if centre is None:
            self._warn("ume skipped: no finite tip_true or tip_measured to centre it on")
            return
        scale = DEFAULT_MU_SCALE_M if mu_scale_m is None else float(mu_scale_m)
        try:
            half, quat = ellipsoid_from_mu(mu, scale)
        except (ValueError, TypeError, np.linalg.LinAlgError) as e:
            self._warn(f"ume skipped: {e}")
            return
        self._add(ENTITY["ume"], "ellipsoid", (centre, half, quat))

    def _log_scalar(self, entity: str, name: str, value: Any) -> None:
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            self._warn(f"{name} skipped: value {value!r} is not a finite number")
            return
        self._add(entity, "scalar", v)

    def _log_joints(self, joints: Any) -> None:
        try:
            q = np.asarray(joints, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            self._warn(f"joints skipped: {_describe(joints)}")
            return
        if q.size == 0 or q.size % 2:
            self._warn(f"joints skipped: {_describe(joints)}, expected (2n,) [beta, alpha]")
            return
        for name, v in zip(joint_names(q.size // 2), q, strict=True):
            self._log_scalar(joint_entity(name), f"joints/{name}", v)

    def _log_event(self, ev: Any) -> None:
        try:
            level, text = ev
            level, text = str(level).upper(), str(text)
        except (TypeError, ValueError):
            self._warn(f"event skipped: {ev!r} is not a (level, text) pair")
            return
        self._add(ENTITY["events"], "text", (level, text))

    # -- rows, sent in columns -------------------------------------------------------------

    def _add(self, entity: str, kind: str, value: Any, **style: Any) -> None:
        """Keep one row of ``entity`` at the current step (see :class:`_Rows`)."""
        assert self._cursor is not None
        tick, t = self._cursor
        key = (entity, t is not None)
        rows = self._rows.get(key)
        if rows is None:
            rows = self._rows[key] = _Rows(kind, t is not None, time.monotonic(), style)
        if isinstance(value, np.ndarray):  # the caller may reuse its buffer
            value = value.copy()
        rows.rows.append((tick, 0.0 if t is None else t, time.time(), value))

    def _send(self, key: tuple[str, bool]) -> None:
        """Send the kept rows of one entity as one chunk; a failure becomes a WARN naming it."""
        rows = self._rows.pop(key)
        entity = key[0]
        try:
            self.rec.send_columns(entity, indexes=rows.indexes(),
                                  columns=rows.columns())
        except Exception as e:  # telemetry never breaks the caller
            ticks = rows.ticks
            text = (f"{entity}: {len(ticks)} rows (ticks {ticks[0]}-{ticks[-1]}) skipped: "
                    f"{type(e).__name__}: {e}")
            _log.warning("telemetry: %s", text)
            try:
                self.rec.set_time(TIMELINE_TICK, sequence=ticks[-1])
                self.rec.log(ENTITY["events"], rr.TextLog(text, level="WARN"))
            except Exception:
                _log.exception("telemetry: could not log warning %r", text)

    def _send_due(self) -> None:
        """Send the entities whose oldest row is ``flush_s`` old, oldest first, for at most
        ``flush_budget_s`` (at least one)."""
        now = time.monotonic()
        due = sorted((r.since, key) for key, r in self._rows.items()
                     if now - r.since >= self.flush_s)
        for _, key in due:
            self._send(key)
            if time.monotonic() - now >= self.flush_budget_s:
                break

    def _send_all(self) -> None:
        for key in list(self._rows):
            self._send(key)

    def _send_stale(self) -> None:
        """The sender thread: every flush_s, send the entities whose oldest row is 2 flush_s
        old (log_step sends rows at flush_s, so this acts only when no step comes)."""
        while not self._stop.wait(self.flush_s):
            with self._lock:
                if self._closed:
                    return
                now = time.monotonic()
                for key in [k for k, r in self._rows.items()
                            if now - r.since >= 2.0 * self.flush_s]:
                    self._send(key)
                if now - self._segment_since >= self.segment_s:
                    self._next_segment(now)

    def _next_segment(self, now: float) -> None:
        """Go on in a new file; the SDK closes the old one (its footer written, its chunk
        index freed). From the sender thread, under the recorder's lock, so that no file is
        started after :meth:`close`; a step that logs meanwhile waits for the swap, once every
        ``segment_s`` (docs/benchmarks.md, "Telemetry")."""
        path = self.path.with_name(f"{self.path.stem}.part{len(self.paths)}.rrd")
        try:
            self.rec.set_sinks(rr.FileSink(str(path)))
        except Exception as e:  # the old file goes on
            _log.warning("telemetry: cannot start %s: %s", path, e)
            self.segment_s = math.inf
            return
        self.paths.append(path)
        self._segment_since = now

    # -- helpers ---------------------------------------------------------------------------

    def _log_styles(self) -> None:
        """Static series names and colours for the known scalars and joints."""
        for name, (label, color) in _SCALAR_STYLE.items():
            self.rec.log(
                scalar_entity(name), rr.SeriesLines(names=label, colors=color), static=True
            )
        for j, name in enumerate(joint_names(self._n_tubes_bp)):
            color = _TUBE_COLORS[(j % self._n_tubes_bp) % len(_TUBE_COLORS)]
            unit = "m" if name.startswith("beta") else "rad"
            self.rec.log(
                joint_entity(name),
                rr.SeriesLines(names=f"{name} [{unit}]", colors=color),
                static=True,
            )

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"RunRecorder for {self.path} is closed")

    def _warn(self, text: str) -> None:
        """A WARN on the text log: a row of the current step, or (before the first step) an
        entry on Rerun's own clock."""
        _log.debug("telemetry: %s", text)
        if self._cursor is not None:
            self._add(ENTITY["events"], "text", ("WARN", text))
            return
        try:
            self.rec.log(ENTITY["events"], rr.TextLog(text, level="WARN"))
        except Exception:  # telemetry never breaks the caller
            _log.exception("telemetry: could not log warning %r", text)

    def _safe(self, name: str, fn: Any) -> None:
        """Run one Rerun log call; a failure becomes a WARN entry naming the item."""
        try:
            fn()
        except Exception as e:  # telemetry never breaks the caller
            self._warn(f"{name} skipped: {type(e).__name__}: {e}")


# -- reading back (tests, tools) -----------------------------------------------------------


def _chunks(path: str | Path) -> Iterable[Any]:
    return RrdReader(Path(path)).stream()


def read_entities(path: str | Path, *, static: bool | None = None) -> dict[str, int]:
    """Entity path (no leading ``/``) -> number of rows in the first recording of ``path``.

    ``static=None`` counts all rows, ``False`` only temporal rows (one per logged step),
    ``True`` only static rows. Read with ``rerun.chunk.RrdReader(path).stream()``; Rerun's own
    ``__properties`` entity is included.
    """
    out: dict[str, int] = {}
    for chunk in _chunks(path):
        if static is not None and bool(chunk.is_static) != static:
            continue
        key = str(chunk.entity_path).lstrip("/")
        out[key] = out.get(key, 0) + int(chunk.num_rows)
    return out


def read_timelines(path: str | Path) -> dict[str, set[str]]:
    """Entity path (no leading ``/``) -> names of the timelines its temporal rows carry."""
    out: dict[str, set[str]] = {}
    for chunk in _chunks(path):
        if chunk.is_static:
            continue
        key = str(chunk.entity_path).lstrip("/")
        out.setdefault(key, set()).update(str(t) for t in chunk.timeline_names)
    return out


def read_text_log(
    path: str | Path, entity: str = ENTITY["events"]
) -> list[tuple[int | None, str, str]]:
    """Text entries of ``entity`` as ``(tick or None, level, text)``, sorted by tick."""
    want = entity.lstrip("/")
    rows: list[tuple[int | None, str, str]] = []
    for chunk in _chunks(path):
        if str(chunk.entity_path).lstrip("/") != want:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names

        def col(name: str, batch: Any = batch, names: list[str] = names) -> list[Any]:
            if name not in names:
                return [None] * batch.num_rows
            return batch.column(names.index(name)).to_pylist()

        ticks, levels, texts = col(TIMELINE_TICK), col("TextLog:level"), col("TextLog:text")
        for tick, lv, tx in zip(ticks, levels, texts, strict=False):
            rows.append((tick, (lv or [""])[0] or "", (tx or [""])[0] or ""))
    rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return rows
