"""Frame sources: where a camera service gets its frames (a device or video file read by its
own capture thread, or frames rendered from the simulation's truth), chosen by a deploy
file's camera ``type`` (:func:`make_source`).

Times are on the source's clock (s, monotonic by default); frames are BGR images of the
camera's size. The camera models themselves are :mod:`ctr_common.vision.camera`'s.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ctr_common.vision.camera import CameraModel
from ctr_common.vision.render import render_frame

DEFAULT_WIDTH_PX, DEFAULT_HEIGHT_PX = 1920, 1080  # the paper's cameras: 1080p
DEFAULT_FPS = 30.0  # frames/s, the paper's cameras
DEFAULT_NOISE_STD = 2.0  # grey levels of a rendered frame's sensor noise
#: a rendered frame's noise seed is seed * SEED_STRIDE + frame: two sources with different
#: seeds never draw the same noise in runs of fewer frames than this
SEED_STRIDE = 1_000_003
CAPTURE_JOIN_S = 2.0  # s: for a device's capture thread to end at close()


def put_newest(q: queue.Queue, item: Any) -> None:
    """Put into a 1-slot queue, dropping the older item: a consumer takes the newest frame."""
    with contextlib.suppress(queue.Empty):
        q.get_nowait()
    with contextlib.suppress(queue.Full):
        q.put_nowait(item)


class StaleFrameError(RuntimeError):
    """No frame, or the newest frame is older than the caller's bound."""


class SourceConfigError(ValueError):
    """A camera source configuration is invalid (the message names the key)."""


@dataclass
class Frame:
    """One image of camera ``camera_id``: ``seq`` counts frames from 0, ``capture_time_s`` is
    the shutter time on the source's clock (s)."""

    camera_id: str
    seq: int
    capture_time_s: float
    image: np.ndarray


