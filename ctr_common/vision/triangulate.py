"""Two-view triangulation and the tip tracker for unsynchronised cameras.

Frames and units: points in the world frame (origin at the entry point, z along insertion), m;
pixels are distorted image pixels as detected (undistortion happens here, with
``cv2.undistortPoints``); times are capture times in s on one clock.

The paper re-runs two-view triangulation on every new frame of either camera, pairing it with
the other camera's latest detection. :class:`UnsynchronisedTriangulator` does that and, beyond
the paper, first moves the other camera's detection to the new frame's capture time: linear
interpolation between the two frames around it when they exist, otherwise a linear
(least-squares) extrapolation from its latest frames, bounded by ``max_age_s``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from ctr_common.vision.camera import CameraModel


class TriangulationStatus(Enum):
    OK = "ok"
    REPROJECTION_ERROR = "reprojection_error"   # rays do not meet within the threshold
    BEHIND_CAMERA = "behind_camera"             # the point lies behind a camera
    BAD_INPUT = "bad_input"                     # non-finite or malformed pixels


@dataclass
class Triangulation:
    """One triangulated point: ``point_m`` (world, m) only when ``status`` is OK."""

    status: TriangulationStatus
    point_m: np.ndarray | None
    reprojection_px: np.ndarray          # per view, px
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.status is TriangulationStatus.OK


def triangulate_points(cameras: Sequence[CameraModel], pixels: Sequence[np.ndarray],
                       refine_iterations: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate N points seen by V >= 2 cameras.

    Args:
        cameras: V cameras.
        pixels: V arrays (N, 2) of distorted pixels, row k of each the same 3D point.
        refine_iterations: Gauss-Newton steps on the undistorted image error after the linear
            (DLT) solution.

    Returns:
        points (N, 3) world m, reprojection errors (N, V) px (through the full lens model), and
        depths (N, V) m along each optical axis.
    """
    V = len(cameras)
    if V < 2 or len(pixels) != V:
        raise ValueError("need pixels from at least two cameras")
    xy = [cam.undistort_normalized(np.asarray(p, dtype=float).reshape(-1, 2))
          for cam, p in zip(cameras, pixels, strict=True)]
    N = xy[0].shape[0]
    P = [np.hstack([cam.R, cam.t[:, None]]) for cam in cameras]
    A = np.empty((N, 2 * V, 4))
    for v in range(V):
        A[:, 2 * v] = xy[v][:, 0:1] * P[v][2] - P[v][0]
        A[:, 2 * v + 1] = xy[v][:, 1:2] * P[v][2] - P[v][1]
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1, :]
    X = Xh[:, :3] / Xh[:, 3:4]
    focal = [cam.focal_px for cam in cameras]
    for _ in range(refine_iterations):
        JtJ = np.zeros((N, 3, 3))
        Jtr = np.zeros((N, 3))
        for v, cam in enumerate(cameras):
            pc = X @ cam.R.T + cam.t
            z = pc[:, 2:3]
            proj = pc[:, :2] / z
            r = (xy[v] - proj) * focal[v]
            # d proj / d X = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]] R
            J = np.zeros((N, 2, 3))
            J[:, 0, 0] = 1.0 / z[:, 0]
            J[:, 1, 1] = 1.0 / z[:, 0]
            J[:, 0, 2] = -pc[:, 0] / z[:, 0] ** 2
            J[:, 1, 2] = -pc[:, 1] / z[:, 0] ** 2
            J = (J @ cam.R) * focal[v]
            JtJ += np.einsum("nki,nkj->nij", J, J)
            Jtr += np.einsum("nki,nk->ni", J, r)
        try:
            X = X + np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
    err = np.empty((N, V))
    depth = np.empty((N, V))
    for v, cam in enumerate(cameras):
        pix = np.asarray(pixels[v], dtype=float).reshape(-1, 2)
        err[:, v] = np.linalg.norm(cam.project(X) - pix, axis=1)
        depth[:, v] = cam.depth(X)
    return X, err, depth


