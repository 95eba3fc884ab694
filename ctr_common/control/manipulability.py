"""Unified force/velocity manipulability ellipsoid (UME) of a CTR and the reshaping cost.

Paper sections IV (eqs. 10-15) and docs/model.md sections 4-5. Everything here takes the
Jacobian and the compliance as arrays, so it does not depend on the mechanics model:

- ``J`` (3 x 2n, world frame): ``dx/dq`` for ``q = [beta_1..beta_n, alpha_1..alpha_n]``; the beta
  columns are in m/m, the alpha columns in m/rad.
- ``C`` (3 x 3, world frame): tip compliance ``dx/dF`` in m/N, symmetric positive definite.
- ``Lam`` (Lambda): the desired tip stiffness (N/m), a scalar (meaning ``Lam * I``) or a 3x3
  matrix; the paper uses ``Lambda = 0.0015 I``.

The UME is ``mu = C^T Lambda^T Jc Jc^T Lambda C`` (eq. 10) with the constrained Jacobian ``Jc``
(eqs. 14-15), whose translation columns are scaled by a penalty that vanishes at the joint limits
of eq. 17. The reshaping cost is the Stein (Jensen-Bregman log-det) divergence between ``mu`` and
a desired ellipsoid ``mu_d`` (eq. 12); all log-determinants go through Cholesky factorisations.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ctr_common.model.robot import JointLimits
from ctr_common.runtime.settings import ControllerConfig, declared_default

__all__ = [
    "DEFAULT_K_C",
    "PAPER_LAMBDA",
    "PAPER_NU",
    "central_configurations",
    "constrained_jacobian",
    "cost",
    "cost_and_gradient",
    "cost_gradient",
    "default_scale",
    "desired_force",
    "desired_isotropic",
    "isotropy",
    "isotropy_mm",
    "isotropy_ume",
    "joint_penalty",
    "logdet_spd",
    "null_directions",
    "ume",
    "ume_axes",
    "ume_derivative",
]

#: Penalty steepness ``k_c`` of eq. 15 (dimensionless). The paper does not give its value. With
#: k_c = 5 a translation column keeps >= 90 % of its length until the joint is within ~13 % of its
#: range from a limit, is halved at ~3.5 % and vanishes at the limit: the reshaping cost starts to
#: push a tube base away from a limit a few mm before it (beta_1's range is ~90 mm at the paper's
#: start) while the middle of the range is left essentially unpenalised. Larger k_c gives a
#: thinner, steeper boundary layer; k_c -> 0 gives the parabola 4 (q - q_min)(q_max - q) / range^2.
DEFAULT_K_C: float = 5.0

#: Desired tip stiffness Lambda of eq. 10 used in the paper (N/m, times the 3x3 identity): the
#: deploy's ``[controller] stiffness_n_per_m`` default, declared once there.
PAPER_LAMBDA: float = declared_default(ControllerConfig, "stiffness_n_per_m")

#: Minor-axis ratio nu of the force-task ellipsoid of eq. 13 used in the paper (dimensionless):
#: the deploy's ``[controller] nu`` default, declared once there.
PAPER_NU: float = declared_default(ControllerConfig, "nu")

# Relative asymmetry tolerated in a matrix handed to a Cholesky-based routine.
_SYM_RTOL = 1e-8


# ------------------------------------------------------------------------------- validation
def _array(name: str, a: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``a`` as a finite float array of the given shape (None = any length); ValueError if not."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        want_txt = "x".join("m" if s is None else str(s) for s in shape) or "scalar"
        raise ValueError(f"{name} must have shape {want_txt}, got {arr.shape}")
    # one reduction on the good path (a sum is finite iff every entry is, barring overflow,
    # which the exact check then names as it is)
    if not math.isfinite(arr.sum()) and not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))
        raise ValueError(f"{name} is not finite at index {tuple(int(i) for i in bad[0])}")
    return arr


def _lambda_matrix(Lam: float | np.ndarray) -> np.ndarray:
    """Lambda (N/m) as a 3x3 matrix: a scalar means ``Lam * I``."""
    arr = np.asarray(Lam, dtype=float)
    if arr.ndim == 0:
        arr = _array("Lam", arr, ())
        return float(arr) * np.eye(3)
    return _array("Lam", arr, (3, 3))


def _check_k_c(k_c: float) -> float:
    k_c = float(k_c)
    if not (math.isfinite(k_c) and k_c > 0.0):
        raise ValueError(f"k_c must be a finite number > 0, got {k_c}")
    return k_c


def _n_tubes(q: np.ndarray) -> int:
    if q.size % 2 or q.size == 0:
        raise ValueError(
            f"q must be [beta_1..beta_n, alpha_1..alpha_n] (even length), got length {q.size}"
        )
    return q.size // 2


def _cho(A: np.ndarray, names: str | tuple[str, ...]) -> np.ndarray:
    """Lower Cholesky factors of a symmetric positive definite matrix or of a stack (k, m, m)
    of them, checked; ``names`` names the matrix (or each of the stack) in the error. One
    numpy call factorises the whole stack: on 3x3 matrices the call costs more than the
    arithmetic, so a control step factorises its matrices together."""
    A = np.asarray(A, dtype=float)
    if A.ndim not in (2, 3) or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"{names} must be a square matrix, got shape {A.shape}")
    stack = A if A.ndim == 3 else A[None]
    label = (names,) if isinstance(names, str) else tuple(names)

    def fail(k: int, why: str):
        return ValueError(f"{label[k] if k < len(label) else label[0]} {why}")

    finite = np.isfinite(stack).all(axis=(1, 2))
    if not finite.all():
        k = int(np.argmin(finite))
        raise fail(k, f"is not finite (contains NaN or inf): {stack[k].tolist()}")
    At = np.swapaxes(stack, 1, 2)
    asym = np.abs(stack - At).max(axis=(1, 2))
    bad = asym > _SYM_RTOL * np.abs(stack).max(axis=(1, 2))
    if bad.any():
        k = int(np.argmax(bad))
        raise fail(k, f"is not symmetric (|A - A^T| = {asym[k]:.3g})")
    S = 0.5 * (stack + At)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError as exc:
        eig = np.linalg.eigvalsh(S)
        k = int(np.argmin(eig[:, 0]))
        raise fail(k, f"is not positive definite (eigenvalues {eig[k].tolist()})") from exc
    return L if A.ndim == 3 else L[0]


def _logdets(L: np.ndarray) -> np.ndarray:
    """log det of each matrix whose Cholesky factor is in the stack L (k, m, m)."""
    return 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)


# ------------------------------------------------------------------------------- penalty, Jc
def joint_penalty(
    q: np.ndarray, k_c: float = DEFAULT_K_C, *, limits: JointLimits
) -> np.ndarray:
    """Joint-wise penalty P of eq. 15, shape (2n,), dimensionless in [0, 1].

    For each translation ``beta_i`` (m) with bounds ``[q_min, q_max]`` from eq. 17 at this ``q``
    (``limits.bounds(beta)``; they depend on the neighbouring bases)::

        P_i = (1 - exp(-4 k_c (q_i - q_min)(q_max - q_i) / (q_max - q_min)^2)) / (1 - exp(-k_c))

    so ``P = 1`` at mid-range and 0 at either limit; outside the limits (or if the range is
    empty) ``P = 0``. Rotations ``alpha_i`` are unbounded: ``P = 1``.
    """
    q = _array("q", q, (None,))
    _n_tubes(q)
    return _penalties(q, _check_k_c(k_c), limits)


def _penalties(q: np.ndarray, k_c: float, limits: JointLimits) -> np.ndarray:
    """:func:`joint_penalty` of each configuration in a stack ``q`` (..., 2n), unchecked."""
    q = np.asarray(q, dtype=float)
    n = q.shape[-1] // 2
    beta = q[..., :n]
    lo, hi = limits.bounds(beta)
    flat = q.reshape(-1, 2 * n)
    P = np.empty_like(flat)
    _penalty_kernel(flat[:, :n], lo.reshape(-1, n), hi.reshape(-1, n), float(k_c), P)
    return P.reshape(q.shape)


@njit(cache=True, nogil=True)
def _penalty_kernel(beta, lo, hi, k_c, P):
    """P (B, 2n) of eq. 15 from the betas and their bounds (B, n); P = 1 for the rotations.
    Outside the limits the product is negative (P = 0); at mid-range g = 1 (P = 1); an empty
    or undefined range gives 0."""
    n = beta.shape[1]
    den = -math.expm1(-k_c)
    for b in range(beta.shape[0]):
        for i in range(n):
            width = hi[b, i] - lo[b, i]
            g = 0.0
            if width > 0.0:
                g = 4.0 * (beta[b, i] - lo[b, i]) * (hi[b, i] - beta[b, i]) / (width * width)
            if not g > 0.0:  # negative, or NaN
                g = 0.0
            elif g > 1.0:
                g = 1.0
            p = -math.expm1(-k_c * g) / den
            P[b, i] = min(max(p, 0.0), 1.0)
            P[b, n + i] = 1.0


@njit(cache=True, nogil=True)
def _ume_kernel(J, C, P, Lm, mu):
    """mu (B, 3, 3) = M M^T, symmetrised, with M = C^T Lm^T (J diag(P)): eq. 10 over a stack
    J (B, 3, m), C (B, 3, 3), penalties P (B, m)."""
    m = J.shape[2]
    A = np.empty((3, 3))
    M = np.empty((3, m))
    for b in range(J.shape[0]):
        for r in range(3):
            for c in range(3):
                acc = 0.0
                for k in range(3):
                    acc += C[b, k, r] * Lm[c, k]
                A[r, c] = acc
        for r in range(3):
            for j in range(m):
                acc = 0.0
                for k in range(3):
                    acc += A[r, k] * J[b, k, j]
                M[r, j] = acc * P[b, j]
        for r in range(3):
            for c in range(r, 3):
                acc = 0.0
                for j in range(m):
                    acc += M[r, j] * M[c, j]
                mu[b, r, c] = acc
                mu[b, c, r] = acc


def constrained_jacobian(
    J: np.ndarray, q: np.ndarray, limits: JointLimits, k_c: float = DEFAULT_K_C
) -> np.ndarray:
    """Constrained Jacobian ``Jc`` of eq. 14: column i of J times ``P_i`` (eq. 15).

    ``J`` is 3 x 2n (world frame; m/m for beta columns, m/rad for alpha columns); the result has
    the same shape and units.
    """
    q = _array("q", q, (None,))
    J = _array("J", J, (3, q.size))
    _n_tubes(q)
    return _constrained(J, q, _check_k_c(k_c), limits)


def _constrained(J: np.ndarray, q: np.ndarray, k_c: float, limits: JointLimits) -> np.ndarray:
    """:func:`constrained_jacobian` of one pair or of stacks ``J`` (..., 3, 2n), ``q``
    (..., 2n), unchecked."""
    return J * _penalties(q, k_c, limits)[..., None, :]


def central_configurations(q: np.ndarray, dq: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The configurations ``q +- dq_k e_k`` (rows k), each of shape (2n, 2n).

    ``dq`` (m for beta, rad for alpha) is a scalar or one step per joint. These are the points at
    which J and C are evaluated for :func:`ume_derivative`.
    """
    q = _array("q", q, (None,))
    dq = np.broadcast_to(_array("dq", np.atleast_1d(dq), (None,)), q.shape).astype(float)
    if np.any(dq <= 0):
        raise ValueError(f"dq must be > 0, got {dq.tolist()}")
    step = np.diag(dq)
    return q[None, :] + step, q[None, :] - step


