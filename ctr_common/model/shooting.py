"""Compiled core of the mechanics model: RK4 shooting with exact residual Jacobian, and Newton.

This module is the hot loop of :mod:`ctr_common.model.mechanics` and holds no policy: it
integrates the tip-loaded Cosserat equations of docs/model.md §3 over one configuration, and
runs Newton on the shooting unknowns.
Snap detection, continuation and recovery live in ``mechanics``.

Formulation (one mechanism for loaded and unloaded robots)
----------------------------------------------------------
The shooting problem is integrated in *body* coordinates of tube 1's material frame R, so that
the residuals need neither r nor R: with ``mb = R^T m`` (internal moment) and ``fb = R^T F``
(tip force),

    u_xy   = (mb_xy + sum_P kb_i kappa_i (cos th_i, sin th_i)) / sum_P kb_i,  th_i = psi_i - psi_1
    uz_i'  = -(kb_i kappa_i / kt_i) (-sin th_i u_x + cos th_i u_y)        (tubes i in P)
    psi_i' = uz_i
    mb'    = -u x mb - e3 x fb,      fb' = -u x fb,      u = (u_x, u_y, uz_1)

which is docs/model.md's ``m' = -(R e3) x F`` written in the moving frame. r and R
(``r' = R e3``, ``R' = R [u]x``) and the energy serve the shape only: Newton's integrations
leave them out and :func:`shape_from` integrates them afterwards. With F = 0 the moment is zero
everywhere (docs/model.md), mb and fb are not integrated and the unknowns are the n base torsions;
with F != 0 the unknowns are ``uz_1..n(0)`` and ``mb_xy(0) / K`` (K = sum kb, so every unknown and
residual is a curvature in 1/m) and ``mb_z(0) = sum kt_i uz_i(0)``.

The residual Jacobian ``B = d residual / d unknowns`` is exact for the discrete scheme: the tangent
(variational) equations are integrated by the same RK4 steps as the state.

State layout (base state ``y``): psi (n), uz (n), mb (3), fb (3), r (3), R (9, row-major),
elastic energy (1), (cos psi_i, sin psi_i) (2n, integrated so that the loop needs no
trigonometry). Tangent rows hold the first 2n + 6 entries.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import types as nbt

# tube parameter columns
KB, KT, KAPPA, LEN, LCURVED = 0, 1, 2, 3, 4
# status codes of newton()
CONVERGED, MAX_ITER, SINGULAR, LINESEARCH, NONFINITE = 0, 1, 2, 3, 4
STATUS_TEXT = {
    CONVERGED: "converged",
    MAX_ITER: "Newton reached its iteration cap",
    SINGULAR: "residual Jacobian is singular",
    LINESEARCH: "backtracking line search found no decrease",
    NONFINITE: "non-finite residual",
}
# info vector of solve_one()
I_STATUS, I_ITERS, I_RESID, I_DET, I_DETREF, I_ENERGY, I_NPTS, I_NSEG, I_JUMP = range(9)
I_END0 = 9  # I_END0 + i: index of tube i's tip in the recorded grid
N_INFO = 12
MIN_SEGMENT_M = 1e-9

_CACHE = True
# integrate() without parameter rows, and with r, R and the energy integrated (from Python: a
# compiled caller passes its own empty arrays, as a global is a read-only constant there, which
# integrate's signature does not take)
NO_DH = np.empty((0, 0))
NO_U = np.empty((0, 4, 4))


@njit(cache=_CACHE, nogil=True)
def max_points(tip_m: float, step_m: float, n: int) -> int:
    """Upper bound on the number of grid nodes of one integration (see ``segments``)."""
    return int(tip_m / step_m) + 4 * n + 4


@njit(cache=_CACHE, nogil=True)
def segments(tubes, beta, step_m, steps_override, bounds, steps, present, keff):
    """Cut [0, tip] at every transition point; returns the number of segments.

    bounds (nseg+1,) arc lengths (m); steps (nseg,) RK4 steps per segment; present (nseg, n) and
    keff (nseg, n) the tubes present and their active precurvature (1/m). If
    ``steps_override`` has exactly nseg entries (a previous solution's grid) it is reused, so
    that perturbed configurations are integrated on the same grid.
    """
    n = tubes.shape[0]
    pts = np.empty(2 * n + 1)
    m = 0
    pts[m] = 0.0
    m += 1
    for i in range(n):
        tip = beta[i] + tubes[i, LEN]
        cs = tip - tubes[i, LCURVED]
        if cs > 0.0:
            pts[m] = cs
            m += 1
        pts[m] = tip
        m += 1
    srt = np.sort(pts[:m])
    tip1 = beta[0] + tubes[0, LEN]
    nb = 0
    for j in range(m):
        v = srt[j]
        if v > tip1:
            v = tip1
        if v < 0.0:
            v = 0.0  # a tube retracted behind the entry point is never present
        if nb == 0 or v - bounds[nb - 1] > MIN_SEGMENT_M:
            bounds[nb] = v
            nb += 1
    nseg = nb - 1
    use_override = steps_override.shape[0] == nseg
    for k in range(nseg):
        a = bounds[k]
        b = bounds[k + 1]
        if use_override:
            steps[k] = max(1, steps_override[k])  # (Model refuses a grid entry < 1)
        else:
            steps[k] = max(2, int(math.ceil((b - a) / step_m - 1e-9)))  # noqa: RUF046
        mid = 0.5 * (a + b)
        for i in range(n):
            tip = beta[i] + tubes[i, LEN]
            present[k, i] = mid < tip
            curved = present[k, i] and mid > tip - tubes[i, LCURVED]
            keff[k, i] = tubes[i, KAPPA] if curved else 0.0
    return nseg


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


@njit(cache=_CACHE, nogil=True)
def _b_from_tangents(T, n, nz, loaded, Ksc, B):
    """The residual Jacobian B (nz, nz) from the tangent rows T at the tip: distal torsions
    (columns n..2n-1) and, loaded, the tip moment over K (columns 2n, 2n+1)."""
    MB = 2 * n
    for i in range(n):
        for k in range(nz):
            B[i, k] = T[k, n + i]
    if loaded:
        for k in range(nz):
            B[n, k] = T[k, MB] / Ksc
            B[n + 1, k] = T[k, MB + 1] / Ksc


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


@njit(nogil=True, inline="always")
def _stage_input(x, a, q):
    """x + a q over the 18 state scalars of :func:`_lean_residuals` (q may be longer): one RK4
    stage's input, as :func:`_integrate_n` forms it."""
    return (x[0] + a * q[0], x[1] + a * q[1], x[2] + a * q[2],
            x[3] + a * q[3], x[4] + a * q[4], x[5] + a * q[5],
            x[6] + a * q[6], x[7] + a * q[7], x[8] + a * q[8],
            x[9] + a * q[9], x[10] + a * q[10], x[11] + a * q[11],
            x[12] + a * q[12], x[13] + a * q[13], x[14] + a * q[14],
            x[15] + a * q[15], x[16] + a * q[16], x[17] + a * q[17])


@njit(nogil=True, inline="always")
def _rk4_update(x, h6, q1, q2, q3, q4, loaded):
    """x + h/6 (q1 + 2 q2 + 2 q3 + q4) over the 18 state scalars; mb and fb (the last 6)
    only when loaded (unloaded they stay zero, as in :func:`_integrate_n`)."""
    m0, m1, m2, f0, f1, f2 = x[12], x[13], x[14], x[15], x[16], x[17]
    if loaded:
        m0 += h6 * (q1[12] + 2.0 * q2[12] + 2.0 * q3[12] + q4[12])
        m1 += h6 * (q1[13] + 2.0 * q2[13] + 2.0 * q3[13] + q4[13])
        m2 += h6 * (q1[14] + 2.0 * q2[14] + 2.0 * q3[14] + q4[14])
        f0 += h6 * (q1[15] + 2.0 * q2[15] + 2.0 * q3[15] + q4[15])
        f1 += h6 * (q1[16] + 2.0 * q2[16] + 2.0 * q3[16] + q4[16])
        f2 += h6 * (q1[17] + 2.0 * q2[17] + 2.0 * q3[17] + q4[17])
    return (x[0] + h6 * (q1[0] + 2.0 * q2[0] + 2.0 * q3[0] + q4[0]),
            x[1] + h6 * (q1[1] + 2.0 * q2[1] + 2.0 * q3[1] + q4[1]),
            x[2] + h6 * (q1[2] + 2.0 * q2[2] + 2.0 * q3[2] + q4[2]),
            x[3] + h6 * (q1[3] + 2.0 * q2[3] + 2.0 * q3[3] + q4[3]),
            x[4] + h6 * (q1[4] + 2.0 * q2[4] + 2.0 * q3[4] + q4[4]),
            x[5] + h6 * (q1[5] + 2.0 * q2[5] + 2.0 * q3[5] + q4[5]),
            x[6] + h6 * (q1[6] + 2.0 * q2[6] + 2.0 * q3[6] + q4[6]),
            x[7] + h6 * (q1[7] + 2.0 * q2[7] + 2.0 * q3[7] + q4[7]),
            x[8] + h6 * (q1[8] + 2.0 * q2[8] + 2.0 * q3[8] + q4[8]),
            x[9] + h6 * (q1[9] + 2.0 * q2[9] + 2.0 * q3[9] + q4[9]),
            x[10] + h6 * (q1[10] + 2.0 * q2[10] + 2.0 * q3[10] + q4[10]),
            x[11] + h6 * (q1[11] + 2.0 * q2[11] + 2.0 * q3[11] + q4[11]),
            m0, m1, m2, f0, f1, f2)


@njit(nogil=True, inline="always")
def _record_state(rec_x, k, n, x):
    """rec_x[k] = (psi_1..n, uz_1..n, mb) of :func:`_lean_residuals`' state x, as
    :func:`_integrate_n` records a node."""
    rec_x[k, 0] = x[0]
    rec_x[k, n] = x[3]
    if n > 1:
        rec_x[k, 1] = x[1]
        rec_x[k, n + 1] = x[4]
    if n > 2:
        rec_x[k, 2] = x[2]
        rec_x[k, n + 2] = x[5]
    rec_x[k, 2 * n] = x[12]
    rec_x[k, 2 * n + 1] = x[13]
    rec_x[k, 2 * n + 2] = x[14]


@njit(cache=_CACHE, nogil=True, error_model="numpy")
def _lean_residuals(tubes, alpha, beta, F, loaded, z, nseg, bounds, steps, present, keff,
                    record, rec_s, rec_r, rec_x, res, y, U):
    """:func:`integrate`'s residuals-only pass (no tangent rows, r, R and the energy left to
    :func:`shape_from`) with the state in registers: the arithmetic of :func:`_integrate_n`
    operation for operation, so the same residuals, rec_x, U and final ``y`` bit for bit
    (test_mechanics), in 0.55x its time (2.9 against 5.1 us on the default grid).
    integrate's arrays force every stage value through memory; here each of at most 3 tubes'
    psi, uz, cos psi and sin psi, and mb and fb, are scalars (a tube past n is absent: it
    adds exact zeros, as an absent tube does in integrate). Newton's iterates are most of a
    warm solve's integrations. The state is one 18-tuple (:func:`_lean_rhs`' order), which
    the compiler keeps in registers once the helpers are inlined: each stage's input is
    :func:`_stage_input` (the state plus a multiple of the previous stage's slopes) and the
    step :func:`_rk4_update`, as in integrate."""
    n = tubes.shape[0]
    Ksc = 0.0
    for i in range(n):
        Ksc += tubes[i, KB]
    MB = 2 * n
    FB = MB + 3
    CS = 2 * n + 19  # (cos, sin) psi, after psi, uz, mb, fb, r, R and the energy
    _base_state(tubes, alpha, beta, F, loaded, z, y)
    # the state in scalars: tube i's psi p_i, uz u_i, (cos, sin) psi (c_i, s_i); mb, fb
    p0 = y[0]
    u0 = y[n]
    c0 = y[CS]
    s0 = y[CS + 1]
    p1 = u1 = p2 = u2 = s1 = s2 = 0.0
    c1 = c2 = 1.0
    if n > 1:
        p1 = y[1]
        u1 = y[n + 1]
        c1 = y[CS + 2]
        s1 = y[CS + 3]
    if n > 2:
        p2 = y[2]
        u2 = y[n + 2]
        c2 = y[CS + 4]
        s2 = y[CS + 5]
    x = (p0, p1, p2, u0, u1, u2, c0, s0, c1, s1, c2, s2,
         y[MB], y[MB + 1], y[MB + 2], y[FB], y[FB + 1], y[FB + 2])
    npts = 0
    if record:
        _record_state(rec_x, 0, n, x)
        npts = 1
    cap = min(rec_s.shape[0], rec_r.shape[0], rec_x.shape[0])  # as integrate's
    ustep = 0
    for g in range(nseg):
        # integrate's segment constants: kbp (kb if present), w = kbp keff, g = w / kt
        pr0 = present[g, 0]
        pr1 = n > 1 and present[g, 1]
        pr2 = n > 2 and present[g, 2]
        K = 0.0
        if pr0:
            K += tubes[0, KB]
        if pr1:
            K += tubes[1, KB]
        if pr2:
            K += tubes[2, KB]
        kbp0 = tubes[0, KB] if pr0 else 0.0
        kbp1 = tubes[1, KB] if pr1 else 0.0
        kbp2 = tubes[2, KB] if pr2 else 0.0
        w0 = kbp0 * (keff[g, 0] if pr0 else 0.0)
        w1 = kbp1 * (keff[g, 1] if pr1 else 0.0)
        w2 = kbp2 * (keff[g, 2] if pr2 else 0.0)
        g0 = w0 / tubes[0, KT]
        g1 = w1 / tubes[1, KT] if n > 1 else 0.0
        g2 = w2 / tubes[2, KT] if n > 2 else 0.0
        on0 = kbp0 != 0.0
        on1 = kbp1 != 0.0
        on2 = kbp2 != 0.0
        invK = 1.0 / K
        ns = steps[g]
        h = (bounds[g + 1] - bounds[g]) / ns
        a = 0.5 * h
        h6 = h / 6.0
        for _st in range(ns):
            # the four stages, each a call of the same inlined right-hand side; U keeps each
            # stage's (u_x, u_y, u_z(tube 1)) for shape_from (no energy without tangent rows)
            q1 = _lean_rhs(loaded, x, on0, on1, on2, w0, w1, w2, g0, g1, g2, invK)
            U[ustep, 0, 0], U[ustep, 0, 1], U[ustep, 0, 2] = q1[18], q1[19], x[3]
            x2 = _stage_input(x, a, q1)
            q2 = _lean_rhs(loaded, x2, on0, on1, on2, w0, w1, w2, g0, g1, g2, invK)
            U[ustep, 1, 0], U[ustep, 1, 1], U[ustep, 1, 2] = q2[18], q2[19], x2[3]
            x3 = _stage_input(x, a, q2)
            q3 = _lean_rhs(loaded, x3, on0, on1, on2, w0, w1, w2, g0, g1, g2, invK)
            U[ustep, 2, 0], U[ustep, 2, 1], U[ustep, 2, 2] = q3[18], q3[19], x3[3]
            x4 = _stage_input(x, h, q3)
            q4 = _lean_rhs(loaded, x4, on0, on1, on2, w0, w1, w2, g0, g1, g2, invK)
            U[ustep, 3, 0], U[ustep, 3, 1], U[ustep, 3, 2] = q4[18], q4[19], x4[3]
            for stage in range(4):
                U[ustep, stage, 3] = math.nan
            x = _rk4_update(x, h6, q1, q2, q3, q4, loaded)
            ustep += 1
            if record and npts < cap:
                _record_state(rec_x, npts, n, x)
                npts += 1
    # the final state where integrate leaves it, and the residuals
    for i in range(n):
        y[i] = x[i]
        y[n + i] = x[3 + i]
        y[CS + 2 * i] = x[6 + 2 * i]
        y[CS + 2 * i + 1] = x[7 + 2 * i]
    if loaded:
        for j in range(3):
            y[MB + j] = x[12 + j]
            y[FB + j] = x[15 + j]
    for i in range(n):
        res[i] = y[n + i]
    if loaded:
        res[n] = y[MB] / Ksc
        res[n + 1] = y[MB + 1] / Ksc
    return npts


@njit(cache=_CACHE, nogil=True, error_model="numpy")
def _integrate_n(n, tubes, alpha, beta, F, loaded, z, nres, nz, nseg, bounds, steps,
                 present, keff, record, rec_s, rec_r, rec_x, ends, res, B, y, Y, KS, T,
                 TY, TK, npar, DH, U):
    """:func:`integrate` for n tubes, compiled for each n as a constant (a literal argument)."""
    Ksc = 0.0
    for i in range(n):
        Ksc += tubes[i, KB]
    D = 4 * n + 19
    TD = T.shape[1]      # 2n + 6, or 2n + 18 with the r and R rows
    full = 2 * n + 6 < TD
    lean = U.shape[0] > 0 and not full
    # the energy density: in U (lean) only with tangent rows; a residuals-only integration is
    # one of Newton's iterates, and solve_one integrates the tangents at any it keeps
    want_e = nz > 0 or not lean
    nt = nz + npar
    has_dh = npar > 0
    MB = 2 * n
    FB = MB + 3
    RP = FB + 3
    RO = RP + 3
    EN = RO + 9
    CS = EN + 1
    # the state entries integrated: [0, a1) and [b2, D); tangent entries [0, TDa)
    a1 = FB + 3 if loaded else MB
    b2 = CS if lean else RP
    TDa = TD if (loaded or full) else MB
    _base_state(tubes, alpha, beta, F, loaded, z, y)
    c = y[CS]
    s = y[CS + 1]
    # the unknowns' tangent seeds: d psi_i(0) / d z_i = -beta_i, d uz_i(0) / d z_i = 1,
    # loaded d mb(0) / dz as mb(0) above
    for k in range(nt):
        for j in range(TD):
            T[k, j] = 0.0
    for i in range(min(nz, n)):
        T[i, i] = -beta[i]
        T[i, n + i] = 1.0
        if loaded:
            T[i, MB + 2] = tubes[i, KT]
    if loaded:
        if nz == n + 2:
            T[n, MB] = Ksc
            T[n + 1, MB + 1] = Ksc
        # d fb(0) / d psi_1(0) = (fb_y, -fb_x, 0), and d psi_1(0) / d z_0 = -beta_1
        if nz > 0:
            T[0, FB] = y[FB + 1] * (-beta[0])
            T[0, FB + 1] = -y[FB] * (-beta[0])
    if npar > 0:
        # parameter seeds: psi_i(0) = alpha_i - beta_i uz_i(0), fb(0) = Rz(psi_1)^T F
        for i in range(n):
            T[nz + i, i] = -z[i]
            T[nz + n + i, i] = 1.0
        T[nz, FB] = y[FB + 1] * (-z[0])
        T[nz, FB + 1] = -y[FB] * (-z[0])
        T[nz + n, FB] = y[FB + 1]
        T[nz + n, FB + 1] = -y[FB]
        kf = nz + 2 * n
        T[kf, FB] = c
        T[kf, FB + 1] = -s
        T[kf + 1, FB] = s
        T[kf + 1, FB + 1] = c
        T[kf + 2, FB + 2] = 1.0
    if full:
        # R(0) = Rz(psi_1(0)): dR(0) = dRz/dpsi_1 * dpsi_1(0) for every row that moves psi_1
        for k in range(nt):
            d1 = T[k, 0]
            if d1 != 0.0:
                T[k, RO] = -s * d1
                T[k, RO + 1] = -c * d1
                T[k, RO + 3] = c * d1
                T[k, RO + 4] = -s * d1
    npts = 0
    if record:
        if not lean:
            for i in range(n):
                ends[i] = 0
            rec_s[0] = 0.0
            for j in range(3):
                rec_r[0, j] = 0.0
        for j in range(2 * n + 3):
            rec_x[0, j] = y[j]
        npts = 1
    ustep = 0
    cap = min(rec_s.shape[0], rec_r.shape[0], rec_x.shape[0])  # nodes the buffers hold
    # per-segment constants (at most 3 tubes): w_i = kb_i kappa_i, g_i = kb_i kappa_i / kt_i
    w = np.zeros(3)
    gk = np.zeros(3)
    kbp = np.zeros(3)
    ktp = np.zeros(3)
    ke = np.zeros(3)
    cth = np.zeros(3)
    sth = np.zeros(3)
    for g in range(nseg):
        K = 0.0
        for i in range(n):
            if present[g, i]:
                K += tubes[i, KB]
                kbp[i] = tubes[i, KB]
                ktp[i] = tubes[i, KT]
                ke[i] = keff[g, i]
            else:
                kbp[i] = 0.0
                ktp[i] = 0.0
                ke[i] = 0.0
            w[i] = kbp[i] * ke[i]
            gk[i] = w[i] / tubes[i, KT]
        invK = 1.0 / K
        L = bounds[g + 1] - bounds[g]
        ns = steps[g]
        h = L / ns
        for st in range(ns):
            for stage in range(4):
                # stage input
                if stage == 0:
                    for j in range(a1):
                        Y[j] = y[j]
                    for j in range(b2, D):
                        Y[j] = y[j]
                    for k in range(nt):
                        for j in range(TDa):
                            TY[k, j] = T[k, j]
                else:
                    a = h if stage == 3 else 0.5 * h
                    for j in range(a1):
                        Y[j] = y[j] + a * KS[stage - 1, j]
                    for j in range(b2, D):
                        Y[j] = y[j] + a * KS[stage - 1, j]
                    for k in range(nt):
                        for j in range(TDa):
                            TY[k, j] = T[k, j] + a * TK[stage - 1, k, j]
                    if has_dh:
                        ca = 1.0 if stage == 3 else 0.5
                        for k in range(nt):
                            dhk = ca * DH[k, g]
                            if dhk != 0.0:
                                for j in range(TD):
                                    TY[k, j] += dhk * KS[stage - 1, j]
                # ---- right-hand side at Y (see module docstring) ----
                c1 = Y[CS]
                s1 = Y[CS + 1]
                ux = 0.0
                uy = 0.0
                for i in range(n):
                    ci = Y[CS + 2 * i]
                    si = Y[CS + 2 * i + 1]
                    cth[i] = ci * c1 + si * s1
                    sth[i] = si * c1 - ci * s1
                    ux += w[i] * cth[i]
                    uy += w[i] * sth[i]
                if loaded:
                    ux += Y[MB]
                    uy += Y[MB + 1]
                ux *= invK
                uy *= invK
                uz = Y[n]
                e = 0.0
                for i in range(n):
                    uzi = Y[n + i]
                    if kbp[i] != 0.0:
                        uiy = -sth[i] * ux + cth[i] * uy
                        KS[stage, n + i] = -gk[i] * uiy
                        KS[stage, i] = uzi
                        # (cos psi_i, sin psi_i)' = uz_i (-sin, cos): no trigonometry in the loop
                        KS[stage, CS + 2 * i] = -Y[CS + 2 * i + 1] * uzi
                        KS[stage, CS + 2 * i + 1] = Y[CS + 2 * i] * uzi
                        if want_e:
                            dx = cth[i] * ux + sth[i] * uy - ke[i]
                            e += 0.5 * (kbp[i] * (dx * dx + uiy * uiy) + ktp[i] * uzi * uzi)
                    else:
                        KS[stage, n + i] = 0.0
                        KS[stage, i] = 0.0
                        KS[stage, CS + 2 * i] = 0.0
                        KS[stage, CS + 2 * i + 1] = 0.0
                mx = my = mz = fx = fy = fz = 0.0
                if loaded:
                    mx = Y[MB]
                    my = Y[MB + 1]
                    mz = Y[MB + 2]
                    fx = Y[FB]
                    fy = Y[FB + 1]
                    fz = Y[FB + 2]
                    # mb' = -u x mb - e3 x fb ;  fb' = -u x fb
                    KS[stage, MB] = -(uy * mz - uz * my) + fy
                    KS[stage, MB + 1] = -(uz * mx - ux * mz) - fx
                    KS[stage, MB + 2] = -(ux * my - uy * mx)
                    KS[stage, FB] = -(uy * fz - uz * fy)
                    KS[stage, FB + 1] = -(uz * fx - ux * fz)
                    KS[stage, FB + 2] = -(ux * fy - uy * fx)
                elif full:
                    for j in range(6):
                        KS[stage, MB + j] = 0.0
                if lean:
                    U[ustep, stage, 0] = ux
                    U[ustep, stage, 1] = uy
                    U[ustep, stage, 2] = uz
                    U[ustep, stage, 3] = e if want_e else math.nan
                else:
                    _frame_rates(Y, KS, stage, RP, ux, uy, uz)
                    KS[stage, EN] = e
                # ---- tangent (variational) equations ----
                for k in range(nt):
                    dux = 0.0
                    duy = 0.0
                    d0 = TY[k, 0]
                    for i in range(n):
                        dth = TY[k, i] - d0
                        dux -= w[i] * sth[i] * dth
                        duy += w[i] * cth[i] * dth
                    if loaded:
                        dux += TY[k, MB]
                        duy += TY[k, MB + 1]
                    dux *= invK
                    duy *= invK
                    duz = TY[k, n]
                    for i in range(n):
                        if kbp[i] != 0.0:
                            dth = TY[k, i] - d0
                            uix = cth[i] * ux + sth[i] * uy
                            duiy = -dth * uix - sth[i] * dux + cth[i] * duy
                            TK[stage, k, n + i] = -gk[i] * duiy
                            TK[stage, k, i] = TY[k, n + i]
                        else:
                            TK[stage, k, n + i] = 0.0
                            TK[stage, k, i] = 0.0
                    if loaded:
                        tmx = TY[k, MB]
                        tmy = TY[k, MB + 1]
                        tmz = TY[k, MB + 2]
                        tfx = TY[k, FB]
                        tfy = TY[k, FB + 1]
                        tfz = TY[k, FB + 2]
                        TK[stage, k, MB] = -(duy * mz - duz * my) - (uy * tmz - uz * tmy) + tfy
                        TK[stage, k, MB + 1] = -(duz * mx - dux * mz) - (uz * tmx - ux * tmz) - tfx
                        TK[stage, k, MB + 2] = -(dux * my - duy * mx) - (ux * tmy - uy * tmx)
                        TK[stage, k, FB] = -(duy * fz - duz * fy) - (uy * tfz - uz * tfy)
                        TK[stage, k, FB + 1] = -(duz * fx - dux * fz) - (uz * tfx - ux * tfz)
                        TK[stage, k, FB + 2] = -(dux * fy - duy * fx) - (ux * tfy - uy * tfx)
                    elif full:
                        for j in range(6):
                            TK[stage, k, MB + j] = 0.0
                    if full:
                        # r' = R e3 and R' = R [u]x, linearised
                        TK[stage, k, RP] = TY[k, RO + 2]
                        TK[stage, k, RP + 1] = TY[k, RO + 5]
                        TK[stage, k, RP + 2] = TY[k, RO + 8]
                        for r_ in range(3):
                            r0 = Y[RO + 3 * r_]
                            r1 = Y[RO + 3 * r_ + 1]
                            r2 = Y[RO + 3 * r_ + 2]
                            t0 = TY[k, RO + 3 * r_]
                            t1 = TY[k, RO + 3 * r_ + 1]
                            t2 = TY[k, RO + 3 * r_ + 2]
                            TK[stage, k, RO + 3 * r_] = t1 * uz - t2 * uy + r1 * duz - r2 * duy
                            TK[stage, k, RO + 3 * r_ + 1] = t2 * ux - t0 * uz + r2 * dux - r0 * duz
                            TK[stage, k, RO + 3 * r_ + 2] = t0 * uy - t1 * ux + r0 * duy - r1 * dux
            h6 = h / 6.0
            for j in range(a1):
                y[j] += h6 * (KS[0, j] + 2.0 * KS[1, j] + 2.0 * KS[2, j] + KS[3, j])
            for j in range(b2, D):
                y[j] += h6 * (KS[0, j] + 2.0 * KS[1, j] + 2.0 * KS[2, j] + KS[3, j])
            ustep += 1
            for k in range(nt):
                for j in range(TDa):
                    T[k, j] += h6 * (TK[0, k, j] + 2.0 * TK[1, k, j] + 2.0 * TK[2, k, j]
                                     + TK[3, k, j])
                if has_dh:
                    dh6 = DH[k, g] / 6.0
                    if dh6 != 0.0:
                        for j in range(TD):
                            T[k, j] += dh6 * (KS[0, j] + 2.0 * KS[1, j] + 2.0 * KS[2, j]
                                              + KS[3, j])
            if record and npts < cap:
                if not lean:
                    rec_s[npts] = bounds[g] + (st + 1) * h
                    for j in range(3):
                        rec_r[npts, j] = y[RP + j]
                for j in range(2 * n + 3):
                    rec_x[npts, j] = y[j]
                npts += 1
        if record and not lean:
            for i in range(n):
                if abs(beta[i] + tubes[i, LEN] - bounds[g + 1]) <= 2.0 * MIN_SEGMENT_M:
                    ends[i] = npts - 1
    # residuals: distal torsions (frozen since each tube's end) and the tip moment; B only
    # when the tangent rows were integrated (nz == nres)
    for i in range(n):
        res[i] = y[n + i]
    if loaded:
        res[n] = y[MB] / Ksc
        res[n + 1] = y[MB + 1] / Ksc
    if nz != nres:
        return npts
    _b_from_tangents(T, n, nz, loaded, Ksc, B)
    return npts


_F1, _F2, _F3 = nbt.float64[::1], nbt.float64[:, ::1], nbt.float64[:, :, ::1]
_I1, _B2, _BOOL, _INT = nbt.int64[::1], nbt.boolean[:, ::1], nbt.boolean, nbt.int64
# one signature, so that callers passing constants (record=True, nz=0, ...) do not compile more
# versions: each holds a body per tube count (_integrate_n)
_INTEGRATE_SIG = _INT(_F2, _F1, _F1, _F1, _BOOL, _F1, _INT, _INT, _INT, _F1, _I1, _B2, _F2, _BOOL,
                      _F1, _F2, _F2, _I1, _F1, _F2, _F1, _F1, _F2, _F2, _F2, _F3, _INT, _F2, _F3)


@njit(_INTEGRATE_SIG, cache=_CACHE, nogil=True, error_model="numpy")
def integrate(tubes, alpha, beta, F, loaded, z, nres, nz, nseg, bounds, steps, present, keff,
              record, rec_s, rec_r, rec_x, ends, res, B, y, Y, KS, T, TY, TK, npar, DH, U):
    """Integrate one configuration from s = 0 to the tip; fills res (nres,) and B.

    ``nres`` is the number of unknowns (n, or n + 2 when loaded); ``nz`` the number of tangent
    rows integrated: nres for Newton (B filled), 0 for a chord step (residuals only).

    ``npar`` > 0 (only with nz == nres, loaded) adds the 2n + 3 parameter directions
    [beta_1..n, alpha_1..n, F_x, F_y, F_z] as tangent rows nz.. of T, and ``DH`` (nz + npar,
    nseg) holds each row's derivative of every segment's RK4 step h: a beta moves segment
    bounds, so it changes h, and the tangent of the discrete scheme picks up dh times the stage
    slopes (docs/model.md §4.2). With T of width 2n + 18 the tangent rows also carry r and R,
    so that the tip's sensitivity is integrated too; width 2n + 6 (Newton) carries psi, uz, mb,
    fb only.

    With ``record`` the grid nodes are written to rec_s (m), rec_r (world position, m) and rec_x
    (psi, uz, mb per node) and ends[i] is the node of tube i's tip (0 for a tube that does not
    reach past the entry point); returns the number of nodes written (or 0). The final state is left
    in ``y``. Scratch: Y (D,), KS (4, D), T and TY (nz, TD), TK (4, nz, TD).

    Residuals only (``U`` with one row per RK4 step, and T of width 2n + 6): r, R and the
    energy do not enter the residuals or B, so they are not integrated; each stage's bundle
    curvature and energy density are kept in U (steps, 4 stages, (u_x, u_y, u_z, e')) instead
    (e' only with tangent rows, NaN without: a residuals-only integration is one of Newton's
    iterates, and the solve that keeps one integrates the tangents there, for B),
    and :func:`shape_from` integrates them afterwards, for the last integration (the iterate
    kept, when Newton converges), by the same RK4 arithmetic (so bit for bit as if integrated
    here). With ``record`` only rec_x is written then. An unloaded robot integrates neither mb
    and fb (zero) nor their tangents.

    The right-hand side is written out inside the RK4 stage loop (no inner function call but
    the inlined :func:`_frame_rates`): a numba call with array arguments costs a
    reference-count round trip per array, which was three quarters of the run time when the
    right-hand side was a function. The body, :func:`_integrate_n`, is compiled once per tube
    count with n a constant, so that the per-tube loops unroll (a tangent integration takes
    0.56x the time it took with n read at run time).
    """
    n = tubes.shape[0]
    if nz == 0 and npar == 0 and U.shape[0] > 0 and T.shape[1] == 2 * n + 6 and 1 <= n <= 3:
        # residuals only, lean: a Newton iterate, with the state in registers
        return _lean_residuals(tubes, alpha, beta, F, loaded, z, nseg, bounds, steps, present,
                               keff, record, rec_s, rec_r, rec_x, res, y, U)
    if n == 3:
        return _integrate_n(3, tubes, alpha, beta, F, loaded, z, nres, nz, nseg, bounds, steps,
                             present, keff, record, rec_s, rec_r, rec_x, ends, res, B, y, Y,
                             KS, T, TY, TK, npar, DH, U)
    if n == 2:
        return _integrate_n(2, tubes, alpha, beta, F, loaded, z, nres, nz, nseg, bounds, steps,
                             present, keff, record, rec_s, rec_r, rec_x, ends, res, B, y, Y,
                             KS, T, TY, TK, npar, DH, U)
    if n == 1:
        return _integrate_n(1, tubes, alpha, beta, F, loaded, z, nres, nz, nseg, bounds, steps,
                             present, keff, record, rec_s, rec_r, rec_x, ends, res, B, y, Y,
                             KS, T, TY, TK, npar, DH, U)
    raise ValueError("integrate: a design has 1 to 3 tubes")


@njit(cache=_CACHE, nogil=True, error_model="numpy")
def shape_from(tubes, beta, nseg, bounds, steps, U, y, record, rec_s, rec_r, ends):
    """r, R and the energy of the last residuals-only :func:`integrate` (which left their
    initial values in ``y``), from the stage curvatures and energy densities it kept in U.

    The RK4 arithmetic is that of :func:`integrate` on these entries, which no other entry
    depends on, so the result is the same bit for bit; the 13 numbers are held in registers.
    With ``record`` writes rec_s, rec_r and ends as :func:`integrate` does; returns the
    number of nodes (or 0).
    """
    n = tubes.shape[0]
    RP = 2 * n + 6
    RO = RP + 3
    EN = RO + 9
    npts = 0
    if record:
        for i in range(n):
            ends[i] = 0
        rec_s[0] = 0.0
        for j in range(3):
            rec_r[0, j] = 0.0
        npts = 1
    x0, x1, x2 = y[RP], y[RP + 1], y[RP + 2]
    R0, R1, R2 = y[RO], y[RO + 1], y[RO + 2]
    R3, R4, R5 = y[RO + 3], y[RO + 4], y[RO + 5]
    R6, R7, R8 = y[RO + 6], y[RO + 7], y[RO + 8]
    e = y[EN]
    ustep = 0
    cap = min(rec_s.shape[0], rec_r.shape[0])  # as integrate's, whose rec_x is as long
    for g in range(nseg):
        ns = steps[g]
        h = (bounds[g + 1] - bounds[g]) / ns
        a = 0.5 * h
        for st in range(ns):
            k1 = _frame_slopes(R0, R1, R2, R3, R4, R5, R6, R7, R8,
                               U[ustep, 0, 0], U[ustep, 0, 1], U[ustep, 0, 2])
            k2 = _frame_slopes(R0 + a * k1[3], R1 + a * k1[4], R2 + a * k1[5],
                               R3 + a * k1[6], R4 + a * k1[7], R5 + a * k1[8],
                               R6 + a * k1[9], R7 + a * k1[10], R8 + a * k1[11],
                               U[ustep, 1, 0], U[ustep, 1, 1], U[ustep, 1, 2])
            k3 = _frame_slopes(R0 + a * k2[3], R1 + a * k2[4], R2 + a * k2[5],
                               R3 + a * k2[6], R4 + a * k2[7], R5 + a * k2[8],
                               R6 + a * k2[9], R7 + a * k2[10], R8 + a * k2[11],
                               U[ustep, 2, 0], U[ustep, 2, 1], U[ustep, 2, 2])
            k4 = _frame_slopes(R0 + h * k3[3], R1 + h * k3[4], R2 + h * k3[5],
                               R3 + h * k3[6], R4 + h * k3[7], R5 + h * k3[8],
                               R6 + h * k3[9], R7 + h * k3[10], R8 + h * k3[11],
                               U[ustep, 3, 0], U[ustep, 3, 1], U[ustep, 3, 2])
            h6 = h / 6.0
            x0 += h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
            x1 += h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
            x2 += h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
            R0 += h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
            R1 += h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
            R2 += h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
            R3 += h6 * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
            R4 += h6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7])
            R5 += h6 * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8])
            R6 += h6 * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9])
            R7 += h6 * (k1[10] + 2.0 * k2[10] + 2.0 * k3[10] + k4[10])
            R8 += h6 * (k1[11] + 2.0 * k2[11] + 2.0 * k3[11] + k4[11])
            e += h6 * (U[ustep, 0, 3] + 2.0 * U[ustep, 1, 3] + 2.0 * U[ustep, 2, 3]
                       + U[ustep, 3, 3])
            ustep += 1
            if record and npts < cap:
                rec_s[npts] = bounds[g] + (st + 1) * h
                rec_r[npts, 0] = x0
                rec_r[npts, 1] = x1
                rec_r[npts, 2] = x2
                npts += 1
        if record:
            for i in range(n):
                if abs(beta[i] + tubes[i, LEN] - bounds[g + 1]) <= 2.0 * MIN_SEGMENT_M:
                    ends[i] = npts - 1
    y[RP], y[RP + 1], y[RP + 2] = x0, x1, x2
    y[RO], y[RO + 1], y[RO + 2] = R0, R1, R2
    y[RO + 3], y[RO + 4], y[RO + 5] = R3, R4, R5
    y[RO + 6], y[RO + 7], y[RO + 8] = R6, R7, R8
    y[EN] = e
    return npts


