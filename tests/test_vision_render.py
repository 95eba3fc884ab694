"""Rendered frames: size, geometry of grid and marker, occlusion order, seeded noise."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from ctr_common.vision.calibrate import CircleGrid, detect_grid
from ctr_common.vision.camera import default_grid_pose, two_orthogonal_cameras
from ctr_common.vision.render import (
    DEFAULT_MARKER_BGR,
    example_robot,
    render_frame,
    render_solution,
)

CAMS = two_orthogonal_cameras()
BACKBONES, DIAMETERS, TIP = example_robot()


def test_frame_format_and_seeded_noise():
    cam = CAMS[0]
    a = render_frame(cam, tip_m=TIP, noise_std=2.0, rng=5)
    b = render_frame(cam, tip_m=TIP, noise_std=2.0, rng=5)
    c = render_frame(cam, tip_m=TIP, noise_std=2.0, rng=6)
    clean = render_frame(cam, tip_m=TIP)
    assert a.shape == (1080, 1920, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    std = np.std(a.astype(float) - clean.astype(float))
    assert 1.5 < std < 2.5


def test_grid_circles_are_where_the_camera_model_puts_them():
    grid, pose = CircleGrid(), default_grid_pose()
    for cam in CAMS:
        found = detect_grid(render_frame(cam, grid_pose=pose, noise_std=2.0), grid)
        assert found is not None
        expected = cam.project(pose.apply(grid.object_points()))
        assert np.max(np.linalg.norm(found - expected, axis=1)) < 0.3


def test_grid_seen_from_behind_is_blank():
    pose = default_grid_pose()
    flipped = type(pose)(pose.R @ np.diag([1.0, -1.0, -1.0]), pose.t)
    assert detect_grid(render_frame(CAMS[0], grid_pose=flipped)) is None


def test_marker_and_tube_sizes_follow_the_projection():
    cam = CAMS[0]
    img = render_frame(cam, backbones=BACKBONES, tube_diameters_m=DIAMETERS, tip_m=TIP,
                       background=(0, 0, 0))
    u, v = np.round(cam.project(TIP[None])[0]).astype(int)
    row = img[v, :, 1].astype(int)
    # marker: lit pixels along the row through the centre ~ its projected diameter
    z = cam.depth(TIP[None])[0]
    width = np.count_nonzero(row[u - 30:u + 30] > 40)
    assert width == pytest.approx(2 * 0.002 * cam.focal_px / z, abs=2)
    # outer tube half-way along its exposed length: a cut across the projected backbone
    k = len(BACKBONES[2]) // 2
    a, b = cam.project(BACKBONES[2][[k - 1, k + 1]])
    n = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    centre = cam.project(BACKBONES[2][k][None])[0]
    s = np.arange(-20.0, 20.0, 0.25)
    pts = np.round(centre + s[:, None] * n).astype(int)
    across = 0.25 * np.count_nonzero(img[pts[:, 1], pts[:, 0], 0] > 60)
    expected = DIAMETERS[2] * cam.focal_px / cam.depth(BACKBONES[2][k][None])[0]
    assert across == pytest.approx(expected, abs=1.5)


def test_nearer_things_hide_farther_ones():
    cam = CAMS[0]
    axis = cam.R[2]                     # optical axis in the world frame
    red = (30, 30, 220)
    # a straight tube passing in front of the marker
    tube = np.array([TIP - 0.01 * cam.R[0], TIP + 0.01 * cam.R[0]]) - 0.01 * axis
    front = render_frame(cam, backbones=[tube], tube_diameters_m=[0.002], tip_m=TIP,
                         marker_bgr=red, background=(0, 0, 0), tube_bgr=[(200, 200, 200)])
    u, v = np.round(cam.project(TIP[None])[0]).astype(int)
    assert abs(int(front[v, u, 2]) - int(front[v, u, 0])) < 20        # grey tube on top
    behind = render_frame(cam, backbones=[tube + 0.02 * axis], tube_diameters_m=[0.002],
                          tip_m=TIP, marker_bgr=red, background=(0, 0, 0),
                          tube_bgr=[(200, 200, 200)])
    assert int(behind[v, u, 2]) - int(behind[v, u, 0]) > 100          # red marker on top


def test_marker_shading_is_centred():
    cam = CAMS[1]
    img = render_frame(cam, tip_m=TIP, background=(0, 0, 0)).astype(float)
    u, v = cam.project(TIP[None])[0]
    g = img[..., 1]
    ys, xs = np.nonzero(g > 0)
    w = g[ys, xs]
    assert np.dot(w, xs) / w.sum() == pytest.approx(u, abs=0.05)
    assert np.dot(w, ys) / w.sum() == pytest.approx(v, abs=0.05)
    assert g.max() > DEFAULT_MARKER_BGR[1] * 0.9


def test_render_solution_uses_tube_backbones():
    sol = SimpleNamespace(tube_backbone=lambda i: BACKBONES[i], tip=TIP)
    a = render_solution(CAMS[0], sol, DIAMETERS)
    b = render_frame(CAMS[0], backbones=BACKBONES, tube_diameters_m=DIAMETERS, tip_m=TIP)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        render_frame(CAMS[0], backbones=BACKBONES, tube_diameters_m=DIAMETERS[:2])


def test_full_scene_is_the_same_for_the_same_seed():
    # (its speed is measured by benchmarks/bench_vision.py: target 1/30 s per 1080p frame)
    cam = CAMS[0]
    kw = dict(backbones=BACKBONES, tube_diameters_m=DIAMETERS, tip_m=TIP,
              grid_pose=default_grid_pose(), noise_std=2.0)
    first = render_frame(cam, rng=0, **kw)
    assert first.shape == (1080, 1920, 3) and first.dtype == np.uint8
    others = [render_frame(cam, rng=k, **kw) for k in range(1, 4)]
    assert all(np.any(o != first) for o in others)
    # the cached background and noise are not changed by rendering on top of them
    np.testing.assert_array_equal(render_frame(cam, rng=0, **kw), first)
