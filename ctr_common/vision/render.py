"""Rendered camera frames that stand in for the real cameras in simulation.

A frame shows, far to near (painter's order by depth along the optical axis): a background,
the asymmetric circle grid at its world pose (each circle's outline projected through the
lens model, so circles become the true perspective ellipses), every tube's exposed backbone as
a thick polyline of its projected outer diameter, and a shaded spherical tip marker. Sensor
noise (Gaussian, seeded) and an optional linear motion blur finish it. Units: world points in
m (world frame: origin at the entry point, z along insertion), pixels for image quantities.

Lighting is a ring light on the camera (light along the optical axis) by default: shading is
then symmetric about the marker's centre and does not bias a centroid.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from ctr_common.vision.camera import CameraModel, Pose
from ctr_common.vision.grid import CircleGrid

DEFAULT_MARKER_BGR = (40, 190, 40)          # saturated green
TUBE_BGR = ((150, 150, 152), (172, 171, 170), (192, 190, 188), (205, 205, 205))
_SHIFT = 4                                  # sub-pixel bits for cv2 drawing
_SCALE = 1 << _SHIFT
_CHUNK = 6                                  # backbone segments per depth-sorted piece
_NOISE_PAD = 64


#: how the simulated marker of each detector colour looks (BGR, fully lit)
MARKER_BGR = {"green": (40, 190, 40), "red": (40, 40, 210), "blue": (210, 90, 30),
              "orange": (20, 120, 240)}


@functools.lru_cache(maxsize=8)
def _default_background(width: int, height: int) -> np.ndarray:
    """A soft vertical grey-blue gradient with a faint vignette (read-only, cached)."""
    v = np.linspace(0.0, 1.0, height)[:, None]
    u = np.linspace(-1.0, 1.0, width)[None, :]
    base = 62.0 + 30.0 * v - 10.0 * (u**2 + (2 * v - 1) ** 2)
    img = np.stack([base + 10.0, base + 4.0, base], axis=2)
    out = np.clip(img, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=4)
def _noise_bank(height: int, width3: int, std_x100: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + std_x100)
    bank = rng.normal(0.0, std_x100 / 100.0, (height + _NOISE_PAD, width3 + _NOISE_PAD))
    out = np.round(bank).astype(np.int16)
    out.setflags(write=False)
    return out


def _to_fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * _SCALE).astype(np.int32)


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _grid_items(camera: CameraModel, grid: CircleGrid, pose: Pose) -> list[tuple[float, Any]]:
    """The board and its circles as one draw item (depth, callable)."""
    corners = grid.board_corners()
    edges = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        for f in np.linspace(0.0, 1.0, 12, endpoint=False):
            edges.append(a + f * (b - a))
    board_w = pose.apply(np.array(edges))
    n_seg = 40
    ang = np.linspace(0.0, 2 * math.pi, n_seg, endpoint=False)
    ring = 0.5 * grid.circle_diameter_m * np.column_stack([np.cos(ang), np.sin(ang),
                                                           np.zeros(n_seg)])
    centres = grid.object_points()
    circles_w = pose.apply((centres[:, None, :] + ring[None, :, :]).reshape(-1, 3))
    pts_w = np.vstack([board_w, circles_w])
    if np.any(camera.depth(pts_w) <= 1e-3):
        return []
    px = camera.project(pts_w)
    board_px = _to_fixed(px[: len(board_w)])
    circ_px = _to_fixed(px[len(board_w):]).reshape(len(centres), n_seg, 2)
    # a grid seen from behind shows the board's back: draw it blank
    normal_cam = camera.R @ pose.R[:, 2]
    front = float(np.dot(normal_cam, camera.to_camera(pose.t[None])[0])) > 0.0
    depth = float(np.mean(camera.depth(board_w)))

    def draw(img: np.ndarray) -> None:
        cv2.fillPoly(img, [board_px], (232, 234, 236), cv2.LINE_AA, _SHIFT)
        if front:
            cv2.fillPoly(img, list(circ_px), (28, 28, 30), cv2.LINE_AA, _SHIFT)

    return [(depth, draw)]


def _visible_sections(backbones: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Each tube's part not covered by the next outer tube (tubes innermost first)."""
    out = []
    for i, bb in enumerate(backbones):
        bb = np.asarray(bb, dtype=float).reshape(-1, 3)
        start = 0
        if i + 1 < len(backbones) and len(backbones[i + 1]) > 0 and len(bb) > 0:
            end_outer = np.asarray(backbones[i + 1], dtype=float).reshape(-1, 3)[-1]
            start = int(np.argmin(np.sum((bb - end_outer) ** 2, axis=1)))
        out.append(bb[start:])
    return out


