"""Tip-loaded Cosserat model of a concentric tube robot (docs/model.md §3), with snapping.

``Model(robot).solve(q, force)`` returns the equilibrium shape of the robot for joint values
``q = [beta_1..n, alpha_1..n]`` (m, rad) under a tip force (N, world frame). The world frame has
its origin at the entry point ``s = 0`` and its z axis along the insertion direction; the part
``s < 0`` is held straight by the entry guide.

Branches and snapping
---------------------
The robot is multistable, so a solve is always *continued* from a known equilibrium:

* warm (``guess=`` a previous solution's ``guess``): quasi-Newton from the previous unknowns and
  residual Jacobian (docs/model.md §3.4; Newton if it does not converge); if that fails, or
  converges with a non-positive margin, or jumps too far, the previous solution is continued
  to the new configuration in adaptive steps;
* cold (no guess): continued from the aligned, unloaded configuration of the same betas (all
  alpha equal, no twist: its equilibrium is known exactly) along the shortest rotation.

The stability margin is ``det(B) / det(B_aligned)``, B the exact residual Jacobian of the
shooting problem: 1 at the aligned configuration, positive on the branch connected to it, zero
at a fold. When a continuation meets a fold, the branch is lost: the robot snaps. With
``recover=True`` the model then finds the stable equilibria reachable by continuation from the
aligned configuration along the other windings of the relative base rotations (each path keeping
margin > 0) and lands on the one with the least potential energy, reporting ``snapped=True``
and the tip jump. With ``recover=False`` the solve reports ``converged=False`` and why.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from ctr_common.model import shooting as _k
from ctr_common.model.robot import Robot

__all__ = ["BatchSolution", "Guess", "Model", "Sensitivities", "Solution"]

_NO_GRID = np.empty(0, dtype=np.int64)
_NO_B = np.empty((0, 0))
# the node bound as plain Python (the compiled one's own body: a compiled call from Python
# costs 0.4 us, its arithmetic 0.05 us)
_max_points = _k.max_points.py_func


class _Row(NamedTuple):
    """One configuration's result of a compiled solve: arrays of its own, cut to size."""

    z: np.ndarray          # (n+2,) unknowns
    s: np.ndarray          # (N,) arc length of the recorded nodes
    r: np.ndarray          # (N, 3) backbone
    x: np.ndarray          # (N, 2n+3) psi, uz, mb at the nodes
    steps: np.ndarray      # (nseg,) RK4 steps per segment
    R: np.ndarray          # (3, 3) tip frame
    B: np.ndarray | None   # residual Jacobian at the solution (n or n+2 square; None: not computed)
    info: list             # see shooting.I_*
    ends: tuple[int, ...]  # node of each tube's tip
    margin: float          # det B / det B_aligned (_margin of info)


class _Out(NamedTuple):
    """Buffers of one compiled batch call (row b is configuration b)."""

    Z: np.ndarray      # (B, n+2) unknowns
    s: np.ndarray      # (B, N) arc length of the recorded nodes
    r: np.ndarray      # (B, N, 3) backbone
    x: np.ndarray      # (B, N, 2n+3) psi, uz, mb at the nodes
    steps: np.ndarray  # (B, 2n+1) RK4 steps per segment
    R: np.ndarray      # (B, 3, 3) tip frame
    B: np.ndarray      # (B, n+2, n+2) residual Jacobian at the solution (NaN if not computed)
    info: np.ndarray   # (B, N_INFO)

    def row(self, b: int, n: int) -> _Row:
        """Row b as a :class:`_Row` (views)."""
        info = self.info[b].tolist()
        npts = int(info[_k.I_NPTS])
        return _Row(self.Z[b], self.s[b, :npts], self.r[b, :npts], self.x[b, :npts],
                    self.steps[b, :int(info[_k.I_NSEG])], self.R[b], _filled_b(self.B[b], n),
                    info, tuple([int(v) for v in info[_k.I_END0:_k.I_END0 + n]]),
                    _margin(info))


# Guess and Solution are read-only by convention, not frozen: a frozen dataclass's constructor
# sets every field through object.__setattr__, 4 us per warm solve (docs/model.md §3.4), and
# the arrays in them could be written to anyway.
@dataclass(slots=True, eq=False)
class Guess:
    """Warm-start state: shooting unknowns and the configuration they solve (read-only).

    ``z`` holds ``uz_1..n(0)`` (1/m) and ``(R^T m)_xy(0) / sum kb`` (1/m; zero when unloaded).
    """

    z: np.ndarray
    q: np.ndarray
    force: np.ndarray
    tip: np.ndarray
    margin: float = 1.0
    B: np.ndarray | None = None   # residual Jacobian at the solution (chord steps reuse it)


