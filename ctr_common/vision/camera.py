"""Pinhole camera with lens distortion, its JSON file, and the default two-camera rig.

Frames and units: the world frame has its origin at the robot's entry point and z along
insertion, in metres. A camera's pose is the world-to-camera transform ``x_cam = R x_world + t``
(OpenCV convention: camera x right, y down, z along the optical axis). Pixels are (u, v) with
(0, 0) the centre of the top-left pixel. Distortion is OpenCV's (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

SCHEMA = "ctr.camera/1"
#: Default look-at point of the rig: the tip at the start configuration (world frame, m).
WORKSPACE_CENTRE_M = (0.07, 0.0, 0.106)


class CameraFileError(ValueError):
    """A camera model file is missing, unreadable or holds an invalid value."""


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``x_parent = R x_child + t`` (R 3x3 rotation, t (3,) in m)."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=float).reshape(3, 3)
        t = np.asarray(self.t, dtype=float).reshape(3)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 3) child-frame points to the parent frame."""
        return np.asarray(points, dtype=float).reshape(-1, 3) @ self.R.T + self.t

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def compose(self, other: Pose) -> Pose:
        """``self * other``: first ``other``, then ``self``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the relative rotation ``Ra^T Rb`` in degrees."""
    c = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def look_at(eye_m: np.ndarray, target_m: np.ndarray, right_hint: np.ndarray) -> Pose:
    """World-to-camera pose of a camera at ``eye_m`` looking at ``target_m`` (world, m).

    The image's u axis (camera x) is ``right_hint`` made orthogonal to the optical axis.
    """
    eye = np.asarray(eye_m, dtype=float)
    z = np.asarray(target_m, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.asarray(right_hint, dtype=float) - np.dot(right_hint, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return Pose(R, -R @ eye)


@dataclass
class CameraModel:
    """A calibrated camera.

    Attributes:
        camera_id: name of the camera (``"0"``, ``"1"``, ...), also in its file name.
        K: 3x3 intrinsic matrix, pixels.
        dist: distortion (k1, k2, p1, p2, k3), dimensionless (OpenCV model).
        image_size: (width, height) in pixels.
        R: world-to-camera rotation, 3x3.
        t: world-to-camera translation, m (``x_cam = R x_world + t``).
    """

    camera_id: str
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    image_size: tuple[int, int] = (1920, 1080)
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.camera_id = str(self.camera_id)
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=float).reshape(-1)
        if self.dist.size != 5:
            raise ValueError(f"camera {self.camera_id}: dist needs 5 values (k1,k2,p1,p2,k3)")
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        self.R = np.asarray(self.R, dtype=float).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=float).reshape(3)
        self._rvec = cv2.Rodrigues(self.R)[0]

    # ---------------------------------------------------------------- geometry
    @property
    def pose(self) -> Pose:
        """World-to-camera transform."""
        return Pose(self.R, self.t)

    @property
    def centre_m(self) -> np.ndarray:
        """Optical centre in the world frame, m."""
        return -self.R.T @ self.t

    @property
    def focal_px(self) -> float:
        """Mean focal length (fx + fy) / 2, pixels."""
        return 0.5 * (self.K[0, 0] + self.K[1, 1])

    def with_pose(self, R: np.ndarray, t: np.ndarray) -> CameraModel:
        """A copy with another world-to-camera pose."""
        return replace(self, R=np.array(R, dtype=float), t=np.array(t, dtype=float))

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points (m) in the camera frame (m)."""
        return np.asarray(points_world, dtype=float).reshape(-1, 3) @ self.R.T + self.t

    def depth(self, points_world: np.ndarray) -> np.ndarray:
        """Depth along the optical axis (camera z) of (N, 3) world points, m."""
        return self.to_camera(points_world)[:, 2]

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of (N, 3) world points (m), with lens distortion.

        Points behind the camera give meaningless pixels: check :meth:`depth` first.
        """
        pts = np.ascontiguousarray(np.asarray(points_world, dtype=float).reshape(-1, 3))
        if pts.shape[0] == 0:
            return np.zeros((0, 2))
        px, _ = cv2.projectPoints(pts, self._rvec, self.t, self.K, self.dist)
        return px.reshape(-1, 2)

    def project_ideal(self, points_world: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of world points without distortion (pinhole only)."""
        pc = self.to_camera(points_world)
        uv = pc[:, :2] / pc[:, 2:3]
        return uv @ self.K[:2, :2].T + self.K[:2, 2]

    def undistort_normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> ideal normalised image coordinates (x/z, y/z), (N, 2)."""
        px = np.ascontiguousarray(np.asarray(pixels, dtype=float).reshape(-1, 1, 2))
        if px.shape[0] == 0:
            return np.zeros((0, 2))
        return cv2.undistortPoints(px, self.K, self.dist).reshape(-1, 2)

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> the pixels an ideal pinhole camera with K would give."""
        xy = self.undistort_normalized(pixels)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """The whole image resampled as seen by the pinhole camera K (slow: offline use)."""
        return cv2.undistort(image, self.K, self.dist)

    def rays_world(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Viewing rays of pixels: origin (3,) and unit directions (N, 3), world frame."""
        xy = self.undistort_normalized(pixels)
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        d = d_cam @ self.R  # R^T d_cam for each row
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.centre_m, d

    def in_image(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Boolean (N,) mask of pixels inside the image (with a margin)."""
        px = np.asarray(pixels, dtype=float).reshape(-1, 2)
        w, h = self.image_size
        return ((px[:, 0] >= margin_px) & (px[:, 0] <= w - 1 - margin_px)
                & (px[:, 1] >= margin_px) & (px[:, 1] <= h - 1 - margin_px))

    # ---------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "camera_id": self.camera_id,
            "image_size_px": list(self.image_size),
            "K_px": self.K.tolist(),
            "dist_k1_k2_p1_p2_k3": self.dist.tolist(),
            "R_world_to_camera": self.R.tolist(),
            "t_world_to_camera_m": self.t.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> CameraModel:
        """Build from :meth:`to_dict` output, checking every key (errors name source and key)."""
        if not isinstance(data, dict):
            raise CameraFileError(f"{source}: expected a JSON object, got {type(data).__name__}")
        if data.get("schema") != SCHEMA:
            raise CameraFileError(f"{source}: key 'schema' must be {SCHEMA!r}, "
                                  f"got {data.get('schema')!r}")
        cam_id = data.get("camera_id")
        if not isinstance(cam_id, str) or not cam_id:
            raise CameraFileError(f"{source}: key 'camera_id' must be a non-empty string")
        size = _array(data, "image_size_px", (2,), source)
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise CameraFileError(f"{source}: key 'image_size_px' must be two positive integers")
        K = _array(data, "K_px", (3, 3), source)
        if (K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[1, 0]) + abs(K[2, 0]) + abs(K[2, 1]) > 0
                or K[2, 2] != 1.0):
            raise CameraFileError(f"{source}: key 'K_px' is not an intrinsic matrix "
                                  "(fx, fy > 0, last row [0, 0, 1])")
        dist = _array(data, "dist_k1_k2_p1_p2_k3", (5,), source)
        R = _array(data, "R_world_to_camera", (3, 3), source)
        if (not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
                or abs(np.linalg.det(R) - 1.0) > 1e-6):
            raise CameraFileError(f"{source}: key 'R_world_to_camera' is not a rotation matrix")
        t = _array(data, "t_world_to_camera_m", (3,), source)
        return cls(cam_id, K, dist, (int(size[0]), int(size[1])), R, t)

    def save(self, path: str | Path) -> Path:
        """Write the model as JSON; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> CameraModel:
        """Read a model written by :meth:`save`; :class:`CameraFileError` names file and key."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CameraFileError(f"{path}: cannot read camera file ({exc.strerror})") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CameraFileError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") \
                from exc
        return cls.from_dict(data, str(path))


def _array(data: dict, key: str, shape: tuple[int, ...], source: str) -> np.ndarray:
    if key not in data:
        raise CameraFileError(f"{source}: missing key {key!r}")
    try:
        arr = np.asarray(data[key], dtype=float)
    except (TypeError, ValueError) as exc:
        raise CameraFileError(f"{source}: key {key!r} must be numbers of shape {shape}") from exc
    if arr.shape != shape:
        raise CameraFileError(f"{source}: key {key!r} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise CameraFileError(f"{source}: key {key!r} holds a non-finite value")
    return arr


def camera_path(folder: str | Path, camera_id: str) -> Path:
    """File of camera ``camera_id`` in a calibration folder: ``camera_<id>.json``."""
    return Path(folder) / f"camera_{camera_id}.json"


def save_camera(camera: CameraModel, folder: str | Path) -> Path:
    """Write ``camera`` to ``folder/camera_<id>.json``."""
    return camera.save(camera_path(folder, camera.camera_id))


def load_camera(folder: str | Path, camera_id: str) -> CameraModel:
    """Read ``folder/camera_<id>.json`` and check that it is the camera asked for."""
    path = camera_path(folder, camera_id)
    cam = CameraModel.load(path)
    if cam.camera_id != str(camera_id):
        raise CameraFileError(f"{path}: key 'camera_id' is {cam.camera_id!r}, "
                              f"expected {camera_id!r}")
    return cam


def default_intrinsics(width: int = 1920, height: int = 1080, focal_px: float = 1400.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """K and mild distortion of a 1080p webcam like the paper's Logitech C930e."""
    K = np.array([[focal_px, 0.0, width / 2 - 0.5 + 3.2],
                  [0.0, focal_px * 1.001, height / 2 - 0.5 - 2.1],
                  [0.0, 0.0, 1.0]])
    dist = np.array([0.045, -0.11, 0.0004, -0.0003, 0.05])
    return K, dist


def two_orthogonal_cameras(target_m: np.ndarray | tuple = WORKSPACE_CENTRE_M,
                           distance_m: float = 0.35, focal_px: float = 1400.0,
                           image_size: tuple[int, int] = (1920, 1080)) -> list[CameraModel]:
    """The paper's rig: two cameras at ``distance_m`` from ``target_m`` on orthogonal axes.

    Camera "0" looks along +y (it sees the x-z plane), camera "1" along -x (the y-z plane);
    in both images the insertion axis z runs to the right, so epipolar lines cross the robot.
    """
    target = np.asarray(target_m, dtype=float)
    K, dist = default_intrinsics(image_size[0], image_size[1], focal_px)
    z = np.array([0.0, 0.0, 1.0])
    p0 = look_at(target + distance_m * np.array([0.0, -1.0, 0.0]), target, z)
    p1 = look_at(target + distance_m * np.array([1.0, 0.0, 0.0]), target, z)
    return [CameraModel("0", K.copy(), dist.copy(), image_size, p0.R, p0.t),
            CameraModel("1", K.copy(), dist * np.array([0.9, 1.1, -1.0, 1.0, 0.8]),
                        image_size, p1.R, p1.t)]


def default_grid_pose(target_m: np.ndarray | tuple = WORKSPACE_CENTRE_M,
                      offset_z_m: float = 0.14) -> Pose:
    """Grid-to-world pose of the calibration grid seen by both default cameras.

    The grid stands beyond the robot's reach (``offset_z_m`` further along z than the target),
    its plane facing both cameras at 45 degrees, its long (row) axis along world z.
    The grid frame's origin is the first circle; its x axis is the 4-column direction, its y axis
    the 11-row direction, z the normal (OpenCV's object-point convention).
    """
    target = np.asarray(target_m, dtype=float)
    gy = np.array([0.0, 0.0, 1.0])                      # rows along world z
    gz = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2.0)    # normal pointing away from the cameras
    gx = np.cross(gy, gz)
    R = np.column_stack([gx, gy, gz])
    # centre the 4 x 11 pattern (extent ~ 7 s x 10 s for s = 10 mm) on the look-at point
    centre = target + np.array([0.0, 0.0, offset_z_m])
    t = centre - R @ np.array([0.035, 0.05, 0.0])
    return Pose(R, t)


# ---------------------------------------------------------------------------- frame sources
def rig_camera(source: str, camera_id: str, camera_dir: str = "") -> CameraModel:
    """The camera ``camera_id`` as it really is: the simulated rig's
    (:func:`two_orthogonal_cameras`) for a ``rendered`` source, else its model file
    ``camera_<id>.json`` in ``camera_dir`` (intrinsics from ``ctr calibrate intrinsics``)."""
    if source == "rendered":
        return {c.camera_id: c for c in two_orthogonal_cameras()}[camera_id]
    if not camera_dir:
        raise CameraFileError("device cameras need camera_dir: a folder of camera_<id>.json")
    return load_camera(camera_dir, camera_id)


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

    def __init__(self, camera_id: str, device: int | str, width: int = 1920, height: int = 1080,
                 fps: float = 30.0, latency_s: float = 0.0, fourcc: str = "MJPG",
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
            self._thread.join(timeout=2.0)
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

    def __init__(self, camera_id: str, camera: CameraModel, scene: Any, fps: float = 30.0,
                 phase_s: float = 0.0, noise_std: float = 2.0, seed: int = 0,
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
        from ctr_common.vision.render import render_frame

        t = self._t0 + self.phase_s + seq / self.fps
        kwargs = {**self.render_kwargs, **self.scene(t)}
        image = render_frame(self.camera, noise_std=self.noise_std,
                             rng=self.seed * 1_000_003 + seq, **kwargs)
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
    return DeviceSource(camera.camera_id, cfg["device"], int(cfg.get("width", 1920)),
                        int(cfg.get("height", 1080)), float(cfg.get("fps", 30.0)),
                        float(cfg.get("latency_s", 0.0)), str(cfg.get("fourcc", "MJPG")),
                        bool(cfg.get("loop", False)))


def _rendered_from_config(cfg: dict[str, Any], camera: CameraModel, scene: Any) -> FrameSource:
    _check_keys(cfg, {"type", "fps", "phase_s", "noise_std", "seed"}, set())
    if scene is None:
        raise SourceConfigError(f"camera {camera.camera_id}: a rendered source needs a scene "
                                "(the plant's truth)")
    return RenderedSource(camera.camera_id, camera, scene, float(cfg.get("fps", 30.0)),
                          float(cfg.get("phase_s", 0.0)), float(cfg.get("noise_std", 2.0)),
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
