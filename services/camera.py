"""One camera: frames from a device, a video file, or rendered from the plant's truth; HSV
marker detection; ``camera/<id>/detection`` for every frame (with the reason when there is no
marker) and ``camera/<id>/info`` (its calibrated model, as a query). When the controller
announces a held pose (``calibration/pose``, ``[controller] task = "poses"``), the next frame
taken while it is held also gives the robot's centreline, ``camera/<id>/centreline``
(segmented against a frame of the empty scene: rendered cameras only; a device camera says
why it has none).

At start-up the camera's world pose is found from the asymmetric circle grid averaged over 30
views (``[cameras] calibrate_at_start``); the grid is not looked at afterwards. A capture
thread keeps the newest frame; the analysis loop detects on it. lockstep: one rendered frame
per plant tick; realtime: free-running at ``fps`` with the camera's own shutter phase.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time

import cv2
import numpy as np

from ctr_common.runtime.bus import age_s
from ctr_common.runtime.messages import (
    CameraCentreline,
    CameraDetection,
    CameraInfo,
    PlantTruth,
    PoseReached,
    encode,
)
from ctr_common.runtime.service import Context, main
from ctr_common.vision.backbone import view_centreline
from ctr_common.vision.calibrate import startup_extrinsics
from ctr_common.vision.camera import (
    RenderedSource,
    make_source,
    put_newest,
    rig_camera,
    save_camera,
)
from ctr_common.vision.detect import DetectorConfig, MarkerDetector
from ctr_common.vision.freeze import FreezeWatch
from ctr_common.vision.render import MARKER_BGR, render_frame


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

    true_cam = rig_camera(cfg.source, cam_id, cfg.camera_dir)
    source = None
    if cfg.source == "rendered":
        grab = None
    else:
        device = cfg.devices[idx]
        source = make_source({"type": "device", "device": device, "width": cfg.width_px,
                              "height": cfg.height_px, "fps": cfg.fps}, true_cam)
        grab = source

    # start-up extrinsics from the grid (rendered, or the device's frames)
    model, calib = true_cam, "model file"
    if cfg.calibrate_at_start:
        frames = (None if grab is None else
                  (grab.wait_next(timeout_s=2.0).image for _ in range(3 * cfg.calibration_poses)))
        res = startup_extrinsics(true_cam, frames, n_poses=cfg.calibration_poses,
                                 noise_std=cfg.noise_std_grey, seed=cfg.seed * 7919 + idx)
        model, calib = res.camera, res.describe()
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

    inbox = ctx.inbox(ctx.keys.truth, PlantTruth, on_message=on_truth)
    # a held pose whose shape this camera has still to take (the newest announced), and when
    # its announcement arrived (monotonic s, the clock of realtime capture times)
    pending: list[PoseReached | None] = [None]
    announced_at = [0.0]
    held_until = [0.0]     # realtime: when the hold ends (monotonic s): the robot moves on
    background: list[np.ndarray | None] = [None]
    period = ctx.deploy.run.control_period_s

    pending_lock = threading.Lock()

    def on_pose(msg: PoseReached) -> None:
        if msg.reached:
            arrival = time.monotonic()
            sent = arrival - age_s(msg, arrival, now=arrival)
            with pending_lock:
                pending[0], announced_at[0] = msg, arrival
                # commands of ticks tick..until_tick hold it, one period apart from its sending
                held_until[0] = sent + (msg.until_tick - msg.tick + 1) * period

    poses = ctx.inbox(ctx.keys.pose_reached, PoseReached, single_source=True,
                      on_message=on_pose)
    centreline_key = ctx.keys.centreline(cam_id)

    def take_shape(image: np.ndarray, frame_no: int, tick: int, t_capture: float) -> None:
        """The centreline for the pending pose, from a frame taken while it is held (lockstep:
        a tick after its announcement, up to its end; realtime: the first frame captured after
        the announcement arrived and before the hold ends; a pose with no such frame is
        dropped, since a later frame would show the robot on its way to the next one)."""
        with pending_lock:
            req, since, until = pending[0], announced_at[0], held_until[0]
        if req is None:
            return
        # the commands of ticks tick..until_tick hold the pose: truth ticks tick+1..until+1
        if lockstep and not (req.tick < tick <= req.until_tick + 1):
            if tick > req.until_tick + 1:
                with pending_lock:
                    if pending[0] is req:
                        pending[0] = None
                ctx.log.warning("pose %d: no frame while it was held", req.pose)
            return
        if not lockstep and t_capture <= since:
            return
        if not lockstep and t_capture > until:
            with pending_lock:
                if pending[0] is req:
                    pending[0] = None
            ctx.log.warning("pose %d: no frame while it was held (the first after its "
                            "announcement was captured %.0f ms after the hold ended)",
                            req.pose, 1e3 * (t_capture - until))
            return
        with pending_lock:
            if pending[0] is req:  # not replaced by a newer pose meanwhile
                pending[0] = None
        msg = CameraCentreline(camera_id=cam_id, pose=req.pose, tick=tick, frame=frame_no,
                               capture_time=t_capture)
        if cfg.source != "rendered":
            msg.status, msg.reason = "NO_BACKGROUND", (
                "a device camera has no frame of the empty scene to segment against: click "
                "the backbone points (ctr_common/vision/backbone.py)")
        else:
            if background[0] is None:
                background[0] = render_frame(true_cam, noise_std=cfg.noise_std_grey,
                                             rng=seed + 999_983)
            view = view_centreline(model, image, background[0], detector=detector)
            msg.line_px = view.line_px.reshape(-1, 2)
            if view.marker_px is not None:
                msg.marker_px = view.marker_px
            if len(view.line_px) < 2:
                msg.status, msg.reason = "NO_LINE", f"{len(view.line_px)} centreline points found"
            elif view.marker_px is not None and (why := view.reaches_marker()):
                msg.status, msg.reason = "SHORT_OF_MARKER", why
        ctx.publish(centreline_key, msg)

    recorded = [0, 0]  # JPEG bytes and frames recorded

    freeze = FreezeWatch()
    # a noiseless rendered camera of a still robot repeats its frames by design
    watch_freeze = not (cfg.source == "rendered" and cfg.noise_std_grey == 0.0)

    def analyse(image: np.ndarray, frame_no: int, tick: int, t_capture: float) -> None:
        if watch_freeze and freeze.update(image):  # its detections would look fine and never move
            ctx.publish(key, CameraDetection(
                centroid_px=np.full(2, np.nan), camera_id=cam_id, tick=tick, frame=frame_no,
                capture_time=t_capture, status="FROZEN",
                reason=f"the same frame {freeze.repeats + 1} times: camera frozen"))
            if freeze.repeats % 30 == freeze.limit:
                ctx.log.error("camera %s frozen: the same frame %d times", cam_id,
                              freeze.repeats + 1)
            return
        take_shape(image, frame_no, tick, t_capture)
        det = detector.detect(image)
        msg = CameraDetection(
            centroid_px=(np.asarray(det.centroid_px, float) if det.ok else np.full(2, np.nan)),
            camera_id=cam_id, tick=tick, frame=frame_no, capture_time=t_capture,
            status="OK" if det.ok else det.status.name, area_px=float(det.area_px),
            confidence=float(det.confidence), reason=det.reason)
        ctx.publish(key, msg)
        if not det.ok and frame_no % 30 == 0:
            ctx.log.warning("frame %d: %s %s", frame_no, det.status.name, det.reason)
        every = cfg.record_every_n
        if ctx.recorder is not None and every and frame_no % every == 0:
            recorded[0] += ctx.recorder.log_camera_frame(
                cam_id, tick, image, det.centroid_px if det.ok else None,
                jpeg_quality=cfg.record_jpeg_quality)
            recorded[1] += 1

    seed = cfg.seed * 1_000_003 + idx * 7_777
    if not ctx.wait_for_start():
        info_q.undeclare()
        return 0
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
            src = grab or RenderedSource(cam_id, true_cam, scene, cfg.fps, phase,
                                         cfg.noise_std_grey, seed)  # monotonic clock
            while not ctx.stop.is_set():
                try:
                    fr = src.wait_next(timeout_s=1.0)
                except Exception as exc:  # a camera that stops delivering
                    ctx.log.error("capture: %s", exc)
                    ctx.stop.wait(0.5)
                    continue
                tr = truth_box[0]
                put_newest(newest, (fr, tr.tick if tr is not None else -1))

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
    poses.close()
    info_q.undeclare()
    if source is not None:
        source.close()
    if recorded[1]:
        ctx.log.info("recorded %d frames as JPEG (quality %d): %.1f kB each, %.2f MB in all",
                     recorded[1], cfg.record_jpeg_quality, recorded[0] / recorded[1] / 1e3,
                     recorded[0] / 1e6)
    return 0


if __name__ == "__main__":
    sys.exit(main("camera", run))
