"""Backbone shapes of the simulated rig for model calibration (``ctr calibrate collect``;
docs/model.md §8).

The plant of a deploy file (its design, ``[plant]`` seed, perturbation and springs) is driven
to seeded configurations spread over the workspace inside eq. 17. Each is reached as a cold
model solve reaches it: from the aligned configuration of its betas, turning the tubes to
their angles in small steps, so that the plant and the fit land on the same branch (a
configuration where the plant snaps on the way is skipped and named). Once there, both
cameras of ``[cameras]`` render the robot and an empty scene (sensor noise and seeds from
``[cameras]``), and the backbone is triangulated automatically from the two frames
(:func:`ctr_common.vision.backbone.view_centreline` and ``backbone_from_views``) with the
cameras as their start-up grid calibration finds them. A sample is skipped when a camera
does not see the tip marker, when a view's centreline ends short of it (more than
``MAX_SHORT_PX`` from the disc cut out around it: part of the robot unseen), or when the
marker's two views disagree so that it is not triangulated with the backbone. Every
``loaded_every``-th sample carries a known tip load (a hanging weight; with ``[plant]
springs`` the sample's ``force_n`` is the whole tip force, springs included, as a dead load
for the fit). A loaded sample holds its load from the aligned configuration on, while the
fit's cold solve ramps the load with the rotation: the two paths usually end on the same
branch, which the fit's residual would show if they did not. The result is a
``ctr-shapes/1`` document.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ctr_common.control.poses import spread_configurations
from ctr_common.model.calibration import SHAPES_FORMAT
from ctr_common.model.mechanics import Model
from ctr_common.sim.plant import SimulatedPlant

__all__ = ["collect_shapes", "spread_configurations"]


def collect_shapes(deploy, count: int = 25, *, seed: int = 1, loaded_every: int = 0,
                   load_n=(0.0, 0.0, 0.0), turn_steps: int = 12,
                   progress: Callable[[int, int, str], None] | None = None) -> dict:
    """A ``ctr-shapes/1`` document of ``count`` samples of the deploy's simulated rig (a
    :class:`ctr_common.runtime.config.DeployConfig`; rendered cameras only), and what was
    skipped under ``"skipped"``."""
    from ctr_common.vision.backbone import backbone_from_views, view_centreline
    from ctr_common.vision.calibrate import startup_extrinsics
    from ctr_common.vision.camera import rig_camera
    from ctr_common.vision.detect import MarkerDetector
    from ctr_common.vision.render import MARKER_BGR, render_frame
    from ctr_common.vision.triangulate import triangulate_points

    cams_cfg = deploy.cameras
    if cams_cfg.source != "rendered":
        raise ValueError("ctr calibrate collect simulates the rig: [cameras] source must be "
                         f"'rendered' (got {cams_cfg.source!r}); on a real rig, click the "
                         "backbone points (ctr_common/vision/backbone.py) and write the shapes")
    if count < 1 or turn_steps < 1 or loaded_every < 0:
        raise ValueError("count and turn_steps must be >= 1, loaded_every >= 0")
    load = Model.check_force(load_n)
    if loaded_every and not np.any(load):
        raise ValueError("loaded_every needs a non-zero load (N)")
    robot = deploy.robot_design()
    true_cams = [rig_camera("rendered", str(c)) for c in cams_cfg.ids]
    seen_cams = [startup_extrinsics(c, n_poses=cams_cfg.calibration_poses,
                                    noise_std=cams_cfg.noise_std_grey,
                                    seed=cams_cfg.seed * 7919 + i).camera
                 for i, c in enumerate(true_cams)]
    diameters = [t.outer_diameter_m for t in robot.tubes]
    detector = MarkerDetector()
    marker = MARKER_BGR[cams_cfg.marker]
    configs = spread_configurations(robot, count, seed)
    samples, skipped = [], []
    p = deploy.plant
    for k, q in enumerate(configs):
        loaded = bool(loaded_every) and k % loaded_every == 0
        n = robot.n
        aligned = q.copy()
        aligned[n:] = q[n]
        rel = np.array([(q[n + i] - q[n] + math.pi) % (2 * math.pi) - math.pi
                        for i in range(n)])
        try:
            plant = SimulatedPlant(robot, aligned, seed=p.seed, perturbation=p.perturbation,
                                   force_n=load if loaded else np.zeros(3),
                                   springs=p.springs)
        except ValueError as exc:
            skipped.append(f"configuration {k}: {exc}")
            continue
        for j in range(1, turn_steps + 1):  # the shortest rotation, as a cold solve turns
            qt = aligned.copy()
            qt[n:] = q[n] + (j / turn_steps) * rel
            st = plant.move_to(qt, float(j))
            if st.fault:
                break
        st = plant.state
        if st.fault or plant.events:
            why = st.fault or f"the plant snapped on the way ({len(plant.events)} snaps)"
            skipped.append(f"configuration {k}: {why}")
            continue
        rng = cams_cfg.seed * 1_000_003 + k
        frames = [render_frame(c, backbones=st.backbones, tube_diameters_m=diameters,
                               tip_m=st.tip, marker_bgr=marker,
                               noise_std=cams_cfg.noise_std_grey, rng=rng + 17 * i)
                  for i, c in enumerate(true_cams)]
        empty = [render_frame(c, noise_std=cams_cfg.noise_std_grey, rng=rng + 17 * i + 5)
                 for i, c in enumerate(true_cams)]
        views = [view_centreline(c, f, e, detector=detector)
                 for c, f, e in zip(seen_cams, frames, empty, strict=True)]
        # each view's line must end at the marker, and the marker be seen by both cameras
        if not all(v.marker_px is not None for v in views):
            skipped.append(f"configuration {k}: a camera does not see the tip marker")
            continue
        short = [f"camera {i}: {v.reaches_marker()}" for i, v in enumerate(views)
                 if v.reaches_marker()]
        if short:
            skipped.append(f"configuration {k}: " + "; ".join(short))
            continue
        (la, ma, _), (lb, mb, _) = views
        pts = backbone_from_views(seen_cams[0], la, ma, seen_cams[1], lb, mb)
        if len(pts) < 3:
            skipped.append(f"configuration {k}: the cameras found {len(pts)} backbone points")
            continue
        marker_m = triangulate_points(seen_cams, [ma[None], mb[None]])[0][0]
        if float(np.linalg.norm(pts[-1] - marker_m)) > 1e-3:
            skipped.append(f"configuration {k}: the tip marker was not triangulated with the "
                           f"backbone (the backbone ends "
                           f"{1e3 * np.linalg.norm(pts[-1] - marker_m):.1f} mm from it)")
            continue
        samples.append({"q": st.q.tolist(), "force_n": st.force_n.tolist(),
                        "backbone_m": pts.tolist()})
        if progress is not None:
            progress(k + 1, count, f"{len(pts)} points")
    design = deploy.robot.design
    return {"format": SHAPES_FORMAT, "robot": design, "samples": samples, "skipped": skipped,
            "source": {"deploy": deploy.source, "plant_seed": p.seed,
                       "perturbation": p.perturbation, "configs_seed": seed}}
