"""Where every number lives in the kernels' buffers, and the decoders the model reads them with.

The kernels write into flat or stacked float arrays: the info vector of a solve (``I_*``), one
row's single buffer (:func:`row_layout`), a batch's stacked buffers, the sensitivity info
(``S_*``) and the work arrays of one integration (:func:`_scratch`). This module is the one place
that knows those offsets: :class:`RowLayout`, :class:`BatchBuffers` and :func:`sensitivity_buffers`
allocate and decode them for :mod:`ctr_common.model.mechanics`.

State layout (base state ``y``): psi (n), uz (n), mb (3), fb (3), r (3), R (9, row-major),
elastic energy (1), (cos psi_i, sin psi_i) (2n). Tangent rows hold the first 2n + 6 entries
(2n + 18 with the r and R rows).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

#: the kernels are cached on disk (numba tracks each cached function's own file only)
CACHE = True

# tube parameter columns of the table the kernels take (tube_table)
KB, KT, KAPPA, LEN, LCURVED = 0, 1, 2, 3, 4
# status codes of a Newton solve (newton._newton, solve_one)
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
# info vector of sensitivity_one(): the largest residual (1/m), 1.0 where the row is usable
# (finite, dr/dz regular), det(dr/dz)
S_RESID, S_USABLE, S_DET = 0, 1, 2
N_SENS_INFO = 3

# integrate() without parameter rows, and with r, R and the energy integrated (from Python: a
# compiled caller passes its own empty arrays, as a global is a read-only constant there, which
# integrate's signature does not take)
NO_DH = np.empty((0, 0))
NO_U = np.empty((0, 4, 4))


@njit(cache=CACHE, nogil=True)
def _scratch(n, rows, width):
    """Work arrays of one integration: state y, stage input Y, stage slopes KS (4, D), tangent
    rows T, TY (rows, width) and their slopes TK (4, rows, width), and the segment arrays
    (bounds, steps, present, keff) that :func:`segments` fills."""
    D = 4 * n + 19
    return (np.empty(D), np.empty(D), np.empty((4, D)), np.empty((rows, width)),
            np.empty((rows, width)), np.empty((4, rows, width)), np.empty(2 * n + 2),
            np.empty(2 * n + 1, dtype=np.int64), np.zeros((2 * n + 1, n), dtype=np.bool_),
            np.zeros((2 * n + 1, n)))


@njit(cache=CACHE, nogil=True)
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


def tube_table(kb: np.ndarray, kt: np.ndarray, kappa: np.ndarray, length: np.ndarray,
               curved: np.ndarray) -> np.ndarray:
    """Pack tube parameters into the float table the kernels take.

    Parameters
    ----------
    kb, kt : ndarray, shape (n,)
        Bending and torsional stiffness E I and G J (N m^2).
    kappa : ndarray, shape (n,)
        Precurvature of the curved parts (1/m).
    length, curved : ndarray, shape (n,)
        Overall and curved lengths (m).

    Returns
    -------
    ndarray, shape (n, 5)
        Columns KB, KT, KAPPA, LEN, LCURVED, C-contiguous.
    """
    return np.ascontiguousarray(np.stack([kb, kt, kappa, length, curved], axis=1), dtype=float)


# ---------------------------------------------------------------------- decoders (Python)
def margin(info) -> float:
    """The stability margin ``det B / det B_aligned`` of one solve.

    Parameters
    ----------
    info : sequence of float
        One row of a solve's info vector (``I_*``), array or list.

    Returns
    -------
    float
        The margin (dimensionless); NaN when it cannot be formed.
    """
    det, ref = float(info[I_DET]), float(info[I_DETREF])
    if not (math.isfinite(det) and math.isfinite(ref)) or ref == 0.0:
        return math.nan
    return det / ref


def filled_b(Bb: np.ndarray, n: int) -> np.ndarray | None:
    """The filled block of one row's (n+2, n+2) B buffer.

    Parameters
    ----------
    Bb : ndarray, shape (n + 2, n + 2)
        The row's B buffer, NaN where the kernel wrote nothing.
    n : int
        Number of tubes.

    Returns
    -------
    ndarray or None
        The (n + 2, n + 2) block (loaded form), the (n, n) block, or None (not computed).
    """
    if math.isnan(Bb[0, 0]):
        return None
    # contiguous, as the kernel's other matrices: a view would compile a second solve_many
    return Bb if not math.isnan(Bb[n + 1, n + 1]) else np.ascontiguousarray(Bb[:n, :n])


class Row(NamedTuple):
    """One configuration's result of a compiled solve: arrays of its own, cut to size.

    Units as :class:`~ctr_common.model.mechanics.Solution`: m, rad, 1/m, N m, J.
    """

    z: np.ndarray          # (n+2,) unknowns
    s: np.ndarray          # (N,) arc length of the recorded nodes
    r: np.ndarray          # (N, 3) backbone
    x: np.ndarray          # (N, 2n+3) psi, uz, mb at the nodes
    steps: np.ndarray      # (nseg,) RK4 steps per segment
    R: np.ndarray          # (3, 3) tip frame
    B: np.ndarray | None   # residual Jacobian at the solution (n or n+2 square; None: not computed)
    info: list             # the info vector (I_*)
    ends: tuple[int, ...]  # node of each tube's tip
    margin: float          # det B / det B_aligned (margin of info)

    @property
    def status(self) -> int:
        """The solve's status code (``CONVERGED``, ...; ``STATUS_TEXT`` names it)."""
        return int(self.info[I_STATUS])

    @property
    def iterations(self) -> int:
        """Newton iterations taken."""
        return int(self.info[I_ITERS])

    @property
    def residual(self) -> float:
        """Norm of the final residuals (1/m)."""
        return self.info[I_RESID]

    @property
    def energy(self) -> float:
        """Elastic energy (J), behind the entry point included."""
        return self.info[I_ENERGY]

    @property
    def jump(self) -> float:
        """Largest change of an unknown from the start (1/m)."""
        return self.info[I_JUMP]


