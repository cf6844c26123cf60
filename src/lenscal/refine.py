"""Final joint refinement (``refine="full"``): K, every pose and the distortion with its own
centre, by the reprojection error in the distorted image.

A shared K and 6-DOF poses constrain the ideal image more than free homographies do (8 - 6 = 2
extra degrees of freedom per view), which matters at high noise. Residual
``D_theta(pi(K, R_j, t_j, p)) - q_obs`` in pixels; D is the model's distort direction with the
implicit-function Jacobians; pi the pinhole projection (zero skew). Same centre prior and barrier
as the homography fit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .distortion import DistortionModel, matmul2
from .fit import (_ExactTransfer, _FirstOrderTransfer, _schur_theta, _valley_parameterisation, centre_terms,
                  theta_uncertainty)
from .lm import BlockJacobian, levenberg_marquardt
from .pinhole import project_views

__all__ = ["refine_full", "FullRefinement"]


@dataclass(frozen=True)
class FullRefinement:
    model: DistortionModel
    K: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray
    diagnostics: dict


def refine_full(q_views, p_board, model: DistortionModel, K, rvecs, tvecs, *, image_size, fix_centre=False,
                centre_prior=None, prior_about="principal_point", loss="linear", f_scale=1.0, max_iter=100,
                exact=False, ftol=1e-8, centre_sigma=None) -> FullRefinement:
    """Jointly refine (fx, fy, cx, cy), poses (rvec, tvec per view) and the distortion (+ centre).

    ``q_views``: (N, 2) distorted corners per view (NaN = missing); ``p_board``: (N, 3) board points.
    ``exact`` as in :func:`lenscal.fit.fit_homography_constrained` (default: the first-order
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
    spends rejected steps on round-off. The damping starts
    at 1e-6 (of the Moré scale): from Zhang's closed-form start the first Gauss-Newton steps are
    good (13.9 -> 10.2 LM iterations on average over 15 simulated data sets vs 1e-4, same optima).
    Every residual below 1e-8 px is an exact fit (noise-free simulation) and stops it ("atol"):
    there the parameters along the flat centre valley are as good as the data make them.
    """
    if model.closed_form != "undistort":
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

    def extra(theta, x):
        about = x[2:4] if prior_about == "principal_point" else None
        r, E = centre_terms(theta[-2:], image_size if with_barrier else None,
                            (centre_prior[0], cache["w"]) if with_prior else None, about)
        if not len(r):
            return r, None
        full = np.zeros((len(r), 4 + nf + 6 * V))
        full[:, 4:4 + nf] = E @ theta_jac(x[4:4 + nf])[-2:]
        if with_prior and prior_about == "principal_point":
            full[-2:, 2:4] = -cache["w"] * np.eye(2)
        return r, full

    def residual(x, jac):
        Kx, theta, poses = unpack(x)
        q_p, dpose, dk = project_views(p_all, starts // 2, Kx, poses[:, :3], poses[:, 3:], jacobian=jac)
        if cache["x"] is not None and np.array_equal(x, cache["x"]):
            tr = cache["tr"]
        else:
            tr = (_ExactTransfer if exact else _FirstOrderTransfer)(model.with_theta(theta), q_obs, cache["q_d"])
            res2 = tr.residual(q_p) if tr.ok else None
            if res2 is None:
                return np.full(2 * N + 2 * (with_barrier + with_prior), np.inf)
            cache.update(x=x.copy(), tr=tr, r=res2)
        if jac and with_prior and centre_sigma is not None:  # the prior follows the fit's noise
            cache["w"] = float(np.sqrt(np.sum(cache["r"] ** 2) / dof)) / centre_sigma
        re, E = extra(theta, x)
        r = np.concatenate([cache["r"].ravel(), re])
        if not jac:
            return r
        if exact:
            cache["q_d"] = tr.q_d
        dD_dq, dD_dth = tr.dres_dqp(), tr.dres_dtheta()
        KL = matmul2(dD_dq, np.concatenate([dk, dpose], axis=2)).reshape(2 * N, 10)  # one stacked product
        G = np.concatenate([KL[:, :4], dD_dth.reshape(2 * N, P) @ theta_jac(x[4:4 + nf])], axis=1)
        return r, BlockJacobian(G, KL[:, 4:], starts, E)

    x0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], from_theta(model.theta),
                         np.column_stack([rvecs, tvecs]).ravel()])
    res = levenberg_marquardt(residual, x0, loss=loss, f_scale=f_scale, loss_group=2, max_iter=max_iter,
                              ftol=ftol, xtol=1e-10, gtol=1e-10, atol=1e-8, lambda0=1e-6)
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
    A = np.asarray(res.normal_matrix)
    S = _schur_theta(A, 4 + nf, V, block=6)
    T = np.eye(4 + nf)
    T[4:, 4:] = theta_jac(res.x[4:4 + nf])[free]
    Ti = np.linalg.inv(T)
    S = Ti.T @ S @ Ti
    sigma2 = 2 * res.cost / max(2 * N - len(res.x), 1)
    names = ["fx", "fy", "cx", "cy"] + [model.theta_names[i] for i in free]
    diag["uncertainty"] = theta_uncertainty(S, names, sigma2)
    return FullRefinement(model.with_theta(theta), Kx, poses[:, :3].copy(), poses[:, 3:].copy(), diag)
