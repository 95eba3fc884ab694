"""Marker detection on rendered frames: accuracy against the projected tip, and bad data."""

from __future__ import annotations

import numpy as np
import pytest

from ctr_common.vision.camera import default_grid_pose, two_orthogonal_cameras
from ctr_common.vision.detect import (
    MARKER_COLOURS,
    DetectionStatus,
    DetectorConfig,
    HsvRange,
    MarkerDetector,
)
from ctr_common.vision.render import example_robot, render_frame

CAMS = two_orthogonal_cameras()
BACKBONES, DIAMETERS, TIP = example_robot()


def _frame(cam, tip, **kw):
    """The example robot moved rigidly so that its tip is at ``tip`` (None: no marker)."""
    shift = np.zeros(3) if tip is None else np.asarray(tip) - TIP
    return render_frame(cam, backbones=[b + shift for b in BACKBONES],
                        tube_diameters_m=DIAMETERS, tip_m=tip, grid_pose=default_grid_pose(),
                        **kw)


def test_centroid_matches_the_projected_tip():
    det = MarkerDetector()
    rng = np.random.default_rng(4)
    errs = []
    for k in range(10):
        tip = TIP + rng.uniform(-0.025, 0.025, 3)
        for cam in CAMS:
            d = det.detect(_frame(cam, tip, noise_std=2.0, rng=k))
            assert d.status is DetectionStatus.OK, d.reason
            assert d.confidence > 0.9
            errs.append(d.centroid_px - cam.project(tip[None])[0])
    errs = np.array(errs)
    assert np.sqrt(np.mean(errs**2)) < 0.05   # px
    assert np.max(np.abs(errs)) < 0.1


def test_no_marker():
    d = MarkerDetector().detect(_frame(CAMS[0], None, noise_std=2.0))
    assert d.status is DetectionStatus.NO_MARKER
    assert d.centroid_px is None


def test_two_marker_coloured_blobs_are_ambiguous():
    cam = CAMS[0]
    img = _frame(cam, TIP)
    decoy = render_frame(cam, tip_m=TIP + np.array([0.0, 0.0, 0.02]),
                         background=img)          # second green sphere of the same size
    d = MarkerDetector().detect(decoy)
    assert d.status is DetectionStatus.MULTIPLE_BLOBS
    assert d.centroid_px is None
    assert "ambiguous" in d.reason
    # a small speck of the marker colour is not a rival
    small = render_frame(cam, tip_m=TIP + np.array([0.0, 0.0, 0.02]), marker_radius_m=0.0006,
                         background=img)
    assert MarkerDetector().detect(small).status is DetectionStatus.OK


def test_marker_at_the_image_edge():
    cam = CAMS[0]
    # move the tip along world z (image u) until it sits on the right border
    tip = TIP.copy()
    while cam.project(tip[None])[0, 0] < cam.image_size[0] - 3:
        tip[2] += 0.0005
    d = MarkerDetector().detect(render_frame(cam, tip_m=tip))
    assert d.status is DetectionStatus.AT_EDGE
    assert d.centroid_px is None


def test_bad_image():
    d = MarkerDetector().detect(np.zeros((10, 10), np.uint8))
    assert d.status is DetectionStatus.BAD_IMAGE


def test_hue_wrap_for_red_and_config_checks():
    cam = CAMS[1]
    img = render_frame(cam, tip_m=TIP, marker_bgr=(30, 30, 200))
    d = MarkerDetector(DetectorConfig(hsv=MARKER_COLOURS["red"])).detect(img)
    assert d.status is DetectionStatus.OK
    assert np.linalg.norm(d.centroid_px - cam.project(TIP[None])[0]) < 0.1
    assert MarkerDetector().detect(img).status is DetectionStatus.NO_MARKER  # green detector
    with pytest.raises(ValueError):
        HsvRange(0, 200)
    with pytest.raises(ValueError):
        DetectorConfig(downscale=0)


def test_motion_blur_keeps_the_centroid():
    cam = CAMS[0]
    d = MarkerDetector().detect(_frame(cam, TIP, motion_blur_px=6.0, noise_std=2.0))
    assert d.status is DetectionStatus.OK
    assert np.linalg.norm(d.centroid_px - cam.project(TIP[None])[0]) < 0.3


def test_detection_of_a_frame_does_not_depend_on_earlier_frames():
    # (its speed is measured by benchmarks/bench_vision.py: target 8 ms per 1080p frame)
    img = _frame(CAMS[0], TIP, noise_std=2.0)
    det = MarkerDetector()
    first = det.detect(img)
    assert first.status is DetectionStatus.OK, first.reason
    assert np.linalg.norm(first.centroid_px - CAMS[0].project(TIP[None])[0]) < 0.1
    for k in range(3):
        other = det.detect(_frame(CAMS[0], TIP + np.array([0.0, 0.004 * (k + 1), 0.0]),
                                  noise_std=2.0, rng=k))
        assert other.status is DetectionStatus.OK
        again = det.detect(img)
        assert again.status is DetectionStatus.OK
        np.testing.assert_array_equal(again.centroid_px, first.centroid_px)
        assert again.confidence == first.confidence


def test_detector_config_from_a_deploy_table():
    cfg = DetectorConfig.from_dict({"colour": "red", "min_area_px": 20})
    assert cfg.hsv == (MARKER_COLOURS["red"],) and cfg.min_area_px == 20
    cfg = DetectorConfig.from_dict({"hsv": [{"h_min": 40, "h_max": 80}]})
    assert cfg.hsv[0].h_max == 80
    with pytest.raises(ValueError, match=r"deploy.toml: 'colour' is 'pink'; valid choices"):
        DetectorConfig.from_dict({"colour": "pink"}, "deploy.toml")
    with pytest.raises(ValueError, match="unknown detector key"):
        DetectorConfig.from_dict({"min_area": 3})
    with pytest.raises(ValueError, match="key 'hsv'"):
        DetectorConfig.from_dict({"hsv": [{"h_min": 400}]})
