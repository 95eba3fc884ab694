"""The paper's three control laws and their gains (docs/model.md §6).

All positions are in m in the world frame, times in s, joint vectors
``q = [beta_1..beta_n, alpha_1..alpha_n]`` in m and rad. A law maps the model's Jacobian ``J``
(3 x 2n, world frame), the measured tip ``x`` and the desired tip ``xd``, ``xd_dot`` to a joint
velocity ``q_dot`` (m/s, rad/s); the caller integrates it over the control period and makes
the result safe (:func:`ctr_common.control.limits.enforce_limits`) before it is sent.

- ``"reshaping"`` (eqs. 7-8): ``q_dot = J+ (xd_dot + K (xd - x)) + (I - J+ J) q0_dot`` with
  ``q0_dot = -upsilon * d cost / d q`` (the manipulability cost of eq. 12);
- ``"jacobian"`` (eq. 6): the same without the null-space term;
- ``"dls"`` (eq. 16): ``q_dot = (J^T J + lambda^2 I)^-1 J^T (xd_dot + K (xd - x))``.

A law never returns a command computed from non-finite numbers: it raises :class:`ControlStop`
naming what was wrong, and the caller holds the robot.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from ctr_common.runtime.settings import LAW_CHOICES, ControllerConfig, mirror

__all__ = [
    "LAWS",
    "ControlGains",
    "ControlLaw",
    "ControlStop",
    "dls_law",
    "finite_array",
    "get_law",
    "jacobian_law",
    "reshaping_law",
    "reshaping_with_task",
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
    3x3 matrix; stored as a read-only 3x3 array.

    ``joint_scale``: the metric the laws' norms use. None (the paper): SI, 1 m counts as 1 rad;
    then ``upsilon`` is the step of the null-space gradient descent of eq. 8 (>= 0; units of
    q^2 per unit cost per s) and ``dls_lambda`` the damping of eq. 16 (>= 0, units of J: m per
    unit joint; 0 gives the pseudo-inverse). Given (2n values, each joint's speed limit, m/s
    and rad/s: ``D``), the laws work on joint speeds in units of those limits, ``s_dot =
    D^-1 q_dot``, with ``J_s = J D`` (m/s of tip per unit of s_dot) and the cost gradient
    ``g_s = D grad`` (1/s), and every gain is dimensionless (docs/model.md §6.2):
    ``upsilon`` is the largest share of any joint's speed limit the null-space motion takes
    (``|s_dot_null| <= upsilon``; it fades out as ``upsilon g / k`` once the projected gradient
    is below ``k``, the mean eigenvalue of K), and ``dls_lambda`` is the damping relative to the
    largest singular value of ``J_s``.
    """

    K: float | np.ndarray = mirror(ControllerConfig, "K")  # noqa: RUF009 (a field())
    upsilon: float = mirror(ControllerConfig, "upsilon")
    dls_lambda: float = mirror(ControllerConfig, "dls_lambda")
    joint_scale: tuple[float, ...] | None = None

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
        if self.joint_scale is not None:
            d = np.asarray(self.joint_scale, dtype=float)
            if d.ndim != 1 or d.size % 2 or not np.all(np.isfinite(d)) or np.any(d <= 0):
                raise ValueError("joint_scale must be 2n finite speed limits > 0 (m/s, rad/s), "
                                 f"got {self.joint_scale!r}")
            object.__setattr__(self, "joint_scale", tuple(float(x) for x in d))

    def __repr__(self) -> str:
        return (f"ControlGains(K={self.K.tolist()}, upsilon={self.upsilon}, "
                f"dls_lambda={self.dls_lambda}, joint_scale={self.joint_scale})")

    def scale(self, n_joints: int) -> np.ndarray | None:
        """``D`` as an array of ``n_joints`` (None in SI); ValueError if it has another size."""
        if self.joint_scale is None:
            return None
        if len(self.joint_scale) != n_joints:
            raise ValueError(f"joint_scale has {len(self.joint_scale)} values for "
                             f"{n_joints} joints")
        return np.asarray(self.joint_scale)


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


