"""``nmldc``, the paper's baseline NMLDC: non-metric lens-distortion calibration from straight
lines (Ahmed & Farag 2005, the paper's ref. [24]): the distortion alone, from the rows and columns
of the board having to be straight; then Zhang on the undistorted corners for K. The result is a
:class:`~lenscal.models.PolynomialModel` (radial 2, tangential).
"""
from __future__ import annotations

import time

import numpy as np

from .._checks import check_flag, check_int
from ..calibration import Calibration
from ..errors import EstimationError, InputError
from ..estimation.lm import LOSSES, levenberg_marquardt
from ..estimation.pinhole import calibrate_from_homographies
from ..models import PolynomialModel, make_model
from ..observations import Observations
from .fit import centre_barrier
from .validate import method_entry

__all__ = ["nmldc", "line_distances"]


# --------------------------------------------------------------------------- NMLDC: line geometry
def _padded_lines(obs):
    """All rows and columns of every view with >= 3 detected corners, as a padded index array into
    the concatenation of all views' corners: ``idx`` (L, M) and mask ``w`` (L, M), plus the view
    of each line."""
    n = obs.board.size
    lines = obs.board.lines()
    M = max(len(l) for l in lines)
    idx, w, view = [], [], []
    for j, v in enumerate(obs.views):
        ok = v.valid
        for l in lines:
            good = l[ok[l]]
            if good.size >= 3:
                row = np.zeros(M, int)
                row[: good.size] = good + j * n
                mk = np.zeros(M)
                mk[: good.size] = 1.0
                idx.append(row)
                w.append(mk)
                view.append(j)
    if not idx:
        raise EstimationError("no row or column has 3 or more detected corners")
    return np.array(idx), np.array(w), np.array(view)


def line_distances(Q, w, G=None, *, normals=False):
    """Signed orthogonal distances of padded line points to their total-least-squares lines.

    ``Q`` (L, M, 2) points (any value where ``w`` = 0), ``w`` (L, M) 0/1 weights. Returns
    ``d`` (L, M) distances (0 where w = 0), ``s`` (L,) the RMS extent of each line along its
    direction, ``sqrt(lambda_max / m)`` (px), and with ``G`` = dQ/dtheta (L, M, 2, P) also their
    exact Jacobians ``dd`` (L, M, P) and ``ds`` (L, P) (the line fit moves with the points).
    Without ``G`` and with ``normals``, also the unit normals (L, 2) of the fitted lines.
    """
    fit = _line_fit(Q, w, G)
    if G is None:
        return (fit["d"], fit["ext"], fit["normal"]) if normals else (fit["d"], fit["ext"])
    return fit["d"], fit["ext"], fit["dd"], fit["dext"]


def _line_fit(Q, w, G=None):
    """:func:`line_distances` with everything it computes: ``d``, ``ext``, ``normal`` (L, 2),
    ``direction`` (L, 2) and, with ``G`` (L, M, 2, P), ``dd``, ``dext`` and ``dphi`` (L, P), the
    derivative of each line's direction angle (the normal is (-sin phi, cos phi))."""
    W = w.sum(1)
    m = (w[..., None] * Q).sum(1) / W[:, None]
    D = (Q - m[:, None, :]) * w[..., None]
    Dx, Dy = D[..., 0], D[..., 1]
    Sxx, Syy, Sxy = (Dx * Dx).sum(1), (Dy * Dy).sum(1), (Dx * Dy).sum(1)
    a, b = Sxx - Syy, 2 * Sxy
    rho = np.sqrt(a * a + b * b)
    phi = 0.5 * np.arctan2(b, a)  # direction of the major axis
    c, s_ = np.cos(phi), np.sin(phi)
    nx, ny = -s_, c
    d = (Dx * nx[:, None] + Dy * ny[:, None]) * w
    lam = 0.5 * (Sxx + Syy + rho)
    ext = np.sqrt(lam / W)
    out = {"d": d, "ext": ext, "normal": np.column_stack([nx, ny]), "direction": np.column_stack([c, s_])}
    if G is None:
        return out
    tau = Dx * c[:, None] + Dy * s_[:, None]  # along-line coordinate
    G0 = G[..., 0, :] * w[..., None]  # (L, M, P)
    G1 = G[..., 1, :] * w[..., None]
    gn = G0 * nx[:, None, None] + G1 * ny[:, None, None]  # n . dq/dtheta

    def contract(u, v):  # sum_m u (L, M) * G (L, M, P) -> (L, P)
        return np.matmul(u[:, None, :], G0)[:, 0] + np.matmul(v[:, None, :], G1)[:, 0]

    rho2 = np.where(rho > 0, rho * rho, 1.0)[:, None]
    dphi = contract((a[:, None] * Dy - b[:, None] * Dx) / rho2, (a[:, None] * Dx + b[:, None] * Dy) / rho2)
    dd = (gn - gn.sum(1, keepdims=True) / W[:, None, None] - tau[..., None] * dphi[:, None, :]) * w[..., None]
    rr = np.where(rho > 0, rho, 1.0)[:, None]
    dlam = contract(Dx + (a[:, None] * Dx + b[:, None] * Dy) / rr, Dy + (b[:, None] * Dx - a[:, None] * Dy) / rr)
    out.update(dd=dd, dext=dlam / (2 * ext[:, None] * W[:, None]), dphi=dphi)
    return out


