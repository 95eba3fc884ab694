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
from collections.abc import Sequence
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from ctr_common.model import shooting as _k
from ctr_common.model.robot import Robot
from ctr_common.model.solution import (
    BatchSolution,
    Guess,
    Residuals,
    Sensitivities,
    SensitivityRows,
    Solution,
    TipRows,
)

__all__ = [
    "BatchSolution",
    "Guess",
    "Model",
    "Residuals",
    "Sensitivities",
    "SensitivityRows",
    "Solution",
    "TipRows",
]

_NO_GRID = np.empty(0, dtype=np.int64)
_NO_B = np.empty((0, 0))
#: round-off allowed in the tip order beta_i + L_i >= beta_{i+1} + L_{i+1} (m)
_TIP_ORDER_SLACK_M = 1e-12
# the node bound as plain Python (the compiled one's own body): a compiled call from Python
# costs more than its arithmetic (docs/benchmarks.md, Mechanics)
_max_points = _k.max_points.py_func
#: continuity of a step: the margin may change by at most this factor either way, so that a
#: step cannot hop to another branch or across two folds at once (the springs' path too)
MARGIN_JUMP = 4.0
MARGIN_DROP = 1.0 / MARGIN_JUMP
#: a row's sensitivities are usable when its largest residual is within this factor of the
#: Newton tolerance (the rows are solved to the tolerance; the factor leaves room for round-off)
_SENS_RESID_FACTOR = 100.0
#: continuation steps (fractions of the way): a cold start's first, a warm start's first, the
#: largest after growth, and the growth and cut factors
_COLD_FIRST_STEP = 0.25
_WARM_FIRST_STEP = 0.5
_MAX_CONTINUATION_STEP = 0.5
_STEP_GROWTH = 2.0
_STEP_CUT = 0.5


class _Lost(NamedTuple):
    """Where and why a continuation stopped."""

    reached: float                # fraction of the way reached (0..1)
    why: str                      # a fold, a Newton failure or the budget
    last_tip: np.ndarray | None   # the last stable state's tip (m), None if none was reached
    last_margin: float            # its margin


class _Continued(NamedTuple):
    """A continuation's end: the row reached (success) or why it stopped."""

    row: _k.Row | None
    lost: _Lost | None