def finite_array(name: str, a: Any, shape: tuple[int, ...], what: str = "") -> np.ndarray:
    """``a`` as a float array of ``shape``; ControlStop naming the entry if it is not finite."""
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a numeric array: {a!r}") from exc
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    # one reduction on the good path (a sum is finite iff every entry is, barring overflow,
    # which the exact check below then names as it is)
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf: named below, no warning
        total = arr.sum()
    if not math.isfinite(total) and not np.isfinite(arr).all():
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
    J_arr = finite_array("J", J_arr, J_arr.shape, "model Jacobian")
    x = finite_array("x", x, (3,), "measured tip")
    xd = finite_array("xd", xd, (3,), "desired tip")
    xd_dot = finite_array("xd_dot", xd_dot, (3,), "desired tip velocity")
    grad = None
    if cost_grad is not None:
        grad = finite_array("cost_grad", cost_grad, (J_arr.shape[1],),
                            "manipulability cost gradient")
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
    """Eq. 6: ``q_dot = J+ (xd_dot + K (xd - x))``; ``cost_grad`` is unused (only checked).
    With ``gains.joint_scale`` D: ``q_dot = D (J D)+ v``, the least joint speed in units of
    the speed limits."""
    J, v, _ = _task_velocity(J, x, xd, xd_dot, gains, cost_grad)
    D = gains.scale(J.shape[1])
    if D is None:
        return _checked_command(np.linalg.pinv(J) @ v, "jacobian")
    return _checked_command(D * (np.linalg.pinv(J * D) @ v), "jacobian")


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
    With ``gains.joint_scale`` D (see :class:`ControlGains`): ``s_dot = J_s+ v + s0`` with
    ``s0 = -upsilon P g_s / max(|P g_s|_inf, k)``, ``P`` the projector on the null space of
    ``J_s = J D``, and ``q_dot = D s_dot``. ``P g_s`` is exact also when ``cost_grad`` is only
    the gradient's projection on the null space of J (``gradient = "null_space"``): the null
    space of ``J_s`` is ``D^-1`` times that of J, and a derivative along it sees no other part.
    """
    return reshaping_with_task(J, x, xd, xd_dot, gains, cost_grad)[0]


def reshaping_with_task(
    J: np.ndarray,
    x: np.ndarray,
    xd: np.ndarray,
    xd_dot: np.ndarray,
    gains: ControlGains,
    cost_grad: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reshaping_law` and its task part, which is :func:`jacobian_law`'s (eq. 6), from
    one pseudo-inverse (m/s | rad/s): a controller that scales the null-space motion apart
    (task priority under speed limits) needs both. The same numbers as the two laws."""
    J, v, grad = _task_velocity(J, x, xd, xd_dot, gains, cost_grad)
    if grad is None:
        raise ControlStop("reshaping law needs cost_grad (d cost / d q), got None")
    D = gains.scale(J.shape[1])
    if D is not None:
        Js = J * D
        Js_pinv = np.linalg.pinv(Js)
        task = Js_pinv @ v
        g = D * grad
        g = g - Js_pinv @ (Js @ g)  # P g_s
        k = float(np.trace(gains.K)) / 3.0
        s0 = -gains.upsilon * g / max(float(np.max(np.abs(g))), k)
        return (_checked_command(D * (task + s0), "reshaping"),
                _checked_command(D * task, "reshaping"))
    J_pinv = np.linalg.pinv(J)
    task = J_pinv @ v
    q0_dot = -gains.upsilon * grad
    return (_checked_command(task + (q0_dot - J_pinv @ (J @ q0_dot)), "reshaping"),
            _checked_command(task, "reshaping"))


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
    it is the pseudo-inverse law (the limit lambda -> 0 for any J). With ``gains.joint_scale``
    D: the same with ``J_s = J D`` and ``lambda sigma_max(J_s)``, and ``q_dot = D s_dot``.
    """
    J, v, _ = _task_velocity(J, x, xd, xd_dot, gains, cost_grad)
    D = gains.scale(J.shape[1])
    if D is not None:
        Js = J * D
        lam = gains.dls_lambda * float(np.linalg.norm(Js, 2))
        s_dot = (np.linalg.pinv(Js) @ v if lam == 0.0
                 else Js.T @ np.linalg.solve(Js @ Js.T + lam**2 * np.eye(3), v))
        return _checked_command(D * s_dot, "dls")
    lam2 = gains.dls_lambda**2
    if lam2 == 0.0:
        return _checked_command(np.linalg.pinv(J) @ v, "dls")
    return _checked_command(J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(3), v), "dls")


#: The control laws by name (the ``law`` field of a controller configuration), in the order of
#: the deploy's declared choices (:data:`ctr_common.runtime.settings.LAW_CHOICES`).
LAWS: Mapping[str, ControlLaw] = MappingProxyType(
    {"reshaping": reshaping_law, "jacobian": jacobian_law, "dls": dls_law}
)
if tuple(LAWS) != LAW_CHOICES:  # one list of names: the registry is the declaration's
    raise ImportError(f"control laws {tuple(LAWS)} differ from the declared {LAW_CHOICES}")


def get_law(name: str) -> ControlLaw:
    """The law registered as ``name``; ValueError listing the choices otherwise."""
    try:
        return LAWS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown control law {name!r}; choices: {', '.join(LAWS)}"
        ) from None
