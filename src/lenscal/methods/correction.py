"""MLDC step 1 (paper section 3.3, eq. 12): move the detected corners of one view until every row
and column of the board is straight and every 4 consecutive corners have the template's
cross-ratio.

The problem
-----------
Unknowns: the corrected corners ``q_i`` (the present ones) and, for every row and column line
with at least 2 present corners, its Hesse parameters ``(theta_l, d_l)``, ``a = cos theta``,
``b = sin theta``, so the paper's constraint ``a^2 + b^2 = 1`` holds exactly by construction.
Residuals, unweighted as in the paper:

- ``a_l u_i + b_l v_i + d_l`` for every corner ``i`` on its row line and on its column line
  (eq. 9's sign, ``+d``; see :mod:`lenscal.estimation.invariants`), in pixels;
- ``CR(q_k, q_k+1, q_k+2, q_k+3) - CR_template`` for every 4 consecutive present corners along
  rows and columns (:meth:`Board.quadruples`), dimensionless.

The start is the detected corners and the eqs. 10–11 lines; the minimiser is the project's
Levenberg–Marquardt (:func:`lenscal.estimation.lm.levenberg_marquardt`). A missing (NaN) corner is not an
unknown: its lines use the corners present, its quadruples are skipped, it is NaN in the output.

Parametrisation (an exact change of variables; the objective and its zeros are unchanged)
------------------------------------------------------------------------------------------
A line's offset is measured from the centroid ``(cu, cv)`` of its starting corners:
``a (u - cu) + b (v - cv) + e = 0``, reported as ``d = e - a cu - b cv``.

By default (``parametrisation="offsets"``) a corner whose row and column lines are both
unknowns is represented as ``q_i = X_i + delta_i``: ``X_i`` the intersection of its two current
lines, ``delta_i`` the unknown offset. Its two distances are then exactly ``n_row . delta_i``
and ``n_col . delta_i``, and the cross-ratios depend on the lines through ``X``. The LM's
Moré-scaled damping (per unknown, relative to its own curvature) then damps a line's motion
relative to the *cross-ratio* curvature it has, instead of relative to the far larger
point-to-line curvature of the corners that must follow it. ``parametrisation="points"`` keeps
the corners themselves as the unknowns, literally as the paper writes it.

The LM damping starts at ``lambda0=1`` (the LM default 1e-4 lets the first steps run far along
the weakly determined directions of eq. 12: with corner noise they land on zeros many pixels
away from the detected corners, while the paper intends the zero nearest to them, section 3.4).
The LM stops with status ``"atol"`` once every residual is below ``atol`` (1e-7 px, 1e-7 in
cross-ratio): eq. 12's zeros are singular, its cost decreases only linearly near them, and a
relative cost criterion would iterate long without changing anything that matters.

Measured with ``mldc`` on ``simulate("hard", sigma, rng=...)``, 15 views of 28x40 corners:

=========================  =================  =================  =================
                           sigma 0 (rng=1)    sigma 0.1 (rng=0)  sigma 0.5 (rng=2)
=========================  =================  =================  =================
offsets, lambda0=1         7.1 it, 2.83 px    7.6 it, 2.17 px    7.3 it, 1.66 px
points, lambda0=1e-4       9.9 it, 3.06 px    12.4 it, 2.38 px   33.5 it, 1.84 px
offsets, lambda0=1e-4      4.5 it, 2.78 px    4.7 it, 2.19 px    7.0 it, 7.59 px
=========================  =================  =================  =================

(mean LM iterations per view, then ``field_error`` RMS of the resulting distortion; the last
row moves corners by up to 26 px at sigma 0.5. Re-measured with the CG solver, the default for
the offsets rows: every entry unchanged, and ``linear_solver="banded"`` gives the same field
errors to 4 digits.) The zero set of eq. 12 is not a point (see
below), so each setting stops at a slightly different zero. Measured before the ``max_move``
rule below (``max_move=None``): a few views wander to a far zero (tens of px up to 150 px RMS,
``moved_rms`` shows it) in every setting tried, mostly with 1 px noise (2 px at 70 deg tilt,
the simulator's rule), but also at sigma 0 and 0.5 for some seeds.

Stopping before the corners wander (``max_move``; our rule, not the paper's)
----------------------------------------------------------------------------
The paper relies on the LM to end "in a local minimum closer to initial searching points"
(section 3.4); it gives no stopping rule. Left alone (``max_move=None``), the LM on a wandering
view slides along a flat valley of eq. 12 for up to ``max_iter`` iterations, 50-150 px from the
detected corners, and that view's pairs bias MLDC step 2. ``correct_points`` therefore stops,
with status ``"max_move"`` (``success`` False, the result still usable), at the last accepted
iterate whose corners are within ``max_move`` px RMS of the detected ones; the default
``max_move="auto"`` takes ``max(5 px, 3 x the RMS corner motion of the first accepted LM
step)``. The first step (damped Gauss-Newton from the detected corners) measures how far the
nearest zero of the linearised eq. 12 is: converging views end at 1.1-3.0 times that distance
(measured on every view of ``simulate("hard", sigma, rng=0..4)``, sigma 0 and 1), wandering
ones at 3.6-100 times; the 5 px floor keeps views whose first step is short but whose nearest
zero is a few px away (noise-free views with strong distortion move up to ~3 px). A number
sets a fixed bound in px; ``None`` lets the LM run as the paper writes it. Known limit: a view
that overshoots on its way to a genuine zero (``tests/test_correction.py``: an 8x10 board with a
missing row converges 10.7 px away after reaching 12.8 px; its first step is 4 px) is stopped
early too.

``mldc`` field error (RMS px, :func:`lenscal.evaluation.field_error` against
``sim.camera.distortion``) on ``simulate("hard", sigma, rng=seed)``, seeds 0-6, per seed:

=====  ==============================================  =============================================
sigma  ``max_move=None`` (the LM as the paper)         ``max_move="auto"`` (default)
=====  ==============================================  =============================================
0      2.17 2.83 1.82 11.95 1.49 1.48 1.64; mean 3.34  2.17 2.83 1.82 1.97 1.49 1.48 1.64; mean 1.91
0.5    2.15 2.81 1.66 4.25 16.40 1.43 1.64; mean 4.33  2.15 2.81 1.66 1.89 1.43 1.37 1.64; mean 1.85
1.0    3.06 2.11 8.66 4.01 5.44 7.31 10.62; mean 5.89  2.12 2.96 1.39 1.89 1.50 2.14 2.79; mean 2.11
=====  ==============================================  =============================================

Equal where no view wanders (the rule never triggers there), better where one does, except
sigma 1 seed 1 (2.11 -> 2.96 px: its wandering view happened to help). Also measured at sigma 1
(mean over seeds 0-6): a fixed ``max_move`` of 3 px (seeds 0-4) 2.67, 5 px 2.03, 8 px 2.24;
3 x the first step alone 2.06 (but it also stops converging views at sigma 0, changing their
results slightly), 4 x 2.64; an iteration cap ``max_iter=20`` (seeds 0-2) 3.02 px against 4.61
for 100, worse than 100 on seed 0 (3.42 against 3.06). The default costs one corner unpacking
per LM iteration (~0.1 ms).

Speed
-----
The Jacobian is a ``scipy.sparse`` CSR matrix whose index pattern is built once; each evaluation
fills its values. The LM's linear systems ``(J^T J + lambda D) dx = -g`` (2376 unknowns on a
28x40 view: 2240 corner coordinates, 136 line parameters) are solved by preconditioned
conjugate gradients (:class:`_BlockPCGSolver`, default for the offsets parametrisation). The
preconditioner is exact on the 2x2 block of every corner and on the dense block of all line
parameters. Measured on the normal matrices of ``simulate("hard", 0.5, rng=123)`` along the LM
path: the corner block, scaled by its own 2x2 blocks, has eigenvalues in [0.73, 1.33] at every
iteration (the point-to-line rows dominate it), and all of eq. 12's weak directions (~28 scaled
eigenvalues below 1e-3, down to ``lambda``) live in the line parameters; CG reaches 1e-10 in
5-25 iterations (~12 on average), each a sparse product with the normal matrix. The steps equal
the direct ones to ~1e-9 relative, the corrected corners to < 1e-5 px on converging views (the
same LM path, iteration for iteration). Also tried: Jacobi scaling alone (110 to > 600
iterations) and an approximate Schur complement of the lines through the corners' 2x2 blocks
(half the CG iterations, but its setup costs more than it saves, and it is not positive
definite on the views that wander).

When CG would need more than 50 iterations (it checks the rate after 16; this happens on the
strongly nonlinear views that wander, below), the solve falls back to the direct solver,
:class:`_BandedArrowSolver`, and so do the next 1, 2, 4 or 8 solves while CG keeps failing.
The direct solver orders the unknowns so that the normal matrix is *banded plus a thin
border*: corners line by line along the board's shorter lines (column by column on a 28x40
board), each such line's two parameters in the middle of its corners, the parameters of the
other family (the 28 row lines) last. It factors the banded block with LAPACK's banded
Cholesky (``dpbtrf``; half-bandwidth 203 on 28x40, because a cross-ratio reaches 3 corners
along a row) and eliminates the border by a dense Schur complement; the border's triangular
solve runs blockwise with level-3 BLAS (:func:`_band_upper_solve_t`; ``dtbtrs`` treats the 56
right-hand sides one by one and took longer than the factorisation). Per solve, CPU, on an
idle machine: ~5 ms ``dpbtrf`` + ~3 ms border (was ~7 ms with ``dtbtrs``) + ~1 ms scatter; CG
~2 ms.

Matrix-free LM (the default, ``matrix_free=True``). :func:`correct_points` hands the LM a
matrix-free Jacobian (:class:`_EqJacobian`, the protocol of :mod:`lenscal.estimation.lm`): the LM never
forms ``J^T J`` (scipy's sparse product, conversions and the damping were ~4.4 ms of the ~10 ms
of an LM iteration); CG runs on ``J`` itself, ``J^T (J p) + lambda D p`` (~0.05 ms against
~0.14 ms for the product with the assembled ``J^T J``), the preconditioner's 2x2 corner blocks
and dense line block come from ``J`` (a bincount of the column pairs' products and a sparse
product of the 136 line columns, ~1 ms), and only a fallback to the direct solver assembles the
matrix. The steps are the same to CG's tolerance: the same LM path, the corrected corners within
1e-5 px of the assembled path's on converging views. As a CG iteration is now ~1% of a direct
solve, CG may take up to 200 iterations on ``J`` (``maxit_jacobian``; 50 on an assembled matrix),
which removes most fallbacks on the hard views. ``matrix_free=False`` restores the assembled
path. ``normal_matrix`` of the LM result is not needed here and not formed
(``return_normal=False``).

Measured per view (``simulate("hard", sigma, rng=123)``, 15 views, one BLAS thread, CPU time,
mean (max), ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_correction.py``, on a machine shared
with other jobs, so +-10%; "before" is the direct solver with ``dtbtrs`` for the border, as this
module once was; "assembled" is CG on the LM's ``J^T J``, the default before the matrix-free hook):

=====  ==========  ========  ===============  ================  ===============  ===============
sigma  LM it       before    ``"banded"``     assembled         matrix-free,     default
       (None)                (None)           (None)            ``None``         (``"auto"``)
=====  ==========  ========  ===============  ================  ===============  ===============
0      7.3         ~180 ms   140 (179) ms     85 (116) ms       47 (62) ms       47 (65) ms
0.5    7.5         ~180 ms   135 (180) ms     80 (110) ms       43 (59) ms       51 (75) ms
1.0    20.6        ~440 ms   318 (1506) ms    257 (1553) ms     174 (1198) ms    56 (94) ms
=====  ==========  ========  ===============  ================  ===============  ===============

(``None`` = ``max_move=None``; mean over the three sigmas: 198, 141, 88 and 51 ms. A second run
of the benchmark gave 43 (59), 47 (64) and 67 (107) ms for the default: the load varies.) With the
default, 4 of the 15 views at sigma 1 stop on ``max_move`` (7.7 LM iterations on average, 12 at
most); without it 2 views take 59 and 100 iterations. OpenBLAS's threads hurt badly on a loaded
machine (3x more CPU time in our runs):
:func:`correct_points` therefore limits BLAS to one thread while it solves (through the
optional package ``threadpoolctl`` when installed; else set ``OPENBLAS_NUM_THREADS=1``).
Reusing a factorisation as a CG preconditioner for the next LM iterations does not pay: the
damping changes 30-fold between iterations, and with it the weak directions (CG stalls even
when the matrix changes by 1e-6).

The known problem: eq. 12 does not determine the ideal image
------------------------------------------------------------
Eq. 12 is satisfied exactly (``J_CP = 0``) by every projective image of the grid, an 8-dimensional
family (the paper's section 3.4 says so). But its zero set is strictly larger than the homography
images of the board: straight rows and columns with the template cross-ratios need not be the
image of the board under *one* homography. Two examples:

- rows through one point ``V_r`` and columns through another ``V_c``, each pencil parametrised by
  its own 1-D projective map of the line numbers; a homography image needs, in addition, that both
  pencils send the line at infinity to the line ``V_r V_c``. That is 10 dimensions, not 8
  (``tests/test_correction.py`` builds such a grid and checks that it is a zero of eq. 12 that
  no homography of the board fits).
- all rows and columns tangent to one conic, at conic parameters ``h_C(c)`` and ``h_R(r)``
  (``h`` 1-D projective maps): tangents of a conic cut any tangent in a projective range, so
  every cross-ratio is the template's. 11 dimensions, and the lines are not even concurrent.

Beyond these exact families eq. 12 has a continuum of nearly free directions: smooth
re-spacings of the lines along each other change the cross-ratios only through their third
derivative. So the constraints cannot tell the true ideal image from a nearby warp of it that is
not a homography, and the LM stops at a zero near its start (the distorted corners): each view
keeps part of its distortion as a warp of its own, and the distortion fitted in MLDC step 2 from
these pairs is biased. Measured on the paper's simulation without any noise,
``simulate("hard", 0.0, rng=1)``: ``mldc``'s field error (:func:`lenscal.evaluation.field_error`,
after removing the best homography) is ~2.8 px RMS, while ``hmldc`` (ideal corners constrained to
``H_j p``) recovers the truth to ~1e-11 px; every view's step-1 residual is ~1e-7 or below, so
this is not a convergence failure but a non-unique zero. ``tests/test_correction.py``
demonstrates it. Use ``hmldc`` for accuracy; this module reproduces the paper.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.linalg import blas, lapack

from ..board import Board
from ..errors import InputError
from ..estimation.invariants import check_corners, cross_ratio, fit_lines_hesse
from ..estimation.lm import levenberg_marquardt

__all__ = ["CorrectionResult", "correct_points", "correction_problem", "CorrectionProblem",
           "PARAMETRISATIONS", "LINEAR_SOLVERS"]

PARAMETRISATIONS = ("offsets", "points")
LINEAR_SOLVERS = ("auto", "pcg", "banded")
_MIN_SIN = 1e-2  # a corner whose two lines cross at less than ~0.6 deg is kept as a free point
_MOVE_PX, _MOVE_FACTOR = 5.0, 3.0  # max_move="auto": max(5 px, 3 x the first step's RMS motion)


@dataclass(frozen=True)
class CorrectionResult:
    """Outcome of :func:`correct_points` for one view.

    ``q_corrected`` (N, 2) corrected corners (NaN where the input is NaN); ``lines`` (L, 2)
    ``[theta, d]`` of every board line (rows then columns, as :meth:`Board.lines`; NaN for lines
    with < 2 corners), ``cos(theta) u + sin(theta) v + d = 0``. ``cost`` = 0.5*J_CP at the end
    (the LM's convention; ``initial_cost`` at the start); ``success``/``status``/``message``/
    ``iterations`` from the LM, status ``"atol"`` when every residual fell below ``atol``,
    ``"max_move"`` (success False) when stopped by ``max_move`` before the corners left the
    neighbourhood of the detected ones.
    ``moved_rms`` = RMS distance (px) corrected vs input; ``line_rms`` / ``line_max`` = RMS / largest
    point-to-line distance (px) and ``cross_ratio_rms`` / ``cross_ratio_max`` of CR - CR_template
    at the end; ``factorisations`` of the normal matrix by the direct solver (0 when CG did every
    step) and ``cg_iterations`` of the conjugate-gradient solver; ``seconds`` wall time.
    """

    q_corrected: np.ndarray
    lines: np.ndarray
    success: bool
    status: str
    message: str
    iterations: int
    cost: float
    initial_cost: float
    seconds: float
    moved_rms: float
    line_rms: float
    line_max: float
    cross_ratio_rms: float
    cross_ratio_max: float
    n_points: int
    n_lines: int
    n_quadruples: int
    factorisations: int
    parametrisation: str
    cg_iterations: int = 0


@dataclass(frozen=True, eq=False)
class CorrectionProblem:
    """Eq. 12 for one view as a least-squares problem (built by :func:`correction_problem`).

    ``x0`` the start, ``residual(x, jac)`` the LM callback (``(r, J)`` with J scipy.sparse CSR),
    ``solver`` the linear solver for its normal equations (:class:`_BlockPCGSolver`, whose
    ``direct`` is the :class:`_BandedArrowSolver`, or the latter alone),
    ``unpack(x) -> (q (N, 2), lines (L, 2) [theta, d])``. Residuals: ``n_dist`` point-to-line
    distances (px) first, then ``n_cr`` cross-ratio residuals.
    """

    x0: np.ndarray
    residual: object
    solver: object
    unpack: object
    n_dist: int
    n_cr: int
    n_points: int
    n_lines: int
    parametrisation: str


def _band_upper_solve_t(U, C):
    """``U^-T C`` for ``U`` upper triangular banded (LAPACK band storage ``(kd+1, n)``, Fortran
    order, as ``dpbtrf`` returns it) and a dense ``C`` (n, m), overwriting ``C``.

    LAPACK's ``dtbtrs`` treats the columns of ``C`` one at a time (level-2 BLAS). Here the
    substitution runs over blocks of ``kd`` unknowns with level-3 BLAS: in band storage
    ``U[i, j]`` sits at flat position ``kd + i + kd*j``, so every ``kd x kd`` block of ``U`` is a
    strided view with leading dimension ``kd`` (no copy). A diagonal block is upper triangular
    (``dtrsm``), the block above it lower triangular (``dtrmm``); entries outside the band alias
    other band entries and are never read. About 2-3x faster than ``dtbtrs`` for the border of a
    28x40 view (kd ~ 200, 56 right-hand sides).
    """
    kd, n = U.shape[0] - 1, U.shape[1]
    if kd < 32 or C.shape[1] < 8:  # small problems: the level-2 routine is as good
        W, info = lapack.dtbtrs(U, C, uplo="U", trans="T", overwrite_b=1)
        return W if info == 0 else np.full_like(C, np.nan)
    flat = U.ravel(order="F")
    W = np.asfortranarray(C)
    step = flat.strides[0]
    block = lambda r0, c0, nr, nc: np.lib.stride_tricks.as_strided(
        flat[kd + r0 + kd * c0:], shape=(nr, nc), strides=(step, step * kd), writeable=False)
    for i0 in range(0, n, kd):
        b = min(kd, n - i0)
        rhs = W[i0:i0 + b]
        if i0:
            up = block(i0 - kd, i0, kd, b)  # rows of the previous block, columns of this one
            if b == kd:
                rhs -= blas.dtrmm(1.0, up, W[i0 - kd:i0], side=0, lower=1, trans_a=1)
            else:
                rhs -= np.tril(up).T @ W[i0 - kd:i0]
        W[i0:i0 + b] = blas.dtrsm(1.0, block(i0, i0, b, b), rhs, side=0, lower=0, trans_a=1)
    return W


class _BandedArrowFactor:
    """Cholesky factorisation of a banded-plus-border SPD matrix (see :class:`_BandedArrowSolver`)."""

    def __init__(self, U, W, S_cho, nb):
        self.U, self.W, self.S_cho, self.nb = U, W, S_cho, nb

    def solve(self, b):
        nb, W = self.nb, self.W
        z, _ = lapack.dtbtrs(self.U, b[:nb, None], uplo="U", trans="T")
        z = z[:, 0]
        if W.shape[1]:
            y = scipy.linalg.cho_solve(self.S_cho, b[nb:] - W.T @ z, check_finite=False)
            z = z - W @ y
        else:
            y = np.zeros(0)
        x1, _ = lapack.dtbtrs(self.U, z[:, None], uplo="U", trans="N", overwrite_b=1)
        return np.concatenate([x1[:, 0], y])


class _BandedArrowSolver:
    """Linear solver for the LM: ``A x = b`` with ``A`` symmetric positive definite, banded
    (half-bandwidth ``kd``) on its first ``nb`` unknowns, with a dense border of ``n - nb``.

    ``B = U^T U`` (LAPACK ``dpbtrf``), ``W = U^-T C`` (one multi-right-hand-side ``dtbtrs``),
    Schur complement ``S = E - W^T W`` (dense Cholesky); then ``y = S^-1 (b2 - W^T z)`` with
    ``z = U^-T b1`` and ``x1 = U^-1 (z - W y)``. The scatter of the sparse ``A`` into band
    storage is planned once per sparsity pattern. Returns None when a factorisation fails (the LM
    then raises its damping). ``factorisations`` counts the calls.
    """

    def __init__(self, n, nb, kd):
        self.n, self.nb, self.kd = int(n), int(nb), int(kd)
        self._pattern = None
        self.factorisations = 0

    def _plan(self, A):
        n, nb, kd = self.n, self.nb, self.kd
        nbo = n - nb
        row = A.indices
        col = np.repeat(np.arange(n), np.diff(A.indptr))
        outside = (row < nb) & (col < nb) & (np.abs(row - col) > kd)
        if outside.any():  # cannot happen for the patterns built here; a guard, not a code path
            raise AssertionError("normal matrix entry outside the planned band")
        band = np.nonzero((row <= col) & (col < nb))[0]
        pos_band = (kd + row[band] - col[band]) + (kd + 1) * col[band]  # Fortran order, (kd+1, nb)
        top = np.nonzero((row < nb) & (col >= nb))[0]
        pos_top = row[top] + nb * (col[top] - nb)  # Fortran order, (nb, nbo)
        bot = np.nonzero((row >= nb) & (col >= nb))[0]
        pos_bot = (row[bot] - nb) * nbo + (col[bot] - nb)
        self._pattern = (A.indptr.copy(), A.indices.copy(), band, pos_band, top, pos_top, bot, pos_bot)

    def factor(self, A):
        """Factor ``A`` (sparse, in the solver's unknown order); None if not positive definite."""
        n, nb, kd = self.n, self.nb, self.kd
        nbo = n - nb
        A = A.tocsc() if sp.issparse(A) else sp.csc_matrix(A)
        p = self._pattern
        if p is None or not (np.array_equal(p[0], A.indptr) and np.array_equal(p[1], A.indices)):
            self._plan(A)
            p = self._pattern
        _, _, band, pos_band, top, pos_top, bot, pos_bot = p
        data = A.data
        ab = np.zeros((kd + 1, nb), order="F")
        ab.ravel(order="F")[pos_band] = data[band]
        C = np.zeros((nb, nbo), order="F")
        C.ravel(order="F")[pos_top] = data[top]
        E = np.zeros((nbo, nbo))
        E.ravel()[pos_bot] = data[bot]
        self.factorisations += 1
        U, info = lapack.dpbtrf(ab, lower=0, overwrite_ab=1)
        if info != 0:
            return None
        S_cho = None
        W = C
        if nbo:
            W = _band_upper_solve_t(U, C)
            if not np.all(np.isfinite(W)):
                return None
            try:
                S_cho = scipy.linalg.cho_factor(E - W.T @ W, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                return None
        return _BandedArrowFactor(U, W, S_cho, nb)

    def __call__(self, A, b):
        f = self.factor(A)
        if f is None:
            return None
        x = f.solve(np.asarray(b, float))
        return x if np.all(np.isfinite(x)) else None


class _BlockPCGSolver:
    """Linear solver for the LM: preconditioned conjugate gradients on ``A x = b``, with the
    banded-arrow direct solver as the fallback.

    Every unknown of eq. 12 comes in a pair (a corner's two coordinates or offsets, a line's
    ``(theta, e)``), stored at an even index. The preconditioner is block diagonal: the exact
    2x2 block of every corner pair and the dense block of *all* line parameters (Cholesky, ~136
    on a 28x40 view). Measured on the normal matrices of eq. 12 (``simulate("hard", ...)``):
    after block-Jacobi scaling the corner block has eigenvalues in ~[0.7, 1.4] (the point-to-line
    rows dominate it), and the weak directions of eq. 12 (the ~28 tiny eigenvalues, down to the
    damping ``lambda``) lie in the line parameters, where the preconditioner is exact; CG then
    reaches a relative residual of ``rtol`` (1e-10 in the preconditioner's norm) in ~8-25
    iterations, each one sparse product with ``A``, against one banded factorisation costing as
    much as ~50 of them. The LM steps agree with the direct ones to ~1e-9 relative (the corrected
    corners to < 1e-5 px). When CG would not converge within ``maxit`` iterations (judged from
    its rate after ``maxit // 3``; strongly nonlinear views that wander, see the module
    docstring), the call falls back to :class:`_BandedArrowSolver`, and so do the next 1, 2, 4
    or 8 calls while CG keeps failing (reset by a success).

    ``cg_iterations`` counts CG iterations, ``fallbacks`` the direct solves, ``factorisations``
    the direct solver's factorisations.
    """

    def __init__(self, n, line_vars, direct, *, rtol=1e-10, maxit=50, maxit_jacobian=200):
        self.n = int(n)
        self.line_vars = np.asarray(line_vars, dtype=np.intp)
        self.direct = direct
        self.rtol, self.maxit, self.maxit_jacobian = float(rtol), int(maxit), int(maxit_jacobian)
        self.cg_iterations = 0
        self.fallbacks = 0
        self._skip = 0  # direct solves to do before trying CG again
        self._backoff = 1
        self._pattern = self._jpattern = None
        is_line = np.zeros(self.n // 2, bool)
        is_line[self.line_vars // 2] = True
        self._line_pair = is_line
        # CG needs the pairs aligned at even indices (as correction_problem lays them out)
        self._usable = self.n % 2 == 0 and self.line_vars.size > 0 and \
            self.line_vars.size == 2 * np.unique(self.line_vars // 2).size

    @property
    def factorisations(self):
        return self.direct.factorisations

    def _plan(self, A):
        n = self.n
        col = np.repeat(np.arange(n, dtype=np.int64), np.diff(A.indptr))
        row = A.indices.astype(np.int64)
        key = col * n + row  # sorted: CSC with sorted indices

        def pos(r, c):
            k = c * n + r
            i = np.minimum(np.searchsorted(key, k), key.size - 1)
            return np.where(key[i] == k, i, key.size)  # absent -> the zero appended to the data

        p = np.arange(0, n, 2, dtype=np.int64)
        blocks = np.stack([pos(p, p), pos(p + 1, p), pos(p + 1, p + 1)])
        nl = self.line_vars.size
        loc = np.full(n, -1, dtype=np.int64)
        loc[self.line_vars] = np.arange(nl)
        ll = (loc[row] >= 0) & (loc[col] >= 0)
        self._pattern = (A.indptr.copy(), A.indices.copy(), blocks, np.nonzero(ll)[0],
                         loc[row[ll]] * nl + loc[col[ll]])

    def _try_cg(self):
        """False (and count a skipped attempt) while backing off after a CG failure."""
        if self._skip or not self._usable:
            self._skip = max(self._skip - 1, 0)
            return False
        return True

    def __call__(self, A, b):
        b = np.asarray(b, float)
        if not self._try_cg():
            return self._fallback(A, b)
        A = A.tocsc() if sp.issparse(A) else sp.csc_matrix(A)
        if not A.has_sorted_indices:
            A = A.sorted_indices()
        p = self._pattern
        if p is None or not (np.array_equal(p[0], A.indptr) and np.array_equal(p[1], A.indices)):
            self._plan(A)
            p = self._pattern
        _, _, blocks, ll_pos, ll_flat = p
        data = np.append(A.data, 0.0)
        a, c, e = data[blocks]
        nl = self.line_vars.size
        E = np.zeros(nl * nl)
        E[ll_flat] = data[ll_pos]
        At = A.T  # CSR view of the same (symmetric) data: a faster product than CSC
        return self._cg(lambda d: At @ d, a, c, e, E.reshape(nl, nl), b, lambda: self._fallback(A, b),
                        self.maxit)

    def solve_jacobian(self, jac, damping, b):
        """``(J^T W J + diag(damping)) x = b`` by CG on ``J`` itself (``jac``: a
        :class:`_EqJacobian`): ``J^T (w (J p)) + damping p`` per iteration, the preconditioner's
        blocks from ``J`` (cached per Jacobian); the fallback assembles the matrix."""
        b = np.asarray(b, float)
        damping = np.asarray(damping, float)
        fallback = lambda: self._fallback(jac.damped_normal(damping), b)
        if not self._try_cg():
            return fallback()
        a, c, e, E = jac.blocks(self)
        lv = self.line_vars
        E = E + np.diag(damping[lv])
        a, e = a + damping[0::2], e + damping[1::2]
        J, Jt, w = jac.J, jac.Jt, jac.w
        if w is None:
            matvec = lambda d: Jt @ (J @ d) + damping * d
        else:
            matvec = lambda d: Jt @ (w * (J @ d)) + damping * d
        return self._cg(matvec, a, c, e, E, b, fallback, self.maxit_jacobian)

    def _cg(self, matvec, a, c, e, E, b, fallback, maxit):
        """PCG with the preconditioner of the 2x2 pair blocks ``[[a, c], [c, e]]`` (line pairs'
        entries ignored) and the dense line block ``E`` (overwritten); ``fallback()`` when CG
        fails or would converge too slowly."""
        det = a * e - c * c
        ok = self._line_pair | ((a > 0) & (det > 0))
        E_cho, info = lapack.dpotrf(E, lower=0, clean=0, overwrite_a=1)
        if info != 0 or not ok.all():
            return fallback()
        det = np.where(self._line_pair, 1.0, det)
        i00, i01, i11 = e / det, -c / det, a / det  # the 2x2 inverses (line pairs: overwritten)
        lv = self.line_vars
        z = np.empty(self.n)
        z2 = z.reshape(-1, 2)

        def precondition(r):  # returns the buffer z: use it before the next call
            r2 = r.reshape(-1, 2)
            np.multiply(i00, r2[:, 0], out=z2[:, 0])
            z2[:, 0] += i01 * r2[:, 1]
            np.multiply(i01, r2[:, 0], out=z2[:, 1])
            z2[:, 1] += i11 * r2[:, 1]
            z[lv] = lapack.dpotrs(E_cho, r[lv], lower=0)[0]
            return z

        x = np.zeros(self.n)
        r = b.copy()
        d = precondition(r).copy()
        rz = float(r @ d)
        rz0 = rz
        if not rz0 > 0:  # b = 0 (or an indefinite preconditioner: let the direct solver judge)
            return x if rz0 == 0 and not b.any() else fallback()
        stop = self.rtol * np.sqrt(rz0)
        for it in range(1, maxit + 1):
            if it == max(maxit // 3, 5):
                ratio = rz / rz0
                if not 0 < ratio < 1 or np.log(self.rtol) * it / (0.5 * np.log(ratio)) > maxit:
                    break  # at the rate seen so far CG would not converge within maxit: go direct now
            Ad = matvec(d)
            dAd = float(d @ Ad)
            if not dAd > 0:
                break
            alpha = rz / dAd
            x += alpha * d
            r -= alpha * Ad
            zr = precondition(r)
            rz_new = float(r @ zr)
            if np.sqrt(abs(rz_new)) <= stop:
                self.cg_iterations += it
                self._backoff = 1
                return x if np.all(np.isfinite(x)) else fallback()
            d *= rz_new / rz
            d += zr
            rz = rz_new
        self.cg_iterations += it
        # a hard system for CG: the next ones (same region of eq. 12) likely too; retry CG after
        # 1, 2, 4, 8 direct solves while it keeps failing
        self._skip = self._backoff
        self._backoff = min(2 * self._backoff, 8)
        return fallback()

    def _plan_jacobian(self, J):
        """Positions in a CSR ``J``'s data of what the preconditioner needs: the products of the
        two columns of each pair within a row, and the line columns as a CSR sub-matrix."""
        n = self.n
        rows = np.repeat(np.arange(J.shape[0], dtype=np.int64), np.diff(J.indptr))
        cols = J.indices.astype(np.int64)
        key = rows * n + cols
        order = np.argsort(key, kind="stable")
        skey = key[order]
        even = np.nonzero(cols % 2 == 0)[0]
        k = key[even] + 1
        i = np.minimum(np.searchsorted(skey, k), skey.size - 1)
        hit = skey[i] == k
        ev, od = even[hit], order[i[hit]]
        nl = self.line_vars.size
        loc = np.full(n, -1, dtype=np.int64)
        loc[self.line_vars] = np.arange(nl)
        lpos = np.nonzero(loc[cols] >= 0)[0]
        lptr = np.concatenate([[0], np.cumsum(np.bincount(rows[lpos], minlength=J.shape[0]))])
        self._jpattern = (J.indptr.copy(), J.indices.copy(), rows, ev, od, cols[ev] // 2,
                          lpos, loc[cols[lpos]].astype(np.int32), lptr.astype(np.int32))

    def jacobian_blocks(self, J, w, dA):
        """``(a, c, e, E)`` of ``J^T W J`` for :meth:`solve_jacobian`; ``dA`` its diagonal."""
        p = self._jpattern
        if p is None or not (np.array_equal(p[0], J.indptr) and np.array_equal(p[1], J.indices)):
            self._plan_jacobian(J)
            p = self._jpattern
        _, _, rows, ev, od, pair, lpos, lcol, lptr = p
        prod = J.data[ev] * J.data[od]
        if w is not None:
            prod = prod * w[rows[ev]]
        c = np.bincount(pair, prod, minlength=self.n // 2)
        nl = self.line_vars.size
        JL = sp.csr_matrix((J.data[lpos], lcol, lptr), shape=(J.shape[0], nl))
        JLw = JL if w is None else sp.diags(w) @ JL
        E = np.asarray((JLw.T @ JL).todense())
        return dA[0::2], c, dA[1::2], E

    def _fallback(self, A, b):
        self.fallbacks += 1
        return self.direct(A, b)


class _EqJacobian:
    """Eq. 12's Jacobian (CSR) as a matrix-free Jacobian for :func:`lenscal.estimation.lm.levenberg_marquardt`
    (see its module docstring): ``gradient``, ``damped_solve`` by :meth:`_BlockPCGSolver.solve_jacobian`
    (CG on ``J``, never forming ``J^T J`` unless CG falls back to the direct solver), and
    ``normal_matrix``."""

    def __init__(self, J, solver):
        self.J, self.solver = J, solver
        self.shape = J.shape
        self.Jt = J.T.tocsr()
        self.w = None
        self._blocks = self._normal = None

    def gradient(self, r, w):
        self.w = None if w is None else np.asarray(w, float)
        self._blocks = self._normal = None
        J = self.J
        sq = J.data * J.data
        if self.w is None:
            g = self.Jt @ r
        else:
            g = self.Jt @ (self.w * r)
            sq = sq * np.repeat(self.w, np.diff(J.indptr))
        self._diag = np.bincount(J.indices, sq, minlength=J.shape[1])
        return g, self._diag

    def blocks(self, solver):
        if self._blocks is None:
            self._blocks = solver.jacobian_blocks(self.J, self.w, self._diag)
        return self._blocks

    def normal_matrix(self):
        if self._normal is None:
            Jt = self.Jt if self.w is None else (self.J.T @ sp.diags(self.w)).tocsr()
            self._normal = (Jt @ self.J).tocsc()
        return self._normal

    def damped_normal(self, damping):
        return (self.normal_matrix() + sp.diags(damping)).tocsc()

    def damped_solve(self, damping, b):
        return self.solver.solve_jacobian(self, damping, b)


def _check_inputs(q_distorted, board):
    if not isinstance(board, Board):
        raise InputError(f"`board` must be a lenscal.Board, got {type(board).__name__}")
    q = check_corners(q_distorted, board.size, name="q_distorted")
    valid = np.isfinite(q).all(1)
    if not valid.any():
        raise InputError("`q_distorted` has no detected corners (all rows are NaN)")
    return q, valid


def _csr_pattern(cols, mask):
    """CSR (indices, indptr) of rows with candidate columns ``cols`` (M, K), entries ``mask``."""
    indices = cols[mask].astype(np.int32)
    indptr = np.concatenate([[0], np.cumsum(mask.sum(1))]).astype(np.int32)
    return indices, indptr


def correction_problem(q_distorted, board: Board, *, parametrisation="offsets",
                       linear_solver="auto") -> CorrectionProblem:
    """Build eq. 12 for one view (see the module docstring): start, residual/Jacobian callback,
    structured linear solver (``linear_solver``: "pcg", block-preconditioned conjugate gradients
    with the banded direct solver as fallback, :class:`_BlockPCGSolver`; "banded", the direct
    solver alone, :class:`_BandedArrowSolver`; "auto" (default), "pcg" for the offsets
    parametrisation and "banded" for the points one, where the corners couple to their lines
    too strongly for the preconditioner and CG would only add its failed attempts). Raises
    InputError on a bad shape, an all-NaN view or an unknown ``parametrisation`` ("offsets" or
    "points") or ``linear_solver``."""
    if parametrisation not in PARAMETRISATIONS:
        raise InputError(f"`parametrisation` must be one of {', '.join(PARAMETRISATIONS)}, got {parametrisation!r}")
    if not isinstance(linear_solver, str) or linear_solver not in LINEAR_SOLVERS:
        raise InputError(f"`linear_solver` must be one of {', '.join(LINEAR_SOLVERS)}, got {linear_solver!r}")
    q, valid = _check_inputs(q_distorted, board)
    R, C = board.rows, board.cols
    L = R + C
    grid = np.arange(board.size).reshape(R, C)
    row_of, col_of = np.divmod(np.arange(board.size), C)
    line_r, line_c = row_of, R + col_of  # board line index of each corner's row / column
    # interleaved family: the lines with fewer corners each (columns when R <= C); border: the others
    if R <= C:
        inter, inter_ids, border_ids = grid.T, R + np.arange(C), np.arange(R)
    else:
        inter, inter_ids, border_ids = grid, np.arange(R), R + np.arange(C)
    m_in = valid[inter]
    cnt_in = m_in.sum(1)
    has_in = cnt_in >= 2
    half = cnt_in // 2
    block = 2 * cnt_in + 2 * has_in
    start = np.concatenate([[0], np.cumsum(block)[:-1]])
    rank = np.cumsum(m_in, axis=1) - 1
    slot = start[:, None] + 2 * rank + 2 * (has_in[:, None] & (rank >= half[:, None]))
    pvar = np.full(board.size, -1, dtype=np.intp)
    pvar[inter[m_in]] = slot[m_in]
    lvar = np.full(L, -1, dtype=np.intp)
    lvar[inter_ids[has_in]] = (start + 2 * half)[has_in]
    nb = int(block.sum())
    has_b = valid[grid if R <= C else grid.T].sum(1) >= 2
    lvar[border_ids[has_b]] = nb + 2 * np.arange(int(has_b.sum()))
    n = nb + 2 * int(has_b.sum())
    used = lvar >= 0
    # point-line memberships (present corners on lines with >= 2 corners), rows then columns
    mem_p = np.concatenate([grid.ravel(), grid.T.ravel()])
    mem_l = np.concatenate([line_r[mem_p[:board.size]], line_c[mem_p[board.size:]]])
    keep = valid[mem_p] & used[mem_l]
    mp, ml = mem_p[keep], mem_l[keep]
    Md = mp.size
    quads, cr0 = board.quadruples()
    qk = valid[quads].all(1)
    quads, cr0 = quads[qk], cr0[qk]
    Q = len(quads)
    # starting lines (eqs. 10-11) and the centroids of the centred offsets
    lines0 = fit_lines_hesse(q, board.lines())
    cntl = np.bincount(ml, minlength=L)
    with np.errstate(invalid="ignore", divide="ignore"):
        cu = np.bincount(ml, q[mp, 0], L) / cntl
        cv = np.bincount(ml, q[mp, 1], L) / cntl
    th0 = lines0[used, 0]
    e0 = lines0[used, 1] + np.cos(th0) * cu[used] + np.sin(th0) * cv[used]
    # which corners are offsets from their line intersection
    xmode = np.zeros(board.size, bool)
    if parametrisation == "offsets":
        both = valid & used[line_r] & used[line_c]
        sin_cross = np.abs(np.sin(lines0[line_c, 0] - lines0[line_r, 0]))
        xmode = both & (np.nan_to_num(sin_cross) > _MIN_SIN)
    xi = np.nonzero(xmode)[0]
    lr_x, lc_x = lvar[line_r[xi]], lvar[line_c[xi]]
    cr_u, cr_v, cc_u, cc_v = cu[line_r[xi]], cv[line_r[xi]], cu[line_c[xi]], cv[line_c[xi]]
    nx = xi.size

    def intersections(x):
        """X (nx, 2) of the x-mode corners, and what their Jacobians need."""
        thr, er, thc, ec = x[lr_x], x[lr_x + 1], x[lc_x], x[lc_x + 1]
        ar, br, ac, bc = np.cos(thr), np.sin(thr), np.cos(thc), np.sin(thc)
        hr = ar * cr_u + br * cr_v - er
        hc = ac * cc_u + bc * cc_v - ec
        det = ar * bc - br * ac
        X = np.column_stack([(hr * bc - br * hc) / det, (ar * hc - hr * ac) / det])
        return X, (ar, br, ac, bc, det)

    def corners(x):
        """(N, 2) corrected corners (garbage where not valid) and the x-mode intersection data."""
        qq = np.zeros((board.size, 2))
        pv_ok = pvar >= 0
        qq[pv_ok, 0] = x[pvar[pv_ok]]
        qq[pv_ok, 1] = x[pvar[pv_ok] + 1]
        aux = None
        if nx:
            X, aux = intersections(x)
            qq[xi] += X
            aux = (X,) + aux
        return qq, aux

    x0 = np.zeros(n)
    pv = pvar[valid]
    x0[pv] = q[valid, 0]
    x0[pv + 1] = q[valid, 1]
    lv = lvar[used]
    x0[lv] = th0
    x0[lv + 1] = e0
    if nx:
        X0, _ = intersections(x0)
        x0[pvar[xi]] -= X0[:, 0]
        x0[pvar[xi] + 1] -= X0[:, 1]

    # --- fixed sparsity pattern. Distance rows: [du, dv, theta_l, e_l] (e_l absent in x-mode).
    pp, lp = pvar[mp], lvar[ml]
    xm_d = xmode[mp]
    cols_d = np.column_stack([pp, pp + 1, lp, lp + 1])
    mask_d = np.ones((Md, 4), bool)
    mask_d[:, 3] = ~xm_d
    # cross-ratio rows: 8 corner unknowns, the common line (2), each corner's crossing line (4 x 2)
    pq = pvar[quads]
    is_row_quad = row_of[quads[:, 0]] == row_of[quads[:, 1]]
    common = np.where(is_row_quad, line_r[quads[:, 0]], line_c[quads[:, 0]])
    crossing = np.where(is_row_quad[:, None], line_c[quads], line_r[quads])  # (Q, 4)
    lcom, lcross = lvar[common], lvar[crossing]
    xm_q = xmode[quads]  # (Q, 4)
    cols_q = np.concatenate([np.stack([pq, pq + 1], -1).reshape(Q, 8),
                             np.column_stack([lcom, lcom + 1]),
                             np.stack([lcross, lcross + 1], -1).reshape(Q, 8)], axis=1)
    mask_q = np.concatenate([np.ones((Q, 8), bool), np.repeat(xm_q.any(1, keepdims=True), 2, 1),
                             np.repeat(xm_q, 2, axis=1)], axis=1)
    ind_d, ptr_d = _csr_pattern(cols_d, mask_d)
    ind_q, ptr_q = _csr_pattern(cols_q, mask_q)
    indices = np.concatenate([ind_d, ind_q])
    indptr = np.concatenate([ptr_d, ptr_d[-1] + ptr_q[1:]])
    shape = (Md + Q, n)
    # x-mode position of each corner in xi (or -1)
    xpos = np.full(board.size, -1, dtype=np.intp)
    xpos[xi] = np.arange(nx)
    cu_m, cv_m = cu[ml], cv[ml]
    xq = xpos[quads]  # (Q, 4)
    xq_safe = np.where(xq >= 0, xq, 0)
    # is the common line the row line (row quadruple) of the corner: for x-mode derivatives
    ones = np.ones(Md)

    # half-bandwidth of the banded block (border columns excluded)
    def span(cols, mask):
        c_hi = np.where(mask & (cols < nb), cols, -1).max(1)
        c_lo = np.where(mask & (cols < nb), cols, n).min(1)
        ok = c_hi >= 0
        return (c_hi - c_lo)[ok]
    spans = np.concatenate([span(cols_d, mask_d), span(cols_q, mask_q), [1]])
    kd = int(spans.max())

    def residual(x, jac):
        qq, aux = corners(x)
        th, e = x[lp], x[lp + 1]
        a, b = np.cos(th), np.sin(th)
        du, dv = qq[mp, 0] - cu_m, qq[mp, 1] - cv_m
        # x-mode distances are exactly n . delta (X lies on both lines); others a(u-cu)+b(v-cv)+e
        r_d = np.where(xm_d, a * x[pp] + b * x[pp + 1], a * du + b * dv + e)
        qs = [qq[quads[:, k]] for k in range(4)]
        if not jac:
            return np.concatenate([r_d, cross_ratio(*qs) - cr0])
        crv, Jc = cross_ratio(*qs, jacobian=True)  # (Q, 8) wrt the corners
        r = np.concatenate([r_d, crv - cr0])
        # distance rows
        dth = np.where(xm_d, a * x[pp + 1] - b * x[pp], a * dv - b * du)
        vals_d = np.column_stack([a, b, dth, ones])
        # cross-ratio rows: chain rule through X for x-mode corners
        vals_q = np.zeros((Q, 18))
        vals_q[:, :8] = Jc
        if nx:
            X, ar, br, ac, bc, det = aux
            s_r = -br * (X[:, 0] - cr_u) + ar * (X[:, 1] - cr_v)
            s_c = -bc * (X[:, 0] - cc_u) + ac * (X[:, 1] - cc_v)
            # dX/d(row line): (b_c, -a_c) * (-s_r, -1)/det; dX/d(col line): (-b_r, a_r) * (-s_c, -1)/det
            tr = np.column_stack([bc, -ac]) / det[:, None]   # along the column line
            tc = np.column_stack([-br, ar]) / det[:, None]   # along the row line
            g = Jc.reshape(Q, 4, 2)
            gr = np.einsum("qkj,qkj->qk", g, tr[xq_safe])  # dCR/d(shift along column line) per corner
            gc = np.einsum("qkj,qkj->qk", g, tc[xq_safe])
            gr = np.where(xq >= 0, gr, 0.0)
            gc = np.where(xq >= 0, gc, 0.0)
            sr_q, sc_q = s_r[xq_safe], s_c[xq_safe]
            # row quadruple: common = row line (theta_r, e_r), crossing = column lines
            d_r_th, d_r_e = -gr * sr_q, -gr
            d_c_th, d_c_e = -gc * sc_q, -gc
            rq = is_row_quad[:, None]
            com_th = np.where(rq, d_r_th, d_c_th).sum(1)
            com_e = np.where(rq, d_r_e, d_c_e).sum(1)
            cross_th = np.where(rq, d_c_th, d_r_th)
            cross_e = np.where(rq, d_c_e, d_r_e)
            vals_q[:, 8] = com_th
            vals_q[:, 9] = com_e
            vals_q[:, 10:] = np.stack([cross_th, cross_e], -1).reshape(Q, 8)
        data = np.concatenate([vals_d[mask_d], vals_q[mask_q]])
        return r, sp.csr_matrix((data, indices, indptr), shape=shape)

    def unpack(x):
        qq, _ = corners(x)
        qq[~valid] = np.nan
        out = np.full((L, 2), np.nan)
        th = x[lv]
        out[used, 0] = np.arctan2(np.sin(th), np.cos(th))
        out[used, 1] = x[lv + 1] - np.cos(th) * cu[used] - np.sin(th) * cv[used]
        return qq, out

    solver = _BandedArrowSolver(n, nb, kd)
    if linear_solver == "pcg" or (linear_solver == "auto" and parametrisation == "offsets"):
        solver = _BlockPCGSolver(n, np.concatenate([lv, lv + 1]), solver)
    return CorrectionProblem(x0=x0, residual=residual, solver=solver, unpack=unpack,
                             n_dist=Md, n_cr=Q, n_points=int(valid.sum()), n_lines=int(used.sum()),
                             parametrisation=parametrisation)


def _blas_threads(n):
    """Limit BLAS threads to ``n`` during the solve (needs the optional package threadpoolctl;
    without it, or with ``n=None``, nothing is changed)."""
    if n is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(int(n), user_api="blas")


class _Converged(Exception):
    """Raised from the LM callback to stop once every residual is below ``atol``."""


def correct_points(q_distorted, board: Board, *, max_iter=100, atol=1e-7, lambda0=1.0,
                   parametrisation="offsets", blas_threads=1, gtol=1e-10, ftol=1e-12,
                   xtol=1e-12, linear_solver="auto", matrix_free=True, max_move="auto") -> CorrectionResult:
    """MLDC step 1, eq. 12: corners of one view -> corrected corners (see the module docstring).

    ``q_distorted`` (rows*cols, 2) detected pixels, row-major over ``board``, NaN = not detected.
    Stops with status ``"atol"`` (success) once every residual is below ``atol`` in absolute value
    (px for the point-to-line distances; cross-ratios are dimensionless, and 1e-7 in a cross-ratio
    is a shift of a few 1e-6 px at 10 px spacing), else on the LM's own criteria (``max_iter``,
    ``gtol``, ``ftol``, ``xtol``); ``lambda0`` is the LM's initial damping, ``parametrisation``
    "offsets" (default) or "points" (see the module docstring), ``linear_solver`` "auto"
    (default), "pcg" or "banded" (see :func:`correction_problem`; "pcg" and "banded" take the
    same LM path, to ~1e-5 px, CG in about half the time). ``blas_threads`` limits the BLAS
    threads while solving (default 1: far faster on a busy machine, see the module docstring;
    ``None`` leaves them alone; needs the optional package ``threadpoolctl``, else ignored).
    ``max_move`` (ours, not the paper's; see the module docstring): stop, status ``"max_move"``,
    at the last accepted iterate before the corners move more than this many px RMS from
    ``q_distorted``; ``"auto"`` (default) = max(5 px, 3 x the first accepted step's RMS motion),
    ``None`` = no such stop. ``matrix_free`` (default True): with the CG solver, the LM hands
    ``J`` to CG instead of forming ``J^T J`` (same steps, about half the time).
    Non-convergence is reported in the result (``success``, ``status``), not raised. Raises
    InputError for a bad shape, infinite values, a view with no corners, or bad options.
    """
    t0 = time.perf_counter()
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 0:
        raise InputError(f"`max_iter` must be an integer >= 0, got {max_iter!r}")
    for name, v in (("atol", atol), ("lambda0", lambda0)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
                np.isfinite(v) and v >= 0):
            raise InputError(f"`{name}` must be a non-negative number, got {v!r}")
    if not (max_move is None or (isinstance(max_move, str) and max_move == "auto")) and (
            isinstance(max_move, (bool, str)) or not isinstance(max_move, (int, float, np.integer, np.floating))
            or not (np.isfinite(max_move) and max_move > 0)):
        raise InputError(f"`max_move` must be 'auto', None or a finite number > 0 (px), got {max_move!r}")
    prob = correction_problem(q_distorted, board, parametrisation=parametrisation,
                              linear_solver=linear_solver)
    q_in = np.asarray(q_distorted, dtype=float)
    r0 = prob.residual(prob.x0, False)
    initial_cost = 0.5 * float(r0 @ r0)
    n_iter = 0
    if r0.size == 0 or np.abs(r0).max() <= atol:
        x, r, cost = prob.x0, r0, initial_cost
        status, success = "atol", True
        message = ("no constraints: corners unchanged" if r0.size == 0
                   else f"every residual below atol={atol:g} at the start")
    else:
        last = {}

        wrap = bool(matrix_free) and isinstance(prob.solver, _BlockPCGSolver)

        def residual(x, jac):
            out = prob.residual(x, jac)
            if jac:
                last["x"], last["r"] = x, out[0]
                if wrap:  # CG on J itself: the LM never forms J^T J
                    return out[0], _EqJacobian(out[1], prob.solver)
            return out

        ok_in = np.isfinite(q_in).all(1)
        prev = dict(x=prob.x0, r=r0, cost=initial_cost, nit=0)

        def callback(x, cost, nit):
            # the LM evaluates (r, J) at every accepted x just before calling back
            r = last["r"] if last.get("x") is x else prob.residual(x, False)
            if np.abs(r).max() <= atol:
                last.update(x_done=x.copy(), r_done=r, cost_done=cost, nit_done=nit, why="atol")
                raise _Converged
            if max_move is not None:
                qx, _ = prob.unpack(x)
                mv = float(np.sqrt(np.mean(np.sum((qx[ok_in] - q_in[ok_in]) ** 2, 1))))
                if "bound" not in prev:  # the first accepted step sets the scale of the nearest zero
                    prev["bound"] = max(_MOVE_PX, _MOVE_FACTOR * mv) if isinstance(max_move, str) else float(max_move)
                if mv > prev["bound"]:  # leaving the neighbourhood of the detected corners: keep the last inside
                    last.update(x_done=prev["x"], r_done=prev["r"], cost_done=prev["cost"],
                                nit_done=prev["nit"], why="max_move")
                    raise _Converged
                prev.update(x=x.copy(), r=r, cost=cost, nit=nit)

        try:
            with _blas_threads(blas_threads):
                res = levenberg_marquardt(residual, prob.x0, max_iter=int(max_iter), lambda0=float(lambda0),
                                          gtol=gtol, ftol=ftol, xtol=xtol, linear_solver=prob.solver,
                                          callback=callback, return_normal=False)
            x, r, cost, n_iter = res.x, res.residual, float(res.cost), int(res.nit)
            status, message, success = res.status, res.message, bool(res.success)
        except _Converged:
            x, r, cost, n_iter = last["x_done"], last["r_done"], float(last["cost_done"]), int(last["nit_done"])
            if last["why"] == "atol":
                status, message, success = "atol", f"every residual below atol={atol:g}", True
            else:
                status, success = "max_move", False
                message = (f"stopped before the corners moved more than {prev['bound']:.3g} px RMS "
                           f"(max_move={max_move!r})")
    qc, lines = prob.unpack(x)
    rd, rc = r[:prob.n_dist], r[prob.n_dist:]
    ok = np.isfinite(q_in).all(1)
    moved = float(np.sqrt(np.mean(np.sum((qc[ok] - q_in[ok]) ** 2, 1))))
    rms = lambda a: float(np.sqrt(np.mean(a ** 2))) if a.size else 0.0
    mx = lambda a: float(np.abs(a).max()) if a.size else 0.0
    return CorrectionResult(
        q_corrected=qc, lines=lines, success=success, status=status, message=message,
        iterations=n_iter, cost=cost, initial_cost=initial_cost,
        seconds=time.perf_counter() - t0, moved_rms=moved, line_rms=rms(rd), line_max=mx(rd),
        cross_ratio_rms=rms(rc), cross_ratio_max=mx(rc), n_points=prob.n_points, n_lines=prob.n_lines,
        n_quadruples=prob.n_cr, factorisations=prob.solver.factorisations, parametrisation=parametrisation,
        cg_iterations=getattr(prob.solver, "cg_iterations", 0))
