"""Asymmetric circle grid: detection, intrinsic calibration, start-up extrinsics.

Frames and units: the grid frame has its origin at the first circle, x along the 4 columns,
y along the 11 rows, z the grid normal (OpenCV's object-point convention), metres. A grid's
world pose is a :class:`~ctr_common.vision.camera.Pose` ``x_world = R x_grid + t``. Camera
poses are world-to-camera. Pixels as in :mod:`ctr_common.vision.camera`.

``ctr calibrate intrinsics IMAGES|VIDEO --out FILE`` (services/cli.py) runs
:func:`calibrate_intrinsics` on :func:`read_frames`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ctr_common.vision.camera import CameraModel, Pose, default_grid_pose, rotation_angle_deg
from ctr_common.vision.grid import CircleGrid
from ctr_common.vision.render import render_frame


class CalibrationError(RuntimeError):
    """Calibration could not give a trustworthy result (the message says why)."""


def _blob_detector() -> cv2.SimpleBlobDetector:
    p = cv2.SimpleBlobDetector_Params()
    p.minArea = 15
    p.maxArea = 20000
    p.filterByConvexity = False
    p.filterByInertia = True
    p.minInertiaRatio = 0.2
    p.minThreshold = 40
    p.maxThreshold = 220
    p.thresholdStep = 10
    return cv2.SimpleBlobDetector_create(p)


def detect_grid(image: np.ndarray, grid: CircleGrid | None = None) -> np.ndarray | None:
    """Circle centres (cols*rows, 2) in pixels in :meth:`CircleGrid.object_points` order, or
    None when the full grid is not found."""
    grid = grid or CircleGrid()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    detector = _blob_detector()
    # the default (grid-graph) search fails under strong perspective, clustering then helps
    for flags in (cv2.CALIB_CB_ASYMMETRIC_GRID,
                  cv2.CALIB_CB_ASYMMETRIC_GRID | cv2.CALIB_CB_CLUSTERING):
        found, centres = cv2.findCirclesGrid(gray, grid.pattern_size, flags=flags,
                                             blobDetector=detector)
        if found and centres is not None:
            return centres.reshape(-1, 2).astype(float)
    return None


# ------------------------------------------------------------------ intrinsics
@dataclass
class IntrinsicsResult:
    """Result of :func:`calibrate_intrinsics`.

    ``rms_px`` is OpenCV's RMS reprojection error; ``coverage`` the fraction of a 10 x 10 cell
    partition of the image that holds at least one detected circle (1 = all of it).
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    coverage: float
    n_used: int
    n_skipped: int
    per_view_rms_px: list[float] = field(default_factory=list)

    def camera(self, camera_id: str) -> CameraModel:
        """A camera model with these intrinsics and an identity pose."""
        return CameraModel(camera_id, self.K, self.dist, self.image_size)


def image_coverage(points_px: Sequence[np.ndarray], image_size: tuple[int, int],
                   cells: int = 10) -> float:
    """Fraction of ``cells x cells`` image cells hit by at least one point."""
    w, h = image_size
    hit = np.zeros((cells, cells), dtype=bool)
    for pts in points_px:
        p = np.asarray(pts).reshape(-1, 2)
        i = np.clip((p[:, 1] / h * cells).astype(int), 0, cells - 1)
        j = np.clip((p[:, 0] / w * cells).astype(int), 0, cells - 1)
        hit[i, j] = True
    return float(hit.mean())


def calibrate_intrinsics(images: Iterable[np.ndarray], grid: CircleGrid | None = None,
                         min_views: int = 5, flags: int = 0) -> IntrinsicsResult:
    """Intrinsics K and distortion (k1, k2, p1, p2, k3) from views of the grid.

    Frames without the full grid are skipped and counted; fewer than ``min_views`` usable
    frames raise :class:`CalibrationError`.
    """
    grid = grid or CircleGrid()
    obj = grid.object_points().astype(np.float32)
    img_pts: list[np.ndarray] = []
    size: tuple[int, int] | None = None
    skipped = 0
    for image in images:
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CalibrationError(f"image size {w}x{h} differs from the first {size}")
        c = detect_grid(image, grid)
        if c is None:
            skipped += 1
        else:
            img_pts.append(c.astype(np.float32))
    if size is None or len(img_pts) < min_views:
        raise CalibrationError(f"grid found in {len(img_pts)} frames ({skipped} without it); "
                               f"at least {min_views} needed")
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera([obj] * len(img_pts), img_pts, size,
                                                     None, None, flags=flags)
    per_view = []
    for p, rv, tv in zip(img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(obj, rv, tv, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, 1)))))
    return IntrinsicsResult(K=np.asarray(K, float), dist=np.asarray(dist, float).reshape(-1)[:5],
                            image_size=size, rms_px=float(rms),
                            coverage=image_coverage(img_pts, size), n_used=len(img_pts),
                            n_skipped=skipped, per_view_rms_px=per_view)


# ------------------------------------------------------------------ extrinsics
def grid_pose_in_camera(camera: CameraModel, image: np.ndarray, grid: CircleGrid | None = None
                        ) -> tuple[Pose, float] | None:
    """Grid-to-camera pose from one image (solvePnP) and its RMS reprojection error in px,
    or None when the grid is not found."""
    grid = grid or CircleGrid()
    c = detect_grid(image, grid)
    if c is None:
        return None
    obj = grid.object_points()
    ok, rvec, tvec = cv2.solvePnP(obj, c, camera.K, camera.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, c, camera.K, camera.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c) ** 2, 1))))
    return Pose(cv2.Rodrigues(rvec)[0], tvec.reshape(3)), rms


