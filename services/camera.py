"""One camera: frames from a device, a video file, or rendered from the plant's truth; HSV
marker detection; ``camera/<id>/detection`` for every frame (with the reason when there is no
marker) and ``camera/<id>/info`` (its calibrated model, as a query).

At start-up the camera's world pose is found from the asymmetric circle grid averaged over 30
views (``[cameras] calibrate_at_start``); the grid is not looked at afterwards. A capture
thread keeps the newest frame; the analysis loop detects on it. lockstep: one rendered frame
per plant tick; realtime: free-running at ``fps`` with the camera's own shutter phase.
"""

from __future__ import annotations

import contextlib
import json
import queue
import sys
import threading
import time

import cv2
import numpy as np

from ctr_common.runtime.bus import Inbox
from ctr_common.runtime.config import CamerasConfig
from ctr_common.runtime.messages import CameraDetection, CameraInfo, PlantTruth, encode
from ctr_common.runtime.service import Context, main
from ctr_common.vision.calibrate import CircleGrid, calibrate_extrinsics
from ctr_common.vision.camera import (
    CameraModel,
    default_grid_pose,
    load_camera,
    make_source,
    save_camera,
    two_orthogonal_cameras,
)
from ctr_common.vision.detect import DetectorConfig, MarkerDetector
from ctr_common.vision.render import render_frame

# how the simulated marker of each detector colour looks (BGR, fully lit)
MARKER_BGR = {"green": (40, 190, 40), "red": (40, 40, 210), "blue": (210, 90, 30),
              "orange": (20, 120, 240)}


def _true_camera(cfg: CamerasConfig, cam_id: str) -> CameraModel:
    """The camera as it really is: the simulated rig, or a model file (intrinsics from
    ``ctr calibrate intrinsics``) for a device."""
    if cfg.source == "rendered":
        return {c.camera_id: c for c in two_orthogonal_cameras()}[cam_id]
    if not cfg.camera_dir:
        raise ValueError("[cameras] camera_dir must hold camera_<id>.json for device cameras")
    return load_camera(cfg.camera_dir, cam_id)


