"""Camera model: projection against the pinhole formula, undistortion, files, default rig."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ctr_common.vision.camera import (
    WORKSPACE_CENTRE_M,
    CameraFileError,
    CameraModel,
    Pose,
    load_camera,
    look_at,
    save_camera,
    two_orthogonal_cameras,
)


def _points(n: int = 50, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.asarray(WORKSPACE_CENTRE_M) + rng.uniform(-0.03, 0.03, (n, 3))


def test_projection_without_distortion_is_the_pinhole_formula():
    cam = two_orthogonal_cameras()[0]
    cam = CameraModel("p", cam.K, np.zeros(5), cam.image_size, cam.R, cam.t)
    X = _points()
    pc = X @ cam.R.T + cam.t
    expected = (pc[:, :2] / pc[:, 2:]) @ cam.K[:2, :2].T + cam.K[:2, 2]
    np.testing.assert_allclose(cam.project(X), expected, atol=1e-9)
    np.testing.assert_allclose(cam.project_ideal(X), expected, atol=1e-9)


def test_undistort_inverts_the_lens_model():
    cam = two_orthogonal_cameras()[1]
    X = _points(200, 1)
    np.testing.assert_allclose(cam.undistort_pixels(cam.project(X)), cam.project_ideal(X),
                               atol=1e-3)
    origin, d = cam.rays_world(cam.project(X))
    to_points = X - origin
    to_points /= np.linalg.norm(to_points, axis=1, keepdims=True)
    np.testing.assert_allclose(d, to_points, atol=1e-6)


def test_default_rig_is_orthogonal_and_looks_at_the_workspace():
    cams = two_orthogonal_cameras()
    target = np.asarray(WORKSPACE_CENTRE_M)
    axes = [c.R[2] for c in cams]
    assert abs(np.dot(axes[0], axes[1])) < 1e-9
    for c in cams:
        assert c.image_size == (1920, 1080)
        assert 1300 < c.focal_px < 1500
        assert np.linalg.norm(c.centre_m - target) == pytest.approx(0.35)
        px = c.project(target[None])[0]
        assert np.linalg.norm(px - [959.5, 539.5]) < 10
        # the insertion axis z runs to the right in both images
        right = c.project((target + np.array([0, 0, 0.01]))[None])[0] - px
        assert right[0] > 35 and abs(right[1]) < 2
        assert np.linalg.det(c.R) == pytest.approx(1.0)
    # the 5 cm workspace is inside both images with room to spare
    corners = target + 0.025 * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    for c in cams:
        assert np.all(c.in_image(c.project(corners), margin_px=100))


def test_pose_helpers():
    p = look_at([0.1, 0.2, 0.3], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(p.apply(np.array([[0.1, 0.2, 0.3]])), 0.0, atol=1e-12)
    q = p.inverse().compose(p)
    np.testing.assert_allclose(q.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(Pose.identity().apply(np.ones((2, 3))), np.ones((2, 3)))


def test_save_load_round_trip(tmp_path):
    for cam in two_orthogonal_cameras():
        path = save_camera(cam, tmp_path)
        assert path.name == f"camera_{cam.camera_id}.json"
        back = load_camera(tmp_path, cam.camera_id)
        for key in ("K", "dist", "R", "t"):
            np.testing.assert_array_equal(getattr(back, key), getattr(cam, key))
        assert back.image_size == cam.image_size
        np.testing.assert_allclose(back.project(_points()), cam.project(_points()))


def _write(tmp_path, data, name="camera_0.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda d: d.pop("K_px"), "missing key 'K_px'"),
    (lambda d: d.update(K_px=[[1, 0, 0], [0, 1, 0]]), "'K_px' has shape"),
    (lambda d: d.update(K_px=[[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), "'K_px' is not"),
    (lambda d: d.update(dist_k1_k2_p1_p2_k3=[0.1, 0.2]), "'dist_k1_k2_p1_p2_k3' has shape"),
    (lambda d: d.update(R_world_to_camera=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]),
     "'R_world_to_camera' is not a rotation"),
    (lambda d: d.update(t_world_to_camera_m=[0, "x", 0]), "'t_world_to_camera_m' must be"),
    (lambda d: d.update(t_world_to_camera_m=[0, float("nan"), 0]), "non-finite"),
    (lambda d: d.update(image_size_px=[1920.5, 1080]), "'image_size_px'"),
    (lambda d: d.update(schema="other"), "'schema'"),
    (lambda d: d.pop("camera_id"), "'camera_id'"),
])
def test_broken_camera_file_names_file_and_key(tmp_path, mutate, message):
    data = two_orthogonal_cameras()[0].to_dict()
    mutate(data)
    path = _write(tmp_path, data)
    with pytest.raises(CameraFileError) as exc:
        CameraModel.load(path)
    assert str(path) in str(exc.value)
    assert message in str(exc.value)


def test_unreadable_or_wrong_camera_files(tmp_path):
    with pytest.raises(CameraFileError, match="cannot read"):
        load_camera(tmp_path, "7")
    path = _write(tmp_path, '{"schema": ', "camera_1.json")
    with pytest.raises(CameraFileError, match="not valid JSON"):
        CameraModel.load(path)
    save_camera(two_orthogonal_cameras()[0], tmp_path)
    (tmp_path / "camera_0.json").rename(tmp_path / "camera_5.json")
    with pytest.raises(CameraFileError, match="expected '5'"):
        load_camera(tmp_path, "5")