@njit(cache=_CACHE, nogil=True, error_model="numpy")
def aligned_b(tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, B, T, TY, TK):
    """B at the aligned, untwisted, unloaded configuration of the same betas, formulation and
    grid: the margin's reference (docs/model.md §3.7). Fills B (nz, nz).

    There the state is uniform along s (psi_i = alpha_1, uz = 0, mb = fb = 0, so that
    th_i = 0 and u = (u_x, 0, 0) with u_x = sum_P kb_i kappa_i / sum_P kb_i per segment), and
    stays so exactly under RK4; r, R and the energy do not enter the tangent rows. So only the
    nz tangent rows are integrated, by the same RK4 steps as :func:`integrate`, with its
    right-hand side linearised at that state: the same B up to round-off (test_mechanics),
    without the state's cost (a third of a warm solve's integrations). Scratch T, TY
    (nz, 2n + 6), TK (4, nz, 2n + 6).
    """
    n = tubes.shape[0]
    if n == 3:
        return _aligned_b_n(3, tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, B,
                            T, TY, TK)
    if n == 2:
        return _aligned_b_n(2, tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, B,
                            T, TY, TK)
    if n == 1:
        return _aligned_b_n(1, tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, B,
                            T, TY, TK)
    raise ValueError("aligned_b: a design has 1 to 3 tubes")