def triangulate(cam_a: CameraModel, px_a: np.ndarray, cam_b: CameraModel, px_b: np.ndarray,
                max_reprojection_px: float = 2.0) -> Triangulation:
    """Triangulate one point from pixels in two cameras, rejecting inconsistent rays.

    The result is REPROJECTION_ERROR when the point reprojects further than
    ``max_reprojection_px`` from either detection (wrong match, bad calibration).
    """
    a = np.asarray(px_a, dtype=float).reshape(-1)
    b = np.asarray(px_b, dtype=float).reshape(-1)
    if a.size != 2 or b.size != 2 or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return Triangulation(TriangulationStatus.BAD_INPUT, None, np.full(2, np.nan),
                             "pixels must be two finite numbers per camera")
    X, err, depth = triangulate_points([cam_a, cam_b], [a[None], b[None]])
    e = err[0]
    if not np.all(np.isfinite(X)) or np.any(depth[0] <= 0):
        return Triangulation(TriangulationStatus.BEHIND_CAMERA, None, e,
                             "the rays meet behind a camera")
    if np.max(e) > max_reprojection_px:
        return Triangulation(TriangulationStatus.REPROJECTION_ERROR, None, e,
                             f"reprojection error {np.max(e):.2f} px > "
                             f"{max_reprojection_px:.2f} px")
    return Triangulation(TriangulationStatus.OK, X[0], e)


# ---------------------------------------------------------------- unsynchronised tracking
class TipStatus(Enum):
    """Status of a :class:`TipEstimate` (no tip unless OK)."""

    OK = "ok"
    NO_DETECTION = "no_detection"         # this frame gave no marker (its detection status)
    WAITING = "waiting"                   # the other camera has not detected the marker yet
    STALE = "stale"                       # the other camera's detections are too old
    REJECTED = "rejected"                 # triangulation failed its consistency check
    OUT_OF_ORDER = "out_of_order"         # older than an estimate already given
    UNKNOWN_CAMERA = "unknown_camera"


@dataclass
class TipEstimate:
    """The tip at ``capture_time_s`` (world, m) or the reason there is none.

    ``quality_px`` is the RMS reprojection error over both views (lower is better);
    ``other_age_s`` how far the other camera's newest frame used is from ``capture_time_s``;
    ``mode`` how the other camera's detection was brought to this time: "interpolated",
    "extrapolated" or "latest" (the paper's pairing with the newest frame).
    """

    status: TipStatus
    capture_time_s: float
    camera_id: str
    tip_m: np.ndarray | None = None
    quality_px: float = math.nan
    other_age_s: float = math.nan
    mode: str = ""
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.status is TipStatus.OK


