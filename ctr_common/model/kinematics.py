"""Jacobian (eq. 4) and compliance (eq. 11) of the tip, analytic or by central differences.

Two methods give the same J and C (docs/model.md §4):

* ``"analytic"`` (the default): the implicit-function derivative of the shooting problem, from
  the tangent equations integrated alongside one solve (:meth:`Model.sensitivities`); one
  integration per configuration, exact for the discrete scheme;
* ``"differences"``: central differences of the model, kept as the reference. Every perturbed
  configuration is fully re-solved (holding the shooting unknowns fixed gives wrong columns),
  warm-started from the nominal equilibrium on the same integration grid, as one batch
  (:meth:`Model.solve_tips`).

Either batch goes through a :class:`RowSolver` (the model here, or a pool of worker processes).
Units: J is m/m for the beta columns and m/rad for the alpha columns, C is m/N; both in the
world frame.

The step sizes come from a convergence study (kept as
``tests/test_kinematics.py::test_step_size_convergence_study``): J and C change by less than
1e-8 relative between steps 0.01x and 1x the defaults and by 2e-7 at 5x (truncation), so the
defaults sit in the flat middle: 2e-5 m (beta), 2e-4 rad (alpha), 2e-4 N (force).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal, Protocol

import numpy as np

from ctr_common.model.mechanics import Guess, Model, Sensitivities, Solution

__all__ = [
    "METHODS",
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

    def assemble(self, tips: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J (3, 2n) and C (3, 3) from the tips of :meth:`rows` (m)."""
        m = self.q.shape[0]
        h = self.steps.joint(m // 2)
        d = tips[0:2 * m:2] - tips[1:2 * m:2]
        J = (d / h[:, None]).T
        dc = tips[2 * m::2] - tips[2 * m + 1::2]
        C = (dc / self.steps.force_n).T
        return J, C


DEFAULT_OUTER = Steps(beta_m=1e-4, alpha_rad=1e-3, force_n=0.0)


Method = Literal["analytic", "differences"]
METHODS: tuple[str, ...] = ("analytic", "differences")


class RowSolver(Protocol):
    """Solves batches of configurations near one equilibrium: :class:`Model` itself (in this
    process), or a service's pool of model workers. Both methods take (Q (B, 2n), F (B, 3),
    guess, grid=, starts=) as :meth:`Model.solve_tips` does."""

    def solve_tips(self, Q: np.ndarray, forces: np.ndarray, guess: Guess, *,
                   grid: np.ndarray | None = None, starts: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> tips (B, 3) m, ok (B,), unknowns (B, n+2)."""
        ...

    def solve_sensitivities(self, Q: np.ndarray, forces: np.ndarray, guess: Guess, *,
                            grid: np.ndarray | None = None, starts: np.ndarray | None = None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                       np.ndarray]:
        """-> tips (B, 3) m, J (B, 3, 2n), C (B, 3, 3) m/N, ok (B,), unknowns (B, n+2)."""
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
                            rows: RowSolver | None = None
                            ) -> tuple[np.ndarray, np.ndarray, Solution]:
    """J (3, 2n) and C (3, 3) at (q, force): one sensitivity integration at the solution
    (``"analytic"``, in this process) or one batch of 4n + 6 solves (``"differences"``, full
    steps ``steps``, through ``rows``: default the model, here).

    ``sol`` is the equilibrium at (q, force) if the caller has it (it defines the branch);
    otherwise it is solved. Raises :class:`KinematicsError` if a row fails.
    """
    method = _method(method)
    f = np.zeros(3) if force is None else model.check_force(force)
    qa = model.check_q(q)
    center = _center(model, qa, f, sol)
    if method == "analytic":
        sens = solution_sensitivities(model, center)
        return sens.J[0], sens.C[0], center
    rows = rows or model
    guess = model.chord_guess(center.guess, center.grid)
    st = Stencil(qa, f, steps)
    Q, F = st.rows()
    tips, ok, _ = rows.solve_tips(Q, F, guess, grid=center.grid)
    _solved(ok, "J and C")
    J, C = st.assemble(tips)
    return J, C, center


def solution_sensitivities(model: Model, sol: Solution) -> Sensitivities:
    """The analytic sensitivities of a solution (:meth:`Model.solution_sensitivities`), or
    :class:`KinematicsError` if they are not usable there (a singular residual Jacobian)."""
    sens = model.solution_sensitivities(sol)
    _solved(sens.ok, "J and C")
    return sens


def jacobians_at(model: Model, sol: Solution, Q, *, method: Method = "analytic",
                 steps: Steps = DEFAULT_STEPS, rows: RowSolver | None = None,
                 sens: Sensitivities | None = None) -> tuple[np.ndarray, np.ndarray]:
    """J (B, 3, 2n) and C (B, 3, 3) at configurations Q (B, 2n) near the equilibrium ``sol``
    (on its branch, at its force).

    ``"analytic"``: one batch of B rows, each solved and its J and C integrated. With ``sens``
    (``sol``'s own sensitivities) the rows' chord steps use its residual Jacobian and each row
    starts from the unknowns predicted to first order, ``z + dz/dq (q_row - q)``, so that no
    integration is spent upgrading the guess and a row converges in about one chord step.
    ``"differences"``: two batches, the B configurations (their unknowns), then their 4n + 6
    row stencils, each row started from its configuration's unknowns. The guess is upgraded
    once (:meth:`Model.chord_guess`) so that no solver recomputes its Jacobian.
    """
    method = _method(method)
    rows = rows or model
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    F = np.tile(sol.force, (Q.shape[0], 1))
    if method == "analytic":
        starts = None
        if sens is not None:
            m = sol.q.shape[0]
            guess = replace(sol.guess, B=sens.B[0], z=model.loaded_unknowns(sol.guess))
            starts = guess.z[None, :] + (Q - sol.q[None, :]) @ sens.dz[0][:, :m].T
        else:
            guess = model.chord_guess(sol.guess, sol.grid)
        _, J, C, ok, _ = rows.solve_sensitivities(Q, F, guess, grid=sol.grid, starts=starts)
        # a row is ok only with finite J and C (Model._sens_ok here, SolveReply.validate
        # for a worker's rows)
        _solved(ok, "J and C")
        return J, C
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
    return np.array([p[0] for p in pieces]), np.array([p[1] for p in pieces])


def jacobians_around(model: Model, sol: Solution, *, method: Method = "analytic",
                     steps: Steps = DEFAULT_STEPS, outer: Steps = DEFAULT_OUTER,
                     rows: RowSolver | None = None):
    """J and C at sol.q and at the 4n configurations q +- H_k/2 e_k (H = ``outer``), for the
    derivative of mu along every joint (docs/model.md §5): one :func:`jacobians_at` batch of
    1 + 4n configurations (13 for three tubes; 234 solves with ``"differences"``). Returns
    (J, C, J_plus, C_plus, J_minus, C_minus, q_plus, q_minus, dq) with dq = H/2.
    """
    q = sol.q
    m = q.shape[0]
    dq = 0.5 * outer.joint(m // 2)
    qp = q[None, :] + np.diag(dq)
    qm = q[None, :] - np.diag(dq)
    if _method(method) == "analytic":
        sens = solution_sensitivities(model, sol)
        Js, Cs = jacobians_at(model, sol, np.vstack([qp, qm]), rows=rows, sens=sens)
        return sens.J[0], sens.C[0], Js[:m], Cs[:m], Js[m:], Cs[m:], qp, qm, dq
    Js, Cs = jacobians_at(model, sol, np.vstack([q[None, :], qp, qm]), method=method,
                          steps=steps, rows=rows)
    return Js[0], Cs[0], Js[1:1 + m], Cs[1:1 + m], Js[1 + m:], Cs[1 + m:], qp, qm, dq


def jacobian(model: Model, q, force=None, **kw) -> np.ndarray:
    """Tip Jacobian dx/dq (3, 2n): m/m (beta), m/rad (alpha), world frame. Keywords as
    :func:`jacobian_and_compliance` (``method="analytic" | "differences"``)."""
    return jacobian_and_compliance(model, q, force, **kw)[0]


def compliance(model: Model, q, force=None, **kw) -> np.ndarray:
    """Tip compliance dx/dF (3, 3), m/N, world frame. Keywords as
    :func:`jacobian_and_compliance`."""
    return jacobian_and_compliance(model, q, force, **kw)[1]
