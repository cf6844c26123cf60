"""Poses of many views at once: the reprojection residuals of every view through a distortion
model (:class:`PoseProblem`) and their refinement (:func:`refine_poses`), one vectorised
Levenberg-Marquardt with a 6x6 block per view (:func:`lenscal.estimation.lm.batched_levenberg_marquardt`).

A pose ``(rvec, tvec)`` maps board points to camera coordinates (board -> camera).
"""
from __future__ import annotations

import cv2
import numpy as np

from .linalg import inv2x2
from .lm import batched_levenberg_marquardt
from .pinhole import rodrigues

__all__ = ["PoseProblem", "refine_poses", "rotation_vectors"]


def rotation_vectors(R):
    """Rotation vectors (V, 3) of rotation matrices (V, 3, 3) (cv2.Rodrigues per view)."""
    return np.array([cv2.Rodrigues(np.ascontiguousarray(r))[0].ravel() for r in R]).reshape(-1, 3)


def _scatter(a, vi, pi, k, N):
    """Values ``a`` (..., M) of the masked points (view ``vi``, point ``pi``) into (..., k*N), zeros elsewhere."""
    out = np.zeros(a.shape[:-1] + (k, N))
    out[..., vi, pi] = a
    return out.reshape(a.shape[:-1] + (k * N,))


