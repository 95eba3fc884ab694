"""Triangulation: exactness, the rendered static tip, the moving tip with unsynchronised
cameras, and every way of refusing bad data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctr_common.vision.camera import CameraModel, default_grid_pose, two_orthogonal_cameras
from ctr_common.vision.detect import DetectionStatus, MarkerDetection, MarkerDetector
from ctr_common.vision.render import example_robot, render_frame
from ctr_common.vision.triangulate import (
    TipStatus,
    TriangulationStatus,
    UnsynchronisedTriangulator,
    triangulate,
    triangulate_points,
)

CAMS = two_orthogonal_cameras()
BACKBONES, DIAMETERS, TIP = example_robot()
GRID_POSE = default_grid_pose()
DETECTOR = MarkerDetector()


def _render(cam: CameraModel, tip: np.ndarray, seed: int) -> np.ndarray:
    shift = tip - TIP
    return render_frame(cam, backbones=[b + shift for b in BACKBONES],
                        tube_diameters_m=DIAMETERS, tip_m=tip, grid_pose=GRID_POSE,
                        noise_std=2.0, rng=seed)


def test_triangulation_is_exact_on_exact_pixels():
    rng = np.random.default_rng(0)
    X = TIP + rng.uniform(-0.03, 0.03, (100, 3))
    est, err, depth = triangulate_points(CAMS, [c.project(X) for c in CAMS])
    assert np.max(np.linalg.norm(est - X, axis=1)) < 1e-6
    assert np.max(err) < 1e-3
    np.testing.assert_allclose(depth, np.column_stack([c.depth(X) for c in CAMS]))
    one = triangulate(CAMS[0], CAMS[0].project(X[:1]), CAMS[1], CAMS[1].project(X[:1]))
    assert one.status is TriangulationStatus.OK
    assert np.linalg.norm(one.point_m - X[0]) < 1e-6


def test_static_tip_rendered_detected_triangulated():
    rng = np.random.default_rng(1)
    errors = []
    for k in range(20):
        px = []
        for cam in CAMS:
            d = DETECTOR.detect(_render(cam, TIP, seed=100 * k + int(cam.camera_id)))
            assert d.status is DetectionStatus.OK, d.reason
            px.append(d.centroid_px + rng.normal(0.0, 0.3, 2))      # 0.3 px detection noise
        res = triangulate(CAMS[0], px[0], CAMS[1], px[1])
        assert res.ok, res.reason
        errors.append(res.point_m - TIP)
    rms = math.sqrt(np.mean(np.sum(np.square(errors), axis=1)))
    print(f"static tip: {1e3 * rms:.3f} mm RMS over 20 frame pairs")
    assert rms < 0.3e-3


def test_inconsistent_rays_are_rejected_with_a_reason():
    a, b = CAMS[0].project(TIP[None])[0], CAMS[1].project(TIP[None])[0]
    bad = triangulate(CAMS[0], a, CAMS[1], b + np.array([12.0, 0.0]))  # u: z, seen by both
    assert bad.status is TriangulationStatus.REPROJECTION_ERROR
    assert bad.point_m is None and "reprojection error" in bad.reason
    assert triangulate(CAMS[0], [np.nan, 1.0], CAMS[1], b).status is TriangulationStatus.BAD_INPUT
    pinhole = [CameraModel(c.camera_id, c.K, np.zeros(5), c.image_size, c.R, c.t) for c in CAMS]
    behind = pinhole[0].centre_m - 0.05 * pinhole[0].R[2]
    res = triangulate(pinhole[0], pinhole[0].project(behind[None]), pinhole[1],
                      pinhole[1].project(behind[None]))
    assert res.status is TriangulationStatus.BEHIND_CAMERA and res.point_m is None


# ---------------------------------------------------------------- moving tip
CENTRE = TIP
NORMAL = np.array([1.0, 1.0, 1.0]) / math.sqrt(3)
E1 = np.cross(NORMAL, [0.0, 0.0, 1.0])
E1 /= np.linalg.norm(E1)
E2 = np.cross(NORMAL, E1)


def _circle(t: float) -> np.ndarray:
    """Tip on a 20 mm circle with an 18 s period (world, m)."""
    a = 2 * math.pi * t / 18.0
    return CENTRE + 0.020 * (math.cos(a) * E1 + math.sin(a) * E2)


def _frame_events(duration_s: float) -> list[tuple[float, str]]:
    """Capture times of two free-running 30 fps cameras with different phases and jitter."""
    rng = np.random.default_rng(2)
    ev = []
    for cam_id, phase in (("0", 0.0), ("1", 0.0137)):
        for k in range(int(duration_s * 30)):
            ev.append((k / 30.0 + phase + rng.normal(0.0, 0.0005), cam_id))
    return sorted(ev)


def _track(events, pixels, interpolate: bool) -> np.ndarray:
    tri = UnsynchronisedTriangulator(CAMS, interpolate=interpolate)
    errors = []
    for (t, cam_id), px in zip(events, pixels, strict=True):
        est = tri.update(cam_id, t, px)
        if est.ok:
            assert est.capture_time_s == t and est.quality_px < 2.0
            errors.append(est.tip_m - _circle(t))
        else:
            assert est.tip_m is None
    return np.array(errors)


def _rms_mm(errors: np.ndarray) -> float:
    return 1e3 * math.sqrt(np.mean(np.sum(errors**2, axis=1)))


def test_moving_tip_with_unsynchronised_cameras():
    events = _frame_events(6.0)
    rng = np.random.default_rng(3)
    pixels = []
    for t, cam_id in events:
        d = DETECTOR.detect(_render(CAMS[int(cam_id)], _circle(t), seed=int(1e4 * t)))
        assert d.ok, d.reason
        pixels.append(d.centroid_px + rng.normal(0.0, 0.3, 2))
    with_interp = _track(events, pixels, interpolate=True)
    without = _track(events, pixels, interpolate=False)
    print(f"moving tip (20 mm circle, 18 s, 30 fps, 0.3 px noise): "
          f"{_rms_mm(with_interp):.3f} mm RMS with interpolation, "
          f"{_rms_mm(without):.3f} mm without")
    assert len(with_interp) >= len(events) - 2
    assert _rms_mm(with_interp) < 0.5


def test_interpolation_removes_the_time_skew():
    """Noise-free pixels: only the shutter skew remains, and interpolation removes it."""
    events = _frame_events(6.0)
    pixels = [CAMS[int(c)].project(_circle(t)[None])[0] for t, c in events]
    with_interp = _rms_mm(_track(events, pixels, interpolate=True))
    without = _rms_mm(_track(events, pixels, interpolate=False))
    print(f"noise-free: {with_interp:.4f} mm with interpolation, {without:.4f} mm without")
    assert without > 0.04          # 7 mm/s times up to 33 ms of skew
    assert with_interp < 0.2 * without


def _ok(px) -> MarkerDetection:
    return MarkerDetection(DetectionStatus.OK, centroid_px=np.asarray(px, float), area_px=150)


def test_statuses_and_no_tip_from_bad_data():
    a, b = CAMS[0].project(TIP[None])[0], CAMS[1].project(TIP[None])[0]
    tri = UnsynchronisedTriangulator(CAMS, max_age_s=0.1)
    first = tri.update("0", 0.000, _ok(a))
    assert first.status is TipStatus.WAITING and first.tip_m is None
    est = tri.update("1", 0.010, _ok(b))
    assert est.ok and np.linalg.norm(est.tip_m - TIP) < 1e-6
    # a bad detection gives no tip, and is not used later
    for status in (DetectionStatus.MULTIPLE_BLOBS, DetectionStatus.AT_EDGE,
                   DetectionStatus.NO_MARKER):
        bad = tri.update("0", 0.033, MarkerDetection(status, reason="test"))
        assert bad.status is TipStatus.NO_DETECTION and bad.tip_m is None
        assert status.value in bad.reason
    assert tri.update("0", 0.034, None).status is TipStatus.NO_DETECTION
    assert tri.update("0", 0.035, [np.nan, 3.0]).status is TipStatus.NO_DETECTION
    est = tri.update("1", 0.043, _ok(b))
    assert est.ok and est.other_age_s == pytest.approx(0.043)
    # the other camera's detections grow old
    stale = tri.update("1", 0.200, _ok(b))
    assert stale.status is TipStatus.STALE and stale.tip_m is None
    assert "200 ms" in stale.reason
    # wrong pairing is rejected
    rej = tri.update("0", 0.210, _ok(a + np.array([15.0, 0.0])))
    assert rej.status is TipStatus.REJECTED and rej.tip_m is None
    # time must not go backwards for the consumer
    assert tri.update("0", 0.230, _ok(a)).ok
    late = tri.update("1", 0.150, _ok(b))
    assert late.status is TipStatus.OUT_OF_ORDER and late.tip_m is None
    assert tri.update("9", 0.3, _ok(a)).status is TipStatus.UNKNOWN_CAMERA
    tri.reset()
    assert tri.update("1", 1.0, _ok(b)).status is TipStatus.WAITING
    with pytest.raises(ValueError):
        UnsynchronisedTriangulator(CAMS[:1])


def test_late_frame_is_interpolated_between_the_other_cameras_frames():
    """A frame that arrives after the other camera's later one (processing latency) is
    paired with the linear interpolation of the two frames around its capture time."""
    tri = UnsynchronisedTriangulator(CAMS)
    for t in (0.000, 0.0333):
        assert tri.update("1", t, CAMS[1].project(_circle(10 * t)[None])[0]).status \
            is TipStatus.WAITING
    t = 0.0111
    est = tri.update("0", t, CAMS[0].project(_circle(10 * t)[None])[0])
    assert est.ok and est.mode == "interpolated"
    # the motion (here 10x faster: 70 mm/s) is linear enough over 33 ms for 0.1 mm
    assert np.linalg.norm(est.tip_m - _circle(10 * t)) < 0.1e-3
    assert est.other_age_s == pytest.approx(0.0111)
