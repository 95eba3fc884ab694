"""Circle-grid calibration on rendered frames: the true camera must come back."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ctr_common.vision.calibrate import (
    CalibrationError,
    CircleGrid,
    average_rotations,
    calibrate_extrinsics,
    calibrate_intrinsics,
    image_coverage,
    startup_extrinsics,
)
from ctr_common.vision.camera import (
    CameraModel,
    Pose,
    default_grid_pose,
    rotation_angle_deg,
    two_orthogonal_cameras,
)
from ctr_common.vision.render import example_robot, render_frame
from services.cli import main as ctr

CAMS = two_orthogonal_cameras()
GRID_POSE = default_grid_pose()


def _startup_frames(cam: CameraModel, n: int = 30, seed: int = 0, **kw) -> list[np.ndarray]:
    backbones, diameters, tip = example_robot()
    return [render_frame(cam, backbones=backbones, tube_diameters_m=diameters, tip_m=tip,
                         grid_pose=GRID_POSE, noise_std=2.0, rng=seed + k, **kw)
            for k in range(n)]


def _intrinsic_views(cam: CameraModel, n: int = 16, seed: int = 3) -> list[np.ndarray]:
    """Frames of the grid held at varied poses in front of a camera at the world origin."""
    at_origin = cam.with_pose(np.eye(3), np.zeros(3))
    grid = CircleGrid()
    centre = grid.object_points().mean(axis=0)
    rng = np.random.default_rng(seed)
    frames: list[np.ndarray] = []
    while len(frames) < n:
        z = rng.uniform(0.16, 0.28)
        u, v = rng.uniform([300, 200], [1620, 880])
        p = np.array([(u - cam.K[0, 2]) / cam.K[0, 0] * z, (v - cam.K[1, 2]) / cam.K[1, 1] * z,
                      z])
        rv = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-3, 3)])
        R = cv2.Rodrigues(rv)[0]
        pose = Pose(R, p - R @ centre)
        pts = at_origin.project(pose.apply(grid.board_corners()))
        if R[:, 2] @ p <= 0 or not np.all(at_origin.in_image(pts, margin_px=5)):
            continue                    # seen from behind, or not fully in the image
        frames.append(render_frame(at_origin, grid_pose=pose, noise_std=2.0, rng=len(frames)))
    return frames


def _pose_errors(est: CameraModel, true: CameraModel) -> tuple[float, float]:
    return (float(np.linalg.norm(est.centre_m - true.centre_m)),
            rotation_angle_deg(est.R, true.R))


@pytest.mark.parametrize("index", [0, 1])
def test_startup_extrinsics_recover_the_camera_pose(index):
    true = CAMS[index]
    unknown_pose = true.with_pose(np.eye(3), np.zeros(3))
    res = calibrate_extrinsics(unknown_pose, _startup_frames(true), GRID_POSE)
    pos_err, rot_err = _pose_errors(res.camera, true)
    print(f"camera {true.camera_id}: pose error {1e3 * pos_err:.3f} mm, {rot_err:.4f} deg, "
          f"PnP rms {res.reprojection_rms_px:.3f} px")
    assert res.n_used == 30 and res.n_skipped == 0
    assert pos_err < 0.5e-3
    assert rot_err < 0.05
    assert res.reprojection_rms_px < 0.3


def test_rendered_startup_calibration_of_the_rig_finds_each_camera():
    """What the camera service runs at start-up in simulation: the rig camera's pose from
    rendered grid frames, starting from an unknown pose (so the answer is the fit's)."""
    for true in CAMS:
        res = startup_extrinsics(true, n_poses=12, seed=5)
        pos_err, rot_err = _pose_errors(res.camera, true)
        assert res.n_used == 12 and pos_err < 0.5e-3 and rot_err < 0.05, (pos_err, rot_err)
        assert res.describe().startswith("circle grid, 12 poses (0 frames skipped), spread ")


def test_intrinsics_then_extrinsics_recover_the_camera():
    true = CAMS[0]
    res = calibrate_intrinsics(_intrinsic_views(true))
    print(f"intrinsics: rms {res.rms_px:.3f} px, coverage {res.coverage:.2f}, "
          f"fx {res.K[0, 0]:.1f} (true {true.K[0, 0]:.1f})")
    assert res.n_used == 16 and res.n_skipped == 0
    assert res.rms_px < 0.3
    assert res.coverage > 0.4
    np.testing.assert_allclose(np.diag(res.K)[:2], np.diag(true.K)[:2], rtol=3e-3)
    np.testing.assert_allclose(res.K[:2, 2], true.K[:2, 2], atol=3.0)
    # the calibrated lens maps the workspace to the same pixels (within a fraction of a pixel)
    calibrated = CameraModel("0", res.K, res.dist, res.image_size, true.R, true.t)
    pts = np.asarray(example_robot()[2]) + np.random.default_rng(0).uniform(-0.03, 0.03,
                                                                            (100, 3))
    assert np.max(np.linalg.norm(calibrated.project(pts) - true.project(pts), axis=1)) < 0.5
    ext = calibrate_extrinsics(calibrated, _startup_frames(true), GRID_POSE)
    pos_err, rot_err = _pose_errors(ext.camera, true)
    print(f"calibrated intrinsics: pose error {1e3 * pos_err:.3f} mm, {rot_err:.4f} deg")
    assert pos_err < 0.5e-3
    assert rot_err < 0.05


def test_frames_without_the_grid_are_skipped_and_counted():
    true = CAMS[1]
    frames = _startup_frames(true, 12)
    no_grid = render_frame(true, noise_std=2.0)
    black = np.zeros_like(no_grid)
    mixed = [frames[0], no_grid, black, *frames[1:6], no_grid, *frames[6:]]
    res = calibrate_extrinsics(true.with_pose(np.eye(3), np.zeros(3)), mixed, GRID_POSE,
                               n_poses=10, min_poses=10)
    assert res.n_used == 10 and res.n_skipped == 3
    pos_err, rot_err = _pose_errors(res.camera, true)
    assert pos_err < 0.5e-3 and rot_err < 0.05
    with pytest.raises(CalibrationError, match=r"found in 4 frames \(2 skipped\)"):
        calibrate_extrinsics(true, [no_grid, *frames[:4], black], GRID_POSE, min_poses=10)
    with pytest.raises(CalibrationError, match="grid found in 0 frames"):
        calibrate_intrinsics([no_grid, black])


def test_average_rotations_is_the_chordal_mean():
    rng = np.random.default_rng(1)
    R0 = cv2.Rodrigues(rng.normal(size=3))[0]
    Rs = []
    for _ in range(10):
        w = rng.normal(scale=0.05, size=3)
        Rs += [R0 @ cv2.Rodrigues(w)[0], R0 @ cv2.Rodrigues(-w)[0]]
    M = average_rotations(Rs)
    assert rotation_angle_deg(M, R0) < 0.05
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
    assert np.linalg.det(M) == pytest.approx(1.0)
    # a naive element-wise mean is not a rotation; the average of one rotation is itself
    assert not np.allclose(np.mean(Rs, axis=0) @ np.mean(Rs, axis=0).T, np.eye(3), atol=1e-4)
    np.testing.assert_allclose(average_rotations([R0]), R0, atol=1e-12)
    big = [cv2.Rodrigues(np.array([0, 0, a]))[0] for a in (0.0, math.pi / 2)]
    assert rotation_angle_deg(average_rotations(big), big[0]) == pytest.approx(45.0)


def test_coverage():
    assert image_coverage([np.array([[0.0, 0.0]])], (100, 100)) == pytest.approx(0.01)
    full = np.stack(np.meshgrid(np.arange(5, 100, 10), np.arange(5, 100, 10)), -1).reshape(-1, 2)
    assert image_coverage([full], (100, 100)) == 1.0


def test_cli_writes_a_camera_file(tmp_path, capsys):
    true = CAMS[0]
    paths = []
    for k, img in enumerate(_intrinsic_views(true, 10, seed=7)):
        paths.append(str(tmp_path / f"view_{k:02d}.png"))
        cv2.imwrite(paths[-1], img)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((1080, 1920, 3), np.uint8))
    out = tmp_path / "cal" / "camera_3.json"
    rc = ctr(["calibrate", "intrinsics", *paths, str(blank), "--out", str(out), "--camera-id", "3"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "10 used, 1 without the grid" in text
    cam = CameraModel.load(out)
    assert cam.camera_id == "3"
    assert cam.K[0, 0] == pytest.approx(true.K[0, 0], rel=5e-3)


def test_cli_reports_bad_input(tmp_path, capsys):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((1080, 1920, 3), np.uint8))
    assert ctr(["calibrate", "intrinsics", str(blank), "--out", str(tmp_path / "c.json")]) == 2
    assert "grid found in 0 frames" in capsys.readouterr().err
    assert ctr(["calibrate", "intrinsics", str(tmp_path / "missing.png"), "--out",
                           str(tmp_path / "c.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()