class PoseProblem:
    """Distorted (or, ``model`` None, ideal) reprojection residuals of every view at once.

    ``q_obs`` (V, N, 2) observed pixels, ``mask`` (V, N) the corners that count, ``p3`` (N, 3)
    board points. :meth:`evaluate` takes poses ``R`` (V, 3, 3), ``t`` (V, 3) of a subset of views
    and returns per view the cost 0.5 |r|^2, the 6x6 normal matrix and gradient of the local pose
    increment (w, dt) acting in the camera frame (``p_cam' = exp([w]x) p_cam + dt``, i.e.
    ``R' = exp([w]x) R``, ``t' = exp([w]x) t + dt``; analytic Jacobians), the
    distorted re-projections and a per-view flag of points whose distortion could not be solved.
    For a model closed form in the undistort direction, ``D = U^-1`` is solved per point by
    Newton from ``q_start`` (the previous re-projection), to ``tol`` px at an orientation-
    preserving root, as :func:`lenscal.models.base.invert`.
    """

    def __init__(self, model, K, p3, q_obs, mask, tol=1e-10, newton_iter=20):
        self.model, self.K = model, np.asarray(K, float)
        self.p3 = np.asarray(p3, float)
        self.q_obs, self.mask = q_obs, mask
        self.V, self.N = mask.shape
        self.tol, self.newton_iter = tol, newton_iter
        self.iterative = model is not None and model.closed_form == "undistort"

    def evaluate(self, views, R, t, q_start, fj_start=None):
        """``views`` (k,) view indices, ``R`` (k,3,3), ``t`` (k,3), ``q_start`` (k, N, 2) or None,
        ``fj_start`` (k, N, 6) the model's value and d/dq at ``q_start`` when known (the ``fj``
        this method returned with it). Returns cost, A, g, q, failed, fj."""
        k, N = len(views), self.N
        msk = self.mask[views]  # (k, N)
        full = bool(msk.all())
        sel = None if full else msk.ravel()

        def pick(a):  # (k, N, ...) -> the masked points, view-major (M, ...)
            a = a.reshape((k * N,) + a.shape[2:])
            return a if full else a[sel]

        # camera-frame points, one (N, 3) x (3, 3k) product for all views
        pc = (self.p3 @ R.reshape(3 * k, 3).T).reshape(N, k, 3).transpose(1, 0, 2) + t[:, None, :]
        pc = pick(pc)
        X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
        iz = 1.0 / Z
        x, y = X * iz, Y * iz
        fx, s, cx, fy, cy = self.K[0, 0], self.K[0, 1], self.K[0, 2], self.K[1, 1], self.K[1, 2]
        qi = np.column_stack([fx * x + s * y + cx, fy * y + cy])
        # local pose increment acting in the camera frame: d p_cam = w x p_cam + dt;
        # d(x, y)/d p_cam = [[1/z, 0, -x/z], [0, 1/z, -y/z]]. Rows of Jx, Jy: d/d(w1 w2 w3 t1 t2 t3).
        Ju, Jv = np.empty((6, len(x))), np.empty((6, len(x)))
        np.multiply(x, y, out=Jv[1])
        np.multiply(Jv[1], -fx, out=Ju[0])
        np.multiply(x, x, out=Ju[1])
        Ju[1] += 1.0
        Ju[1] *= fx
        np.multiply(y, -fx, out=Ju[2])
        np.multiply(iz, fx, out=Ju[3])
        Ju[4] = 0.0
        np.multiply(x, iz, out=Ju[5])
        Ju[5] *= -fx
        np.multiply(y, y, out=Jv[0])
        Jv[0] += 1.0
        Jv[0] *= -fy
        Jv[1] *= fy
        np.multiply(x, fy, out=Jv[2])
        Jv[3] = 0.0
        np.multiply(iz, fy, out=Jv[4])
        np.multiply(y, iz, out=Jv[5])
        Jv[5] *= -fy
        if s:  # skew: u = fx x + s y + cx
            Ju += (s / fy) * Jv
        bad = ~(Z > 0)
        if self.model is None:
            qd = qi
            Ja, Jb = Ju, Jv
        else:
            if not self.iterative:
                qd, Dq = self.model.forward_dq(qi)
            else:
                qd, Dq, fj = self._solve(qi, pick(q_start) if q_start is not None else None,
                                         pick(fj_start) if fj_start is not None else None, bad)
            Ja = Dq[:, 0, 0] * Ju + Dq[:, 0, 1] * Jv
            Jb = Dq[:, 1, 0] * Ju + Dq[:, 1, 1] * Jv
        qo = pick(self.q_obs[views])
        ru, rv = qd[:, 0] - qo[:, 0], qd[:, 1] - qo[:, 1]
        bad |= ~(np.isfinite(ru) & np.isfinite(rv) & np.isfinite(Ja).all(0) & np.isfinite(Jb).all(0))
        if bad.any():
            vid = pick(np.broadcast_to(np.arange(k)[:, None], (k, N)))
            failed = np.bincount(vid[bad], minlength=k) > 0
            ru, rv = np.where(bad, 0.0, ru), np.where(bad, 0.0, rv)
            Ja, Jb = np.where(bad, 0.0, Ja), np.where(bad, 0.0, Jb)
        else:
            failed = np.zeros(k, bool)
        if not full:  # zero rows for the points that do not count
            vi, pi = np.nonzero(msk)
            Ja, Jb, ru, rv = (_scatter(a, vi, pi, k, N) for a in (Ja, Jb, ru, rv))
        a, b = Ja.reshape(6, k, N).transpose(1, 0, 2), Jb.reshape(6, k, N).transpose(1, 0, 2)  # (k, 6, N)
        A = np.matmul(a, a.transpose(0, 2, 1)) + np.matmul(b, b.transpose(0, 2, 1))
        ru, rv = ru.reshape(k, N), rv.reshape(k, N)
        g = np.matmul(a, ru[:, :, None])[:, :, 0] + np.matmul(b, rv[:, :, None])[:, :, 0]
        cost = 0.5 * (np.einsum("kn,kn->k", ru, ru) + np.einsum("kn,kn->k", rv, rv))
        if full:
            qfull = qd.reshape(k, N, 2)
            fjfull = fj.reshape(k, N, 6) if self.iterative else None
        else:
            qfull = np.full((k * N, 2), np.nan)
            qfull[sel] = qd
            qfull = qfull.reshape(k, N, 2)
            fjfull = None
            if self.iterative:
                fjfull = np.full((k * N, 6), np.nan)
                fjfull[sel] = fj
                fjfull = fjfull.reshape(k, N, 6)
        return cost, A, g, qfull, failed, fjfull

    def _solve(self, qi, qd, fj, bad):
        """Distorted pixels ``D(qi) = U^-1(qi)`` by Newton from ``qd`` (or qi), and ``dD/dqi``;
        points that do not converge go to the shared damped solver from the same start.
        ``fj`` (M, 6): U and dU/dq at ``qd`` when known (saves one evaluation); returned for the
        solution."""
        if qd is None:
            qd = qi.copy()
        else:
            qd = qd.copy()
            start_bad = ~np.all(np.isfinite(qd), 1)
            qd[start_bad] = qi[start_bad]
        qd0 = qd.copy()
        for it in range(self.newton_iter + 1):
            if it == 0 and fj is not None and np.isfinite(fj).all():
                f, Jf = fj[:, :2], fj[:, 2:].reshape(-1, 2, 2)
            else:
                f, Jf = self.model.forward_dq(qd)
            eu, ev = qi[:, 0] - f[:, 0], qi[:, 1] - f[:, 1]
            conv = np.hypot(eu, ev) < self.tol
            if conv.all() or it == self.newton_iter:
                break
            det = Jf[:, 0, 0] * Jf[:, 1, 1] - Jf[:, 0, 1] * Jf[:, 1, 0]
            su = (Jf[:, 1, 1] * eu - Jf[:, 0, 1] * ev) / det
            sv = (Jf[:, 0, 0] * ev - Jf[:, 1, 0] * eu) / det
            fin = np.isfinite(su) & np.isfinite(sv)
            qd[:, 0] += np.where(fin, su, 0.0)
            qd[:, 1] += np.where(fin, sv, 0.0)
        det = Jf[:, 0, 0] * Jf[:, 1, 1] - Jf[:, 0, 1] * Jf[:, 1, 0]
        nc = np.flatnonzero(~(conv & (det > 0) & (Jf[:, 0, 0] + Jf[:, 1, 1] > 0)) & np.all(np.isfinite(qi), 1))
        if nc.size:  # the shared damped solver decides, from the same start (it is per point)
            res = self.model.inverse_info(qi[nc], q0=qd0[nc])
            qd[nc] = res.q
            good = nc[res.converged]
            f, Jf = f.copy(), Jf.copy()
            f[nc], Jf[nc] = np.nan, np.nan
            if good.size:
                f[good], Jf[good] = self.model.forward_dq(qd[good])
            bad[nc[~res.converged]] = True
        return qd, inv2x2(Jf), np.concatenate([f, Jf.reshape(-1, 4)], 1)


