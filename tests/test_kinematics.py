"""Jacobian and compliance (analytic by default, and the central-difference reference) against
independent differences and beams."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ctr_common.model.kinematics import (
    Steps,
    compliance,
    jacobian,
    jacobian_and_compliance,
    jacobians_around,
)
from ctr_common.model.mechanics import Model
from tests.builders import KHADEM, robot_from_tubes, tube_dict

Q = np.array([-0.2858, -0.2025, -0.0945, math.pi / 2, math.pi / 2 + 0.8, math.pi / 2 - 0.6])
F = np.array([0.05, -0.03, 0.02])


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(KHADEM)


@pytest.mark.parametrize("force", [None, F])
def test_jacobian_matches_independent_differences_of_solve(model, force):
    """Other step (5x), other path (Model.solve one by one, full Newton, margin checks)."""
    f = np.zeros(3) if force is None else force
    J = jacobian(model, Q, force)
    base = model.solve(Q, f)
    h = np.array([1e-4] * 3 + [1e-3] * 3)
    cols = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = h[k]
        xp = model.solve(Q + e, f, guess=base.guess).tip
        xm = model.solve(Q - e, f, guess=base.guess).tip
        cols.append((xp - xm) / (2 * h[k]))
    Jfd = np.array(cols).T
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=1e-5 * np.abs(J).max())
    C = compliance(model, Q, force)
    hf = 1e-3
    Cfd = np.array([(model.solve(Q, f + hf * e, guess=base.guess).tip
                     - model.solve(Q, f - hf * e, guess=base.guess).tip) / (2 * hf)
                    for e in np.eye(3)]).T
    np.testing.assert_allclose(C, Cfd, rtol=0, atol=1e-5 * np.abs(C).max())


def test_step_size_convergence_study(model):
    """Central differences are flat over two decades of step size (chosen steps in the middle)."""
    sol = model.solve(Q)
    ref_J, ref_C, _ = jacobian_and_compliance(model, Q, sol=sol, method="differences")
    for scale in (0.1, 10.0):
        st = Steps(2e-5 * scale, 2e-4 * scale, 2e-4 * scale)
        J, C, _ = jacobian_and_compliance(model, Q, sol=sol, steps=st, method="differences")
        assert np.abs(J - ref_J).max() < 1e-6 * np.abs(ref_J).max()
        assert np.abs(C - ref_C).max() < 1e-6 * np.abs(ref_C).max()


@pytest.mark.parametrize("force", [np.zeros(3), F])
def test_compliance_symmetric_positive_definite(model, force):
    C = compliance(model, Q, force)
    assert np.abs(C - C.T).max() < 1e-6 * np.abs(C).max()  # Maxwell-Betti reciprocity
    assert np.all(np.linalg.eigvalsh(0.5 * (C + C.T)) > 0)


def test_straight_robot_compliance_is_the_cantilever():
    ell = 0.1
    straight = robot_from_tubes([tube_dict(t, precurvature_per_m=0.0) for t in KHADEM.tubes])
    m = Model(straight)
    q = np.array([*(ell - straight.lengths), 0.3, -0.2, 1.0])
    C = compliance(m, q)
    lateral = ell**3 / (3 * straight.kb.sum())
    np.testing.assert_allclose(np.diag(C)[:2], lateral, rtol=5e-3)
    assert abs(C[2, 2]) < 1e-6 * lateral  # inextensible: no axial compliance
    assert np.abs(C[0, 1]) < 1e-6 * lateral


def test_jacobians_around_by_differences(model):
    """The 13 configurations of the mu derivative by differences (234 solves): the nominal
    one equals the single stencil, and J and C at q +- H/2 e_k, centred, approximate J and C
    at q to first order in H."""
    sol = model.solve(Q)
    J, C, Jp, Cp, Jm, Cm, qp, qm, dq = jacobians_around(model, sol, method="differences")
    J0, C0, _ = jacobian_and_compliance(model, Q, sol=sol, method="differences")
    np.testing.assert_allclose(J, J0, atol=1e-9)
    np.testing.assert_allclose(C, C0, atol=1e-9)
    np.testing.assert_allclose(0.5 * (Cp + Cm).mean(axis=0), C0, atol=1e-3 * np.abs(C0).max())
    np.testing.assert_allclose(0.5 * (Jp + Jm).mean(axis=0), J0, atol=1e-3 * np.abs(J0).max())
    assert Jp.shape == (6, 3, 6) and Cm.shape == (6, 3, 3)
    np.testing.assert_allclose(qp - qm, 2 * np.diag(dq))
