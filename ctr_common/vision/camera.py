"""Pinhole camera with lens distortion, its JSON file, and the default two-camera rig.

Frames and units: the world frame has its origin at the robot's entry point and z along
insertion, in metres. A camera's pose is the world-to-camera transform ``x_cam = R x_world + t``
(OpenCV convention: camera x right, y down, z along the optical axis). Pixels are (u, v) with
(0, 0) the centre of the top-left pixel. Distortion is OpenCV's (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import json
import math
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


def camera_from_info(camera_id: str, info: Any) -> CameraModel:
    """The calibrated model a camera service serves on ``camera/<id>/info``.

    Parameters
    ----------
    camera_id : str
        The camera's id, named in errors.
    info : object
        The decoded ``CameraInfo`` message (any object with its ``model_json`` text: the
        model as :meth:`CameraModel.to_dict` writes it, world frame, m, px).

    Returns
    -------
    CameraModel
        The model; ValueError (a :class:`CameraFileError` or a JSON error) when the text is
        not a valid one.
    """
    return CameraModel.from_dict(json.loads(info.model_json), f"camera {camera_id} info")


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


# ---------------------------------------------------------------------------- the rig
def rig_camera(source: str, camera_id: str, camera_dir: str = "") -> CameraModel:
    """The camera ``camera_id`` as it really is: the simulated rig's
    (:func:`two_orthogonal_cameras`) for a ``rendered`` source, else its model file
    ``camera_<id>.json`` in ``camera_dir`` (intrinsics from ``ctr calibrate intrinsics``)."""
    if source == "rendered":
        return {c.camera_id: c for c in two_orthogonal_cameras()}[camera_id]
    if not camera_dir:
        raise CameraFileError("device cameras need camera_dir: a folder of camera_<id>.json")
    return load_camera(camera_dir, camera_id)