class UnsynchronisedTriangulator:
    """Tip from two free-running cameras, re-evaluated on each new detection of either.

    Args:
        cameras: the two calibrated cameras (their ``camera_id`` names them in :meth:`update`).
        max_age_s: the other camera's detection may be at most this far from the new frame's
            capture time (staleness bound).
        interpolate: move the other camera's detection to the new capture time (else pair with
            its newest frame, as in the paper).
        fit_frames: frames of the other camera in the least-squares line used to extrapolate
            (2 = plain linear extrapolation from the last two).
        max_reprojection_px: rejection threshold of the triangulation.
        history: detections kept per camera.
    """

    def __init__(self, cameras: Sequence[CameraModel], max_age_s: float = 0.1,
                 interpolate: bool = True, fit_frames: int = 3,
                 max_reprojection_px: float = 2.0, history: int = 16):
        if len(cameras) != 2:
            raise ValueError("UnsynchronisedTriangulator needs exactly two cameras")
        if cameras[0].camera_id == cameras[1].camera_id:
            raise ValueError("the two cameras need different camera_id")
        if fit_frames < 2:
            raise ValueError("fit_frames must be >= 2")
        self.cameras = {c.camera_id: c for c in cameras}
        self.max_age_s = float(max_age_s)
        self.interpolate = interpolate
        self.fit_frames = fit_frames
        self.max_reprojection_px = max_reprojection_px
        self.history = history
        self._times: dict[str, list[float]] = {c.camera_id: [] for c in cameras}
        self._pixels: dict[str, list[np.ndarray]] = {c.camera_id: [] for c in cameras}
        self._last_output_s = -math.inf

    def reset(self) -> None:
        for k in self._times:
            self._times[k].clear()
            self._pixels[k].clear()
        self._last_output_s = -math.inf

    def _store(self, cam_id: str, t: float, px: np.ndarray) -> None:
        times, pixels = self._times[cam_id], self._pixels[cam_id]
        k = bisect.bisect_right(times, t)
        times.insert(k, t)
        pixels.insert(k, px)
        if len(times) > self.history:
            del times[0]
            del pixels[0]

    def _other_at(self, cam_id: str, t: float) -> tuple[np.ndarray | None, float, str, str]:
        """The other camera's pixel at time t: (pixel, age_s, mode, reason-if-none)."""
        times, pixels = self._times[cam_id], self._pixels[cam_id]
        if not times:
            return None, math.nan, "", f"no detection from camera {cam_id} yet"
        k = bisect.bisect_right(times, t)      # times[:k] <= t < times[k:]
        before = times[k - 1] if k > 0 else None
        after = times[k] if k < len(times) else None
        if self.interpolate:
            age = min(abs(t - x) for x in (before, after) if x is not None)
        else:
            age = abs(t - times[-1])
        if age > self.max_age_s:
            return None, age, "", (f"camera {cam_id}'s nearest detection is {1e3 * age:.0f} ms "
                                   f"from this frame (max {1e3 * self.max_age_s:.0f} ms)")
        if not self.interpolate:
            return pixels[-1], age, "latest", ""
        if before is not None and after is not None and after - before <= 2 * self.max_age_s:
            f = (t - before) / (after - before) if after > before else 0.0
            return (1 - f) * pixels[k - 1] + f * pixels[k], age, "interpolated", ""
        if after is None:
            # extrapolate forward with a least-squares line through the latest frames whose
            # spacing is within the staleness bound
            idx = [k - 1]
            while (len(idx) < self.fit_frames and idx[-1] > 0
                   and times[idx[-1]] - times[idx[-1] - 1] <= self.max_age_s):
                idx.append(idx[-1] - 1)
            if len(idx) >= 2:
                ts = np.array([times[i] for i in idx])
                ps = np.array([pixels[i] for i in idx])
                tm = ts.mean()
                pm = ps.mean(axis=0)
                vel = ((ts - tm)[:, None] * (ps - pm)).sum(0) / np.sum((ts - tm) ** 2)
                return pm + vel * (t - tm), age, "extrapolated", ""
            return pixels[k - 1], age, "latest", ""
        # no usable pair around t: the nearest frame
        if before is not None and t - before <= after - t:
            return pixels[k - 1], age, "latest", ""
        return pixels[k], age, "latest", ""

    def update(self, camera_id: str, capture_time_s: float,
               detection: object | np.ndarray | None) -> TipEstimate:
        """A new detection of camera ``camera_id`` captured at ``capture_time_s``.

        ``detection`` is a :class:`~ctr_common.vision.detect.MarkerDetection` (only OK ones
        count), a pixel (u, v), or None (nothing detected). Returns the tip at
        ``capture_time_s``, or the reason there is none.
        """
        cam_id = str(camera_id)
        t = float(capture_time_s)
        if cam_id not in self.cameras:
            return TipEstimate(TipStatus.UNKNOWN_CAMERA, t, cam_id,
                               reason=f"camera {cam_id!r} is not one of {sorted(self.cameras)}")
        if detection is None:
            return TipEstimate(TipStatus.NO_DETECTION, t, cam_id, reason="no detection")
        if isinstance(detection, np.ndarray | list | tuple):
            px = np.asarray(detection, dtype=float).reshape(-1)
            why = "" if px.size == 2 and np.all(np.isfinite(px)) else "malformed pixel"
        else:
            ok = bool(getattr(detection, "ok", False))
            cen = getattr(detection, "centroid_px", None)
            status = getattr(detection, "status", None)
            why = "" if ok and cen is not None else (
                f"detection {getattr(status, 'value', status)}: "
                f"{getattr(detection, 'reason', '')}".rstrip(": "))
            px = np.asarray(cen, dtype=float).reshape(-1) if not why else np.zeros(2)
        if why:
            return TipEstimate(TipStatus.NO_DETECTION, t, cam_id, reason=why)
        self._store(cam_id, t, px)
        if t < self._last_output_s:
            # kept for interpolation, but the consumer never sees time go backwards
            return TipEstimate(TipStatus.OUT_OF_ORDER, t, cam_id,
                               reason=f"frame at {t:.4f} s is older than the last estimate "
                                      f"({self._last_output_s:.4f} s)")
        other = next(k for k in self.cameras if k != cam_id)
        opx, age, mode, reason = self._other_at(other, t)
        if opx is None:
            status = TipStatus.WAITING if not self._times[other] else TipStatus.STALE
            return TipEstimate(status, t, cam_id, other_age_s=age, reason=reason)
        tri = triangulate(self.cameras[cam_id], px, self.cameras[other], opx,
                          self.max_reprojection_px)
        quality = float(np.sqrt(np.mean(np.square(tri.reprojection_px))))
        if not tri.ok:
            return TipEstimate(TipStatus.REJECTED, t, cam_id, quality_px=quality,
                               other_age_s=age, mode=mode, reason=tri.reason)
        self._last_output_s = t
        return TipEstimate(TipStatus.OK, t, cam_id, tri.point_m, quality, age, mode)