class FrameSource:
    """Where a camera service gets its frames: ``wait_next`` blocks for a new frame,
    ``read_latest(max_age_s)`` returns the newest one or raises :class:`StaleFrameError`."""

    camera_id: str = ""

    def wait_next(self, timeout_s: float = 1.0) -> Frame:
        raise NotImplementedError

    def read_latest(self, max_age_s: float | None = None) -> Frame:
        raise NotImplementedError

    def close(self) -> None:
        """Release the device or thread (idempotent)."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DeviceSource(FrameSource):
    """A camera device (index or path, e.g. ``0`` or ``/dev/video2``) or a video file, read by
    its own capture thread as in the paper (one capture thread per camera).

    Capture time is the source clock at the grab minus ``latency_s`` (the device's exposure
    and transfer delay, measured once). A video file is paced at ``fps`` and its capture times
    are ``t_start + seq / fps``; ``loop`` replays it.
    """

    def __init__(self, camera_id: str, device: int | str, width: int = DEFAULT_WIDTH_PX,
                 height: int = DEFAULT_HEIGHT_PX, fps: float = DEFAULT_FPS,
                 latency_s: float = 0.0, fourcc: str = "MJPG",
                 loop: bool = False, clock: Any = None):
        self.camera_id = str(camera_id)
        self._clock = clock or time.monotonic
        self._sleep = time.sleep
        self.fps = float(fps)
        self.latency_s = float(latency_s)
        self.loop = loop
        self.is_file = isinstance(device, str) and Path(device).is_file()
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise SourceConfigError(f"camera {self.camera_id}: cannot open device {device!r}")
        if not self.is_file:
            if fourcc:
                self._cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            self._cap.set(cv2.CAP_PROP_FPS, fps)
            self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._returned = -1
        self._stop = threading.Event()
        self.finished = False
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name=f"capture-{self.camera_id}",
                                        daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        t0 = self._clock()
        while not self._stop.is_set():
            if self.is_file:
                due = t0 + seq / self.fps
                delay = due - self._clock()
                if delay > 0:
                    self._sleep(delay)
            ok, image = self._cap.read()
            if not ok:
                if self.is_file and self.loop and seq > 0:
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                break
            t = t0 + seq / self.fps if self.is_file else self._clock() - self.latency_s
            with self._cond:
                if self._latest is not None and self._latest.seq > self._returned:
                    self.dropped += 1
                self._latest = Frame(self.camera_id, seq, t, image)
                self._cond.notify_all()
            seq += 1
        with self._cond:
            self.finished = True
            self._cond.notify_all()

    def wait_next(self, timeout_s: float = 1.0) -> Frame:
        """The next frame not yet returned; :class:`StaleFrameError` after ``timeout_s``."""
        with self._cond:
            ok = self._cond.wait_for(lambda: (self._latest is not None
                                              and self._latest.seq > self._returned)
                                     or self.finished, timeout_s)
            if not ok or self._latest is None or self._latest.seq <= self._returned:
                why = "stream ended" if self.finished else f"no frame within {timeout_s} s"
                raise StaleFrameError(f"camera {self.camera_id}: {why}")
            self._returned = self._latest.seq
            return self._latest

    def read_latest(self, max_age_s: float | None = None) -> Frame:
        with self._cond:
            frame = self._latest
        if frame is None:
            raise StaleFrameError(f"camera {self.camera_id}: no frame yet")
        age = self._clock() - frame.capture_time_s
        if max_age_s is not None and age > max_age_s:
            raise StaleFrameError(f"camera {self.camera_id}: newest frame is {1e3 * age:.0f} ms "
                                  f"old (max {1e3 * max_age_s:.0f} ms)")
        return frame

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=CAPTURE_JOIN_S)
        self._cap.release()


class RenderedSource(FrameSource):
    """Frames rendered from the simulation's truth, replacing a camera.

    ``scene(t)`` returns the keyword arguments of :func:`~ctr_common.vision.render.render_frame`
    for capture time t on the source's clock (``backbones``, ``tube_diameters_m``, ``tip_m``,
    ...), typically from the plant's latest truth. Frame k is captured at
    ``t_start + phase_s + k / fps`` (``t_start``: the clock when the source was made), so two
    sources with different phases behave like unsynchronised shutters.
    ``wait_next`` sleeps until the next capture time (realtime); :meth:`frame` renders any
    frame at once (lockstep).
    """

    def __init__(self, camera_id: str, camera: CameraModel, scene: Any, fps: float = DEFAULT_FPS,
                 phase_s: float = 0.0, noise_std: float = DEFAULT_NOISE_STD, seed: int = 0,
                 clock: Any = None, **render_kwargs: Any):
        self.camera_id = str(camera_id)
        self.camera = camera
        self.scene = scene
        self.fps = float(fps)
        self.phase_s = float(phase_s)
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.render_kwargs = render_kwargs
        self._clock = clock or time.monotonic
        self._sleep = time.sleep
        self._t0 = self._clock()
        self._next = 0
        self._latest: Frame | None = None

    def frame(self, seq: int) -> Frame:
        """Frame ``seq``, rendered now (capture time ``t_start + phase_s + seq / fps``)."""
        t = self._t0 + self.phase_s + seq / self.fps
        kwargs = {**self.render_kwargs, **self.scene(t)}
        image = render_frame(self.camera, noise_std=self.noise_std,
                             rng=self.seed * SEED_STRIDE + seq, **kwargs)
        self._latest = Frame(self.camera_id, seq, t, image)
        return self._latest

    def wait_next(self, timeout_s: float = 1.0) -> Frame:
        due = self._t0 + self.phase_s + self._next / self.fps
        delay = due - self._clock()
        if delay > timeout_s:
            raise StaleFrameError(f"camera {self.camera_id}: next frame in {delay:.3f} s")
        if delay > 0:
            self._sleep(delay)
        else:                               # late: skip to the newest due frame
            self._next = max(self._next, int((self._clock() - self._t0 - self.phase_s)
                                             * self.fps))
        frame = self.frame(self._next)
        self._next += 1
        return frame

    def read_latest(self, max_age_s: float | None = None) -> Frame:
        if self._latest is None:
            raise StaleFrameError(f"camera {self.camera_id}: no frame yet")
        age = self._clock() - self._latest.capture_time_s
        if max_age_s is not None and age > max_age_s:
            raise StaleFrameError(f"camera {self.camera_id}: newest frame is {1e3 * age:.0f} ms "
                                  f"old (max {1e3 * max_age_s:.0f} ms)")
        return self._latest


def _device_from_config(cfg: dict[str, Any], camera: CameraModel, scene: Any) -> FrameSource:
    _check_keys(cfg, {"type", "device", "width", "height", "fps", "latency_s", "fourcc",
                      "loop"}, {"device"})
    return DeviceSource(camera.camera_id, cfg["device"],
                        int(cfg.get("width", DEFAULT_WIDTH_PX)),
                        int(cfg.get("height", DEFAULT_HEIGHT_PX)),
                        float(cfg.get("fps", DEFAULT_FPS)),
                        float(cfg.get("latency_s", 0.0)), str(cfg.get("fourcc", "MJPG")),
                        bool(cfg.get("loop", False)))


def _rendered_from_config(cfg: dict[str, Any], camera: CameraModel, scene: Any) -> FrameSource:
    _check_keys(cfg, {"type", "fps", "phase_s", "noise_std", "seed"}, set())
    if scene is None:
        raise SourceConfigError(f"camera {camera.camera_id}: a rendered source needs a scene "
                                "(the plant's truth)")
    return RenderedSource(camera.camera_id, camera, scene, float(cfg.get("fps", DEFAULT_FPS)),
                          float(cfg.get("phase_s", 0.0)),
                          float(cfg.get("noise_std", DEFAULT_NOISE_STD)),
                          int(cfg.get("seed", 0)))


def _check_keys(cfg: dict[str, Any], allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise SourceConfigError(f"camera source type {cfg.get('type')!r}: unknown key(s) "
                                f"{unknown}; valid keys: {sorted(allowed)}")
    missing = sorted(required - set(cfg))
    if missing:
        raise SourceConfigError(f"camera source type {cfg.get('type')!r}: missing key(s) "
                                f"{missing}")


#: Camera source backends by the ``type`` field of a deploy file's camera table.
SOURCE_TYPES: dict[str, Any] = {"device": _device_from_config, "rendered": _rendered_from_config}


def make_source(config: dict[str, Any], camera: CameraModel, scene: Any = None) -> FrameSource:
    """Build the frame source a deploy file's camera table names by its ``type``
    (``"device"``: a webcam or video file; ``"rendered"``: frames from the simulation's truth,
    ``scene(t)`` giving the render arguments at capture time t)."""
    kind = config.get("type")
    if kind not in SOURCE_TYPES:
        raise SourceConfigError(f"camera {camera.camera_id}: source 'type' is {kind!r}; valid "
                                f"choices: {sorted(SOURCE_TYPES)}")
    return SOURCE_TYPES[kind](config, camera, scene)
