"""Jacobian (eq. 4) and compliance (eq. 11) of the tip, analytic or by central differences.

Two methods give the same J and C (docs/model.md §4):

* ``"analytic"`` (the default): the implicit-function derivative of the shooting problem, from
  the tangent equations integrated alongside one solve (:func:`solution_sensitivities`,
  :meth:`Model.solve_sensitivities`); one integration per configuration, exact for the
  discrete scheme;
* ``"differences"``: central differences of the model, kept as the reference. Every perturbed
  configuration is fully re-solved (holding the shooting unknowns fixed gives wrong columns),
  warm-started from the nominal equilibrium on the same integration grid, as one batch
  (:meth:`Model.solve_tips`).

Either batch goes through a :class:`RowSolver` (the model here, or a pool of worker processes).
Units: J is m/m for the beta columns and m/rad for the alpha columns, C is m/N; both in the
world frame.

The default steps, 2e-5 m (beta), 2e-4 rad (alpha) and 2e-4 N (force), sit in the flat middle
of a convergence study between round-off and truncation (kept as
``tests/test_kinematics.py::test_step_size_convergence_study``; figures in docs/benchmarks.md,
Mechanics).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal, NamedTuple, Protocol

import numpy as np

from ctr_common.model.mechanics import (
    Guess,
    Model,
    Sensitivities,
    SensitivityRows,
    Solution,
    TipRows,
)

__all__ = [
    "JC",
    "METHODS",
    "DirectionalPairs",
    "JacobianAndCompliance",
    "JacobiansAround",
    "KinematicsAt",
    "KinematicsError",
    "RowSolver",
    "Stencil",
    "Steps",
    "compliance",
    "jacobian",
    "jacobian_and_compliance",
    "jacobians_around",
    "jacobians_at",
    "solution_sensitivities",
]


class KinematicsError(RuntimeError):
    """A perturbed configuration of a central difference could not be solved."""


class JC(NamedTuple):
    """Tip Jacobian and compliance, world frame: one configuration's, or a batch's stacked."""

    J: np.ndarray  # (3, 2n) or (B, 3, 2n) dx/dq: m/m (beta), m/rad (alpha)
    C: np.ndarray  # (3, 3) or (B, 3, 3) dx/dF, m/N


class JacobianAndCompliance(NamedTuple):
    """J and C at one configuration with the equilibrium they were taken at."""

    J: np.ndarray       # (3, 2n) m/m (beta), m/rad (alpha)
    C: np.ndarray       # (3, 3) m/N
    solution: Solution  # the nominal equilibrium (defines the branch)


class JacobiansAround(NamedTuple):
    """J and C at q and at q +- dq_k e_k along every joint k (:func:`jacobians_around`)."""

    J: np.ndarray        # (3, 2n) at q
    C: np.ndarray        # (3, 3) at q, m/N
    J_plus: np.ndarray   # (2n, 3, 2n) at q + dq_k e_k
    C_plus: np.ndarray   # (2n, 3, 3)
    J_minus: np.ndarray  # (2n, 3, 2n) at q - dq_k e_k
    C_minus: np.ndarray  # (2n, 3, 3)
    q_plus: np.ndarray   # (2n, 2n) m | rad
    q_minus: np.ndarray  # (2n, 2n)
    dq: np.ndarray       # (2n,) half steps, m (beta) | rad (alpha)


class DirectionalPairs(NamedTuple):
    """J and C at q +- dq_k d_k along k directions d_k: the central differences that the
    derivative of mu along those directions is built from (docs/model.md §5)."""

    J_plus: np.ndarray      # (k, 3, 2n) at q + dq_k d_k; m/m (beta), m/rad (alpha)
    C_plus: np.ndarray      # (k, 3, 3) m/N
    J_minus: np.ndarray     # (k, 3, 2n) at q - dq_k d_k
    C_minus: np.ndarray     # (k, 3, 3) m/N
    q_plus: np.ndarray      # (k, 2n) m | rad
    q_minus: np.ndarray     # (k, 2n)
    dq: np.ndarray          # (k,) step along each direction (m | rad, mixed for null-space ones)
    directions: np.ndarray  # (k, 2n) the directions d_k (rows)


class KinematicsAt(NamedTuple):
    """What one control step needs of the kinematics at the nominal solution."""

    J: np.ndarray                   # (3, 2n) m/m (beta), m/rad (alpha), world frame
    C: np.ndarray                   # (3, 3) m/N, world frame
    pairs: DirectionalPairs | None  # J and C along the gradient's directions (None: not asked)


@dataclass(frozen=True, slots=True)
class Steps:
    """Full central-difference steps: x(q + h/2) - x(q - h/2) over h (the paper's eq. 4)."""

    beta_m: float = 2e-5
    alpha_rad: float = 2e-4
    force_n: float = 2e-4

    def joint(self, n: int) -> np.ndarray:
        return np.array([self.beta_m] * n + [self.alpha_rad] * n)


DEFAULT_STEPS = Steps()


@dataclass(frozen=True)
class Stencil:
    """The 4n + 6 perturbed rows of J and C around one configuration (q, force).

    Row order: for each joint k, q + h_k/2 e_k then q - h_k/2 e_k; then for each force axis j,
    F + h_f/2 e_j then F - h_f/2 e_j.
    """

    q: np.ndarray
    force: np.ndarray
    steps: Steps = DEFAULT_STEPS

    @property
    def n_rows(self) -> int:
        return 2 * self.q.shape[0] + 6

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The stencil's (Q (4n + 6, 2n) m | rad, F (4n + 6, 3) N), in the row order above."""
        m = self.q.shape[0]
        h = self.steps.joint(m // 2)
        Q = np.tile(self.q, (2 * m + 6, 1))
        F = np.tile(self.force, (2 * m + 6, 1))
        for k in range(m):
            Q[2 * k, k] += 0.5 * h[k]
            Q[2 * k + 1, k] -= 0.5 * h[k]
        for j in range(3):
            F[2 * m + 2 * j, j] += 0.5 * self.steps.force_n
            F[2 * m + 2 * j + 1, j] -= 0.5 * self.steps.force_n
        return Q, F

    def assemble(self, tips: np.ndarray) -> JC:
        """J (3, 2n) and C (3, 3) from the tips (4n + 6, 3) of :meth:`rows` (m)."""
        m = self.q.shape[0]
        h = self.steps.joint(m // 2)
        d = tips[0:2 * m:2] - tips[1:2 * m:2]
        J = (d / h[:, None]).T
        dc = tips[2 * m::2] - tips[2 * m + 1::2]
        C = (dc / self.steps.force_n).T
        return JC(J, C)


DEFAULT_OUTER = Steps(beta_m=1e-4, alpha_rad=1e-3, force_n=0.0)


Method = Literal["analytic", "differences"]
METHODS: tuple[str, ...] = ("analytic", "differences")


class RowSolver(Protocol):
    """Solves batches of configurations near one equilibrium: :class:`Model` itself (in this
    process), or a service's pool of model workers. Both methods take (Q (B, 2n), F (B, 3),
    guess, grid=, starts=) as :meth:`Model.solve_tips` does."""

    def solve_tips(self, Q: np.ndarray, forces: np.ndarray, guess: Guess, *,
                   grid: np.ndarray | None = None, starts: np.ndarray | None = None
                   ) -> TipRows:
        """-> tips (B, 3) m, ok (B,), unknowns (B, n+2) (a 3-tuple; :class:`TipRows`)."""
        ...

    def solve_sensitivities(self, Q: np.ndarray, forces: np.ndarray, guess: Guess, *,
                            grid: np.ndarray | None = None, starts: np.ndarray | None = None
                            ) -> SensitivityRows:
        """-> tips (B, 3) m, J (B, 3, 2n), C (B, 3, 3) m/N, ok (B,), unknowns (B, n+2) (a
        5-tuple; :class:`SensitivityRows`)."""
        ...


def _method(method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"unknown kinematics method {method!r}; choose one of {list(METHODS)}")
    return method


def _center(model: Model, q, force, sol: Solution | None) -> Solution:
    if sol is not None and sol.converged:
        return sol
    center = model.solve(q, force)
    if not center.converged:
        raise KinematicsError(f"the nominal configuration does not solve: {center.reason}")
    return center


def _solved(ok: np.ndarray, what: str) -> None:
    if not ok.all():
        bad = np.flatnonzero(~ok).tolist()
        raise KinematicsError(f"perturbed solves {bad[:8]} of {what} did not converge on the "
                              "nominal branch (too close to a fold?)")


def jacobian_and_compliance(model: Model, q, force=None, *, method: Method = "analytic",
                            sol: Solution | None = None, steps: Steps = DEFAULT_STEPS,
                            rows: RowSolver | None = None) -> JacobianAndCompliance:
    """Tip Jacobian and compliance at one configuration.

    ``"analytic"``: one sensitivity integration at the solution, in this process;
    ``"differences"``: one batch of 4n + 6 solves with full steps ``steps``, through ``rows``.

    Parameters
    ----------
    model : Model
        The model.
    q : array_like, shape (2n,)
        Joint values, m (beta) and rad (alpha).
    force : array_like, shape (3,), optional
        Tip force, N, world frame (default zero).
    method : {"analytic", "differences"}
        How J and C are computed.
    sol : Solution, optional
        The equilibrium at (q, force) if the caller has it (it defines the branch);
        otherwise it is solved cold.
    steps : Steps
        Central-difference steps (``"differences"`` only).
    rows : RowSolver, optional
        Who solves the difference rows (default the model, here).

    Returns
    -------
    JacobianAndCompliance
        J (3, 2n) m/m | m/rad, C (3, 3) m/N (world frame) and the nominal solution.

    Raises
    ------
    KinematicsError
        If the nominal configuration or a perturbed row does not solve.
    """
    method = _method(method)
    f = np.zeros(3) if force is None else model.check_force(force)
    qa = model.check_q(q)
    center = _center(model, qa, f, sol)
    if method == "analytic":
        sens = solution_sensitivities(model, center)
        return JacobianAndCompliance(sens.J[0], sens.C[0], center)
    rows = rows or model
    guess = model.chord_guess(center.guess, center.grid)
    st = Stencil(qa, f, steps)
    Q, F = st.rows()
    tips, ok, _ = rows.solve_tips(Q, F, guess, grid=center.grid)
    _solved(ok, "J and C")
    J, C = st.assemble(tips)
    return JacobianAndCompliance(J, C, center)


def solution_sensitivities(model: Model, sol: Solution) -> Sensitivities:
    """The analytic sensitivities of a converged solution: one integration, no solve.

    Parameters
    ----------
    model : Model
        The model that solved ``sol``.
    sol : Solution
        A converged equilibrium.

    Returns
    -------
    Sensitivities
        One row: tip (m), J (m/m | m/rad), C (m/N), world frame, with dr/dz and dz/dp.

    Raises
    ------
    KinematicsError
        If they are not usable there (a singular residual Jacobian).
    ValueError
        If ``sol`` is not converged.
    """
    sens = model._solution_sensitivities(sol)
    _solved(sens.ok, "J and C")
    return sens


def jacobians_at(model: Model, sol: Solution, Q, *, method: Method = "analytic",
                 steps: Steps = DEFAULT_STEPS, rows: RowSolver | None = None,
                 sens: Sensitivities | None = None) -> JC:
    """J (B, 3, 2n) and C (B, 3, 3) at configurations Q (B, 2n) near the equilibrium ``sol``
    (on its branch, at its force); m/m | m/rad and m/N, world frame.

    ``"analytic"``: one batch of B rows, each solved and its J and C integrated. With ``sens``
    (``sol``'s own sensitivities) the rows' chord steps use its residual Jacobian and each row
    starts from the unknowns predicted to first order, ``z + dz/dq (q_row - q)``, so that no
    integration is spent upgrading the guess and a row converges in about one chord step.
    ``"differences"``: two batches, the B configurations (their unknowns), then their 4n + 6
    row stencils, each row started from its configuration's unknowns. The guess is upgraded
    once (:meth:`Model.chord_guess`) so that no solver recomputes its Jacobian. Raises
    :class:`KinematicsError` if a row does not solve.
    """
    method = _method(method)
    rows = rows or model
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    F = np.tile(sol.force, (Q.shape[0], 1))
    if method == "analytic":
        starts = None
        if sens is not None:
            m = sol.q.shape[0]
            guess = replace(sol.guess, B=sens.B[0], z=model._loaded_unknowns(sol.guess))
            starts = guess.z[None, :] + (Q - sol.q[None, :]) @ sens.dz[0][:, :m].T
        else:
            guess = model.chord_guess(sol.guess, sol.grid)
        _, J, C, ok, _ = rows.solve_sensitivities(Q, F, guess, grid=sol.grid, starts=starts)
        # a row is ok only with finite J and C (Model._sens_ok here, SolveReply.validate
        # for a worker's rows)
        _solved(ok, "J and C")
        return JC(J, C)
    guess = model.chord_guess(sol.guess, sol.grid)
    _, okc, Zc = rows.solve_tips(Q, F, guess, grid=sol.grid)
    _solved(okc, "the configurations of J and C")
    sts = [Stencil(qc, sol.force, steps) for qc in Q]
    parts = [st.rows() for st in sts]
    per = sts[0].n_rows
    tips, ok, _ = rows.solve_tips(np.vstack([p[0] for p in parts]),
                                  np.vstack([p[1] for p in parts]), guess, grid=sol.grid,
                                  starts=np.repeat(Zc, per, axis=0))
    _solved(ok, "the stencils of J and C")
    pieces = [st.assemble(tips[i * per:(i + 1) * per]) for i, st in enumerate(sts)]
    return JC(np.array([p[0] for p in pieces]), np.array([p[1] for p in pieces]))


def jacobians_around(model: Model, sol: Solution, *, method: Method = "analytic",
                     steps: Steps = DEFAULT_STEPS, outer: Steps = DEFAULT_OUTER,
                     rows: RowSolver | None = None) -> JacobiansAround:
    """J and C at sol.q and at the 4n configurations q +- H_k/2 e_k (H = ``outer``), for the
    derivative of mu along every joint (docs/model.md §5): one :func:`jacobians_at` batch of
    1 + 4n configurations (13 for three tubes; 234 solves with ``"differences"``).

    Returns
    -------
    JacobiansAround
        (J, C, J_plus, C_plus, J_minus, C_minus, q_plus, q_minus, dq) with dq = H/2 (m | rad);
        J in m/m | m/rad, C in m/N, world frame.
    """
    q = sol.q
    m = q.shape[0]
    dq = 0.5 * outer.joint(m // 2)
    qp = q[None, :] + np.diag(dq)
    qm = q[None, :] - np.diag(dq)
    if _method(method) == "analytic":
        sens = solution_sensitivities(model, sol)
        Js, Cs = jacobians_at(model, sol, np.vstack([qp, qm]), rows=rows, sens=sens)
        return JacobiansAround(sens.J[0], sens.C[0], Js[:m], Cs[:m], Js[m:], Cs[m:], qp, qm,
                               dq)
    Js, Cs = jacobians_at(model, sol, np.vstack([q[None, :], qp, qm]), method=method,
                          steps=steps, rows=rows)
    return JacobiansAround(Js[0], Cs[0], Js[1:1 + m], Cs[1:1 + m], Js[1 + m:], Cs[1 + m:], qp,
                           qm, dq)


def jacobian(model: Model, q, force=None, **kw) -> np.ndarray:
    """Tip Jacobian dx/dq.

    Parameters
    ----------
    model, q, force, **kw
        As :func:`jacobian_and_compliance` (``method="analytic" | "differences"``, ...).

    Returns
    -------
    ndarray, shape (3, 2n)
        m/m (beta columns), m/rad (alpha columns), world frame.
    """
    return jacobian_and_compliance(model, q, force, **kw)[0]


def compliance(model: Model, q, force=None, **kw) -> np.ndarray:
    """Tip compliance dx/dF.

    Parameters
    ----------
    model, q, force, **kw
        As :func:`jacobian_and_compliance`.

    Returns
    -------
    ndarray, shape (3, 3)
        m/N, world frame.
    """
    return jacobian_and_compliance(model, q, force, **kw)[1]