# ------------------------------------------------------------------------------- UME
def _ume_factor(Jc: np.ndarray, C: np.ndarray, Lam: float | np.ndarray) -> np.ndarray:
    """``C^T Lambda^T Jc`` (3 x 2n), whose Gram matrix is the UME."""
    Jc = _array("Jc", Jc, (3, None))
    C = _array("C", C, (3, 3))
    return _factor(Jc, C, _lambda_matrix(Lam))


def _factor(Jc: np.ndarray, C: np.ndarray, Lm: np.ndarray) -> np.ndarray:
    """``C^T Lambda^T Jc`` of one pair or of stacks (..., 3, 2n), (..., 3, 3), unchecked."""
    return np.swapaxes(C, -1, -2) @ Lm.T @ Jc


def _gram(M: np.ndarray) -> np.ndarray:
    """``M M^T``, symmetrised (one matrix or a stack): the UME from its factor."""
    mu = M @ np.swapaxes(M, -1, -2)
    return 0.5 * (mu + np.swapaxes(mu, -1, -2))


def ume(Jc: np.ndarray, C: np.ndarray, Lam: float | np.ndarray = PAPER_LAMBDA) -> np.ndarray:
    """The UME ``mu = C^T Lambda^T Jc Jc^T Lambda C`` (eq. 10), a symmetrised 3x3 matrix.

    ``Jc``: constrained Jacobian (3 x 2n, world frame), ``C``: compliance (m/N, world frame),
    ``Lam``: desired stiffness (N/m, scalar or 3x3). ``mu`` is in the world frame; it is
    positive definite whenever ``Jc`` has full row rank and C is invertible.
    """
    return _gram(_ume_factor(Jc, C, Lam))


