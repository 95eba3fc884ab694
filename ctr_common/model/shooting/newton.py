"""Newton on the shooting unknowns: LU, the damped and quasi-Newton (chord, Broyden) iterations,
and the solves of one row or a batch that the model calls.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ctr_common.model.shooting.grid import segments
from ctr_common.model.shooting.integration import aligned_b, integrate
from ctr_common.model.shooting.layout import (
    CACHE,
    CONVERGED,
    I_DET,
    I_DETREF,
    I_END0,
    I_ENERGY,
    I_ITERS,
    I_JUMP,
    I_NPTS,
    I_NSEG,
    I_RESID,
    I_STATUS,
    LINESEARCH,
    MAX_ITER,
    NONFINITE,
    SINGULAR,
    _scratch,
    row_layout,
)
from ctr_common.model.shooting.lean import shape_from

#: backtracking halvings of a full Newton step before the line search gives up
LINE_SEARCH_HALVINGS = 12
#: sufficient decrease of the residual norm a step must make (Armijo factor)
ARMIJO = 1e-4
#: quasi-Newton iterations from a nearby solution's B before falling back to full Newton
CHORD_MAX_ITER = 8


@njit(cache=CACHE, nogil=True)
def lu_solve(A, b, x, M):
    """Solve the m x m system A x = b by Gaussian elimination with partial pivoting.

    Parameters
    ----------
    A : ndarray, shape (m, m)
        Left unchanged.
    b : ndarray, shape (m,)
        Left unchanged.
    x : ndarray, shape (m,)
        The solution, written (not when A is singular).
    M : ndarray, shape (m, m + 1)
        Scratch for the augmented matrix.

    Returns
    -------
    float
        det(A); 0.0 when a pivot is exactly zero (x not written).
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


@njit(cache=CACHE, nogil=True)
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


