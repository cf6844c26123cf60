"""MLDC step 1 (paper section 3.3, eq. 12): move the detected corners of one view until every row
and column of the board is straight and every 4 consecutive corners have the template's
cross-ratio (unknowns: the corners and every line's Hesse parameters; the project's LM).

Eq. 12 is ill-posed: its zeros are far more than the homography images of the board, so each
view keeps a projective warp of its own and ``mldc`` leaves pixels of residual distortion even on
noise-free data. The parametrisation, the corner-motion stop (``max_move``, ours), the solvers,
the measurements and the proof of the ill-posedness: ``docs/mldc.md``.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .._runtime import single_thread_blas
from ..board import Board
from ..errors import InputError
from ..estimation.invariants import check_corners, cross_ratio, fit_lines_hesse
from ..estimation.lm import levenberg_marquardt
from .correction_solvers import _BandedArrowSolver, _BlockPCGSolver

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
            with (contextlib.nullcontext() if blas_threads is None else single_thread_blas(blas_threads)):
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
