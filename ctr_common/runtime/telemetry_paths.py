"""Where a run's telemetry lives in a Rerun recording: its timelines and entity paths.

Frames and units are :mod:`ctr_common.runtime.telemetry`'s: the 3D scene under ``world/`` in
metres in the robot base frame, scalars under ``plots/`` with their unit in their name.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

__all__ = [
    "ENTITY",
    "TIMELINE_SIM_TIME",
    "TIMELINE_TICK",
    "joint_entity",
    "joint_names",
    "scalar_entity",
    "tube_entity",
]

TIMELINE_TICK = "tick"
"""Sequence timeline: control step index k."""
TIMELINE_SIM_TIME = "sim_time"
"""Duration timeline: step time in s (simulated clock in lockstep, wall clock in realtime)."""

ENTITY: Mapping[str, str] = MappingProxyType(
    {
        # 3D scene, metres, robot base frame
        "world": "world",
        "tip_true": "world/tip/true",  # Points3D: plant truth tip position (m)
        "tip_measured": "world/tip/measured",  # Points3D: triangulated tip (m)
        "tip_desired": "world/tip/desired",  # Points3D: setpoint x_d(t) (m)
        "desired_path": "world/desired_path",  # LineStrips3D, static: whole trajectory (m)
        "tubes": "world/tubes",  # LineStrips3D per tube: world/tubes/1 .. /n (m)
        "ume": "world/ume",  # Ellipsoids3D: unified manipulability ellipsoid at the tip
        # time series
        "plots": "plots",
        "tip_error_mm": "plots/tip_error_mm",  # |x - x_d| (mm)
        "isotropy": "plots/isotropy",  # sigma_min / sigma_max of J (-)
        "cost": "plots/cost",  # manipulability reshaping cost (-)
        "margin": "plots/margin",  # stability (snap) margin (-)
        "joints": "plots/joints",  # plots/joints/beta_i (m), plots/joints/alpha_i (rad)
        "step_ms": "plots/step_ms",  # control loop step duration (ms)
        "tip_force_n": "plots/tip_force_n",  # |F| at the tip, springs included (N)
        # text log: snaps, faults, limits, and skipped bad input
        "events": "log/events",
    }
)
"""Entity paths of a run (keys are short names, values are Rerun entity paths, no leading ``/``).

Per-tube and per-joint paths are built with :func:`tube_entity` and :func:`joint_entity`:
``world/tubes/1`` .. ``world/tubes/n`` and ``plots/joints/beta_1`` .. ``plots/joints/alpha_n``.
"""


def tube_entity(i: int) -> str:
    """Entity path of tube ``i`` (1-based, 1 = innermost) backbone: ``world/tubes/<i>``."""
    return f"{ENTITY['tubes']}/{i}"


def scalar_entity(name: str) -> str:
    """Entity path of scalar ``name`` (e.g. ``"tip_error_mm"``): ``plots/<name>``."""
    return f"{ENTITY['plots']}/{name}"


def joint_names(n_tubes: int) -> list[str]:
    """Names of q's components in order: ``beta_1..beta_n`` (m) then ``alpha_1..alpha_n`` (rad)."""
    return [f"beta_{i}" for i in range(1, n_tubes + 1)] + [
        f"alpha_{i}" for i in range(1, n_tubes + 1)
    ]


def joint_entity(name: str) -> str:
    """Entity path of joint ``name`` (``"beta_2"``, ``"alpha_3"``): ``plots/joints/<name>``."""
    return f"{ENTITY['joints']}/{name}"