@njit(cache=_CACHE, nogil=True, error_model="numpy")
def _aligned_b_n(n, tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, B, T, TY, TK):
    """:func:`aligned_b` for n tubes, compiled for each n as a constant (a literal argument)."""
    TD = 2 * n + 6
    MB = 2 * n
    FB = MB + 3
    TDa = TD if loaded else MB  # unloaded, the moment and force rows stay zero
    Ksc = 0.0
    for i in range(n):
        Ksc += tubes[i, KB]
    for k in range(nz):
        for j in range(TD):
            T[k, j] = 0.0
    for i in range(n):
        T[i, i] = -beta[i]
        T[i, n + i] = 1.0
        if loaded:
            T[i, MB + 2] = tubes[i, KT]
    if loaded and nz == n + 2:
        T[n, MB] = Ksc
        T[n + 1, MB + 1] = Ksc
    w = np.zeros(3)
    gk = np.zeros(3)
    on = np.zeros(3, dtype=np.bool_)
    for g in range(nseg):
        K = 0.0
        ux = 0.0
        for i in range(n):
            on[i] = present[g, i]
            w[i] = tubes[i, KB] * keff[g, i] if on[i] else 0.0
            gk[i] = w[i] / tubes[i, KT]
            if on[i]:
                K += tubes[i, KB]
            ux += w[i]
        invK = 1.0 / K
        ux *= invK
        ns = steps[g]
        h = (bounds[g + 1] - bounds[g]) / ns
        for _st in range(ns):
            for stage in range(4):
                if stage == 0:
                    for k in range(nz):
                        for j in range(TDa):
                            TY[k, j] = T[k, j]
                else:
                    a = h if stage == 3 else 0.5 * h
                    for k in range(nz):
                        for j in range(TDa):
                            TY[k, j] = T[k, j] + a * TK[stage - 1, k, j]
                for k in range(nz):
                    d0 = TY[k, 0]
                    duy = 0.0
                    for i in range(n):
                        duy += w[i] * (TY[k, i] - d0)
                    if loaded:
                        duy += TY[k, MB + 1]
                    duy *= invK
                    for i in range(n):
                        if on[i]:
                            TK[stage, k, n + i] = -gk[i] * (duy - (TY[k, i] - d0) * ux)
                            TK[stage, k, i] = TY[k, n + i]
                        else:
                            TK[stage, k, n + i] = 0.0
                            TK[stage, k, i] = 0.0
                    if loaded:  # m = f = 0, u = (ux, 0, 0): the moment and force rows
                        TK[stage, k, MB] = TY[k, FB + 1]
                        TK[stage, k, MB + 1] = ux * TY[k, MB + 2] - TY[k, FB]
                        TK[stage, k, MB + 2] = -ux * TY[k, MB + 1]
                        TK[stage, k, FB] = 0.0
                        TK[stage, k, FB + 1] = ux * TY[k, FB + 2]
                        TK[stage, k, FB + 2] = -ux * TY[k, FB + 1]
            h6 = h / 6.0
            for k in range(nz):
                for j in range(TDa):
                    T[k, j] += h6 * (TK[0, k, j] + 2.0 * TK[1, k, j] + 2.0 * TK[2, k, j]
                                     + TK[3, k, j])
    _b_from_tangents(T, n, nz, loaded, Ksc, B)