def refine_poses(model, K, p3, q_obs, mask, rvecs, tvecs, *, max_iter=50, ftol=1e-12, xtol=1e-12,
                  gtol=1e-10):
    """Poses of all views at once minimising each view's reprojection error
    ``sum |D(K [R|t] p) - q_obs|^2`` over its ``mask``-ed corners (``model`` None: the ideal error
    ``sum |K [R|t] p - q_obs|^2``, i.e. PnP refinement), by one vectorised Levenberg-Marquardt
    with a 6x6 block per view (:func:`lenscal.estimation.lm.batched_levenberg_marquardt`), each view
    stopping on its own. Returns ``rvecs`` (V, 3), ``tvecs`` (V, 3), ``success`` (V,),
    ``failed`` (V,: the distortion could not be solved at some re-projected corner; the pose is
    the start) and the re-projections ``q`` (V, N, 2) at the final poses (NaN off-mask)."""
    prob = PoseProblem(model, K, p3, q_obs, mask)
    V = len(rvecs)
    state = {"R": rodrigues(rvecs)[0], "t": np.array(tvecs, float).reshape(V, 3)}
    if prob.iterative:
        state["q"] = np.array(q_obs, float)

    def evaluate(idx, st):
        cost, A, g, q, failed, fj = prob.evaluate(idx, st["R"], st["t"], st.get("q") if prob.iterative else None,
                                                  st.get("fj"))
        return cost, A, g, failed, ({"q": q} if fj is None else {"q": q, "fj": fj})

    def retract(st, dx):  # the increment acts in the camera frame: pc' = dR pc + dt
        dR = rodrigues(dx[:, :3])[0]
        return dict(st, R=np.matmul(dR, st["R"]), t=np.matmul(dR, st["t"][:, :, None])[:, :, 0] + dx[:, 3:])

    def xnorm(st):
        return np.linalg.norm(np.concatenate([rotation_vectors(st["R"]), st["t"]], 1), axis=1)

    state, success, failed = batched_levenberg_marquardt(evaluate, retract, state, max_iter=max_iter, ftol=ftol,
                                                         xtol=xtol, gtol=gtol, xnorm=xnorm)
    return rotation_vectors(state["R"]), state["t"], success, failed, state["q"]
