"""Online estimation of the tubes' moduli from the measured tip (docs/model.md §9).

The parameters are ``theta = (ln e_1..n, ln g_1..n)``, the log multipliers of each tube's E
and G on the design's values. An unloaded robot's shape depends only on ``kb_i / sum kb`` and
``kb_i / kt_i`` (docs/model.md §8), so the uniform scale of all moduli does not move the tip:
the estimator works in the subspace orthogonal to it (``theta = V z``, V orthonormal) and holds
the scale at the prior. It is an extended Kalman filter on z with a random-walk process model;
the measurement is the tip (m, world frame), its Jacobian H = dx/dz by central differences of
models re-solved warm on the prediction's branch. Every update says whether it was accepted
and why not: a stalled sensor, a tip jump the joint motion does not explain (a glitch or a
snap), an innovation outside the Mahalanobis gate; a run of rejections or a window of large
normalised innovations resets the estimate to the nominal model with a WARN event.

The sensitivity solves are one batch, :class:`SolveRows`, given to a ``solve_rows`` callable:
:func:`solve_rows_in_process` by default, or anything with its signature (a pool of model
workers) that returns the same numbers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ctr_common.model.mechanics import Guess, Model, Solution
from ctr_common.model.robot import Robot
from ctr_common.runtime.settings import ControllerConfig, mirror, table_values
from ctr_common.runtime.settings import EstimatorTable as _Table

__all__ = [
    "EstimateUpdate",
    "EstimatorConfig",
    "ModuliEstimator",
    "SolveRows",
    "scale_free_basis",
    "solve_rows_in_process",
    "stack_sensitivities",
    "tip_sensitivity",
]


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`ModuliEstimator` (the deploy's ``[estimator]`` table).

    Parameters
    ----------
    uncertainty : float
        Declared relative uncertainty u of every modulus (uniform +-u): the prior std in log
        space is u / sqrt(3).
    max_deviation : float
        u_max: the estimate stays within [ln(1 - u_max), ln(1 + u_max)] per parameter.
    noise_std_m : float
        Tip measurement noise (std per axis, m).
    process_std : float
        Random-walk std of the log multipliers per update.
    step : float
        Central-difference step in log multiplier.
    gate_nis : float
        Mahalanobis gate on the innovation's normalised square (3 degrees of freedom).
    jump_m : float
        A measured tip jump that differs from the model's predicted motion by more than this
        (m) is rejected as a glitch or a snap.
    max_rejections : int
        This many rejections in a row reset the estimate to nominal (WARN).
    window : int
        Accepted updates over which the mean normalised innovation squared is watched.
    diverged_nis : float
        Mean NIS over the window above this resets the estimate to nominal (WARN); its
        expectation is 3.
    confident_std : float
        An estimated direction is determined when its std is below this (log multiplier).
    confident_directions : int
        The estimate is ``confident`` when this many directions are determined; the others
        keep the prior's covariance (a weakly observable direction stays uncertain).
    hold_scale : bool
        Hold the uniform scale of all moduli at the prior (unobservable without a tip load).
    """

    uncertainty: float = mirror(ControllerConfig, "uncertainty")
    max_deviation: float = mirror(_Table, "max_deviation")
    noise_std_m: float = mirror(_Table, "noise_std_m")
    process_std: float = mirror(_Table, "process_std")
    step: float = mirror(_Table, "step")
    gate_nis: float = mirror(_Table, "gate_nis")
    jump_m: float = mirror(_Table, "jump_m")
    max_rejections: int = mirror(_Table, "max_rejections")
    window: int = mirror(_Table, "window")
    diverged_nis: float = mirror(_Table, "diverged_nis")
    confident_std: float = mirror(_Table, "confident_std")
    confident_directions: int = mirror(_Table, "confident_directions")
    hold_scale: bool = mirror(_Table, "hold_scale")

    def __post_init__(self) -> None:
        positive = ("uncertainty", "max_deviation", "noise_std_m", "step", "gate_nis", "jump_m",
                    "diverged_nis", "confident_std")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"estimator {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.process_std) and self.process_std >= 0):
            raise ValueError(f"estimator process_std must be >= 0, got {self.process_std!r}")
        if not self.max_deviation < 1.0:
            raise ValueError(f"estimator max_deviation must be < 1, got {self.max_deviation}")
        for name in ("max_rejections", "window", "confident_directions"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"estimator {name} must be >= 1, got {getattr(self, name)}")

    @classmethod
    def from_table(cls, table: _Table,
                   controller: ControllerConfig | None = None) -> EstimatorConfig:
        """The settings of a deploy's ``[estimator]`` table.

        Parameters
        ----------
        table : EstimatorTable
            The deploy's table (``DeployConfig.estimator``).
        controller : ControllerConfig, optional
            The deploy's ``[controller]`` table: its ``uncertainty`` is the prior (default:
            the declared default).

        Returns
        -------
        EstimatorConfig
        """
        values = table_values(cls, table)
        if controller is not None:
            values.update(table_values(cls, controller))
        return cls(**values)

    @property
    def prior_std(self) -> float:
        """Prior std of each log multiplier: u / sqrt(3) (uniform +-u, ln(1+x) ~ x)."""
        return self.uncertainty / math.sqrt(3.0)

    @property
    def bounds(self) -> tuple[float, float]:
        """The box of every log multiplier: (ln(1 - u_max), ln(1 + u_max))."""
        return math.log(1.0 - self.max_deviation), math.log(1.0 + self.max_deviation)


