"""Fitting a distortion model (MLDC step 2 and the homography-constrained joint fit).

- :func:`fit_closed_form` — eq. 14/15: linear least squares of the coefficients from pairs
  (distorted, undistorted), the centre held fixed.
- :func:`fit_pairs` — eq. 16: LM over coefficients and centre on the same pairs, residual in the
  model's closed-form direction.
- :func:`fit_homography_constrained` — the well-posed joint fit of ``hmldc``: distortion
  (+ centre) and one homography per view, residual in the *distorted* image (the ML estimate
  under corner noise): ``q_obs - D_theta(H_j p)``.

All pixel inputs are (N, 2) float64; NaN pairs are ignored.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import EstimationError, InputError
from ..estimation.linalg import inv2x2
from ..estimation.lm import LMResult, add_dense_rows, levenberg_marquardt, robust_loss
from ..estimation.pinhole import apply_homography
from ..models import DistortionModel, PolynomialModel

__all__ = ["fit_closed_form", "fit_pairs", "fit_homography_constrained", "JointFit", "centre_barrier",
           "theta_uncertainty"]


def _valid_pairs(q_d, q_p):
    q_d = np.asarray(q_d, float)
    q_p = np.asarray(q_p, float)
    if q_d.shape != q_p.shape or q_d.ndim != 2 or q_d.shape[1] != 2:
        raise InputError(f"point pairs must both be (N, 2), got {q_d.shape} and {q_p.shape}")
    ok = np.isfinite(q_d[:, 0] + q_d[:, 1] + q_p[:, 0] + q_p[:, 1])
    return (q_d, q_p) if ok.all() else (q_d[ok], q_p[ok])


def fit_closed_form(q_d, q_p, model: DistortionModel) -> DistortionModel:
    """Eq. 15: coefficients of ``model`` (its centre and scale kept) from distorted/undistorted pairs.

    For a model closed form in the undistort direction this solves ``(q_d - q_p)/S = B(x_d) k``
    (linear in ``k``); for a distort-direction model the roles of the two sets swap
    (:meth:`~lenscal.models.DistortionModel.closed_form_coeffs`).
    """
    q_d, q_p = _valid_pairs(q_d, q_p)
    src, dst = (q_d, q_p) if model.closed_form == "undistort" else (q_p, q_d)
    P = len(model.param_names)
    if 2 * len(src) < P:
        raise EstimationError(f"closed form needs at least {P} equations, got {2 * len(src)}")
    x = (src - model.centre) / model.scale
    y = (dst - model.centre) / model.scale
    return model.with_coeffs(model.closed_form_coeffs(x, y))


def centre_barrier(theta_centre, image_size, weight=1e3):
    """Residuals (2,) and Jacobian (2, 2) of a barrier that is zero while the centre is inside the
    image and grows linearly (``weight`` per pixel) outside it: it never biases an inner centre."""
    w, h = image_size
    c = np.asarray(theta_centre, float)
    lo = np.array([0.0, 0.0])
    hi = np.array([w - 1.0, h - 1.0])
    r = weight * (np.minimum(c - lo, 0) + np.maximum(c - hi, 0))
    J = np.diag(weight * ((c < lo) | (c > hi)).astype(float))
    return r, J


def centre_terms(centre, image_size, prior=None, about=None):
    """Residuals (k,) and Jacobian wrt the centre (k, 2) of the centre's barrier (when
    ``image_size`` is given, see :func:`centre_barrier`) and Gaussian prior ``prior = (c0, w)``:
    ``w * (centre - about)``, ``about`` defaulting to ``c0``."""
    r, E = [], []
    if image_size is not None:
        rb, Jb = centre_barrier(centre, image_size)
        r.append(rb)
        E.append(Jb)
    if prior is not None:
        c0, w = prior
        r.append(w * (np.asarray(centre, float) - np.asarray(c0 if about is None else about, float)))
        E.append(w * np.eye(2))
    return (np.concatenate(r), np.vstack(E)) if r else (np.zeros(0), np.zeros((0, 2)))


def fit_pairs(q_d, q_p, model: DistortionModel, *, fix_centre=False, image_size=None, loss="linear",
              f_scale=1.0, max_iter=100, hold=(), ridge_px=0.0) -> tuple[DistortionModel, LMResult]:
    """Eq. 16: LM over the coefficients (and centre unless ``fix_centre``) on point pairs, residual
    ``U(q_d) - q_p`` (or ``D(q_p) - q_d`` for distort-direction models), in pixels. ``hold``:
    names of coefficients kept at the model's values. ``ridge_px``: a coefficient of magnitude
    ``k`` costs as much as ``ridge_px * k`` px RMS of the pairs' residual (rows
    ``ridge_px sqrt(N) k`` for the free coefficients, N pairs): keeps a nearly degenerate model
    (OpenCV's rational terms) from huge cancelling coefficients."""
    q_d, q_p = _valid_pairs(q_d, q_p)
    src, dst = (q_d, q_p) if model.closed_form == "undistort" else (q_p, q_d)
    P = len(model.theta)
    unknown = sorted(set(hold) - set(model.param_names))
    if unknown:
        raise InputError(f"cannot hold {', '.join(unknown)}: not coefficients of the {model.name} model")
    held = [model.param_names.index(n) for n in hold]
    free = np.setdiff1d(np.arange(P - 2) if fix_centre else np.arange(P), held)
    if 2 * len(src) < free.size:
        raise EstimationError(f"fitting {free.size} parameters needs at least {free.size} equations")
    theta0 = model.theta
    if not (np.isfinite(ridge_px) and ridge_px >= 0):
        raise InputError(f"`ridge_px` must be a non-negative number, got {ridge_px!r}")
    ridge_rows = free[free < P - 2] if ridge_px > 0 else np.zeros(0, int)
    ridge = ridge_px * np.sqrt(len(src))
    R = np.zeros((ridge_rows.size + ridge_rows.size % 2, free.size))  # (pairs of rows: the loss groups)
    R[np.arange(ridge_rows.size), np.searchsorted(free, ridge_rows)] = ridge

    def residual(x, jac):
        theta = theta0.copy()
        theta[free] = x
        m = model.with_theta(theta)
        if not jac:
            r = (m.forward(src) - dst).ravel()
        else:
            out, _, dth = m.forward(src, jacobians=True)
            r = (out - dst).ravel()
            J = dth[:, :, free].reshape(-1, free.size)
        if image_size is not None and not fix_centre:
            rb, Jb = centre_barrier(theta[-2:], image_size)
            r = np.concatenate([r, rb])
            if jac:
                Jbf = np.zeros((2, free.size))
                Jbf[:, -2:] = Jb
                J = np.vstack([J, Jbf])
        if ridge_rows.size:
            r = np.concatenate([r, ridge * theta[ridge_rows], np.zeros(ridge_rows.size % 2)])
            if jac:
                J = np.vstack([J, R])
        return (r, J) if jac else r

    res = levenberg_marquardt(residual, theta0[free], loss=loss, f_scale=f_scale, loss_group=2,
                              max_iter=max_iter)
    theta = theta0.copy()
    theta[free] = res.x
    return model.with_theta(theta), res


# --------------------------------------------------------------------------- homography fit
def _norm_transform(points):
    """Similarity T (3x3) taking points to zero mean and unit RMS radius (Hartley normalisation)."""
    m = np.nanmean(points, axis=0)
    s = np.sqrt(np.nanmean(np.sum((points - m) ** 2, axis=1)))
    s = s if s > 0 else 1.0
    return np.array([[1 / s, 0, -m[0] / s], [0, 1 / s, -m[1] / s], [0, 0, 1.0]])


def _h_to_params(Hn):
    Hn = Hn / Hn[2, 2]
    return Hn.ravel()[:8].copy()


def _params_to_h(h):
    return np.append(h, 1.0).reshape(3, 3)


def _project_h(h, pb, jacobian=True):
    """Normalised homographies applied to normalised board points: ``h`` (N, 8) per point (or
    (8,)), ``pb`` (N, 2). Returns points (N, 2) and their Jacobian wrt ``h`` (N, 2, 8) (None
    unless ``jacobian``)."""
    h = np.broadcast_to(h, (len(pb), 8))
    a, b = pb[:, 0], pb[:, 1]
    den = h[:, 6] * a + h[:, 7] * b + 1.0
    x = (h[:, 0] * a + h[:, 1] * b + h[:, 2]) / den
    y = (h[:, 3] * a + h[:, 4] * b + h[:, 5]) / den
    if not jacobian:
        return np.column_stack([x, y]), None
    J = np.zeros((len(pb), 2, 8))
    ad, bd, od = a / den, b / den, 1 / den
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = ad, bd, od
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = ad, bd, od
    J[:, 0, 6], J[:, 0, 7] = -x * ad, -x * bd
    J[:, 1, 6], J[:, 1, 7] = -y * ad, -y * bd
    return np.column_stack([x, y]), J


def _valley_parameterisation(model: DistortionModel, free):
    """Internal parameters for the joint fit that straighten the centre/tangential valley.

    Shifting the polynomial model's centre by S*e changes its map, to first order, exactly as
    tangential terms p = -k1*e would (plus an affine part that the homographies absorb). So we
    estimate ``pt = p - k1 (c - c_ref)/S`` instead of ``p``: moving the centre with ``pt`` fixed
    leaves the map unchanged to first order, and the flat valley becomes a coordinate axis, which
    LM handles well. Returns ``(to_theta(x), dtheta_dx(x) (P, nf), from_theta(theta))``; the
    identity map (with the free-index selection) for other models or configurations.
    """
    P = len(model.theta)
    names = model.theta_names
    theta0 = model.theta.copy()
    fixed_centre = len(free) == P - 2
    usable = (isinstance(model, PolynomialModel) and model.config["radial"] >= 1
              and model.config["tangential"] and not fixed_centre)
    sel = np.zeros((P, len(free)))
    sel[free, np.arange(len(free))] = 1.0
    if not usable:
        def to_theta(x):
            th = theta0.copy()
            th[free] = x
            return th
        return to_theta, lambda x: sel, lambda th: np.asarray(th, float)[free]
    ik1, ip1, ip2 = names.index("k1"), names.index("p1"), names.index("p2")
    c_ref = model.centre.copy()
    S = model.scale.copy()

    def to_theta(x):
        th = np.asarray(x, float).copy()  # free == all parameters here
        e = (th[-2:] - c_ref) / S
        th[ip1] += th[ik1] * e[0]
        th[ip2] += th[ik1] * e[1]
        return th

    def from_theta(th):
        x = np.asarray(th, float).copy()
        e = (x[-2:] - c_ref) / S
        x[ip1] -= x[ik1] * e[0]
        x[ip2] -= x[ik1] * e[1]
        return x

    def jac(x):
        J = np.eye(P)
        e = (x[-2:] - c_ref) / S
        J[ip1, ik1], J[ip2, ik1] = e[0], e[1]
        J[ip1, P - 2], J[ip2, P - 1] = x[ik1] / S[0], x[ik1] / S[1]
        return J

    return to_theta, jac, from_theta


@dataclass(frozen=True)
class JointFit:
    """Result of :func:`fit_homography_constrained`: the model, one homography per view
    (board (x, y, 1) -> ideal pixels), the LM result and per-view RMS residuals (distorted px)."""

    model: DistortionModel
    homographies: list
    lm: LMResult
    view_rms: np.ndarray
    rms: float
    theta_free: np.ndarray
    theta_normal: np.ndarray  # Schur complement of J^T J onto the free distortion parameters
    inner_iterations: int = 0  # Gauss-Newton steps spent on the homographies


class _FirstOrderTransfer:
    """Distorted-image residual of ideal points ``q_p`` to first order about the observations:
    ``r = W (q_p - U(q_obs))`` with ``W = (dU/dq at q_obs)^-1``.

    Its exact theta-derivative is ``-W (dU/dtheta + (dJ_U/dtheta) r)``, and the bracket is
    ``dU/dtheta`` evaluated at ``q_obs + r`` up to a term in r^2 times the third derivative of U:
    one evaluation. Measured on the hard lens with ~1 px residuals: within 2e-4 of each column's
    largest entry for radial order 2 (tests/test_refine.py), 1-2e-3 for orders 3-4. An
    approximate Jacobian also moves the point the LM converges to (where the approximate gradient
    vanishes): off the objective's own minimum by 1.3e-4 px of field RMS for radial 2 and 2.9e-3 px
    for radial 4 + prism (hard lens, sigma 1), against field errors of 0.1-0.6 px there.
    """

    def __init__(self, m, q_obs, q0=None):
        u, Jq = m.forward_dq(q_obs)
        self.m, self.q_obs = m, q_obs
        self.u, self.W = u, inv2x2(Jq)
        self.r = None
        self.ok = bool(np.all(np.isfinite(self.W)) and np.all(np.isfinite(u)))

    def residual(self, q_p):
        W, d = self.W, q_p - self.u
        self.r = np.column_stack([W[:, 0, 0] * d[:, 0] + W[:, 0, 1] * d[:, 1],
                                  W[:, 1, 0] * d[:, 0] + W[:, 1, 1] * d[:, 1]])
        return self.r

    def dres_dqp(self):
        return self.W

    def dres_dtheta(self):
        _, _, Jt = self.m.forward(self.q_obs + self.r, jacobians=True)
        return -np.matmul(self.W, Jt)


class _ExactTransfer:
    """Exact distorted-image residual ``D(q_p) - q_obs`` with its Jacobians at the last evaluated
    points: for a model closed form in the undistort direction, ``D`` is the Newton inverse
    (warm-started) and the Jacobians the implicit function theorem's; for one closed form in the
    distort direction, ``D`` and its Jacobians are the closed form's at ``q_p``."""

    def __init__(self, m, q_obs, q0=None):
        self.m, self.q_obs, self.q_d = m, q_obs, (q_obs if q0 is None else q0)
        self.q_p = None
        self.ok = True
        self._jac = None

    def residual(self, q_p):
        q_d = self.m.distort(q_p, q0=self.q_d)
        if not np.all(np.isfinite(q_d)):
            return None
        self.q_p, self.q_d, self._jac = q_p, q_d, None
        return q_d - self.q_obs

    def _jacobians(self):
        if self._jac is None:
            if self.m.closed_form == "distort":
                _, dq, dt = self.m.forward(self.q_p, jacobians=True)
                self._jac = (dq, dt)
            else:
                self._jac = self.m.inverse_jacobians(self.q_d)
        return self._jac

    def dres_dqp(self):
        return self._jacobians()[0]

    def dres_dtheta(self):
        return self._jacobians()[1]


class _ReducedNormal:
    """Normal equations of the distortion parameters with every view's homography eliminated
    (variable projection, Kaufman's approximation): ``S = Jt'Jt - sum_j C_j B_j^-1 C_j'`` with
    ``B_j = Jh_j'Jh_j`` and ``C_j = Jt_j'Jh_j``; ``extra`` rows act on the distortion only."""

    def __init__(self, Jt, Jh, starts, extra):
        self.Jt, self.Jh, self.starts, self.extra = Jt, Jh, starts, extra

    @property
    def shape(self):
        return (self.Jt.shape[0] + (0 if self.extra is None else len(self.extra)), self.Jt.shape[1])

    def normal(self, r, w=None):
        M = self.Jt.shape[0]
        Jt, Jh, rm = self.Jt, self.Jh, r[:M]
        Jtw = Jt if w is None else Jt * w[:M, None]
        Jhw = Jh if w is None else Jh * w[:M, None]
        A = Jtw.T @ Jt
        g = Jtw.T @ rm
        for j in range(len(self.starts) - 1):
            sl = slice(self.starts[j], self.starts[j + 1])
            B = Jhw[sl].T @ Jh[sl]
            C = Jtw[sl].T @ Jh[sl]
            gh = Jhw[sl].T @ rm[sl]
            X = np.linalg.solve(B, np.column_stack([C.T, gh]))
            A -= C @ X[:, :-1]
            g -= C @ X[:, -1]
        add_dense_rows(A, g, self.extra, r[M:], None if w is None else w[M:])
        return A, g


def fit_homography_constrained(q_views, p_board, model: DistortionModel, H0, *, fix_centre=False,
                               image_size=None, centre_prior=None, loss="linear", f_scale=1.0,
                               max_iter=100, gtol=1e-10, ftol=1e-8, xtol=1e-10,
                               inner_iter=20, exact=False) -> JointFit:
    """Joint ML fit of the distortion (+ centre) and per-view homographies.

    ``q_views``: list of (N, 2) distorted corners (NaN = missing); ``p_board``: (N, 2) board points;
    ``H0``: initial homographies board -> ideal pixels. Residual ``D_theta(H_j p) - q_obs`` in
    distorted pixels; D is the model's distort direction with exact implicit Jacobians.

    ``exact=False`` (default) uses the first-order transfer of that residual,
    ``J_U(q_obs)^-1 (H_j p - U(q_obs))`` (U the closed-form undistortion, see
    :class:`_FirstOrderTransfer`): it equals the exact distorted-image residual up to
    O(residual^2 x curvature of D) (measured at the fitted hard-lens solution: 2e-4 px RMS,
    4e-3 px max at sigma = 0.5 px; 9e-4 / 1.5e-2 px at sigma = 1: a thousandth of the noise),
    vanishes exactly on noise-free data, and needs no iterative inverse; ``exact=True``
    evaluates ``D(H_j p)`` by the Newton inverse (:class:`_ExactTransfer`).

    Solved by variable projection: LM runs over the distortion parameters only, and for every
    trial distortion each view's homography is re-solved (Gauss-Newton, warm-started, at most
    ``inner_iter`` steps). The centre/tangential valley bends through the homographies' affine
    part, which a joint LM step cannot follow; eliminating them makes the outer problem nearly
    linear (and ``theta`` is parameterised so that the valley is a coordinate axis, see
    :func:`_valley_parameterisation`).

    ``centre_prior = (c0, w)`` adds the residuals ``w * (centre - c0)`` (px): a Gaussian prior on
    the centre with ``w = sigma_noise / sigma_centre`` (MAP estimate; vanishes as noise -> 0).
    With ``image_size`` the centre is also kept inside the image by :func:`centre_barrier`.
    ``ftol`` 1e-8: a relative cost change that is a chi^2 change of ~3e-4 on 15 x 1120 corners
    (as in :func:`lenscal.methods.refine.refine_full`; 1e-12 took 24 instead of 14 LM iterations over
    both stages on 15 simulated data sets for the same field errors to 3 digits).
    """
    V = len(q_views)
    if len(H0) != V:
        raise InputError(f"{V} views but {len(H0)} initial homographies")
    Tb = _norm_transform(p_board)
    pbn = apply_homography(Tb, p_board)
    w_img = np.array(image_size if image_size is not None else (2 * model.centre + 1), float)
    s_img = float(np.hypot(*w_img)) / 2
    c_img = (w_img - 1) / 2
    Ti = np.array([[1 / s_img, 0, -c_img[0] / s_img], [0, 1 / s_img, -c_img[1] / s_img], [0, 0, 1]])
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    counts = np.array([m.sum() for m in masks])
    if np.any(counts < 4):
        raise EstimationError(f"view {int(np.argmin(counts))} has {int(counts.min())} corners; a homography needs 4")
    view_of = np.repeat(np.arange(V), counts)
    pts_b = np.concatenate([pbn[m] for m in masks])
    q_obs = np.concatenate([np.asarray(q, float)[m] for q, m in zip(q_views, masks)])
    N = len(q_obs)
    P = len(model.theta)
    free = np.arange(P - 2) if fix_centre else np.arange(P)
    nf = free.size
    if 2 * N < nf + 8 * V:
        raise EstimationError(f"{2 * N} equations for {nf + 8 * V} unknowns")
    starts = np.concatenate([[0], np.cumsum(counts)])
    with_barrier = image_size is not None and not fix_centre
    with_prior = centre_prior is not None and not fix_centre
    n_extra = 2 * with_barrier + 2 * with_prior
    to_theta, theta_jac, from_theta = _valley_parameterisation(model, free)
    x0 = from_theta(model.theta)
    if model.closed_form != "undistort":
        exact = True  # the first-order transfer needs a closed-form undistortion
    state = {"hs": np.stack([_h_to_params(Ti @ np.asarray(H, float) @ np.linalg.inv(Tb)) for H in H0]),
             "q_d": q_obs.copy(), "x": None, "inner": 0}

    def weights(r2d):
        if loss == "linear":
            return None
        z = np.sum(r2d ** 2, 1) / f_scale ** 2
        return robust_loss(z, loss)[1]

    def project(hs, jacobian=True):
        xn, dxn_dh = _project_h(hs[view_of], pts_b, jacobian)
        return xn * s_img + c_img, (dxn_dh * s_img if jacobian else None)

    def solve_homographies(tr, hs):
        """Gauss-Newton on every view's homography for the transfer ``tr`` (warm-started)."""
        q_p, dq_dh = project(hs)
        res2 = tr.residual(q_p)
        if res2 is None:
            return None
        cost_v = np.bincount(view_of, np.sum(res2 ** 2, 1), V)
        for _ in range(inner_iter):
            Jh = np.matmul(tr.dres_dqp(), dq_dh).reshape(2 * N, 8)
            w = weights(res2)
            Jw = Jh if w is None else Jh * np.repeat(w, 2)[:, None]
            rr = res2.ravel()
            step = np.empty((V, 8))
            for j in range(V):
                sl = slice(2 * starts[j], 2 * starts[j + 1])
                B = Jw[sl].T @ Jh[sl]
                B[np.diag_indices(8)] *= 1 + 1e-12
                step[j] = -np.linalg.solve(B, Jw[sl].T @ rr[sl])
            hs_new = hs + step
            q_new, _ = project(hs_new, False)
            r_new = tr.residual(q_new)
            if r_new is None:
                break
            cost_new = np.bincount(view_of, np.sum(r_new ** 2, 1), V)
            better = cost_new <= cost_v
            if not better.all():  # keep the old homography of views that got worse
                hs_new[~better] = hs[~better]
                q_new, _ = project(hs_new, False)
                r_new = tr.residual(q_new)
                cost_new = np.bincount(view_of, np.sum(r_new ** 2, 1), V)
            converged = np.all(cost_v - cost_new <= 1e-13 * cost_v + 1e-30) or np.max(np.abs(step)) < 1e-13
            hs, res2, cost_v = hs_new, r_new, cost_new
            state["inner"] += 1
            dq_dh = None  # the Jacobian of the new homographies is computed when needed
            if converged:
                break
            dq_dh = project(hs)[1]
        if dq_dh is None:
            dq_dh = project(hs)[1]
        return hs, dq_dh, res2, tr

    def extra_rows(theta):
        return centre_terms(theta[-2:], image_size if with_barrier else None,
                            centre_prior if with_prior else None)

    def residual(x, jac):
        theta = to_theta(x)
        m = model.with_theta(theta)
        if state["x"] is not None and np.array_equal(x, state["x"]):
            hs, dq_dh, res2, tr = state["solution"]
        else:
            tr = (_ExactTransfer if exact else _FirstOrderTransfer)(m, q_obs, state["q_d"])
            sol = solve_homographies(tr, state["hs"]) if tr.ok else None
            if sol is None:
                if jac:
                    raise EstimationError("the distortion model cannot be inverted at some corners")
                return np.full(2 * N + n_extra, np.inf)
            hs, dq_dh, res2, tr = sol
            state.update(x=x.copy(), solution=sol)
        re, E = extra_rows(theta)
        r = np.concatenate([res2.ravel(), re])
        if not jac:
            return r
        state["hs"] = hs  # warm start from the last accepted point
        if exact:
            state["q_d"] = tr.q_d
        Tx = theta_jac(x)
        Jt = tr.dres_dtheta().reshape(2 * N, P) @ Tx
        Jh = np.matmul(tr.dres_dqp(), dq_dh).reshape(2 * N, 8)
        extra = E @ Tx[-2:] if n_extra else None
        return r, _ReducedNormal(Jt, Jh, 2 * starts, extra)

    res = levenberg_marquardt(residual, x0, loss=loss, f_scale=f_scale, loss_group=2, max_iter=max_iter,
                              gtol=gtol, ftol=ftol, xtol=xtol)
    residual(res.x, False)
    hs = state["solution"][0]
    m = model.with_theta(to_theta(res.x))
    Ti_inv = np.linalg.inv(Ti)
    Hs = []
    for j in range(V):
        H = Ti_inv @ _params_to_h(hs[j]) @ Tb
        Hs.append(H / H[2, 2])
    d2 = np.sum(state["solution"][2] ** 2, 1)
    view_rms = np.sqrt(np.bincount(view_of, d2, V) / counts)
    Jx_inv = np.linalg.inv(theta_jac(res.x)[free])  # d x / d theta_free
    S = Jx_inv.T @ np.asarray(res.normal_matrix) @ Jx_inv  # normal matrix of the free theta
    return JointFit(m, Hs, res, view_rms, float(np.sqrt(d2.mean())), free, S, state["inner"])


def _schur_theta(A, nf, V, block=8):
    """Schur complement of the normal matrix onto its first ``nf`` (global) parameters,
    eliminating the ``block`` x ``block`` per-view blocks (homographies, poses)."""
    S = A[:nf, :nf].copy()
    for j in range(V):
        sl = slice(nf + block * j, nf + block * (j + 1))
        C = A[:nf, sl]
        try:
            S -= C @ np.linalg.solve(A[sl, sl], C.T)
        except np.linalg.LinAlgError:
            S -= C @ np.linalg.pinv(A[sl, sl]) @ C.T
    return S


def theta_uncertainty(S, names, sigma2) -> dict:
    """Standard deviations, correlation matrix and condition number of the distortion parameters
    from the Schur-complemented normal matrix ``S`` and residual variance ``sigma2`` (px^2)."""
    d = np.sqrt(np.clip(np.diag(S), 1e-300, None))
    Sn = S / np.outer(d, d)
    ev = np.linalg.eigvalsh(Sn)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    try:
        cov = np.linalg.inv(S) * sigma2
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(S) * sigma2
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    corr = cov / np.outer(np.where(std > 0, std, 1), np.where(std > 0, std, 1))
    return {"names": list(names), "std": std.tolist(), "correlation": corr.tolist(),
            "condition_number": cond, "sigma_px": float(np.sqrt(sigma2))}
