"""Compiled core of the mechanics model: RK4 shooting with exact residual Jacobian, and Newton.

This package is the hot loop of :mod:`ctr_common.model.mechanics` and holds no policy: it
integrates the tip-loaded Cosserat equations of docs/model.md §3 over one configuration, and
runs Newton on the shooting unknowns. Snap detection, continuation and recovery live in
``mechanics``. One module per concern:

``layout``         buffer layouts (info vectors, the single-row buffer, batch and sensitivity
                   buffers, work arrays) and the decoders the model reads them with
``grid``           segments between transition points and their RK4 steps
``rhs``            the right-hand side and the state at s = 0
``lean``           the residuals-only integration pass (state in registers) and the shape after it
``integration``    RK4 with the tangent rows (B, parameter rows), the aligned reference B
``newton``         LU, damped Newton, chord / Broyden steps, the row and batch solves
``sensitivities``  exact tip sensitivities (J, C) and rows solved with them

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

State layout: see :mod:`~ctr_common.model.shooting.layout` (the cosines and sines of psi are
integrated so that the loop needs no trigonometry).
"""

from ctr_common.model.shooting.grid import MIN_SEGMENT_M, bound_owners, max_points, segments
from ctr_common.model.shooting.integration import (
    _integrate_n,
    aligned_b,
    integrate,
    residuals_many,
)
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
    KAPPA,
    KB,
    KT,
    LCURVED,
    LEN,
    LINESEARCH,
    MAX_ITER,
    N_INFO,
    N_SENS_INFO,
    NO_DH,
    NO_U,
    NONFINITE,
    S_DET,
    S_RESID,
    S_USABLE,
    SINGULAR,
    STATUS_TEXT,
    BatchBuffers,
    Row,
    RowLayout,
    SensitivityBuffers,
    _scratch,
    filled_b,
    margin,
    row_layout,
    tube_table,
)
from ctr_common.model.shooting.lean import _lean_residuals, shape_from
from ctr_common.model.shooting.newton import lu_solve, solve_many, solve_one, solve_row
from ctr_common.model.shooting.sensitivities import (
    sensitivities_many,
    sensitivity_one,
    solve_sensitivities_many,
)

__all__ = [
    "CACHE", "CONVERGED", "I_DET", "I_DETREF", "I_END0", "I_ENERGY", "I_ITERS", "I_JUMP",
    "I_NPTS", "I_NSEG", "I_RESID", "I_STATUS", "KAPPA", "KB", "KT", "LCURVED", "LEN",
    "LINESEARCH", "MAX_ITER", "MIN_SEGMENT_M", "NONFINITE", "NO_DH", "NO_U", "N_INFO",
    "N_SENS_INFO", "SINGULAR", "STATUS_TEXT", "S_DET", "S_RESID", "S_USABLE", "BatchBuffers",
    "Row", "RowLayout", "SensitivityBuffers", "_integrate_n", "_lean_residuals", "_scratch",
    "aligned_b", "bound_owners", "filled_b", "integrate", "lu_solve", "margin", "max_points",
    "residuals_many", "row_layout", "segments", "sensitivities_many", "sensitivity_one",
    "shape_from", "solve_many", "solve_one", "solve_row", "solve_sensitivities_many",
    "tube_table",
]
