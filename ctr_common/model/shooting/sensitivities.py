"""Exact tip sensitivities of solved rows (docs/model.md §4.2), and rows solved with them.

The implicit-function derivative dx/dp = dx/dp|_z - dx/dz (dr/dz)^-1 dr/dp, every factor from the
tangent and parameter rows of one integration.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ctr_common.model.shooting.grid import bound_owners, segments
from ctr_common.model.shooting.integration import integrate
from ctr_common.model.shooting.layout import (
    CACHE,
    CONVERGED,
    I_STATUS,
    KB,
    N_INFO,
    S_DET,
    S_RESID,
    S_USABLE,
    _scratch,
)
from ctr_common.model.shooting.newton import ARMIJO, _newton_step, lu_solve, solve_one

#: a row is tried with one chord step only when its residual is below this multiple of the
#: tolerance: one chord step contracts the residual by about this factor
CHORD_TRY_BELOW = 1e3


@njit(cache=CACHE, nogil=True)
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
    info[S_RESID] = worst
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
    info[S_USABLE] = 1.0 if usable else 0.0
    info[S_DET] = det


@njit(cache=CACHE, nogil=True)
def sensitivities_many(tubes, Q, Fs, Z, step_m, steps_override, tips, J, C, Bo, dz, info):
    """:func:`sensitivity_one` over a batch; row b of every array is configuration b.

    Parameters
    ----------
    tubes : ndarray, shape (n, 5)
        The tube table.
    Q : ndarray, shape (B, 2n)
        Joint values, m (beta) and rad (alpha).
    Fs : ndarray, shape (B, 3)
        Tip forces, N, world frame.
    Z : ndarray, shape (B, n + 2)
        Converged unknowns in the loaded formulation (1/m).
    step_m, steps_override
        As :func:`sensitivity_one`.
    tips, J, C, Bo, dz, info : ndarray
        Filled: tips (B, 3) m, J (B, 3, 2n) m/m | m/rad, C (B, 3, 3) m/N (world frame),
        Bo (B, n + 2, n + 2) dr/dz, dz (B, n + 2, 2n + 3) dz/dp, info (B, N_SENS_INFO)
        (:class:`~ctr_common.model.shooting.layout.SensitivityBuffers`).
    """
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


@njit(cache=CACHE, nogil=True)
def _chord_sensitivities(tubes, q, F, z, step_m, steps_override, tol, max_step, Bchord, tip,
                         J, C, Bo, dz, info, res):
    """The usual row of :func:`solve_sensitivities_many` in two integrations: the residual at
    z, one chord step on ``Bchord``, and :func:`sensitivity_one` at the new iterate, whose
    integration also gives the residual there. True (z updated, the outputs filled) when that
    is what :func:`solve_one` would have converged to: the step accepted and the new residual
    below ``tol`` (or z converged as it was), bit for bit, without solve_one's integration
    that checks the step and its backbone. False otherwise (z unchanged, the outputs possibly
    written by the rejected attempt; the caller solves the row in full). A row whose residual
    at the start is CHORD_TRY_BELOW tol or more is not tried (False after that first
    integration): one chord step contracts the residual by a factor of about that much."""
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
    if not mx < CHORD_TRY_BELOW * tol:  # this row needs more than one chord step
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
    if not (math.isfinite(nt) and nt < (1.0 - ARMIJO) * nrm and mt < tol):
        return False
    for j in range(nz):
        z[j] = zt[j]
    return True


@njit(cache=CACHE, nogil=True)
def solve_sensitivities_many(tubes, Q, Fs, Z, step_m, steps_override, tol, max_iter, max_step,
                             Bchord, tips, J, C, Bo, dz, info, status):
    """Per row: Newton in the loaded formulation from Z[b] (chord steps on ``Bchord`` first,
    as :func:`solve_one`; Z updated in place), nothing recorded, then
    :func:`sensitivity_one` at the solution. status (B,) holds solve_one's status code.

    A row that converges in one chord step, as rows started from a first-order prediction
    do, is solved by :func:`_chord_sensitivities` with the same result bit for bit and one
    integration fewer; any other row by solve_one, after its outputs are set to NaN again,
    as they were before the attempt (a row that fails keeps no value of it). Such a row
    costs one residual integration more than solve_one alone, and one sensitivity integration
    more when its start was near enough to be tried."""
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
            info[b, S_RESID] = math.nan
            info[b, S_USABLE] = 0.0
            info[b, S_DET] = math.nan
