"""Backbone point clouds: clicked pairs from files, and automatic extraction from frames."""

from __future__ import annotations

import numpy as np
import pytest

from ctr_common.vision.backbone import (
    BackboneFileError,
    backbone_from_images,
    backbone_from_pairs,
    backbone_from_points_file,
    backbone_from_views,
    base_frame_from_backbone,
    load_point_pairs,
    save_point_pairs,
    view_centreline,
)
from ctr_common.vision.camera import default_grid_pose, two_orthogonal_cameras
from ctr_common.vision.render import example_robot, render_frame

CAMS = two_orthogonal_cameras()
BACKBONES, DIAMETERS, TIP = example_robot()
DENSE = example_robot(5000)[0][0]


def _distance_to_backbone(points: np.ndarray) -> np.ndarray:
    return np.min(np.linalg.norm(points[:, None, :] - DENSE[None], axis=2), axis=1)


@pytest.mark.parametrize("suffix", [".json", ".csv"])
def test_clicked_pairs_file_gives_the_backbone(tmp_path, suffix):
    truth = BACKBONES[0][::10]
    rng = np.random.default_rng(0)
    a = CAMS[0].project(truth) + rng.normal(0, 0.5, (len(truth), 2))   # clicking accuracy
    b = CAMS[1].project(truth) + rng.normal(0, 0.5, (len(truth), 2))
    path = save_point_pairs(tmp_path / f"clicks{suffix}", a, b)
    la, lb = load_point_pairs(path)
    np.testing.assert_allclose(la, a, atol=1e-3)
    np.testing.assert_allclose(lb, b, atol=1e-3)
    pts = backbone_from_points_file(CAMS[0], CAMS[1], path)
    assert pts.shape == truth.shape
    assert np.max(np.linalg.norm(pts - truth, axis=1)) < 0.5e-3


def test_mismatched_clicks_are_dropped():
    truth = BACKBONES[0][::20]
    a, b = CAMS[0].project(truth), CAMS[1].project(truth)
    b[3, 0] += 40.0                       # clicked the wrong place in camera B (along z)
    pts = backbone_from_pairs(CAMS[0], a, CAMS[1], b)
    assert len(pts) == len(truth) - 1
    assert np.max(np.linalg.norm(pts - np.delete(truth, 3, axis=0), axis=1)) < 1e-6


