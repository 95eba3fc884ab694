"""A plain scipy implementation of the model (docs/model.md §3), for cross-checks and benchmarks.

Written independently of :mod:`ctr_common.model.shooting`, in the *world-frame* form of the
equations (``m`` the internal moment in the world frame, ``m' = -(R e3) x F``, R integrated as a
rotation matrix) with scipy's adaptive ``solve_ivp`` (DOP853) and ``root`` (MINPACK hybrd).
It is about three orders of magnitude slower than the compiled solver and exists so that the
compiled one can be checked against a second formulation and timed against the obvious
implementation. No continuation, no stability margin.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root

from ctr_common.model.robot import Robot


@dataclass(frozen=True)
class ReferenceResult:
    converged: bool
    tip: np.ndarray          # m, world frame
    unknowns: np.ndarray     # uz_1..n(0) (1/m) [, (R^T m)_xy(0) (N m)]
    residual: float


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hat(u: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


class ReferenceModel:
    """Shoot with scipy: ``solve(q, force, unknowns0)``."""

    def __init__(self, robot: Robot, rtol: float = 1e-11, atol: float = 1e-13):
        self.robot = robot
        self.n = robot.n
        self.kb, self.kt, self.kappa = robot.kb, robot.kt, robot.kappa
        self.L, self.Lc = robot.lengths, robot.curved_lengths
        self.rtol, self.atol = rtol, atol

    def _breaks(self, beta: np.ndarray) -> list[float]:
        tips = beta + self.L
        pts = {0.0, float(tips[0])}
        for i in range(self.n):
            for p in (tips[i] - self.Lc[i], tips[i]):
                if 0.0 < p < tips[0]:
                    pts.add(float(p))
        out: list[float] = []
        for p in sorted(pts):
            if not out or p - out[-1] > 1e-9:
                out.append(p)
        return out

    def _shoot(self, q: np.ndarray, F: np.ndarray, x0: np.ndarray):
        n = self.n
        beta, alpha = q[:n], q[n:]
        loaded = bool(np.any(F != 0.0))
        uz0 = x0[:n]
        psi0 = alpha - beta * uz0
        R0 = _rz(psi0[0])
        m0 = R0 @ np.array([x0[n], x0[n + 1], float(self.kt @ uz0)]) if loaded else np.zeros(3)
        y = np.concatenate([np.zeros(3), R0.ravel(), psi0, uz0, m0])
        tips = beta + self.L
        breaks = self._breaks(beta)
        for a, b in itertools.pairwise(breaks):
            mid = 0.5 * (a + b)
            present = mid < tips
            curved = present & (mid > tips - self.Lc)
            kap = np.where(curved, self.kappa, 0.0)
            K = float(self.kb[present].sum())

            def rhs(_s, y, present=present, kap=kap, K=K):
                R = y[3:12].reshape(3, 3)
                psi = y[12:12 + n]
                uz = y[12 + n:12 + 2 * n]
                m = y[12 + 2 * n:15 + 2 * n]
                th = psi - psi[0]
                mb = R.T @ m
                uxy = mb[:2].copy()
                for i in range(n):
                    if present[i]:
                        uxy += self.kb[i] * kap[i] * np.array([np.cos(th[i]), np.sin(th[i])])
                uxy /= K
                duz = np.zeros(n)
                dpsi = np.zeros(n)
                for i in range(n):
                    if present[i]:
                        c, s = np.cos(th[i]), np.sin(th[i])
                        ui = np.array([c * uxy[0] + s * uxy[1], -s * uxy[0] + c * uxy[1]])
                        Ui = np.array([kap[i], 0.0])
                        duz[i] = self.kb[i] / self.kt[i] * (ui[0] * Ui[1] - ui[1] * Ui[0])
                        dpsi[i] = uz[i]
                u = np.array([uxy[0], uxy[1], uz[0]])
                dr = R[:, 2]
                dR = R @ _hat(u)
                dm = -np.cross(R[:, 2], F)
                return np.concatenate([dr, dR.ravel(), dpsi, duz, dm])

            sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=self.rtol, atol=self.atol)
            y = sol.y[:, -1]
        R = y[3:12].reshape(3, 3)
        uz = y[12 + n:12 + 2 * n]
        res = list(uz)
        if loaded:
            mb = R.T @ y[12 + 2 * n:15 + 2 * n]
            res += [mb[0] / self.kb.sum(), mb[1] / self.kb.sum()]
        return np.array(res), y[:3]

    def solve(self, q, force=(0.0, 0.0, 0.0), unknowns0=None) -> ReferenceResult:
        """Solve from ``unknowns0`` (n or n + 2 values; zeros by default)."""
        q = np.asarray(q, dtype=float)
        F = np.asarray(force, dtype=float)
        loaded = bool(np.any(F != 0.0))
        nz = self.n + 2 if loaded else self.n
        x0 = np.zeros(nz)
        if unknowns0 is not None:
            u0 = np.asarray(unknowns0, dtype=float)
            x0[: min(nz, u0.shape[0])] = u0[:nz]
        sol = root(lambda x: self._shoot(q, F, x)[0], x0, method="hybr", tol=1e-12)
        res, tip = self._shoot(q, F, sol.x)
        worst = float(np.max(np.abs(res)))
        return ReferenceResult(worst < 1e-8, tip, sol.x, worst)