@dataclass(slots=True, eq=False)
class Solution:
    """An equilibrium of the robot (or the reason none was found); read-only.

    Frames and units: world frame (origin at the entry point, z along insertion), metres,
    radians, newtons, joules. ``backbone[k]`` is the centreline at arc length ``s[k]``; tube i's
    exposed part is ``backbone[: tube_end_index[i] + 1]``.
    """

    converged: bool
    reason: str
    q: np.ndarray
    force: np.ndarray
    tip: np.ndarray
    tip_rotation: np.ndarray
    s: np.ndarray
    backbone: np.ndarray
    twist: np.ndarray          # psi_i(s), rad, (N, n)
    torsion: np.ndarray        # uz_i(s), 1/m, (N, n)
    moment_body: np.ndarray    # R^T m (s), N m, (N, 3)
    tube_end_index: tuple[int, ...]
    margin: float
    energy: float              # elastic energy, J (includes the straightened parts behind s = 0)
    potential: float           # energy - F . tip, J
    iterations: int
    residual: float
    grid: np.ndarray           # RK4 steps per segment (pass back as grid= to reuse)
    guess: Guess | None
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
    """Tips of solved rows with their exact first derivatives (world frame)."""

    tips: np.ndarray   # (B, 3) m
    J: np.ndarray      # (B, 3, 2n) dx/dq: m/m (beta), m/rad (alpha)
    C: np.ndarray      # (B, 3, 3) dx/dF, m/N
    ok: np.ndarray     # (B,) the row's residual is converged and its B regular
    B: np.ndarray      # (B, n+2, n+2) residual Jacobian dr/dz (loaded form; chord steps)
    dz: np.ndarray     # (B, n+2, 2n+3) dz/d[beta, alpha, F]: how the unknowns move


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


