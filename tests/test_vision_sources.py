"""Frame sources: a video file read by a capture thread, rendered frames, config checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ctr_common.vision.camera import two_orthogonal_cameras
from ctr_common.vision.detect import MarkerDetector
from ctr_common.vision.render import example_robot
from ctr_common.vision.sources import (
    SOURCE_TYPES,
    DeviceSource,
    RenderedSource,
    SourceConfigError,
    StaleFrameError,
    make_source,
)

CAMS = two_orthogonal_cameras()
BACKBONES, DIAMETERS, TIP = example_robot()


def test_video_file_source_delivers_every_frame_in_order(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (160, 120))
    if not writer.isOpened():
        pytest.skip("no MJPG writer in this OpenCV build")
    for k in range(6):
        writer.write(np.full((120, 160, 3), 40 * k, np.uint8))
    writer.release()
    with DeviceSource("0", str(path), fps=200.0) as src:
        frames = []
        while True:
            try:
                frames.append(src.wait_next(timeout_s=2.0))
            except StaleFrameError as exc:
                assert "stream ended" in str(exc)
                break
        latest = src.read_latest()
        with pytest.raises(StaleFrameError, match="old"):
            src.read_latest(max_age_s=-1.0)
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert len(frames) + src.dropped == 6
    assert latest.seq == 5
    np.testing.assert_allclose(np.diff([f.capture_time_s for f in frames]),
                               np.diff([f.seq for f in frames]) / 200.0)
    assert all(f.camera_id == "0" and f.image.shape == (120, 160, 3) for f in frames)


def test_rendered_source_shows_the_truth_at_capture_time():
    now = [100.0]
    slept = []

    def clock() -> float:
        return now[0]

    def sleep(dt: float) -> None:
        slept.append(dt)
        now[0] += dt

    def scene(t: float) -> dict:
        shift = np.array([0.0, 0.0, 0.01 * (t - 100.0)])      # 10 mm/s along z
        return dict(backbones=[b + shift for b in BACKBONES], tube_diameters_m=DIAMETERS,
                    tip_m=TIP + shift)

    src = RenderedSource("1", CAMS[1], scene, fps=30.0, phase_s=0.0137, clock=clock)
    src._sleep = sleep
    with pytest.raises(StaleFrameError, match="no frame yet"):
        src.read_latest()
    f0 = src.wait_next()
    f1 = src.wait_next()
    assert (f0.seq, f1.seq) == (0, 1)
    assert f0.capture_time_s == pytest.approx(100.0137)
    assert f1.capture_time_s - f0.capture_time_s == pytest.approx(1 / 30)
    assert slept[0] == pytest.approx(0.0137)
    det = MarkerDetector().detect(f1.image)
    expected = CAMS[1].project(TIP[None] + np.array([0.0, 0.0, 0.01 * (f1.capture_time_s - 100.0)]))
    assert np.linalg.norm(det.centroid_px - expected[0]) < 0.1
    assert src.read_latest(max_age_s=0.01).seq == 1
    now[0] += 1.0
    with pytest.raises(StaleFrameError, match="old"):
        src.read_latest(max_age_s=0.1)
    assert src.wait_next().seq >= 30              # late: jumps to the newest due frame


def test_make_source_validates_the_config():
    assert sorted(SOURCE_TYPES) == ["device", "rendered"]
    with pytest.raises(SourceConfigError, match=r"valid choices: \['device', 'rendered'\]"):
        make_source({"type": "usb"}, CAMS[0])
    with pytest.raises(SourceConfigError, match="unknown key"):
        make_source({"type": "rendered", "fps_hz": 30}, CAMS[0], scene=lambda t: {})
    with pytest.raises(SourceConfigError, match="needs a scene"):
        make_source({"type": "rendered"}, CAMS[0])
    with pytest.raises(SourceConfigError, match="missing key"):
        make_source({"type": "device"}, CAMS[0])
    with pytest.raises(SourceConfigError, match="cannot open"):
        make_source({"type": "device", "device": "/nonexistent/video.avi"}, CAMS[0])
    src = make_source({"type": "rendered", "fps": 30, "phase_s": 0.01}, CAMS[0],
                      scene=lambda t: {"tip_m": TIP})
    assert isinstance(src, RenderedSource) and src.camera_id == "0"
    assert src.frame(3).capture_time_s == pytest.approx(src._t0 + 0.01 + 0.1)
