"""One control step of the paper's controllers, from a measured tip to a joint command.

``Steering.step`` does what the controller of Fig. 2 does every period T: solve the nominal
model at the current joints, get J and C (analytic by default; docs/model.md §4), and, for
manipulability reshaping, J and C around q for the derivative of mu (along the null space of J
by default), evaluate the unified manipulability ellipsoid and the log-det cost, apply the
chosen law (eq. 6, 7-8 or 16), integrate over one period and make the command safe (eq. 17, tip
order). The batches of solves go through a ``RowSolver`` so that a service can spread them over
worker processes; the default solves them in this process.

Frames and units: world frame, m, rad, N, s. ``q = [beta_1..n, alpha_1..n]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ctr_common.control import manipulability as um
from ctr_common.control.ensemble import MemberModels, MemberSolve, PlantEnsemble
from ctr_common.control.laws import LAWS, ControlGains, ControlStop, reshaping_with_task
from ctr_common.control.limits import (
    LimitEvent,
    LimitKind,
    clearance_limits,
    enforce_limits,
    model_only_limits,
)
from ctr_common.model.kinematics import (
    DEFAULT_OUTER,
    DEFAULT_STEPS,
    METHODS,
    DirectionalPairs,
    KinematicsAt,
    KinematicsError,
    RowSolver,
    Steps,
    jacobian_and_compliance,
    jacobians_at,
    solution_sensitivities,
)
from ctr_common.model.mechanics import Model, Solution
from ctr_common.runtime.buffers import FloatRing
from ctr_common.runtime.settings import (
    GRADIENT_CHOICES,
    METRIC_CHOICES,
    ControllerConfig,
    RunConfig,
    mirror,
    table_values,
)

__all__ = ["GRADIENTS", "METRICS", "PAPER_METRIC", "RowSolver", "Steering", "SteeringConfig",
           "StepReport"]

#: the derivatives of the cost a reshaping step computes (SteeringConfig.gradient)
GRADIENTS: tuple[str, ...] = GRADIENT_CHOICES
#: the parts of a step's time (ms) in ``StepReport.timings_ms`` and the timing summary
TIMING_PARTS: tuple[str, ...] = ("model", "kinematics", "manipulability", "law", "stability",
                                 "total")
#: the laws' metrics (SteeringConfig.metric)
METRICS: tuple[str, ...] = METRIC_CHOICES
#: the paper's metric: the literal laws (the paper's, as published) run in it
PAPER_METRIC = "si"
#: the cost is evaluated at mu + MU_FLOOR (tr(mu) / 3) I (docs/model.md §5)
MU_FLOOR = 1e-6
#: half-step of the central differences along a unit null-space direction (m and rad mixed).
#: J and C are exact (analytic), so a small step costs no accuracy; central, not forward,
#: differences, because near the joint limits the cost is too stiff for a one-sided
#: difference (docs/benchmarks.md, "Control")
NULL_SPACE_STEP = 2e-5
#: half-steps of the central differences of a margin along each joint (m, rad), for the step
#: that slides along a fold (``Steering._slide``)
SLIDE_STEP_M = 1e-5
SLIDE_STEP_RAD = 1e-4

@dataclass(frozen=True)
class SteeringConfig:
    """Controller settings: the paper's gains by default, in the speed metric (``metric``).

    ``law``: "reshaping" (eq. 7-8), "jacobian" (eq. 6) or "dls" (eq. 16). ``stiffness_n_per_m``:
    Lambda = s I of eq. 10. ``force_direction``: unit vector of a force task (world frame);
    None gives the isotropic desired ellipsoid. ``nu``: minor axis of the force-task ellipsoid
    (eq. 13). ``mu_scale``: size s of the desired ellipsoid; None freezes the geometric mean of
    mu's eigenvalues at the first step (the paper gives no value). ``penalise_tip_order``: the
    penalty of eq. 15 also sees the tip-order limit (beyond the paper, which penalises eq. 17
    only; the tip order is enforced on every command either way). ``max_speed_*``: joint speed
    limits; a faster command is scaled down as a whole (its direction, and so its null-space
    part, is kept) and the scaling reported. ``safe``: the law as a robot runs it, within the
    speed limits and eq. 17 (clamped); ``False`` runs the paper's law literally, as published:
    no speed limits and no eq. 17, only what the model needs to be defined (bases in order,
    ``beta_n <= 0``, tube 1's tip out, tip order; :func:`model_only_limits`).
    ``min_margin``: beyond the paper, a safe law sees the model's stability margin: a command
    whose configuration the nominal model predicts below this margin (and below the margin
    now) is shortened to 1/2, 1/4, 1/8 of its step, or held, so the robot stops short of a
    fold instead of snapping (0 turns it off; ignored by the literal laws). ``uncertainty``:
    the moduli are known within +- this fraction, and the margin the filter sees is the least
    over the nominal model and an ensemble of plausible plants (:class:`PlantEnsemble`; 0: the
    nominal model's alone; docs/model.md §3.7). ``clearance_m``:
    a safe law keeps its commands this far inside eq. 17 and the tip order, never deeper into
    that band than the set-point already is (the motor driver's rule,
    :func:`ctr_common.control.limits.clearance_limits`); the controller service sets it to the
    driver's clearance, so that the driver's clamp finds nothing to change (0: none).
    ``metric``: the norm of the laws' joint space. "speed" (the default, beyond the paper):
    joint speeds in units of the speed limits ``max_speed_*`` (:class:`ControlGains`
    ``joint_scale``), where ``upsilon`` is the largest share of a joint's speed limit the
    null-space motion takes and ``dls_lambda`` is relative to J's largest singular value.
    "si" (the paper, :data:`PAPER_METRIC`): 1 m counts as 1 rad, and the gains have the units of
    that choice (docs/model.md §6.2). Why the default ``min_margin`` is 0.1: docs/benchmarks.md,
    "Settings".
    ``kinematics``: how J, C and the derivative of mu are computed, "analytic" (the shooting
    sensitivities, docs/model.md §4.2) or "differences" (central differences, the reference).
    ``gradient``: which derivatives of the cost the reshaping law gets. Eq. 7 uses the gradient
    only through its projection on the null space of J, so "null_space" (the default)
    differentiates mu centrally along an orthonormal basis of that null space (2n - 3
    directions: J and C at 2 (2n - 3) more configurations) and gives that projection;
    "joints" differentiates centrally along every joint (4n configurations) and gives the
    whole gradient. The commands agree (docs/model.md §5).

    The defaults of the fields a deploy's ``[controller]`` (and ``[run] control_period_s``)
    feeds are the declared ones (:mod:`ctr_common.runtime.settings`); :meth:`from_table` builds
    the configuration from such a table.
    """

    law: str = mirror(ControllerConfig, "law")
    gains: ControlGains = field(default_factory=ControlGains)
    period_s: float = mirror(RunConfig, "control_period_s")
    stiffness_n_per_m: float = mirror(ControllerConfig, "stiffness_n_per_m")
    k_c: float = um.DEFAULT_K_C
    force_direction: tuple[float, float, float] | None = None
    nu: float = mirror(ControllerConfig, "nu")
    mu_scale: float | None = None
    steps: Steps = DEFAULT_STEPS
    outer: Steps = DEFAULT_OUTER
    penalise_tip_order: bool = True
    max_speed_beta_m_s: float = mirror(ControllerConfig, "max_speed_beta_m_s")
    max_speed_alpha_rad_s: float = mirror(ControllerConfig, "max_speed_alpha_rad_s")
    safe: bool = True
    min_margin: float = mirror(ControllerConfig, "min_margin")
    uncertainty: float = mirror(ControllerConfig, "uncertainty")
    clearance_m: float = 0.0  # none; the controller service passes the driver's
    metric: str = mirror(ControllerConfig, "metric")
    kinematics: str = mirror(ControllerConfig, "kinematics")
    gradient: str = mirror(ControllerConfig, "gradient")

    @classmethod
    def from_table(cls, table: ControllerConfig, *, period_s: float,
                   clearance_m: float = 0.0) -> SteeringConfig:
        """The steering a deploy's ``[controller]`` table sets, the rest at their defaults.

        Parameters
        ----------
        table : ControllerConfig
            The deploy's ``[controller]``: law, gains, speed limits (m/s, rad/s), margin,
            metric, kinematics, gradient and force task (``force_direction`` in the world
            frame; empty: the isotropic ellipsoid).
        period_s : float
            The control period T (s), ``[run] control_period_s``.
        clearance_m : float
            How far commands stay inside eq. 17 and the tip order (m); the controller service
            passes ``[motor_driver] clearance_m``, so that the driver never clamps.

        Returns
        -------
        SteeringConfig
        """
        gains = ControlGains(**table_values(ControlGains, table))
        force = tuple(table.force_direction) if table.force_direction else None
        return cls(**table_values(cls, table), gains=gains, period_s=period_s,
                   clearance_m=clearance_m, force_direction=force)

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ValueError(f"unknown control law {self.law!r}; choose one of {sorted(LAWS)}")
        if self.gradient not in GRADIENTS:
            raise ValueError(f"unknown gradient {self.gradient!r}; choose one of "
                             f"{list(GRADIENTS)}")
        if self.kinematics not in METHODS:
            raise ValueError(f"unknown kinematics {self.kinematics!r}; choose one of "
                             f"{list(METHODS)}")
        if not (self.period_s > 0):
            raise ValueError(f"period_s must be > 0, got {self.period_s}")
        if not (self.stiffness_n_per_m > 0):
            raise ValueError(f"stiffness_n_per_m must be > 0, got {self.stiffness_n_per_m}")
        if self.metric not in METRICS:
            raise ValueError(f"unknown metric {self.metric!r}; choose one of {list(METRICS)}")
        if self.gains.joint_scale is not None:  # one way to set it: the metric
            raise ValueError("give SteeringConfig.metric = \"speed\", not gains.joint_scale "
                             "(the steering sets it from the speed limits)")
        if not (0.0 <= self.clearance_m <= 0.01):
            raise ValueError(f"clearance_m must be in [0, 0.01] m, got {self.clearance_m}")
        if not (0.0 <= self.uncertainty <= 0.5):  # (NaN too)
            raise ValueError(f"uncertainty must be a fraction in [0, 0.5], got "
                             f"{self.uncertainty}")
        if not (0.0 <= self.min_margin < 1.0):
            raise ValueError(f"min_margin must be in [0, 1), got {self.min_margin}")
        if not (0.0 < self.nu < 1.0):
            raise ValueError(f"nu must satisfy 0 < nu < 1 (eq. 13), got {self.nu}")
        if self.force_direction is not None:
            a = np.asarray(self.force_direction, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or not np.any(a):
                raise ValueError(f"force_direction must be a finite, non-zero 3-vector, got "
                                 f"{self.force_direction!r}")


@dataclass
class StepReport:
    """What one control step computed and commanded (world frame, SI units)."""

    q_cmd: np.ndarray          # safe commanded joints for the end of the period
    q_dot: np.ndarray          # law's joint velocity before limiting
    x_model: np.ndarray        # nominal model's tip at q_now
    error_m: float             # |xd - x_measured|
    J: np.ndarray
    C: np.ndarray
    mu: np.ndarray
    mu_desired: np.ndarray
    cost: float
    isotropy: float            # sigma_min / sigma_max of J in SI (m per m | rad)
    isotropy_mm: float         # the same with lengths in mm (mm per mm | rad)
    isotropy_ume: float        # of C^T Jc, the UME's axes (eq. 10)
    margin: float              # nominal model's stability margin at q_now
    cost_grad: np.ndarray | None  # d cost/d q (1/m | 1/rad), or its null-space projection
    clamped: list[LimitEvent]  # joint-limit / tip-order clamps of the command (eq. 17)
    speed_limited: list[LimitEvent]  # how the velocity was scaled to the speed limits
    stability: list[LimitEvent]  # the step shortened or held for the stability margin
    predicted_margin: float    # the model's margin at the command (NaN: not predicted)
    timings_ms: dict[str, float]
    # the least margin over the nominal model and the plausible plants at q_now (the
    # nominal's with no ensemble), the member that set it ("nominal" or its name),
    # and the same at the command (NaN: not predicted)
    robust_margin: float = float("nan")
    robust_member: str = "nominal"
    predicted_robust_margin: float = float("nan")
    ensemble_solves: int = 0   # member model solves this step
    ensemble_lost: tuple[str, ...] = ()  # members that lost their branch at q_now


class Steering:
    """The controller's computations for one period; keeps the model's warm start and mu_d."""

    def __init__(self, model: Model, config: SteeringConfig | None = None,
                 row_solver: RowSolver | None = None, ensemble: PlantEnsemble | None = None):
        self.model = model
        self.robot = model.robot
        self.config = config or SteeringConfig()
        self.law = LAWS[self.config.law]
        c, n = self.config, self.robot.n
        # the laws' metric: SI (the paper), or joint speeds in units of the speed limits
        self.gains = (c.gains if c.metric == "si" else replace(
            c.gains, joint_scale=(c.max_speed_beta_m_s,) * n + (c.max_speed_alpha_rad_s,) * n))
        self.rows: RowSolver | None = row_solver  # None: solved in this process
        # the limits commands are kept in: eq. 17 and the tip order, or what the model needs
        self._command_robot = self.robot if self.config.safe else model_only_limits(self.robot)
        self._sol: Solution | None = None
        self.mu_desired: np.ndarray | None = None
        self._timings = FloatRing(2000, len(TIMING_PARTS))  # latest steps' parts (ms)
        self._members: MemberModels | None = None
        self.set_ensemble(ensemble if ensemble is not None else
                          PlantEnsemble.from_uncertainty(n, self.config.uncertainty))

    def set_ensemble(self, ensemble: PlantEnsemble | None) -> None:
        """The plausible plants the robust margin is taken over, from now on.

        Parameters
        ----------
        ensemble : PlantEnsemble or None
            The members (log modulus multipliers of this robot's tubes); None leaves the
            nominal model's margin alone. A member keeps its warm start when the new
            ensemble has as many members (an estimate that moved).
        """
        if ensemble is None:
            self._members = None
            return
        if ensemble.n != self.robot.n:
            raise ValueError(f"the ensemble is for {ensemble.n} tubes, the robot has "
                             f"{self.robot.n}")
        old = self._members
        self._members = MemberModels(self.robot, ensemble)
        if old is not None:
            self._members.keep_guesses(old)

    @property
    def ensemble(self) -> PlantEnsemble | None:
        """The plausible plants of the robust margin (None: the nominal model's alone)."""
        return self._members.ensemble if self._members is not None else None

    # ------------------------------------------------------------------ pieces
    def nominal(self, q_now: np.ndarray) -> Solution:
        """Nominal model at q_now, warm-started from the previous step."""
        guess = self._sol.guess if self._sol is not None else None
        sol = self.model.solve(q_now, guess=guess)
        if not sol.converged:
            raise ControlStop(f"nominal model does not solve at q = {q_now.tolist()}: "
                              f"{sol.reason}")
        self._sol = sol
        return sol

    def prime(self, q0) -> bool:
        """Run one step at q0 towards q0's own tip and forget it, before the first real step:
        that step then starts warm (its solve is a Newton step from q0's equilibrium, not a
        continuation from the aligned configuration) with every compiled kernel loaded
        (docs/benchmarks.md, "Control"). The desired ellipsoid is still sized
        by the first real step. Returns False (and primes nothing) where that step would
        stop: the first real step then reports why."""
        q0 = np.asarray(q0, dtype=float)
        try:
            tip = self.nominal(q0).tip
            self.step(q0, tip, tip, np.zeros(3))
        except (ControlStop, ValueError):
            self._sol = None
            return False
        finally:
            self.mu_desired = None
            self._timings.clear()
        return True

    def kinematics(self, sol: Solution, with_gradient: bool) -> KinematicsAt:
        """J and C at the nominal solution, and the pairs the cost's gradient needs.

        Parameters
        ----------
        sol : Solution
            The nominal equilibrium at q.
        with_gradient : bool
            Also J and C at q +- dq_k d_k along the gradient's directions d_k
            (``SteeringConfig.gradient``: every joint, or the null space of J), via the row
            solver.

        Returns
        -------
        KinematicsAt
            J (3, 2n) m/m | m/rad, C (3, 3) m/N (world frame) and the directional pairs
            (None without ``with_gradient``).

        Raises
        ------
        ControlStop
            If a row of J or C does not solve.
        """
        cfg = self.config
        try:
            sens = None
            if cfg.kinematics == "analytic":  # J and C of the nominal solution itself
                sens = solution_sensitivities(self.model, sol)
                J, C = sens.J[0], sens.C[0]
            else:
                J, C, _ = jacobian_and_compliance(self.model, sol.q, sol.force, sol=sol,
                                                  method=cfg.kinematics, steps=cfg.steps,
                                                  rows=self.rows)
            if not with_gradient:
                return KinematicsAt(J, C, None)
            m = sol.q.shape[0]
            kw = {"method": cfg.kinematics, "steps": cfg.steps, "rows": self.rows,
                  "sens": sens}
            if cfg.gradient == "joints":  # central differences along every joint
                D = np.eye(m)
                dq = 0.5 * cfg.outer.joint(m // 2)
                qp = sol.q[None, :] + dq[:, None] * D
                qm = sol.q[None, :] - dq[:, None] * D
                Js, Cs = jacobians_at(self.model, sol, np.vstack([qp, qm]), **kw)
                return KinematicsAt(J, C, DirectionalPairs(Js[:m], Cs[:m], Js[m:], Cs[m:], qp,
                                                           qm, dq, D))
            # central differences along the null space of J (unit directions mixing m and
            # rad; docs/model.md §5)
            D = um.null_directions(J)
            k = D.shape[0]
            qp = sol.q[None, :] + NULL_SPACE_STEP * D
            qm = sol.q[None, :] - NULL_SPACE_STEP * D
            Js, Cs = jacobians_at(self.model, sol, np.vstack([qp, qm]), **kw)
            return KinematicsAt(J, C, DirectionalPairs(Js[:k], Cs[:k], Js[k:], Cs[k:], qp, qm,
                                                       np.full(k, NULL_SPACE_STEP), D))
        except KinematicsError as exc:
            raise ControlStop(str(exc)) from exc

    def _speed_limited(self, q_task: np.ndarray, q_null: np.ndarray
                       ) -> tuple[np.ndarray, list[LimitEvent]]:
        """q_task + s q_null with the largest s in [0, 1] within the joint speed limits; if the
        task part alone is too fast, it is scaled down as a whole (direction kept)."""
        n = q_task.shape[0] // 2
        cap = np.array([self.config.max_speed_beta_m_s] * n
                       + [self.config.max_speed_alpha_rad_s] * n)
        names = [f"beta_{i + 1}" for i in range(n)] + [f"alpha_{i + 1}" for i in range(n)]
        ratio = np.abs(q_task) / cap
        k = int(np.argmax(ratio))
        if ratio[k] > 1.0:
            unit = "m/s" if k < n else "rad/s"
            return q_task / ratio[k], [LimitEvent(
                LimitKind.SPEED,
                f"task command scaled by {1 / ratio[k]:.3g} and null-space motion dropped "
                f"({names[k]} asked {q_task[k]:.4g} {unit}, limit {cap[k]:g} {unit})",
                joint=names[k], requested=float(q_task[k]), applied=float(cap[k]))]
        full = q_task + q_null
        if np.all(np.abs(full) <= cap):
            return full, []
        s = 1.0
        for j in range(2 * n):
            if abs(full[j]) > cap[j] and q_null[j] != 0.0:
                bound = (np.sign(q_null[j]) * cap[j] - q_task[j]) / q_null[j]
                s = min(s, max(0.0, float(bound)))
        return q_task + s * q_null, [LimitEvent(
            LimitKind.SPEED, f"null-space motion scaled by {s:.3g}", requested=1.0, applied=s)]

    def _robust_now(self, sol: Solution, q_now: np.ndarray
                    ) -> tuple[list[MemberSolve], float, str, list[str]]:
        """Every member at q_now on its own branch, and the least margin over them and the
        nominal model: (member solves, robust margin, the member that set it, members that
        lost their branch here)."""
        if self._members is None:
            return [], float(sol.margin), "nominal", []
        solves, lost = self._members.follow(q_now)
        least, who = float(sol.margin), "nominal"
        for k, ms in enumerate(solves):
            if ms.solution is not None and ms.margin < least:
                least, who = ms.margin, self._members.ensemble.names[k]
        return solves, least, who, lost

    def _predict(self, q: np.ndarray, sol: Solution, members: list[MemberSolve],
                 order: list[int], floor: float) -> tuple[float, float, str]:
        """The nominal margin and the robust one at a candidate, each model warm from its
        solution at q_now: (nominal margin, robust margin, the member that set it). A model
        that refuses q, loses its branch or snaps gives -inf; the members are not solved once
        the margin is below ``floor`` (the candidate is rejected anyway)."""
        try:
            p = self.model.solve(q, guess=sol.guess)
        except ValueError:  # a configuration the model refuses is no candidate
            return -math.inf, -math.inf, "nominal"
        m = p.margin if p.converged and not p.snapped else -math.inf
        least, who = m, "nominal"
        if self._members is None or not m >= floor:
            return m, least, who
        for k in order:
            if members[k].solution is None:  # no branch at q_now either (reported)
                continue
            r = self._members.solve_at(k, q, members[k].solution.guess)
            if r.margin < least:
                least, who = r.margin, self._members.ensemble.names[k]
            if not least >= floor:
                break
        return m, least, who

    def _stability_filter(self, sol: Solution, q_set: np.ndarray, q_cmd: np.ndarray,
                          members: list[MemberSolve], robust: float
                          ) -> tuple[np.ndarray, float, float, str, list[LimitEvent]]:
        """The command, shortened or held so that the predicted margin stays at ``min_margin``
        or above (or does not fall, when it is already below): the least margin over the
        nominal model and the ensemble's members (``robust``: that margin at q_now; the
        nominal model's alone with no members). Every candidate lies between the set-point
        and the safe command, so it keeps eq. 17 and the tip order (their polytope is convex).
        Returns (command, predicted nominal margin, predicted robust margin, the member that
        set it, events)."""
        floor = min(self.config.min_margin, robust)
        order = sorted(range(len(members)), key=lambda k: members[k].margin)
        what = "the model predicts margin" if not members else "the least margin predicted"

        def safe(q: np.ndarray) -> np.ndarray:  # (convexity, checked: no round-off leaves)
            return enforce_limits(q, q_set, self._command_robot)[0]

        m, r, who = self._predict(q_cmd, sol, members, order, floor)
        if m >= floor and r >= floor:
            return q_cmd, m, r, who, []
        by = "" if not members else f" ({who})"
        q_slid = self._slide(sol, q_set, q_cmd, members, who) if members else None
        if q_slid is not None:
            for frac in (1.0, 0.5):
                q_try = safe(q_set + frac * (q_slid - q_set))
                m_try, r_try, who_try = self._predict(q_try, sol, members, order, floor)
                if m_try >= floor and r_try >= floor:
                    return q_try, m_try, r_try, who_try, [LimitEvent(
                        LimitKind.STABILITY, f"step slid along the fold of {who} (scaled "
                        f"{frac:g}): {what} {r:.3f}{by} for the full step (floor "
                        f"{floor:.3f})", requested=r, applied=r_try)]
        for frac in (0.5, 0.25, 0.125):
            q_try = safe(q_set + frac * (q_cmd - q_set))
            m_try, r_try, who_try = self._predict(q_try, sol, members, order, floor)
            if m_try >= floor and r_try >= floor:
                return q_try, m_try, r_try, who_try, [LimitEvent(
                    LimitKind.STABILITY, f"step shortened to {frac:g}: {what} {r:.3f}{by} for "
                    f"the full step (floor {floor:.3f})", requested=r, applied=r_try)]
        held = "the model's margin" if not members else "the least margin"
        return safe(q_set.copy()), float(sol.margin), robust, who, [LimitEvent(
            LimitKind.STABILITY, f"held: even 1/8 of the step drops {held} below "
            f"{floor:.3f} (full step {r:.3f}{by})", requested=r, applied=robust)]

    def _margin_gradient(self, sol: Solution, members: list[MemberSolve], who: str
                         ) -> np.ndarray | None:
        """d margin / d q (1/m | 1/rad) at q_now of the model that set the least margin (the
        nominal one or a member), by central differences warm from its solution at q_now;
        None where a neighbour does not solve."""
        n = self.robot.n
        h = np.array([SLIDE_STEP_M] * n + [SLIDE_STEP_RAD] * n)
        names = self._members.ensemble.names if self._members is not None else ()
        k = names.index(who) if who in names else None
        if k is not None and members[k].solution is None:
            return None
        g = np.zeros(2 * n)
        for j in range(2 * n):
            pair = []
            for sign in (1.0, -1.0):
                q = sol.q.copy()
                q[j] += sign * h[j]
                if k is not None:
                    r = self._members.solve_at(k, q, members[k].solution.guess).margin
                else:
                    try:
                        p = self.model.solve(q, guess=sol.guess)
                    except ValueError:
                        return None
                    r = p.margin if p.converged and not p.snapped else -math.inf
                if not math.isfinite(r):
                    return None
                pair.append(r)
            g[j] = (pair[0] - pair[1]) / (2 * h[j])
        return g

    def _slide(self, sol: Solution, q_set: np.ndarray, q_cmd: np.ndarray,
               members: list[MemberSolve], who: str) -> np.ndarray | None:
        """The step without its part that lowers the margin of ``who`` (the model that set the
        least margin at the command) to first order: projected, in the metric of the speed
        limits, onto the plane of that margin's level set, and scaled down if a joint would
        then move faster, as a share of its speed limit, than the step's fastest one. None
        when the step does not lower it to first order or the gradient cannot be formed."""
        g = self._margin_gradient(sol, members, who)
        if g is None:
            return None
        n = self.robot.n
        cap = np.array([self.config.max_speed_beta_m_s] * n
                       + [self.config.max_speed_alpha_rad_s] * n)
        gs, ds = g * cap, (q_cmd - q_set) / cap
        gd, gg = float(gs @ ds), float(gs @ gs)
        if gd >= 0.0 or gg == 0.0:
            return None
        slid = ds - (gd / gg) * gs
        # no joint faster than the step's fastest share of its speed limit
        top, top_slid = float(np.max(np.abs(ds))), float(np.max(np.abs(slid)))
        if top_slid > top > 0.0:
            slid *= top / top_slid
        return q_set + cap * slid

    def _desired(self, mu: np.ndarray) -> np.ndarray:
        if self.mu_desired is None:
            cfg = self.config
            s = cfg.mu_scale if cfg.mu_scale is not None else um.default_scale(mu)
            if cfg.force_direction is None:
                self.mu_desired = um.desired_isotropic(s)
            else:
                self.mu_desired = um.desired_force(np.asarray(cfg.force_direction), cfg.nu, s)
        return self.mu_desired

    # ------------------------------------------------------------------ the step
    def _checked_inputs(self, q_now, x_measured, xd, xd_dot, q_set, dt_s
                        ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """``step``'s inputs as float arrays: ``(q_now, q_set, dt, x_measured)``; ControlStop
        naming a non-finite input, a mismatched ``q_set`` or a period that is not > 0."""
        q_now = np.asarray(q_now, dtype=float)
        q_set = q_now if q_set is None else np.asarray(q_set, dtype=float)
        dt = self.config.period_s if dt_s is None else float(dt_s)
        if not dt > 0:
            raise ControlStop(f"dt_s must be > 0, got {dt_s}")
        if q_set.shape != q_now.shape:
            raise ControlStop(f"q_set has shape {q_set.shape}, q_now {q_now.shape}")
        for name, v in (("q_now", q_now), ("q_set", q_set), ("x_measured", x_measured),
                        ("xd", xd), ("xd_dot", xd_dot)):
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)):
                raise ControlStop(f"non-finite {name}: {a.tolist()}")
        return q_now, q_set, dt, np.asarray(x_measured, dtype=float)

    def step(self, q_now, x_measured, xd, xd_dot, q_set=None,
             dt_s: float | None = None) -> StepReport:
        """Joint command for the end of this period. Raises ControlStop (never commands
        motion) if a measurement is not finite or the model cannot be evaluated.

        ``q_now``: where the joints are (the model, J and C are evaluated there); ``q_set``:
        the set-point the axes are heading to, from which the command is integrated (default
        ``q_now``: axes that reach every command within the period); ``dt_s``: the time the
        command covers (default the period; more when the loop skipped ticks)."""
        t0 = time.perf_counter()
        q_now, q_set, dt, x = self._checked_inputs(q_now, x_measured, xd, xd_dot, q_set, dt_s)
        cfg = self.config
        try:
            sol = self.nominal(q_now)
        except ValueError as exc:  # q_now itself invalid (model's own check)
            raise ControlStop(f"invalid joint state: {exc}") from exc
        t1 = time.perf_counter()
        reshaping = cfg.law == "reshaping"
        kin = self.kinematics(sol, with_gradient=reshaping)
        J, C = kin.J, kin.C
        t2 = time.perf_counter()
        limits = (self.robot.translation_bounds if cfg.penalise_tip_order
                  else self.robot.limits)
        Jc = um.constrained_jacobian(J, q_now, limits, cfg.k_c)
        mu = um.ume(Jc, C, cfg.stiffness_n_per_m)
        if self.mu_desired is None and not np.all(np.linalg.eigvalsh(mu) > 0):
            raise ControlStop("the manipulability ellipsoid is singular at the start; "
                              "cannot size the desired ellipsoid")
        mu_d = self._desired(mu)
        # the penalty of eq. 15 zeroes columns at the joint limits and can make mu singular;
        # a floor of 1e-6 of mu's own mean eigenvalue keeps the log-det cost and its gradient
        # finite whatever the size of mu_d (docs/model.md §5), and moves with mu
        mu_r = mu + (MU_FLOOR * float(np.trace(mu)) / 3.0) * np.eye(3)
        try:
            grad = None
            if kin.pairs is None:
                cost = um.cost(mu_r, mu_d)
            else:
                p = kin.pairs
                dmu = um.ume_derivative(p.J_plus, p.C_plus, p.J_minus, p.C_minus, p.q_plus,
                                        p.q_minus, p.dq, limits, cfg.stiffness_n_per_m, cfg.k_c,
                                        directions=p.directions,
                                        check=False)  # built here from the model's rows
                tr = np.trace(dmu, axis1=1, axis2=2)
                dmu_r = dmu + (MU_FLOOR / 3.0) * tr[:, None, None] * np.eye(3)
                cost, g = um.cost_and_gradient(mu_r, mu_d, dmu_r)
                grad = p.directions.T @ g
        except ValueError as exc:
            raise ControlStop(f"manipulability cost undefined: {exc}") from exc
        t3 = time.perf_counter()
        xd_a, xd_dot_a = np.asarray(xd, float), np.asarray(xd_dot, float)
        if reshaping:  # task priority under the speed limits: the null-space part goes first
            q_dot, q_task = reshaping_with_task(J, x, xd_a, xd_dot_a, self.gains, grad)
        else:
            q_dot = q_task = self.law(J, x, xd_a, xd_dot_a, self.gains, grad)
        if cfg.safe:
            q_dot_safe, speed = self._speed_limited(q_task, q_dot - q_task)
        else:  # literal: the law's velocity as it is
            q_dot_safe, speed = q_dot, []
        q_cmd, clamped = enforce_limits(q_set + dt * q_dot_safe, q_set, self._command_robot)
        if cfg.safe and cfg.clearance_m > 0:  # the driver's band, kept by the law itself
            q_cmd, inside = clearance_limits(q_cmd, q_set, self.robot, cfg.clearance_m)
            clamped = [*clamped, *inside]
        t4 = time.perf_counter()
        stability: list[LimitEvent] = []
        predicted = predicted_robust = float("nan")
        solves0 = self._members.solves if self._members is not None else 0
        members, robust, member, lost = self._robust_now(sol, q_now)
        if cfg.safe and cfg.min_margin > 0:
            q_cmd, predicted, predicted_robust, _, stability = self._stability_filter(
                sol, q_set, q_cmd, members, robust)
        solves = self._members.solves - solves0 if self._members is not None else 0
        t5 = time.perf_counter()
        iso, iso_mm, iso_ume = um.isotropies(J, Jc, C)  # reported, not used: not timed
        timings = {"model": 1e3 * (t1 - t0), "kinematics": 1e3 * (t2 - t1),
                   "manipulability": 1e3 * (t3 - t2), "law": 1e3 * (t4 - t3),
                   "stability": 1e3 * (t5 - t4), "total": 1e3 * (t5 - t0)}
        self._timings.append(*(timings[name] for name in TIMING_PARTS))
        return StepReport(
            q_cmd=q_cmd, q_dot=q_dot, x_model=sol.tip.copy(),
            error_m=float(np.linalg.norm(np.asarray(xd, float) - x)), J=J, C=C, mu=mu,
            mu_desired=mu_d, cost=cost, isotropy=iso, isotropy_mm=iso_mm, isotropy_ume=iso_ume,
            margin=sol.margin,
            cost_grad=grad, clamped=clamped, speed_limited=speed, stability=stability,
            predicted_margin=predicted,
            timings_ms=timings, robust_margin=robust, robust_member=member,
            predicted_robust_margin=predicted_robust, ensemble_solves=solves,
            ensemble_lost=tuple(lost),
        )

    def timing_summary(self) -> str:
        """Median time (ms) of each part of the latest steps, for the log."""
        if not len(self._timings):
            return "no steps"
        med = np.median(self._timings.values(), axis=0)
        return ", ".join(f"{name} {m:.2f}" for name, m in zip(TIMING_PARTS, med, strict=True))
