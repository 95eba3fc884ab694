"""The default Rerun blueprint of a run: the robot's 3D scene (with the camera images when a
run has cameras), the time series and the event log.

Lengths in metres, robot base frame (:mod:`ctr_common.runtime.telemetry`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun.blueprint as rrb

from ctr_common.runtime.telemetry_paths import ENTITY, joint_entity

__all__ = ["default_blueprint"]

#: the smallest box the 3D view frames (m): a path shorter than this still shows the robot
MIN_FRAMED_M = 0.05
#: where the eye looks from (base frame, a diagonal above) and how far, in box sizes
EYE_DIRECTION = (1.0, -1.4, 0.8)
EYE_DISTANCE = 1.6


def _frame(points_m: np.ndarray | None) -> rrb.EyeControls3D | None:
    """A 3D eye that frames the robot and its path: looking at the middle of the box around
    the entry point (the base, origin) and ``points_m`` (m, base frame), from a diagonal
    above, far enough to see the whole box (None without points)."""
    if points_m is None:
        return None
    pts = np.vstack([np.zeros((1, 3)), np.asarray(points_m, dtype=float).reshape(-1, 3)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    size = max(float(np.linalg.norm(hi - lo)), MIN_FRAMED_M)
    direction = np.array(EYE_DIRECTION)
    direction /= np.linalg.norm(direction)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital,
                             position=centre + EYE_DISTANCE * size * direction,
                             look_target=centre, eye_up=(0.0, 0.0, 1.0))


def default_blueprint(n_tubes: int, *, camera_ids: Sequence[str] = (),
                       frame_points_m: np.ndarray | None = None) -> rrb.Blueprint:
    """The run's layout: the 3D scene on the left, the camera images under it, the time
    series and the event log on the right.

    Parameters
    ----------
    n_tubes : int
        Tubes of the robot: one joint series per beta and alpha.
    camera_ids : sequence of str
        Cameras whose images (``cameras/<id>``) have a view; none: the scene alone.
    frame_points_m : ndarray, optional
        (M, 3) points (m, base frame) the 3D view frames with the base; None: Rerun's own
        framing.

    Returns
    -------
    rerun.blueprint.Blueprint
        The blueprint, to send with a recording.
    """
    ids = range(1, n_tubes + 1)
    betas = [f"/{joint_entity(f'beta_{i}')}" for i in ids]
    alphas = [f"/{joint_entity(f'alpha_{i}')}" for i in ids]
    scene = rrb.Spatial3DView(origin=f"/{ENTITY['world']}", name="Robot (m, base frame)",
                              eye_controls=_frame(frame_points_m))
    if camera_ids:
        left = rrb.Vertical(scene, rrb.Horizontal(*[
            rrb.Spatial2DView(origin=f"/cameras/{c}", name=f"Camera {c}") for c in camera_ids
        ]), row_shares=[3, 1])
    else:
        left = scene
    series = rrb.Vertical(
        rrb.Horizontal(
            rrb.TimeSeriesView(origin=f"/{ENTITY['tip_error_mm']}", name="Tip error (mm)"),
            rrb.TimeSeriesView(origin=f"/{ENTITY['tip_force_n']}", name="Tip force (N)"),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin=f"/{ENTITY['isotropy']}", name="Isotropy index"),
            rrb.TimeSeriesView(origin=f"/{ENTITY['cost']}", name="Cost"),
            rrb.TimeSeriesView(origin=f"/{ENTITY['margin']}", name="Stability margin"),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(
                origin=f"/{ENTITY['joints']}", contents=betas, name="Tube base beta (m)"
            ),
            rrb.TimeSeriesView(
                origin=f"/{ENTITY['joints']}", contents=alphas, name="Tube rotation alpha (rad)"
            ),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin=f"/{ENTITY['step_ms']}", name="Loop step (ms)"),
            rrb.TextLogView(origin=f"/{ENTITY['events']}", name="Events"),
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, series, column_shares=[3, 2]),
        collapse_panels=False,
    )
