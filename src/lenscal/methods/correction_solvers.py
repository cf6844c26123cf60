"""The linear solvers of eq. 12's Levenberg-Marquardt steps (:mod:`.correction`): block-
preconditioned conjugate gradients on the Jacobian (the default) and the direct banded-plus-
border Cholesky it falls back to (see ``docs/mldc.md``, "Speed")."""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.linalg import blas, lapack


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