def average_rotations(rotations: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotation matrices: the rotation nearest (Frobenius) to their sum."""
    M = np.sum(np.asarray(rotations, dtype=float).reshape(-1, 3, 3), axis=0)
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


@dataclass
class ExtrinsicsResult:
    """Result of :func:`calibrate_extrinsics`.

    ``camera`` carries the averaged world-to-camera pose. Spreads are the RMS deviation of the
    single-frame estimates from the average (rotation in degrees, camera centre in m).
    """

    camera: CameraModel
    n_used: int
    n_skipped: int
    rotation_spread_deg: float
    centre_spread_m: float
    reprojection_rms_px: float

    def describe(self) -> str:
        """One line for a log or a camera file: poses used and their spread."""
        return (f"circle grid, {self.n_used} poses ({self.n_skipped} frames skipped), spread "
                f"{self.rotation_spread_deg:.3f} deg / {1e3 * self.centre_spread_m:.3f} mm")


def calibrate_extrinsics(camera: CameraModel, frames: Iterable[np.ndarray],
                         grid_pose_world: Pose, grid: CircleGrid | None = None,
                         n_poses: int = 30, min_poses: int = 10,
                         max_reprojection_px: float = 1.0) -> ExtrinsicsResult:
    """Start-up extrinsics: the camera's world pose averaged over ``n_poses`` grid views.

    Frames are read until ``n_poses`` good grid poses are collected (or the frames end);
    frames without the grid, or whose PnP fit is worse than ``max_reprojection_px``, are
    skipped and counted. Fewer than ``min_poses`` good ones raise :class:`CalibrationError`.
    The rotation is the chordal L2 mean, the translation the arithmetic mean.
    """
    grid = grid or CircleGrid()
    poses: list[Pose] = []
    rms: list[float] = []
    skipped = 0
    for image in frames:
        res = grid_pose_in_camera(camera, image, grid)
        if res is None or res[1] > max_reprojection_px:
            skipped += 1
            continue
        poses.append(res[0])
        rms.append(res[1])
        if len(poses) >= n_poses:
            break
    if len(poses) < min_poses:
        raise CalibrationError(f"camera {camera.camera_id}: grid pose found in {len(poses)} "
                               f"frames ({skipped} skipped); at least {min_poses} needed")
    R_cg = average_rotations([p.R for p in poses])
    t_cg = np.mean([p.t for p in poses], axis=0)
    world_to_grid = grid_pose_world.inverse()
    cam = Pose(R_cg, t_cg).compose(world_to_grid)
    singles = [p.compose(world_to_grid) for p in poses]
    rot_spread = math.sqrt(np.mean([rotation_angle_deg(cam.R, s.R) ** 2 for s in singles]))
    centre = -cam.R.T @ cam.t
    centres = np.array([-s.R.T @ s.t for s in singles])
    c_spread = float(np.sqrt(np.mean(np.sum((centres - centre) ** 2, axis=1))))
    return ExtrinsicsResult(camera=camera.with_pose(cam.R, cam.t), n_used=len(poses),
                            n_skipped=skipped, rotation_spread_deg=rot_spread,
                            centre_spread_m=c_spread,
                            reprojection_rms_px=float(np.sqrt(np.mean(np.square(rms)))))


def startup_extrinsics(camera: CameraModel, frames: Iterable[np.ndarray] | None = None, *,
                       n_poses: int = 30, noise_std: float = 2.0, seed: int = 0
                       ) -> ExtrinsicsResult:
    """The paper's start-up calibration: ``camera``'s world pose from the asymmetric circle
    grid at its default place (:func:`~ctr_common.vision.camera.default_grid_pose`), averaged
    over ``n_poses`` views. ``frames``: a real camera's frames; None renders them for the
    simulated ``camera`` (sensor noise ``noise_std`` grey levels, seeded), starting from an
    unknown pose, so that the pose found is the calibration's, not the renderer's."""
    grid_pose = default_grid_pose()
    if frames is None:
        true_camera = camera
        frames = (render_frame(true_camera, grid_pose=grid_pose, noise_std=noise_std,
                               rng=seed * 1000 + j) for j in range(3 * n_poses))
        camera = true_camera.with_pose(np.eye(3), np.zeros(3))
    return calibrate_extrinsics(camera, frames, grid_pose, CircleGrid(), n_poses=n_poses)


# ------------------------------------------------------------------ reading frames
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}


def read_frames(sources: Sequence[str], every: int = 1) -> Iterable[np.ndarray]:
    """Frames from image files and/or video files (every ``every``-th video frame)."""
    for src in sources:
        path = Path(src)
        if not path.exists():
            raise CalibrationError(f"{path}: no such file")
        if path.suffix.lower() in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                raise CalibrationError(f"{path}: cannot open video")
            k = 0
            try:
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    if k % every == 0:
                        yield frame
                    k += 1
            finally:
                cap.release()
        else:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise CalibrationError(f"{path}: not a readable image")
            yield img
