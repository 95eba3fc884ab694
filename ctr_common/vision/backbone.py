"""Robot backbone as a 3D point cloud from two views.

Two sources of matching 2D points: a points file of clicked pixel pairs (the paper's manual
segmentation mode: one row per backbone point, its pixel in camera A and in camera B), or
automatic extraction from frames: the robot's pixels are segmented against a frame of the empty
scene, each view's centreline is traced from the entry point by geodesic distance inside the
segment, and the centreline of A is matched to B's along epipolar lines.

Frames and units: world frame (origin at the entry point, z along insertion), m; pixels are
distorted image pixels (u right, v down).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from ctr_common.vision.camera import CameraModel, Pose
from ctr_common.vision.detect import MarkerDetector
from ctr_common.vision.triangulate import triangulate_points


class BackboneFileError(ValueError):
    """A points file is unreadable or malformed (the message names file and place)."""


# ---------------------------------------------------------------- clicked points
def load_point_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read clicked pixel pairs: (pixels in camera A (N, 2), pixels in camera B (N, 2)).

    JSON: ``{"pairs_px": [[u_a, v_a, u_b, v_b], ...]}`` (optionally ``"cameras": [id_a,
    id_b]``). CSV: a header ``u_a,v_a,u_b,v_b`` then one row per point.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise BackboneFileError(f"{path}: cannot read points file ({exc.strerror})") from exc
    rows: list[list[float]] = []
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BackboneFileError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") \
                from exc
        if not isinstance(data, dict) or "pairs_px" not in data:
            raise BackboneFileError(f"{path}: missing key 'pairs_px'")
        raw = data["pairs_px"]
        if not isinstance(raw, list):
            raise BackboneFileError(f"{path}: key 'pairs_px' must be a list of [u_a, v_a, u_b, "
                                    "v_b]")
        for k, r in enumerate(raw):
            if not isinstance(r, list) or len(r) != 4:
                raise BackboneFileError(f"{path}: pairs_px[{k}] must be [u_a, v_a, u_b, v_b]")
            rows.append(r)
    else:
        reader = csv.reader(text.splitlines())
        header = next(reader, None)
        want = ["u_a", "v_a", "u_b", "v_b"]
        if header is None or [h.strip() for h in header] != want:
            raise BackboneFileError(f"{path}: line 1 must be the header {','.join(want)}")
        for k, r in enumerate(reader, start=2):
            if not r or not "".join(r).strip():
                continue
            if len(r) != 4:
                raise BackboneFileError(f"{path}: line {k} needs 4 values, has {len(r)}")
            rows.append(r)
    try:
        arr = np.array(rows, dtype=float).reshape(-1, 4)
    except ValueError as exc:
        raise BackboneFileError(f"{path}: a pixel value is not a number") from exc
    if not np.all(np.isfinite(arr)):
        raise BackboneFileError(f"{path}: a pixel value is not finite")
    if len(arr) < 2:
        raise BackboneFileError(f"{path}: needs at least 2 point pairs, has {len(arr)}")
    return arr[:, :2], arr[:, 2:]


def save_point_pairs(path: str | Path, pts_a: np.ndarray, pts_b: np.ndarray) -> Path:
    """Write pixel pairs in the JSON (``.json``) or CSV (other suffix) points format."""
    path = Path(path)
    arr = np.hstack([np.asarray(pts_a, float).reshape(-1, 2), np.asarray(pts_b, float)
                     .reshape(-1, 2)])
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps({"pairs_px": arr.tolist()}, indent=1) + "\n")
    else:
        lines = ["u_a,v_a,u_b,v_b"] + [",".join(f"{v:.4f}" for v in r) for r in arr]
        path.write_text("\n".join(lines) + "\n")
    return path


def backbone_from_pairs(cam_a: CameraModel, pts_a: np.ndarray, cam_b: CameraModel,
                        pts_b: np.ndarray, max_reprojection_px: float = 3.0) -> np.ndarray:
    """Triangulate matching pixels of the two cameras: (N, 3) world points, m.

    Pairs whose reprojection error exceeds ``max_reprojection_px`` in either view, or that
    lie behind a camera, are dropped (mismatched clicks).
    """
    X, err, depth = triangulate_points([cam_a, cam_b], [pts_a, pts_b])
    keep = (np.max(err, axis=1) <= max_reprojection_px) & np.all(depth > 0, axis=1)
    return X[keep]


def backbone_from_points_file(cam_a: CameraModel, cam_b: CameraModel, path: str | Path,
                              max_reprojection_px: float = 3.0) -> np.ndarray:
    """:func:`backbone_from_pairs` of a clicked-points file: (N, 3) world points, m."""
    a, b = load_point_pairs(path)
    return backbone_from_pairs(cam_a, a, cam_b, b, max_reprojection_px)


def base_frame_from_backbone(points: np.ndarray, x_hint: Sequence[float] = (1.0, 0.0, 0.0),
                             fit_length_m: float = 0.02) -> Pose:
    """The robot's world frame from a backbone measured in another frame (e.g. the grid's).

    As in the paper, the robot's base is established relative to the calibration grid from
    (clicked) backbone points: ``points`` (N, 3), ordered from the entry point, in a frame F
    (metres). The world origin is the first point (extrapolated to arc length 0), z the
    backbone's tangent there (quadratic fit over the first ``fit_length_m``), x the direction
    ``x_hint`` (in F) made orthogonal to z. Returns the F-to-world pose ``x_world = R x_F + t``,
    e.g. the grid's world pose for :func:`~ctr_common.vision.calibrate.calibrate_extrinsics`.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(pts) < 3:
        raise ValueError("need at least 3 backbone points")
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    use = s <= max(fit_length_m, s[2])
    A = np.column_stack([np.ones(int(use.sum())), s[use], s[use] ** 2])
    coef, *_ = np.linalg.lstsq(A, pts[use], rcond=None)
    origin, ez = coef[0], coef[1] / np.linalg.norm(coef[1])
    ex = np.asarray(x_hint, dtype=float) - np.dot(x_hint, ez) * ez
    if np.linalg.norm(ex) < 1e-6:
        raise ValueError("x_hint is parallel to the insertion axis")
    ex /= np.linalg.norm(ex)
    E = np.column_stack([ex, np.cross(ez, ex), ez])     # world axes in F
    return Pose(E.T, -E.T @ origin)