def _tube_items(camera: CameraModel, backbones: Sequence[np.ndarray],
                diameters: Sequence[float], tip: np.ndarray | None, marker_radius: float,
                colours: Sequence[tuple[int, int, int]]) -> list[tuple[float, Any]]:
    items: list[tuple[float, Any]] = []
    fx = camera.K[0, 0]
    for i, sec in enumerate(_visible_sections(backbones)):
        if tip is not None and len(sec):
            sec = sec[np.sum((sec - tip) ** 2, axis=1) > marker_radius**2]
        if len(sec) < 2:
            continue
        depth = camera.depth(sec)
        if np.any(depth <= 1e-3):
            keep = depth > 1e-3
            sec, depth = sec[keep], depth[keep]
            if len(sec) < 2:
                continue
        px = _to_fixed(camera.project(sec))
        colour = colours[min(i, len(colours) - 1)]
        hi = tuple(min(255, int(c * 1.18 + 12)) for c in colour)
        for k in range(0, len(sec) - 1, _CHUNK):
            sl = slice(k, min(k + _CHUNK, len(sec) - 1) + 1)
            d = float(np.mean(depth[sl]))
            # cv2 draws a line of thickness t about t + 2 px wide
            thick = max(1, round(fx * float(diameters[i]) / d) - 2)
            piece = px[sl]

            def draw(img: np.ndarray, piece: np.ndarray = piece, thick: int = thick,
                     colour: tuple = colour, hi: tuple = hi) -> None:
                cv2.polylines(img, [piece], False, colour, thick, cv2.LINE_AA, _SHIFT)
                if thick >= 3:
                    cv2.polylines(img, [piece], False, hi, max(1, thick // 3), cv2.LINE_AA,
                                  _SHIFT)

            items.append((d, draw))
    return items


def _marker_item(camera: CameraModel, tip: np.ndarray, radius_m: float,
                 bgr: tuple[int, int, int], light_cam: np.ndarray, ambient: float
                 ) -> list[tuple[float, Any]]:
    pc = camera.to_camera(tip[None])[0]
    if pc[2] <= radius_m:
        return []
    uv = camera.project(tip[None])[0]
    # apparent radius: the sphere's angular radius through the local lens magnification
    r_px = camera.K[0, 0] * radius_m / math.sqrt(pc[2] ** 2 - radius_m**2)
    eps = 1e-4
    shifted = camera.project((tip + eps * camera.R[0])[None])[0]
    r_px *= np.linalg.norm(shifted - uv) / (camera.K[0, 0] * eps / pc[2])
    light = np.asarray(light_cam, dtype=float)
    light = light / np.linalg.norm(light)
    colour = np.asarray(bgr, dtype=np.float32)

    def draw(img: np.ndarray) -> None:
        h, w = img.shape[:2]
        x0, x1 = math.floor(uv[0] - r_px - 2), math.ceil(uv[0] + r_px + 2) + 1
        y0, y1 = math.floor(uv[1] - r_px - 2), math.ceil(uv[1] + r_px + 2) + 1
        cx0, cx1, cy0, cy1 = max(x0, 0), min(x1, w), max(y0, 0), min(y1, h)
        if cx0 >= cx1 or cy0 >= cy1:
            return
        xs = np.arange(cx0, cx1, dtype=np.float32)[None, :] - uv[0]
        ys = np.arange(cy0, cy1, dtype=np.float32)[:, None] - uv[1]
        dist = np.sqrt(xs**2 + ys**2)
        alpha = np.clip(r_px - dist + 0.5, 0.0, 1.0)[..., None]
        q2 = np.clip((xs**2 + ys**2) / r_px**2, 0.0, 1.0)
        nz = np.sqrt(1.0 - q2)
        # outward normal in the camera frame: (x, y, -nz) (facing the camera)
        lam = np.clip(xs / r_px * light[0] + ys / r_px * light[1] - nz * light[2], 0.0, 1.0)
        shade = (ambient + (1.0 - ambient) * lam)[..., None]
        spec = (0.35 * lam**40)[..., None] * 255.0
        col = np.clip(colour * shade + spec, 0.0, 255.0)
        patch = img[cy0:cy1, cx0:cx1].astype(np.float32)
        img[cy0:cy1, cx0:cx1] = (alpha * col + (1.0 - alpha) * patch + 0.5).astype(np.uint8)

    # depth key of the sphere's front surface: a tube that merely enters it from the side
    # (centre depth) is drawn first and hidden by the sphere, one coming from the front is not
    return [(float(pc[2]) - radius_m, draw)]


def _motion_blur(img: np.ndarray, length_px: float, angle_deg: float,
                 box: tuple[int, int, int, int] | None) -> None:
    n = max(3, math.ceil(length_px) | 1)
    kernel = np.zeros((n, n), np.float32)
    c = (n - 1) / 2
    a = math.radians(angle_deg)
    for s in np.linspace(-length_px / 2, length_px / 2, 4 * n):
        kernel[round(c + s * math.sin(a)), round(c + s * math.cos(a))] += 1.0
    kernel /= kernel.sum()
    h, w = img.shape[:2]
    x0, y0, x1, y1 = box if box is not None else (0, 0, w, h)
    pad = n
    x0, y0, x1, y1 = max(0, x0 - pad), max(0, y0 - pad), min(w, x1 + pad), min(h, y1 + pad)
    if x0 < x1 and y0 < y1:
        roi = img[y0:y1, x0:x1]
        roi[...] = cv2.filter2D(roi, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def render_frame(camera: CameraModel, *, backbones: Sequence[np.ndarray] = (),
                 tube_diameters_m: Sequence[float] = (), tip_m: np.ndarray | None = None,
                 marker_radius_m: float = 0.002,
                 marker_bgr: tuple[int, int, int] = DEFAULT_MARKER_BGR,
                 grid_pose: Pose | None = None, grid: CircleGrid | None = None,
                 background: np.ndarray | tuple[int, int, int] | None = None,
                 noise_std: float = 0.0, rng: np.random.Generator | int | None = 0,
                 motion_blur_px: float = 0.0, motion_blur_angle_deg: float = 0.0,
                 tube_bgr: Sequence[tuple[int, int, int]] = TUBE_BGR,
                 light_cam: Sequence[float] = (0.0, 0.0, -1.0),
                 ambient: float = 0.45) -> np.ndarray:
    """One BGR uint8 frame of size ``camera.image_size`` (e.g. 1920 x 1080).

    Args:
        camera: the camera (intrinsics, distortion, world-to-camera pose).
        backbones: per tube (innermost first) its exposed centreline, (N, 3) world m
            (``Solution.tube_backbone(i)``). Each tube is drawn where the next outer one does
            not cover it; backbone points inside the marker are not drawn.
        tube_diameters_m: outer diameter of each tube, m (``Robot.tubes[i].outer_diameter_m``).
        tip_m: marker centre (world, m); None draws no marker.
        marker_radius_m: marker sphere radius, m.
        marker_bgr: marker colour (fully lit), BGR.
        grid_pose: grid-to-world pose of the circle grid; None draws no grid.
        grid: grid geometry (default 4 x 11, 10 mm spacing).
        background: a (H, W, 3) uint8 image, a BGR colour, or None for a soft gradient.
        noise_std: standard deviation of additive Gaussian sensor noise, grey levels.
        rng: generator or seed choosing the noise realisation (reproducible per seed).
        motion_blur_px: length of a linear blur of the moving parts (robot, marker), px.
        motion_blur_angle_deg: direction of the blur in the image (0 = along u).
        tube_bgr: tube colours, innermost first.
        light_cam: unit direction from the marker towards the light, camera frame (default
            -z: the light sits on the camera).
        ambient: ambient share of the marker's shading, 0..1.
    """
    w, h = camera.image_size
    if background is None:
        img = _default_background(w, h).copy()
    elif isinstance(background, np.ndarray):
        if background.shape != (h, w, 3) or background.dtype != np.uint8:
            raise ValueError(f"background must be uint8 of shape {(h, w, 3)}")
        img = background.copy()
    else:
        img = np.empty((h, w, 3), np.uint8)
        img[...] = np.asarray(background, dtype=np.uint8)
    if len(backbones) != len(tube_diameters_m):
        raise ValueError(f"{len(backbones)} backbones but {len(tube_diameters_m)} diameters")
    tip = None if tip_m is None else np.asarray(tip_m, dtype=float).reshape(3)
    items: list[tuple[float, Any]] = []
    if grid_pose is not None:
        items += _grid_items(camera, grid or CircleGrid(), grid_pose)
    n_static = len(items)
    items += _tube_items(camera, backbones, tube_diameters_m, tip, marker_radius_m, tube_bgr)
    if tip is not None:
        items += _marker_item(camera, tip, marker_radius_m, marker_bgr,
                              np.asarray(light_cam, dtype=float), ambient)
    dynamic = n_static < len(items)
    for _, draw in sorted(items, key=lambda it: -it[0]):
        draw(img)
    if motion_blur_px > 0 and dynamic:
        pts = [np.asarray(b, dtype=float).reshape(-1, 3) for b in backbones]
        if tip is not None:
            pts.append(tip[None])
        allp = np.vstack(pts)
        allp = allp[camera.depth(allp) > 1e-3]
        box = None
        if len(allp):
            px = camera.project(allp)
            pad = int(0.02 * camera.K[0, 0])
            box = (int(px[:, 0].min()) - pad, int(px[:, 1].min()) - pad,
                   int(px[:, 0].max()) + pad, int(px[:, 1].max()) + pad)
        _motion_blur(img, motion_blur_px, motion_blur_angle_deg, box)
    if noise_std > 0:
        bank = _noise_bank(h, 3 * w, round(noise_std * 100))
        oy, ox = _rng(rng).integers(0, _NOISE_PAD, 2)
        flat = img.reshape(h, 3 * w)
        flat[...] = cv2.add(flat, bank[oy:oy + h, ox:ox + 3 * w], dtype=cv2.CV_8U)
    return img


def render_solution(camera: CameraModel, solution: Any, outer_diameters_m: Sequence[float],
                    **kwargs: Any) -> np.ndarray:
    """:func:`render_frame` of a mechanics ``Solution`` (its tube backbones and tip).

    ``outer_diameters_m`` come from ``[t.outer_diameter_m for t in robot.tubes]``.
    """
    n = len(outer_diameters_m)
    return render_frame(camera, backbones=[solution.tube_backbone(i) for i in range(n)],
                        tube_diameters_m=outer_diameters_m, tip_m=solution.tip, **kwargs)


def example_robot(n_points: int = 200, lateral_m: float = 0.012
                  ) -> tuple[list[np.ndarray], list[float], np.ndarray]:
    """A three-tube robot shaped as a planar arc plus a small lateral bend, for tests and
    benchmarks: (backbones innermost first, outer diameters in m (khadem2019), tip in m).

    The arc leaves the entry point along z and ends at the start configuration's tip,
    about (0.07, 0.012, 0.106) m in the world frame.
    """
    theta_end = 2.0 * math.atan2(0.07, 0.106)
    radius = 0.106 / math.sin(theta_end)
    th = np.linspace(0.0, theta_end, n_points)
    bb = np.column_stack([radius * (1 - np.cos(th)), lateral_m * (th / theta_end) ** 2,
                          radius * np.sin(th)])
    ends = (n_points - 1, int(0.65 * n_points), int(0.3 * n_points))
    return [bb[: e + 1] for e in ends], [1.10e-3, 1.80e-3, 2.20e-3], bb[-1].copy()