def ume_axes(
    Jc: np.ndarray, C: np.ndarray, Lam: float | np.ndarray = PAPER_LAMBDA
) -> tuple[np.ndarray, np.ndarray]:
    """Principal axes of the UME from the SVD of ``C^T Lambda^T Jc``.

    Returns ``(lengths, directions)``: the singular values (3,), largest first, and the left
    singular vectors as the columns of a 3x3 orthonormal matrix (world frame), each signed so
    that its largest-magnitude component is positive. ``mu = Z diag(lengths^2) Z^T``.
    """
    M = _ume_factor(Jc, C, Lam)
    Z, lengths, _ = np.linalg.svd(M, full_matrices=False)
    pivot = np.argmax(np.abs(Z), axis=0)
    signs = np.sign(Z[pivot, np.arange(3)])
    signs[signs == 0] = 1.0
    return lengths, Z * signs[None, :]


def isotropy(J: np.ndarray) -> float:
    """Isotropy index ``sigma_min(J) / sigma_max(J)`` in [0, 1] (0 for a zero matrix).

    Note that J mixes m/m and m/rad columns, so the index depends on that choice of units.
    """
    J = _array("J", J, (3, None))
    s = np.linalg.svd(J, compute_uv=False)
    return float(s[-1] / s[0]) if s[0] > 0 else 0.0