# ---------------------------------------------------------------- automatic
def segment_robot(image: np.ndarray, background: np.ndarray, threshold: int = 20,
                  open_px: int = 3) -> np.ndarray:
    """uint8 mask (255 = robot) of pixels differing from the empty scene ``background``."""
    diff = cv2.absdiff(image, background).max(axis=2)
    mask = (diff > threshold).astype(np.uint8) * 255
    if open_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px, open_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    return mask


def centreline_2d(mask: np.ndarray, base_px: np.ndarray, step_px: float = 3.0) -> np.ndarray:
    """Ordered centreline (M, 2) px of the segment connected to ``base_px``, from the base.

    Each point is the centroid of the segment's pixels in one band of geodesic distance
    (inside the segment) from the segment pixel nearest to ``base_px``.
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.zeros((0, 2))
    h, w = mask.shape
    idx = -np.ones((h, w), dtype=np.int64)
    idx[ys, xs] = np.arange(len(xs))
    rows, cols, wts = [], [], []
    for dy, dx, c in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, 2**0.5), (1, -1, 2**0.5)):
        y2, x2 = ys + dy, xs + dx
        ok = (y2 < h) & (x2 >= 0) & (x2 < w)
        nb = np.full(len(xs), -1)
        nb[ok] = idx[y2[ok], x2[ok]]
        sel = nb >= 0
        rows.append(np.nonzero(sel)[0])
        cols.append(nb[sel])
        wts.append(np.full(int(sel.sum()), c))
    r, c, wt = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    graph = coo_matrix((wt, (r, c)), shape=(len(xs), len(xs))).tocsr()
    src = int(np.argmin((xs - base_px[0]) ** 2 + (ys - base_px[1]) ** 2))
    dist = dijkstra(graph, directed=False, indices=src)
    good = np.isfinite(dist)
    xs, ys, dist = xs[good], ys[good], dist[good]
    band = (dist / step_px).astype(int)
    n = int(band.max()) + 1
    cnt = np.bincount(band, minlength=n)
    su = np.bincount(band, weights=xs, minlength=n)
    sv = np.bincount(band, weights=ys, minlength=n)
    has = cnt > 0
    return np.column_stack([su[has] / cnt[has], sv[has] / cnt[has]])


def _resample(poly: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    si = np.linspace(0.0, s[-1], n)
    out = np.column_stack([np.interp(si, s, poly[:, 0]), np.interp(si, s, poly[:, 1])])
    return out, si / max(s[-1], 1e-12)


def match_epipolar(cam_a: CameraModel, line_a: np.ndarray, cam_b: CameraModel,
                   line_b: np.ndarray, n_points: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Match ``n_points`` arc-length samples of A's centreline to B's along epipolar lines.

    For each sample the epipolar line in B is intersected with B's centreline; of several
    crossings the one nearest in arc-length fraction wins. Returns matching pixel arrays
    (M, 2), (M, 2) (samples without a crossing are dropped).
    """
    if len(line_a) < 2 or len(line_b) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pa, fa = _resample(line_a, n_points)
    sb = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line_b, axis=0), axis=1))])
    fb = sb / max(sb[-1], 1e-12)
    R = cam_b.R @ cam_a.R.T
    t = cam_b.t - R @ cam_a.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    xa = np.column_stack([cam_a.undistort_normalized(pa), np.ones(len(pa))])
    xb = np.column_stack([cam_b.undistort_normalized(line_b), np.ones(len(line_b))])
    out_a, out_b = [], []
    for k in range(len(pa)):
        lb = E @ xa[k]
        d = xb @ lb / np.linalg.norm(lb[:2])
        cross = np.nonzero(np.sign(d[:-1]) != np.sign(d[1:]))[0]
        if len(cross) == 0:
            continue
        f = d[cross] / (d[cross] - d[cross + 1])
        frac = fb[cross] + f * (fb[cross + 1] - fb[cross])
        j = int(np.argmin(np.abs(frac - fa[k])))
        i = cross[j]
        out_a.append(pa[k])
        out_b.append(line_b[i] + f[j] * (line_b[i + 1] - line_b[i]))
    return np.array(out_a).reshape(-1, 2), np.array(out_b).reshape(-1, 2)