@njit(cache=CACHE, nogil=True)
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
    one (the threshold's trade: docs/benchmarks.md, Mechanics). z is updated in place to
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
        for _ls in range(LINE_SEARCH_HALVINGS if ntan == nz else 1):
            for j in range(nz):
                zt[j] = z[j] + t * dz[j]
            npts = integrate(tubes, alpha, beta, F, loaded, zt, nz, tan, nseg, bounds, steps,
                             present, keff, True, rec_s, rec_r, rec_x, ends, res, B,
                             y, Y, KS, T, TY, TK, 0, no_dh, U)
            nt = 0.0
            for j in range(nz):
                nt += res[j] * res[j]
            nt = math.sqrt(nt)
            if math.isfinite(nt) and nt < (1.0 - ARMIJO * t) * nrm:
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


@njit(cache=CACHE, nogil=True)
def solve_one(tubes, q, F, z, step_m, steps_override, tol, max_iter, max_step, form_loaded,
              Bchord, want_margin, rec_s, rec_r, rec_x, steps_out, tip_R, B_out, info):
    """Newton shooting for one configuration, warm-started from z.

    With ``Bchord`` of the right size (a nearby solution's residual Jacobian) chord steps are
    tried first, integrating no tangents, and full Newton only if they fail. The energy
    (info[I_ENERGY]) comes with B: without ``want_margin`` it is NaN when no tangents were
    integrated at the solution.

    Parameters
    ----------
    tubes : ndarray, shape (n, 5)
        The tube table.
    q : ndarray, shape (2n,)
        ``[beta (m), alpha (rad)]``.
    F : ndarray, shape (3,)
        Tip force, N, world frame.
    z : ndarray, shape (n + 2,)
        Starting unknowns (1/m), updated in place to the last accepted iterate (the tip moment
        entries zeroed when unloaded).
    step_m : float
        The longest RK4 step (m).
    steps_override : ndarray of int64
        A grid to reuse (see :func:`~ctr_common.model.shooting.grid.segments`).
    tol : float
        Tolerance on the largest residual (1/m).
    max_iter : int
        Newton iteration cap.
    max_step : float
        Cap on a step's largest entry (1/m).
    form_loaded : bool
        Use the loaded formulation (n + 2 unknowns) even at F = 0.
    Bchord : ndarray
        (nz, nz) matrix the quasi-Newton steps start from, or any other shape for none.
    want_margin : bool
        Also form the margin's ingredients: det(B), and det(B) at the aligned, unloaded
        configuration of the same betas (same formulation, grid).
    rec_s, rec_r, rec_x : ndarray
        Filled: the recorded nodes' arc length (m), position (m, world frame) and psi, uz, mb.
    steps_out : ndarray of int64, shape (2n + 1,)
        Filled: RK4 steps per segment.
    tip_R : ndarray, shape (3, 3)
        Filled: the tip frame (world frame).
    B_out : ndarray
        Filled with the exact residual Jacobian at the solution, when computed.
    info : ndarray, shape (N_INFO,)
        Filled: status, iterations, residual, margin ingredients, energy, nodes, ... (I_*).

    Returns
    -------
    int
        The number of recorded nodes.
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
                       present, keff, tol, CHORD_MAX_ITER, max_step, rec_s, rec_r, rec_x, ends,
                       res, B,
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


@njit(cache=CACHE, nogil=True)
def solve_row(tubes, q, F, z0, step_m, steps_override, tol, max_iter, max_step, form_loaded,
              Bchord, want_margin, mp, buf, steps_out):
    """:func:`solve_one` for one configuration into one buffer, so that one solve's results
    are views of one array (every array a compiled call returns costs boxing;
    docs/benchmarks.md). :class:`~ctr_common.model.shooting.layout.RowLayout` decodes it.

    Parameters
    ----------
    tubes, q, F, step_m, steps_override, tol, max_iter, max_step, form_loaded, Bchord, want_margin
        As :func:`solve_one`.
    z0 : ndarray, shape (n,) or (n + 2,)
        Starting unknowns (1/m), not modified.
    mp : int
        Recorded nodes the buffer holds.
    buf : ndarray, shape (size,)
        Filled, laid out by :func:`~ctr_common.model.shooting.layout.row_layout` for mp nodes:
        z, info, the tip frame, B (the formulation's (nz, nz) block, contiguous, NaN when not
        computed), s, r, x.
    steps_out : ndarray of int64, shape (3n + 1,)
        Filled: the RK4 steps per segment (2n + 1) and each tube's tip node (n, as
        info[I_END0:]).
    """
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


@njit(cache=CACHE, nogil=True)
def solve_many(tubes, Q, Fs, Z, step_m, steps_override, tol, max_iter, max_step, form_loaded,
               Bchord, want_margin, rec_s, rec_r, rec_x, steps_out, tip_R, B_out, info):
    """:func:`solve_one` over a batch; row b of every array is configuration b.

    Parameters
    ----------
    tubes : ndarray, shape (n, 5)
        The tube table.
    Q : ndarray, shape (B, 2n)
        Joint values, m (beta) and rad (alpha).
    Fs : ndarray, shape (B, 3)
        Tip forces, N, world frame.
    Z : ndarray, shape (B, n + 2)
        Warm starts (1/m), updated in place to the solutions.
    step_m, steps_override, tol, max_iter, max_step, form_loaded, Bchord, want_margin
        As :func:`solve_one`, shared by the rows.
    rec_s, rec_r, rec_x, steps_out, tip_R, B_out, info : ndarray
        Stacked outputs of :func:`solve_one`, one row per configuration
        (:class:`~ctr_common.model.shooting.layout.BatchBuffers`).
    """
    for b in range(Q.shape[0]):
        solve_one(tubes, Q[b], Fs[b], Z[b], step_m, steps_override, tol, max_iter, max_step,
                  form_loaded, Bchord, want_margin, rec_s[b], rec_r[b], rec_x[b],
                  steps_out[b], tip_R[b], B_out[b], info[b])