def isotropy_mm(J: np.ndarray) -> float:
    """Isotropy of J with lengths in mm: the tip in mm, the translations in mm and the
    rotations in rad, i.e. the rotation columns of the SI Jacobian times 1000 (a translation
    column is m/m = mm/mm either way)."""
    J = _array("J", J, (3, None))
    n = _n_tubes(np.zeros(J.shape[1]))
    return isotropy(np.concatenate([J[:, :n], 1e3 * J[:, n:]], axis=1))


def isotropy_ume(Jc: np.ndarray, C: np.ndarray) -> float:
    """Isotropy of ``C^T Jc``, whose singular values span the UME of eq. 10 (a scalar
    Lambda scales them all alike, so it does not enter)."""
    Jc = _array("Jc", Jc, (3, None))
    C = _array("C", C, (3, 3))
    return isotropy(C.T @ Jc)


def isotropies(J: np.ndarray, Jc: np.ndarray, C: np.ndarray) -> tuple[float, float, float]:
    """(:func:`isotropy` (J), :func:`isotropy_mm` (J), :func:`isotropy_ume` (Jc, C)) from one
    stacked SVD: what a control step reports."""
    J = _array("J", J, (3, None))
    Jc = _array("Jc", Jc, (3, J.shape[1]))
    C = _array("C", C, (3, 3))
    n = _n_tubes(np.zeros(J.shape[1]))
    Jmm = np.concatenate([J[:, :n], 1e3 * J[:, n:]], axis=1)
    s = np.linalg.svd(np.stack([J, Jmm, C.T @ Jc]), compute_uv=False)
    return tuple(float(r[-1] / r[0]) if r[0] > 0 else 0.0 for r in s)  # type: ignore[return-value]


# ------------------------------------------------------------------------------- cost
def logdet_spd(A: np.ndarray) -> float:
    """``log det A`` of a symmetric positive definite matrix via Cholesky.

    Raises ValueError naming the problem if A is not square, not finite, not symmetric (relative
    tolerance 1e-8) or not positive definite.
    """
    return float(_logdets(_cho(np.asarray(A, dtype=float)[None], "matrix"))[0])


_COST_NAMES = ("(mu + mu_d)/2", "mu", "mu_d")