def _jacobian_derivatives(model, q, free):
    """d J_U / d theta (n, 2, 2, len(free)) at pixels ``q`` of a :class:`PolynomialModel`,
    ``J_U = dU/dq`` (second derivatives of the model, in closed form).

    With ``x = (q - c) / S`` and ``U = c + S (x - delta(x))``: ``J_U[i, j] = S_i/S_j (I - d delta_i/dx_j)``;
    delta is linear in the coefficients (radial ``x sum k_i r^2i``, tangential, prism), so
    ``dJ/dk`` is minus the basis' Jacobian, and ``dJ/dc_m = -(1/S_m) dJ/dx_m`` (J depends on
    ``q - c`` only)."""
    cfg = model.config
    S = np.asarray(model.scale, float)
    x = (np.asarray(q, float) - model.centre) / S
    X, Y = x[:, 0], x[:, 1]
    r2 = X * X + Y * Y
    n = len(x)
    k = model.coeffs
    zero = np.zeros(n)
    basis = []  # d(d delta/dx)/d coeff, each (n, 2, 2)
    Hx, Hy = np.zeros((n, 2, 2)), np.zeros((n, 2, 2))  # d/dx_m of d delta/dx (summed over coefficients)
    j = 0
    if cfg["radial"]:
        R1 = np.zeros(n)  # dR/d(r2)
        R2 = np.zeros(n)  # d2R/d(r2)2
        for i in range(1, cfg["radial"] + 1):
            rp = r2 ** i
            dp = i * r2 ** (i - 1)
            basis.append(np.stack([np.stack([rp + 2 * dp * X * X, 2 * dp * X * Y], -1),
                                   np.stack([2 * dp * X * Y, rp + 2 * dp * Y * Y], -1)], -2))
            R1 += k[j] * dp
            if i >= 2:
                R2 += k[j] * i * (i - 1) * r2 ** (i - 2)
            j += 1
        # d/dx_m [R d_ij + 2 R' x_i x_j] = 2 R' x_m d_ij + 2 R' (d_im x_j + x_i d_jm) + 4 R'' x_i x_j x_m
        for m, H in ((0, Hx), (1, Hy)):
            xm = x[:, m]
            for a in range(2):
                for b in range(2):
                    H[:, a, b] += (2 * R1 * xm * (a == b) + 2 * R1 * ((a == m) * x[:, b] + (b == m) * x[:, a])
                                   + 4 * R2 * x[:, a] * x[:, b] * xm)
    if cfg["tangential"]:
        p1, p2 = k[j], k[j + 1]
        basis.append(np.stack([np.stack([6 * X, 2 * Y], -1), np.stack([2 * Y, 2 * X], -1)], -2))
        basis.append(np.stack([np.stack([2 * Y, 2 * X], -1), np.stack([2 * X, 6 * Y], -1)], -2))
        Hx += np.array([[6 * p1, 2 * p2], [2 * p2, 2 * p1]])
        Hy += np.array([[2 * p2, 2 * p1], [2 * p1, 6 * p2]])
        j += 2
    if cfg["prism"]:
        s1, s2 = k[j], k[j + 1]
        basis.append(np.stack([np.stack([2 * X, 2 * Y], -1), np.stack([zero, zero], -1)], -2))
        basis.append(np.stack([np.stack([zero, zero], -1), np.stack([2 * X, 2 * Y], -1)], -2))
        Hx += np.array([[2 * s1, 0.0], [2 * s2, 0.0]])
        Hy += np.array([[0.0, 2 * s1], [0.0, 2 * s2]])
        j += 2
    ratio = (S[:, None] / S[None, :])[None]  # S_i / S_j
    P = len(k)
    out = np.empty((n, 2, 2, len(free)))
    for a, i in enumerate(free):
        if i < P:
            np.multiply(basis[i], -ratio, out=out[..., a])
        else:
            m = i - P
            np.multiply(Hx if m == 0 else Hy, ratio / S[m], out=out[..., a])
    return out


