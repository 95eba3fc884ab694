"""Triangulation: the tip from the two cameras' detections, published on ``tip/measured_cp``
with its capture time and quality (RMS reprojection error, px).

realtime: re-evaluated on each new detection of either camera, the other camera's detections
interpolated (or extrapolated) to the new frame's capture time (the shutters are not
synchronised). lockstep: both detections of a tick are combined. No tip is published from bad
data (no marker, two blobs, marker at the edge, a large reprojection error, a stale partner):
lockstep publishes ``tip/unavailable`` with the reason instead, so the controller holds.
"""

from __future__ import annotations

import sys

import numpy as np

from ctr_common.runtime.messages import CameraDetection, TipMeasurement, TipUnavailable
from ctr_common.runtime.service import Context, ServiceSpec, main
from ctr_common.vision.camera import camera_from_info
from ctr_common.vision.triangulate import UnsynchronisedTriangulator

#: what this process needs of runtime.service.main: nothing beyond its name
SERVICE = ServiceSpec("triangulation")

#: a tip refused is logged once in this many (every refusal is counted, and in lockstep
#: published as tip/unavailable): a camera that loses the marker would flood the log
LOG_EVERY_REFUSAL = 30


def run(ctx: Context) -> int:
    cfg = ctx.deploy.cameras
    ids = [str(i) for i in cfg.ids]
    lockstep = ctx.mode == "lockstep"
    pending: dict[int, dict[str, CameraDetection]] = {}
    state = {"tri": None, "published": 0, "refused": 0}

    def publish_estimate(est, tick: int) -> None:
        if est.ok:
            ctx.publish(ctx.keys.measured_cp, TipMeasurement(
                tip=np.asarray(est.tip_m, float), tick=tick, capture_time=est.capture_time_s,
                quality=float(est.quality_px), sensor=f"cameras ({est.mode or 'paired'})"))
            state["published"] += 1
        else:
            state["refused"] += 1
            if lockstep:
                ctx.publish(ctx.keys.tip_unavailable, TipUnavailable(
                    tick=tick, capture_time=est.capture_time_s,
                    reason=f"{est.status.name}: {est.reason}"))
            if state["refused"] % LOG_EVERY_REFUSAL == 1:
                ctx.log.warning("no tip at t = %.3f: %s %s", est.capture_time_s,
                                est.status.name, est.reason)

    def on_detection(det: CameraDetection) -> None:
        tri = state["tri"]
        if tri is None or det.camera_id not in ids:
            return
        px = det.centroid_px if det.status == "OK" else None
        if not lockstep:
            publish_estimate(tri.update(det.camera_id, det.capture_time, px), det.tick)
            return
        got = pending.setdefault(det.tick, {})
        got[det.camera_id] = det
        if len(got) < len(ids):
            return
        del pending[det.tick]
        first, second = (got[i] for i in ids)
        bad = [f"camera {d.camera_id}: {d.status} {d.reason}".strip()
               for d in (first, second) if d.status != "OK"]
        if bad:  # no tip from bad data
            state["refused"] += 1
            ctx.publish(ctx.keys.tip_unavailable, TipUnavailable(
                tick=det.tick, capture_time=det.capture_time, reason="; ".join(bad)))
            if state["refused"] % LOG_EVERY_REFUSAL == 1:
                ctx.log.warning("no tip at tick %d: %s", det.tick, "; ".join(bad))
            return
        tri.reset()  # lockstep: the two frames of this tick, nothing else
        tri.update(first.camera_id, first.capture_time, first.centroid_px)
        publish_estimate(tri.update(second.camera_id, second.capture_time, second.centroid_px),
                         det.tick)

    inboxes = [ctx.inbox(ctx.keys.detection(i), CameraDetection, on_reject=ctx.reject,
                     on_message=on_detection) for i in ids]
    models = ctx.camera_infos(ids, parse=camera_from_info)
    state["tri"] = UnsynchronisedTriangulator(models, max_age_s=cfg.max_age_s,
                                              interpolate=cfg.interpolate)
    if not ctx.wait_for_start():
        return 0
    ctx.stop.wait()
    for box in inboxes:
        box.close()
    ctx.log.info("published %d tips, refused %d", state["published"], state["refused"])
    return 0


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