def _cost_factors(mu: np.ndarray, mu_d: np.ndarray) -> tuple[float, np.ndarray]:
    """The cost and the Cholesky factors of ((mu + mu_d)/2, mu, mu_d), from one call."""
    L = _cho(np.stack([0.5 * (mu + mu_d), mu, mu_d]), _COST_NAMES)
    ld = _logdets(L)
    return float(ld[0] - 0.5 * (ld[1] + ld[2])), L


def cost(mu: np.ndarray, mu_d: np.ndarray) -> float:
    """Reshaping cost of eq. 12: ``log det((mu + mu_d)/2) - 1/2 log det(mu mu_d)``.

    Evaluated as ``logdet((mu + mu_d)/2) - (logdet(mu) + logdet(mu_d))/2`` with three Cholesky
    factorisations. Dimensionless, >= 0, zero iff ``mu == mu_d``, symmetric in its arguments and
    invariant under ``mu -> A mu A^T`` applied to both (A invertible).
    """
    return cost_and_gradient(mu, mu_d, np.zeros((0, 3, 3)))[0]


def cost_and_gradient(mu: np.ndarray, mu_d: np.ndarray, dmu_dq: np.ndarray
                      ) -> tuple[float, np.ndarray]:
    """:func:`cost` and :func:`cost_gradient` from one set of factorisations (a control step
    needs both), in one compiled call; a matrix that is not symmetric positive definite is
    named by the checked path (ValueError)."""
    mu = _array("mu", mu, (3, 3))
    mu_d = _array("mu_d", mu_d, (3, 3))
    dmu_dq = np.ascontiguousarray(_array("dmu_dq", dmu_dq, (None, 3, 3)))
    grad = np.empty(dmu_dq.shape[0])
    out = np.empty(1)
    if not _cost_grad_kernel(np.ascontiguousarray(mu), np.ascontiguousarray(mu_d), dmu_dq,
                             _SYM_RTOL, out, grad):
        _cost_factors(mu, mu_d)  # raises, naming the matrix and why
        raise ValueError("the reshaping cost is undefined at mu = " + str(mu.tolist()))
    return float(out[0]), grad


@njit(cache=True, nogil=True)
def _chol3(A, L):
    """Lower Cholesky factor of the symmetric part of a 3x3 A; False if not positive definite
    (or not finite)."""
    for i in range(3):
        for j in range(i + 1):
            acc = 0.5 * (A[i, j] + A[j, i])
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not acc > 0.0:
                    return False
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
        for j in range(i + 1, 3):
            L[i, j] = 0.0
    return True


@njit(cache=True, nogil=True)
def _spd_inv3(L, out):
    """out = (L L^T)^-1 from its lower Cholesky factor L (3x3)."""
    Li = np.zeros((3, 3))
    for i in range(3):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            acc = 0.0
            for k in range(j, i):
                acc -= L[i, k] * Li[k, j]
            Li[i, j] = acc / L[i, i]
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                acc += Li[k, r] * Li[k, c]
            out[r, c] = acc


@njit(cache=True, nogil=True)
def _cost_grad_kernel(mu, mu_d, dmu, sym_rtol, out, grad):
    """cost (eq. 12) into out[0] and its derivatives tr(G dmu_k), G = (mu + mu_d)^-1 -
    1/2 mu^-1, into grad; False (nothing computed) if mu or mu_d is not symmetric (relative
    ``sym_rtol``) or a factorisation fails."""
    for A in (mu, mu_d):
        scale = 0.0
        asym = 0.0
        for i in range(3):
            for j in range(3):
                scale = max(scale, abs(A[i, j]))
                asym = max(asym, abs(A[i, j] - A[j, i]))
        if asym > sym_rtol * scale:
            return False
    mean = 0.5 * (mu + mu_d)
    Lm = np.empty((3, 3))
    Lu = np.empty((3, 3))
    Ld = np.empty((3, 3))
    if not (_chol3(mean, Lm) and _chol3(mu, Lu) and _chol3(mu_d, Ld)):
        return False
    ld = 0.0
    for i in range(3):
        ld += 2.0 * math.log(Lm[i, i]) - (math.log(Lu[i, i]) + math.log(Ld[i, i]))
    out[0] = ld
    inv_mean = np.empty((3, 3))
    inv_mu = np.empty((3, 3))
    _spd_inv3(Lm, inv_mean)
    _spd_inv3(Lu, inv_mu)
    for k in range(dmu.shape[0]):
        acc = 0.0
        for i in range(3):
            for j in range(3):
                # (mu + mu_d)^-1 = 1/2 ((mu + mu_d)/2)^-1; G symmetric: tr(G D) = sum G_ij D_ji
                acc += (0.5 * (inv_mean[i, j] + inv_mean[j, i]) * 0.5
                        - 0.25 * (inv_mu[i, j] + inv_mu[j, i])) * dmu[k, j, i]
        grad[k] = acc
    return True


