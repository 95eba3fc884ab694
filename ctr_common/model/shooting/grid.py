"""The integration grid: the segments between transition points and their RK4 steps.

A segment ends at every transition point (a tube's tip, the start of its curved part); each
segment holds a whole number of equal RK4 steps. docs/model.md §3.3.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ctr_common.model.shooting.layout import CACHE, KAPPA, LCURVED, LEN

#: segment bounds closer than this (m) are one bound
MIN_SEGMENT_M = 1e-9
#: RK4 steps a segment takes at least (a short segment still gets a midpoint node)
MIN_STEPS = 2
#: slack (in steps) of the step count's ceiling, so that a length that is a whole number of
#: steps up to round-off does not take one more
STEP_CEIL_SLACK = 1e-9


@njit(cache=CACHE, nogil=True)
def max_points(tip_m: float, step_m: float, n: int) -> int:
    """Upper bound on the number of grid nodes of one integration (see :func:`segments`).

    Parameters
    ----------
    tip_m : float
        Arc length of the tip, beta_1 + L_1 (m).
    step_m : float
        The longest RK4 step (m).
    n : int
        Number of tubes (each adds at most two segments of at least two steps).

    Returns
    -------
    int
        Nodes, the base node included.
    """
    return int(tip_m / step_m) + 4 * n + 4


@njit(cache=CACHE, nogil=True)
def segments(tubes, beta, step_m, steps_override, bounds, steps, present, keff):
    """Cut [0, tip] at every transition point (tube tips, starts of curved parts).

    Parameters
    ----------
    tubes : ndarray, shape (n, 5)
        The tube table (:func:`~ctr_common.model.shooting.layout.tube_table`).
    beta : ndarray, shape (n,)
        Translations (m).
    step_m : float
        The longest RK4 step (m).
    steps_override : ndarray of int64
        A previous solution's grid (RK4 steps per segment): reused if it has exactly nseg
        entries, so that perturbed configurations are integrated on the same grid.
    bounds, steps, present, keff : ndarray
        Filled: bounds (nseg + 1,) arc lengths (m); steps (nseg,) RK4 steps per segment;
        present (nseg, n) the tubes present; keff (nseg, n) their active precurvature (1/m).

    Returns
    -------
    int
        The number of segments nseg.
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
            steps[k] = max(MIN_STEPS, int(math.ceil((b - a) / step_m - STEP_CEIL_SLACK)))  # noqa: RUF046
        mid = 0.5 * (a + b)
        for i in range(n):
            tip = beta[i] + tubes[i, LEN]
            present[k, i] = mid < tip
            curved = present[k, i] and mid > tip - tubes[i, LCURVED]
            keff[k, i] = tubes[i, KAPPA] if curved else 0.0
    return nseg


@njit(cache=CACHE, nogil=True)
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
