"""One camera's per-frame work without a bus: CameraLoop renders the plant's truth, detects the
marker, takes a held pose's centreline and records frames into a sink made of lists."""

from __future__ import annotations

import logging
import threading
from dataclasses import replace

import numpy as np
import pytest

from ctr_common.app.camera_loop import CameraLoop, frame_seed
from ctr_common.runtime.config import load_deploy
from ctr_common.runtime.messages import PlantTruth, PoseReached
from ctr_common.vision.camera import rig_camera
from ctr_common.vision.detect import DetectorConfig, MarkerDetector
from ctr_common.vision.render import MARKER_BGR, example_robot, render_frame

LOG = logging.getLogger("test_camera_loop")
BACKBONES, DIAMETERS, TIP = example_robot()


class ListSink:
    def __init__(self, records: bool = False):
        self.records = records
        self.detections, self.centrelines, self.frames = [], [], []

    def detection(self, msg):
        self.detections.append(msg)

    def centreline(self, msg):
        self.centrelines.append(msg)

    def frame(self, tick, image, marker_px, jpeg_quality):
        self.frames.append((tick, marker_px))
        return 1000


def _truth(tick: int) -> PlantTruth:
    bb = BACKBONES[0]
    return PlantTruth(tip=TIP, q=np.zeros(6), backbone=bb,
                      tube_ends=np.array([len(b) for b in BACKBONES]), tick=tick,
                      t_sim=0.05 * tick)


@pytest.fixture()
def camera():
    cfg = replace(load_deploy("sim").cameras, record_every_n=2)
    cam = rig_camera("rendered", "0")
    sink = ListSink(records=True)
    loop = CameraLoop("0", 0, cfg, cam, cam, MarkerDetector(DetectorConfig.from_dict(
        {"colour": cfg.marker})), DIAMETERS, lockstep=True, period_s=0.05, sink=sink,
        log=LOG, stop=threading.Event())
    return loop, sink, cam


def test_a_rendered_frame_of_the_truth_gives_the_markers_detection(camera):
    loop, sink, cam = camera
    loop.on_truth(_truth(4))
    tr = loop.ticks.get_nowait()  # lockstep: every truth queued for its frame
    image = loop.render(tr)
    # the frame of tick 4 is the service's: the deploy's noise, seeded by camera and tick
    ref = render_frame(cam, backbones=BACKBONES, tube_diameters_m=DIAMETERS, tip_m=TIP,
                       marker_bgr=MARKER_BGR[loop.cfg.marker], noise_std=loop.cfg.noise_std_grey,
                       rng=frame_seed(loop.cfg.seed, 0) + 4)
    assert np.array_equal(image, ref)
    det = loop.analyse(image, 0, tr.tick, tr.t_sim)
    assert det.status == "OK" and det.tick == 4 and sink.detections == [det]
    # on the marker's centre as the camera projects it, to a fraction of a pixel
    assert np.linalg.norm(det.centroid_px - cam.project(TIP[None])[0]) < 1.0
    assert sink.frames == [(4, det.centroid_px)]  # frame 0 of every 2nd is recorded
    loop.analyse(image, 1, 4, tr.t_sim)
    assert len(sink.frames) == 1 and loop.recorded_frames == 1


def test_a_held_pose_gives_one_centreline_from_a_frame_inside_its_hold(camera):
    loop, sink, _ = camera
    loop.on_truth(_truth(5))
    image = loop.render(loop.ticks.get_nowait())
    loop.on_pose(PoseReached(q=np.zeros(6), q_measured=np.zeros(6), pose=2, tick=5,
                             until_tick=6, reached=True))
    assert loop.take_shape(image, 0, 5, 0.0) is None  # the command of tick 5 not yet taken
    msg = loop.take_shape(image, 1, 6, 0.0)
    assert msg is not None and msg.pose == 2 and msg.tick == 6 and msg.status == "OK"
    assert len(msg.line_px) > 20 and sink.centrelines == [msg]
    assert loop.take_shape(image, 2, 7, 0.0) is None and loop.pending is None  # taken once
    # a pose whose hold passed without a frame is dropped, not taken late
    loop.on_pose(PoseReached(q=np.zeros(6), q_measured=np.zeros(6), pose=3, tick=8,
                             until_tick=9, reached=True))
    assert loop.take_shape(image, 3, 11, 0.0) is None and loop.pending is None
    assert len(sink.centrelines) == 1
    # a pose not reached is not pending at all
    loop.on_pose(PoseReached(q=np.zeros(6), q_measured=np.zeros(6), pose=4, tick=12,
                             until_tick=13, reached=False))
    assert loop.pending is None


def test_a_frozen_camera_reports_frozen_instead_of_a_detection(camera):
    loop, sink, _ = camera
    loop.on_truth(_truth(1))
    image = loop.render(loop.ticks.get_nowait())
    got = [loop.analyse(image, i, 1, 0.0).status for i in range(5)]
    assert got == ["OK", "OK", "OK", "FROZEN", "FROZEN"]
    assert np.isnan(sink.detections[-1].centroid_px).all()
