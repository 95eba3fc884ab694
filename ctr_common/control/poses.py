"""Joint-space pose sequences: the robot taken through a list of configurations, waiting at
each (``[controller] task = "poses"``; ``ctr calibrate collect`` through the system;
docs/model.md §8).

The path from one pose ``p`` to the next ``q`` has three linear pieces in joint space:

1. un-turn: every alpha_i goes to alpha_1 of ``p`` (the tubes aligned; the reverse of how
   ``p`` was reached);
2. move aligned: the betas go from ``p``'s to ``q``'s and the common angle turns the short
   way to ``q``'s alpha_1;
3. turn: each relative angle alpha_i - alpha_1 goes from 0 to ``q``'s, the short way.

Piece 3 is how a cold model solve reaches ``q`` from its aligned configuration, so the robot
and a fit's solves end on the same branch. Eq. 17 and the tip order are linear in beta, so a
straight line between two configurations that satisfy them satisfies them too. Each piece
takes as many control periods as its slowest joint needs at the given speeds. At ``q`` the
robot waits ``settle_s`` and is then held ``hold_s`` with the pose announced.

With a ``model``, the path is walked on it first (warm solves row by row from the start, the
branch the robot follows, known tip ``springs`` included): a pose whose path makes the model
snap, fail, or fall below the stability margin ``min_margin`` is skipped, the robot staying
where it was, and the reason is kept in :attr:`PoseSchedule.skipped`. The same floor keeps the
steering laws' steps (``[controller] min_margin``).

Units: beta in m, alpha in rad, times in s; ``q = [beta_1..n, alpha_1..n]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ctr_common.control.limits import eq17_violation_m
from ctr_common.model.robot import Robot

if TYPE_CHECKING:
    from ctr_common.model.mechanics import Model, Solution

__all__ = ["PoseSchedule", "pose_schedule", "spread_configurations"]


def _wrap(a: np.ndarray | float) -> np.ndarray:
    """Angles (rad) wrapped to (-pi, pi]."""
    return math.pi - np.mod(math.pi - np.asarray(a, dtype=float), 2 * math.pi)


def spread_configurations(robot: Robot, count: int, seed: int, *,
                          clearance_m: float = 0.005) -> np.ndarray:
    """``count`` joint configurations (count, 2n), seeded: betas uniform inside eq. 17 and
    the tip order (with ``clearance_m`` to every bound), each alpha uniform in (-pi, pi]."""
    rng = np.random.default_rng([seed, 11])
    n, L = robot.n, robot.lengths
    lim = robot.limits
    out = []
    tries = 0
    while len(out) < count:
        tries += 1
        if tries > 1000 * count + 10_000:
            raise ValueError(f"no configuration of robot {robot.name!r} lies {clearance_m} m "
                             "inside eq. 17 and the tip order: lower the clearance")
        beta = np.empty(n)
        beta[0] = rng.uniform(-lim.beta_min_m + clearance_m, -(n - 1) * lim.eps_m - 0.02)
        ok = True
        for i in range(1, n):
            lo = beta[i - 1] + lim.eps_m + clearance_m
            hi = min(beta[i - 1] + L[i - 1] - L[i] - clearance_m,
                     -(n - 1 - i) * lim.eps_m - clearance_m)
            if hi <= lo:
                ok = False
                break
            beta[i] = rng.uniform(lo, hi)
        if not ok or eq17_violation_m(robot, beta) > 0:
            continue
        out.append(np.concatenate([beta, rng.uniform(-math.pi, math.pi, n)]))
    return np.array(out).reshape(count, 2 * n)


@dataclass(frozen=True)
class PoseSchedule:
    """The joint command of every control tick of a pose sequence.

    ``q``: (K, 2n) command of tick k; ``targets``: (P, 2n) the poses as commanded (angles
    continuous, equal to the requested ones modulo 2 pi; a skipped pose's row is where the
    robot stayed); ``announce``: (P,) the tick from which pose i is held and announced (-1:
    skipped); ``hold_ticks``: how many ticks it is held from there; ``skipped``: pose index
    -> why the model guard left it out.
    """

    q: np.ndarray
    targets: np.ndarray
    announce: np.ndarray
    hold_ticks: int
    period_s: float
    skipped: dict[int, str] = field(default_factory=dict)

    @property
    def ticks(self) -> int:
        return len(self.q)

    @property
    def duration_s(self) -> float:
        return self.ticks * self.period_s

    def at(self, k: int) -> np.ndarray:
        """The command of tick ``k`` (the last pose is held after the end)."""
        return self.q[min(max(int(k), 0), self.ticks - 1)].copy()

    def pose_announced_at(self, k: int) -> int | None:
        """The index of the pose whose hold starts at tick ``k``, or None."""
        if k < 0:
            return None
        hit = np.nonzero(self.announce == int(k))[0]
        return int(hit[0]) if len(hit) else None


def pose_schedule(robot: Robot, q_start: np.ndarray, poses: np.ndarray, *, period_s: float,
                  max_speed_beta_m_s: float, max_speed_alpha_rad_s: float,
                  settle_s: float, hold_s: float, model: Model | None = None,
                  min_margin: float = 0.1, springs: Sequence = ()) -> PoseSchedule:
    """The schedule that takes the robot from ``q_start`` through ``poses`` (P, 2n) in turn
    (the module text says how; with ``model``, poses whose path the model finds unstable are
    skipped). ValueError naming the pose when one is outside eq. 17 or the tip order, or is
    not finite, or when the model cannot solve ``q_start``; the speeds and times must be > 0
    (``settle_s`` >= 0), ``min_margin`` in [0, 1)."""
    n = robot.n
    q_start = np.asarray(q_start, dtype=float).reshape(-1)
    poses = np.asarray(poses, dtype=float)
    if q_start.shape != (2 * n,) or not np.isfinite(q_start).all():
        raise ValueError(f"start configuration must be {2 * n} finite numbers")
    if poses.ndim != 2 or poses.shape[1] != 2 * n or len(poses) == 0:
        raise ValueError(f"poses must be (P, {2 * n}) with P >= 1, got {poses.shape}")
    if not (period_s > 0 and max_speed_beta_m_s > 0 and max_speed_alpha_rad_s > 0
            and hold_s > 0 and settle_s >= 0):
        raise ValueError("period, speeds and hold must be > 0, settle >= 0")
    for i, p in enumerate(poses):
        if not np.isfinite(p).all():
            raise ValueError(f"pose {i} is not finite")
        if not robot.within_limits(p[:n]):
            raise ValueError(f"pose {i}: beta = {np.round(p[:n], 6).tolist()} m is outside "
                             "eq. 17 or the tip order")
    if not 0.0 <= min_margin < 1.0:
        raise ValueError(f"min_margin must be in [0, 1), got {min_margin}")
    walk = None if model is None else _Walk(model, q_start, min_margin, springs)
    step = np.concatenate([np.full(n, max_speed_beta_m_s), np.full(n, max_speed_alpha_rad_s)])
    step = step * period_s

    rows: list[np.ndarray] = []

    def line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        m = max(1, math.ceil(float(np.max(np.abs(b - a) / step)) - 1e-9))
        for j in range(1, m + 1):
            rows.append(a + (j / m) * (b - a))
        return b

    settle = math.ceil(settle_s / period_s - 1e-9)
    hold = max(1, math.ceil(hold_s / period_s - 1e-9))
    here = q_start.copy()
    targets, announce, skipped = [], [], {}
    for i, p in enumerate(poses):
        first, came_from = len(rows), here
        aligned = here.copy()
        aligned[n:] = here[n]
        here = line(here, aligned) if not np.array_equal(here, aligned) else here
        common = here[n] + float(_wrap(p[n] - here[n]))
        moved = np.concatenate([p[:n], np.full(n, common)])
        here = line(here, moved)
        target = moved.copy()
        target[n:] = common + _wrap(p[n:] - p[n])
        here = line(here, target)
        why = walk.along(rows[first:]) if walk is not None else ""
        if why:  # the robot stays where it was; the next pose starts from there
            del rows[first:]
            here = came_from
            skipped[i] = why
            targets.append(came_from.copy())
            announce.append(-1)
            continue
        rows.extend([target] * settle)
        announce.append(len(rows))
        rows.extend([target] * hold)
        targets.append(target)
    if not rows:  # every pose skipped: the robot holds its start for one tick
        rows.append(q_start.copy())
    return PoseSchedule(q=np.array(rows), targets=np.array(targets),
                        announce=np.array(announce, dtype=int), hold_ticks=hold,
                        period_s=float(period_s), skipped=skipped)


class _Walk:
    """The model carried along the robot's path: warm solves from the last accepted row, so
    it stays on the robot's branch; a path is accepted only whole."""

    def __init__(self, model: Model, q_start: np.ndarray, min_margin: float,
                 springs: Sequence) -> None:
        from ctr_common.model.springs import solve_with_springs

        self.model, self.floor, self.springs = model, float(min_margin), tuple(springs)
        self._solve = solve_with_springs
        sol = self._solve(model, q_start, self.springs)
        if not sol.converged:
            raise ValueError(f"the model cannot solve the start configuration: {sol.reason}")
        self.sol: Solution = sol

    def along(self, rows: list[np.ndarray]) -> str:
        """Why the path through ``rows`` is not safe on the model ("" when it is; then the
        walk moves to its end)."""
        sol = self.sol
        for k, q in enumerate(rows):
            if k and np.array_equal(q, rows[k - 1]):
                continue
            sol = self._solve(self.model, q, self.springs, sol.guess)
            if not sol.converged:
                return f"the model cannot solve its path ({sol.reason})"
            if sol.snapped:
                return (f"the model snaps on its path (tip jump "
                        f"{1e3 * float(sol.tip_jump):.1f} mm)")
            if not sol.margin >= self.floor:  # (NaN: no usable margin, refused too)
                return (f"the model's stability margin falls to {sol.margin:.3f} on its path "
                        f"(floor {self.floor:g})")
        self.sol = sol
        return ""
