"""Joint limits made safe: every command that leaves the controller or reaches the motors
passes :func:`enforce_limits` (eq. 17 and the tip order; docs/model.md §2).

The limit *check* itself is :meth:`ctr_common.model.robot.Robot.within_limits`, one
definition shared by the controller, the driver and the serial backend.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from ctr_common.control.laws import ControlStop, finite_array
from ctr_common.model.robot import JointLimits, Robot

__all__ = ["LimitEvent", "LimitKind", "beta_constraints", "clearance_limits", "enforce_limits",
           "eq17_violation_m", "model_only_limits"]

class LimitKind(StrEnum):
    """Why a command was changed on its way to the motors."""

    JOINT_LIMIT = "joint_limit"      # a translation clamped to eq. 17 / the tip order
    MEASURED_OUTSIDE = "measured_outside"  # the measured joints themselves violate the limits
    SPEED = "speed"                  # the joint velocity scaled to the speed limits
    STABILITY = "stability"          # the step shortened or held: the model's margin too low
    REFUSED = "refused"              # the command was refused whole (not finite, wrong size)


@dataclass(frozen=True)
class LimitEvent:
    """One limit applied to one command: its kind, the joint (``beta_2``; "" for the whole
    command), the value asked for and the value applied (m, rad, or the speed scale factor;
    NaN where it does not apply), and a sentence for a person."""

    kind: LimitKind
    message: str
    joint: str = ""
    requested: float = math.nan
    applied: float = math.nan

    def __str__(self) -> str:
        return self.message


# ------------------------------------------------------------------------------- joint limits
# Inward margin (m) of the polytope a violating command is projected onto, so that round-off
# never leaves the result outside the true limits; 1 pm is far below any motor's resolution.
_LIMIT_MARGIN_M = 1e-12


def beta_constraints(robot: Robot, margin: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Rows ``A beta <= b`` of eq. 17 plus tip order, shrunk inwards by ``margin`` (m)."""
    n, lim, L = robot.n, robot.limits, robot.lengths
    rows: list[np.ndarray] = []
    b: list[float] = []
    labels: list[str] = []

    def add(coeffs: dict[int, float], rhs: float, label: str) -> None:
        row = np.zeros(n)
        for j, c in coeffs.items():
            row[j] = c
        rows.append(row)
        b.append(rhs - margin)
        labels.append(label)

    add({0: -1.0}, lim.beta_min_m, "beta_1 >= -beta_min")
    for i in range(n - 1):
        add({i: 1.0, i + 1: -1.0}, -lim.eps_m, f"beta_{i + 2} >= beta_{i + 1} + eps")
        add({i: -1.0, i + 1: 1.0}, float(L[i] - L[i + 1]),
            f"tip order beta_{i + 1} + L_{i + 1} >= beta_{i + 2} + L_{i + 2}")
    add({n - 1: 1.0}, 0.0, f"beta_{n} <= 0 (entry point)")
    return np.array(rows), np.array(b), labels


def _faces(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The affine projections of every linearly independent set S of rows of ``A`` (at most
    ``dim`` rows, the empty set included): ``x_S = M_S c + P_S b`` is the projection of ``c``
    onto ``{A_S x = b_S}``, with ``P_S`` zero outside the columns S. Returns M (K, dim, dim)
    and P (K, dim, rows). They depend on ``A`` only, which is fixed per robot: kept in
    ``_FACES`` by its bytes."""
    key = (A.shape, A.tobytes())
    hit = _FACES.get(key)
    if hit is not None:
        return hit
    rows, dim = A.shape
    Ms, Ps = [], []
    for k in range(dim + 1):
        for S in itertools.combinations(range(rows), k):
            P = np.zeros((dim, rows))
            if k == 0:
                M = np.eye(dim)
            else:
                As = A[list(S)]
                try:
                    Ps_ = As.T @ np.linalg.inv(As @ As.T)
                except np.linalg.LinAlgError:
                    continue  # dependent rows; an independent subset gives the same face
                M = np.eye(dim) - Ps_ @ As
                P[:, list(S)] = Ps_
            Ms.append(M)
            Ps.append(P)
    out = (np.array(Ms), np.array(Ps))
    _FACES[key] = out
    return out


_FACES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _project_polytope(c: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Exact Euclidean projection of ``c`` onto ``{A x <= b}`` (small dimension).

    The projection is the projection onto the affine face of some linearly independent set of
    active constraints (at most ``dim`` of them); project onto all those faces at once
    (:func:`_faces`) and keep the nearest feasible candidate (every candidate is a feasible
    point no nearer than the projection, so the nearest is the projection). ``None`` if none
    is feasible (empty polytope). All faces are solved together rather than one at a time,
    for speed (docs/benchmarks.md, "Control").
    """
    tol = 1e-14
    M, P = _faces(A)
    # a row bounded by +inf is never active: no face through it (and 0 * inf would be NaN)
    finite = np.isfinite(b)
    X = M @ c + P @ np.where(finite, b, 0.0)  # (K, dim): every face's projection of c
    feasible = (np.all(X @ A.T - b <= tol, axis=1)
                & ~np.any(P[:, :, ~finite] != 0.0, axis=(1, 2)))
    if not feasible.any():
        return None
    d2 = np.sum((X - c) ** 2, axis=1)
    d2[~feasible] = math.inf
    return X[int(np.argmin(d2))].copy()


def _sequential_clamp(c: np.ndarray, robot: Robot, margin: float) -> np.ndarray:
    """Fallback: clamp tube 1 outwards, each into the interval that keeps the rest feasible."""
    n, lim, L = robot.n, robot.limits, robot.lengths
    gap = lim.eps_m + margin
    beta = np.empty(n)
    for i in range(n):
        room = -(n - 1 - i) * gap - margin  # the outer tubes still need their gaps before 0
        if i == 0:
            lo, hi = -lim.beta_min_m + margin, room
        else:
            lo, hi = beta[i - 1] + gap, min(room, beta[i - 1] + (L[i - 1] - L[i]) - margin)
        beta[i] = min(max(c[i], lo), hi)
    return beta


def enforce_limits(
    q_cmd: np.ndarray, q_now: np.ndarray, robot: Robot
) -> tuple[np.ndarray, list[LimitEvent]]:
    """A commanded configuration made safe: eq. 17 and tip order hold, rotations untouched.

    ``q_cmd``, ``q_now``: ``[beta (m), alpha (rad)]``, shape (2n,). A command that already
    satisfies ``robot.limits.bounds`` (eq. 17) and the tip order
    ``beta_1 + L_1 >= beta_2 + L_2 >= ...`` is returned unchanged with no reasons. Otherwise the
    betas are (1) clamped to each joint's absolute range implied by eq. 17,
    ``[-beta_min + (i-1) eps, -(n-i) eps]``, which bounds the numbers whatever the input, and
    (2) projected exactly (Euclidean, all constraints at once, so the order of the tubes does
    not matter) onto the feasible polytope shrunk inwards by 1e-12 m so round-off cannot leave it.
    The result is then verified against the exact limits (a sequential clamp from tube 1
    outwards is the fallback); it always satisfies them. ``q_now`` (the measured joints) does
    not enter the result; if it violates the limits, that is reported as a reason as well.

    Returns ``(q_safe, events)``, one :class:`LimitEvent` per changed joint (kind
    ``JOINT_LIMIT``, with the requested and clamped value and the active constraint in its
    message), and one ``MEASURED_OUTSIDE`` if ``q_now`` violates the limits. Raises
    ControlStop if ``q_cmd`` or ``q_now`` is not finite, ValueError if the robot's limits
    admit no configuration at all.
    """
    n = robot.n
    q_cmd = finite_array("q_cmd", q_cmd, (2 * n,), "commanded joints").copy()
    q_now = finite_array("q_now", q_now, (2 * n,), "measured joints")
    reasons: list[LimitEvent] = []
    if not robot.within_limits(q_now[:n]):
        reasons.append(LimitEvent(
            LimitKind.MEASURED_OUTSIDE,
            f"q_now beta = {np.array2string(q_now[:n], precision=6)} m violates the joint "
            "limits (eq. 17 / tip order); the command is made safe regardless"))
    requested = q_cmd[:n].copy()
    if robot.within_limits(requested):
        return q_cmd, reasons

    lim = robot.limits
    idx = np.arange(n)
    box_lo = -lim.beta_min_m + idx * lim.eps_m
    box_hi = -(n - 1 - idx) * lim.eps_m
    beta = np.clip(requested, box_lo, box_hi)
    if not robot.within_limits(beta):
        A, b, _ = beta_constraints(robot, _LIMIT_MARGIN_M)
        projected = _project_polytope(beta, A, b)
        if projected is None:
            raise ValueError(
                f"robot {robot.name!r}: the joint limits (beta_min {lim.beta_min_m} m, eps "
                f"{lim.eps_m} m) and tube lengths admit no configuration"
            )
        beta = projected
        if not robot.within_limits(beta):
            beta = _sequential_clamp(beta, robot, _LIMIT_MARGIN_M)
    if not robot.within_limits(beta):
        raise ControlStop(f"internal error: no safe configuration found for beta {requested}")

    A0, b0, labels = beta_constraints(robot, 0.0)
    active = np.abs(A0 @ beta - b0) <= 1e-9
    for i in range(n):
        if beta[i] != requested[i]:
            why = [lab for lab, row, act in zip(labels, A0, active, strict=True)
                   if act and row[i] != 0.0]
            reasons.append(LimitEvent(
                LimitKind.JOINT_LIMIT,
                f"beta_{i + 1} requested {requested[i]:.6g} m, clamped to {beta[i]:.6g} m"
                + (f" ({'; '.join(why)})" if why else ""),
                joint=f"beta_{i + 1}", requested=float(requested[i]), applied=float(beta[i]))
            )
    q_cmd[:n] = beta
    return q_cmd, reasons


#: round-off allowed on the clearance bounds, and the inward margin of a projection onto them
#: (m): far below any encoder's resolution; the true limits are always checked exactly
_ROUND_OFF_M = 1e-12


def clearance_limits(q_cmd: np.ndarray, q_now: np.ndarray, robot: Robot, clearance_m: float
                     ) -> tuple[np.ndarray, list[LimitEvent]]:
    """``q_cmd`` with its translations kept ``clearance_m`` (m) inside eq. 17 and the tip
    order, never deeper into that band than ``q_now`` (the current set-point, which must
    satisfy the limits) already is; rotations untouched (m, rad; shape (2n,), both finite).

    Each constraint ``a . beta <= b`` of eq. 17 and the tip order is replaced by
    ``a . beta <= max(b - clearance_m, a . beta_now)``. A command that satisfies them (and the
    exact limits) is returned unchanged; otherwise its translations are projected exactly onto
    them (Euclidean, all constraints at once; 1e-12 m inwards so that round-off cannot leave
    them) and verified; should that ever fail, the translations stay at ``q_now``'s, which
    satisfy every bound by construction. Returns ``(q_safe, events)``, one ``JOINT_LIMIT``
    event per changed translation.
    """
    n = robot.n
    beta_now = q_now[:n]
    requested = q_cmd[:n]
    A, b, labels = beta_constraints(robot, 0.0)
    bound = np.maximum(b - clearance_m, A @ beta_now)

    def allowed(beta: np.ndarray) -> bool:
        return bool(robot.within_limits(beta)) and bool(np.all(A @ beta <= bound + _ROUND_OFF_M))

    if allowed(requested):
        return q_cmd, []
    beta = _project_polytope(requested, A, bound - _ROUND_OFF_M)
    if beta is None or not allowed(beta):
        beta = beta_now.copy()
    active = np.abs(A @ beta - bound) <= 1e-9
    deeper = bound > b - clearance_m   # rows where the set-point itself is inside the band
    events = []
    for i in range(n):
        if beta[i] != requested[i]:
            why = [f"{lab} with {1e3 * clearance_m:g} mm clearance"
                   + (" (kept at the set-point's depth in it)" if deep else "")
                   for lab, row, act, deep in zip(labels, A, active, deeper, strict=True)
                   if act and row[i] != 0.0]
            events.append(LimitEvent(
                LimitKind.JOINT_LIMIT,
                f"beta_{i + 1} requested {requested[i]:.6g} m, clamped to {beta[i]:.6g} m"
                + (f" ({'; '.join(why)})" if why else ""),
                joint=f"beta_{i + 1}", requested=float(requested[i]), applied=float(beta[i])))
    q_safe = q_cmd.copy()
    q_safe[:n] = beta
    return q_safe, events


#: the least length of tube 1 a command must leave outside (m): the model needs a tip
_MIN_EXPOSED_M = 1e-3


def model_only_limits(robot: Robot) -> Robot:
    """The robot with only the limits the model itself needs to be defined: the bases in order
    (no gap, ``eps = 0``), ``beta_n <= 0``, tube 1's tip at least 1 mm out, and (always) the
    tip order. What the paper's laws get when they run literally, without eq. 17."""
    return replace(robot, limits=JointLimits(
        beta_min_m=robot.tubes[0].length_m - _MIN_EXPOSED_M, eps_m=0.0))


def eq17_violation_m(robot: Robot, beta: np.ndarray) -> float:
    """How far (m) the translations ``beta`` are outside the limits of eq. 17: the largest
    amount by which a base passes its bound (``robot.limits.bounds``); 0 inside."""
    beta = np.asarray(beta, dtype=float)
    lo, hi = robot.limits.bounds(beta)
    return float(max(0.0, np.max(lo - beta), np.max(beta - hi)))