class RowLayout(NamedTuple):
    """Offsets of :func:`row_layout`'s single-row buffer (see :func:`newton.solve_row`)."""

    n: int     # tubes
    mp: int    # recorded nodes the buffer holds
    info: int  # offset of the info vector (N_INFO)
    R: int     # the tip frame (9, row-major)
    B: int     # B ((n + 2)^2; the formulation's nz x nz block first, NaN after it)
    s: int     # arc lengths (mp)
    r: int     # backbone (3 mp)
    x: int     # psi, uz, mb ((2n + 3) mp)
    size: int  # the buffer's length

    @classmethod
    def of(cls, n: int, mp: int) -> RowLayout:
        """The layout for ``n`` tubes and ``mp`` recorded nodes."""
        return cls(n, mp, *row_layout(n, mp)[1:])

    def buffers(self) -> tuple[np.ndarray, np.ndarray]:
        """A new row buffer (size,) and its int64 steps buffer (3n + 1,): the RK4 steps per
        segment (2n + 1), then each tube's tip node (n)."""
        return np.empty(self.size), np.zeros(3 * self.n + 1, dtype=np.int64)

    def decode(self, buf: np.ndarray, steps: np.ndarray) -> Row:
        """The :class:`Row` of a filled buffer (views of ``buf`` and ``steps``)."""
        n = self.n
        o_B = self.B
        info = buf[self.info:self.R].tolist()
        npts = int(info[I_NPTS])
        B = None
        if not math.isnan(buf[o_B]):  # the block the kernel filled, NaN after it
            kz = n if math.isnan(buf[o_B + n * n]) else n + 2
            B = buf[o_B:o_B + kz * kz].reshape(kz, kz)
        o_s, o_r, o_x = self.s, self.r, self.x
        return Row(buf[:n + 2], buf[o_s:o_s + npts], buf[o_r:o_r + 3 * npts].reshape(npts, 3),
                   buf[o_x:o_x + (2 * n + 3) * npts].reshape(npts, 2 * n + 3),
                   steps[:int(info[I_NSEG])], buf[self.R:o_B].reshape(3, 3), B, info,
                   tuple(steps[2 * n + 1:].tolist()), margin(info))