class Model:
    """Shooting solver of the tip-loaded CTR model for one robot design.

    The public calls are :meth:`solve` and :meth:`solve_batch` (equilibria, with branch
    following and snaps), :meth:`solve_tips` and :meth:`solve_sensitivities` (rows near one
    equilibrium, for J and C: the :class:`~ctr_common.model.kinematics.RowSolver` protocol),
    :meth:`chord_guess`, and the checks :meth:`check_q` and :meth:`check_force`.

    Parameters
    ----------
    robot : Robot, optional
        The design (default :meth:`Robot.default`).
    step_m : float
        The longest RK4 step, m (the default's discretisation error: docs/benchmarks.md,
        Mechanics).
    tol : float
        Newton tolerance on the residuals, 1/m.
    max_iter : int
        Newton iteration cap.
    recover : bool
        Whether a lost branch is followed to the equilibrium the robot snaps to (else the
        solve reports the loss).
    max_step_per_m : float
        Cap on a Newton step's largest entry, 1/m.
    max_jump_per_m : float
        Largest change of an unknown (1/m) that still counts as the same branch.
    min_continuation_step : float
        Smallest continuation step (fraction of the way) before a branch is declared lost.
    continuation_iter : int
        Newton iteration cap of one continuation step.
    budget : int
        Integrations one solve may spend on continuation and recovery.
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
        self._layouts: dict[int, _k.RowLayout] = {}  # the single-row layout per node count

    # ------------------------------------------------------------------ validation
    def check_q(self, q) -> np.ndarray:
        """Validate joint values.

        Parameters
        ----------
        q : array_like, shape (2n,)
            ``[beta_1..n (m), alpha_1..n (rad)]``.

        Returns
        -------
        ndarray, shape (2n,)
            A float copy of q.

        Raises
        ------
        ValueError
            If q has the wrong size, non-finite values, a base past the entry point, no
            exposed tube or tips out of order.
        """
        n = self.n
        if type(q) is np.ndarray and q.dtype.char == "d":
            qa = q.copy()  # (the common case, faster than np.array(q, dtype=float))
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
            if tip > before + _TIP_ORDER_SLACK_M:
                raise ValueError(
                    f"tips out of order: tube {i + 1}'s tip at s = {tip:.6g} m is beyond "
                    f"tube {i}'s tip at s = {before:.6g} m (need beta_i + L_i non-increasing)"
                )
            before = tip
        return qa

    @staticmethod
    def check_force(force) -> np.ndarray:
        """Validate a tip force.

        Parameters
        ----------
        force : array_like, shape (3,)
            Tip force, N, world frame.

        Returns
        -------
        ndarray, shape (3,)
            A float copy.

        Raises
        ------
        ValueError
            If it is not 3 finite numbers.
        """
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
        """Equilibrium at joint values q under a tip force.

        Never raises for a configuration the model cannot solve: the result has
        ``converged=False`` and a reason.

        Parameters
        ----------
        q : array_like, shape (2n,)
            ``[beta_1..n (m), alpha_1..n (rad)]``.
        force : array_like, shape (3,)
            Tip force, N, world frame.
        guess : Guess, optional
            A previous ``Solution.guess``: warm-starts and defines the branch followed
            (without it the solve is cold: continued from the aligned configuration).
        recover : bool, optional
            Override of the model's ``recover`` for this solve.
        grid : array_like of int, optional
            A previous ``Solution.grid`` (RK4 steps per segment) to integrate on.
        newton_only : bool
            With a guess: Newton from the guess and nothing else (no continuation, no
            stability checks), so that unstable equilibria can be studied.

        Returns
        -------
        Solution
            The equilibrium (world frame), or ``converged=False`` with the reason.

        Raises
        ------
        ValueError
            For invalid q, force or grid (see :meth:`check_q`), or ``newton_only`` without
            a guess.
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
            if row.status != _k.CONVERGED:
                return self._failed(qa, f, _k.STATUS_TEXT[row.status], guess, row.iterations,
                                    float(row.residual))
            return self._make(row, qa, f)
        if guess is not None:
            return self._solve_warm(qa, f, guess, rec, g)
        return self._solve_cold(qa, f, g)

    def solve_batch(self, Q, forces=None, guess: Guess | Sequence[Guess] | None = None, *,
                    recover: bool | None = None, grid: np.ndarray | None = None) -> BatchSolution:
        """Solve many configurations; equal to solving the rows one by one with :meth:`solve`.

        With a guess, all rows are warm-started from it (one shared, or one per row) in one
        compiled call per distinct guess; any row whose direct Newton solve does not stay on
        its branch is finished like :meth:`solve` (continuation, snap handling).

        Parameters
        ----------
        Q : array_like, shape (B, 2n)
            Joint values per row, m (beta) and rad (alpha).
        forces : array_like, shape (B, 3), optional
            Tip forces, N, world frame (default zero).
        guess : Guess or sequence of Guess, optional
            Warm start(s); without, every row is solved cold.
        recover, grid
            As :meth:`solve`.

        Returns
        -------
        BatchSolution
            One :class:`Solution` per row, with stacked tips, converged flags and margins.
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
                   starts: np.ndarray | None = None) -> TipRows:
        """Tips of many configurations near one equilibrium, for finite differences.

        Every row is warm-started from ``guess`` and solved in the n+2-unknown (loaded)
        formulation with chord steps that reuse the guess's exact residual Jacobian, so that a
        row costs a few integrations without tangents; a row whose chord steps do not converge
        falls back to full Newton. No continuation and no margin: the rows must lie within a
        small step of the guess.

        Parameters
        ----------
        Q : array_like, shape (B, 2n)
            Joint values per row, m (beta) and rad (alpha).
        forces : array_like, shape (B, 3)
            Tip forces, N, world frame.
        guess : Guess
            The nearby equilibrium's warm start (upgraded once by :meth:`chord_guess`).
        grid : array_like of int, optional
            The grid to integrate every row on (empty or None: each row's own).
        starts : array_like, shape (B, n+2), optional
            Per-row starting unknowns (1/m) closer than the guess's.

        Returns
        -------
        TipRows
            tips (B, 3) m, ok (B,) (converged, on the same branch) and the unknowns (B, n+2),
            which can start the rows of a next, nearby batch.
        """
        Q, Fs, Z0, g, Bc = self._row_batch(Q, forces, guess, grid, starts)
        out = self._run(Q, Fs, Z0.copy(), g, loaded_form=True, chord=Bc, margin=False)
        tips = out.tips()
        ok = out.converged() & (np.abs(out.Z - Z0).max(axis=1) <= self.max_jump)
        return TipRows(tips, ok, out.Z)

    def _sensitivities(self, Q, forces, Z, grid: np.ndarray) -> Sensitivities:
        """Tips and their exact sensitivities at rows already solved, one integration each.

        Q (B, 2n) m/rad, forces (B, 3) N, Z (B, n+2) each row's converged unknowns in the
        loaded formulation (``solve_tips`` returns them), on ``grid`` (the grid they were
        solved on; empty: each row's own). J = dx/dq and C = dx/dF are the implicit-function
        derivatives of the shooting problem (docs/model.md §4.2), world frame. A row is ``ok``
        when its residual is below _SENS_RESID_FACTOR times the Newton tolerance and its
        residual Jacobian is regular.
        """
        Q = np.ascontiguousarray(Q, dtype=float)
        Fs = np.ascontiguousarray(forces, dtype=float)
        Zs = np.ascontiguousarray(Z, dtype=float)
        nb, n = Q.shape[0], self.n
        if (Q.ndim != 2 or Q.shape[1] != 2 * n or Fs.shape != (nb, 3)
                or Zs.shape != (nb, n + 2)):
            raise ValueError(f"Q must be (B, {2 * n}), forces (B, 3) and Z (B, {n + 2}); got "
                             f"{Q.shape}, {Fs.shape}, {Zs.shape}")
        sb = _k.SensitivityBuffers.allocate(nb, n)
        _k.sensitivities_many(self._tubes, Q, Fs, Zs, self.step_m, _grid(grid), *sb)
        return Sensitivities(sb.tips, sb.J, sb.C, self._sens_ok(sb), sb.B, sb.dz)

    def _solution_sensitivities(self, sol: Solution) -> Sensitivities:
        """:meth:`_sensitivities` of a converged solution (one row, its own unknowns and grid,
        no solve): its J, C, residual Jacobian and dz/dp; ValueError if it is not converged.
        (The public form is :func:`ctr_common.model.kinematics.solution_sensitivities`.)"""
        if not sol.converged or sol.guess is None:
            raise ValueError(f"no sensitivities at an unsolved configuration: {sol.reason}")
        return self._sensitivities(sol.q[None, :], sol.force[None, :],
                                   self._z_from(sol.guess)[None, :], sol.grid)

    def solve_sensitivities(self, Q, forces, guess: Guess, *, grid: np.ndarray | None = None,
                            starts: np.ndarray | None = None) -> SensitivityRows:
        """Rows solved as :meth:`solve_tips` solves them, each with its exact J and C, in one
        compiled call that records no backbone.

        Parameters
        ----------
        Q, forces, guess, grid, starts
            As :meth:`solve_tips`; the rows must lie within a small step of ``guess`` (same
            branch). Without ``grid`` every row is integrated on its own grid.

        Returns
        -------
        SensitivityRows
            tips (B, 3) m, J (B, 3, 2n) m/m | m/rad, C (B, 3, 3) m/N, ok (B,) and the
            unknowns (B, n+2), world frame.
        """
        Q, Fs, Z0, g, Bc = self._row_batch(Q, forces, guess, grid, starts)
        nb = Q.shape[0]
        sb = _k.SensitivityBuffers.allocate(nb, self.n)
        Z = Z0.copy()
        status = np.empty(nb, dtype=np.int64)
        _k.solve_sensitivities_many(self._tubes, Q, Fs, Z, self.step_m, g, self.tol,
                                    self.max_iter, self.max_step, Bc, *sb, status)
        self._calls += nb
        ok = ((status == _k.CONVERGED) & (np.abs(Z - Z0).max(axis=1) <= self.max_jump)
              & self._sens_ok(sb))
        return SensitivityRows(sb.tips, sb.J, sb.C, ok, Z)

    def _sens_ok(self, sb: _k.SensitivityBuffers) -> np.ndarray:
        return sb.usable(_SENS_RESID_FACTOR * self.tol)

    def _residuals(self, Q, forces, Z, grid: np.ndarray) -> Residuals:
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
        return Residuals(res, tips)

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
        """The guess with the exact residual Jacobian of the loaded (n+2-unknown) formulation,
        which :meth:`solve_tips` reuses for its chord steps.

        A guess that has it is returned as it is; otherwise one integration at the guess
        computes it (Newton converges at iteration 0). The latest upgrade is remembered, so
        that the batches of one control step share it.

        Parameters
        ----------
        guess : Guess
            A solution's warm start.
        grid : array_like of int, optional
            The grid of that solution (RK4 steps per segment).

        Returns
        -------
        Guess
            The guess with ``B`` (n+2, n+2), or with ``B=None`` when it cannot be formed
            there (the rows then take full Newton steps).
        """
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
        if not c.converged()[0] or not np.isfinite(B).all():
            return replace(guess, B=None)  # no chord steps: full Newton per row
        return replace(guess, B=B.copy())

    # ------------------------------------------------------------------ kernels
    def _batch_points(self, Q: np.ndarray, grid: np.ndarray) -> int:
        """Nodes a batch's buffers hold: an upper bound whatever the grid (a row whose
        segments differ from ``grid`` makes its own; the kernel refuses to write past it)."""
        nb = Q.shape[0]
        tip = (float(Q[0, 0]) if nb == 1 else float(Q[:, 0].max())) + self._lengths_list[0]
        return max(_k.max_points(tip, self.step_m, self.n), sum(grid.tolist()) + 1)

    def _run(self, Q: np.ndarray, Fs: np.ndarray, Z: np.ndarray, grid: np.ndarray,
             max_iter: int | None = None, *, loaded_form: bool = False,
             chord: np.ndarray = _NO_B, margin: bool = True) -> _k.BatchBuffers:
        """One compiled call over the batch; Z (B, n+2) warm starts, updated in place."""
        out = _k.BatchBuffers.allocate(Z, self._batch_points(Q, grid))
        _k.solve_many(self._tubes, Q, Fs, Z, self.step_m, grid, self.tol,
                      self.max_iter if max_iter is None else max_iter, self.max_step,
                      loaded_form, chord, margin, *out.outputs())
        self._calls += Q.shape[0]
        return out

    def _run_one(self, q: np.ndarray, f: np.ndarray, z: np.ndarray, grid: np.ndarray,
                 max_iter: int | None = None, chord: np.ndarray = _NO_B) -> _k.Row:
        """One compiled solve of one configuration from the unknowns z (not modified), its
        results views of one buffer of its own (shooting.solve_row)."""
        mp = _max_points(float(q[0]) + self._lengths_list[0], self.step_m, self.n)
        if grid.shape[0]:
            mp = max(mp, sum(grid.tolist()) + 1)
        lay = self._layouts.get(mp)
        if lay is None:
            lay = self._layouts[mp] = _k.RowLayout.of(self.n, mp)
        buf, steps = lay.buffers()
        _k.solve_row(self._tubes, q, f, z, self.step_m, grid, self.tol,
                     self.max_iter if max_iter is None else max_iter, self.max_step, False,
                     chord, True, mp, buf, steps)
        self._calls += 1
        return lay.decode(buf, steps)

    def _loaded_unknowns(self, guess: Guess) -> np.ndarray:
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

    def _ok(self, row: _k.Row, margin_start: float) -> bool:
        """Converged, on a stable branch (margin > 0), and continuous with the start.

        Continuity: the unknowns move by at most ``max_jump`` (1/m) and the margin by at most a
        factor ``MARGIN_JUMP`` either way.
        """
        if row.status != _k.CONVERGED:
            return False
        m = row.margin
        if not (m > 0.0):
            return False
        if math.isfinite(margin_start) and margin_start > 0.0 and not (
            MARGIN_DROP * margin_start <= m <= MARGIN_JUMP * margin_start
        ):
            return False
        return row.jump <= self.max_jump  # max |z - z_start|, from the kernel

    def _make(self, row: _k.Row, q: np.ndarray, f: np.ndarray, *, snapped: bool = False,
              tip_jump: float = 0.0, details: dict | None = None) -> Solution:
        # the row's arrays belong to this solve only: nothing else writes to them
        n = self.n
        backbone = row.r
        x = row.x
        tip = backbone[-1]
        energy = row.energy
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
            iterations=row.iterations, residual=row.residual, grid=row.steps,
            guess=Guess(z=z, q=q, force=f, tip=tip, margin=margin, B=row.B),
            snapped=snapped, tip_jump=tip_jump, details=details or {},
        )

    def _unsolved(self, q, force, reason: str, guess: Guess | None = None) -> Solution:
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
                  f1: np.ndarray, grid: np.ndarray, dt0: float = 1.0,
                  margin0: float = 1.0) -> _Continued:
        """Follow the branch through z at (q0, f0) to (q1, f1) in adaptive steps.

        Returns the row reached on success, or how far it got and why it stopped (a fold:
        margin -> 0, Newton failure, or the solve's budget of integrations spent).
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
                dt = min(_STEP_GROWTH * dt, _MAX_CONTINUATION_STEP)
                continue
            st = out.status
            m = out.margin
            if st != _k.CONVERGED:
                why = _k.STATUS_TEXT[st]
            elif not (m > 0.0):
                why = f"converged onto an unstable branch (margin {m:.3g})"
            elif not (MARGIN_DROP * last_margin <= m <= MARGIN_JUMP * last_margin):
                why = f"the margin jumped from {last_margin:.3g} to {m:.3g}"
            else:
                why = "the unknowns jumped (another branch)"
            dt *= _STEP_CUT
            if dt < self.min_dt:
                break
        else:
            return _Continued(last_out, None)
        tip = None if last_out is None else last_out.r[-1]
        return _Continued(None, _Lost(t, why, tip, last_margin))

    def _aligned_start(self, q: np.ndarray, f: np.ndarray, winding: Sequence[int]
                       ) -> tuple[np.ndarray, np.ndarray]:
        """(q_start, q_end) of a cold continuation: aligned and unloaded -> q, f."""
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
                      grid: np.ndarray) -> _Continued:
        q_start, q_end = self._aligned_start(q, f, winding)
        z0 = np.zeros(self.n + 2)
        return self._continue(z0, q_start, np.zeros(3), q_end, f, grid, dt0=_COLD_FIRST_STEP)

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
            out = self._from_aligned(q, f, w, grid).row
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
        assert fail is not None
        best = self._least_energy_stable(q, f, grid, skip=(w0,))
        if best is not None:
            return best
        return self._failed(q, f, "no stable equilibrium reached from the aligned configuration: "
                            f"{fail.why} at {100 * fail.reached:.1f} % of the way", None)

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
        out, fail = self._continue(z0, gq, gf, q, f, grid, dt0=_WARM_FIRST_STEP,
                                   margin0=guess.margin)
        if out is not None:
            return self._make(out, q, f)
        assert fail is not None
        reason = (f"lost the stable branch at {100 * fail.reached:.1f} % of the step from the "
                  f"previous configuration: {fail.why} (last margin {fail.last_margin:.3g})")
        if not recover:
            return self._failed(q, f, reason, guess)
        landed = self._least_energy_stable(q, f, grid)
        if landed is None:
            return self._failed(q, f, reason + "; no stable equilibrium found after the snap",
                                guess)
        before = fail.last_tip if fail.last_tip is not None else np.asarray(guess.tip)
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


def _wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi

