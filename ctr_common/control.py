"""Closed-loop steering: the paper's three control laws, joint-limit enforcement, trajectories.

Paper section III-V, MODEL.md section 6. All positions are in m in the world frame, times in s,
joint vectors ``q = [beta_1..beta_n, alpha_1..alpha_n]`` in m and rad. A law maps the model's
Jacobian ``J`` (3 x 2n, world frame), the measured tip ``x`` and the desired tip ``xd``,
``xd_dot`` to a joint velocity ``q_dot`` (m/s, rad/s); the caller integrates it over the control
period and passes the result through :func:`enforce_limits` before sending it to the motors.

- ``"reshaping"`` (eqs. 7-8): ``q_dot = J+ (xd_dot + K (xd - x)) + (I - J+ J) q0_dot`` with
  ``q0_dot = -upsilon * d cost / d q`` (the manipulability cost of eq. 12);
- ``"jacobian"`` (eq. 6): the same without the null-space term;
- ``"dls"`` (eq. 16): ``q_dot = (J^T J + lambda^2 I)^-1 J^T (xd_dot + K (xd - x))``.

A law never returns a command computed from non-finite numbers: it raises :class:`ControlStop`
naming what was wrong, and the caller holds the robot.
"""

from __future__ import annotations

import itertools
import math
import numbers
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from ctr_common.robot import Robot

__all__ = [
    "LAWS",
    "TRAJECTORIES",
    "Circle",
    "ControlGains",
    "ControlLaw",
    "ControlStop",
    "Helix",
    "Line",
    "Sinusoid",
    "Step",
    "Trajectory",
    "dls_law",
    "enforce_limits",
    "get_law",
    "jacobian_law",
    "reshaping_law",
    "trajectory_from_dict",
]


class ControlStop(RuntimeError):  # noqa: N818 (a stop condition, not a bug)
    """The controller must not command the robot this tick; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# ------------------------------------------------------------------------------- gains
@dataclass(frozen=True, eq=False)
class ControlGains:
    """Gains of the control laws (paper: ``K = 5 I``, ``upsilon = 0.05``, ``lambda = 0.5``).

    ``K``: proportional gain (1/s), a scalar (meaning ``K I``) or a symmetric positive definite
    3x3 matrix; stored as a read-only 3x3 array. ``upsilon``: step of the null-space gradient
    descent of eq. 8 (>= 0; units of q^2 per unit cost per s). ``dls_lambda``: damping factor of
    eq. 16 (>= 0, units of J: m per unit joint; 0 gives the pseudo-inverse).
    """

    K: float | np.ndarray = 5.0
    upsilon: float = 0.05
    dls_lambda: float = 0.5

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.ndim == 0:
            K = float(K) * np.eye(3)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite scalar or 3x3 matrix (1/s), got {self.K!r}")
        if not np.allclose(K, K.T, rtol=1e-12, atol=0.0):
            raise ValueError(f"K must be symmetric, got {K.tolist()}")
        if np.min(np.linalg.eigvalsh(K)) <= 0.0:
            raise ValueError(f"K must be positive definite, eigenvalues {np.linalg.eigvalsh(K)}")
        K = K.copy()
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        for name in ("upsilon", "dls_lambda"):
            v = getattr(self, name)
            bad = isinstance(v, bool) or not isinstance(v, numbers.Real)
            if bad or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, name, float(v))

    def __repr__(self) -> str:
        return (f"ControlGains(K={self.K.tolist()}, upsilon={self.upsilon}, "
                f"dls_lambda={self.dls_lambda})")


# ------------------------------------------------------------------------------- laws
class ControlLaw(Protocol):
    """``law(J, x, xd, xd_dot, gains, cost_grad=None) -> q_dot`` (m/s and rad/s, shape (2n,))."""

    def __call__(
        self,
        J: np.ndarray,
        x: np.ndarray,
        xd: np.ndarray,
        xd_dot: np.ndarray,
        gains: ControlGains,
        cost_grad: np.ndarray | None = None,
    ) -> np.ndarray: ...


def _finite(name: str, a: Any, shape: tuple[int, ...], what: str = "") -> np.ndarray:
    """``a`` as a float array of ``shape``; ControlStop naming the entry if it is not finite."""
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a numeric array: {a!r}") from exc
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        label = f"{name} ({what})" if what else name
        raise ControlStop(f"non-finite {label}: {name}[{', '.join(map(str, idx))}] = {arr[idx]}")
    return arr


def _task_velocity(
    J: Any, x: Any, xd: Any, xd_dot: Any, gains: ControlGains, cost_grad: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Checked J, the commanded tip velocity ``xd_dot + K (xd - x)`` (m/s, world frame) and the
    checked cost gradient (None if not given; checked even by the laws that do not use it)."""
    J_arr = np.asarray(J, dtype=float)
    if J_arr.ndim != 2 or J_arr.shape[0] != 3 or J_arr.shape[1] == 0:
        raise ValueError(f"J must be 3 x 2n, got shape {J_arr.shape}")
    J_arr = _finite("J", J_arr, J_arr.shape, "model Jacobian")
    x = _finite("x", x, (3,), "measured tip")
    xd = _finite("xd", xd, (3,), "desired tip")
    xd_dot = _finite("xd_dot", xd_dot, (3,), "desired tip velocity")
    grad = None
    if cost_grad is not None:
        grad = _finite("cost_grad", cost_grad, (J_arr.shape[1],), "manipulability cost gradient")
    return J_arr, xd_dot + gains.K @ (xd - x), grad


def _checked_command(q_dot: np.ndarray, law: str) -> np.ndarray:
    if not np.all(np.isfinite(q_dot)):
        raise ControlStop(f"{law} law produced a non-finite q_dot {q_dot.tolist()} (singular J?)")
    return q_dot


def jacobian_law(
    J: np.ndarray,
    x: np.ndarray,
    xd: np.ndarray,
    xd_dot: np.ndarray,
    gains: ControlGains,
    cost_grad: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 6: ``q_dot = J+ (xd_dot + K (xd - x))``; ``cost_grad`` is unused (only checked)."""
    J, v, _ = _task_velocity(J, x, xd, xd_dot, gains, cost_grad)
    return _checked_command(np.linalg.pinv(J) @ v, "jacobian")


def reshaping_law(
    J: np.ndarray,
    x: np.ndarray,
    xd: np.ndarray,
    xd_dot: np.ndarray,
    gains: ControlGains,
    cost_grad: np.ndarray | None = None,
) -> np.ndarray:
    """Eqs. 7-8: ``q_dot = J+ v + (I - J+ J) q0_dot``, ``q0_dot = -upsilon * cost_grad``.

    ``v = xd_dot + K (xd - x)``; ``cost_grad`` (shape (2n,), 1/m and 1/rad) is the gradient of
    the manipulability cost (``manipulability.cost_gradient``) and is required. The null-space
    term is evaluated as ``q0_dot - J+ (J q0_dot)``: it does not move the tip to first order.
    """
    J, v, grad = _task_velocity(J, x, xd, xd_dot, gains, cost_grad)
    if grad is None:
        raise ControlStop("reshaping law needs cost_grad (d cost / d q), got None")
    J_pinv = np.linalg.pinv(J)
    q0_dot = -gains.upsilon * grad
    return _checked_command(J_pinv @ v + (q0_dot - J_pinv @ (J @ q0_dot)), "reshaping")


def dls_law(
    J: np.ndarray,
    x: np.ndarray,
    xd: np.ndarray,
    xd_dot: np.ndarray,
    gains: ControlGains,
    cost_grad: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 16: ``q_dot = (J^T J + lambda^2 I)^-1 J^T v``; ``cost_grad`` is unused (only checked).

    Evaluated in the equivalent 3x3 form ``J^T (J J^T + lambda^2 I)^-1 v``; at ``lambda = 0``
    it is the pseudo-inverse law (the limit lambda -> 0 for any J).
    """
    J, v, _ = _task_velocity(J, x, xd, xd_dot, gains, cost_grad)
    lam2 = gains.dls_lambda**2
    if lam2 == 0.0:
        return _checked_command(np.linalg.pinv(J) @ v, "dls")
    return _checked_command(J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(3), v), "dls")


#: The control laws by name (the ``law`` field of a controller configuration).
LAWS: Mapping[str, ControlLaw] = MappingProxyType(
    {"reshaping": reshaping_law, "jacobian": jacobian_law, "dls": dls_law}
)


def get_law(name: str) -> ControlLaw:
    """The law registered as ``name``; ValueError listing the choices otherwise."""
    try:
        return LAWS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown control law {name!r}; choices: {', '.join(LAWS)}"
        ) from None


# ------------------------------------------------------------------------------- joint limits
# Inward margin (m) of the polytope a violating command is projected onto, so that round-off
# never leaves the result outside the true limits; 1 pm is far below any motor's resolution.
_LIMIT_MARGIN_M = 1e-12


def _beta_constraints(robot: Robot, margin: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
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


def _satisfies_limits(beta: np.ndarray, robot: Robot) -> bool:
    """Exact check of eq. 17 (``robot.limits.bounds``) and of the tip order."""
    lo, hi = robot.limits.bounds(beta)
    tips = beta + robot.lengths
    return bool(np.all(lo <= beta) and np.all(beta <= hi) and np.all(tips[:-1] >= tips[1:]))


def _project_polytope(c: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Exact Euclidean projection of ``c`` onto ``{A x <= b}`` (small dimension).

    The projection is the projection onto the affine face of some linearly independent set of
    active constraints (at most ``dim`` of them); enumerate those sets and keep the nearest
    feasible candidate (every candidate is a feasible point no nearer than the projection, so
    the nearest is the projection). ``None`` if none is feasible (empty polytope).
    """
    dim = c.size
    tol = 1e-14
    best, best_d2 = None, math.inf
    for k in range(dim + 1):
        for S in itertools.combinations(range(A.shape[0]), k):
            if k == 0:
                x = c
            else:
                As, bs = A[list(S)], b[list(S)]
                try:
                    x = c - As.T @ np.linalg.solve(As @ As.T, As @ c - bs)
                except np.linalg.LinAlgError:
                    continue  # dependent rows; an independent subset gives the same face
            if np.all(A @ x <= b + tol):
                d2 = float(np.sum((x - c) ** 2))
                if d2 < best_d2:
                    best, best_d2 = x, d2
    return best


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
) -> tuple[np.ndarray, list[str]]:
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

    Returns ``(q_safe, reasons)``, one human-readable reason per changed joint naming the
    requested and clamped value and the active constraint. Raises ControlStop if ``q_cmd`` or
    ``q_now`` is not finite, ValueError if the robot's limits admit no configuration at all.
    """
    n = robot.n
    q_cmd = _finite("q_cmd", q_cmd, (2 * n,), "commanded joints").copy()
    q_now = _finite("q_now", q_now, (2 * n,), "measured joints")
    reasons: list[str] = []
    if not _satisfies_limits(q_now[:n], robot):
        reasons.append(
            f"q_now beta = {np.array2string(q_now[:n], precision=6)} m violates the joint "
            "limits (eq. 17 / tip order); the command is made safe regardless"
        )
    requested = q_cmd[:n].copy()
    if _satisfies_limits(requested, robot):
        return q_cmd, reasons

    lim = robot.limits
    idx = np.arange(n)
    box_lo = -lim.beta_min_m + idx * lim.eps_m
    box_hi = -(n - 1 - idx) * lim.eps_m
    beta = np.clip(requested, box_lo, box_hi)
    if not _satisfies_limits(beta, robot):
        A, b, _ = _beta_constraints(robot, _LIMIT_MARGIN_M)
        projected = _project_polytope(beta, A, b)
        if projected is None:
            raise ValueError(
                f"robot {robot.name!r}: the joint limits (beta_min {lim.beta_min_m} m, eps "
                f"{lim.eps_m} m) and tube lengths admit no configuration"
            )
        beta = projected
        if not _satisfies_limits(beta, robot):
            beta = _sequential_clamp(beta, robot, _LIMIT_MARGIN_M)
    if not _satisfies_limits(beta, robot):
        raise ControlStop(f"internal error: no safe configuration found for beta {requested}")

    A0, b0, labels = _beta_constraints(robot, 0.0)
    active = np.abs(A0 @ beta - b0) <= 1e-9
    for i in range(n):
        if beta[i] != requested[i]:
            why = [lab for lab, row, act in zip(labels, A0, active, strict=True)
                   if act and row[i] != 0.0]
            reasons.append(
                f"beta_{i + 1} requested {requested[i]:.6g} m, clamped to {beta[i]:.6g} m"
                + (f" ({'; '.join(why)})" if why else "")
            )
    q_cmd[:n] = beta
    return q_cmd, reasons


# ------------------------------------------------------------------------------- trajectories
class Trajectory:
    """A desired tip trajectory: ``at(t) -> (x (3,) m, x_dot (3,) m/s)``, world frame, t in s."""

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    # helpers for the dataclass subclasses
    def _vec(self, name: str, nonzero: bool = False) -> np.ndarray:
        v = np.asarray(getattr(self, name), dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{type(self).__name__}: {name} must be a finite 3-vector (m), "
                             f"got {getattr(self, name)!r}")
        if nonzero and not np.any(v):
            raise ValueError(f"{type(self).__name__}: {name} must be non-zero")
        v = v.copy()
        v.setflags(write=False)
        object.__setattr__(self, name, v)
        return v

    def _num(self, name: str, positive: bool = False, nonnegative: bool = False) -> float:
        v = getattr(self, name)
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise ValueError(f"{type(self).__name__}: {name} must be a finite number, got {v!r}")
        if positive and v <= 0:
            raise ValueError(f"{type(self).__name__}: {name} must be > 0, got {v!r}")
        if nonnegative and v < 0:
            raise ValueError(f"{type(self).__name__}: {name} must be >= 0, got {v!r}")
        object.__setattr__(self, name, float(v))
        return float(v)


def _time(t: float) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"trajectory time must be finite, got {t}")
    return t


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right-handed orthonormal ``(u, v, n)`` with n along ``normal``.

    ``u`` is the world axis least aligned with n (lowest index on ties), made perpendicular to
    n; ``v = n x u``.
    """
    n = normal / np.linalg.norm(normal)
    e = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = e - (e @ n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u), n


@dataclass(frozen=True, eq=False)
class Circle(Trajectory):
    """``x = center + radius (cos(w t + phase) u + sin(w t + phase) v)``, ``w = 2 pi / period_s``.

    ``center`` (m), ``radius`` (m, > 0), ``normal`` (plane normal, any length; the motion is
    counter-clockwise about it), ``period_s`` (s, > 0), ``phase`` (rad). ``(u, v, normal)`` is
    the right-handed basis of ``_plane_basis``: with normal = z, u = x and v = y.
    """

    center: np.ndarray
    radius: float
    normal: np.ndarray
    period_s: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        self._vec("center")
        self._vec("normal", nonzero=True)
        self._num("radius", positive=True)
        self._num("period_s", positive=True)
        self._num("phase")
        u, v, _ = _plane_basis(self.normal)
        object.__setattr__(self, "_uv", (u, v))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        w = 2.0 * math.pi / self.period_s
        th = w * _time(t) + self.phase
        u, v = self._uv
        x = self.center + self.radius * (math.cos(th) * u + math.sin(th) * v)
        x_dot = self.radius * w * (-math.sin(th) * u + math.cos(th) * v)
        return x, x_dot


@dataclass(frozen=True, eq=False)
class Helix(Circle):
    """A :class:`Circle` advancing along its normal by ``pitch`` (m) per turn.

    ``x = circle(t) + pitch * (t / period_s) * n_hat``; ``pitch`` may be negative (descending).
    """

    pitch: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()  # checks and stores the circle's fields
        self._num("pitch")
        object.__setattr__(self, "_axis", _plane_basis(self.normal)[2])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        x, x_dot = super().at(t)
        rate = self.pitch / self.period_s
        return x + rate * t * self._axis, x_dot + rate * self._axis


@dataclass(frozen=True, eq=False)
class Line(Trajectory):
    """Constant-velocity straight line from ``start`` to ``end`` (m) in ``duration_s`` (s).

    Holds ``start`` for ``t < 0`` and ``end`` for ``t >= duration_s`` (velocity zero there).
    """

    start: np.ndarray
    end: np.ndarray
    duration_s: float

    def __post_init__(self) -> None:
        self._vec("start")
        self._vec("end")
        self._num("duration_s", positive=True)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        vel = (self.end - self.start) / self.duration_s
        if t < 0.0:
            return self.start.copy(), np.zeros(3)
        if t >= self.duration_s:
            return self.end.copy(), np.zeros(3)
        return self.start + vel * t, vel


@dataclass(frozen=True, eq=False)
class Sinusoid(Trajectory):
    """``x = center + velocity t + amplitude sin(2 pi t / period_s + phase)``.

    ``center`` (m), ``amplitude`` (m, a 3-vector: direction and size of the oscillation),
    ``period_s`` (s, > 0), ``phase`` (rad), ``velocity`` (m/s, drift, default zero): with a drift
    perpendicular to the amplitude this is a planar sine wave.
    """

    center: np.ndarray
    amplitude: np.ndarray
    period_s: float
    phase: float = 0.0
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self._vec("center")
        self._vec("amplitude")
        self._vec("velocity")
        self._num("period_s", positive=True)
        self._num("phase")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = _time(t)
        w = 2.0 * math.pi / self.period_s
        th = w * t + self.phase
        x = self.center + self.velocity * t + self.amplitude * math.sin(th)
        return x, self.velocity + self.amplitude * (w * math.cos(th))


@dataclass(frozen=True, eq=False)
class Step(Trajectory):
    """``start`` (m) before ``t_step`` (s), ``target`` (m) from then on; velocity zero.

    The velocity is the derivative almost everywhere (the jump itself is left to the
    proportional term of the law).
    """

    start: np.ndarray
    target: np.ndarray
    t_step: float = 0.0

    def __post_init__(self) -> None:
        self._vec("start")
        self._vec("target")
        self._num("t_step")

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        x = self.target if _time(t) >= self.t_step else self.start
        return x.copy(), np.zeros(3)


#: Trajectory classes by the ``type`` key of a scenario entry.
TRAJECTORIES: Mapping[str, type[Trajectory]] = MappingProxyType(
    {"circle": Circle, "line": Line, "sinusoid": Sinusoid, "helix": Helix, "step": Step}
)


def trajectory_from_dict(d: Mapping[str, Any]) -> Trajectory:
    """Build a trajectory from ``{"type": <name>, <field>: <value>, ...}``.

    The fields are the constructor arguments of the class in :data:`TRAJECTORIES` (vectors as
    lists of 3 numbers, m; times in s; angles in rad). Errors list the valid types or keys.
    """
    if not isinstance(d, Mapping):
        raise ValueError(f"a trajectory must be a table with a 'type' key, got {d!r}")
    kind = d.get("type")
    if kind not in TRAJECTORIES:
        raise ValueError(
            f"unknown trajectory type {kind!r}; valid types: {', '.join(TRAJECTORIES)}"
        )
    cls = TRAJECTORIES[kind]
    flds = [f for f in fields(cls) if f.init]
    valid = [f.name for f in flds]
    required = [f.name for f in flds if f.default is MISSING and f.default_factory is MISSING]
    given = {k: v for k, v in d.items() if k != "type"}
    unknown = sorted(set(given) - set(valid))
    if unknown:
        raise ValueError(
            f"trajectory {kind!r}: unknown key(s) {unknown}; valid keys: {', '.join(valid)}"
        )
    missing = [k for k in required if k not in given]
    if missing:
        raise ValueError(
            f"trajectory {kind!r}: missing key(s) {missing}; required: {', '.join(required)}"
        )
    try:
        return cls(**given)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"trajectory {kind!r}: {exc}") from exc