class BatchBuffers(NamedTuple):
    """Buffers of one compiled batch solve (:func:`newton.solve_many`); row b is configuration b.

    ``BatchBuffers.allocate`` makes them; ``outputs()`` are what ``solve_many`` takes after Z.
    """

    Z: np.ndarray      # (B, n+2) unknowns (warm starts in, solutions out)
    s: np.ndarray      # (B, N) arc length of the recorded nodes
    r: np.ndarray      # (B, N, 3) backbone
    x: np.ndarray      # (B, N, 2n+3) psi, uz, mb at the nodes
    steps: np.ndarray  # (B, 2n+1) RK4 steps per segment
    R: np.ndarray      # (B, 3, 3) tip frame
    B: np.ndarray      # (B, n+2, n+2) residual Jacobian at the solution (NaN if not computed)
    info: np.ndarray   # (B, N_INFO)

    @classmethod
    def allocate(cls, Z: np.ndarray, mp: int) -> BatchBuffers:
        """Output buffers for the rows of ``Z`` (B, n+2) with room for ``mp`` nodes each."""
        nb, n = Z.shape[0], Z.shape[1] - 2
        B = np.empty((nb, n + 2, n + 2))
        B.fill(math.nan)
        return cls(Z, np.empty((nb, mp)), np.empty((nb, mp, 3)), np.empty((nb, mp, 2 * n + 3)),
                   np.zeros((nb, 2 * n + 1), dtype=np.int64), np.empty((nb, 3, 3)), B,
                   np.empty((nb, N_INFO)))

    def outputs(self) -> tuple[np.ndarray, ...]:
        """The buffers solve_many fills, in its argument order (s, r, x, steps, R, B, info)."""
        return self[1:]

    def row(self, b: int, n: int) -> Row:
        """Row b as a :class:`Row` (views)."""
        info = self.info[b].tolist()
        npts = int(info[I_NPTS])
        return Row(self.Z[b], self.s[b, :npts], self.r[b, :npts], self.x[b, :npts],
                   self.steps[b, :int(info[I_NSEG])], self.R[b], filled_b(self.B[b], n),
                   info, tuple([int(v) for v in info[I_END0:I_END0 + n]]), margin(info))

    def tips(self) -> np.ndarray:
        """Each row's last recorded node (B, 3), m."""
        last = self.info[:, I_NPTS].astype(np.int64) - 1
        return self.r[np.arange(self.r.shape[0]), last]

    def converged(self) -> np.ndarray:
        """(B,) bool: the row's Newton solve converged."""
        return self.info[:, I_STATUS] == CONVERGED


class SensitivityBuffers(NamedTuple):
    """Buffers of the compiled sensitivity calls (``sensitivities_many``,
    ``solve_sensitivities_many``), NaN until written; row b is configuration b."""

    tips: np.ndarray   # (B, 3) m
    J: np.ndarray      # (B, 3, 2n) dx/dq: m/m (beta), m/rad (alpha)
    C: np.ndarray      # (B, 3, 3) dx/dF, m/N
    B: np.ndarray      # (B, n+2, n+2) dr/dz
    dz: np.ndarray     # (B, n+2, 2n+3) dz/d[beta, alpha, F]
    info: np.ndarray   # (B, N_SENS_INFO), S_*

    @classmethod
    def allocate(cls, nb: int, n: int) -> SensitivityBuffers:
        """NaN-filled buffers for ``nb`` rows of an ``n``-tube robot."""
        return cls(np.full((nb, 3), np.nan), np.full((nb, 3, 2 * n), np.nan),
                   np.full((nb, 3, 3), np.nan), np.full((nb, n + 2, n + 2), np.nan),
                   np.full((nb, n + 2, 2 * n + 3), np.nan), np.full((nb, N_SENS_INFO), np.nan))

    def usable(self, max_residual: float) -> np.ndarray:
        """(B,) bool: the row is usable (dr/dz regular), its largest residual at most
        ``max_residual`` (1/m), and its J and C finite."""
        info, J, C = self.info, self.J, self.C
        return ((info[:, S_USABLE] == 1.0) & (info[:, S_RESID] <= max_residual)
                & np.isfinite(J).all(axis=(1, 2)) & np.isfinite(C).all(axis=(1, 2)))
