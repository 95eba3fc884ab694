"""UME, log-det cost and gradient, desired ellipsoids and joint-limit penalty (docs/model.md §4-5).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctr_common.control import manipulability as mp
from ctr_common.model.robot import JointLimits

LIMITS = JointLimits(beta_min_m=0.300, eps_m=0.010)
Q_START = np.array([-0.2858, -0.2025, -0.0945, math.pi / 2, math.pi / 2, math.pi / 2])


def random_spd(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    B = rng.normal(size=(3, 3))
    return scale * (B @ B.T + 0.2 * np.eye(3))


def stein_from_eigenvalues(mu: np.ndarray, mu_d: np.ndarray) -> float:
    """Independent evaluation: sum over the generalised eigenvalues l of (mu, mu_d)."""
    lam = np.linalg.eigvals(np.linalg.solve(mu_d, mu)).real
    return float(np.sum(np.log((1.0 + lam) / 2.0) - 0.5 * np.log(lam)))


# ------------------------------------------------------------------------------- cost
@pytest.mark.parametrize("scale", [1.0, 1e-8, 1e4])
def test_cost_zero_at_target(scale: float) -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        mu = random_spd(rng, scale)
        assert abs(mp.cost(mu, mu)) <= 1e-12


def test_cost_known_value() -> None:
    # log det(diag(2.5, 1, 1)) - 1/2 log det(diag(4, 1, 1)) = log(2.5 / 2)
    assert mp.cost(np.diag([4.0, 1.0, 1.0]), np.eye(3)) == pytest.approx(math.log(1.25), abs=1e-15)


def test_cost_positive_symmetric_and_matches_eigenvalue_formula() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        mu, mu_d = random_spd(rng), random_spd(rng)
        c = mp.cost(mu, mu_d)
        assert c > 1e-6
        assert mp.cost(mu_d, mu) == c
        assert c == pytest.approx(stein_from_eigenvalues(mu, mu_d), rel=1e-9)


def test_cost_affine_invariant() -> None:
    rng = np.random.default_rng(3)
    for _ in range(30):
        mu, mu_d = random_spd(rng), random_spd(rng)
        A = rng.normal(size=(3, 3)) + 2.0 * np.eye(3)
        assert abs(np.linalg.det(A)) > 0.1
        c = mp.cost(mu, mu_d)
        ca = mp.cost(A @ mu @ A.T, A @ mu_d @ A.T)
        assert ca == pytest.approx(c, rel=1e-8, abs=1e-10)


def test_cost_depends_on_shape_only_with_default_scale() -> None:
    # With mu_d = s I and s = det(mu)^(1/3), scaling mu does not change the cost.
    rng = np.random.default_rng(4)
    mu = random_spd(rng)
    c1 = mp.cost(mu, mp.desired_isotropic(mp.default_scale(mu)))
    c2 = mp.cost(37.0 * mu, mp.desired_isotropic(mp.default_scale(37.0 * mu)))
    assert c1 > 1e-3
    assert c2 == pytest.approx(c1, rel=1e-10)


def _spd_path(rng: np.random.Generator, m: int):
    """A smooth SPD path mu(q) = B(q) B(q)^T + 0.3 I and its exact derivative."""
    B0 = rng.normal(size=(3, 3))
    Bk = rng.normal(size=(m, 3, 3))
    Sk = rng.normal(size=(m, 3, 3))

    def b_of(q):
        return B0 + np.einsum("k,kij->ij", q, Bk) + np.einsum("k,kij->ij", np.sin(q), Sk)

    def db_of(q):
        return Bk + np.cos(q)[:, None, None] * Sk

    def mu(q):
        b = b_of(q)
        return b @ b.T + 0.3 * np.eye(3)

    def dmu(q):
        b, db = b_of(q), db_of(q)
        return db @ b.T + b @ np.transpose(db, (0, 2, 1))

    return mu, dmu


def test_cost_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(5)
    m = 6
    mu, dmu = _spd_path(rng, m)
    mu_d = random_spd(rng)
    for _ in range(5):
        q = rng.normal(scale=0.5, size=m)
        grad = mp.cost_gradient(mu(q), mu_d, dmu(q))
        h = 1e-6
        fd = np.array([
            (mp.cost(mu(q + h * e), mu_d) - mp.cost(mu(q - h * e), mu_d)) / (2 * h)
            for e in np.eye(m)
        ])
        assert np.linalg.norm(grad) > 1e-2
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8 * np.linalg.norm(grad))


def test_cost_gradient_zero_at_target() -> None:
    rng = np.random.default_rng(6)
    mu, dmu = _spd_path(rng, 4)
    q = rng.normal(size=4)
    grad = mp.cost_gradient(mu(q), mu(q), dmu(q))
    assert np.max(np.abs(grad)) <= 1e-12 * np.max(np.abs(dmu(q)))


def test_logdet_spd_matches_slogdet_and_rejects_bad_input() -> None:
    rng = np.random.default_rng(7)
    A = random_spd(rng, 1e-7)
    assert mp.logdet_spd(A) == pytest.approx(np.linalg.slogdet(A)[1], rel=1e-12)
    with pytest.raises(ValueError, match="not positive definite"):
        mp.logdet_spd(np.diag([1.0, -1.0, 2.0]))
    with pytest.raises(ValueError, match="not positive definite"):
        mp.logdet_spd(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="not finite"):
        mp.logdet_spd(np.diag([1.0, np.nan, 2.0]))
    with pytest.raises(ValueError, match="not symmetric"):
        mp.logdet_spd(np.array([[2.0, 1.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]]))
    with pytest.raises(ValueError, match="square"):
        mp.logdet_spd(np.ones((3, 2)))
    with pytest.raises(ValueError, match="mu_d"):
        mp.cost(np.eye(3), -np.eye(3))


# ------------------------------------------------------------------------------- penalty
def test_penalty_mid_range_limits_and_sweep() -> None:
    beta1, beta3 = -0.28, -0.05
    lo, hi = beta1 + LIMITS.eps_m, beta3 - LIMITS.eps_m   # bounds of beta_2 (eq. 17)

    def p2(b2: float, k_c: float = mp.DEFAULT_K_C) -> float:
        q = np.array([beta1, b2, beta3, 0.3, -1.0, 2.0])
        return float(mp.joint_penalty(q, k_c, limits=LIMITS)[1])

    assert p2(0.5 * (lo + hi)) == pytest.approx(1.0, abs=1e-12)
    assert p2(lo) == 0.0
    assert p2(hi) == 0.0
    assert p2(lo - 0.01) == 0.0 and p2(hi + 1.0) == 0.0          # clipped outside
    sweep = [p2(b) for b in np.linspace(lo - 0.05, hi + 0.05, 401)]
    assert min(sweep) >= 0.0 and max(sweep) <= 1.0
    # eq. 15 at a quarter of the range: g = 4 * 0.25 * 0.75 = 0.75
    for k_c in (0.5, 2.0, 5.0, 20.0):
        want = (1 - math.exp(-0.75 * k_c)) / (1 - math.exp(-k_c))
        assert p2(lo + 0.25 * (hi - lo), k_c) == pytest.approx(want, rel=1e-12)


def test_penalty_rotations_are_one_and_each_beta_uses_its_own_bounds() -> None:
    P = mp.joint_penalty(Q_START, limits=LIMITS)
    assert np.array_equal(P[3:], np.ones(3))
    lo, hi = LIMITS.bounds(Q_START[:3])
    g = 4 * (Q_START[:3] - lo) * (hi - Q_START[:3]) / (hi - lo) ** 2
    k = mp.DEFAULT_K_C
    np.testing.assert_allclose(P[:3], (1 - np.exp(-k * g)) / (1 - np.exp(-k)), rtol=1e-12)
    # beta_1 at its upper limit (beta_2 - eps): then beta_2 is at its lower one (beta_1 + eps)
    q = Q_START.copy()
    q[0] = q[1] - LIMITS.eps_m
    P = mp.joint_penalty(q, limits=LIMITS)
    assert P[0] == 0.0 and P[1] <= 1e-12 and 0.9 < P[2] < 1.0
    # beta_3 at the entry point
    q = Q_START.copy()
    q[2] = 0.0
    P = mp.joint_penalty(q, limits=LIMITS)
    assert P[2] == 0.0 and 0.9 < P[0] < 1.0 and 0.9 < P[1] < 1.0
    with pytest.raises(ValueError, match="k_c"):
        mp.joint_penalty(Q_START, 0.0, limits=LIMITS)


def test_constrained_jacobian_scales_columns() -> None:
    rng = np.random.default_rng(8)
    J = rng.normal(size=(3, 6))
    Jc = mp.constrained_jacobian(J, Q_START, LIMITS)
    np.testing.assert_array_equal(Jc, J * mp.joint_penalty(Q_START, limits=LIMITS))
    np.testing.assert_array_equal(Jc[:, 3:], J[:, 3:])
    assert np.all(np.abs(Jc[:, 0]) < np.abs(J[:, 0]))


# ------------------------------------------------------------------------------- UME
def test_ume_is_spd_and_axes_reproduce_it() -> None:
    rng = np.random.default_rng(9)
    for _ in range(10):
        Jc = rng.normal(size=(3, 6))
        C = random_spd(rng, 0.05)
        Lam = np.diag([0.0015, 0.002, 0.001]) + 1e-4 * rng.normal(size=(3, 3))
        mu = mp.ume(Jc, C, Lam)
        direct = C.T @ Lam.T @ Jc @ Jc.T @ Lam @ C
        np.testing.assert_allclose(mu, direct, rtol=1e-12, atol=1e-12 * np.abs(direct).max())
        assert np.array_equal(mu, mu.T)
        assert np.min(np.linalg.eigvalsh(mu)) > 0
        lengths, Z = mp.ume_axes(Jc, C, Lam)
        assert np.all(np.diff(lengths) <= 0) and lengths[-1] > 0
        np.testing.assert_allclose(Z.T @ Z, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(Z @ np.diag(lengths**2) @ Z.T, mu, rtol=1e-10,
                                   atol=1e-12 * np.abs(mu).max())
        for i in range(3):   # each axis is an eigenvector of mu with eigenvalue l_i^2
            np.testing.assert_allclose(mu @ Z[:, i], lengths[i] ** 2 * Z[:, i],
                                       atol=1e-10 * np.abs(mu).max())


def test_ume_scalar_lambda_is_identity_times_scalar() -> None:
    rng = np.random.default_rng(10)
    Jc, C = rng.normal(size=(3, 6)), random_spd(rng)
    np.testing.assert_allclose(mp.ume(Jc, C, 0.0015), mp.ume(Jc, C, 0.0015 * np.eye(3)), rtol=1e-14)
    np.testing.assert_allclose(mp.ume(Jc, C), mp.ume(Jc, C, mp.PAPER_LAMBDA), rtol=0)


def test_isotropy() -> None:
    J = np.zeros((3, 6))
    J[0, 0], J[1, 3], J[2, 5] = 2.0, -1.0, 0.5
    assert mp.isotropy(J) == pytest.approx(0.25, rel=1e-14)
    R = np.linalg.qr(np.random.default_rng(11).normal(size=(3, 3)))[0]
    assert mp.isotropy(7.0 * R @ J) == pytest.approx(0.25, rel=1e-12)
    assert mp.isotropy(np.zeros((3, 6))) == 0.0
    with pytest.raises(ValueError, match="not finite"):
        mp.isotropy(np.full((3, 6), np.nan))


# ------------------------------------------------------------------------------- desired mu
def test_desired_force_eigenstructure() -> None:
    a = np.array([1.0, -2.0, 0.5])
    a_hat = a / np.linalg.norm(a)
    s, nu = 3.7e-6, mp.PAPER_NU
    mu_d = mp.desired_force(a, nu, s)
    np.testing.assert_allclose(mu_d @ a_hat, nu * s * a_hat, rtol=1e-12)
    p1 = np.cross(a_hat, [0.0, 0.0, 1.0])
    p1 /= np.linalg.norm(p1)
    p2 = np.cross(a_hat, p1)
    for p in (p1, p2):
        np.testing.assert_allclose(mu_d @ p, s * p, rtol=1e-12, atol=1e-12 * s)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(mu_d)), [nu * s, s, s], rtol=1e-12)
    assert np.array_equal(mu_d, mu_d.T)


@pytest.mark.parametrize(
    ("a", "nu", "match"),
    [([1, 0, 0], 0.0, "nu"), ([1, 0, 0], 1.0, "nu"), ([1, 0, 0], -0.1, "nu"),
     ([0, 0, 0], 0.15, "non-zero"), ([np.nan, 0, 1], 0.15, "finite"), ([1, 0], 0.15, "3-vector")],
)
def test_desired_force_rejects_bad_input(a: list[float], nu: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        mp.desired_force(np.array(a, dtype=float), nu, 1.0)


def test_desired_isotropic_and_default_scale() -> None:
    np.testing.assert_array_equal(mp.desired_isotropic(2.5), 2.5 * np.eye(3))
    with pytest.raises(ValueError, match="scale"):
        mp.desired_isotropic(0.0)
    R = np.linalg.qr(np.random.default_rng(12).normal(size=(3, 3)))[0]
    mu = R @ np.diag([1.0, 8.0, 27.0]) @ R.T
    assert mp.default_scale(mu) == pytest.approx(6.0, rel=1e-12)


# ------------------------------------------------------------------------------- d mu / d q
def _synthetic_model(rng: np.random.Generator):
    """A smooth jac(q) (3x6) and SPD comp(q) (3x3), standing in for the mechanics model."""
    J0, J1, J2 = rng.normal(size=(3, 6)), rng.normal(size=(6, 3, 6)), rng.normal(size=(6, 3, 6))
    C0, C1 = rng.normal(size=(3, 3)), rng.normal(size=(6, 3, 3))

    def jac(q):
        return J0 + np.einsum("k,kij->ij", q, J1) + np.einsum("k,kij->ij", np.cos(3 * q), J2)

    def comp(q):
        b = 0.05 * (C0 + np.einsum("k,kij->ij", np.sin(q), C1))
        return b @ b.T + 0.01 * np.eye(3)

    return jac, comp


def _mu(jac, comp, q, k_c=mp.DEFAULT_K_C):
    return mp.ume(mp.constrained_jacobian(jac(q), q, LIMITS, k_c), comp(q), mp.PAPER_LAMBDA)


def _ume_derivative_at(jac, comp, q, dq, k_c=mp.DEFAULT_K_C):
    q_plus, q_minus = mp.central_configurations(q, dq)
    return mp.ume_derivative(
        np.stack([jac(qq) for qq in q_plus]), np.stack([comp(qq) for qq in q_plus]),
        np.stack([jac(qq) for qq in q_minus]), np.stack([comp(qq) for qq in q_minus]),
        q_plus, q_minus, dq, LIMITS, mp.PAPER_LAMBDA, k_c,
    )


def test_ume_derivative_matches_high_order_finite_difference() -> None:
    rng = np.random.default_rng(13)
    jac, comp = _synthetic_model(rng)
    q = Q_START.copy()
    q[0] = q[1] - LIMITS.eps_m - 0.004    # beta_1 4 mm from its limit: the penalty varies fast
    dmu = _ume_derivative_at(jac, comp, q, 1e-6)
    # five-point stencil on mu(q) with a much larger step (error O(h^4))
    h = 1e-4

    def mu_at(qq):
        return _mu(jac, comp, qq)

    ref = np.stack([
        (-mu_at(q + 2 * h * e) + 8 * mu_at(q + h * e) - 8 * mu_at(q - h * e)
         + mu_at(q - 2 * h * e)) / (12 * h)
        for e in np.eye(6)
    ])
    scale = np.abs(ref).max()
    np.testing.assert_allclose(dmu, ref, rtol=1e-5, atol=1e-6 * scale)
    # the penalty's dependence on q matters here: freezing P at q gets d mu / d beta_1 wrong
    P = mp.joint_penalty(q, limits=LIMITS)

    def mu_frozen(qq):
        return mp.ume(jac(qq) * P, comp(qq), mp.PAPER_LAMBDA)

    e0 = np.eye(6)[0]
    frozen = (mu_frozen(q + h * e0) - mu_frozen(q - h * e0)) / (2 * h)
    assert np.linalg.norm(frozen - ref[0]) > 0.5 * np.linalg.norm(ref[0])


def test_cost_gradient_through_ume_derivative_matches_cost_differences() -> None:
    rng = np.random.default_rng(14)
    jac, comp = _synthetic_model(rng)
    q = Q_START + np.r_[0.0, 0.01, -0.02, 0.3, -0.2, 0.1]
    mu_d = mp.desired_force([0.0, 0.0, 1.0], mp.PAPER_NU, mp.default_scale(_mu(jac, comp, q)))
    grad = mp.cost_gradient(_mu(jac, comp, q), mu_d, _ume_derivative_at(jac, comp, q, 1e-6))
    h = 1e-5
    fd = np.array([
        (mp.cost(_mu(jac, comp, q + h * e), mu_d) - mp.cost(_mu(jac, comp, q - h * e), mu_d))
        / (2 * h)
        for e in np.eye(6)
    ])
    assert np.linalg.norm(grad) > 1e-2
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7 * np.linalg.norm(grad))


def test_ume_derivative_rejects_inconsistent_steps() -> None:
    rng = np.random.default_rng(15)
    jac, comp = _synthetic_model(rng)
    q_plus, q_minus = mp.central_configurations(Q_START, 1e-6)
    args = [np.stack([jac(qq) for qq in q_plus]), np.stack([comp(qq) for qq in q_plus]),
            np.stack([jac(qq) for qq in q_minus]), np.stack([comp(qq) for qq in q_minus])]
    with pytest.raises(ValueError, match="not 2 dq"):
        mp.ume_derivative(*args, q_plus, q_minus, 2e-6, LIMITS)
    with pytest.raises(ValueError, match="shape"):
        mp.ume_derivative(*args, q_plus[:5], q_minus, 1e-6, LIMITS)