def cost_gradient(mu: np.ndarray, mu_d: np.ndarray, dmu_dq: np.ndarray) -> np.ndarray:
    """Gradient of :func:`cost` with respect to q, shape (m,).

    ``d cost / d q_k = tr(((mu + mu_d)^-1 - 1/2 mu^-1) dmu/dq_k)`` (eq. 12-13); ``dmu_dq`` has
    shape (m, 3, 3), entry k being ``d mu / d q_k`` (or the derivative along a direction k).
    Units: 1/m for beta, 1/rad for alpha.
    """
    return cost_and_gradient(mu, mu_d, dmu_dq)[1]


def ume_derivative(
    J_plus: np.ndarray,
    C_plus: np.ndarray,
    J_minus: np.ndarray,
    C_minus: np.ndarray,
    q_plus: np.ndarray,
    q_minus: np.ndarray,
    dq: float | np.ndarray,
    limits: JointLimits,
    Lam: float | np.ndarray = PAPER_LAMBDA,
    k_c: float = DEFAULT_K_C,
    directions: np.ndarray | None = None,
    *,
    check: bool = True,
) -> np.ndarray:
    """Central-difference derivative of mu along m directions ``d_k``, shape (m, 3, 3).

    Row k of ``q_plus`` / ``q_minus`` (shape (m, 2n)) is ``q +- dq_k d_k``, with ``d_k`` row k
    of ``directions`` (m, 2n), or the joint axis ``e_k`` by default (see
    :func:`central_configurations`); ``J_plus[k]``, ``C_plus[k]`` (shapes (m, 3, 2n),
    (m, 3, 3)) are the Jacobian and compliance evaluated there, likewise for minus. At each
    perturbed configuration the constrained Jacobian is recomputed, so the derivative includes
    the penalty's dependence on q (including through the neighbour-dependent bounds of
    eq. 17)::

        D_k mu = (mu(q + dq_k d_k) - mu(q - dq_k d_k)) / (2 dq_k)     (= d mu / d q_k for e_k)

    ``dq`` is a scalar or shape (m,), in m for beta and rad for alpha (along e_k); a row pair
    that is not ``2 dq_k d_k`` apart raises ValueError. ``check=False`` skips these checks
    (shapes, finiteness, the pairs' spacing) for a caller that built the inputs itself from
    checked ones, as a control step does (the checks cost more than the arithmetic); ``dq`` must
    then have shape (m,).
    """
    if not check:
        m = q_plus.shape[0]
        return _ume_derivative(J_plus, C_plus, J_minus, C_minus, q_plus, q_minus, dq, limits,
                               _lambda_matrix(Lam), float(k_c), m)
    q_plus = _array("q_plus", q_plus, (None, None))
    m, nq = q_plus.shape
    q_minus = _array("q_minus", q_minus, (m, nq))
    J_plus = _array("J_plus", J_plus, (m, 3, nq))
    J_minus = _array("J_minus", J_minus, (m, 3, nq))
    C_plus = _array("C_plus", C_plus, (m, 3, 3))
    C_minus = _array("C_minus", C_minus, (m, 3, 3))
    dq = np.broadcast_to(_array("dq", np.atleast_1d(dq), (None,)), (m,)).astype(float)
    if np.any(dq <= 0):
        raise ValueError(f"dq must be > 0, got {dq.tolist()}")
    if m > nq:
        raise ValueError(f"{m} perturbed configurations for {nq} joints")
    axes = np.eye(m, nq) if directions is None else _array("directions", directions, (m, nq))
    expected = 2.0 * axes * dq[:, None]
    diff = q_plus - q_minus
    tol = 1e-9 * np.maximum(1.0, np.abs(q_plus) + np.abs(q_minus)) + 1e-6 * np.abs(expected)
    if np.any(np.abs(diff - expected) > tol):
        k = int(np.argwhere(np.abs(diff - expected) > tol)[0, 0])
        raise ValueError(
            f"q_plus[{k}] - q_minus[{k}] = {diff[k].tolist()} is not 2 dq_{k} d_{k} "
            f"(dq_{k} = {dq[k]:g})"
        )
    return _ume_derivative(J_plus, C_plus, J_minus, C_minus, q_plus, q_minus, dq, limits,
                           _lambda_matrix(Lam), _check_k_c(k_c), m)


