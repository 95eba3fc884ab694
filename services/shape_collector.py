"""Shape collector: the robot's backbone at each pose of a ``[controller] task = "poses"`` run,
triangulated from the two cameras' centrelines, written as a ``ctr-shapes/1`` document
(``<run_dir>/shapes.json``, rewritten after every pose) for ``ctr calibrate model``.

For each pose the controller announces (``calibration/pose``), it waits for both cameras'
centrelines of a frame taken while the pose was held (``camera/<id>/centreline``), matches
them along epipolar lines and triangulates them (``ctr_common/vision/backbone.py``) with the
cameras' calibrated models (``camera/<id>/info``). A shape is kept only when its last point is
the tip marker seen by both cameras. Its ``q`` is the driver's measured joints at the pose,
and its ``force_n`` the force of the deploy's ``[plant] springs`` (a rig's known springs) at
the triangulated tip, zero without springs. Skipped poses are listed with the reason.
"""

from __future__ import annotations

import json
import os
import sys
import threading

import numpy as np

from ctr_common.model.calibration import SHAPES_FORMAT
from ctr_common.model.springs import spring_force
from ctr_common.runtime.messages import CameraCentreline, PoseReached
from ctr_common.runtime.service import Context, ServiceSpec, main
from ctr_common.vision.backbone import backbone_from_views
from ctr_common.vision.camera import camera_from_info
from ctr_common.vision.triangulate import triangulate_points

#: what this process needs of runtime.service.main: nothing beyond its name
SERVICE = ServiceSpec("shape_collector")

#: the backbone's last point and the triangulated marker must agree this well (m)
TIP_MATCH_M = 1e-3


def shape_document(ctx: Context, samples: list[dict], poses: list[int],
                   skipped: list[str]) -> dict:
    """The ``ctr-shapes/1`` document of what was collected so far (``poses``: the pose index
    of each sample, kept under ``source``)."""
    p = ctx.deploy.plant
    source = {"deploy": ctx.deploy.source, "run_id": ctx.run_id, "through": "system",
              "plant_seed": p.seed, "perturbation": p.perturbation,
              "configs_seed": ctx.deploy.poses.seed, "poses": poses}
    return {"format": SHAPES_FORMAT, "robot": ctx.deploy.design_path, "samples": samples,
            "skipped": skipped, "source": source}


def run(ctx: Context) -> int:
    ids = [str(i) for i in ctx.deploy.cameras.ids]
    springs = ctx.deploy.plant.springs
    lock = threading.Lock()
    poses: dict[int, PoseReached] = {}
    lines: dict[int, dict[str, CameraCentreline]] = {}
    done: set[int] = set()
    samples: list[dict] = []
    kept: list[int] = []  # the pose of each sample
    skipped: list[str] = []
    cams: list = []

    def save() -> None:
        if ctx.run_dir is None:
            return
        path = ctx.run_dir / "shapes.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(shape_document(ctx, samples, kept, skipped)))
        os.replace(tmp, path)

    def skip(pose: int, why: str) -> None:
        skipped.append(f"pose {pose}: {why}")
        ctx.log.warning("pose %d skipped: %s", pose, why)

    def shape_of(req: PoseReached, got: dict[str, CameraCentreline]) -> None:
        """Triangulate pose ``req``'s shape from the two views, or say why not."""
        bad = [f"camera {c.camera_id}: {c.status} {c.reason}".strip()
               for c in got.values() if c.status != "OK"]
        if bad:
            return skip(req.pose, "; ".join(bad))
        a, b = (got[i] for i in ids)
        if not (np.isfinite(a.marker_px).all() and np.isfinite(b.marker_px).all()):
            return skip(req.pose, "a camera does not see the tip marker")
        pts = backbone_from_views(cams[0], a.line_px, a.marker_px, cams[1], b.line_px,
                                  b.marker_px)
        if len(pts) < 3:
            return skip(req.pose, f"the cameras found {len(pts)} backbone points")
        marker = triangulate_points(cams, [a.marker_px[None], b.marker_px[None]])[0][0]
        gap = float(np.linalg.norm(pts[-1] - marker))
        if gap > TIP_MATCH_M:  # the marker's pair was refused (its views disagree)
            return skip(req.pose, f"the tip marker was not triangulated with the backbone "
                                  f"(the backbone ends {1e3 * gap:.1f} mm from it)")
        force = spring_force(springs, marker)  # zero without springs
        samples.append({"q": req.q_measured.tolist(), "force_n": force.tolist(),
                        "backbone_m": pts.tolist()})
        kept.append(req.pose)
        ctx.log.info("pose %d: %d backbone points, tip %s mm", req.pose, len(pts),
                     np.round(1e3 * marker, 2).tolist())

    def consider(pose: int) -> None:
        req, got = poses.get(pose), lines.get(pose, {})
        if pose in done or req is None:
            return
        if not req.reached:
            done.add(pose)
            skip(pose, req.reason or "the robot did not reach it")
        elif len(got) == len(ids):
            done.add(pose)
            try:
                shape_of(req, got)
            except (ValueError, np.linalg.LinAlgError) as exc:  # bad views: named, not lost
                skip(pose, f"the views could not be triangulated: {exc}")
        else:
            return
        save()

    def on_pose(msg: PoseReached) -> None:
        with lock:
            poses[msg.pose] = msg
            consider(msg.pose)

    def on_line(msg: CameraCentreline) -> None:
        if msg.camera_id not in ids:
            return
        with lock:
            lines.setdefault(msg.pose, {})[msg.camera_id] = msg
            consider(msg.pose)

    inboxes = [ctx.inbox(ctx.keys.centreline(i), CameraCentreline, single_source=True,
                         on_message=on_line) for i in ids]
    pose_box = ctx.inbox(ctx.keys.pose_reached, PoseReached, single_source=True,
                         on_message=on_pose)
    cams.extend(ctx.camera_infos(ids, parse=camera_from_info))  # before the poses come
    with lock:
        save()
    if not ctx.wait_for_start():
        return 0
    ctx.stop.wait()
    for box in (*inboxes, pose_box):
        box.close()
    with lock:
        for pose in sorted(set(poses) - done):
            skip(pose, "the run ended before both cameras sent its centreline")
        for pose in range(ctx.deploy.poses.count):
            if pose not in poses:
                skip(pose, "never announced: the run ended before the robot got there")
        save()
        ctx.log.info("%d shapes, %d poses skipped", len(samples), len(skipped))
    return 0


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
