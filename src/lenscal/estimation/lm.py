"""One sparse Levenberg-Marquardt solver, shared by every estimation step.

``residual(x, jacobian)`` returns ``r`` (M,) or, when ``jacobian`` is true, ``(r, J)`` with ``J``
a dense (M, P) array or a scipy.sparse matrix. The step solves
``(J^T W J + lambda D) dx = -J^T W r`` where ``D`` is the running maximum of ``diag(J^T W J)``
(Moré's scaled damping) and ``W`` the robust-loss weights (iteratively reweighted, per residual
or per group of ``loss_group`` residuals, e.g. 2 for the two coordinates of an image point).
Damping follows Nielsen's gain-ratio rule. Stops on: gradient (``gtol``), relative cost decrease
(``ftol``: the actual and the model's predicted decrease both below it, as in MINPACK), relative
step (``xtol``), or ``max_iter``; the result says which.

Matrix-free Jacobians. ``J`` may also be an object that solves the damped normal equations
itself, without the LM ever assembling ``J^T W J`` (e.g. conjugate gradients on ``J``): it has
``shape`` and the methods

- ``gradient(r, w) -> (g, d)``: ``g = J^T W r`` and ``d = diag(J^T W J)`` (for Moré's scaling),
  with ``w`` the per-residual weights or None (unit weights); the object keeps ``w`` for the
  solves that follow;
- ``damped_solve(damping, b) -> x or None``: the solution of ``(J^T W J + diag(damping)) x = b``
  (``damping`` = ``lambda D``, a vector), None when the system cannot be solved (the LM then
  raises its damping, as for a failed ``linear_solver``);
- ``normal_matrix() -> J^T W J``: only called for :attr:`LMResult.normal_matrix` at the end, and
  not at all with ``return_normal=False``.

Such a Jacobian is recognised by its ``damped_solve`` method; ``linear_solver`` is then unused.
Every other Jacobian (arrays, scipy.sparse matrices, objects with ``normal(r, w)`` such as
:class:`BlockJacobian`) goes through the assembled normal equations exactly as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._runtime import staged, step
from .arrow import ArrowNormal
from ..errors import InputError

__all__ = ["LMResult", "levenberg_marquardt", "batched_levenberg_marquardt", "LOSSES", "robust_loss",
           "solve_normal", "solve_arrow", "arrow_inverse_columns", "BlockJacobian", "add_dense_rows",
           "dense_rows_sandwich", "block_scores"]

LOSSES = ("linear", "huber", "cauchy")


@dataclass(frozen=True)
class LMResult:
    """Outcome of :func:`levenberg_marquardt`.

    ``cost`` = 0.5 * sum(rho(r^2)) at ``x``; ``status`` one of "gtol", "ftol", "xtol", "atol" (success),
    "max_iter", "singular", "stalled" (failure); ``normal_matrix`` = J^T W J at ``x`` (None for a
    matrix-free Jacobian run with ``return_normal=False``); ``jacobian`` = the Jacobian object at
    ``x`` (the one the residual function returned there), for a caller's covariance.
    """

    x: np.ndarray
    cost: float
    success: bool
    status: str
    message: str
    nit: int
    nfev: int
    residual: np.ndarray
    normal_matrix: np.ndarray | sp.spmatrix | None
    gradient_norm: float
    jacobian: object = None


def add_dense_rows(A, g, E, r, w=None):
    """Add the rows ``E`` (k, n) with residuals ``r`` (k,) and weights ``w`` (k,) or None to the
    normal equations ``(A, g)`` in place (``E`` None: nothing), as structured Jacobians do for
    their few extra rows (priors, barriers)."""
    if E is None:
        return
    Ew = E.T if w is None else E.T * w
    g += Ew @ r
    cols = np.flatnonzero(np.any(E != 0, axis=0))  # the columns the rows touch (priors: a few)
    A[np.ix_(cols, cols)] += Ew[cols] @ E[:, cols]  # no N x N temporary


@dataclass(frozen=True)
class BlockJacobian:
    """A Jacobian ``[G | blockdiag(L_1 .. L_V)]`` (plus optional dense ``extra`` rows at the end).

    ``G`` (M, ng): columns shared by every residual (e.g. distortion parameters); ``L`` (M, nb):
    the columns of each residual's own block (e.g. one view's homography or pose); the residuals
    of block j are rows ``starts[j]:starts[j+1]``, block j owns columns ``ng + nb*j ... + nb``.
    The normal matrix is assembled block by block (dense, ng + nb*V square), which is far cheaper
    than a general sparse product for calibration problems.
    """

    G: np.ndarray
    L: np.ndarray
    starts: np.ndarray
    extra: np.ndarray | None = None

    @property
    def shape(self):
        ng, nb, V = self.G.shape[1], self.L.shape[1], len(self.starts) - 1
        return (self.G.shape[0] + (0 if self.extra is None else len(self.extra)), ng + nb * V)

    def normal(self, r, w=None):
        """``(J^T W J, J^T W r)`` for residuals ``r`` and per-residual weights ``w`` (or None)."""
        M = self.G.shape[0]
        ng, nb, V = self.G.shape[1], self.L.shape[1], len(self.starts) - 1
        n = ng + nb * V
        rm = r[:M]
        Gw = self.G if w is None else self.G * w[:M, None]
        Lw = self.L if w is None else self.L * w[:M, None]
        A = np.zeros((n, n))
        g = np.zeros(n)
        A[:ng, :ng] = Gw.T @ self.G
        g[:ng] = Gw.T @ rm
        for j in range(V):
            sl = slice(self.starts[j], self.starts[j + 1])
            cs = slice(ng + nb * j, ng + nb * (j + 1))
            C = Gw[sl].T @ self.L[sl]
            A[:ng, cs] = C
            A[cs, :ng] = C.T
            A[cs, cs] = Lw[sl].T @ self.L[sl]
            g[cs] = Lw[sl].T @ rm[sl]
        add_dense_rows(A, g, self.extra, r[M:], None if w is None else w[M:])
        return A, g

    def sandwich(self, X, w=None) -> np.ndarray:
        """``X^T J^T W J X`` (k, k) for a dense ``X`` (ng + nb V, k), block by block: the
        N x N normal matrix is never formed. ``w`` per-residual weights (the dense rows' too) or None."""
        M = self.G.shape[0]
        ng, nb, V = self.G.shape[1], self.L.shape[1], len(self.starts) - 1
        Xg = X[:ng]
        Xl = X[ng:].reshape(V, nb, -1)
        out = np.zeros((X.shape[1], X.shape[1]))
        ww = np.ones(M) if w is None else w[:M]
        for j in range(V):
            sl = slice(self.starts[j], self.starts[j + 1])
            Y = self.G[sl] @ Xg + self.L[sl] @ Xl[j]
            out += (Y.T * ww[sl]) @ Y
        return out + dense_rows_sandwich(self.extra, X, None if w is None else w[M:])

    def block_gradients(self, r, w=None) -> np.ndarray:
        """(V, ng + nb V): row j is ``J^T W_j r`` over block j's residuals only (the dense rows
        excluded), ``w`` per-residual weights or None: each block's score, for a clustered
        covariance."""
        M = self.G.shape[0]
        V = len(self.starts) - 1
        rw = r[:M] if w is None else r[:M] * w[:M]
        starts = np.asarray(self.starts)
        nonempty = starts[1:] > starts[:-1]  # (reduceat would give an empty block its next row)
        at = starts[:-1][nonempty]
        return block_scores(np.add.reduceat(self.G * rw[:, None], at, axis=0),
                            np.add.reduceat(self.L * rw[:, None], at, axis=0), np.flatnonzero(nonempty), V)

    def toarray(self) -> np.ndarray:
        """The dense Jacobian (for tests and small problems)."""
        ng, nb, V = self.G.shape[1], self.L.shape[1], len(self.starts) - 1
        J = np.zeros((self.G.shape[0], ng + nb * V))
        J[:, :ng] = self.G
        for j in range(V):
            sl = slice(self.starts[j], self.starts[j + 1])
            J[sl, ng + nb * j: ng + nb * (j + 1)] = self.L[sl]
        return J if self.extra is None else np.vstack([J, self.extra])


def block_scores(glob, own, blocks, V=None):
    """Per-block score vectors as rows (V, ng + nb V): block ``blocks[i]``'s ``glob[i]`` (ng,) on
    the global unknowns and ``own[i]`` (nb,) on its own; blocks not listed are zero."""
    blocks = np.asarray(blocks)
    V = len(blocks) if V is None else V
    ng, nb = glob.shape[1], own.shape[1]
    out = np.zeros((V, ng + nb * V))
    out[blocks, :ng] = glob
    out[blocks[:, None], ng + nb * blocks[:, None] + np.arange(nb)] = own
    return out


def dense_rows_sandwich(E, X, w):
    """``X^T E^T W E X`` of dense rows ``E`` (None: zero)."""
    if E is None or not len(E):
        return 0.0
    Y = E @ X
    return (Y.T * (1.0 if w is None else w)) @ Y


def robust_loss(z, loss):
    """``rho(z)`` and ``rho'(z)`` of ``loss`` ("linear", "huber", "cauchy") for squared, scaled
    residuals ``z = |r|^2 / f_scale^2 >= 0``; ``rho'`` is the iteratively-reweighted weight."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "huber":
        lin = z <= 1
        sz = np.sqrt(np.where(lin, 1.0, z))
        return np.where(lin, z, 2 * sz - 1), np.where(lin, 1.0, 1 / sz)
    if loss == "cauchy":
        return np.log1p(z), 1 / (1 + z)
    raise InputError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")


def _cost_weights(r, loss, f_scale, group):
    if loss == "linear":
        return 0.5 * float(r @ r), None
    sq = (r * r).reshape(-1, group).sum(1) / f_scale ** 2
    rho, drho = robust_loss(sq, loss)
    return 0.5 * f_scale ** 2 * float(rho.sum()), np.repeat(drho, group)


def solve_normal(A, b):
    """Solve the symmetric positive (semi)definite system ``A x = b``; dense Cholesky or sparse LU
    with a minimum-degree ordering. Returns None when the system is singular."""
    if isinstance(A, ArrowNormal):
        return A.solve(b)
    if sp.issparse(A):
        try:
            lu = spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A",
                           diag_pivot_thresh=0.0, options={"SymmetricMode": True})
            x = lu.solve(b)
        except RuntimeError:
            return None
        return x if np.all(np.isfinite(x)) else None
    try:
        c = scipy.linalg.cho_factor(A, check_finite=False)
        return scipy.linalg.cho_solve(c, b, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return None


def solve_arrow(A, b, ng, block, *, min_size=1000):
    """:func:`solve_normal` for an arrow-shaped ``A``: ``ng`` global unknowns first, then blocks of
    ``block`` unknowns coupled only to the global ones (a calibration's views). The blocks are
    eliminated (batched ``block``-square solves) and only the ``ng``-square Schur complement is
    factored: O(V) work instead of the dense Cholesky's O(V^3) (750 views: 4510 unknowns). An
    :class:`lenscal.estimation.arrow.ArrowNormal` is solved by its blocks; a dense ``A`` below
    ``min_size`` unknowns, or when the solution does not satisfy ``A x = b`` (the shape was not an
    arrow), by the dense solve."""
    if isinstance(A, ArrowNormal):
        return A.solve(b)
    N = len(b)
    V = (N - ng) // block
    if N < min_size or ng + V * block != N or sp.issparse(A):
        return solve_normal(A, b)
    x = ArrowNormal.from_dense(A, ng, block).solve(b)
    if x is None:
        return None
    scale = np.abs(np.diag(A)).max() * max(np.abs(x).max(), 1e-300) + np.abs(b).max()  # |A_ij| <= max diag
    if np.abs(A @ x - b).max() > 1e-6 * scale:
        return solve_normal(A, b)
    return x


def arrow_inverse_columns(A, ng, block, *, min_size=1000):
    """The first ``ng`` columns of ``A^-1`` (N, ng) for an arrow-shaped ``A`` (as
    :func:`solve_arrow`; :meth:`lenscal.estimation.arrow.ArrowNormal.inverse_columns`), O(V) work
    and memory; a dense ``A`` below ``min_size`` unknowns (or not an arrow) by the dense solve. A
    singular ``A`` -> the pseudo-inverse's columns."""
    N = len(A)
    V = (N - ng) // block
    arrow = A if isinstance(A, ArrowNormal) and A.ng == ng else None
    if arrow is None and isinstance(A, np.ndarray) and N >= min_size and ng + V * block == N:
        arrow = ArrowNormal.from_dense(A, ng, block)
    if arrow is not None:
        X = arrow.inverse_columns()
        if X is not None:
            return X
    A = np.asarray(A)
    try:
        return np.linalg.solve(A, np.eye(N, ng))
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)[:, :ng]


def _normal(J, r, w):
    if hasattr(J, "normal"):  # structured Jacobians assemble their own normal equations
        return J.normal(r, w)
    if w is None:
        if sp.issparse(J):
            Jt = J.T.tocsr()
            return (Jt @ J).tocsc(), Jt @ r
        return J.T @ J, J.T @ r
    if sp.issparse(J):
        JtW = (J.T @ sp.diags(w)).tocsr()
        return (JtW @ J).tocsc(), JtW @ r
    JtW = J.T * w
    return JtW @ J, JtW @ r


def _is_matrix_free(J):
    return callable(getattr(J, "damped_solve", None))


def _prepare(J, r, w):
    """``(A, g, diag(A))``; ``A`` is None for a matrix-free Jacobian (see the module docstring)."""
    if _is_matrix_free(J):
        g, d = J.gradient(r, w)
        return None, np.asarray(g, dtype=float), np.asarray(d, dtype=float)
    A, g = _normal(J, r, w)
    return A, g, _diag(A)


def _diag(A):
    return A.diagonal() if sp.issparse(A) or isinstance(A, ArrowNormal) else np.diag(A).copy()


def _damped_solve(solve, A, d, b):
    """``solve(A + diag(d), b)``; a dense ``A`` is damped in place and its diagonal restored
    exactly afterwards (no second N x N matrix: at 750 views that is 160 MB)."""
    if sp.issparse(A):
        return solve((A + sp.diags(d)).tocsc(), b)
    if isinstance(A, ArrowNormal):
        return solve(A.damped(d), b)
    di = np.diag_indices_from(A)
    keep = A[di].copy()
    A[di] += d
    try:
        return solve(A, b)
    finally:
        A[di] = keep


def _check_number(v, name, *, strictly_positive):
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not np.isfinite(v) or v < 0 or (strictly_positive and v == 0):
        raise InputError(f"`{name}` must be a finite number {'> 0' if strictly_positive else '>= 0'}, got {v!r}")


def _check_int(v, name, lo):
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < lo:
        raise InputError(f"`{name}` must be an integer >= {lo}, got {v!r}")


def _secant_update(S, s, ysh, y):
    """NL2SOL's structured secant update of ``S`` (~ sum_i r_i d2r_i) for the step ``s``, with
    ``ysh = (J_new - J)^T r_new`` and the gradient change ``y``; sized first by
    ``min(1, |s.ysh| / |s.S.s|)``."""
    sSs = float(s @ S @ s)
    if sSs != 0:
        S = S * min(1.0, abs(float(s @ ysh)) / abs(sSs))
    ys = float(y @ s)
    if ys > 0:
        v = ysh - S @ s
        S = S + (np.outer(v, y) + np.outer(y, v)) / ys - float(v @ s) * np.outer(y, y) / ys ** 2
    return S


def _dnorm(dx, D):
    return float(np.sqrt(dx @ (D * dx)))


@staged("fitting (Levenberg-Marquardt)", unit="it")  # shown (by the CLI) only for a long fit outside any other stage
def levenberg_marquardt(residual, x0, *, loss="linear", f_scale=1.0, loss_group=1, max_iter=100,
                        ftol=1e-12, xtol=1e-12, gtol=1e-10, atol=0.0, lambda0=1e-4, linear_solver=None,
                        callback=None, trace=None, return_normal=True, secant=False,
                        shrink_on_reject=False) -> LMResult:
    """Minimise ``0.5 * sum(rho(r(x)^2))`` by Levenberg-Marquardt (see the module docstring).

    ``linear_solver(A, b) -> x or None`` replaces :func:`solve_normal` (e.g. a Schur complement).
    ``atol`` > 0 stops (status "atol", success) once every residual is at most ``atol`` in absolute
    value: an exact fit, where relative criteria would go on polishing a zero-residual problem.
    ``callback(x, cost, nit)`` is called after every accepted step; ``trace`` (a list) receives
    ``(iteration, cost, trial cost, lambda, gain ratio)`` for every trial step.
    ``J`` may be matrix-free (see the module docstring): the LM then calls its ``gradient`` and
    ``damped_solve`` instead of forming ``J^T W J``; ``return_normal=False`` skips assembling the
    result's ``normal_matrix`` for it (None), which nothing else needs.
    ``secant=True`` (linear loss, dense J, small problems) carries a structured secant model ``S``
    of the Hessian's second-order part, ``H = J^T J + S`` (Dennis, Gay & Welsch 1981, NL2SOL):
    ``S`` is updated from consecutive Jacobians (``y# = (J_new - J)^T r_new``, sized by
    ``min(1, |s.y#| / |s.S.s|)``) and each step uses whichever model (Gauss-Newton or augmented)
    predicted the last actual decrease better. On a flat valley with noise-level residuals J^T J
    misjudges the curvature by tens of percent and Gauss-Newton crawls (gain ~0.35 for tens of
    iterations); the augmented model converges in a few.
    ``shrink_on_reject=True`` (assembled normal equations): after a rejected step the damping is
    raised (Nielsen's schedule, solves only) until the next step is at most half the rejected
    one's length in the D-norm, as a trust-region method would shrink its radius. Without it,
    a rejection at a tiny damping retries nearly the same step several times (each a residual
    evaluation) before the damping reaches the scale of the direction that failed.
    """
    if not isinstance(loss, str) or loss not in LOSSES:
        raise InputError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    _check_number(f_scale, "f_scale", strictly_positive=True)
    _check_number(lambda0, "lambda0", strictly_positive=True)
    for name, v in (("ftol", ftol), ("xtol", xtol), ("gtol", gtol), ("atol", atol)):
        _check_number(v, name, strictly_positive=False)
    _check_int(max_iter, "max_iter", 0)
    _check_int(loss_group, "loss_group", 1)
    if secant and loss != "linear":
        raise InputError("`secant` needs the linear loss")
    solve = linear_solver or solve_normal
    try:
        x = np.array(x0, dtype=float)
    except (TypeError, ValueError):
        raise InputError("`x0` must be a 1-D array of numbers") from None
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise InputError(f"`x0` must be a 1-D array of finite numbers, got shape {x.shape}")
    r, J = residual(x, True)
    nfev = 1
    if not np.all(np.isfinite(r)):
        raise InputError("residuals are not finite at the starting point")
    if np.ndim(r) != 1 or tuple(J.shape) != (len(r), len(x)):
        raise InputError(f"`residual` must return r (M,) and J (M, {len(x)}), got shapes "
                         f"{np.shape(r)} and {tuple(J.shape)}")
    if len(r) % loss_group:
        raise InputError(f"`loss_group`={loss_group} does not divide the number of residuals {len(r)}")
    if secant and not isinstance(J, np.ndarray):
        raise InputError("`secant` needs a dense Jacobian (numpy array)")
    cost, w = _cost_weights(r, loss, f_scale, loss_group)
    A, g, dA = _prepare(J, r, w)
    D = np.maximum(dA, 1e-12)
    S = np.zeros((len(x), len(x))) if secant else None
    use_aug = False
    rejected_norm = None
    lam = lambda0
    nu = 2.0
    status, message = "max_iter", f"stopped after max_iter={max_iter} iterations"
    nit = 0
    for nit in range(1, max_iter + 1):
        step(f"cost {cost:.6g}")
        if atol > 0 and np.max(np.abs(r), initial=0.0) <= atol:
            status, message, nit = "atol", f"every residual below atol={atol:g}", nit - 1
            break
        gnorm = float(np.max(np.abs(g) / np.sqrt(D))) if g.size else 0.0
        if gnorm <= gtol * max(1.0, np.sqrt(2 * cost)):
            status, message, nit = "gtol", "gradient below gtol", nit - 1
            break
        aug = False
        if use_aug:  # the augmented model, if positive definite here
            try:
                c = scipy.linalg.cho_factor(A + S + np.diag(lam * D), check_finite=False)
                dx, aug = scipy.linalg.cho_solve(c, -g, check_finite=False), True
            except (np.linalg.LinAlgError, ValueError):
                pass
        if not aug:
            dx = J.damped_solve(lam * D, -g) if A is None else _damped_solve(solve, A, lam * D, -g)
            if shrink_on_reject and rejected_norm is not None and A is not None:
                # after a rejection, raise the damping until the step is at most half as long (in
                # the D-norm) as the rejected one: solves only, no trial evaluations of nearly the
                # same step (with a tiny damping, doubling it barely changes the step)
                while dx is not None and _dnorm(dx, D) > 0.5 * rejected_norm and lam < 1e16:
                    lam *= nu
                    nu *= 2
                    dx = _damped_solve(solve, A, lam * D, -g)
        rejected_norm = None
        if dx is None:
            lam *= nu
            nu *= 2
            if lam > 1e16:
                status, message = "singular", "normal equations singular even with heavy damping"
                break
            continue
        x_new = x + dx
        r_new = residual(x_new, False)
        nfev += 1
        cost_new = _cost_weights(r_new, loss, f_scale, loss_group)[0] if np.all(np.isfinite(r_new)) else np.inf
        predicted = 0.5 * float(dx @ (lam * D * dx - g))  # = -(g.dx + 0.5 dx.A.dx) for the damped step
        if secant:
            pred_gn = -float(g @ dx + 0.5 * dx @ A @ dx)
            pred_aug = -float(g @ dx + 0.5 * dx @ (A + S) @ dx)
            if aug:
                predicted = pred_aug
            if np.isfinite(cost_new):  # the next step with the model that predicted this one better
                use_aug = abs(pred_aug - (cost - cost_new)) < abs(pred_gn - (cost - cost_new))
        gain = (cost - cost_new) / predicted if predicted > 0 else -1.0
        if trace is not None:
            trace.append((nit, cost, cost_new, lam, gain))
        if np.isfinite(cost_new) and cost_new < cost and gain > 0:
            small_step = np.linalg.norm(dx) <= xtol * (np.linalg.norm(x) + xtol)
            # MINPACK's test: the actual and the predicted relative decrease both below ftol (a step
            # that gained little while the model promised more is no sign of convergence)
            small_decrease = (cost - cost_new) <= ftol * cost and predicted <= ftol * cost
            x, g_old = x_new, g
            J_old = J if secant else None
            J = A = None  # the old Jacobian and normal matrix freed before the new ones are made
            r, J = residual(x, True)
            nfev += 1
            cost, w = _cost_weights(r, loss, f_scale, loss_group)
            A, g, dA = _prepare(J, r, w)
            if secant:
                S = _secant_update(S, dx, (J - J_old).T @ r, g - g_old)
            D = np.maximum(D, dA)
            lam *= max(1 / 30, 1 - (2 * gain - 1) ** 3)
            nu = 2.0
            if callback is not None:
                callback(x, cost, nit)
            if small_decrease:
                status, message = "ftol", "relative cost decrease below ftol"
                break
            if small_step:
                status, message = "xtol", "relative step below xtol"
                break
        elif predicted <= ftol * cost and cost_new - cost <= ftol * cost:
            # rejected, but the model predicts (and the trial confirms) no relative decrease above
            # ftol: converged to the rounding level (MINPACK's ftol test); retrying with more
            # damping would only spend evaluations on round-off
            status, message = "ftol", "predicted and actual relative cost decrease below ftol"
            break
        else:
            rejected_norm = _dnorm(dx, D)
            lam *= nu
            nu *= 2
            if lam > 1e16:
                if np.linalg.norm(dx) <= xtol * (np.linalg.norm(x) + xtol) or cost == 0:
                    status, message = "xtol", "no further decrease possible (step below xtol)"
                else:
                    # no downhill step at all: a minimum to machine precision if the gradient is
                    # negligible, otherwise a wrong Jacobian or a non-smooth cost
                    gn = float(np.max(np.abs(g) / np.sqrt(D))) if g.size else 0.0
                    if gn <= 1e-6 * max(1.0, np.sqrt(2 * cost)):
                        status, message = "xtol", "no further decrease possible (at a minimum to machine precision)"
                    else:
                        status, message = "stalled", ("no decrease possible even with heavy damping while the "
                                                      "gradient is not small (wrong Jacobian or non-smooth cost?)")
                break
    gnorm = float(np.max(np.abs(g) / np.sqrt(D))) if g.size else 0.0
    success = status in ("gtol", "ftol", "xtol", "atol")
    if A is None and return_normal:
        A = J.normal_matrix()
    return LMResult(x=x, cost=cost, success=success, status=status, message=message, nit=nit,
                    nfev=nfev, residual=r, normal_matrix=A, gradient_norm=gnorm, jacobian=J)


# --------------------------------------------------------------------------- many small problems
def batched_levenberg_marquardt(evaluate, retract, state, *, max_iter=50, ftol=1e-12, xtol=1e-12, gtol=1e-10,
                                lambda0=1e-4, xnorm=None):
    """Many independent small least-squares problems (a batch, e.g. one pose per view) by one
    vectorised Levenberg-Marquardt with the damping and stopping rules of
    :func:`levenberg_marquardt`: Moré's scaled damping, Nielsen's gain-ratio update, the gradient
    test, MINPACK's ftol (predicted decrease) and xtol tests; each problem stops on its own.

    ``state``: dict of arrays with the batch on axis 0 (the parameters and anything the
    evaluation carries, e.g. warm starts). ``evaluate(idx, sub)`` for the problems ``idx`` (k,)
    with ``sub`` = their state: returns ``cost`` (k,) = 0.5 |r|^2, the normal matrices ``A``
    (k, n, n), gradients ``g`` (k, n), per-problem ``failed`` (k,) flags (the residual could not be
    evaluated) and ``aux``, a dict of arrays stored into the state of the problems whose step is
    accepted. ``retract(sub, dx)`` -> the state after the steps ``dx`` (k, n) (the increment may
    act on a manifold, e.g. a rotation). ``xnorm(sub)`` (k,) scales the xtol test (default |dx|
    against 1).

    Returns ``(state, success (B,), failed (B,))``: ``failed`` are the problems whose start could
    not be evaluated (left at the start, not successful).
    """
    B = len(next(iter(state.values())))
    allv = np.arange(B)
    state = {k: np.array(v) for k, v in state.items()}
    cost, A, g, failed, aux = evaluate(allv, state)
    for k, v in aux.items():
        state[k] = np.array(v)
    success = np.zeros(B, bool)
    active = ~failed
    D = np.maximum(np.diagonal(A, axis1=1, axis2=2), 1e-12).copy()
    lam = np.full(B, float(lambda0))
    nu = np.full(B, 2.0)
    eye = np.eye(A.shape[1])[None]
    for _ in range(max_iter):
        gn = np.max(np.abs(g) / np.sqrt(D), 1)
        done = active & (gn <= gtol * np.maximum(1.0, np.sqrt(2 * cost)))
        success |= done
        active &= ~done
        idx = np.flatnonzero(active)
        if not idx.size:
            break
        M = A[idx] + (lam[idx, None] * D[idx])[:, :, None] * eye
        try:
            dx = np.linalg.solve(M, -g[idx][:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            dx = np.stack([np.linalg.lstsq(m, -b, rcond=None)[0] for m, b in zip(M, g[idx])])
        # the damped Gauss-Newton model predicts no decrease worth a step: converged
        predicted = 0.5 * np.einsum("ki,ki->k", dx, lam[idx, None] * D[idx] * dx - g[idx])
        flat = predicted <= ftol * cost[idx]
        if flat.any():
            success[idx[flat]] = True
            active[idx[flat]] = False
            idx, dx, predicted = idx[~flat], dx[~flat], predicted[~flat]
            if not idx.size:
                break
        sub = {k: v[idx] for k, v in state.items()}
        new = retract(sub, dx)
        cn, An, gn_, fn, auxn = evaluate(idx, new)
        cn = np.where(fn | ~np.isfinite(cn), np.inf, cn)
        gain = np.where(predicted > 0, (cost[idx] - cn) / np.where(predicted > 0, predicted, 1.0), -1.0)
        acc = np.isfinite(cn) & (cn < cost[idx]) & (gain > 0)
        scale = xnorm(sub) if xnorm is not None else np.ones(len(idx))
        small_step = np.linalg.norm(dx, axis=1) <= xtol * (scale + xtol)
        small_dec = (cost[idx] - cn) <= ftol * cost[idx]
        a = idx[acc]
        for k, v in new.items():
            state[k][a] = v[acc]
        for k, v in auxn.items():
            state[k][a] = v[acc]
        cost[a], A[a], g[a] = cn[acc], An[acc], gn_[acc]
        D[a] = np.maximum(D[a], np.diagonal(An[acc], axis1=1, axis2=2))
        lam[a] *= np.maximum(1 / 30, 1 - (2 * gain[acc] - 1) ** 3)
        nu[a] = 2.0
        fin = a[(small_step | small_dec)[acc]]
        success[fin] = True
        active[fin] = False
        rj = idx[~acc]
        lam[rj] *= nu[rj]
        nu[rj] *= 2
        # no downhill step even with heavy damping: at a minimum to machine precision when the step
        # or the gradient is negligible, else stalled (not converged)
        heavy = rj[lam[rj] > 1e16]
        if heavy.size:
            gh = np.max(np.abs(g[heavy]) / np.sqrt(D[heavy]), 1)
            ok = (small_step[~acc][lam[rj] > 1e16]) | (cost[heavy] == 0) | \
                (gh <= 1e-6 * np.maximum(1.0, np.sqrt(2 * cost[heavy])))
            success[heavy[ok]] = True
            active[heavy] = False
    return state, success, failed
