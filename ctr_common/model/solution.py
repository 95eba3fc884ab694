"""What the model returns: equilibria, warm starts and the rows of J and C (docs/model.md §3-4).

Frames and units: world frame (origin at the entry point, z along insertion), metres, radians,
newtons, joules. :class:`~ctr_common.model.mechanics.Model` makes these; they are importable
from :mod:`ctr_common.model.mechanics` too.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

__all__ = [
    "BatchSolution",
    "Guess",
    "Residuals",
    "Sensitivities",
    "SensitivityRows",
    "Solution",
    "TipRows",
]


# Guess and Solution are read-only by convention, not frozen: a frozen dataclass's constructor
# sets every field through object.__setattr__, a cost on every warm solve (docs/benchmarks.md,
# Mechanics), and the arrays in them could be written to anyway.
@dataclass(slots=True, eq=False)
class Guess:
    """Warm-start state: shooting unknowns and the configuration they solve (read-only).

    ``z`` holds ``uz_1..n(0)`` (1/m) and ``(R^T m)_xy(0) / sum kb`` (1/m; zero when unloaded).
    """

    z: np.ndarray                 # (n,) or (n+2,) the unknowns, 1/m
    q: np.ndarray                 # (2n,) the joint values they solve, m | rad
    force: np.ndarray             # (3,) the tip force, N, world frame
    tip: np.ndarray               # (3,) the tip there, m, world frame
    margin: float = 1.0           # the stability margin there
    B: np.ndarray | None = None   # residual Jacobian at the solution (chord steps reuse it)


@dataclass(slots=True, eq=False)
class Solution:
    """An equilibrium of the robot (or the reason none was found); read-only.

    Frames and units: world frame (origin at the entry point, z along insertion), metres,
    radians, newtons, joules. ``backbone[k]`` is the centreline at arc length ``s[k]``; tube i's
    exposed part is ``backbone[: tube_end_index[i] + 1]``.
    """

    converged: bool
    reason: str                # "converged", or why no equilibrium was found
    q: np.ndarray              # (2n,) joint values, m | rad
    force: np.ndarray          # (3,) tip force, N
    tip: np.ndarray            # (3,) m
    tip_rotation: np.ndarray   # (3, 3) tip frame (tube 1's material frame)
    s: np.ndarray              # (N,) arc length of the nodes, m
    backbone: np.ndarray       # (N, 3) centreline at s, m
    twist: np.ndarray          # psi_i(s), rad, (N, n)
    torsion: np.ndarray        # uz_i(s), 1/m, (N, n)
    moment_body: np.ndarray    # R^T m (s), N m, (N, 3)
    tube_end_index: tuple[int, ...]  # node of each tube's tip
    margin: float              # det B / det B_aligned: > 0 on the stable branch
    energy: float              # elastic energy, J (includes the straightened parts behind s = 0)
    potential: float           # energy - F . tip, J
    iterations: int            # Newton iterations of the last solve
    residual: float            # norm of its final residuals, 1/m
    grid: np.ndarray           # RK4 steps per segment (pass back as grid= to reuse)
    guess: Guess | None        # warm start for a next solve (None if unsolved)
    snapped: bool = False
    tip_jump: float = 0.0      # m, tip displacement of the snap
    details: dict = field(default_factory=dict)

    def tube_backbone(self, i: int) -> np.ndarray:
        """Exposed centreline of tube ``i`` (0-based, 0 innermost), (M, 3) m."""
        return self.backbone[: self.tube_end_index[i] + 1]

    def summary(self) -> dict:
        """JSON-ready summary (tip in mm)."""
        return {
            "converged": self.converged,
            "reason": self.reason,
            "q": [float(v) for v in self.q],
            "force_n": [float(v) for v in self.force],
            "tip_mm": [float(v) * 1e3 for v in self.tip],
            "margin": float(self.margin),
            "energy_j": float(self.energy),
            "potential_j": float(self.potential),
            "iterations": int(self.iterations),
            "residual_per_m": float(self.residual),
            "snapped": bool(self.snapped),
            "tip_jump_mm": float(self.tip_jump) * 1e3,
        }


class Sensitivities(NamedTuple):
    """Tips of solved rows with their exact first derivatives (world frame); row b is
    configuration b of the batch."""

    tips: np.ndarray   # (B, 3) m
    J: np.ndarray      # (B, 3, 2n) dx/dq: m/m (beta), m/rad (alpha)
    C: np.ndarray      # (B, 3, 3) dx/dF, m/N
    ok: np.ndarray     # (B,) the row's residual is converged and its B regular
    B: np.ndarray      # (B, n+2, n+2) residual Jacobian dr/dz (loaded form; chord steps)
    dz: np.ndarray     # (B, n+2, 2n+3) dz/d[beta, alpha, F]: how the unknowns move


class TipRows(NamedTuple):
    """Tips of a batch of rows solved near one equilibrium (:meth:`Model.solve_tips`)."""

    tips: np.ndarray      # (B, 3) m, world frame
    ok: np.ndarray        # (B,) bool: converged, on the guess's branch
    unknowns: np.ndarray  # (B, n+2) the rows' unknowns (1/m; loaded formulation)


class SensitivityRows(NamedTuple):
    """Rows solved near one equilibrium with their J and C (:meth:`Model.solve_sensitivities`)."""

    tips: np.ndarray      # (B, 3) m, world frame
    J: np.ndarray         # (B, 3, 2n) dx/dq: m/m (beta), m/rad (alpha)
    C: np.ndarray         # (B, 3, 3) dx/dF, m/N
    ok: np.ndarray        # (B,) bool: converged, on the branch, J and C finite
    unknowns: np.ndarray  # (B, n+2) the rows' unknowns (1/m; loaded formulation)


class Residuals(NamedTuple):
    """Shooting residuals and tips of rows at given unknowns (:meth:`Model._residuals`)."""

    residuals: np.ndarray  # (B, n+2) 1/m
    tips: np.ndarray       # (B, 3) m, world frame


class BatchSolution(Sequence):
    """Solutions of a batch: a sequence of :class:`Solution` with stacked array views."""

    def __init__(self, solutions: list[Solution]):
        self._sols = solutions
        self.tips = np.array([s.tip for s in solutions]).reshape(len(solutions), 3)
        self.converged = np.array([s.converged for s in solutions], dtype=bool)
        self.margins = np.array([s.margin for s in solutions], dtype=float)

    def __len__(self) -> int:
        return len(self._sols)

    def __getitem__(self, i):  # type: ignore[override]
        return self._sols[i]

    def __iter__(self) -> Iterator[Solution]:
        return iter(self._sols)
