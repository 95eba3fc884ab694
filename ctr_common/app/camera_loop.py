"""One camera as a loop: its state as fields, the per-frame work as methods without a bus.

:class:`CameraLoop` takes the plant's truth and the controller's pose announcements
(:meth:`CameraLoop.on_truth`, :meth:`CameraLoop.on_pose`: the inboxes' callbacks), and for each
frame (:meth:`CameraLoop.analyse`) watches for a frozen camera, takes the centreline of a held
pose (:meth:`CameraLoop.take_shape`), detects the marker and records the frame; its outputs go
through a :class:`CameraSink` (the bus in the service, lists in a test). :meth:`run_lockstep`
renders one frame per plant tick; :meth:`run_realtime` analyses the newest frame of a capture
thread. Pixels are of the full frame; times are ``time.monotonic()`` (s), the clock of realtime
capture times.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from ctr_common.runtime.bus import age_s
from ctr_common.runtime.messages import (
    CameraCentreline,
    CameraDetection,
    PlantTruth,
    PoseReached,
)
from ctr_common.vision.backbone import view_centreline
from ctr_common.vision.calibrate import startup_extrinsics
from ctr_common.vision.freeze import FreezeWatch
from ctr_common.vision.render import MARKER_BGR, render_frame
from ctr_common.vision.sources import RenderedSource, put_newest

__all__ = ["BusCameraSink", "CameraLoop", "CameraSink", "calibrated_model", "frame_seed"]

#: device calibration: frames offered per grid view wanted (not every frame shows the grid)
CALIBRATION_FRAMES_PER_POSE = 3
#: s a device may take to give a calibration frame
CALIBRATION_FRAME_TIMEOUT_S = 2.0
#: seed strides: each camera's grid views, frames and empty scene draw from their own streams
EXTRINSICS_SEED_STRIDE = 7919
FRAME_SEED_STRIDE, CAMERA_SEED_STRIDE = 1_000_003, 7_777
BACKGROUND_SEED_OFFSET = 999_983
#: frames between repeats of a lasting problem's log line
LOG_EVERY_FRAMES = 30
#: s the analysis loops wait for a frame before looking at the stop again
LOCKSTEP_POLL_S, REALTIME_POLL_S = 0.1, 0.2
#: s the capture thread waits for a frame; after a failed capture, before trying again
CAPTURE_TIMEOUT_S, CAPTURE_RETRY_S = 1.0, 0.5
#: s the capture thread is given to end with the loop
CAPTURE_JOIN_S = 2.0


def frame_seed(seed: int, idx: int) -> int:
    """The seed of camera ``idx``'s rendered frames (frame of tick k: this + k) from
    ``[cameras] seed``."""
    return seed * FRAME_SEED_STRIDE + idx * CAMERA_SEED_STRIDE


def calibrated_model(cfg, true_cam, grab, idx: int, log: logging.Logger):
    """The camera's model with its world pose from the circle grid.

    Parameters
    ----------
    cfg : CamerasConfig
        ``[cameras]``: ``calibrate_at_start``, ``calibration_poses``, noise and seed.
    true_cam : CameraModel
        The camera as it is (rendered rig, or its model file).
    grab : FrameSource or None
        A device's frames; None: rendered grid views.
    idx : int
        The camera's place in ``[cameras] ids`` (its noise stream).
    log : logging.Logger

    Returns
    -------
    tuple of (CameraModel, str)
        The model (``true_cam`` without start-up calibration) and how it was calibrated.
    """
    if not cfg.calibrate_at_start:
        return true_cam, "model file"
    frames = (None if grab is None else
              (grab.wait_next(timeout_s=CALIBRATION_FRAME_TIMEOUT_S).image
               for _ in range(CALIBRATION_FRAMES_PER_POSE * cfg.calibration_poses)))
    res = startup_extrinsics(true_cam, frames, n_poses=cfg.calibration_poses,
                             noise_std=cfg.noise_std_grey,
                             seed=cfg.seed * EXTRINSICS_SEED_STRIDE + idx)
    calib = res.describe()
    log.info("extrinsics from the circle grid: %s", calib)
    return res.camera, calib


class CameraSink(Protocol):
    """Where a camera's outputs go."""

    records: bool  # whether frames are recorded

    def detection(self, msg: CameraDetection) -> None:
        """Publish a detection (``camera/<id>/detection``)."""

    def centreline(self, msg: CameraCentreline) -> None:
        """Publish a held pose's centreline (``camera/<id>/centreline``)."""

    def frame(self, tick: int, image: np.ndarray, marker_px: np.ndarray | None,
              jpeg_quality: int) -> int:
        """Record a frame; the bytes recorded."""


