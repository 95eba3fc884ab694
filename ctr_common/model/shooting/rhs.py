"""The right-hand side of the shooting equations and the state at s = 0.

The body-frame equations of the package docstring: the frame slopes (r' = R e3, R' = R [u]x),
the state's slopes in scalars for the residuals-only pass, the base state and the energy stored
behind the entry point. Every helper is inlined into the integrations that call it.
"""

from __future__ import annotations

import math

from numba import njit

from ctr_common.model.shooting.layout import KAPPA, KB, KT, LCURVED, LEN


@njit(nogil=True, inline="always")
def _frame_slopes(R0, R1, R2, R3, R4, R5, R6, R7, R8, ux, uy, uz):
    """r' = R e3 and R' = R [u]x for R row-major (R0..R8) and the curvature u: the slopes of
    r (3) and R (9, row-major). The one definition :func:`integrate` (full state) and
    :func:`shape_from` take them from (inlined, so that it costs no call)."""
    return (R2, R5, R8,
            R1 * uz - R2 * uy, R2 * ux - R0 * uz, R0 * uy - R1 * ux,
            R4 * uz - R5 * uy, R5 * ux - R3 * uz, R3 * uy - R4 * ux,
            R7 * uz - R8 * uy, R8 * ux - R6 * uz, R6 * uy - R7 * ux)


@njit(nogil=True, inline="always")
def _frame_rates(Y, KS, stage, RP, ux, uy, uz):
    """:func:`_frame_slopes` at the stage input Y (r at RP, R row-major after it) into
    KS[stage]."""
    RO = RP + 3
    d = _frame_slopes(Y[RO], Y[RO + 1], Y[RO + 2], Y[RO + 3], Y[RO + 4], Y[RO + 5],
                      Y[RO + 6], Y[RO + 7], Y[RO + 8], ux, uy, uz)
    for j in range(12):
        KS[stage, RP + j] = d[j]


@njit(nogil=True, inline="always")
def _energy_behind(tubes, beta, z):
    """Elastic energy stored behind the entry point (J): torsion of the straight transmission
    and the curved parts held straight by the guide. z (>= n,) the base torsions (1/m)."""
    e0 = 0.0
    for i in range(tubes.shape[0]):
        tip_i = beta[i] + tubes[i, LEN]
        behind = min(max(-(tip_i - tubes[i, LCURVED]), 0.0), tubes[i, LCURVED], -beta[i])
        e0 += 0.5 * tubes[i, KT] * z[i] * z[i] * (-beta[i])
        e0 += 0.5 * tubes[i, KB] * tubes[i, KAPPA] * tubes[i, KAPPA] * behind
    return e0


@njit(nogil=True, inline="always")
def _base_state(tubes, alpha, beta, F, loaded, z, y):
    """The state at s = 0 into y (D,): psi_i(0) = alpha_i - beta_i uz_i(0), uz_i(0) = z_i,
    their cosines and sines, loaded mb(0) = (sum kb z_n, sum kb z_n+1, sum kt_i z_i) and
    fb(0) = Rz(psi_1(0))^T F, r(0) = 0, R(0) = Rz(psi_1(0)) and the energy stored behind the
    entry point; every other entry 0. The one definition :func:`_integrate_n` and
    :func:`_lean_residuals` start from."""
    n = tubes.shape[0]
    MB = 2 * n
    FB = MB + 3
    RO = FB + 6
    EN = RO + 9
    CS = EN + 1
    for j in range(4 * n + 19):
        y[j] = 0.0
    for i in range(n):
        y[i] = alpha[i] - beta[i] * z[i]
        y[n + i] = z[i]
        y[CS + 2 * i] = math.cos(y[i])
        y[CS + 2 * i + 1] = math.sin(y[i])
    c = y[CS]
    s = y[CS + 1]
    if loaded:
        Ksc = 0.0
        for i in range(n):
            Ksc += tubes[i, KB]
        y[MB] = Ksc * z[n]
        y[MB + 1] = Ksc * z[n + 1]
        mz = 0.0
        for i in range(n):
            mz += tubes[i, KT] * z[i]
        y[MB + 2] = mz
        y[FB] = c * F[0] + s * F[1]
        y[FB + 1] = -s * F[0] + c * F[1]
        y[FB + 2] = F[2]
    y[EN] = _energy_behind(tubes, beta, z)
    y[RO] = c
    y[RO + 1] = -s
    y[RO + 3] = s
    y[RO + 4] = c
    y[RO + 8] = 1.0


@njit(nogil=True, inline="always")
def _lean_rhs(loaded, x, on0, on1, on2, w0, w1, w2, g0, g1, g2, invK):
    """:func:`_integrate_n`'s state right-hand side at one stage input, in scalars, for
    :func:`_lean_residuals`. x is the state (psi 3, uz 3, (cos, sin) psi 3 x 2, mb, fb: 18
    scalars, the order of :func:`_lean_residuals`); returns its 18 slopes, then the bundle
    curvature (u_x, u_y). Same operations in the same order."""
    u0, u1, u2, c0, s0, c1, s1, c2, s2, mx, my, mz, fx, fy, fz = x[3:]  # (psi: by cos, sin)
    ct0 = c0 * c0 + s0 * s0
    st0 = s0 * c0 - c0 * s0
    ct1 = c1 * c0 + s1 * s0
    st1 = s1 * c0 - c1 * s0
    ct2 = c2 * c0 + s2 * s0
    st2 = s2 * c0 - c2 * s0
    ux = 0.0
    uy = 0.0
    ux += w0 * ct0
    uy += w0 * st0
    ux += w1 * ct1
    uy += w1 * st1
    ux += w2 * ct2
    uy += w2 * st2
    if loaded:
        ux += mx
        uy += my
    ux *= invK
    uy *= invK
    uz = u0
    dp0 = dv0 = dc0 = ds0 = dp1 = dv1 = dc1 = ds1 = dp2 = dv2 = dc2 = ds2 = 0.0
    if on0:
        dv0 = -g0 * (-st0 * ux + ct0 * uy)
        dp0 = u0
        dc0 = -s0 * u0
        ds0 = c0 * u0
    if on1:
        dv1 = -g1 * (-st1 * ux + ct1 * uy)
        dp1 = u1
        dc1 = -s1 * u1
        ds1 = c1 * u1
    if on2:
        dv2 = -g2 * (-st2 * ux + ct2 * uy)
        dp2 = u2
        dc2 = -s2 * u2
        ds2 = c2 * u2
    dmx = dmy = dmz = dfx = dfy = dfz = 0.0
    if loaded:  # mb' = -u x mb - e3 x fb ;  fb' = -u x fb
        dmx = -(uy * mz - uz * my) + fy
        dmy = -(uz * mx - ux * mz) - fx
        dmz = -(ux * my - uy * mx)
        dfx = -(uy * fz - uz * fy)
        dfy = -(uz * fx - ux * fz)
        dfz = -(ux * fy - uy * fx)
    return (dp0, dp1, dp2, dv0, dv1, dv2, dc0, ds0, dc1, ds1, dc2, ds2,
            dmx, dmy, dmz, dfx, dfy, dfz, ux, uy)
