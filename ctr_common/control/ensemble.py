"""Plausible plants for a robust stability margin: an ensemble of modulus multipliers.

The stability filter of a safe law (docs/model.md §6) sees the least margin over the nominal
model and the members of a :class:`PlantEnsemble`: robots of the same design whose Young's
and shear moduli are multiplied per tube by factors ``e_i``, ``g_i``. A member is given by its
log multipliers ``theta = [log e_1..n, log g_1..n]`` (the estimator's parameters).

Where the members come from is pluggable: :meth:`PlantEnsemble.from_uncertainty` builds the
default from a declared relative uncertainty ``u`` (``[controller] uncertainty``), and
:meth:`PlantEnsemble.from_estimate` from an estimate ``theta`` and its covariance ``P``. A
:class:`~ctr_common.control.steering.Steering` takes either (``Steering.set_ensemble``) and
keeps a model and a warm start per member (:class:`MemberModels`).

Members (docs/model.md §3.7, "Robust margin"): along each log modulus, at both ends of its
range (sigma-point-like, ``4n``), and along the bending/torsion ratio of each tube (``E_i``
and ``G_i`` apart, both ways, ``2n``), the direction the margin is most sensitive to. A uniform
scale of every modulus leaves an unloaded robot's shape and margin unchanged, so that
direction gets no member.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ctr_common.model.mechanics import Guess, Model, Solution
from ctr_common.model.robot import Robot

__all__ = ["DIRECTIONS", "MemberModels", "PlantEnsemble"]

#: the member families of the default ensemble: "axes" (each log modulus, both ways) and
#: "ratios" (each tube's E against its G, both ways)
DIRECTIONS: tuple[str, ...] = ("axes", "ratios")


def _check_fraction(u: float, name: str) -> float:
    u = float(u)
    if not math.isfinite(u) or not (0.0 <= u < 1.0):
        raise ValueError(f"{name} must be a finite fraction in [0, 1), got {u}")
    return u


@dataclass(frozen=True)
class PlantEnsemble:
    """Plausible plants as log modulus multipliers, one row per member.

    Parameters
    ----------
    thetas : ndarray, shape (M, 2n)
        ``[log e_1..n, log g_1..n]`` per member (dimensionless): tube i's Young's modulus is
        the design's times ``e_i``, its shear modulus times ``g_i``.
    names : tuple of str
        One label per member (reported as the member that set the robust margin).
    """

    thetas: np.ndarray
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        th = np.array(self.thetas, dtype=float)
        if th.ndim != 2 or th.shape[1] % 2 or th.shape[1] == 0:
            raise ValueError(f"thetas must be (members, 2n), got shape {th.shape}")
        if th.shape[0] == 0:
            raise ValueError("an ensemble needs at least one member (no ensemble: the nominal "
                             "model's margin alone)")
        if not np.all(np.isfinite(th)):
            raise ValueError("thetas must be finite")
        if len(self.names) != th.shape[0]:
            raise ValueError(f"{th.shape[0]} members but {len(self.names)} names")
        th.setflags(write=False)
        object.__setattr__(self, "thetas", th)
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def size(self) -> int:
        """The number of members (the nominal model is not one)."""
        return int(self.thetas.shape[0])

    @property
    def n(self) -> int:
        """The number of tubes."""
        return int(self.thetas.shape[1] // 2)

    def multipliers(self) -> tuple[np.ndarray, np.ndarray]:
        """The members' modulus multipliers.

        Returns
        -------
        e, g : ndarray, shape (M, n)
            Young's and shear modulus factors per member and tube (dimensionless, > 0).
        """
        f = np.exp(self.thetas)
        return f[:, :self.n], f[:, self.n:]

    def robots(self, robot: Robot) -> list[Robot]:
        """The members as robot designs.

        Parameters
        ----------
        robot : Robot
            The nominal design (``n`` tubes, as the ensemble).

        Returns
        -------
        list of Robot
            ``robot`` with each member's E and G (Pa), in member order.
        """
        if robot.n != self.n:
            raise ValueError(f"the ensemble is for {self.n} tubes, the robot has {robot.n}")
        e, g = self.multipliers()
        return [robot.with_moduli(e[k], g[k], name=f"{robot.name}-{self.names[k]}")
                for k in range(self.size)]

    @classmethod
    def from_uncertainty(cls, n: int, uncertainty: float,
                         directions: tuple[str, ...] = DIRECTIONS) -> PlantEnsemble | None:
        """The default ensemble for moduli known within a relative uncertainty.

        Parameters
        ----------
        n : int
            Number of tubes.
        uncertainty : float
            ``u``: every E and G lies within ``[1 - u, 1 + u]`` times the design's
            (dimensionless, in [0, 1)); 0 gives no members.
        directions : tuple of str
            Member families (:data:`DIRECTIONS`): "axes", one member at ``1 + u`` and one at
            ``1 - u`` for each modulus (``4n``); "ratios", per tube ``E_i (1 + u), G_i (1 - u)``
            and ``E_i (1 - u), G_i (1 + u)`` (``2n``), each at a corner of the box.

        Returns
        -------
        PlantEnsemble or None
            None for ``u = 0`` (no plausible plant but the nominal one).
        """
        u = _check_fraction(uncertainty, "uncertainty")
        bad = [d for d in directions if d not in DIRECTIONS]
        if bad or not directions:
            raise ValueError(f"directions must be among {list(DIRECTIONS)}, got "
                             f"{list(directions)}")
        if u == 0.0:
            return None
        up, down = math.log1p(u), math.log1p(-u)
        rows, names = [], []
        if "axes" in directions:
            for i in range(2 * n):
                for val, sign in ((up, "+"), (down, "-")):
                    th = np.zeros(2 * n)
                    th[i] = val
                    rows.append(th)
                    names.append(f"{'EG'[i // n]}{i % n + 1}{sign}")
        if "ratios" in directions:
            for i in range(n):
                for ve, vg, label in ((up, down, "+"), (down, up, "-")):
                    th = np.zeros(2 * n)
                    th[i], th[n + i] = ve, vg
                    rows.append(th)
                    names.append(f"E{i + 1}/G{i + 1}{label}")
        return cls(np.array(rows), tuple(names))

    @classmethod
    def from_estimate(cls, theta, P, *, sigmas: float = 2.0, bounds: float | None = None,
                      min_std: float = 1e-4) -> PlantEnsemble:
        """Sigma-point members of an estimate: ``theta +- sigmas sqrt(lambda_k) v_k`` along the
        eigenvectors ``v_k`` of P.

        Parameters
        ----------
        theta : array_like, shape (2n,)
            Estimated log multipliers ``[log e_1..n, log g_1..n]``.
        P : array_like, shape (2n, 2n)
            Their covariance (symmetric, positive semi-definite).
        sigmas : float
            How many standard deviations out the members lie (> 0).
        bounds : float, optional
            A relative uncertainty ``u``: each member's multipliers are clipped to
            ``[1 - u, 1 + u]`` (the physical range of the design).
        min_std : float
            Directions whose standard deviation is below this are known: they get no members
            (the uniform scale of an unloaded robot, once the estimator projects it out).

        Returns
        -------
        PlantEnsemble
            Two members per uncertain direction (none if P is below ``min_std`` everywhere:
            then the estimate itself is the only member).
        """
        th = np.asarray(theta, dtype=float).reshape(-1)
        m = th.shape[0]
        P = np.asarray(P, dtype=float)
        if m == 0 or m % 2 or P.shape != (m, m):
            raise ValueError(f"theta must be (2n,) and P (2n, 2n), got {th.shape} and "
                             f"{P.shape}")
        if not (np.all(np.isfinite(th)) and np.all(np.isfinite(P))):
            raise ValueError("theta and P must be finite")
        if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12):
            raise ValueError("P must be symmetric")
        if not (math.isfinite(sigmas) and sigmas > 0):
            raise ValueError(f"sigmas must be > 0, got {sigmas}")
        lam, V = np.linalg.eigh(P)
        if lam.min() < -1e-9 * max(1.0, float(lam.max())):
            raise ValueError(f"P must be positive semi-definite (eigenvalue {lam.min():.3g})")
        rows, names = [], []
        for k in np.argsort(lam)[::-1]:
            std = math.sqrt(max(float(lam[k]), 0.0))
            if std < min_std:
                continue
            for sign, label in ((1.0, "+"), (-1.0, "-")):
                rows.append(th + sign * sigmas * std * V[:, k])
                names.append(f"sigma{len(names) // 2 + 1}{label}")
        if not rows:
            rows, names = [th], ["estimate"]
        out = np.array(rows)
        if bounds is not None:
            u = _check_fraction(bounds, "bounds")
            out = np.clip(out, math.log1p(-u), math.log1p(u))
        return cls(out, tuple(names))


@dataclass
class MemberSolve:
    """One member's equilibrium at a configuration (or why there is none)."""

    margin: float         # -inf: no stable equilibrium on its branch
    solution: Solution | None


