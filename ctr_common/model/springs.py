"""Linear springs at the tip, solved as part of the equilibrium (docs/model.md §3.8).

A spring j pulls the tip ``p`` towards its anchor ``a_j`` with ``K_j (a_j - p)``. With a fixed
force ``F0`` beside them, the tip force at equilibrium is

    F = F0 + sum_j K_j (a_j - p(q, F))

where ``p(q, F)`` is the model's tip under the dead load F. :func:`solve_with_springs` solves
``G(F) = F - F0 - K (a_bar - p(q, F)) = 0`` (``K = sum K_j``, ``a_bar`` the stiffness-weighted
anchor) by Newton on F with the Jacobian ``I + K C``, C = dp/dF the tip compliance (central
differences, re-evaluated when an iterate does not halve the residual or the branch changes).
``I + K C`` is never singular (C is symmetric positive definite on a stable branch), so the
force does not lag one step behind the shape: the returned solution is the equilibrium of the
robot with its springs, to ``tol_n`` (N).

Every inner solve is an ordinary warm-started :meth:`Model.solve` at a fixed force, so branches,
continuation and snapping work as for a fixed force. Stability: an equilibrium is accepted when
it is stable under the dead load of its own force. A spring only adds stiffness (the second
variation of the potential gains ``K |dp|^2``), so this is conservative: the spring-held robot
is stable wherever the model says so, and the model may call a snap a little before the
spring-held robot would snap. The margin of the spring-loaded system itself,
``det(B) det(I + K C) / det(B_aligned)``, is reported in ``details["spring_margin"]``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ctr_common.model.mechanics import Guess, Model, Solution

__all__ = ["Spring", "solve_with_springs", "spring_force", "springs_from_config"]

#: force step of the compliance's central differences (N); the kinematics' default
_DF = 2e-4
#: how exactly an inner solve gives the tip (m): below K times this, the springs' residual is
#: round-off of the tip, and the iteration stops even if it is above ``tol_n``
_TIP_ACCURACY_M = 3e-12
#: step halvings of the springs' damped Newton iteration
_HALVINGS = 8


@dataclass(frozen=True)
class Spring:
    """A linear spring from the tip to ``anchor_m`` (m, world frame), ``stiffness_n_per_m``
    (N/m, >= 0; the paper's 0.154 N/mm is 154 N/m). Zero rest length: it pulls with
    ``K (anchor - tip)``."""

    anchor_m: tuple[float, float, float]
    stiffness_n_per_m: float

    def __post_init__(self) -> None:
        try:
            a = tuple(float(v) for v in self.anchor_m)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"spring anchor_m must be 3 numbers (m), got {self.anchor_m!r}"
                             ) from exc
        if len(a) != 3 or not all(math.isfinite(v) for v in a):
            raise ValueError(f"spring anchor_m must be 3 finite numbers (m), got "
                             f"{self.anchor_m!r}")
        k = self.stiffness_n_per_m
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not (
                math.isfinite(k) and k >= 0.0):
            raise ValueError(f"spring stiffness_n_per_m must be a finite number >= 0 (N/m), "
                             f"got {k!r}")
        object.__setattr__(self, "anchor_m", a)
        object.__setattr__(self, "stiffness_n_per_m", float(k))

    @classmethod
    def from_dict(cls, d: Mapping) -> Spring:
        """From ``{anchor_m = [x, y, z], stiffness_n_per_m = K}`` (a deploy file's table)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a spring must be a table {{anchor_m, stiffness_n_per_m}}, got "
                             f"{d!r}")
        extra = set(d) - {"anchor_m", "stiffness_n_per_m"}
        missing = {"anchor_m", "stiffness_n_per_m"} - set(d)
        if extra or missing:
            raise ValueError(f"a spring takes exactly anchor_m and stiffness_n_per_m"
                             f"{'; unknown ' + ', '.join(sorted(extra)) if extra else ''}"
                             f"{'; missing ' + ', '.join(sorted(missing)) if missing else ''}")
        return cls(tuple(d["anchor_m"]), d["stiffness_n_per_m"])

    def to_dict(self) -> dict:
        return {"anchor_m": list(self.anchor_m), "stiffness_n_per_m": self.stiffness_n_per_m}

    def force_on(self, tip: np.ndarray) -> np.ndarray:
        """Force on the tip at ``tip`` (m): ``K (anchor - tip)``, N."""
        return self.stiffness_n_per_m * (np.asarray(self.anchor_m) - np.asarray(tip, float))


def springs_from_config(items: Iterable) -> tuple[Spring, ...]:
    """Springs from a list of tables or Spring objects; ValueError naming the bad one."""
    out = []
    for i, d in enumerate(items):
        try:
            out.append(d if isinstance(d, Spring) else Spring.from_dict(d))
        except ValueError as exc:
            raise ValueError(f"springs[{i}]: {exc}") from None
    return tuple(out)


def spring_force(springs: Sequence[Spring], tip) -> np.ndarray:
    """Total force of the springs on a tip at ``tip`` (m), N, world frame."""
    f = np.zeros(3)
    for sp in springs:
        f += sp.force_on(tip)
    return f


def _compliance(model: Model, sol: Solution) -> np.ndarray | None:
    """dp/dF (3, 3) m/N at a solution by central differences (None if a row fails)."""
    Q = np.tile(sol.q, (6, 1))
    F = np.tile(sol.force, (6, 1))
    for j in range(3):
        F[2 * j, j] += 0.5 * _DF
        F[2 * j + 1, j] -= 0.5 * _DF
    tips, ok, _ = model.solve_tips(Q, F, sol.guess, grid=sol.grid)
    if not ok.all():
        return None
    return ((tips[0::2] - tips[1::2]) / _DF).T


def solve_with_springs(model: Model, q, springs: Sequence[Spring],
                       guess: Guess | None = None, *, force=(0.0, 0.0, 0.0),
                       tol_n: float = 5e-10, max_iter: int = 60,
                       recover: bool | None = None) -> Solution:
    """Equilibrium at joints q (m, rad) with ``springs`` at the tip and a fixed ``force`` (N)
    beside them. ``guess`` (a previous solution's) warm-starts it and defines the branch, as
    for :meth:`Model.solve`. The solution's ``force`` is the total tip force at equilibrium,
    ``potential`` includes the springs' energy, and ``details["springs"]`` holds the springs'
    own force (``force_n``), the Newton iterations on F and ``spring_margin``. Never raises for
    a configuration the model cannot solve (``converged=False`` and why); ValueError for bad
    arguments."""
    springs = springs_from_config(springs)
    f0 = model.check_force(force)
    qa = model.check_q(q)
    ks = sum(sp.stiffness_n_per_m for sp in springs)
    if ks == 0.0:  # no spring (or all of stiffness 0): the fixed-force solve
        return model.solve(qa, f0, guess, recover=recover)
    abar = sum(sp.stiffness_n_per_m * np.asarray(sp.anchor_m) for sp in springs) / ks

    def residual(s: Solution) -> np.ndarray:
        return s.force - f0 - ks * (abar - s.tip)

    F = np.array(guess.force, dtype=float) if guess is not None else f0.copy()
    sol = model.solve(qa, F, guess, recover=recover)
    if not sol.converged:
        return sol
    snap = sol if sol.snapped else None
    C = _compliance(model, sol)
    fresh = True  # C was evaluated at sol
    G = residual(sol)
    solves = 1
    while float(np.linalg.norm(G)) > tol_n:
        if solves >= max_iter:
            return _fail(model, qa, sol, f"the spring force did not converge in {max_iter} "
                         f"solves (residual {np.linalg.norm(G):.3g} N)")
        if C is None:
            return _fail(model, qa, sol, "the tip compliance could not be evaluated for the "
                         "springs' Newton step (too close to a fold?)")
        dF = -np.linalg.solve(np.eye(3) + ks * C, G)
        g = float(np.linalg.norm(G))
        new, lam = None, 1.0
        # damped Newton: halve the step until the residual falls, on the same branch
        for _ in range(_HALVINGS):
            trial = model.solve(qa, sol.force + lam * dF, sol.guess, recover=False)
            solves += 1
            if trial.converged and float(np.linalg.norm(residual(trial))) < g:
                new = trial
                break
            lam *= 0.5
        if new is None and g <= ks * _TIP_ACCURACY_M:
            break  # the force is as exact as the model's tip: nothing left to gain
        if new is None and not fresh:  # the step came from an older compliance: renew it
            C, fresh = _compliance(model, sol), True
            continue
        if new is None:
            # no step along the branch lowers the residual: the branch ends (a snap) or the
            # springs pull beyond what the model can hold
            if not (model.recover if recover is None else recover):
                return _fail(model, qa, sol, "the springs' equilibrium is not on this branch "
                             "(it ends before the springs' force is reached)")
            new = model.solve(qa, sol.force + lam * dF, sol.guess, recover=True)
            solves += 1
            if not new.converged:
                return _fail(model, qa, new, f"at the springs' force "
                             f"{(sol.force + lam * dF).tolist()} N: {new.reason}")
            if not new.snapped:
                return _fail(model, qa, new, "the springs' Newton step does not lower the "
                             f"residual ({g:.3g} N)")
            snap = snap or new
        G_new = residual(new)
        fresh = False
        if new.snapped or float(np.linalg.norm(G_new)) > 0.1 * g:
            C, fresh = _compliance(model, new), True
        sol, G = new, G_new
    it = solves - 1
    fs = sol.force - f0
    spring_margin = math.nan
    Cm = C if C is not None else _compliance(model, sol)
    if Cm is not None:
        spring_margin = float(sol.margin * np.linalg.det(np.eye(3) + ks * Cm))
    p = sol.tip
    potential = sol.energy - float(f0 @ p) + sum(
        0.5 * sp.stiffness_n_per_m * float(np.sum((np.asarray(sp.anchor_m) - p) ** 2))
        for sp in springs)
    details = {**sol.details, "springs": {"force_n": fs.tolist(), "iterations": it,
                                          "spring_margin": spring_margin}}
    if snap is not None and not sol.snapped:
        details.update({k: v for k, v in snap.details.items() if k in ("snap", "tip_before")})
    before = (np.asarray(snap.details.get("tip_before", guess.tip if guess else p))
              if snap is not None else None)
    return replace(sol, potential=potential, details=details,
                   snapped=snap is not None,
                   tip_jump=float(np.linalg.norm(p - before)) if before is not None else 0.0)


def _fail(model: Model, q: np.ndarray, sol: Solution, reason: str) -> Solution:
    return model.unsolved(q, sol.force, reason, sol.guess)