def _closed_form_k1_p1(q_views, board, template: PolynomialModel, rounds=3):
    """Linearised straightness for (k1, p1), the centre fixed at the template's (image centre).

    For three corners a, b, c of one grid line (stride s, a wide baseline), the undistorted points
    ``q' = q - S B(x) k`` are collinear iff ``cross(c' - b', a' - b') = 0``; dropping the term of
    second order in k gives one linear equation per triple, normalised by ``|c-b| |a-b|`` (the sine
    of the turning angle). Solved by least squares; ``rounds`` re-linearisations about the current
    estimate (each one linear solve).
    """
    names = template.param_names
    cols = [names.index("k1")] + ([names.index("p1")] if "p1" in names else [])
    lines = board.lines()
    trip = []
    for l in lines:
        m = len(l)
        s = max(1, (m - 1) // 3)
        if m < 2 * s + 1:
            continue
        i = np.arange(m - 2 * s)
        trip.append(np.column_stack([l[i], l[i + s], l[i + 2 * s]]))
    trip = np.concatenate(trip)
    k = np.zeros(len(names))
    model = template
    # the triples of every view, stacked (view by view, as separate systems would be)
    parts = []
    for q in q_views:
        T = trip[np.all(np.isfinite(q[trip]).reshape(len(trip), -1), 1)]
        if len(T):
            parts.append(q[T])  # (n, 3, 2)
    Q = np.concatenate(parts) if parts else np.zeros((0, 3, 2))
    n_t = len(Q)
    for _ in range(rounds):
        rows, rhs = [], []
        if n_t:
            # undistorted points and d q'/d coeffs (px; exact, the model is linear in its coefficients):
            # one evaluation for the three corners of every triple
            o = model.forward(Q.transpose(1, 0, 2).reshape(-1, 2), jacobians=True)
            U, JJ = o[0].reshape(3, n_t, 2), o[2].reshape(3, n_t, 2, -1)
            (ua, Ja), (ub, Jb), (uc, Jc) = ((U[i], JJ[i]) for i in range(3))
            d1, d2 = uc - ub, ua - ub
            norm = np.hypot(*d1.T) * np.hypot(*d2.T)
            cr = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
            E1 = (Jc - Jb)[:, :, cols]
            E2 = (Ja - Jb)[:, :, cols]
            # cross(d1 + E1 dk, d2 + E2 dk) ~ cr + [cross(E1, d2) + cross(d1, E2)] dk = 0
            A = (E1[:, 0, :] * d2[:, 1:2] - E1[:, 1, :] * d2[:, 0:1]) + (d1[:, 0:1] * E2[:, 1, :] - d1[:, 1:2] * E2[:, 0, :])
            rows.append(A / norm[:, None])
            rhs.append(-cr / norm)
        A = np.concatenate(rows)
        r = np.concatenate(rhs)
        dk, *_ = np.linalg.lstsq(A, r, rcond=None)
        k[cols] += dk
        model = template.with_coeffs(k)
    return model


@method_entry
def nmldc(obs: Observations, *, radial=2, tangential=True, fix_centre=False, scale="auto",
          normalise="observed", loss="linear", f_scale=1.0, max_iter=200) -> Calibration:
    """Non-metric lens-distortion calibration (NMLDC, the paper's baseline [24], after Ahmed &
    Farag 2005): the board's rows and columns must be straight in the undistorted image; no metric
    information is used for the distortion. A closed form for (k1, p1), then LM over k1 k2 p1 p2
    and the centre on the Sampson distances of the undistorted corners to their own lines
    (exact Jacobian, NL2SOL-style secant Hessian), then Zhang on the undistorted corners. The
    method, its scale degeneracy and how ``normalise`` handles it: ``docs/nmldc.md``.

    Options: ``radial`` 1-4, ``tangential`` (p1, p2), ``fix_centre``, ``scale`` (normalisation px
    during the fit, "auto" = half-diagonal), ``normalise`` ("observed", "extent", "none"),
    ``loss`` ("linear", "huber", "cauchy") with ``f_scale`` px, ``max_iter``.
    """
    t0 = time.perf_counter()
    if isinstance(radial, bool) or not isinstance(radial, (int, np.integer)) or not 1 <= radial <= 4:
        raise InputError(f"option `radial` must be an integer 1..4 (k1 is needed), got {radial!r}")
    tangential = check_flag(tangential, "option `tangential`")
    fix_centre = check_flag(fix_centre, "option `fix_centre`")
    if normalise not in ("observed", "extent", "none"):
        raise InputError(f"option `normalise` must be 'observed', 'extent' or 'none', got {normalise!r}")
    if loss not in LOSSES:
        raise InputError(f"option `loss` must be one of {', '.join(LOSSES)}, got {loss!r}")
    try:
        f_scale = float(f_scale)
    except (TypeError, ValueError):
        raise InputError(f"option `f_scale` must be a positive number, got {f_scale!r}") from None
    if not (np.isfinite(f_scale) and f_scale > 0):
        raise InputError(f"option `f_scale` must be a positive number, got {f_scale!r}")
    max_iter = check_int(max_iter, "option `max_iter`", 1)
    options = dict(radial=int(radial), tangential=tangential, fix_centre=fix_centre, scale=scale,
                   normalise=normalise, loss=loss, f_scale=f_scale, max_iter=max_iter)
    w_img, h_img = obs.image_size
    if scale is None or scale == "auto":
        scale_px = float(np.hypot(w_img, h_img)) / 2
    else:
        try:
            scale_px = float(scale)
        except (TypeError, ValueError):
            raise InputError(f"option `scale` must be a number of pixels or 'auto', got {scale!r}") from None
        if not (np.isfinite(scale_px) and scale_px > 0):
            raise InputError(f"option `scale` must be positive, got {scale!r}")
    template = make_model("polynomial", centre=((w_img - 1) / 2.0, (h_img - 1) / 2.0), scale=scale_px,
                          radial=int(radial), tangential=tangential, prism=False)
    q_views = [v.corners for v in obs.views]

    # 1. closed form (k1, p1), centre at the image centre
    m0 = _closed_form_k1_p1(q_views, obs.board, template)

    # 2. LM on the straightness of every line
    idx, wts, _ = _padded_lines(obs)
    q_all = np.concatenate(q_views)
    qs = np.where(np.isfinite(q_all), q_all, 0.0)
    Qd = qs[idx]  # observed line points (L, M, 2)
    _, ext0 = line_distances(Qd, wts)
    used = np.unique(idx[wts > 0])
    P = len(template.theta)
    free = np.arange(P - 2) if fix_centre else np.arange(P)
    theta0 = m0.theta.copy()
    sel = wts.ravel() > 0
    with_barrier = not fix_centre

    pos = np.zeros(len(qs), int)
    pos[used] = np.arange(len(used))
    iu = pos[idx]  # line points -> rows of the used corners (any row where w = 0)
    q_used = qs[used]
    wpos = wts > 0

    def residual(x, jac):
        theta = theta0.copy()
        theta[free] = x
        m = m0.with_theta(theta)
        G = None
        if jac:
            out, Jq, dth = m.forward(q_used, jacobians=True)
            G = dth[:, :, free][iu]
        elif normalise == "observed":
            out, Jq = m.forward_dq(q_used)
        else:
            out = m.forward(q_used)
        fit = _line_fit(out[iu], wts, G)
        d, ext = fit["d"], fit["ext"]
        if normalise == "extent":
            f = (ext0 / ext)[:, None]
            r = (d * f).ravel()[sel]
            if jac:
                dd, dext = fit["dd"], fit["dext"]
                Jr = ((dd - d[..., None] * (dext / ext[:, None])[:, None, :]) * f[..., None]).reshape(-1, free.size)[sel]
        elif normalise == "observed":
            # f = 1 / |J_U(q)^T n|: a distance to a line in the undistorted image -> the first-order
            # distance, in the observed image, of the corner to that line's preimage
            Jl = Jq[iu]  # (L, M, 2, 2) at the observed corners
            n = fit["normal"]
            g = Jl[..., 0, :] * n[:, None, 0:1] + Jl[..., 1, :] * n[:, None, 1:2]  # (J^T n)_j = sum_k J_kj n_k
            gn = np.hypot(g[..., 0], g[..., 1])
            live = wpos & (gn > 1e-12)
            f = np.where(wpos, 1.0 / np.maximum(gn, 1e-12), 0.0)
            r = (d * f).ravel()[sel]
            if jac:  # exact: f moves with J_U (d2U/dq dtheta) and with the line's normal
                # df = -(1/|g|^3) sum_j g_j dg_j, dg_j = sum_k dJ_kj n_k + J_kj dn_k
                dJ = _jacobian_derivatives(m, q_used, free).reshape(-1, 4, free.size)[iu]  # (L, M, 4, F)
                dn = -fit["direction"][:, :, None] * fit["dphi"][:, None, :]  # (L, 2, F)
                s = np.zeros(dJ.shape[:2] + (free.size,))
                for kk in range(2):
                    for jj in range(2):
                        s += (n[:, kk, None] * g[..., jj])[..., None] * dJ[:, :, 2 * kk + jj]
                Jg = np.einsum("lmkj,lmj->lmk", Jl, g)
                s += np.matmul(Jg, dn)
                gs = np.where(live, gn, 1.0) ** 3
                df = np.where(live[..., None], -s / gs[..., None], 0.0)
                Jr = (fit["dd"] * f[..., None] + d[..., None] * df).reshape(-1, free.size)[sel]
        else:
            r = d.ravel()[sel]
            if jac:
                Jr = fit["dd"].reshape(-1, free.size)[sel]
        if with_barrier:
            rb, Jb = centre_barrier(theta[-2:], obs.image_size)
            r = np.concatenate([r, rb])
            if jac:
                Jbf = np.zeros((2, free.size))
                Jbf[:, -2:] = Jb
                Jr = np.vstack([Jr, Jbf])
        if not np.all(np.isfinite(r)):
            if jac:
                raise EstimationError("nmldc: straightness residuals are not finite (a line collapsed)")
            return np.full(r.shape, np.inf)
        return (r, Jr) if jac else r

    if loss == "linear":
        # the flat centre/tangential valley: a structured secant model of the Hessian instead of
        # Gauss-Newton's crawl, little initial damping (the closed form starts close), and a
        # relative cost decrease of 1e-9 to stop (the centre then sits well under a pixel from
        # the minimum, whose statistical spread is tens of pixels), or every residual below 1e-12 px
        # (noise-free data: the lines are straight to rounding)
        res = levenberg_marquardt(residual, theta0[free], max_iter=max_iter, lambda0=1e-6, ftol=1e-9, atol=1e-12,
                                  secant=True)
    else:
        res = levenberg_marquardt(residual, theta0[free], loss=loss, f_scale=f_scale, max_iter=max_iter)
    theta = theta0.copy()
    theta[free] = res.x
    model = m0.with_theta(theta)
    n_res = int(sel.sum())
    # raw straightness of the result in ideal px (no normalisation), for the diagnostics
    qu = np.zeros_like(qs)
    qu[used] = model.forward(qs[used])
    d_raw, _ = line_distances(qu[idx], wts)
    d_raw = d_raw.ravel()[sel]
    diag = {"closed_form": m0.params(),
            "distortion_fit": {"success": res.success, "status": res.status, "message": res.message,
                               "iterations": res.nit, "cost": res.cost,
                               "rms_px": float(np.sqrt(2 * res.cost / max(n_res, 1))),
                               "straightness_rms_px": float(np.sqrt(np.mean(d_raw ** 2))),
                               "lines": int(len(idx)), "residuals": n_res,
                               "scale_during_fit": scale_px, "normalise": normalise}}
    warnings = []
    if not res.success:
        warnings.append(f"straightness fit did not converge: {res.message}")
    if not fix_centre:
        c = model.centre
        if c[0] <= 0 or c[1] <= 0 or c[0] >= w_img - 1 or c[1] >= h_img - 1:
            warnings.append("the distortion centre ran to the image border (plumb-line centre/tangential "
                            "ambiguity); consider fix_centre=True")
    if warnings:
        diag["warnings"] = warnings

    # 3. Zhang on the undistorted corners
    p3 = obs.board.object_points()
    q_ideal = [model.undistort(q) for q in q_views]
    pin = calibrate_from_homographies(q_ideal, p3, None, obs.image_size)
    K = pin.K
    diag["pinhole_rms_px"] = pin.rms
    model = model.rescaled(float(np.sqrt(K[0, 0] * K[1, 1])))
    poses = {v.name: {"rvec": pin.rvecs[j].tolist(), "tvec": pin.tvecs[j].tolist()} for j, v in enumerate(obs.views)}
    diag["seconds"] = time.perf_counter() - t0
    return Calibration(distortion=model, image_size=obs.image_size, camera_matrix=K, board=obs.board,
                       method="nmldc", options=options, diagnostics=diag, poses=poses)