class MemberModels:
    """A model and a warm start per member of an ensemble, each following its own branch.

    Members never recover from a lost branch (``recover=False``): a member that cannot follow
    its branch to a configuration reports margin ``-inf`` there. The solves of one step (at
    q_now and at the candidates, each on the member's branch) are kept until the next
    :meth:`follow`, which takes a member's solution at exactly its q from them instead of
    solving again (the command of the last step is where the joints are in lockstep).

    Parameters
    ----------
    robot : Robot
        The nominal design.
    ensemble : PlantEnsemble
        The members.
    """

    def __init__(self, robot: Robot, ensemble: PlantEnsemble):
        self.ensemble = ensemble
        self.models = [Model(r, recover=False) for r in ensemble.robots(robot)]
        self.guesses: list[Guess | None] = [None] * ensemble.size
        self.solves = 0  # model solves so far
        self._recent: list[list[tuple[np.ndarray, MemberSolve]]] = [
            [] for _ in range(ensemble.size)]

    def keep_guesses(self, other: MemberModels) -> None:
        """Take another set's warm starts, member by member (an ensemble that moved); its
        solutions themselves are another model's, and are not reused."""
        if other.ensemble.size == self.ensemble.size:
            self.guesses = list(other.guesses)

    def solve_at(self, k: int, q: np.ndarray, guess: Guess | None) -> MemberSolve:
        """Member k's equilibrium at q on its branch.

        Parameters
        ----------
        k : int
            The member's index.
        q : ndarray, shape (2n,)
            Joints ``[beta_1..n (m), alpha_1..n (rad)]``.
        guess : Guess or None
            Its solution nearby (warm start, and the branch followed); None: cold.

        Returns
        -------
        MemberSolve
            Its margin and solution, or margin ``-inf`` and no solution where it refuses q,
            does not converge or loses the branch.
        """
        self.solves += 1
        try:
            sol = self.models[k].solve(q, guess=guess)
        except ValueError:  # a configuration the model refuses
            return MemberSolve(-math.inf, None)
        if not sol.converged or sol.snapped or not math.isfinite(sol.margin):
            return MemberSolve(-math.inf, None)
        out = MemberSolve(float(sol.margin), sol)
        self._recent[k].append((np.array(q, dtype=float), out))
        return out

    def _known(self, k: int, q: np.ndarray) -> MemberSolve | None:
        for qk, s in self._recent[k]:
            if np.array_equal(qk, q):
                return s
        return None

    def follow(self, q: np.ndarray) -> tuple[list[MemberSolve], list[str]]:
        """Every member at the measured joints q, warm from its previous solution; a member
        that has lost its branch is solved cold (its equilibrium of least energy) and said so.

        Returns
        -------
        solves : list of MemberSolve
            One per member (margin ``-inf`` where no equilibrium was found).
        lost : list of str
            The names of the members that lost their branch here.
        """
        out, lost = [], []
        q = np.asarray(q, dtype=float)
        for k in range(self.ensemble.size):
            known = self._known(k, q) if self.guesses[k] is not None else None
            self._recent[k] = []
            if known is not None:
                self._recent[k].append((q.copy(), known))
                out.append(known)
                self.guesses[k] = known.solution.guess
                continue
            s = self.solve_at(k, q, self.guesses[k])
            if s.solution is None and self.guesses[k] is not None:
                lost.append(self.ensemble.names[k])
                s = self.solve_at(k, q, None)
            self.guesses[k] = s.solution.guess if s.solution is not None else None
            out.append(s)
        return out, lost
