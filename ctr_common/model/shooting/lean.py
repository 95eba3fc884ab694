"""The residuals-only integration pass, with the state in registers, and the shape after it.

:func:`_lean_residuals` is a Newton iterate's integration (no tangent rows; r, R and the energy
left out); :func:`shape_from` integrates r, R and the energy afterwards from the stage
curvatures it kept. Both do the arithmetic of
:func:`~ctr_common.model.shooting.integration.integrate` operation for operation.
"""

from __future__ import annotations

import math

from numba import njit

from ctr_common.model.shooting.grid import MIN_SEGMENT_M
from ctr_common.model.shooting.layout import CACHE, KB, KT, LEN
from ctr_common.model.shooting.rhs import _base_state, _frame_slopes, _lean_rhs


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


@njit(cache=CACHE, nogil=True, error_model="numpy")
def _lean_residuals(tubes, alpha, beta, F, loaded, z, nseg, bounds, steps, present, keff,
                    record, rec_s, rec_r, rec_x, res, y, U):
    """:func:`integrate`'s residuals-only pass (no tangent rows, r, R and the energy left to
    :func:`shape_from`) with the state in registers: the arithmetic of :func:`_integrate_n`
    operation for operation, so the same residuals, rec_x, U and final ``y`` bit for bit
    (test_mechanics), and faster (docs/benchmarks.md, Mechanics).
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


@njit(cache=CACHE, nogil=True, error_model="numpy")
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