@njit(cache=_CACHE, nogil=True)
def _scratch(n, rows, width):
    """Work arrays of one integration: state y, stage input Y, stage slopes KS (4, D), tangent
    rows T, TY (rows, width) and their slopes TK (4, rows, width), and the segment arrays
    (bounds, steps, present, keff) that :func:`segments` fills."""
    D = 4 * n + 19
    return (np.empty(D), np.empty(D), np.empty((4, D)), np.empty((rows, width)),
            np.empty((rows, width)), np.empty((4, rows, width)), np.empty(2 * n + 2),
            np.empty(2 * n + 1, dtype=np.int64), np.zeros((2 * n + 1, n), dtype=np.bool_),
            np.zeros((2 * n + 1, n)))


@njit(cache=_CACHE, nogil=True)
def lu_solve(A, b, x, M):
    """Solve the m x m system A x = b by Gaussian elimination with partial pivoting.

    A and b are left unchanged (copied into the scratch M (m, m+1)); returns det(A).
    """
    m = b.shape[0]
    for i in range(m):
        for j in range(m):
            M[i, j] = A[i, j]
        M[i, m] = b[i]
    det = 1.0
    for c in range(m):
        p = c
        best = abs(M[c, c])
        for r in range(c + 1, m):
            if abs(M[r, c]) > best:
                best = abs(M[r, c])
                p = r
        if best == 0.0:
            return 0.0
        if p != c:
            for j in range(m + 1):
                tmp = M[c, j]
                M[c, j] = M[p, j]
                M[p, j] = tmp
            det = -det
        piv = M[c, c]
        det *= piv
        for r in range(c + 1, m):
            f = M[r, c] / piv
            if f != 0.0:
                for j in range(c, m + 1):
                    M[r, j] -= f * M[c, j]
    for i in range(m - 1, -1, -1):
        acc = M[i, m]
        for j in range(i + 1, m):
            acc -= M[i, j] * x[j]
        x[i] = acc / M[i, i]
    return det


