"""Final joint refinement (``refine="full"``): K, every pose and the distortion with its own
centre, by the reprojection error in the distorted image.

A shared K and 6-DOF poses constrain the ideal image more than free homographies do (8 - 6 = 2
extra degrees of freedom per view), which matters at high noise. Residual
``D_theta(pi(K, R_j, t_j, p)) - q_obs`` in pixels; D is the model's distort direction with the
implicit-function Jacobians; pi the pinhole projection (zero skew). Same centre prior and barrier
as the homography fit.

Two evaluations of that residual: the first-order transfer (default, the polynomial model:
:class:`_PaddedProblem`, all views in batched array operations, the normal equations in three
batched products) and the exact one (``exact=True`` or a distort-direction model: Newton
inverse per point, :class:`lenscal.estimation.lm.BlockJacobian`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..estimation.lm import (BlockJacobian, add_dense_rows, arrow_inverse_columns, block_scores, dense_rows_sandwich,
                             levenberg_marquardt, robust_loss)
from ..estimation.arrow import ArrowNormal
from ..estimation.pinhole import project_views, rodrigues, rotation_left_jacobian
from ..errors import EstimationError
from ..models import DistortionModel
from .fit import _ExactTransfer, _schur_theta, _valley_parameterisation, centre_terms, theta_uncertainty
from ..estimation.lm import solve_arrow

__all__ = ["refine_full", "FullRefinement", "view_blocks", "ViewBlocks"]


# the refinement also stops when a step lowers chi^2 (cost / (sigma^2 / 2)) by less than this:
# ftol relative to the cost (about dof sigma^2 / 2) is that many chi^2 units per dof
CHI2_TOL = 0.01


@dataclass(frozen=True)
class FullRefinement:
    model: DistortionModel
    K: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray
    diagnostics: dict


class _PaddedProblem:
    """The refinement's residual and Jacobian for the polynomial model with the first-order
    transfer, vectorised over views: every view is padded to the whole board (corners it misses
    weigh 0), arrays are (V, n) per component, and the Jacobian is kept component-major in one
    array ``H`` (V, ng + 6, 2, n): the shared columns ``G`` (fx, fy, cx, cy, then the internal
    distortion parameters) and the view's own ``L`` (rvec, tvec), so that the normal equations
    are one batched matrix product. The residual handed to the LM is the compact one,
    ``(N, 2).ravel()`` over the observed corners in view order (as the exact path's).

    Residual ``r = W (q_p - U(q_obs))``, ``W = (dU/dq at q_obs)^-1`` (see
    :class:`lenscal.methods.fit._FirstOrderTransfer`), ``q_p = K pi(R_j p + t_j)``; derivatives:
    ``dr/dq_p = W``; ``d(R p)/d rvec = -[R p]x J_l`` (:func:`lenscal.estimation.pinhole.rotation_left_jacobian`);
    ``dr/dtheta = -W dU/dtheta`` at ``q_obs + r``.
    """

    def __init__(self, q_views, p_board, masks, fill):
        self.V, self.n = len(q_views), len(p_board)
        ok = np.stack(masks)
        self.full = bool(ok.all())
        self.mask = ok.astype(float)
        self.n_res = 2 * int(ok.sum())  # residuals handed to the LM
        q = np.where(ok[..., None], np.stack([np.asarray(v, float) for v in q_views]), np.asarray(fill, float))
        self.qx, self.qy = np.ascontiguousarray(q[..., 0]), np.ascontiguousarray(q[..., 1])
        self.p = np.ascontiguousarray(np.asarray(p_board, float).T)  # (3, n)
        v, i = np.nonzero(ok)
        base = v * 2 * self.n + i  # compact (point, coordinate) -> padded (V, 2, n) index
        self.gather = None if self.full else np.column_stack([base, base + self.n]).ravel()

    def transfer(self, m):
        """``W`` (w00, w01, w10, w11), zero where a corner is missing, and ``U(q_obs)`` for model
        ``m``; None where not finite."""
        (ux, uy), (a, b, cc, d), _ = m.forward_xy(self.qx, self.qy, 1)
        idet = self.mask / (a * d - b * cc)
        W = (d * idet, -b * idet, -cc * idet, a * idet)
        if not (np.all(np.isfinite(idet)) and np.all(np.isfinite(ux)) and np.all(np.isfinite(uy))):
            return None
        return W, ux, uy

    def project(self, K, rvecs, tvecs, tr):
        """Residual state at (K, poses) with transfer ``tr``: the padded residuals (V, 2, n) and
        what the Jacobian needs."""
        R, _ = rodrigues(rvecs)
        Rp = R @ self.p  # (V, 3, n)
        Z = Rp[:, 2] + tvecs[:, 2, None]
        if not self.full:
            Z = np.where(self.mask > 0, Z, 1.0)
        iz = 1.0 / Z
        x, y = (Rp[:, 0] + tvecs[:, 0, None]) * iz, (Rp[:, 1] + tvecs[:, 1, None]) * iz
        (w00, w01, w10, w11), ux, uy = tr
        dx, dy = K[0, 0] * x + (K[0, 2] - ux), K[1, 1] * y + (K[1, 2] - uy)
        r = np.empty((self.V, 2, self.n))
        np.add(w00 * dx, w01 * dy, out=r[:, 0])
        np.add(w10 * dx, w11 * dy, out=r[:, 1])
        return {"r": r, "Rp": Rp, "iz": iz, "x": x, "y": y}

    def compact(self, r_pad):
        """The LM's residual vector (2N,) from the padded (V, 2, n) one."""
        if self.full:
            return r_pad.transpose(0, 2, 1).ravel()
        return r_pad.ravel()[self.gather]

    def jacobian(self, K, rvecs, m, theta_jac, tr, st, extra):
        """The :class:`_PaddedJacobian` at the state ``st`` of :meth:`project`."""
        (w00, w01, w10, w11), _, _ = tr
        V, n = self.V, self.n
        x, y, iz, Rp, r = st["x"], st["y"], st["iz"], st["Rp"], st["r"]
        nth, nf = theta_jac.shape
        H = np.empty((V, 10 + nf, 2, n))
        G, L = H[:, :4 + nf], H[:, 4 + nf:]
        Jl_T = rotation_left_jacobian(rvecs).transpose(0, 2, 1)
        fx, fy = K[0, 0], K[1, 1]
        cross = np.empty((V, 3, n))
        tmp = np.empty((V, n))
        for c, (wa, wb) in enumerate(((w00, w01), (w10, w11))):
            G[:, 0, c], G[:, 1, c], G[:, 2, c], G[:, 3, c] = wa * x, wb * y, wa, wb
            a, b = wa * (fx * iz), wb * (fy * iz)
            cz = -(a * x + b * y)
            L[:, 3, c], L[:, 4, c], L[:, 5, c] = a, b, cz
            for k, (i, j, u, v) in enumerate(((1, 2, cz, b), (2, 0, a, cz), (0, 1, b, a))):
                np.multiply(Rp[:, i], u, out=cross[:, k])  # (R p) x (a, b, cz)
                np.subtract(cross[:, k], np.multiply(Rp[:, j], v, out=tmp), out=cross[:, k])
            np.matmul(Jl_T, cross, out=L[:, 0:3, c])
        # dr/dtheta = -W dU/dtheta at q_obs + r, written straight into G when every theta is free,
        # then the internal parameters' Jacobian
        _, _, dU = m.forward_xy(self.qx + r[:, 0], self.qy + r[:, 1], 2, values=False)
        if not np.all(np.isfinite(dU)):  # q_obs + r beyond a model's domain (near its 90-degree edge)
            _, _, dU0 = m.forward_xy(self.qx, self.qy, 2, values=False)
            dU = np.where(np.isfinite(dU), dU, dU0)
        Gi = G[:, 4:]
        Gt = Gi if nf == nth else np.empty((V, nth, 2, n))
        for c, (wa, wb) in enumerate(((w00, w01), (w10, w11))):
            na, nb = -wa, -wb
            for i in range(nth):
                np.add(np.multiply(na, dU[0, i], out=tmp), nb * dU[1, i], out=Gt[:, i, c])
        _apply_parameter_jacobian(Gt, theta_jac, Gi)
        return _PaddedJacobian(H, 4 + nf, r, self, extra)


def _apply_parameter_jacobian(Gt, T, out):
    """The chain rule to internal parameters over axis 1 of (V, k, 2, n) arrays:
    ``out[:, i] = sum_k T[k, i] Gt[:, k]``. ``out is Gt`` (square ``T``, in place): only the
    columns where ``T`` differs from the identity change (a few for
    :func:`lenscal.methods.fit._valley_parameterisation`); otherwise ``T`` selects columns (fixed centre)."""
    if out is not Gt:
        sel = [int(np.flatnonzero(T[:, i])[0]) for i in range(T.shape[1])]
        if not np.array_equal(T, np.eye(T.shape[0])[:, sel]):
            raise ValueError("a non-square parameter Jacobian must be a column selection")
        out[...] = Gt[:, sel]
        return
    E = T - np.eye(len(T))
    targets = np.flatnonzero(np.any(E != 0, axis=0))
    off = E[np.ix_(targets, targets)]
    src = Gt.copy() if np.any(off[~np.eye(len(targets), dtype=bool)] != 0) else Gt  # a changed column feeds another
    for i in targets:
        acc = src[:, i] * T[i, i]
        for k in np.flatnonzero(E[:, i]):
            if k != i:
                acc += T[k, i] * src[:, k]
        out[:, i] = acc


ARROW_MIN_UNKNOWNS = 1000  # from this many unknowns (~165 views) the normal matrix is kept by its blocks
PRODUCT_ELEMENTS = 4_000_000  # the padded Jacobian's weighted products over this many entries of H at a time (32 MB)


@dataclass(frozen=True)
class _PaddedJacobian:
    """``[G | blockdiag(L_j)]`` of :class:`_PaddedProblem` (plus dense ``extra`` rows at the end)
    for the LM, stored per view as one array ``H`` (V, ng + 6, 2, n) = ``[G_j; L_j]`` (component-
    major): ``normal(r, w)`` is one batched product ``H_j H_j^T``; ``toarray()`` for tests."""

    H: np.ndarray
    ng: int
    r_pad: np.ndarray
    problem: _PaddedProblem
    extra: np.ndarray | None

    @property
    def G(self):
        return self.H[:, :self.ng]

    @property
    def L(self):
        return self.H[:, self.ng:]

    @property
    def shape(self):
        return (self.problem.n_res + (0 if self.extra is None else len(self.extra)), self.ng + 6 * self.problem.V)

    def normal(self, r, w=None):
        """``(J^T W J, J^T W r)``; ``r`` is the compact residual of the state this Jacobian was
        taken at (its padded copy is used), ``w`` per-residual weights (compact) or None."""
        V, ng = self.problem.V, self.ng
        M = self.problem.n_res
        B, b = self._view_products(w)  # (V, ng + 6, ng + 6): [[G G', G L'], [L G', L L']] per view
        N = ng + 6 * V
        g = np.concatenate([b[:, :ng].sum(0), b[:, ng:].ravel()])
        arrow = ArrowNormal(B[:, :ng, :ng].sum(0), B[:, :ng, ng:], B[:, ng:, ng:])
        if N >= ARROW_MIN_UNKNOWNS:  # by its blocks: memory of the views, not of their square
            try:
                arrow.add_rows(self.extra, g, r[M:], None if w is None else w[M:])
                return arrow, g
            except ValueError:  # rows that couple the views: dense after all
                pass
        A = arrow.toarray()
        add_dense_rows(A, g, self.extra, r[M:], None if w is None else w[M:])
        return A, g

    def _view_products(self, w, with_b=True):
        """Each view's ``H_j W H_j^T`` (V, ng + 6, ng + 6) and ``H_j W r_j`` (V, ng + 6) (None
        without ``with_b``), over chunks of views: the weighted copy of ``H`` is a chunk's."""
        V, ng, n = self.problem.V, self.ng, self.problem.n
        H = self.H.reshape(V, ng + 6, 2 * n)
        wp = None if w is None else self._padded_weights(w)
        rp = self.r_pad.reshape(V, 2 * n, 1)
        B = np.empty((V, ng + 6, ng + 6))
        b = np.empty((V, ng + 6)) if with_b else None
        step = max(1, PRODUCT_ELEMENTS // H[0].size)
        for i in range(0, V, step):
            Hc = H[i:i + step]
            Hw = Hc if wp is None else Hc * wp[i:i + step, None, :]
            np.matmul(Hw, Hc.transpose(0, 2, 1), out=B[i:i + step])
            if with_b:
                b[i:i + step] = (Hw @ rp[i:i + step])[..., 0]
        return B, b

    def _padded_weights(self, w):
        """Per-residual weights ``w`` (compact, the LM's order) as (V, 2n) padded (0 where missing)."""
        V, n, M = self.problem.V, self.problem.n, self.problem.n_res
        if self.problem.full:
            return w[:M].reshape(V, n, 2).transpose(0, 2, 1).reshape(V, 2 * n)
        wp = np.zeros(V * 2 * n)
        wp[self.problem.gather] = w[:M]
        return wp.reshape(V, 2 * n)

    def sandwich(self, X, w=None) -> np.ndarray:
        """``X^T J^T W J X`` (k, k) for a dense ``X`` (ng + 6 V, k) from each view's own block
        ``H_j W H_j^T``: the N x N normal matrix is never formed (as
        :meth:`lenscal.estimation.lm.BlockJacobian.sandwich`)."""
        V, ng = self.problem.V, self.ng
        B, _ = self._view_products(w, with_b=False)  # (V, ng + 6, ng + 6)
        Y = np.concatenate([np.broadcast_to(X[:ng], (V,) + X[:ng].shape),
                            X[ng:].reshape(V, 6, -1)], axis=1)  # (V, ng + 6, k): each view's rows of X
        out = np.einsum("vik,vij,vjl->kl", Y, B, Y, optimize=True)
        return out + dense_rows_sandwich(self.extra, X, None if w is None else w[self.problem.n_res:])

    def block_gradients(self, r, w=None) -> np.ndarray:
        """(V, ng + 6 V): row j is ``J^T W_j r`` over view j's residuals only (the dense rows
        excluded), as :meth:`lenscal.estimation.lm.BlockJacobian.block_gradients`."""
        V, ng, n = self.problem.V, self.ng, self.problem.n
        H = self.H.reshape(V, ng + 6, 2 * n)
        rp = self.r_pad.reshape(V, 2 * n)
        if w is not None:
            rp = rp * self._padded_weights(w)
        b = (H @ rp[:, :, None])[..., 0]  # (V, ng + 6)
        return block_scores(b[:, :ng], b[:, ng:], np.arange(V))

    def toarray(self) -> np.ndarray:
        """The dense Jacobian in the LM's (compact) residual order."""
        V, ng, n = self.problem.V, self.ng, self.problem.n
        J = np.zeros((V, 2, n, ng + 6 * V))
        J[..., :ng] = self.G.transpose(0, 2, 3, 1)
        for j in range(V):
            J[j, :, :, ng + 6 * j: ng + 6 * (j + 1)] = self.L[j].transpose(1, 2, 0)
        if self.problem.full:
            J = J.transpose(0, 2, 1, 3).reshape(V * n * 2, -1)
        else:
            J = J.reshape(V * 2 * n, -1)[self.problem.gather]
        return J if self.extra is None else np.vstack([J, self.extra])


def refine_full(q_views, p_board, model: DistortionModel, K, rvecs, tvecs, *, image_size, fix_centre=False,
                centre_prior=None, prior_about="principal_point", loss="linear", f_scale=1.0, max_iter=100,
                exact=False, ftol=1e-8, centre_sigma=None, chi2_tol=CHI2_TOL) -> FullRefinement:
    """Jointly refine (fx, fy, cx, cy), poses (rvec, tvec per view) and the distortion (+ centre).

    ``q_views``: (N, 2) distorted corners per view (NaN = missing); ``p_board``: (N, 3) board points.
    ``exact`` as in :func:`lenscal.methods.fit.fit_homography_constrained` (default: the first-order
    transfer of the distorted-image residual, no iterative inverse). ``centre_prior = (c0, w)``:
    Gaussian prior ``w * (centre - c)`` on the distortion centre about ``c`` = the principal point
    (``prior_about="principal_point"``, default: lenses are centred on their optical axis to within
    manufacturing tolerance) or the fixed ``c0`` (``prior_about="image_centre"``).
    ``centre_sigma`` (px): the prior's weight follows the fit's own noise, ``w = sigma_hat /
    centre_sigma`` with ``sigma_hat^2 = sum r^2 / (2N - n_params)`` recomputed at every accepted
    step (``centre_prior``'s ``w`` is then only the start). Its fixed point is the MAP estimate with
    the noise level unknown (the stationary point of ``M/2 log sum r^2 + |c - c_pp|^2 / (2
    centre_sigma^2)``): the prior vanishes on noise-free data, holds the centre while the start's
    model error is large, and needs no noise estimate beforehand.
    ``ftol``: relative cost decrease that stops the LM. With M residuals of noise sigma the cost is
    about M sigma^2 / 2, so 1e-8 is a change of chi^2 by ~1e-8 M (3e-4 for 15 views of 1120
    corners): statistically nothing. Tighter only crawls along the flat centre valley (1e-9: 9.9
    instead of 7.2 iterations on 25 simulated data sets, field errors equal to 3 digits) and
    spends rejected steps on round-off. ``chi2_tol``: the LM's ftol is at least ``chi2_tol / dof``,
    a step lowering chi^2 by less than ``chi2_tol`` (0.01) ends it whatever the data's size: on the
    soft lens the refit after setting one corner aside crawled 29-43 steps along the valley, each
    lowering chi^2 by 1e-4-1e-2 (0.08 in all), now 2 (the paper's simulation, hard/soft, sigma
    0.1-1, seeds 0-7: mean field errors equal to 3 digits, the final fit's mean steps 6.1 -> 4.4).
    The damping starts
    at 1e-6 (of the Moré scale): from Zhang's closed-form start the first Gauss-Newton steps are
    good (13.9 -> 10.2 LM iterations on average over 15 simulated data sets vs 1e-4, same optima).
    Every residual below 1e-8 px is an exact fit (noise-free simulation) and stops it ("atol"):
    there the parameters along the flat centre valley are as good as the data make them.
    A rejected step is retried at a damping that at least halves it (the LM's
    ``shrink_on_reject``): 14-21 % fewer trial steps on the soft lens (seeds 0-9, sigma 0.1-1),
    none saved or lost on the hard one.
    """
    if model.closed_form != "undistort":  # the first-order transfer needs the closed-form undistortion
        exact = True
    p_board = np.asarray(p_board, float)
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    p_all = np.concatenate([p_board[m] for m in masks])
    q_obs = np.concatenate([np.asarray(q, float)[m] for q, m in zip(q_views, masks)])
    counts = np.array([m.sum() for m in masks])
    starts = 2 * np.concatenate([[0], np.cumsum(counts)])
    V = len(q_views)
    N = len(q_obs)
    P = len(model.theta)
    free = np.arange(P - 2) if fix_centre else np.arange(P)
    nf = free.size
    to_theta, theta_jac, from_theta = _valley_parameterisation(model, free)
    with_barrier = not fix_centre
    with_prior = centre_prior is not None and not fix_centre
    cache = {"x": None, "q_d": q_obs.copy(), "w": None if centre_prior is None else float(centre_prior[1])}
    dof = max(2 * N - (4 + nf + 6 * V), 1)

    def unpack(x):
        Kx = np.array([[x[0], 0, x[2]], [0, x[1], x[3]], [0, 0, 1.0]])
        return Kx, to_theta(x[4:4 + nf]), x[4 + nf:].reshape(V, 6)

    penalty = getattr(model, "penalty_rows", None)  # a model's own rows (a spline field's smoothness)
    n_pen = len(penalty()[0]) if penalty is not None else 0

    def extra(theta, x):
        about = x[2:4] if prior_about == "principal_point" else None
        r, E = centre_terms(theta[-2:], image_size if with_barrier else None,
                            (centre_prior[0], cache["w"]) if with_prior else None, about)
        Tj = theta_jac(x[4:4 + nf])
        full = np.zeros((len(r) + n_pen, 4 + nf + 6 * V))
        if n_pen:
            rp, Ep = model.with_theta(theta).penalty_rows()
            full[:n_pen, 4:4 + nf] = Ep @ Tj
            r = np.concatenate([rp, r])
        if not len(r):
            return r, None
        full[n_pen:, 4:4 + nf] = E @ Tj[-2:]
        if with_prior and prior_about == "principal_point":
            full[-2:, 2:4] = -cache["w"] * np.eye(2)
        return r, full

    def outside(jac):
        """The residual where the model cannot be evaluated at every corner (a trial step beyond its
        domain: rejected by the LM); at an accepted point it is an error."""
        if jac:
            raise EstimationError("the distortion model cannot be evaluated at every corner (a corner beyond the "
                                  "model's field of view, or non-finite parameters)")
        return np.full(2 * N + n_pen + 2 * (with_barrier + with_prior), np.inf)

    def residual_first_order(x, jac):
        if not np.all(np.isfinite(x)):
            return outside(jac)
        Kx, theta, poses = unpack(x)
        if cache["x"] is None or not np.array_equal(x, cache["x"]):
            m = model.with_theta(theta)
            tr = prob.transfer(m)
            if tr is None:
                return outside(jac)
            st = prob.project(Kx, poses[:, :3], poses[:, 3:], tr)
            cache.update(x=x.copy(), m=m, tr=tr, st=st, r=prob.compact(st["r"]))
        if jac and with_prior and centre_sigma is not None:  # the prior follows the fit's noise
            cache["w"] = float(np.sqrt(np.sum(cache["r"] ** 2) / dof)) / centre_sigma
        re, E = extra(theta, x)
        r = np.concatenate([cache["r"], re])
        if not jac:
            return r
        return r, prob.jacobian(Kx, poses[:, :3], cache["m"], theta_jac(x[4:4 + nf]), cache["tr"], cache["st"], E)

    def residual_exact(x, jac):
        if not np.all(np.isfinite(x)):
            return outside(jac)
        Kx, theta, poses = unpack(x)
        q_p, dpose, dk = project_views(p_all, starts // 2, Kx, poses[:, :3], poses[:, 3:], jacobian=jac)
        if cache["x"] is None or not np.array_equal(x, cache["x"]):  # else: the trial just taken
            tr = _ExactTransfer(model.with_theta(theta), q_obs, cache["q_d"])
            res2 = tr.residual(q_p)
            if res2 is None:
                return outside(jac)
            cache.update(x=x.copy(), tr=tr, r=res2)
        tr = cache["tr"]
        if jac and with_prior and centre_sigma is not None:  # the prior follows the fit's noise
            cache["w"] = float(np.sqrt(np.sum(cache["r"] ** 2) / dof)) / centre_sigma
        re, E = extra(theta, x)
        r = np.concatenate([cache["r"].ravel(), re])
        if not jac:
            return r
        cache["q_d"] = tr.q_d  # warm start of the next inverse
        KL = np.matmul(tr.dres_dqp(), np.concatenate([dk, dpose], axis=2)).reshape(2 * N, 10)  # one stacked product
        G = np.concatenate([KL[:, :4], tr.dres_dtheta().reshape(2 * N, P) @ theta_jac(x[4:4 + nf])], axis=1)
        return r, BlockJacobian(G, KL[:, 4:], starts, E)

    x0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], from_theta(model.theta),
                         np.column_stack([rvecs, tvecs]).ravel()])
    if not exact:
        prob = _PaddedProblem(q_views, p_board, masks, model.centre)
    res = levenberg_marquardt(residual_exact if exact else residual_first_order, x0, loss=loss, f_scale=f_scale,
                              loss_group=2, max_iter=max_iter, ftol=max(ftol, chi2_tol / dof), xtol=1e-10,
                              gtol=1e-10, atol=1e-8, lambda0=1e-6, shrink_on_reject=True,
                              linear_solver=lambda A, b: solve_arrow(A, b, 4 + nf, 6))  # views' poses eliminated
    Kx, theta, poses = unpack(res.x)
    rr = res.residual[:2 * N].reshape(N, 2)
    diag = {"success": res.success, "status": res.status, "message": res.message, "iterations": res.nit,
            "cost": res.cost, "rms_px": float(np.sqrt(np.mean(np.sum(rr ** 2, 1)))),
            "view_rms_px": np.sqrt(np.add.reduceat(np.sum(rr ** 2, 1), starts[:-1] // 2) / counts).tolist(),
            "noise_px": float(np.sqrt(np.sum(rr ** 2) / dof))}
    if with_prior:
        diag["centre_prior"] = {"about": prior_about, "weight": cache["w"],
                                "sigma_px": None if centre_sigma is None else float(centre_sigma)}
    # uncertainty of (fx, fy, cx, cy, free theta): poses eliminated, internal -> theta parameters
    A = res.normal_matrix
    S = A.schur() if isinstance(A, ArrowNormal) else _schur_theta(A, 4 + nf, V, block=6)
    T = np.eye(4 + nf)
    T[4:, 4:] = theta_jac(res.x[4:4 + nf])[free]
    Ti = np.linalg.inv(T)
    S = Ti.T @ S @ Ti
    sigma2 = 2 * res.cost / max(2 * N - len(res.x), 1)
    names = ["fx", "fy", "cx", "cy"] + [model.theta_names[i] for i in free]
    diag["uncertainty"] = theta_uncertainty(S, names, sigma2)
    residual = residual_exact if exact else residual_first_order
    diag["uncertainty_view_noise"], diag["uncertainty_view_cluster"] = _view_noise_uncertainty(
        residual, res, T, names, starts, counts, dof, loss, f_scale)
    return FullRefinement(model.with_theta(theta), Kx, poses[:, :3].copy(), poses[:, 3:].copy(), diag)


def _view_noise_uncertainty(residual, res, T, names, starts, counts, dof, loss="linear", f_scale=1.0):
    """The covariance of (fx, fy, cx, cy, free theta) with each view's own noise level: the
    M-estimator's sandwich ``A^-1 (J^T W V W J) A^-1`` (``A`` the cost's Gauss-Newton Hessian with
    the prior and barrier rows: ``J^T J`` for the linear loss, ``J^T (rho' + z rho'') J`` for a
    robust one; ``W = rho'`` its weights at the solution, 1 for the linear loss; ``V`` the
    per-residual variance: view j's ``sigma_j^2 = sum w^2 r^2 / sum w^2`` over its residuals,
    times ``2N / dof``; the prior's rows the overall ``sigma^2``); the poses marginalised,
    internal parameters -> theta (``T``). The noise grows with the board's tilt (the simulation's
    doubles at 70 degrees): one pooled sigma under-predicts the spread of the distortion, which the
    steep views determine most. Same keys as :func:`lenscal.methods.fit.theta_uncertainty`,
    ``sigma_px`` per view. Also returned: the same with the views as clusters (meat
    ``V/(V-1) sum_j g_j g_j^T``, ``g_j = J^T W_j r`` the score of view j's residuals), which holds
    when a view's corner errors are correlated (real data) but needs many views (rank <= V)."""
    r, jac = (res.residual, res.jacobian) if res.jacobian is not None else residual(res.x, True)
    M = 2 * int(np.sum(counts))
    if loss == "linear":
        w = np.ones(len(r))
        A = res.normal_matrix
    else:  # per corner (the loss groups the two coordinates), as the LM's
        z = (r * r).reshape(-1, 2).sum(1) / f_scale ** 2
        _, d1 = robust_loss(z, loss)
        d2 = -1 / (1 + z) ** 2 if loss == "cauchy" else np.where(z <= 1, 0.0, -0.5 * np.fmax(z, 1) ** -1.5)
        w = np.repeat(d1, 2)
        # the cost's Hessian: J^T (rho' I + 2 rho'' r r^T / f^2) J, the 2x2 block taken isotropic
        # (its expectation for isotropic noise): rho' + z rho''; the IRLS J^T W J alone is too stiff
        A = jac.normal(r, np.repeat(d1 + z * d2, 2))[0]
    w2 = w[:M] ** 2
    e = np.add.reduceat(w2 * r[:M] ** 2, starts[:-1])
    s2 = e / np.add.reduceat(w2, starts[:-1]) * (M / dof)
    sigma2 = float(np.sum(e) / np.sum(w2) * (M / dof))
    v = np.concatenate([np.repeat(s2, 2 * counts) * w2, np.full(len(r) - M, sigma2) * w[M:] ** 2])
    ng = T.shape[0]
    X = arrow_inverse_columns(A, ng, 6)  # the first ng columns of A^-1, the views' poses eliminated
    C = T @ jac.sandwich(X, v) @ T.T  # X^T (J^T V J) X, view by view
    std = np.sqrt(np.clip(np.diag(C), 0, None))
    d = np.where(std > 0, std, 1)
    out = {"names": list(names), "std": std.tolist(), "correlation": (C / np.outer(d, d)).tolist(),
           "sigma_px": np.sqrt(s2).tolist(), "noise": "per view (sandwich)", "loss": loss}
    # views as clusters: the score of each view's residuals summed before squaring, so that any
    # correlation of a view's corner errors (real data: 0.1-0.8 between neighbours) counts
    scores = jac.block_gradients(r, w) @ X  # (V, ng): each view's score, mapped
    meat_c = jac.sandwich(X, np.concatenate([np.zeros(M), np.full(len(r) - M, sigma2) * w[M:] ** 2]))
    meat_c = (meat_c + scores.T @ scores) * (len(counts) / max(len(counts) - 1, 1))
    Cc = T @ meat_c @ T.T
    sc = np.sqrt(np.clip(np.diag(Cc), 0, None))
    dc = np.where(sc > 0, sc, 1)
    clustered = {"names": list(names), "std": sc.tolist(), "correlation": (Cc / np.outer(dc, dc)).tolist(),
                 "noise": "views as clusters (sandwich)", "loss": loss}
    return out, clustered


@dataclass(frozen=True)
class ViewBlocks:
    """Per-view normal equations of the distorted-image residual with every view's pose eliminated
    (:func:`view_blocks`), over the global parameters ``names`` = fx, fy, cx, cy, then the model's
    theta. For a change ``d`` of the global parameters, view ``j``'s residual energy after its
    own best pose step is, to second order, ``e[j] + 2 d.b[j] + d.S[j].d`` (px^2)."""

    names: list
    e: np.ndarray      # (V,) residual energy at the point, after the view's Gauss-Newton pose step
    b: np.ndarray      # (V, ng) reduced gradients G_j^T P_j r_j
    S: np.ndarray      # (V, ng, ng) reduced normal matrices G_j^T P_j G_j
    n: np.ndarray      # (V,) corners per view


def view_blocks(q_views, p_board, model: DistortionModel, K, rvecs, tvecs) -> ViewBlocks:
    """The :class:`ViewBlocks` of ``model`` (closed form in the undistort direction; first-order
    transfer, as the refinement) at K and the poses (rvecs, tvecs (V, 3)), for every parameter of
    ``model`` (centre included): what a cross-validation or a nested model comparison needs
    without refitting. One Jacobian, one batched product, a 6x6 solve per view."""
    p_board = np.asarray(p_board, float)
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    prob = _PaddedProblem(q_views, p_board, masks, model.centre)
    K = np.asarray(K, float)
    rvecs, tvecs = np.asarray(rvecs, float), np.asarray(tvecs, float)
    tr = prob.transfer(model)
    if tr is None:
        raise EstimationError("the distortion model cannot be evaluated at every corner")
    st = prob.project(K, rvecs, tvecs, tr)
    P = len(model.theta)
    jac = prob.jacobian(K, rvecs, model, np.eye(P), tr, st, None)
    V, n = prob.V, prob.n
    ng = 4 + P
    H = jac.H.reshape(V, ng + 6, 2 * n)
    r = st["r"].reshape(V, 2 * n)
    B = H @ H.transpose(0, 2, 1)
    g = (H @ r[:, :, None])[..., 0]
    Agl, All = B[:, :ng, ng:], B[:, ng:, ng:]
    rhs = np.concatenate([Agl.transpose(0, 2, 1), g[:, ng:, None]], axis=2)
    X = np.linalg.solve(All, rhs)
    S = B[:, :ng, :ng] - Agl @ X[:, :, :ng]
    b = g[:, :ng] - (Agl @ X[:, :, ng:])[..., 0]
    e = np.einsum("vi,vi->v", r, r) - np.einsum("vi,vi->v", g[:, ng:], X[:, :, ng])
    names = ["fx", "fy", "cx", "cy"] + list(model.theta_names)
    return ViewBlocks(names, e, b, S, np.array([int(m.sum()) for m in masks]))