class BusCameraSink:
    """The service's sink: publishes through a :class:`~ctr_common.runtime.service.Context`
    and records frames to its recorder, if any."""

    def __init__(self, ctx, cam_id: str):
        self.ctx, self.cam_id = ctx, cam_id
        self.records = ctx.recorder is not None
        self._detection, self._centreline = ctx.keys.detection(cam_id), ctx.keys.centreline(
            cam_id)

    def detection(self, msg: CameraDetection) -> None:
        self.ctx.publish(self._detection, msg)

    def centreline(self, msg: CameraCentreline) -> None:
        self.ctx.publish(self._centreline, msg)

    def frame(self, tick: int, image: np.ndarray, marker_px: np.ndarray | None,
              jpeg_quality: int) -> int:
        return self.ctx.recorder.log_camera_frame(self.cam_id, tick, image, marker_px,
                                                  jpeg_quality=jpeg_quality)


class CameraLoop:
    """One camera's state and per-frame work.

    Parameters
    ----------
    cam_id : str
        The camera's id.
    idx : int
        Its place in ``[cameras] ids``.
    cfg : CamerasConfig
        ``[cameras]``.
    true_cam, model : CameraModel
        The camera as it is (renders the frames) and as calibrated (finds the centreline).
    detector : MarkerDetector
    diameters_m : sequence of float
        The tubes' outer diameters (m), for rendering.
    lockstep : bool
        One rendered frame per plant tick (else free-running frames).
    period_s : float
        The control period T (s): how long a pose's announced ticks hold it.
    sink : CameraSink
    log : logging.Logger
    stop : threading.Event
    now : callable
        The monotonic clock (s).
    """

    def __init__(self, cam_id: str, idx: int, cfg, true_cam, model, detector, diameters_m, *,
                 lockstep: bool, period_s: float, sink: CameraSink, log: logging.Logger,
                 stop: threading.Event, now: Callable[[], float] = time.monotonic):
        self.cam_id, self.idx, self.cfg = cam_id, idx, cfg
        self.true_cam, self.model, self.detector = true_cam, model, detector
        self.diameters_m = list(diameters_m)
        self.lockstep, self.period_s = lockstep, period_s
        self.sink, self.log, self.stop, self.now = sink, log, stop, now
        self.seed = frame_seed(cfg.seed, idx)
        self.truth: PlantTruth | None = None    # the newest plant truth
        self.ticks: queue.Queue = queue.Queue()  # lockstep: every truth, one frame each
        self._lock = threading.Lock()            # the pending pose (the inbox's thread)
        self.pending: PoseReached | None = None  # a held pose whose shape is still to take
        self.announced_at = 0.0                  # when its announcement arrived
        self.held_until = 0.0                    # realtime: when its hold ends
        self.background: np.ndarray | None = None  # a frame of the empty scene
        self.recorded_bytes = self.recorded_frames = 0
        self.freeze = FreezeWatch()
        # a noiseless rendered camera of a still robot repeats its frames by design
        self.watch_freeze = not (cfg.source == "rendered" and cfg.noise_std_grey == 0.0)

    # inputs ------------------------------------------------------------------------------

    def on_truth(self, tr: PlantTruth) -> None:
        """Take a plant truth (lockstep: also queued, one frame per tick)."""
        self.truth = tr
        if self.lockstep:
            self.ticks.put(tr)

    def on_pose(self, msg: PoseReached) -> None:
        """Take a pose announcement: a reached pose becomes the pending one, held for its
        ticks' commands, one period apart from its sending."""
        if msg.reached:
            arrival = self.now()
            sent = arrival - age_s(msg, arrival, now=arrival)
            with self._lock:
                self.pending, self.announced_at = msg, arrival
                self.held_until = sent + (msg.until_tick - msg.tick + 1) * self.period_s

    def scene(self, _t: float) -> dict:
        """The render keywords of the newest truth (``render_frame``); {} before any."""
        tr = self.truth
        if tr is None:
            return {}
        bbs = [tr.backbone[: int(e)] for e in tr.tube_ends]
        return {"backbones": bbs, "tube_diameters_m": self.diameters_m, "tip_m": tr.tip,
                "marker_bgr": MARKER_BGR[self.cfg.marker]}

    def render(self, tr: PlantTruth) -> np.ndarray:
        """Lockstep: the frame of truth ``tr`` (the newest truth's scene, tick-seeded noise)."""
        return render_frame(self.true_cam, noise_std=self.cfg.noise_std_grey,
                            rng=self.seed + tr.tick, **self.scene(tr.t_sim))

    # per frame ---------------------------------------------------------------------------

    def _drop_pending(self, req: PoseReached) -> None:
        with self._lock:
            if self.pending is req:  # not replaced by a newer pose meanwhile
                self.pending = None

    def take_shape(self, image: np.ndarray, frame_no: int, tick: int, t_capture: float
                   ) -> CameraCentreline | None:
        """The centreline for the pending pose, from a frame taken while it is held.

        lockstep: a tick after its announcement, up to its end; realtime: the first frame
        captured after the announcement arrived and before the hold ends. A pose with no such
        frame is dropped, since a later frame would show the robot on its way to the next.

        Parameters
        ----------
        image : np.ndarray
            The frame (BGR).
        frame_no, tick : int
            Its number, and the plant tick it shows (lockstep) or came after (realtime).
        t_capture : float
            When it was captured (monotonic s; lockstep: simulated s).

        Returns
        -------
        CameraCentreline or None
            The centreline published (pixels of the full frame), or None when none is due.
        """
        with self._lock:
            req, since, until = self.pending, self.announced_at, self.held_until
        if req is None:
            return None
        # the commands of ticks tick..until_tick hold the pose: truth ticks tick+1..until+1
        if self.lockstep and not (req.tick < tick <= req.until_tick + 1):
            if tick > req.until_tick + 1:
                self._drop_pending(req)
                self.log.warning("pose %d: no frame while it was held", req.pose)
            return None
        if not self.lockstep and t_capture <= since:
            return None
        if not self.lockstep and t_capture > until:
            self._drop_pending(req)
            self.log.warning("pose %d: no frame while it was held (the first after its "
                             "announcement was captured %.0f ms after the hold ended)",
                             req.pose, 1e3 * (t_capture - until))
            return None
        self._drop_pending(req)
        msg = CameraCentreline(camera_id=self.cam_id, pose=req.pose, tick=tick, frame=frame_no,
                               capture_time=t_capture)
        self._segment(msg, image)
        self.sink.centreline(msg)
        return msg

    def _segment(self, msg: CameraCentreline, image: np.ndarray) -> None:
        """Fill ``msg`` with the centreline found against the empty scene (rendered only)."""
        if self.cfg.source != "rendered":
            msg.status, msg.reason = "NO_BACKGROUND", (
                "a device camera has no frame of the empty scene to segment against: click "
                "the backbone points (ctr_common/vision/backbone.py)")
            return
        if self.background is None:
            self.background = render_frame(self.true_cam, noise_std=self.cfg.noise_std_grey,
                                           rng=self.seed + BACKGROUND_SEED_OFFSET)
        view = view_centreline(self.model, image, self.background, detector=self.detector)
        msg.line_px = view.line_px.reshape(-1, 2)
        if view.marker_px is not None:
            msg.marker_px = view.marker_px
        if len(view.line_px) < 2:
            msg.status, msg.reason = "NO_LINE", f"{len(view.line_px)} centreline points found"
        elif view.marker_px is not None and (why := view.reaches_marker()):
            msg.status, msg.reason = "SHORT_OF_MARKER", why

    def analyse(self, image: np.ndarray, frame_no: int, tick: int, t_capture: float
                ) -> CameraDetection:
        """One frame: FROZEN if it repeats, else the held pose's shape (if due), the marker's
        detection, published, and the frame recorded every ``record_every_n``.

        Parameters
        ----------
        image : np.ndarray
            The frame (BGR).
        frame_no, tick : int
            Its number, and the plant tick it shows (lockstep) or came after (realtime).
        t_capture : float
            When it was captured (monotonic s; lockstep: simulated s).

        Returns
        -------
        CameraDetection
            The detection published (``centroid_px``: pixels of the full frame, NaN when
            there is no marker).
        """
        cfg = self.cfg
        if self.watch_freeze and self.freeze.update(image):
            # its detections would look fine and never move
            msg = CameraDetection(
                centroid_px=np.full(2, np.nan), camera_id=self.cam_id, tick=tick,
                frame=frame_no, capture_time=t_capture, status="FROZEN",
                reason=f"the same frame {self.freeze.repeats + 1} times: camera frozen")
            self.sink.detection(msg)
            if self.freeze.repeats % LOG_EVERY_FRAMES == self.freeze.limit:
                self.log.error("camera %s frozen: the same frame %d times", self.cam_id,
                               self.freeze.repeats + 1)
            return msg
        self.take_shape(image, frame_no, tick, t_capture)
        det = self.detector.detect(image)
        msg = CameraDetection(
            centroid_px=(np.asarray(det.centroid_px, float) if det.ok else np.full(2, np.nan)),
            camera_id=self.cam_id, tick=tick, frame=frame_no, capture_time=t_capture,
            status="OK" if det.ok else det.status.name, area_px=float(det.area_px),
            confidence=float(det.confidence), reason=det.reason)
        self.sink.detection(msg)
        if not det.ok and frame_no % LOG_EVERY_FRAMES == 0:
            self.log.warning("frame %d: %s %s", frame_no, det.status.name, det.reason)
        every = cfg.record_every_n
        if self.sink.records and every and frame_no % every == 0:
            self.recorded_bytes += self.sink.frame(tick, image,
                                                   det.centroid_px if det.ok else None,
                                                   cfg.record_jpeg_quality)
            self.recorded_frames += 1
        return msg

    # the loops ---------------------------------------------------------------------------

    def run_lockstep(self) -> None:
        """One rendered frame per plant truth, until ``stop``."""
        frame_no = 0
        while not self.stop.is_set():
            try:
                tr = self.ticks.get(timeout=LOCKSTEP_POLL_S)
            except queue.Empty:
                continue
            self.analyse(self.render(tr), frame_no, tr.tick, tr.t_sim)
            frame_no += 1

    def _capture(self, grab, newest: queue.Queue) -> None:
        """The capture thread: keeps the newest frame (with the truth tick it came after)."""
        cfg = self.cfg
        src = grab or RenderedSource(self.cam_id, self.true_cam, self.scene, cfg.fps,
                                     float(cfg.phase_s[self.idx]), cfg.noise_std_grey,
                                     self.seed)  # monotonic clock
        while not self.stop.is_set():
            try:
                fr = src.wait_next(timeout_s=CAPTURE_TIMEOUT_S)
            except Exception as exc:  # a camera that stops delivering
                self.log.error("capture: %s", exc)
                self.stop.wait(CAPTURE_RETRY_S)
                continue
            tr = self.truth
            put_newest(newest, (fr, tr.tick if tr is not None else -1))

    def run_realtime(self, grab=None) -> None:
        """The capture thread keeps the newest frame (``grab``'s, or rendered at ``fps`` with
        the camera's phase), the analysis loop takes it, until ``stop``."""
        newest: queue.Queue = queue.Queue(maxsize=1)
        th = threading.Thread(target=self._capture, args=(grab, newest), daemon=True)
        th.start()
        while not self.stop.is_set():
            try:
                fr, tick = newest.get(timeout=REALTIME_POLL_S)
            except queue.Empty:
                continue
            self.analyse(fr.image, fr.seq, tick, fr.capture_time_s)
        th.join(timeout=CAPTURE_JOIN_S)

    def report(self) -> None:
        """Log the frames recorded."""
        if self.recorded_frames:
            self.log.info("recorded %d frames as JPEG (quality %d): %.1f kB each, %.2f MB in "
                          "all", self.recorded_frames, self.cfg.record_jpeg_quality,
                          self.recorded_bytes / self.recorded_frames / 1e3,
                          self.recorded_bytes / 1e6)
