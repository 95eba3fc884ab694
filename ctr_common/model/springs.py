"""Linear springs at the tip, solved as part of the equilibrium (docs/model.md §3.8).

A spring j pulls the tip ``x`` towards its anchor ``a_j`` with ``K_j (a_j - x)``. With a fixed
force ``F0`` beside them, the tip force at equilibrium is ``F = F0 + sum_j K_j (a_j - x)``.
:func:`solve_with_springs` solves the shooting unknowns and F together, by Newton on the
whole system, and follows it from a known equilibrium (the guess's, or the robot without
springs) in adaptive steps, so the force never lags behind the shape, branches are followed
and snaps are detected as for a fixed force. The margin reported is the spring-loaded
system's: a spring holds the robot where the same force as a dead load would not.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ctr_common.model.kinematics import jacobian_and_compliance
from ctr_common.model.mechanics import MARGIN_DROP, MARGIN_JUMP, Guess, Model, Solution

__all__ = ["Spring", "solve_with_springs", "spring_force", "spring_kinematics",
           "springs_from_config"]

_NO_GRID = np.empty(0, dtype=np.int64)
#: relative forward-difference step of the combined Newton's Jacobian (unknowns in 1/m, N)
_FD_STEP = 1e-7
#: the springs' force residual at which the equilibrium is solved (N)
_TOL_N = 5e-10
#: Newton iterations per path step, and step halvings of its line search
_NEWTON_ITER = 30
_HALVINGS = 12
#: the shortest step of the path following (a fraction of the way) before a snap is called
_MIN_STEP = 1.0 / 64
#: the path's step grows by this factor after a step that holds, and is cut by it after one
#: that does not
_STEP_FACTOR = 2.0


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


def spring_kinematics(model: Model, sol: Solution, springs: Sequence[Spring], *,
                      method: str = "analytic") -> tuple[np.ndarray, np.ndarray]:
    """J (3, 2n) and C (3, 3) of a spring-held tip, at a solution of :func:`solve_with_springs`.

    The tip force follows the tip, ``dF = -K dx`` with ``K = sum_j K_j``, so the fixed-force
    J and C at the equilibrium's total force (``method`` as in
    :func:`ctr_common.model.kinematics.jacobian_and_compliance`) become
    ``(I + C K)^-1 J`` and ``(I + C K)^-1 C``: the tip's motion per joint motion with the springs
    attached, and per extra force applied beside them (docs/model.md §4.2). World frame.
    """
    springs = springs_from_config(springs)
    if not sol.converged:
        raise ValueError(f"no spring kinematics at an unsolved configuration: {sol.reason}")
    J, C, _ = jacobian_and_compliance(model, sol.q, sol.force, sol=sol, method=method)
    ks = sum(sp.stiffness_n_per_m for sp in springs)
    A = np.eye(3) + ks * C
    return np.linalg.solve(A, J), np.linalg.solve(A, C)


def solve_with_springs(model: Model, q, springs: Sequence[Spring],
                       guess: Guess | None = None, *, force=(0.0, 0.0, 0.0),
                       recover: bool | None = None) -> Solution:
    """Equilibrium at joints q (m, rad) with ``springs`` at the tip and a fixed ``force`` (N)
    beside them. ``guess`` (a previous solution's) warm-starts it and defines the branch, as
    for :meth:`Model.solve`. The solution's ``force`` is the total tip force at equilibrium,
    ``margin`` the spring-loaded system's stability margin, ``potential`` includes the
    springs' energy, and ``details["springs"]`` holds the springs' own force (``force_n``),
    the dead-load margin at that force and the integrations spent. Never raises for a
    configuration the model cannot solve (``converged=False`` and why); ValueError for bad
    arguments."""
    springs = springs_from_config(springs)
    f0 = model.check_force(force)
    qa = model.check_q(q)
    rec = model.recover if recover is None else bool(recover)
    ks = sum(sp.stiffness_n_per_m for sp in springs)
    if ks == 0.0:  # no spring (or all of stiffness 0): the fixed-force solve
        sol = model.solve(qa, f0, guess, recover=recover)
        if not sol.converged:
            return sol
        return replace(sol, details={**sol.details, "springs": {
            "force_n": [0.0, 0.0, 0.0], "integrations": 0,
            "dead_load_margin": float(sol.margin)}})
    abar = sum(sp.stiffness_n_per_m * np.asarray(sp.anchor_m) for sp in springs) / ks
    run = _Follow(model, f0, ks, abar)
    if guess is not None:
        # from the guess's equilibrium to q, the springs on all the way
        start = model.solve(np.asarray(guess.q, float), np.asarray(guess.force, float), guess,
                            newton_only=True)
        if not start.converged:
            return start
        sol = run.follow(start, start.q, qa, 1.0, 1.0, rec)
    else:
        # cold: the robot under F0 alone at q, then the springs stiffened from 0 to K
        start = model.solve(qa, f0, recover=recover)
        if not start.converged:
            return start
        sol = run.follow(start, qa, qa, 0.0, 1.0, rec)
    if not sol.converged:
        return sol
    return _finish(sol, springs, f0, run)


class _Follow:
    """Path following of the spring-loaded equilibrium, joints from q_a to q_b and the
    springs' stiffness scale from s_a to s_b, in adaptive steps.

    Each step solves the whole system at once: unknowns w = (z, F) (the shooting unknowns and
    the tip force), residuals (shooting residuals, G = F - F0 - s K (a - x)), by Newton with a
    forward-difference Jacobian of one-integration rows (:meth:`Model.residuals`). That
    Jacobian stays regular where the springs hold the robot, also where the same force as a
    dead load would not (there the fixed-force problem alone is singular). A step is accepted
    when the spring-loaded margin stays positive and continuous (within a factor 4) and the
    unknowns do not jump."""

    def __init__(self, model: Model, f0: np.ndarray, ks: float, abar: np.ndarray):
        self.model, self.f0, self.ks, self.abar = model, f0, ks, abar
        self.nz = model.n + 2
        self.integrations = 0
        self.snap: Solution | None = None
        self.margin = math.nan         # spring-loaded margin at the last accepted step
        self._J: np.ndarray | None = None      # whole-system Jacobian there
        self._J_new: np.ndarray | None = None  # the last Newton's, until accepted

    # ---------------------------------------------------------------- the system
    def _eval(self, q: np.ndarray, s: float, W: np.ndarray) -> np.ndarray:
        """Residuals (rows, nz + 3) of the rows W (rows, nz + 3) at (q, s)."""
        nz = self.nz
        Q = np.tile(q, (W.shape[0], 1))
        res, tips = self.model._residuals(Q, W[:, nz:], W[:, :nz], _NO_GRID)
        self.integrations += W.shape[0]
        G = W[:, nz:] - self.f0 - s * self.ks * (self.abar - tips)
        return np.hstack([res, G])

    def _jacobian(self, q: np.ndarray, s: float, w: np.ndarray, r: np.ndarray) -> np.ndarray:
        h = _FD_STEP * np.maximum(1.0, np.abs(w))
        W = w + np.diag(h)
        return ((self._eval(q, s, W) - r) / h[:, None]).T  # row k: the step along w_k

    def _det_aligned(self, q: np.ndarray, s: float) -> float:
        """det of the whole system's Jacobian at the aligned, unloaded robot of the same betas
        with the same springs: the reference that makes the margin 1 there (docs/model.md
        §3.8)."""
        # kept on the model across calls (the plant solves the same springs every step)
        cache = self.model.__dict__.setdefault("_spring_refs", {})
        key = (tuple(q[: self.model.n].tolist()), s, self.ks, tuple(self.abar.tolist()),
               tuple(self.f0.tolist()))
        if key not in cache:
            n = self.model.n
            qa = q.copy()
            qa[n:] = q[n]
            w = np.zeros(self.nz + 3)
            r = self._eval(qa, s, w[None, :])[0]
            if len(cache) > 256:
                cache.clear()
            cache[key] = float(np.linalg.det(self._jacobian(qa, s, w, r)))
        return cache[key]

    def newton(self, q: np.ndarray, s: float, w0: np.ndarray
               ) -> tuple[np.ndarray, float] | None:
        """(w, margin) of the equilibrium at (q, s) next to w0, or None."""
        nz, tol_z = self.nz, 0.5 * self.model.tol
        w = w0.copy()
        r = self._eval(q, s, w[None, :])[0]
        # start from the Jacobian of the last equilibrium (a chord step: renewed below when it
        # does not cut the residual tenfold)
        J = self._J if self._J is not None else self._jacobian(q, s, w, r)
        fresh = self._J is None
        moved = False
        for _ in range(_NEWTON_ITER):
            if np.abs(r[:nz]).max() < tol_z and np.linalg.norm(r[nz:]) < _TOL_N:
                break
            try:
                dw = -np.linalg.solve(J, r)
            except np.linalg.LinAlgError:
                dw = np.full_like(w, np.nan)
            if not np.all(np.isfinite(dw)):
                if fresh:
                    return None
                J, fresh = self._jacobian(q, s, w, r), True
                continue
            big = float(np.abs(dw[:nz]).max())
            if big > self.model.max_step:
                dw *= self.model.max_step / big
            nrm, lam, ok = float(np.linalg.norm(r)), 1.0, False
            for _ls in range(_HALVINGS):
                wt = w + lam * dw
                rt = self._eval(q, s, wt[None, :])[0]
                if np.all(np.isfinite(rt)) and np.linalg.norm(rt) < (1.0 - 1e-4 * lam) * nrm:
                    ok = True
                    break
                lam *= 0.5
            if not ok:
                if fresh:
                    return None
                J, fresh = self._jacobian(q, s, w, r), True
                continue
            w, r_old, r = wt, r, rt
            moved = True
            fresh = False
            if np.linalg.norm(r) > 0.1 * np.linalg.norm(r_old):
                J, fresh = self._jacobian(q, s, w, r), True
        else:
            return None
        if float(np.abs(w[:nz] - w0[:nz]).max()) > self.model.max_jump:
            return None  # another branch
        if moved or not fresh:  # the margin is that of the equilibrium reached
            J = self._jacobian(q, s, w, r)
        margin = float(np.linalg.det(J)) / self._det_aligned(q, s)
        self._J_new = J
        return w, margin

    # ---------------------------------------------------------------- the path
    def _solution(self, q: np.ndarray, w: np.ndarray) -> Solution | None:
        nz = self.nz
        g = Guess(z=w[:nz].copy(), q=q, force=w[nz:].copy(), tip=np.zeros(3))
        sol = self.model.solve(q, w[nz:], g, newton_only=True)
        self.integrations += 1
        return sol if sol.converged else None

    def follow(self, cur: Solution, qa: np.ndarray, qb: np.ndarray, sa: float, sb: float,
               recover: bool) -> Solution:
        nz = self.nz
        w = np.concatenate([self.model_z(cur), cur.force])
        if sa == sb:
            # a warm path starts at a spring equilibrium: its margin is the reference of the
            # first step's continuity check
            got = self.newton(qa, sa, w)
            if got is not None and got[1] > 0.0:
                w, self.margin = got
                self._J = self._J_new
        t, dt = 0.0, 1.0
        why = ""
        q = qa
        while t < 1.0:
            dt = min(dt, 1.0 - t)
            tn = 1.0 if dt >= 1.0 - t else t + dt
            q, s = qa + tn * (qb - qa), sa + tn * (sb - sa)
            got = self.newton(q, s, w)
            if got is not None and got[1] > 0.0 and (
                    not math.isfinite(self.margin)
                    or MARGIN_DROP * self.margin <= got[1] <= MARGIN_JUMP * self.margin):
                w, self.margin = got
                self._J = self._J_new
                t = tn
                dt = min(_STEP_FACTOR * dt, 1.0)
                continue
            dt *= 1.0 / _STEP_FACTOR
            if dt >= _MIN_STEP:
                continue
            # even a short step loses the branch: the spring-held robot snaps here
            before = self._solution(qa + t * (qb - qa), w)
            tip_before = before.tip if before is not None else cur.tip
            if not recover:
                why = (f"the springs' equilibrium branch ends at {100 * t:.1f} % of the way "
                       f"(a snap; last margin {self.margin:.3g})")
                break
            landed = self.model.solve(q, w[nz:], before.guess if before else cur.guess,
                                      recover=True)
            self.integrations += 1
            if not landed.converged:
                why = f"no equilibrium after the branch ended: {landed.reason}"
                break
            self.margin = math.nan  # a new branch: no continuity with the old margin
            self._J = None
            got = self.newton(q, s, np.concatenate([self.model_z(landed), landed.force]))
            if got is None or not got[1] > 0.0:
                why = "no stable spring equilibrium on the branch the robot snapped to"
                break
            w, self.margin = got
            self._J = self._J_new
            if self.snap is None:
                after = self._solution(q, w)
                self.snap = replace(landed, details={
                    **landed.details, "tip_before": np.asarray(tip_before).tolist(),
                    "tip_after": (after.tip if after is not None else landed.tip).tolist()})
            t, dt = tn, 1.0
        else:
            sol = self._solution(qb, w)
            if sol is not None:
                return sol
            why = "the springs' equilibrium did not re-solve as a fixed-force equilibrium"
        return self.model._unsolved(qb, w[nz:], why, cur.guess)

    def model_z(self, sol: Solution) -> np.ndarray:
        z = np.asarray(sol.guess.z, dtype=float)
        if z.shape[0] == self.nz:
            return z.copy()
        out = np.zeros(self.nz)
        out[: z.shape[0]] = z
        return out


def _finish(sol: Solution, springs, f0: np.ndarray, run: _Follow) -> Solution:
    """The solution with the springs' energy, force, margin and snap added."""
    p = sol.tip
    potential = sol.energy - float(f0 @ p) + sum(
        0.5 * sp.stiffness_n_per_m * float(np.sum((np.asarray(sp.anchor_m) - p) ** 2))
        for sp in springs)
    details = {**sol.details, "springs": {"force_n": (sol.force - f0).tolist(),
                                          "integrations": run.integrations,
                                          "dead_load_margin": float(sol.margin)}}
    sol = replace(sol, margin=run.margin, potential=potential, details=details,
                  guess=replace(sol.guess, margin=run.margin))
    snap = run.snap
    if snap is None:
        return sol
    details.update({k: v for k, v in snap.details.items()
                    if k in ("snap", "tip_before", "tip_after")})
    before, after = np.asarray(snap.details["tip_before"]), np.asarray(snap.details["tip_after"])
    # the jump of the snap itself: from the last stable tip to where the robot landed
    return replace(sol, details=details, snapped=True,
                   tip_jump=float(np.linalg.norm(after - before)))