def run(ctx: Context) -> int:
    cv2.setNumThreads(1)
    cfg = ctx.deploy.cameras
    cam_id = ctx.name.removeprefix("camera")
    ids = [str(i) for i in cfg.ids]
    if cam_id not in ids:
        ctx.log.error("camera %r is not one of [cameras] ids %s", cam_id, ids)
        return 2
    idx = ids.index(cam_id)
    diameters = [t.outer_diameter_m for t in ctx.robot.tubes]
    truth_box: list[PlantTruth | None] = [None]

    def scene(_t: float) -> dict:
        tr = truth_box[0]
        if tr is None:
            return {}
        bbs = [tr.backbone[: int(e)] for e in tr.tube_ends]
        return {"backbones": bbs, "tube_diameters_m": diameters, "tip_m": tr.tip,
                "marker_bgr": MARKER_BGR[cfg.marker]}

    true_cam = _true_camera(cfg, cam_id)
    source = None
    if cfg.source == "rendered":
        grab = None
    else:
        device = cfg.devices[idx]
        source = make_source({"type": "device", "device": device, "width": cfg.width_px,
                              "height": cfg.height_px, "fps": cfg.fps}, true_cam)
        grab = source

    # ------------------------------------------------ start-up extrinsics from the grid
    model = true_cam
    calib = "model file"
    if cfg.calibrate_at_start:
        grid_pose = default_grid_pose()
        rng_seed = cfg.seed * 7919 + idx

        def grid_frames():
            for j in range(3 * cfg.calibration_poses):
                if grab is not None:
                    yield grab.wait_next(timeout_s=2.0).image
                else:
                    yield render_frame(true_cam, grid_pose=grid_pose,
                                       noise_std=cfg.noise_std_grey, rng=rng_seed * 1000 + j)

        start_model = true_cam.with_pose(np.eye(3), np.zeros(3)) if grab is None else true_cam
        res = calibrate_extrinsics(start_model, grid_frames(), grid_pose, CircleGrid(),
                                   n_poses=cfg.calibration_poses)
        model = res.camera
        calib = (f"circle grid, {res.n_used} poses ({res.n_skipped} frames skipped), spread "
                 f"{res.rotation_spread_deg:.3f} deg / {1e3 * res.centre_spread_m:.3f} mm")
        ctx.log.info("extrinsics from the circle grid: %s", calib)
    if ctx.run_dir is not None:
        save_camera(model, ctx.run_dir)
    info = CameraInfo(camera_id=cam_id, model_json=json.dumps(model.to_dict()),
                      calibration=calib)

    def on_info_query(query) -> None:
        with query:
            query.reply(ctx.keys.camera_info(cam_id), encode(info))

    info_q = ctx.session.declare_queryable(ctx.keys.camera_info(cam_id), on_info_query)
    detector = MarkerDetector(DetectorConfig.from_dict({"colour": cfg.marker}))
    key = ctx.keys.detection(cam_id)
    lockstep = ctx.mode == "lockstep"
    ticks: queue.Queue = queue.Queue()

    def on_truth(tr: PlantTruth) -> None:
        truth_box[0] = tr
        if lockstep:
            ticks.put(tr)

    inbox = Inbox(ctx.session, ctx.keys.truth, PlantTruth, on_reject=ctx.reject,
                  on_message=on_truth)

    def analyse(image: np.ndarray, frame_no: int, tick: int, t_capture: float) -> None:
        det = detector.detect(image)
        msg = CameraDetection(
            centroid_px=(np.asarray(det.centroid_px, float) if det.ok else np.full(2, np.nan)),
            camera_id=cam_id, tick=tick, frame=frame_no, capture_time=t_capture,
            status="OK" if det.ok else det.status.name, area_px=float(det.area_px),
            confidence=float(det.confidence), reason=det.reason)
        ctx.publish(key, msg)
        if not det.ok and frame_no % 30 == 0:
            ctx.log.warning("frame %d: %s %s", frame_no, det.status.name, det.reason)
        rec = ctx.recorder
        if rec is not None and frame_no % 5 == 0:
            import rerun as rr

            small = cv2.resize(image, (image.shape[1] // 4, image.shape[0] // 4))
            rec.rec.set_time("tick", sequence=tick)
            rec.rec.log(f"cameras/{cam_id}/image", rr.Image(small[:, :, ::-1]))
            if det.ok:
                rec.rec.log(f"cameras/{cam_id}/image/marker",
                            rr.Points2D([np.asarray(det.centroid_px) / 4.0], radii=3.0))

    if not ctx.wait_for_start():
        info_q.undeclare()
        return 0
    seed = cfg.seed * 1_000_003 + idx * 7_777
    if lockstep:
        frame_no = 0
        while not ctx.stop.is_set():
            try:
                tr = ticks.get(timeout=0.1)
            except queue.Empty:
                continue
            sc = scene(tr.t_sim)
            image = render_frame(true_cam, noise_std=cfg.noise_std_grey, rng=seed + tr.tick, **sc)
            analyse(image, frame_no, tr.tick, tr.t_sim)
            frame_no += 1
    else:
        # realtime: the capture thread keeps the newest frame, the analysis loop takes it
        newest: queue.Queue = queue.Queue(maxsize=1)
        phase = float(cfg.phase_s[idx])

        def capture() -> None:
            from ctr_common.vision.camera import RenderedSource

            src = grab or RenderedSource(cam_id, true_cam, scene, cfg.fps, phase,
                                         cfg.noise_std_grey, seed, clock=time.time)
            while not ctx.stop.is_set():
                try:
                    fr = src.wait_next(timeout_s=1.0)
                except Exception as exc:  # a camera that stops delivering
                    ctx.log.error("capture: %s", exc)
                    ctx.stop.wait(0.5)
                    continue
                tr = truth_box[0]
                _put_newest(newest, (fr, tr.tick if tr is not None else -1))

        th = threading.Thread(target=capture, daemon=True)
        th.start()
        while not ctx.stop.is_set():
            try:
                fr, tick = newest.get(timeout=0.2)
            except queue.Empty:
                continue
            analyse(fr.image, fr.seq, tick, fr.capture_time_s)
        th.join(timeout=2.0)
    inbox.close()
    info_q.undeclare()
    if source is not None:
        source.close()
    return 0


def _put_newest(q: queue.Queue, item) -> None:
    """Put into a 1-slot queue, dropping the older item (the analysis takes the newest)."""
    with contextlib.suppress(queue.Empty):
        q.get_nowait()
    with contextlib.suppress(queue.Full):
        q.put_nowait(item)


if __name__ == "__main__":
    sys.exit(main("camera", run))