@pytest.mark.parametrize(("name", "text", "message"), [
    ("p.json", '{"pairs": []}', "missing key 'pairs_px'"),
    ("p.json", '{"pairs_px": [[1, 2, 3]]}', r"pairs_px\[0\]"),
    ("p.json", '{"pairs_px": [[1, 2, 3, 4]]}', "at least 2"),
    ("p.json", "{", "not valid JSON"),
    ("p.csv", "a,b\n1,2\n", "header u_a,v_a,u_b,v_b"),
    ("p.csv", "u_a,v_a,u_b,v_b\n1,2,3,4\n1,2,3\n", "line 3 needs 4 values"),
    ("p.csv", "u_a,v_a,u_b,v_b\n1,2,3,4\n1,x,3,4\n", "not a number"),
])
def test_broken_points_files(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(BackboneFileError, match=message) as exc:
        load_point_pairs(path)
    assert str(path) in str(exc.value)
    with pytest.raises(BackboneFileError, match="cannot read"):
        load_point_pairs(tmp_path / "missing.json")


def test_backbone_found_automatically_in_rendered_frames():
    kw = dict(grid_pose=default_grid_pose(), noise_std=2.0)
    frames = [render_frame(c, backbones=BACKBONES, tube_diameters_m=DIAMETERS, tip_m=TIP,
                           rng=1, **kw) for c in CAMS]
    empty = [render_frame(c, rng=2, **kw) for c in CAMS]
    pts = backbone_from_images(CAMS[0], frames[0], empty[0], CAMS[1], frames[1], empty[1])
    d = _distance_to_backbone(pts)
    print(f"automatic backbone: {len(pts)} points, mean {1e3 * d.mean():.3f} mm, "
          f"max {1e3 * d.max():.3f} mm from the true centreline")
    assert len(pts) >= 30
    assert d.mean() < 0.2e-3 and d.max() < 0.5e-3
    # ordered from the entry point to the tip, and covering the whole robot
    assert np.linalg.norm(pts[0]) < 5e-3
    assert np.linalg.norm(pts[-1] - TIP) < 0.3e-3
    assert np.all(np.diff(pts[:, 2]) > 0)
    # no robot: nothing found
    none = backbone_from_images(CAMS[0], empty[0], empty[0], CAMS[1], empty[1], empty[1])
    assert none.shape == (0, 3)


def test_a_view_whose_centreline_stops_short_of_the_marker_says_so():
    """Whole robot: each view's line ends 1-2 px from the disc cut out around the marker. The
    innermost tube's last 30 mm unseen (not rendered, as when it is lost against the
    background) while the marker stays at the tip: the line ends far short of it, and the view
    says so, where the old check (the backbone's last point against the marker it was given)
    could not."""
    kw = dict(grid_pose=default_grid_pose(), noise_std=2.0)
    empty = [render_frame(c, rng=2, **kw) for c in CAMS]
    whole = [view_centreline(c, render_frame(c, backbones=BACKBONES, tube_diameters_m=DIAMETERS,
                                             tip_m=TIP, rng=1, **kw), e)
             for c, e in zip(CAMS, empty, strict=True)]
    inner = BACKBONES[0]                             # innermost first: it reaches the tip
    to_tip = np.cumsum(np.linalg.norm(np.diff(inner, axis=0), axis=1)[::-1])[::-1]
    lost = [inner[:-1][to_tip > 0.030], *BACKBONES[1:]]  # its last 30 mm unseen
    cut = [view_centreline(c, render_frame(c, backbones=lost, tube_diameters_m=DIAMETERS,
                                           tip_m=TIP, rng=1, **kw), e)
           for c, e in zip(CAMS, empty, strict=True)]
    print("short of the marker (px): whole", [round(v.short_px, 1) for v in whole],
          "; 30 mm of the inner tube unseen", [round(v.short_px, 1) for v in cut])
    assert all(v.reaches_marker() == "" and v.short_px < 4.0 for v in whole)
    assert all(v.reaches_marker(max_short_px=4.0) == "" for v in whole)
    assert any("short of the tip marker" in v.reaches_marker() for v in cut)
    # the backbone built from the short lines still ends at the marker: no 3-D check sees it
    pts = backbone_from_views(CAMS[0], cut[0].line_px, cut[0].marker_px, CAMS[1],
                              cut[1].line_px, cut[1].marker_px)
    assert np.linalg.norm(pts[-1] - TIP) < 0.3e-3


def test_robot_base_relative_to_the_grid_from_clicked_points():
    """The paper's manual mode: cameras posed by the grid (world unknown), clicked backbone
    points give the robot's base, hence the grid's world pose."""
    from ctr_common.vision.calibrate import calibrate_extrinsics
    from ctr_common.vision.camera import Pose, rotation_angle_deg

    grid_pose = default_grid_pose()
    frames = {c.camera_id: [render_frame(c, grid_pose=grid_pose, noise_std=2.0, rng=k)
                            for k in range(10)] for c in CAMS}
    in_grid = [calibrate_extrinsics(c, frames[c.camera_id], Pose.identity(), n_poses=10,
                                    min_poses=5).camera for c in CAMS]
    rng = np.random.default_rng(5)
    truth = BACKBONES[0][::2]
    a = CAMS[0].project(truth) + rng.normal(0, 0.3, (len(truth), 2))
    b = CAMS[1].project(truth) + rng.normal(0, 0.3, (len(truth), 2))
    pts_grid = backbone_from_pairs(in_grid[0], a, in_grid[1], b)
    # the grid's x axis, seen in the grid frame, fixes the rotation about the insertion axis
    x_hint = grid_pose.R.T @ np.array([1.0, 0.0, 0.0])
    est = base_frame_from_backbone(pts_grid, x_hint=x_hint, fit_length_m=0.03)
    base_in_grid = grid_pose.inverse().apply(np.zeros((1, 3)))[0]
    est_base = est.inverse().apply(np.zeros((1, 3)))[0]
    angle = rotation_angle_deg(est.R, grid_pose.R)
    print(f"robot base from clicks: {1e3 * np.linalg.norm(est_base - base_in_grid):.3f} mm, "
          f"{angle:.3f} deg")
    assert np.linalg.norm(est_base - base_in_grid) < 0.5e-3
    assert angle < 1.0
