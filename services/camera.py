"""One camera: frames from a device, a video file, or rendered from the plant's truth; HSV
marker detection; ``camera/<id>/detection`` for every frame (with the reason when there is no
marker) and ``camera/<id>/info`` (its calibrated model, as a query). When the controller
announces a held pose (``calibration/pose``, ``[controller] task = "poses"``), the next frame
taken while it is held also gives the robot's centreline, ``camera/<id>/centreline``
(segmented against a frame of the empty scene: rendered cameras only; a device camera says
why it has none).

At start-up the camera's world pose is found from the asymmetric circle grid averaged over 30
views (``[cameras] calibrate_at_start``); the grid is not looked at afterwards. This module is
wiring: the per-frame work and the loops are :class:`ctr_common.app.camera_loop.CameraLoop`'s.
lockstep: one rendered frame per plant tick; realtime: a capture thread keeps the newest frame
(free-running at ``fps`` with the camera's own shutter phase), the analysis loop detects on it.
"""

from __future__ import annotations

import json
import sys

import cv2

from ctr_common.app.camera_loop import BusCameraSink, CameraLoop, calibrated_model
from ctr_common.runtime.messages import CameraInfo, PlantTruth, PoseReached, encode
from ctr_common.runtime.service import Context, main
from ctr_common.vision.camera import rig_camera, save_camera
from ctr_common.vision.detect import DetectorConfig, MarkerDetector
from ctr_common.vision.sources import make_source


def run(ctx: Context) -> int:
    cv2.setNumThreads(1)
    cfg = ctx.deploy.cameras
    cam_id = ctx.name.removeprefix("camera")
    ids = [str(i) for i in cfg.ids]
    if cam_id not in ids:
        ctx.log.error("camera %r is not one of [cameras] ids %s", cam_id, ids)
        return 2
    idx = ids.index(cam_id)
    true_cam = rig_camera(cfg.source, cam_id, cfg.camera_dir)
    source = None if cfg.source == "rendered" else make_source(
        {"type": "device", "device": cfg.devices[idx], "width": cfg.width_px,
         "height": cfg.height_px, "fps": cfg.fps}, true_cam)
    model, calib = calibrated_model(cfg, true_cam, source, idx, ctx.log)
    if ctx.run_dir is not None:
        save_camera(model, ctx.run_dir)
    info = CameraInfo(camera_id=cam_id, model_json=json.dumps(model.to_dict()),
                      calibration=calib)

    def on_info_query(query) -> None:
        with query:
            query.reply(ctx.keys.camera_info(cam_id), encode(info))

    info_q = ctx.session.declare_queryable(ctx.keys.camera_info(cam_id), on_info_query)
    detector = MarkerDetector(DetectorConfig.from_dict({"colour": cfg.marker}))
    loop = CameraLoop(cam_id, idx, cfg, true_cam, model, detector,
                      [t.outer_diameter_m for t in ctx.robot.tubes],
                      lockstep=ctx.mode == "lockstep", period_s=ctx.deploy.run.control_period_s,
                      sink=BusCameraSink(ctx, cam_id), log=ctx.log, stop=ctx.stop)
    inbox = ctx.inbox(ctx.keys.truth, PlantTruth, on_message=loop.on_truth)
    poses = ctx.inbox(ctx.keys.pose_reached, PoseReached, single_source=True,
                      on_message=loop.on_pose)
    if not ctx.wait_for_start():
        info_q.undeclare()
        return 0
    if loop.lockstep:
        loop.run_lockstep()
    else:
        loop.run_realtime(source)
    inbox.close()
    poses.close()
    info_q.undeclare()
    if source is not None:
        source.close()
    loop.report()
    return 0


if __name__ == "__main__":
    sys.exit(main("camera", run))