def _ume_derivative(J_plus, C_plus, J_minus, C_minus, q_plus, q_minus, dq, limits, Lm, k_c,
                    m) -> np.ndarray:
    """:func:`ume_derivative`'s arithmetic, unchecked: mu at every perturbed configuration
    at once (the same kernels as constrained_jacobian and ume, over the stacks)."""
    P = _penalties(np.concatenate([q_plus, q_minus]), k_c, limits)
    mus = np.empty((2 * m, 3, 3))
    _ume_kernel(np.ascontiguousarray(np.concatenate([J_plus, J_minus])),
                np.ascontiguousarray(np.concatenate([C_plus, C_minus])), P, Lm, mus)
    return (mus[:m] - mus[m:]) / (2.0 * dq)[:, None, None]


def null_directions(J: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """Orthonormal basis of the null space of J (3 x 2n), as rows (2n - rank, 2n): the joint
    motions that do not move the tip to first order, in the Euclidean metric on q that the
    pseudo-inverse of eqs. 6-7 uses. Singular values below ``rtol`` times the largest count
    as zero."""
    J = _array("J", J, (3, None))
    _, s, Vt = np.linalg.svd(J, full_matrices=True)
    rank = int(np.sum(s > rtol * s[0])) if s[0] > 0 else 0
    return Vt[rank:]


# ------------------------------------------------------------------------------- desired mu
def desired_isotropic(scale: float) -> np.ndarray:
    """Spherical desired UME ``mu_d = scale * I`` (no force task); ``scale`` > 0, units of mu."""
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0.0):
        raise ValueError(f"desired ellipsoid scale must be a finite number > 0, got {scale}")
    return scale * np.eye(3)


def desired_force(a: np.ndarray, nu: float = PAPER_NU, scale: float = 1.0) -> np.ndarray:
    """Desired UME for a force task along ``a`` (eq. 13): ``s U diag(nu, 1, 1) U^T``.

    ``U = [a, a_perp1, a_perp2]`` is orthonormal with ``a`` normalised (world frame), so the
    result equals ``s (I - (1 - nu) a a^T)`` and does not depend on the choice of the two
    perpendicular axes: eigenvalue ``nu * s`` along a (velocity shrunk, force capability
    enlarged) and ``s`` perpendicular. Requires ``0 < nu < 1`` (nu = 0 would be singular),
    finite ``|a| > 0`` and ``scale > 0``.
    """
    a = np.asarray(a, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"force direction a must be a finite 3-vector, got {a.tolist()}")
    amax = float(np.max(np.abs(a)))
    if amax == 0.0:
        raise ValueError("force direction a must be non-zero, got [0, 0, 0]")
    a = a / amax
    a = a / np.linalg.norm(a)
    nu = float(nu)
    if not (math.isfinite(nu) and 0.0 < nu < 1.0):
        raise ValueError(f"nu must satisfy 0 < nu < 1 (nu = 0 is singular), got {nu}")
    mu_d = desired_isotropic(scale) @ (np.eye(3) - (1.0 - nu) * np.outer(a, a))
    return 0.5 * (mu_d + mu_d.T)


def default_scale(mu: np.ndarray) -> float:
    """Geometric mean of the eigenvalues of an SPD ``mu``: ``det(mu)^(1/3)`` (units of mu).

    The default size of the desired ellipsoid: frozen at the start of a run, it asks the
    controller to change the shape of the UME, not its volume.
    """
    mu = _array("mu", mu, (3, 3))
    return float(math.exp(logdet_spd(mu) / 3.0))