@njit(cache=_CACHE, nogil=True)
def _det(A, M):
    m = A.shape[0]
    b = np.zeros(m)
    x = np.zeros(m)
    return lu_solve(A, b, x, M)


@njit(nogil=True, inline="always")
def _newton_step(J, res, nz, max_step, negres, dz, M):
    """The step dz = -J^-1 res, its largest entry capped at ``max_step``; False (dz not
    usable) when J is singular or the step not finite. One definition for :func:`_newton`
    and :func:`_chord_sensitivities`, whose results must agree bit for bit."""
    for j in range(nz):
        negres[j] = -res[j]
    d = lu_solve(J, negres, dz, M)
    if d == 0.0 or not math.isfinite(d):
        return False
    big = 0.0
    for j in range(nz):
        big = max(big, abs(dz[j]))
    if not math.isfinite(big):
        return False
    if big > max_step:
        for j in range(nz):
            dz[j] *= max_step / big
    return True


@njit(cache=_CACHE, nogil=True)
def _newton(tubes, alpha, beta, F, loaded, z, nz, ntan, Bfix, nseg, bounds, steps, present, keff,
            tol, max_iter, max_step, rec_s, rec_r, rec_x, ends, res, B, y, Y, KS, T, TY, TK,
            out3, want_b, U):
    """Damped Newton (ntan == nz: exact B each step) or quasi-Newton from Bfix (ntan == 0).

    Quasi-Newton: residuals only, no tangents; the Jacobian starts as Bfix (a nearby
    solution's exact B; not modified) and takes a Broyden rank-one update after each step.
    With ``want_b`` (the caller needs B at the solution), a step that the last two residuals
    predict to converge (mx^2 / mx_prev < tol: the linear estimate of the next residual is
    below the tolerance) integrates the tangents too: when it converges B is exact at the
    solution with no extra integration, and when it does not the exact B replaces the updated
    one. (A tangent integration costs 4-5 residuals-only ones: with 100 tol, 59 % of the
    bench's warm solves mispredicted once and paid two; with tol, 8.5 % do, and 17 % converge
    unpredicted and pay the tangents at the solution in solve_one.) z is updated in place to
    the last accepted iterate; out3 = (status, iterations, |res|, 1.0 if B is exact at that iterate
    else 0.0); returns the number of recorded nodes. Integrations are residuals-only (see
    :func:`integrate`; U holds the last one's stages for :func:`shape_from`).
    """
    dz = np.empty(nz)
    zt = np.empty(nz)
    M = np.empty((nz, nz + 1))
    negres = np.empty(nz)
    no_dh = np.empty((0, 0))
    quasi = ntan == 0
    J = Bfix.copy() if quasi else B
    rprev = np.empty(nz)
    npts = integrate(tubes, alpha, beta, F, loaded, z, nz, ntan, nseg, bounds, steps, present,
                     keff, True, rec_s, rec_r, rec_x, ends, res, B, y, Y, KS, T, TY, TK, 0, no_dh,
                     U)
    nrm = 0.0
    for j in range(nz):
        nrm += res[j] * res[j]
    nrm = math.sqrt(nrm)
    status = MAX_ITER
    it = 0
    exact = ntan == nz
    mx_prev = -1.0
    while True:
        if not math.isfinite(nrm):
            status = NONFINITE
            break
        mx = 0.0
        for j in range(nz):
            mx = max(mx, abs(res[j]))
        if mx < tol:
            status = CONVERGED
            break
        if it >= max_iter:
            status = MAX_ITER
            break
        it += 1
        tan = ntan
        if quasi and want_b and mx_prev > 0.0 and mx * mx < tol * mx_prev:
            tan = nz  # predicted to converge: B at the solution comes with it
        mx_prev = mx
        if quasi:
            for j in range(nz):
                rprev[j] = res[j]
        if not _newton_step(J, res, nz, max_step, negres, dz, M):
            status = SINGULAR
            break
        t = 1.0
        accepted = False
        for _ls in range(12 if ntan == nz else 1):
            for j in range(nz):
                zt[j] = z[j] + t * dz[j]
            npts = integrate(tubes, alpha, beta, F, loaded, zt, nz, tan, nseg, bounds, steps,
                             present, keff, True, rec_s, rec_r, rec_x, ends, res, B,
                             y, Y, KS, T, TY, TK, 0, no_dh, U)
            nt = 0.0
            for j in range(nz):
                nt += res[j] * res[j]
            nt = math.sqrt(nt)
            if math.isfinite(nt) and nt < (1.0 - 1e-4 * t) * nrm:
                accepted = True
                exact = tan == nz
                nrm = nt
                if quasi and exact:
                    for a in range(nz):
                        for b in range(nz):
                            J[a, b] = B[a, b]
                elif quasi:  # Broyden: J += (dr - J s) s^T / (s^T s), s = t dz
                    ss = 0.0
                    for j in range(nz):
                        ss += (t * dz[j]) ** 2
                    if ss > 0.0:
                        for a in range(nz):
                            u = res[a] - rprev[a]
                            for b in range(nz):
                                u -= J[a, b] * t * dz[b]
                            for b in range(nz):
                                J[a, b] += u * t * dz[b] / ss
                for j in range(nz):
                    z[j] = zt[j]
                break
            t *= 0.5
        if not accepted:
            status = LINESEARCH
            break
    out3[0] = status
    out3[1] = it
    out3[2] = nrm
    out3[3] = 1.0 if exact else 0.0
    return npts


@njit(cache=_CACHE, nogil=True)
def solve_one(tubes, q, F, z, step_m, steps_override, tol, max_iter, max_step, form_loaded,
              Bchord, want_margin, rec_s, rec_r, rec_x, steps_out, tip_R, B_out, info):
    """Newton shooting for one configuration, warm-started from z (updated in place).

    q = [beta (n), alpha (n)] (m, rad); F (3,) world-frame tip force (N). ``form_loaded``
    forces the loaded formulation (n + 2 unknowns) even at F = 0. With ``Bchord`` of the right
    size (a nearby solution's residual Jacobian) chord steps are tried first, integrating no
    tangents, and full Newton only if they fail. Fills info (see I_*), the recorded grid
    (rec_*), the per-segment step counts, the tip frame, B_out (the exact residual Jacobian at
    the solution, when computed) and, with ``want_margin``, the margin ingredients det(B) and
    det(B) at the aligned, unloaded configuration of the same betas (same formulation, grid).
    The energy (info[I_ENERGY]) comes with B: without ``want_margin`` it is NaN when no
    tangents were integrated at the solution.
    """
    n = tubes.shape[0]
    beta = q[:n]
    alpha = q[n:]
    loaded = form_loaded or F[0] != 0.0 or F[1] != 0.0 or F[2] != 0.0
    nz = n + 2 if loaded else n
    TD = 2 * n + 6
    y, Y, KS, T, TY, TK, bounds, steps, present, keff = _scratch(n, nz, TD)
    nseg = segments(tubes, beta, step_m, steps_override, bounds, steps, present, keff)
    info[I_NSEG] = nseg
    nsteps = 0
    for g in range(nseg):
        steps_out[g] = steps[g]
        nsteps += steps[g]
    U = np.empty((max(nsteps, 1), 4, 4))
    res = np.empty(nz)
    B = np.empty((nz, nz))
    ends = np.zeros(n, dtype=np.int64)
    out3 = np.empty(4)
    have_B = False
    status = MAX_ITER
    npts = 0
    z_keep = z[:nz].copy()
    if Bchord.shape[0] == nz and Bchord.shape[1] == nz:
        npts = _newton(tubes, alpha, beta, F, loaded, z, nz, 0, Bchord, nseg, bounds, steps,
                       present, keff, tol, 8, max_step, rec_s, rec_r, rec_x, ends, res, B,
                       y, Y, KS, T, TY, TK, out3, want_margin, U)
        status = int(out3[0])
        have_B = status == CONVERGED and out3[3] == 1.0
        if status != CONVERGED:
            for j in range(nz):
                z[j] = z_keep[j]
    iters = 0
    if status != CONVERGED:
        npts = _newton(tubes, alpha, beta, F, loaded, z, nz, nz, B, nseg, bounds, steps,
                       present, keff, tol, max_iter, max_step, rec_s, rec_r, rec_x, ends, res,
                       B, y, Y, KS, T, TY, TK, out3, True, U)
        status = int(out3[0])
        have_B = True
    if status == CONVERGED and want_margin and not have_B:
        # converged by a step without tangents: one more integration for the exact B at the
        # solution (and the energy density, which residuals-only integrations leave out)
        integrate(tubes, alpha, beta, F, loaded, z, nz, nz, nseg, bounds, steps, present, keff,
                  False, rec_s, rec_r, rec_x, ends, res, B, Y.copy(), Y, KS, T, TY, TK, 0,
                  np.empty((0, 0)), U)
        have_B = True
    npts = shape_from(tubes, beta, nseg, bounds, steps, U, y, True, rec_s, rec_r, ends)
    iters += int(out3[1])
    info[I_STATUS] = status
    info[I_ITERS] = iters
    jump = 0.0
    for j in range(nz):
        jump = max(jump, abs(z[j] - z_keep[j]))
    info[I_JUMP] = jump
    for j in range(nz, z.shape[0]):
        z[j] = 0.0  # unloaded: no tip moment (whatever the start held there)
    info[I_RESID] = out3[2]
    info[I_NPTS] = npts
    for i in range(n):
        info[I_END0 + i] = ends[i]
    info[I_ENERGY] = y[2 * n + 18]
    RO = 2 * n + 9
    for a in range(3):
        for b in range(3):
            tip_R[a, b] = y[RO + 3 * a + b]
    info[I_DET] = math.nan
    info[I_DETREF] = math.nan
    if have_B:
        for a in range(nz):
            for b in range(nz):
                B_out[a, b] = B[a, b]
    if status == CONVERGED and want_margin:
        M = np.empty((nz, nz + 1))
        info[I_DET] = _det(B, M)
        # reference: aligned (all alpha = alpha_1), zero twist, zero load, same grid and form
        Bref = np.empty((nz, nz))
        aligned_b(tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, Bref, T, TY, TK)
        info[I_DETREF] = _det(Bref, M)
    return npts


@njit(cache=_CACHE, nogil=True)
def row_layout(n, mp):
    """Offsets in :func:`solve_row`'s buffer for n tubes and mp recorded nodes: z (n + 2),
    info (N_INFO), the tip frame (9), B ((n + 2)^2; the formulation's nz x nz block first), s
    (mp), r (3 mp), x ((2n + 3) mp); returns the (z, info, R, B, s, r, x) offsets and the
    buffer's size."""
    nz = n + 2
    o_info = nz
    o_R = o_info + N_INFO
    o_B = o_R + 9
    o_s = o_B + nz * nz
    o_r = o_s + mp
    o_x = o_r + 3 * mp
    return 0, o_info, o_R, o_B, o_s, o_r, o_x, o_x + (2 * n + 3) * mp


@njit(cache=_CACHE, nogil=True)
def solve_row(tubes, q, F, z0, step_m, steps_override, tol, max_iter, max_step, form_loaded,
              Bchord, want_margin, mp, buf, steps_out):
    """:func:`solve_one` for one configuration into one buffer, laid out by
    :func:`row_layout` for mp recorded nodes, so that one solve's results are views of one
    array (every array a compiled call returns costs about a microsecond to box). z0 holds
    the n or n + 2 starting unknowns (not modified); B's block is the formulation's
    (nz, nz), contiguous, NaN when not computed; steps_out (3n + 1,) int64: the RK4 steps
    per segment (2n + 1) and each tube's tip node (n, as info[I_END0:])."""
    n = tubes.shape[0]
    nz = n + 2
    loaded = form_loaded or F[0] != 0.0 or F[1] != 0.0 or F[2] != 0.0
    kz = nz if loaded else n
    _o, o_info, o_R, o_B, o_s, o_r, o_x, size = row_layout(n, mp)
    z = buf[:nz]
    for j in range(nz):
        z[j] = z0[j] if j < z0.shape[0] else 0.0
    B = buf[o_B:o_B + kz * kz].reshape((kz, kz))
    for j in range(o_B, o_s):
        buf[j] = math.nan
    info = buf[o_info:o_R]
    solve_one(tubes, q, F, z, step_m, steps_override, tol, max_iter, max_step, form_loaded,
              Bchord, want_margin, buf[o_s:o_r], buf[o_r:o_x].reshape((mp, 3)),
              buf[o_x:size].reshape((mp, 2 * n + 3)), steps_out[:2 * n + 1],
              buf[o_R:o_B].reshape((3, 3)), B, info)
    for i in range(n):
        steps_out[2 * n + 1 + i] = int(info[I_END0 + i])


@njit(cache=_CACHE, nogil=True)
def solve_many(tubes, Q, Fs, Z, step_m, steps_override, tol, max_iter, max_step, form_loaded,
               Bchord, want_margin, rec_s, rec_r, rec_x, steps_out, tip_R, B_out, info):
    """solve_one over a batch: Q (B, 2n), Fs (B, 3), Z (B, n + 2) warm starts (in place)."""
    for b in range(Q.shape[0]):
        solve_one(tubes, Q[b], Fs[b], Z[b], step_m, steps_override, tol, max_iter, max_step,
                  form_loaded, Bchord, want_margin, rec_s[b], rec_r[b], rec_x[b],
                  steps_out[b], tip_R[b], B_out[b], info[b])


@njit(cache=_CACHE, nogil=True)
def residuals_many(tubes, Q, Fs, Z, step_m, steps_override, res_out, tip_out):
    """One integration per row at the given unknowns, no Newton and no tangents: the residuals
    (B, n + 2; loaded formulation) and the tip (B, 3; world frame, m). Q (B, 2n), Fs (B, 3),
    Z (B, n + 2). For Newton on a larger system built on this one (springs: docs/model.md
    §3.8), whose Jacobian is formed by differences of these rows."""
    n = tubes.shape[0]
    nz = n + 2
    TD = 2 * n + 6
    y, Y, KS, T, TY, TK, bounds, steps, present, keff = _scratch(n, 0, TD)
    res = np.empty(nz)
    B = np.empty((nz, nz))
    ends = np.zeros(n, dtype=np.int64)
    rs = np.empty(1)
    rr = np.empty((1, 3))
    rx = np.empty((1, 2 * n + 3))
    no_u = np.empty((0, 4, 4))  # the tip is needed: r integrated with the state
    no_dh = np.empty((0, 0))
    RP = 2 * n + 6
    for b in range(Q.shape[0]):
        beta = Q[b, :n]
        alpha = Q[b, n:]
        nseg = segments(tubes, beta, step_m, steps_override, bounds, steps, present, keff)
        integrate(tubes, alpha, beta, Fs[b], True, Z[b], nz, 0, nseg, bounds, steps, present,
                  keff, False, rs, rr, rx, ends, res, B, y, Y, KS, T, TY, TK, 0, no_dh, no_u)
        for j in range(nz):
            res_out[b, j] = res[j]
        for j in range(3):
            tip_out[b, j] = y[RP + j]


@njit(cache=_CACHE, nogil=True)
def bound_owners(tubes, beta, bounds, nseg, owner):
    """owner[k] = the tube whose base moves segment bound k with it (-1: a fixed bound).

    A bound is the entry point (fixed), a tube's tip ``beta_i + L_i`` or the start of its curved
    part ``beta_i + L_i - Lc_i``; both move one for one with beta_i. Where two tubes' points
    coincide the first one found is taken (the tip is not differentiable there)."""
    n = tubes.shape[0]
    owner[0] = -1
    for k in range(1, nseg + 1):
        v = bounds[k]
        owner[k] = -1
        for i in range(n):
            tip = beta[i] + tubes[i, LEN]
            if abs(v - tip) <= 2.0 * MIN_SEGMENT_M or (
                    tubes[i, LCURVED] > 0.0
                    and abs(v - (tip - tubes[i, LCURVED])) <= 2.0 * MIN_SEGMENT_M):
                owner[k] = i
                break