class Model:
    """Shooting solver of the tip-loaded CTR model for one robot design.

    Parameters: ``step_m`` the longest RK4 step (m; at the default the tip is within 1e-4 mm of
    a 0.25 mm grid's, 8.3e-5 mm at worst on 60 seeded configurations with and without tip
    forces), ``tol`` the Newton tolerance on the residuals (1/m), ``max_iter`` the Newton
    iteration cap, ``recover`` whether a lost branch is followed to the equilibrium the robot
    snaps to (else the solve reports the loss).
    """

    def __init__(self, robot: Robot | None = None, *, step_m: float = 4e-3, tol: float = 1e-9,
                 max_iter: int = 30, recover: bool = True, max_step_per_m: float = 30.0,
                 max_jump_per_m: float = 2.0, min_continuation_step: float = 1.0 / 4096,
                 continuation_iter: int = 8, budget: int = 800):
        self.robot = robot or Robot.default()
        if not (step_m > 0 and tol > 0 and max_iter >= 1):
            raise ValueError("step_m and tol must be > 0 and max_iter >= 1")
        self.n = self.robot.n
        self.step_m = float(step_m)
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.recover = bool(recover)
        self.max_step = float(max_step_per_m)
        self.max_jump = float(max_jump_per_m)
        self.min_dt = float(min_continuation_step)
        self.cont_iter = int(continuation_iter)
        self.budget = int(budget)
        self._calls = 0
        r = self.robot
        self._tubes = _k.tube_table(r.kb, r.kt, r.kappa, r.lengths, r.curved_lengths)
        self._lengths = r.lengths
        self._lengths_list = r.lengths.tolist()
        self._kb = r.kb
        self._kt = r.kt
        self._kappa = r.kappa
        self._lc = r.curved_lengths
        self._chord_memo: tuple[Guess, np.ndarray, Guess] | None = None
        self._layouts: dict[int, tuple[int, ...]] = {}  # shooting.row_layout per node count

    # ------------------------------------------------------------------ validation
    def check_q(self, q) -> np.ndarray:
        """Validate joint values; returns them as a float array or raises ValueError."""
        n = self.n
        if type(q) is np.ndarray and q.dtype.char == "d":
            qa = q.copy()  # (the common case; np.array(q, dtype=float) takes 1.7x as long)
        else:
            try:
                qa = np.array(q, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"q must be {2 * n} numbers [beta_1..{n}, alpha_1..{n}]"
                                 ) from exc
        if qa.ndim != 1:
            qa = qa.reshape(-1)
        if qa.shape[0] != 2 * n:
            raise ValueError(
                f"q has {qa.shape[0]} values; this {n}-tube robot needs {2 * n} "
                f"[beta_1..{n} (m), alpha_1..{n} (rad)]"
            )
        vals = qa.tolist()
        if not math.isfinite(sum(vals)):  # (a finite sum has only finite terms)
            bad = [f"q[{i}]" for i in range(2 * n) if not math.isfinite(vals[i])]
            if bad:
                raise ValueError(f"q has non-finite values: {', '.join(bad)}")
        if max(vals[:n]) > 0.0:
            i = next(i for i in range(n) if vals[i] > 0.0)
            raise ValueError(
                f"beta_{i + 1} = {vals[i]:.6g} m > 0: tube {i + 1}'s base would be past the "
                "entry point"
            )
        lengths = self._lengths_list
        before = math.inf  # the previous tube's tip, s (m)
        for i in range(n):
            tip = vals[i] + lengths[i]
            if i == 0 and tip <= 0.0:
                raise ValueError(
                    f"tube 1's tip is at s = {tip:.6g} m, behind the entry point: "
                    "nothing is exposed"
                )
            if tip > before + 1e-12:
                raise ValueError(
                    f"tips out of order: tube {i + 1}'s tip at s = {tip:.6g} m is beyond "
                    f"tube {i}'s tip at s = {before:.6g} m (need beta_i + L_i non-increasing)"
                )
            before = tip
        return qa

    @staticmethod
    def check_force(force) -> np.ndarray:
        """Validate a tip force (N, world frame); returns a float array or raises ValueError."""
        if type(force) is np.ndarray and force.dtype.char == "d":
            f = force.copy()
        else:
            try:
                f = np.array(force, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError("force must be 3 numbers (N, world frame)") from exc
        if f.ndim != 1:
            f = f.reshape(-1)
        if f.shape[0] != 3:
            raise ValueError(f"force has {f.shape[0]} values; it must be (Fx, Fy, Fz) in N")
        fl = f.tolist()
        if not math.isfinite(sum(fl)) and not all(math.isfinite(v) for v in fl):
            raise ValueError(f"force has non-finite values: {fl}")
        return f

    # ------------------------------------------------------------------ public API
    def solve(self, q, force=(0.0, 0.0, 0.0), guess: Guess | None = None, *,
              recover: bool | None = None, grid: np.ndarray | None = None,
              newton_only: bool = False) -> Solution:
        """Equilibrium at joint values q (m, rad) under a world-frame tip force (N).

        ``guess`` (a previous ``Solution.guess``) warm-starts and defines the branch followed;
        ``grid`` (a previous ``Solution.grid``) reuses its integration grid. Never raises for a
        configuration the model cannot solve: the result has ``converged=False`` and a reason.
        ``newton_only`` (with a guess) runs Newton from the guess and nothing else: no
        continuation and no stability checks, so that unstable equilibria can be studied.
        """
        qa = self.check_q(q)
        f = self.check_force(force)
        rec = self.recover if recover is None else bool(recover)
        g = _grid(grid)
        self._calls = 0
        if newton_only:
            if guess is None:
                raise ValueError("newton_only needs a guess")
            row = self._run_one(qa, f, self._z_from(guess), g)
            info = row.info
            if int(info[_k.I_STATUS]) != _k.CONVERGED:
                return self._failed(qa, f, _k.STATUS_TEXT[int(info[_k.I_STATUS])], guess,
                                    int(info[_k.I_ITERS]), float(info[_k.I_RESID]))
            return self._make(row, qa, f)
        if guess is not None:
            return self._solve_warm(qa, f, guess, rec, g)
        return self._solve_cold(qa, f, g)

    def solve_batch(self, Q, forces=None, guess: Guess | Sequence[Guess] | None = None, *,
                    recover: bool | None = None, grid: np.ndarray | None = None) -> BatchSolution:
        """Solve many configurations: Q (B, 2n) m/rad, forces None or (B, 3) N.

        All are warm-started from ``guess`` (one shared, or one per row) in one compiled call
        per distinct guess;
        any row whose direct Newton solve does not stay on its branch is finished like
        :meth:`solve` (continuation, snap handling). Equal to solving the rows one by one.
        """
        Q = np.asarray(Q, dtype=float)
        if Q.ndim != 2 or Q.shape[1] != 2 * self.n:
            raise ValueError(f"Q must have shape (B, {2 * self.n}), got {Q.shape}")
        nb = Q.shape[0]
        Qv = np.array([self.check_q(row) for row in Q]).reshape(nb, 2 * self.n)
        if forces is None:
            Fs = np.zeros((nb, 3))
        else:
            Fs = np.asarray(forces, dtype=float)
            if Fs.shape != (nb, 3):
                raise ValueError(f"forces must have shape ({nb}, 3), got {Fs.shape}")
            Fs = np.array([self.check_force(f) for f in Fs]).reshape(nb, 3)
        rec = self.recover if recover is None else bool(recover)
        g = _grid(grid)
        if guess is None or nb == 0:
            return BatchSolution([self.solve(Qv[b], Fs[b], None, grid=grid) for b in range(nb)])
        guesses = [guess] * nb if isinstance(guess, Guess) else list(guess)
        if len(guesses) != nb:
            raise ValueError(f"{len(guesses)} guesses for {nb} configurations")
        Z = np.array([self._z_from(gs) for gs in guesses])
        # one compiled call per distinct guess: its B starts each row's quasi-Newton, as in solve
        groups: dict[int, list[int]] = {}
        for b, gs in enumerate(guesses):
            groups.setdefault(id(gs), []).append(b)
        sols: list[Solution | None] = [None] * nb
        for rows in groups.values():
            idx = np.array(rows)
            out = self._run(Qv[idx], Fs[idx], Z[idx].copy(), g, chord=_quasi_from(guesses[rows[0]]))
            for k, b in enumerate(rows):
                row = out.row(k, self.n)
                if self._ok(row, guesses[b].margin):
                    sols[b] = self._make(row, Qv[b], Fs[b])
                else:
                    self._calls = 0
                    sols[b] = self._solve_warm(Qv[b], Fs[b], guesses[b], rec, g,
                                               skip_direct=True)
        return BatchSolution(sols)

    def solve_tips(self, Q, forces, guess: Guess, *, grid: np.ndarray | None = None,
                   starts: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tips of many configurations near one equilibrium, for finite differences.

        Q (B, 2n) m/rad, forces (B, 3) N; every row is warm-started from ``guess`` and solved
        in the n+2-unknown (loaded) formulation with chord steps that reuse the guess's exact
        residual Jacobian, so that a row costs about three integrations without tangents; a row
        whose chord steps do not converge falls back to full Newton. No continuation and no
        margin: the rows must lie within a small step of the guess. ``starts`` (B, n+2)
        optionally gives each row a closer starting point for its unknowns than the guess's.
        Returns tips (B, 3) m, ok (B,) (converged, on the same branch) and the unknowns
        (B, n+2), which can start the rows of a next, nearby batch.
        """
        Q, Fs, Z0, g, Bc = self._row_batch(Q, forces, guess, grid, starts)
        nb = Q.shape[0]
        out = self._run(Q, Fs, Z0.copy(), g, loaded_form=True, chord=Bc, margin=False)
        last = out.info[:, _k.I_NPTS].astype(np.int64) - 1
        tips = out.r[np.arange(nb), last]
        ok = (out.info[:, _k.I_STATUS] == _k.CONVERGED) & (
            np.abs(out.Z - Z0).max(axis=1) <= self.max_jump)
        return tips, ok, out.Z

    def sensitivities(self, Q, forces, Z, grid: np.ndarray) -> Sensitivities:
        """Tips and their exact sensitivities at rows already solved, one integration each.

        Q (B, 2n) m/rad, forces (B, 3) N, Z (B, n+2) each row's converged unknowns in the
        loaded formulation (``solve_tips`` returns them), on ``grid`` (the grid they were
        solved on; empty: each row's own). J = dx/dq and C = dx/dF are the implicit-function
        derivatives of the shooting problem (docs/model.md §4.2), world frame. A row is ``ok``
        when its residual is below 100x the Newton tolerance and its residual Jacobian is
        regular.
        """
        Q = np.ascontiguousarray(Q, dtype=float)
        Fs = np.ascontiguousarray(forces, dtype=float)
        Zs = np.ascontiguousarray(Z, dtype=float)
        nb, n = Q.shape[0], self.n
        if (Q.ndim != 2 or Q.shape[1] != 2 * n or Fs.shape != (nb, 3)
                or Zs.shape != (nb, n + 2)):
            raise ValueError(f"Q must be (B, {2 * n}), forces (B, 3) and Z (B, {n + 2}); got "
                             f"{Q.shape}, {Fs.shape}, {Zs.shape}")
        tips, J, C, Bo, dz, info = self._sens_buffers(nb)
        _k.sensitivities_many(self._tubes, Q, Fs, Zs, self.step_m,
                              _grid(grid), tips, J, C, Bo, dz,
                              info)
        return Sensitivities(tips, J, C, self._sens_ok(J, C, info), Bo, dz)

    def solution_sensitivities(self, sol: Solution) -> Sensitivities:
        """:meth:`sensitivities` of a converged solution (one row, its own unknowns and grid,
        no solve): its J, C, residual Jacobian and dz/dp."""
        if not sol.converged or sol.guess is None:
            raise ValueError(f"no sensitivities at an unsolved configuration: {sol.reason}")
        return self.sensitivities(sol.q[None, :], sol.force[None, :],
                                  self._z_from(sol.guess)[None, :], sol.grid)

    def solve_sensitivities(self, Q, forces, guess: Guess, *, grid: np.ndarray | None = None,
                            starts: np.ndarray | None = None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                       np.ndarray]:
        """Rows solved as :meth:`solve_tips` solves them, each with its J and C
        (:meth:`sensitivities`), in one compiled call that records no backbone.

        The rows must lie within a small step of ``guess`` (same branch; see ``solve_tips``).
        Returns tips (B, 3) m, J (B, 3, 2n), C (B, 3, 3) m/N, ok (B,) and the unknowns
        (B, n+2). Without ``grid`` every row is integrated on its own grid.
        """
        Q, Fs, Z0, g, Bc = self._row_batch(Q, forces, guess, grid, starts)
        nb = Q.shape[0]
        tips, J, C, Bo, dz, info = self._sens_buffers(nb)
        Z = Z0.copy()
        status = np.empty(nb, dtype=np.int64)
        _k.solve_sensitivities_many(self._tubes, Q, Fs, Z, self.step_m, g, self.tol,
                                    self.max_iter, self.max_step, Bc, tips, J, C, Bo, dz, info,
                                    status)
        self._calls += nb
        ok = ((status == _k.CONVERGED) & (np.abs(Z - Z0).max(axis=1) <= self.max_jump)
              & self._sens_ok(J, C, info))
        return tips, J, C, ok, Z

    def _sens_buffers(self, nb: int):
        n = self.n
        return (np.full((nb, 3), np.nan), np.full((nb, 3, 2 * n), np.nan),
                np.full((nb, 3, 3), np.nan), np.full((nb, n + 2, n + 2), np.nan),
                np.full((nb, n + 2, 2 * n + 3), np.nan), np.full((nb, 3), np.nan))

    def _sens_ok(self, J: np.ndarray, C: np.ndarray, info: np.ndarray) -> np.ndarray:
        return ((info[:, 1] == 1.0) & (info[:, 0] <= 100.0 * self.tol)
                & np.isfinite(J).all(axis=(1, 2)) & np.isfinite(C).all(axis=(1, 2)))

    def residuals(self, Q, forces, Z, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shooting residuals (B, n+2; 1/m) and tips (B, 3; m) of rows at given unknowns Z
        (B, n+2) in the loaded formulation on ``grid``, one integration each, no Newton: the
        pieces of a larger Newton system built on this model (the springs of docs/model.md
        §3.8)."""
        Q = np.ascontiguousarray(Q, dtype=float)
        Fs = np.ascontiguousarray(forces, dtype=float)
        Zs = np.ascontiguousarray(Z, dtype=float)
        nb = Q.shape[0]
        if (Q.ndim != 2 or Q.shape[1] != 2 * self.n or Fs.shape != (nb, 3)
                or Zs.shape != (nb, self.n + 2)):
            raise ValueError(f"Q must be (B, {2 * self.n}), forces (B, 3) and Z "
                             f"(B, {self.n + 2}); got {Q.shape}, {Fs.shape}, {Zs.shape}")
        res = np.empty((nb, self.n + 2))
        tips = np.empty((nb, 3))
        _k.residuals_many(self._tubes, Q, Fs, Zs, self.step_m,
                          _grid(grid), res, tips)
        return res, tips

    def _row_batch(self, Q, forces, guess: Guess, grid, starts):
        """Checked inputs of a batch of rows near ``guess``: Q, forces, the rows' starting
        unknowns, the grid and the chord matrix (the guess's loaded B, or none)."""
        Q = np.ascontiguousarray(Q, dtype=float)
        Fs = np.ascontiguousarray(forces, dtype=float)
        nb = Q.shape[0]
        if Q.ndim != 2 or Q.shape[1] != 2 * self.n or Fs.shape != (nb, 3):
            raise ValueError(f"Q must be (B, {2 * self.n}) and forces (B, 3); got {Q.shape}, "
                             f"{Fs.shape}")
        if not (np.isfinite(Q).all() and np.isfinite(Fs).all()):
            raise ValueError("Q and forces must be finite")
        g = _grid(grid)
        guess = self.chord_guess(guess, grid)
        z0 = self._z_from(guess)
        Bc = np.ascontiguousarray(guess.B) if guess.B is not None else _NO_B
        if starts is None:
            Z0 = np.tile(z0, (nb, 1))
        else:
            Z0 = np.array(starts, dtype=float)
            if Z0.shape != (nb, self.n + 2) or not np.isfinite(Z0).all():
                raise ValueError(f"starts must be finite, shape ({nb}, {self.n + 2})")
        return Q, Fs, Z0, g, Bc

    def chord_guess(self, guess: Guess, grid: np.ndarray | None = None) -> Guess:
        """The guess with the exact residual Jacobian of the loaded (n+2-unknown)
        formulation, which :meth:`solve_tips` reuses for its chord steps. A guess that has it
        is returned as it is; otherwise one integration at the guess computes it (Newton
        converges at iteration 0). The latest upgrade is remembered, so that the batches of
        one control step share it."""
        if guess.B is not None and guess.B.shape == (self.n + 2, self.n + 2):
            return guess
        g = _grid(grid)
        memo = self._chord_memo
        if memo is not None and memo[0] is guess and np.array_equal(memo[1], g):
            return memo[2]
        up = self._chord_upgrade(guess, g)
        self._chord_memo = (guess, g.copy(), up)
        return up

    def _chord_upgrade(self, guess: Guess, g: np.ndarray) -> Guess:
        z0 = self._z_from(guess)
        gq = np.asarray(guess.q, dtype=float)[None, :]
        gf = np.asarray(guess.force, dtype=float)[None, :]
        c = self._run(gq, gf, z0[None, :].copy(), g, loaded_form=True, margin=False)
        B = c.B[0]
        if int(c.info[0, _k.I_STATUS]) != _k.CONVERGED or not np.isfinite(B).all():
            return replace(guess, B=None)  # no chord steps: full Newton per row
        return replace(guess, B=B.copy())

    # ------------------------------------------------------------------ kernels
    def _buffers(self, nb: int, Q: np.ndarray, grid: np.ndarray):
        n = self.n
        # an upper bound whatever the grid: a row whose segments differ from ``grid`` makes
        # its own (the kernel also refuses to write past the buffer)
        tip = (float(Q[0, 0]) if nb == 1 else float(Q[:, 0].max())) + self._lengths_list[0]
        mp = max(_k.max_points(tip, self.step_m, n), sum(grid.tolist()) + 1)
        B = np.empty((nb, n + 2, n + 2))
        B.fill(math.nan)
        return (np.empty((nb, mp)), np.empty((nb, mp, 3)), np.empty((nb, mp, 2 * n + 3)),
                np.zeros((nb, 2 * n + 1), dtype=np.int64), np.empty((nb, 3, 3)), B,
                np.empty((nb, _k.N_INFO)))

    def _run(self, Q: np.ndarray, Fs: np.ndarray, Z: np.ndarray, grid: np.ndarray,
             max_iter: int | None = None, *, loaded_form: bool = False,
             chord: np.ndarray = _NO_B, margin: bool = True) -> _Out:
        """One compiled call over the batch; Z (B, n+2) warm starts, updated in place."""
        bufs = self._buffers(Q.shape[0], Q, grid)
        _k.solve_many(self._tubes, Q, Fs, Z, self.step_m, grid, self.tol,
                      self.max_iter if max_iter is None else max_iter, self.max_step,
                      loaded_form, chord, margin, *bufs)
        self._calls += Q.shape[0]
        return _Out(Z, *bufs)

    def _run_one(self, q: np.ndarray, f: np.ndarray, z: np.ndarray, grid: np.ndarray,
                 max_iter: int | None = None, chord: np.ndarray = _NO_B) -> _Row:
        """One compiled solve of one configuration from the unknowns z (not modified), its
        results views of one buffer of its own (shooting.solve_row)."""
        n = self.n
        mp = _max_points(float(q[0]) + self._lengths_list[0], self.step_m, n)
        if grid.shape[0]:
            mp = max(mp, sum(grid.tolist()) + 1)
        lay = self._layouts.get(mp)
        if lay is None:
            lay = self._layouts[mp] = _k.row_layout(n, mp)
        _o, o_info, o_R, o_B, o_s, o_r, o_x, size = lay
        buf = np.empty(size)
        steps = np.zeros(3 * n + 1, dtype=np.int64)  # RK4 steps per segment, tube tip nodes
        _k.solve_row(self._tubes, q, f, z, self.step_m, grid, self.tol,
                     self.max_iter if max_iter is None else max_iter, self.max_step, False,
                     chord, True, mp, buf, steps)
        self._calls += 1
        info = buf[o_info:o_R].tolist()
        npts = int(info[_k.I_NPTS])
        B = None
        if not math.isnan(buf[o_B]):  # the block the kernel filled, NaN after it
            kz = n if math.isnan(buf[o_B + n * n]) else n + 2
            B = buf[o_B:o_B + kz * kz].reshape(kz, kz)
        return _Row(buf[:n + 2], buf[o_s:o_s + npts], buf[o_r:o_r + 3 * npts].reshape(npts, 3),
                    buf[o_x:o_x + (2 * n + 3) * npts].reshape(npts, 2 * n + 3),
                    steps[:int(info[_k.I_NSEG])], buf[o_R:o_B].reshape(3, 3), B, info,
                    tuple(steps[2 * n + 1:].tolist()), _margin(info))

    def loaded_unknowns(self, guess: Guess) -> np.ndarray:
        """The guess's unknowns in the loaded (n+2) formulation (1/m; an unloaded guess's
        n torsions with a zero tip moment), a new array."""
        return self._z_from(guess).copy()

    def _z_from(self, guess: Guess) -> np.ndarray:
        """The guess's n+2 unknowns, checked (the guess's own array when it holds n+2 floats:
        callers that write to it copy it)."""
        gz = guess.z
        if not (type(gz) is np.ndarray and gz.dtype.char == "d"):
            gz = np.asarray(gz, dtype=float)
        if gz.ndim != 1:
            gz = gz.reshape(-1)
        if gz.shape[0] == self.n + 2:
            z = gz
        elif gz.shape[0] == self.n:
            z = np.zeros(self.n + 2)
            z[: self.n] = gz
        else:
            raise ValueError(f"guess.z must hold {self.n + 2} unknowns, got {gz.shape[0]}")
        if not math.isfinite(sum(z.tolist())):
            raise ValueError("guess.z has non-finite values")
        return z

    def _ok(self, row: _Row, margin_start: float) -> bool:
        """Converged, on a stable branch (margin > 0), and continuous with the start.

        Continuity: the unknowns move by at most ``max_jump`` (1/m) and the margin by at most a
        factor 4, so that a step cannot hop to another branch or across two folds at once.
        """
        info = row.info
        if info[_k.I_STATUS] != _k.CONVERGED:
            return False
        m = row.margin
        if not (m > 0.0):
            return False
        if math.isfinite(margin_start) and margin_start > 0.0 and not (
            0.25 * margin_start <= m <= 4.0 * margin_start
        ):
            return False
        return info[_k.I_JUMP] <= self.max_jump  # max |z - z_start|, from the kernel

    def _make(self, row: _Row, q: np.ndarray, f: np.ndarray, *, snapped: bool = False,
              tip_jump: float = 0.0, details: dict | None = None) -> Solution:
        # the row's arrays belong to this solve only: nothing else writes to them
        n = self.n
        info = row.info
        backbone = row.r
        x = row.x
        tip = backbone[-1]
        energy = info[_k.I_ENERGY]
        margin = row.margin
        z = row.z  # (unloaded, the kernel left the tip moment entries zero)
        fx, fy, fz = f.tolist()
        tx, ty, tz = tip.tolist()
        return Solution(
            converged=True, reason="converged", q=q, force=f, tip=tip,
            tip_rotation=row.R, s=row.s, backbone=backbone,
            twist=x[:, :n], torsion=x[:, n:2 * n], moment_body=x[:, 2 * n:2 * n + 3],
            tube_end_index=row.ends,
            margin=margin, energy=energy,
            potential=energy - (fx * tx + fy * ty + fz * tz),
            iterations=int(info[_k.I_ITERS]), residual=info[_k.I_RESID], grid=row.steps,
            guess=Guess(z=z, q=q, force=f, tip=tip, margin=margin, B=row.B),
            snapped=snapped, tip_jump=tip_jump, details=details or {},
        )

    def unsolved(self, q, force, reason: str, guess: Guess | None = None) -> Solution:
        """A ``converged=False`` solution at (q, force) saying ``reason`` (for solvers built on
        this one, such as the springs' :func:`~ctr_common.model.springs.solve_with_springs`)."""
        return self._failed(np.asarray(q, dtype=float), np.asarray(force, dtype=float), reason,
                            guess)

    def _failed(self, q: np.ndarray, f: np.ndarray, reason: str, guess: Guess | None,
                iterations: int = 0, residual: float = math.nan) -> Solution:
        nan3 = np.full(3, math.nan)
        n = self.n
        return Solution(
            converged=False, reason=reason, q=q.copy(), force=f.copy(), tip=nan3,
            tip_rotation=np.full((3, 3), math.nan), s=np.empty(0), backbone=np.empty((0, 3)),
            twist=np.empty((0, n)), torsion=np.empty((0, n)), moment_body=np.empty((0, 3)),
            tube_end_index=(0,) * n, margin=math.nan, energy=math.nan, potential=math.nan,
            iterations=iterations, residual=residual, grid=_NO_GRID, guess=guess,
        )

    # ------------------------------------------------------------------ continuation
    def _continue(self, z: np.ndarray, q0: np.ndarray, f0: np.ndarray, q1: np.ndarray,
                  f1: np.ndarray, grid: np.ndarray, dt0: float = 1.0, margin0: float = 1.0):
        """Follow the branch through z at (q0, f0) to (q1, f1) in adaptive steps.

        Returns (out, None) on success, or (None, info) with the fraction reached, the last
        stable state's tip and why it stopped (a fold: margin -> 0, Newton failure, or the
        solve's budget of integrations spent).
        """
        t, dt = 0.0, min(1.0, dt0)
        z = z.copy()
        last_out = None
        last_margin = margin0
        why = ""
        while t < 1.0:
            if self._calls >= self.budget:
                why = f"budget of {self.budget} Newton solves spent"
                break
            dt = min(dt, 1.0 - t)
            tn = 1.0 if dt >= 1.0 - t else t + dt
            qt = q0 + tn * (q1 - q0)
            ft = f0 + tn * (f1 - f0)
            out = self._run_one(qt, ft, z, grid, self.cont_iter)
            if self._ok(out, last_margin):
                t = tn
                z = out.z.copy()
                last_out = out
                last_margin = out.margin
                dt = min(2.0 * dt, 0.5)
                continue
            info = out.info
            st = int(info[_k.I_STATUS])
            m = out.margin
            if st != _k.CONVERGED:
                why = _k.STATUS_TEXT[st]
            elif not (m > 0.0):
                why = f"converged onto an unstable branch (margin {m:.3g})"
            elif not (0.25 * last_margin <= m <= 4.0 * last_margin):
                why = f"the margin jumped from {last_margin:.3g} to {m:.3g}"
            else:
                why = "the unknowns jumped (another branch)"
            dt *= 0.5
            if dt < self.min_dt:
                break
        else:
            return last_out, None
        tip = None if last_out is None else last_out.r[-1]
        return None, {"reached": t, "why": why, "last_tip": tip, "last_margin": last_margin}

    def _aligned_start(self, q: np.ndarray, f: np.ndarray, winding: Sequence[int]):
        """Start and end of a cold continuation: aligned and unloaded -> q, f."""
        n = self.n
        alpha = q[n:]
        rel = np.array([_wrap(alpha[i] - alpha[0]) + 2.0 * math.pi * winding[i - 1]
                        for i in range(1, n)])
        q_end = q.copy()
        q_end[n + 1:] = alpha[0] + rel
        q_start = q_end.copy()
        q_start[n:] = alpha[0]
        return q_start, q_end

    def _from_aligned(self, q: np.ndarray, f: np.ndarray, winding: Sequence[int],
                      grid: np.ndarray):
        q_start, q_end = self._aligned_start(q, f, winding)
        z0 = np.zeros(self.n + 2)
        out, fail = self._continue(z0, q_start, np.zeros(3), q_end, f, grid, dt0=0.25)
        return out, fail

    def _windings(self) -> list[tuple[int, ...]]:
        ws = list(itertools.product((0, -1, 1), repeat=self.n - 1))
        ws.sort(key=lambda w: sum(abs(v) for v in w))
        return ws

    def _least_energy_stable(self, q, f, grid, skip=()) -> Solution | None:
        """The least potential energy equilibrium among those reached by continuation from
        the aligned configuration along the windings not in ``skip`` (None if none is)."""
        best = None
        for w in self._windings():
            if w in skip:
                continue
            out, _fail = self._from_aligned(q, f, w, grid)
            if out is not None:
                sol = self._make(out, q, f, details={"winding": list(w)})
                if best is None or sol.potential < best.potential:
                    best = sol
        return best

    def _solve_cold(self, q: np.ndarray, f: np.ndarray, grid: np.ndarray) -> Solution:
        w0 = (0,) * (self.n - 1)
        out, fail = self._from_aligned(q, f, w0, grid)
        if out is not None:
            return self._make(out, q, f, details={"winding": list(w0)})
        best = self._least_energy_stable(q, f, grid, skip=(w0,))
        if best is not None:
            return best
        return self._failed(q, f, "no stable equilibrium reached from the aligned configuration: "
                            f"{fail['why']} at {100 * fail['reached']:.1f} % of the way", None)

    def _solve_warm(self, q: np.ndarray, f: np.ndarray, guess: Guess, recover: bool,
                    grid: np.ndarray, skip_direct: bool = False) -> Solution:
        z0 = self._z_from(guess)
        if not skip_direct:
            out = self._run_one(q, f, z0, grid, chord=_quasi_from(guess))
            if self._ok(out, guess.margin):
                return self._make(out, q, f)
        gq = np.asarray(guess.q, dtype=float)
        gf = np.asarray(guess.force, dtype=float)
        if gq.shape != q.shape or gf.shape != (3,):
            return self._solve_cold(q, f, grid)
        out, fail = self._continue(z0, gq, gf, q, f, grid, dt0=0.5, margin0=guess.margin)
        if out is not None:
            return self._make(out, q, f)
        reason = (f"lost the stable branch at {100 * fail['reached']:.1f} % of the step from the "
                  f"previous configuration: {fail['why']} (last margin {fail['last_margin']:.3g})")
        if not recover:
            return self._failed(q, f, reason, guess)
        landed = self._least_energy_stable(q, f, grid)
        if landed is None:
            return self._failed(q, f, reason + "; no stable equilibrium found after the snap",
                                guess)
        before = fail["last_tip"] if fail["last_tip"] is not None else np.asarray(guess.tip)
        return replace(landed, snapped=True, tip_jump=float(np.linalg.norm(landed.tip - before)),
                       details={**landed.details, "snap": reason,
                                "tip_before": np.asarray(before).tolist()})


def _grid(grid) -> np.ndarray:
    """A grid to reuse (RK4 steps per segment, as ``Solution.grid``) as the kernels take it;
    None means none. ValueError unless it is a 1-D sequence of integers >= 1."""
    if grid is None:
        return _NO_GRID
    g = np.ascontiguousarray(grid)
    if g.ndim != 1 or (g.size and (g.dtype.kind not in "iu" or int(g.min()) < 1)):
        raise ValueError("grid must be the RK4 steps per segment, integers >= 1 (a "
                         f"Solution.grid); got {np.asarray(grid).tolist()!r}")
    return g.astype(np.int64, copy=False)


def _quasi_from(guess: Guess) -> np.ndarray:
    """The matrix a warm solve's quasi-Newton starts from: the guess's exact B (the kernel
    uses it for the rows of its formulation, n or n + 2 unknowns, and Newton for the others)."""
    return guess.B if guess.B is not None else _NO_B


def _margin(info) -> float:
    """det B / det B_aligned from one row of a kernel's info (array or list); NaN when it
    cannot be formed."""
    det, ref = float(info[_k.I_DET]), float(info[_k.I_DETREF])
    if not (math.isfinite(det) and math.isfinite(ref)) or ref == 0.0:
        return math.nan
    return det / ref


def _filled_b(Bb: np.ndarray, n: int) -> np.ndarray | None:
    """The filled block of a (n+2, n+2) B buffer: n+2 (loaded form), n, or None."""
    if math.isnan(Bb[0, 0]):
        return None
    # contiguous, as the kernel's other matrices: a view would compile a second solve_many
    return Bb if not math.isnan(Bb[n + 1, n + 1]) else np.ascontiguousarray(Bb[:n, :n])


def _wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi

