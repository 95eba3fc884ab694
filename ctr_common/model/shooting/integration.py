"""RK4 integration of one configuration, with the tangent (variational) rows.

:func:`integrate` is the one entry point: the full pass with tangent rows for B (and parameter
rows for the sensitivities), or the residuals-only pass of :mod:`~ctr_common.model.shooting.lean`.
:func:`aligned_b` integrates only the tangent rows at the aligned configuration (the margin's
reference); :func:`residuals_many` is one integration per row at given unknowns.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba import types as nbt

from ctr_common.model.shooting.grid import MIN_SEGMENT_M, segments
from ctr_common.model.shooting.layout import CACHE, KB, KT, LEN, _scratch
from ctr_common.model.shooting.lean import _lean_residuals
from ctr_common.model.shooting.rhs import _base_state, _frame_rates


@njit(cache=CACHE, nogil=True)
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


@njit(cache=CACHE, nogil=True, error_model="numpy")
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


@njit(_INTEGRATE_SIG, cache=CACHE, nogil=True, error_model="numpy")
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
    reference-count round trip per array. The body, :func:`_integrate_n`, is compiled once per
    tube count with n a constant, so that the per-tube loops unroll. (The costs of both
    choices: docs/benchmarks.md, Mechanics.)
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


@njit(cache=CACHE, nogil=True, error_model="numpy")
def aligned_b(tubes, beta, loaded, nz, nseg, bounds, steps, present, keff, B, T, TY, TK):
    """B at the aligned, untwisted, unloaded configuration of the same betas, formulation and
    grid: the margin's reference (docs/model.md §3.7). Fills B (nz, nz).

    There the state is uniform along s (psi_i = alpha_1, uz = 0, mb = fb = 0, so that
    th_i = 0 and u = (u_x, 0, 0) with u_x = sum_P kb_i kappa_i / sum_P kb_i per segment), and
    stays so exactly under RK4; r, R and the energy do not enter the tangent rows. So only the
    nz tangent rows are integrated, by the same RK4 steps as :func:`integrate`, with its
    right-hand side linearised at that state: the same B up to round-off (test_mechanics),
    without the state's cost. Scratch T, TY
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


@njit(cache=CACHE, nogil=True, error_model="numpy")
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


@njit(cache=CACHE, nogil=True)
def residuals_many(tubes, Q, Fs, Z, step_m, steps_override, res_out, tip_out):
    """One integration per row at the given unknowns, no Newton and no tangents.

    For Newton on a larger system built on this one (springs: docs/model.md §3.8), whose
    Jacobian is formed by differences of these rows.

    Parameters
    ----------
    tubes : ndarray, shape (n, 5)
        The tube table.
    Q : ndarray, shape (B, 2n)
        Joint values, m (beta) and rad (alpha).
    Fs : ndarray, shape (B, 3)
        Tip forces, N, world frame.
    Z : ndarray, shape (B, n + 2)
        Unknowns in the loaded formulation (1/m).
    step_m : float
        The longest RK4 step (m).
    steps_override : ndarray of int64
        A grid to reuse (see :func:`segments`).
    res_out : ndarray, shape (B, n + 2)
        Filled: the shooting residuals (1/m).
    tip_out : ndarray, shape (B, 3)
        Filled: the tip (m, world frame).
    """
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