@njit(cache=_CACHE, nogil=True)
def sensitivity_one(tubes, q, F, z, step_m, steps_override, tip, J, C, Bo, dz, info, res):
    """Tip sensitivities of one solved configuration, one integration (docs/model.md §4.2).

    q (2n,) m/rad, F (3,) N, z (n + 2,) the *converged* unknowns in the loaded formulation, on
    the grid ``steps_override``. With the unknowns z, the parameters p = [beta, alpha, F] and
    the shooting residual r(z, p) = 0, the tip's total derivative is
    dx/dp = dx/dp|_z - dx/dz (dr/dz)^-1 dr/dp; every factor comes from the tangent rows of one
    integration, exact for the discrete scheme. Fills tip (3,) m, J (3, 2n) m/m | m/rad,
    C (3, 3) m/N, Bo (n + 2, n + 2) = dr/dz, dz (n + 2, 2n + 3) = dz/dp (how the unknowns
    move with the parameters: a start for nearby rows), info (3,): the largest residual
    (1/m), 1.0 where the row is usable (finite, dr/dz regular), and det(dr/dz), and res
    (n + 2,) the residuals at z (1/m).
    """
    n = tubes.shape[0]
    nz = n + 2
    npar = 2 * n + 3
    nt = nz + npar
    TD = 2 * n + 18
    RP = 2 * n + 6
    beta = q[:n]
    alpha = q[n:]
    y, Y, KS, T, TY, TK, bounds, steps, present, keff = _scratch(n, nt, TD)
    owner = np.empty(2 * n + 2, dtype=np.int64)
    B = np.empty((nz, nz))
    ends = np.zeros(n, dtype=np.int64)
    rs = np.empty(1)
    rr = np.empty((1, 3))
    rx = np.empty((1, 2 * n + 3))
    M = np.empty((nz, nz + 1))
    rhs = np.empty(nz)
    w = np.empty(nz)
    Ksc = 0.0
    for i in range(n):
        Ksc += tubes[i, KB]
    nseg = segments(tubes, beta, step_m, steps_override, bounds, steps, present, keff)
    bound_owners(tubes, beta, bounds, nseg, owner)
    # a segment's RK4 step h = (b_{g+1} - b_g) / steps_g moves with the tubes owning its bounds
    DH = np.zeros((nt, nseg))
    for g in range(nseg):
        if owner[g + 1] >= 0:
            DH[nz + owner[g + 1], g] += 1.0 / steps[g]
        if owner[g] >= 0:
            DH[nz + owner[g], g] -= 1.0 / steps[g]
    integrate(tubes, alpha, beta, F, True, z, nz, nz, nseg, bounds, steps, present, keff,
              False, rs, rr, rx, ends, res, B, y, Y, KS, T, TY, TK, npar, DH,
              np.empty((0, 4, 4)))  # the r and R tangent rows need r and R at every stage
    worst = 0.0
    for j in range(nz):
        worst = max(worst, abs(res[j]))
    info[0] = worst
    for j in range(3):
        tip[j] = y[RP + j]
    for a in range(nz):
        for b in range(nz):
            Bo[a, b] = B[a, b]
    det = 1.0
    usable = math.isfinite(worst)
    for p in range(npar):
        k = nz + p
        for i in range(n):
            rhs[i] = T[k, n + i]
        rhs[n] = T[k, 2 * n] / Ksc
        rhs[n + 1] = T[k, 2 * n + 1] / Ksc
        det = lu_solve(B, rhs, w, M)
        if det == 0.0 or not math.isfinite(det):
            usable = False
            break
        for j in range(nz):
            dz[j, p] = -w[j]
        for a in range(3):
            acc = T[k, RP + a]
            for j in range(nz):
                acc -= T[j, RP + a] * w[j]
            if p < 2 * n:
                J[a, p] = acc
            else:
                C[a, p - 2 * n] = acc
    info[1] = 1.0 if usable else 0.0
    info[2] = det


@njit(cache=_CACHE, nogil=True)
def sensitivities_many(tubes, Q, Fs, Z, step_m, steps_override, tips, J, C, Bo, dz, info):
    """sensitivity_one over a batch: Q (B, 2n), Fs (B, 3), Z (B, n + 2) converged unknowns;
    fills tips (B, 3), J (B, 3, 2n), C (B, 3, 3), Bo (B, n + 2, n + 2), dz (B, n + 2, 2n + 3),
    info (B, 3)."""
    res = np.empty(tubes.shape[0] + 2)
    for b in range(Q.shape[0]):
        sensitivity_one(tubes, Q[b], Fs[b], Z[b], step_m, steps_override, tips[b], J[b], C[b],
                        Bo[b], dz[b], info[b], res)


@njit(nogil=True, inline="always")
def _norm_and_max(res, nz):
    """(Euclidean norm, largest magnitude) of res[:nz], summed in _newton's order."""
    nrm = 0.0
    mx = 0.0
    for j in range(nz):
        nrm += res[j] * res[j]
        mx = max(mx, abs(res[j]))
    return math.sqrt(nrm), mx


@njit(cache=_CACHE, nogil=True)
def _chord_sensitivities(tubes, q, F, z, step_m, steps_override, tol, max_step, Bchord, tip,
                         J, C, Bo, dz, info, res):
    """The usual row of :func:`solve_sensitivities_many` in two integrations: the residual at
    z, one chord step on ``Bchord``, and :func:`sensitivity_one` at the new iterate, whose
    integration also gives the residual there. True (z updated, the outputs filled) when that
    is what :func:`solve_one` would have converged to: the step accepted and the new residual
    below ``tol`` (or z converged as it was), bit for bit, without solve_one's integration
    that checks the step and its backbone. False otherwise (z unchanged, the outputs possibly
    written by the rejected attempt; the caller solves the row in full). A row whose residual
    at the start is 1e3 tol or more is not tried (False after that first integration): one
    chord step contracts the residual by about 1e-3."""
    n = tubes.shape[0]
    nz = n + 2
    beta = q[:n]
    alpha = q[n:]
    y, Y, KS, T, TY, TK, bounds, steps, present, keff = _scratch(n, nz, 2 * n + 6)
    nseg = segments(tubes, beta, step_m, steps_override, bounds, steps, present, keff)
    nsteps = 0
    for g in range(nseg):
        nsteps += steps[g]
    U = np.empty((max(nsteps, 1), 4, 4))
    B = np.empty((nz, nz))
    ends = np.zeros(n, dtype=np.int64)
    rs = np.empty(1)
    rr = np.empty((1, 3))
    rx = np.empty((1, 2 * n + 3))
    integrate(tubes, alpha, beta, F, True, z, nz, 0, nseg, bounds, steps, present, keff,
              False, rs, rr, rx, ends, res, B, y, Y, KS, T, TY, TK, 0, np.empty((0, 0)), U)
    nrm, mx = _norm_and_max(res, nz)
    if not math.isfinite(nrm):
        return False
    if mx < tol:  # converged where it starts
        sensitivity_one(tubes, q, F, z, step_m, steps_override, tip, J, C, Bo, dz, info, res)
        return True
    if not mx < 1e3 * tol:  # a chord step contracts ~1e-3: this row needs more than one
        return False
    negres = np.empty(nz)
    step = np.empty(nz)
    M = np.empty((nz, nz + 1))
    if not _newton_step(Bchord, res, nz, max_step, negres, step, M):
        return False
    zt = np.empty(nz)
    for j in range(nz):
        zt[j] = z[j] + 1.0 * step[j]  # as _newton's first trial (t = 1)
    sensitivity_one(tubes, q, F, zt, step_m, steps_override, tip, J, C, Bo, dz, info, res)
    nt, mt = _norm_and_max(res, nz)
    if not (math.isfinite(nt) and nt < (1.0 - 1e-4) * nrm and mt < tol):
        return False
    for j in range(nz):
        z[j] = zt[j]
    return True


@njit(cache=_CACHE, nogil=True)
def solve_sensitivities_many(tubes, Q, Fs, Z, step_m, steps_override, tol, max_iter, max_step,
                             Bchord, tips, J, C, Bo, dz, info, status):
    """Per row: Newton in the loaded formulation from Z[b] (chord steps on ``Bchord`` first,
    as :func:`solve_one`; Z updated in place), nothing recorded, then
    :func:`sensitivity_one` at the solution. status (B,) holds solve_one's status code.

    A row that converges in one chord step, as rows started from a first-order prediction
    do, is solved by :func:`_chord_sensitivities` with the same result bit for bit and one
    integration fewer; any other row by solve_one, after its outputs are set to NaN again,
    as they were before the attempt (a row that fails keeps no value of it). Such a row
    costs one residual integration more than before, and one sensitivity integration more
    when its start was near enough to be tried."""
    n = tubes.shape[0]
    nz = n + 2
    chord = Bchord.shape[0] == nz and Bchord.shape[1] == nz
    rs = np.empty(1)
    rr = np.empty((1, 3))
    rx = np.empty((1, 2 * n + 3))
    steps_out = np.empty(2 * n + 1, dtype=np.int64)
    tip_R = np.empty((3, 3))
    B_out = np.empty((n + 2, n + 2))
    sinfo = np.empty(N_INFO)
    res = np.empty(nz)
    for b in range(Q.shape[0]):
        if chord and _chord_sensitivities(tubes, Q[b], Fs[b], Z[b], step_m, steps_override,
                                          tol, max_step, Bchord, tips[b], J[b], C[b], Bo[b],
                                          dz[b], info[b], res):
            status[b] = CONVERGED
            continue
        if chord:  # the attempt may have written them: NaN, as the caller's buffers start
            tips[b, :] = math.nan
            J[b, :, :] = math.nan
            C[b, :, :] = math.nan
            Bo[b, :, :] = math.nan
            dz[b, :, :] = math.nan
        solve_one(tubes, Q[b], Fs[b], Z[b], step_m, steps_override, tol, max_iter, max_step,
                  True, Bchord, False, rs, rr, rx, steps_out, tip_R, B_out, sinfo)
        status[b] = int(sinfo[I_STATUS])
        if status[b] == CONVERGED:
            sensitivity_one(tubes, Q[b], Fs[b], Z[b], step_m, steps_override, tips[b], J[b],
                            C[b], Bo[b], dz[b], info[b], res)
        else:
            info[b, 0] = math.nan
            info[b, 1] = 0.0
            info[b, 2] = math.nan


def tube_table(kb: np.ndarray, kt: np.ndarray, kappa: np.ndarray, length: np.ndarray,
               curved: np.ndarray) -> np.ndarray:
    """Pack tube parameters into the (n, 5) float table the kernels take."""
    return np.ascontiguousarray(np.stack([kb, kt, kappa, length, curved], axis=1), dtype=float)