@dataclass(frozen=True)
class SolveRows:
    """A batch of equilibria to solve: one configuration, many moduli, one warm start.

    Attributes
    ----------
    robot : Robot
        The design the multipliers scale.
    q : numpy.ndarray, shape (2n,)
        Joints (m, rad).
    theta : numpy.ndarray, shape (B, 2n)
        Log multipliers ``(ln e_1..n, ln g_1..n)`` of each row.
    guess : Guess
        The warm start every row is solved from (its branch is the one followed); with
        ``margins`` False, carrying the loaded residual Jacobian (:meth:`Model.chord_guess`)
        that the rows' chord steps reuse.
    margins : bool
        Solve each row by Newton with its stability margin (else tips only, chord steps).
    """

    robot: Robot
    q: np.ndarray
    theta: np.ndarray
    guess: Guess
    margins: bool = False


def solve_rows_in_process(rows: SolveRows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve a :class:`SolveRows` batch here: Newton from the shared warm start per row.

    Returns
    -------
    tips : numpy.ndarray, shape (B, 3)
        Tips, m, world frame (NaN where a row did not converge).
    margins : numpy.ndarray, shape (B,)
        Stability margins (NaN unless ``rows.margins``).
    ok : numpy.ndarray of bool, shape (B,)
        Converged on the warm start's branch.
    """
    nb = rows.theta.shape[0]
    tips = np.full((nb, 3), np.nan)
    margins = np.full(nb, np.nan)
    ok = np.zeros(nb, dtype=bool)
    q1, f1 = rows.q[None, :], np.zeros((1, 3))
    for b in range(nb):
        model = _model_at(rows.robot, rows.theta[b])
        if rows.margins:
            sol = model.solve(rows.q, guess=rows.guess, newton_only=True)
            if sol.converged:
                tips[b], margins[b], ok[b] = sol.tip, sol.margin, True
        else:
            out = model.solve_tips(q1, f1, rows.guess)
            if out.ok[0]:
                tips[b], ok[b] = out.tips[0], True
    return tips, margins, ok


def _model_at(robot: Robot, theta: np.ndarray) -> Model:
    n = robot.n
    return Model(robot.with_moduli(np.exp(theta[:n]), np.exp(theta[n:])))


def scale_free_basis(n: int) -> np.ndarray:
    """Orthonormal basis (2n, 2n-1) of the log multipliers orthogonal to the uniform scale."""
    u = np.ones((2 * n, 1)) / math.sqrt(2 * n)
    full, _ = np.linalg.qr(np.hstack([u, np.eye(2 * n)]))
    return full[:, 1:2 * n]


def tip_sensitivity(robot: Robot, q, theta, guess: Guess, directions: np.ndarray, step: float,
                    solve_rows: Callable[[SolveRows], tuple] = solve_rows_in_process, *,
                    margins: bool = False) -> tuple[np.ndarray, np.ndarray, bool]:
    """Tip and margin sensitivities to moves of theta along given directions.

    Parameters
    ----------
    robot : Robot
        The design.
    q : array_like, shape (2n,)
        Joints (m, rad).
    theta : array_like, shape (2n,)
        Log multipliers at which to differentiate.
    guess : Guess
        The equilibrium at (q, theta) whose branch every row follows (tips only: upgraded
        with :meth:`Model.chord_guess` of the model at theta).
    directions : numpy.ndarray, shape (2n, r)
        Directions in theta (columns).
    step : float
        Central-difference step along each direction (log multiplier).
    solve_rows : callable
        Solves the 2r rows (:func:`solve_rows_in_process` or a pool's equivalent).
    margins : bool
        Also the margin's sensitivity (each row by Newton; else chord steps, tips only).

    Returns
    -------
    H : numpy.ndarray, shape (3, r)
        dx/d(direction), m per unit log multiplier.
    dmargin : numpy.ndarray, shape (r,)
        d margin / d(direction), per unit log multiplier (NaN unless ``margins``).
    ok : bool
        Every row converged on the branch.
    """
    theta = np.asarray(theta, float)
    r = directions.shape[1]
    rows = np.concatenate([theta + step * directions.T, theta - step * directions.T])
    tips, ms, ok = solve_rows(SolveRows(robot, np.asarray(q, float), rows, guess, margins))
    H = (tips[:r] - tips[r:]).T / (2.0 * step)
    dm = (ms[:r] - ms[r:]) / (2.0 * step)
    return H, dm, bool(np.all(ok))


@dataclass(frozen=True)
class EstimateUpdate:
    """What one :meth:`ModuliEstimator.update` did.

    Attributes
    ----------
    accepted : bool
        Whether the measurement updated the estimate.
    reason : str
        "accepted", or why not ("stalled", "jump", "snap", "outlier", "model", "diverged").
    innovation_m : numpy.ndarray, shape (3,)
        Measured minus predicted tip, m (NaN when nothing was predicted).
    nis : float
        Normalised innovation squared (NaN when not computed).
    predicted_tip_m : numpy.ndarray, shape (3,)
        The model's tip at the estimate before the update, m.
    solves : int
        Model solves this update took.
    predicted_margin : float
        The model's stability margin at the estimate before the update (NaN if unsolved).
    """

    accepted: bool
    reason: str
    innovation_m: np.ndarray
    nis: float
    predicted_tip_m: np.ndarray
    solves: int
    predicted_margin: float = math.nan


_NAN3 = np.full(3, np.nan)
#: the estimate is kept this far (log multiplier) inside its declared box, so that the round-off
#: of theta = V z cannot put it outside
_BOX_SLACK = 1e-9


@dataclass
class _Track:
    """The last accepted measurement and the model's prediction there."""

    x_meas: np.ndarray
    x_pred: np.ndarray


@dataclass(eq=False)
class ModuliEstimator:
    """Extended Kalman filter on the observable log multipliers of E and G.

    Parameters
    ----------
    robot : Robot
        The nominal design (the prior's centre).
    config : EstimatorConfig
        Settings.
    solve_rows : callable, optional
        Solves the sensitivity batches (default :func:`solve_rows_in_process`).
    """

    robot_design: Robot
    config: EstimatorConfig = field(default_factory=EstimatorConfig)
    solve_rows: Callable[[SolveRows], tuple] = solve_rows_in_process
    events: list[tuple[str, str]] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        n = self.robot_design.n
        self._V = (scale_free_basis(n) if self.config.hold_scale else np.eye(2 * n))
        lo, hi = self.config.bounds
        self._lo, self._hi = lo + _BOX_SLACK, hi - _BOX_SLACK
        self._reset()
        self._last_tick: object = None
        self._rejections = 0
        self._nis_window: list[float] = []
        self._pending_jump: np.ndarray | None = None

    def _reset(self) -> None:
        r = self._V.shape[1]
        self._z = np.zeros(r)
        self._P = self.config.prior_std ** 2 * np.eye(r)
        self._model = Model(self.robot_design)
        self._guess: Guess | None = None
        self._track: _Track | None = None

    # ------------------------------------------------------------------ state
    @property
    def theta(self) -> np.ndarray:
        """Estimated log multipliers ``(ln e_1..n, ln g_1..n)``, shape (2n,)."""
        return self._V @ self._z

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of theta (2n, 2n); zero along held directions."""
        return self._V @ self._P @ self._V.T

    @property
    def basis(self) -> np.ndarray:
        """The estimated directions in theta (2n, r), orthonormal columns."""
        return self._V.copy()

    @property
    def confident(self) -> bool:
        """At least ``config.confident_directions`` eigen-directions of the covariance have a
        std below ``config.confident_std``."""
        stds = np.sqrt(np.maximum(np.linalg.eigvalsh(self._P), 0.0))
        return int(np.sum(stds < self.config.confident_std)) >= self.config.confident_directions

    def multipliers(self) -> tuple[np.ndarray, np.ndarray]:
        """The estimated factors on E and on G per tube, each shape (n,)."""
        e = np.exp(self.theta)
        n = self.robot_design.n
        return e[:n], e[n:]

    def robot(self) -> Robot:
        """The design with the estimated moduli."""
        e, g = self.multipliers()
        return self.robot_design.with_moduli(e, g, name=f"{self.robot_design.name}-estimated")

    def predicted_tip(self, q) -> np.ndarray:
        """The tip (m) the model at the estimate predicts at joints q (warm from the last
        prediction; does not change the estimate's warm start)."""
        sol = self._model.solve(self._model.check_q(q), guess=self._guess)
        return sol.tip.copy() if sol.converged else _NAN3.copy()

    # ------------------------------------------------------------------ update
    def update(self, q, x_measured_m, meas_tick) -> EstimateUpdate:
        """One filter step with a measured tip at joints q.

        Parameters
        ----------
        q : array_like, shape (2n,)
            The joints when the tip was measured (m, rad).
        x_measured_m : array_like, shape (3,)
            The measured tip, m, world frame.
        meas_tick : hashable
            The measurement's tick or timestamp: the same one again is a stalled sensor.

        Returns
        -------
        EstimateUpdate

        Raises
        ------
        ValueError
            For a q or tip of the wrong shape or not finite.
        """
        q, x = self._checked(q, x_measured_m)
        if self._last_tick is not None and meas_tick == self._last_tick:
            return self._rejected("stalled", _NAN3, math.nan, _NAN3, 0,
                                  f"stalled sensor: tick {meas_tick!r} again; no update",
                                  count=False)
        self._last_tick = meas_tick
        r = self._V.shape[1]
        self._P = self._P + self.config.process_std ** 2 * np.eye(r)
        sol = self._model.solve(q, guess=self._guess)
        if not sol.converged:
            self._guess = None
            return self._rejected("model", _NAN3, math.nan, _NAN3, 1,
                                  f"no equilibrium of the estimated model: {sol.reason}")
        jump = self._jump(x, sol)
        if jump is not None:
            return jump
        H, _, ok = tip_sensitivity(self.robot_design, q, self.theta,
                                   self._model.chord_guess(sol.guess, sol.grid), self._V,
                                   self.config.step, self.solve_rows)
        solves = 1 + 2 * r
        y = x - sol.tip
        if not ok:
            return self._rejected("model", y, math.nan, sol.tip, solves,
                                  "a sensitivity row left the branch; no update",
                                  margin=sol.margin)
        S = H @ self._P @ H.T + self.config.noise_std_m ** 2 * np.eye(3)
        nis = float(y @ np.linalg.solve(S, y))
        if nis > self.config.gate_nis:
            return self._rejected("outlier", y, nis, sol.tip, solves,
                                  f"outlier: innovation {1e3 * np.linalg.norm(y):.2f} mm, "
                                  f"NIS {nis:.1f} > gate {self.config.gate_nis:g}",
                                  margin=sol.margin)
        self._correct(H, S, y)
        self._guess = sol.guess
        self._track = _Track(x.copy(), sol.tip.copy())
        self._rejections = 0
        if self._diverging(nis):
            return EstimateUpdate(False, "diverged", y, nis, sol.tip.copy(), solves, sol.margin)
        return EstimateUpdate(True, "accepted", y, nis, sol.tip.copy(), solves, sol.margin)

    def _checked(self, q, x) -> tuple[np.ndarray, np.ndarray]:
        n2 = 2 * self.robot_design.n
        q = np.asarray(q, dtype=float)
        x = np.asarray(x, dtype=float)
        if q.shape != (n2,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be {n2} finite joint values (m, rad), got {q!r}")
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x_measured_m must be 3 finite coordinates (m), got {x!r}")
        return self._model.check_q(q), x

    def _jump(self, x: np.ndarray, sol: Solution) -> EstimateUpdate | None:
        """A tip jump the model's motion does not explain: a glitch, or (seen twice running,
        the measurements agreeing with each other) a snap, after which the model's branch is
        found again from a cold solve."""
        tr = self._track
        if tr is None:
            return None
        d = float(np.linalg.norm((x - tr.x_meas) - (sol.tip - tr.x_pred)))
        if d <= self.config.jump_m:
            self._pending_jump = None
            return None
        prev = self._pending_jump
        y = x - sol.tip
        self._pending_jump = x.copy()
        if prev is not None and np.linalg.norm(x - prev) <= self.config.jump_m:
            self._guess = None
            self._track = None
            self._pending_jump = None
            return self._rejected("snap", y, math.nan, sol.tip, 1,
                                  f"plant snapped: the tip stays {1e3 * d:.1f} mm off the "
                                  "model's motion; no update, the model's branch is "
                                  "found again cold", level="WARN", count=False,
                                  margin=sol.margin)
        return self._rejected("jump", y, math.nan, sol.tip, 1,
                              f"tip jump {1e3 * d:.1f} mm beyond the model's motion (a "
                              "glitch or a snap); no update", margin=sol.margin)

    def _correct(self, H: np.ndarray, S: np.ndarray, y: np.ndarray) -> None:
        """Kalman correction (Joseph form), the step cut to keep theta in its box."""
        K = np.linalg.solve(S, H @ self._P).T
        dz = K @ y
        t = self._step_in_box(dz)
        K = t * K
        ImKH = np.eye(len(self._z)) - K @ H
        R = self.config.noise_std_m ** 2 * np.eye(3)
        self._P = ImKH @ self._P @ ImKH.T + K @ R @ K.T
        self._P = 0.5 * (self._P + self._P.T)
        self._z = self._z + t * dz
        self._model = _model_at(self.robot_design, self.theta)

    def _step_in_box(self, dz: np.ndarray) -> float:
        """The largest t in [0, 1] with theta + t V dz inside the box (theta is inside)."""
        th, d = self.theta, self._V @ dz
        t = 1.0
        for i in range(len(th)):
            if d[i] > 0 and th[i] + d[i] > self._hi:
                t = min(t, (self._hi - th[i]) / d[i])
            elif d[i] < 0 and th[i] + d[i] < self._lo:
                t = min(t, (self._lo - th[i]) / d[i])
        return max(0.0, t)

    def _diverging(self, nis: float) -> bool:
        w = self._nis_window
        w.append(nis)
        if len(w) > self.config.window:
            del w[0]
        if len(w) == self.config.window and float(np.mean(w)) > self.config.diverged_nis:
            self._fallback(f"mean NIS {np.mean(w):.1f} over {len(w)} updates > "
                           f"{self.config.diverged_nis:g}")
            return True
        return False

    def _fallback(self, why: str) -> None:
        self._reset()
        self._nis_window.clear()
        self._rejections = 0
        self.events.append(("WARN", f"estimator diverged ({why}): back to the nominal model"))

    def _rejected(self, reason: str, y: np.ndarray, nis: float, pred: np.ndarray, solves: int,
                  text: str, *, level: str = "INFO", count: bool = True,
                  margin: float = math.nan) -> EstimateUpdate:
        self.events.append((level, f"estimator: {text}"))
        if count:
            self._rejections += 1
            if self._rejections >= self.config.max_rejections:
                self._fallback(f"{self._rejections} rejections in a row")
                reason = "diverged"
        return EstimateUpdate(False, reason, np.asarray(y, float).copy(), nis,
                              np.asarray(pred, float).copy(), solves, margin)


def stack_sensitivities(Hs: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Singular values (RMS per sample) and right singular vectors of stacked sensitivities.

    Parameters
    ----------
    Hs : sequence of numpy.ndarray, each (3, p)
        dx/dtheta at each configuration (m per unit log multiplier).

    Returns
    -------
    s : numpy.ndarray, shape (p,)
        Singular values divided by sqrt(len(Hs)): the RMS tip motion (m) per unit move along
        each direction.
    Vt : numpy.ndarray, shape (p, p)
        The directions (rows), largest first.
    """
    A = np.concatenate(list(Hs), axis=0)
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    return s / math.sqrt(len(Hs)), Vt