# A view's centreline must end at the tip marker: within this many pixels of the disc cut out
# around it (about 13 mm at the simulated rig's 3.9 px/mm). A line that ends farther misses
# part of the robot, and its arc-length fractions then match the other view's line at the
# wrong crossings of the epipolar lines (docs/benchmarks.md, "Vision").
MAX_SHORT_PX = 50.0


class ViewCentreline(NamedTuple):
    """One view's centreline (M, 2) px, ordered from the entry point; the tip marker's centre
    (2,) px or None; and ``short_px``, how far the line ends from the disc cut out around the
    marker (px; NaN without a marker or a line)."""

    line_px: np.ndarray
    marker_px: np.ndarray | None
    short_px: float

    def reaches_marker(self, max_short_px: float = MAX_SHORT_PX) -> str:
        """"" when the line ends at the marker, else why not."""
        if self.marker_px is None:
            return "the tip marker is not seen"
        if len(self.line_px) < 2:
            return f"{len(self.line_px)} centreline points found"
        if not self.short_px <= max_short_px:
            return (f"the centreline ends {self.short_px:.1f} px short of the tip marker "
                    f"(at most {max_short_px:g}): part of the robot is not seen")
        return ""


def view_centreline(cam: CameraModel, image: np.ndarray, background: np.ndarray,
                    base_m: Sequence[float] = (0.0, 0.0, 0.0), threshold: int = 20,
                    detector: MarkerDetector | None = None) -> ViewCentreline:
    """One view's part of :func:`backbone_from_images`: the robot's centreline ordered from the
    projection of ``base_m`` (m, world; where the robot enters), the tip marker's centre, and
    how far short of the marker the line ends (:class:`ViewCentreline`). The marker (found
    with ``detector``, default :class:`MarkerDetector`) is cut out of the segment, so the line
    ends at the last tube."""
    detector = detector or MarkerDetector()
    base = np.asarray(base_m, dtype=float).reshape(1, 3)
    mask = segment_robot(image, background, threshold)
    det = detector.detect(image)
    marker, r = None, 0
    if det.ok and det.centroid_px is not None:
        r = int(np.ceil(np.sqrt(det.area_px / np.pi))) + 3
        c = np.round(det.centroid_px).astype(int)
        cv2.circle(mask, (int(c[0]), int(c[1])), r, 0, -1)
        marker = np.asarray(det.centroid_px, dtype=float)
    line = centreline_2d(mask, cam.project(base)[0])
    short = (float(np.linalg.norm(line[-1] - marker)) - r
             if marker is not None and len(line) else math.nan)
    return ViewCentreline(line, marker, short)


def backbone_from_views(cam_a: CameraModel, line_a: np.ndarray, marker_a: np.ndarray | None,
                        cam_b: CameraModel, line_b: np.ndarray, marker_b: np.ndarray | None,
                        n_points: int = 40, max_reprojection_px: float = 3.0) -> np.ndarray:
    """The two-view part of :func:`backbone_from_images`: the centrelines matched along
    epipolar lines and triangulated, (N, 3) world points, m, from the base; when both views
    see the marker, its triangulated centre ends the backbone."""
    pa, pb = match_epipolar(cam_a, line_a, cam_b, line_b, n_points)
    if marker_a is not None and marker_b is not None:
        pa = np.vstack([pa, np.asarray(marker_a, float)[None]])
        pb = np.vstack([pb, np.asarray(marker_b, float)[None]])
    if len(pa) == 0:
        return np.zeros((0, 3))
    return backbone_from_pairs(cam_a, pa, cam_b, pb, max_reprojection_px)


def backbone_from_images(cam_a: CameraModel, image_a: np.ndarray, background_a: np.ndarray,
                         cam_b: CameraModel, image_b: np.ndarray, background_b: np.ndarray,
                         base_m: Sequence[float] = (0.0, 0.0, 0.0), n_points: int = 40,
                         threshold: int = 20, max_reprojection_px: float = 3.0,
                         detector: MarkerDetector | None = None) -> np.ndarray:
    """Backbone (N, 3) world points, m, ordered from the base, found automatically in a pair
    of frames.

    ``background_*`` are frames of the same views without the robot; ``base_m`` is the point
    where the robot enters (the world origin), used to start and orient each centreline. The
    tip marker (found with ``detector``, default :class:`MarkerDetector`) is cut out of the
    segments and, when both views see it, its triangulated centre ends the backbone.
    """
    detector = detector or MarkerDetector()
    line_a, mark_a, _ = view_centreline(cam_a, image_a, background_a, base_m, threshold,
                                        detector)
    line_b, mark_b, _ = view_centreline(cam_b, image_b, background_b, base_m, threshold,
                                        detector)
    return backbone_from_views(cam_a, line_a, mark_a, cam_b, line_b, mark_b, n_points,
                               max_reprojection_px)
