"""The fisheye model (inverse Kannala-Brandt), closed form distorted -> ideal (undistort
direction), for fields of view beyond ~100 degrees::

    x' = x - T(x)                              (option ``tangential``: the paper's p1, p2 terms)
    theta(r) = r (1 + k1 r^2 + ... + kn r^2n)  r = |x'|   (option ``radial``: n = 0..4)
    g(x) = x' / r * tan(m theta) / m           q_p = c + S g(x),  x = (q_d - c) / S

``x`` is the distorted pixel over the normalisation scale ``S`` (px) about the centre ``c`` (px);
all coefficients are dimensionless. ``m theta`` is the angle of the ray from the optical axis
(rad) and ``m = S / f`` the scale over the focal length ``f`` (px) of the ideal image, which is
then exactly the pinhole image of focal ``f``: a true lens with angle ``Theta(rho_d / f)`` of the
distorted radius ``rho_d`` (px), ``Theta(t) = t (1 + c1 t^2 + ...)``, is this model with
``m = S / f`` and ``k_i = c_i m^2i`` for any ``S``, so a fixed ``S != f`` does not bias the fit.

With ``m = 0`` the map is ``x theta / r``, the polynomial radial family (``k = 0``, ``m = 0``: the
identity); the map is even in ``m`` (``m`` and ``-m`` are one map; the fit returns ``m >= 0``)
and stationary in ``m`` at 0. Written as ``g = x' P(r^2) F(m^2 theta^2)`` with ``P = theta/r`` and
``F(u^2) = tan(u)/u`` (a series near 0), it is smooth at ``r = 0`` and ``m = 0``. Valid for
``|m theta| < pi/2`` (rays less than 90 degrees off the axis): outside, ``forward`` returns NaN
(values and Jacobians), never a wrapped tan. The tangential terms act in the distorted image, as
Kannala and Brandt place the asymmetric terms.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.optimize

from .._checks import check_flag, check_int, check_points
from ..estimation.linalg import least_squares
from ._component import ComponentMajorModel, horner, tangential_prism_xy

__all__ = ["FisheyeModel"]

# tan(u)/u = sum_n C_n u^2n (Bernoulli numbers), used for u^2 < _SERIES_BELOW, where the closed
# form of its derivative cancels; 22 terms reach 1e-17 there (the terms fall by ~0.1 each).
_TAN_SERIES = np.array([
    1.0, 0.3333333333333333, 0.13333333333333333, 0.05396825396825397, 0.021869488536155203,
    0.008863235529902197, 0.003592128036572481, 0.0014558343870513183, 0.000590027440945586,
    0.00023912911424355248, 9.691537956929451e-05, 3.927832388331683e-05, 1.5918905069328964e-05,
    6.451689215655431e-06, 2.6147711512907546e-06, 1.0597268320104654e-06, 4.294911078273806e-07,
    1.7406618963571648e-07, 7.054636946400968e-08, 2.859136662305254e-08, 1.1587644432798853e-08,
    4.6962953982309016e-09])
_SERIES_BELOW = 0.25
_LIMIT = (np.pi / 2) ** 2
# the closed form's scan over m evaluates this many (m, pair) entries at a time (~8 MB per array)
SCAN_ENTRIES = 1_000_000
# ... on at most about this many pairs (every k-th), the brackets it finds scored on all of them
SCAN_PAIRS = 2_000


def tan_ratio(w, derivative=True):
    """``F(w) = tan(u)/u`` with ``u = sqrt(w)`` and ``dF/dw``, for ``w = u^2 >= 0``; NaN where
    ``w >= (pi/2)^2`` (at and beyond the pole of tan)."""
    w = np.asarray(w, dtype=float)
    F = np.empty(w.shape)
    dF = np.empty(w.shape) if derivative else None
    small = w < _SERIES_BELOW
    ws = w[small]
    f = np.full(ws.shape, _TAN_SERIES[-1])
    df = np.full(ws.shape, (len(_TAN_SERIES) - 1) * _TAN_SERIES[-1])
    for n in range(len(_TAN_SERIES) - 2, -1, -1):
        f = f * ws + _TAN_SERIES[n]
        if n:
            df = df * ws + n * _TAN_SERIES[n]
    F[small] = f
    big = ~small
    wb = w[big]
    ok = wb < _LIMIT
    u = np.sqrt(np.where(ok, wb, 1.0))
    Fb = np.where(ok, np.tan(u) / u, np.nan)
    F[big] = Fb
    if derivative:
        dF[small] = df
        # dF/dw = (sec^2 u - F) / (2 w), sec^2 u = 1 + w F^2
        dF[big] = (1.0 + wb * Fb * Fb - Fb) / (2 * np.where(ok, wb, 1.0))
    return F, dF


def _atan_ratio(z):
    """``atan(z)/z`` (1 at 0), elementwise, z >= 0."""
    z = np.asarray(z, dtype=float)
    safe = np.where(z > 0, z, 1.0)
    return np.where(z > 0, np.arctan(safe) / safe, 1.0)


def _scan_subsampled(scan, ms, n_pairs, lowest_minima):
    """The closed form's scan over ``ms`` on every k-th of ``n_pairs`` pairs (about
    :data:`SCAN_PAIRS`), then from each of its lowest minima (``lowest_minima(errs)``) down the
    grid on all pairs to a local minimum of theirs: ``(errs on all pairs, inf where not computed;
    the minima)``, or ``(None, None)`` when the pairs are few or a minimum found is beyond the
    domain on all pairs (the caller then scans on all pairs). ``scan(ms, rows)``: the objective
    (inf beyond the domain) at each m on the pairs ``rows``."""
    stride = n_pairs // SCAN_PAIRS
    if stride < 2:
        return None, None
    grid = len(ms)
    errs = np.full(grid, np.nan)

    def on_all(idx):
        idx = [i for i in idx if 0 <= i < grid]
        todo = [i for i in idx if np.isnan(errs[i])]
        if todo:
            errs[todo] = scan(ms[todo])
        return idx

    found = set()
    for j in lowest_minima(scan(ms, slice(None, None, stride))):
        while True:
            low = min(on_all((j - 1, j, j + 1)), key=lambda i: (errs[i], i != j))
            if low == j:
                break
            j = low
        if not np.isfinite(errs[j]):
            return None, None
        found.add(j)
    errs = np.where(np.isnan(errs), np.inf, errs)
    return errs, sorted(found, key=lambda j: errs[j])


class FisheyeModel(ComponentMajorModel):
    """Inverse Kannala-Brandt fisheye ``x / r tan(m theta(r)) / m``, closed form distorted -> ideal.

    Parameters ``m`` (= S / f), ``k1..kn`` (option ``radial`` 0..4, default 3), ``p1, p2``
    (option ``tangential``, default False). ``radial=3``: on 640x480 it fits an OpenCV
    (Kannala-Brandt, four coefficients, distort direction) fisheye of 126 / 150 degrees diagonal to
    1.4e-4 / 2.1e-3 px RMS, against 1e-2 / 3e-2 px with 2; 4 reaches ~5e-6 px but m and k1 are
    then correlated to 0.99994 and LM needs hundreds of iterations
    (benchmarks/bench_model_families.py).
    """

    name = "fisheye"
    closed_form = "undistort"

    @classmethod
    def _check_config(cls, radial=3, tangential=False):
        return {"radial": check_int(radial, "model option `radial`", 0, 4),
                "tangential": check_flag(tangential, "model option `tangential`")}

    @property
    def param_names(self):
        c = self.config
        return ("m",) + tuple(f"k{i + 1}" for i in range(c["radial"])) + (("p1", "p2") if c["tangential"] else ())

    def _parts_xy(self, X, Y, level, values=True):
        """``g = x' h(s)``, ``h = P F(w)``, ``s = |x'|^2``, ``w = m^2 s P^2``:
        ``dg/dx' = h I + 2 h'(s) x' x'^T`` with ``h' = P' F + P F'(w) m^2 P (P + 2 s P')``,
        ``dg/dm = x' 2 m s P^3 F'``, ``dg/dk_i = x' s^i (1 + w F^2)`` (``= sec^2(m theta)``), and
        through ``x' = x - T(x)``: ``dg/dx = dg/dx' (I - dT/dx)``, ``dg/dp = -dg/dx' dT/dp``."""
        nk = self.config["radial"]
        m = float(self.coeffs[0])
        k = self.coeffs[1:1 + nk]
        tang = self.config["tangential"]
        if tang:
            (Tx, Ty), JT, BT = tangential_prism_xy(X, Y, tuple(self.coeffs[-2:]), None, level)
            Xp, Yp = X - Tx, Y - Ty
        else:
            Xp, Yp = X, Y
        s = Xp * Xp + Yp * Yp
        P, dP = horner(k, s)
        m2 = m * m
        w = m2 * s * P * P
        F, dF = tan_ratio(w, derivative=level >= 1)
        h = P * F
        G = (Xp * h, Yp * h) if values else None
        if level < 1:
            return G, None, None
        dh2 = 2 * (dP * F + P * dF * m2 * P * (P + 2 * s * dP))
        XY = Xp * Yp * dh2
        R = (h + Xp * Xp * dh2, XY, XY, h + Yp * Yp * dh2)  # dg/dx'
        if tang:
            a, b, c, d = R
            e, f, gg, hh = JT
            Jg = (a * (1 - e) - b * gg, -a * f + b * (1 - hh), c * (1 - e) - d * gg, -c * f + d * (1 - hh))
        else:
            Jg = R
        if level < 2:
            return G, Jg, None
        B = np.empty((2, len(self.coeffs)) + np.shape(X))
        cm = 2 * m * s * P * P * P * dF
        np.multiply(Xp, cm, out=B[0, 0])
        np.multiply(Yp, cm, out=B[1, 0])
        f = 1 + w * F * F
        for i in range(nk):
            f = f * s
            np.multiply(Xp, f, out=B[0, 1 + i])
            np.multiply(Yp, f, out=B[1, 1 + i])
        if tang:
            a, b, c, d = R
            for j, (bx, by) in enumerate(BT):
                B[0, 1 + nk + j] = -(a * bx + b * by)
                B[1, 1 + nk + j] = -(c * bx + d * by)
        return G, Jg, B

    def valid(self, q) -> np.ndarray:
        """Mask of distorted pixels ``q`` (N, 2) inside the validity domain ``|m theta| < pi/2``."""
        q = check_points(q)
        return np.all(np.isfinite(self.forward(q)), axis=1)

    def inverse_info(self, target, q0=None, **kw):
        """The distort direction by Newton (see :func:`~lenscal.models.base.invert`), started by
        default at the radial inverse: ``theta = atan(m r_p)/m`` from the ideal radius, ``r``
        from ``theta(r) = theta`` by a few 1-D Newton steps (tangential terms ignored), so the
        start is inside the validity domain even where the ideal point itself is not. With the
        tangential terms, which move a point's ray, a start that lands beyond the domain (a ray
        within a degree or so of 90) is pulled towards the centre to the domain's edge
        (:meth:`_inside_start`; a given start ``q0`` too): from there Newton converges; from
        beyond it, it cannot start."""
        target, q0 = self._checked_start(target, q0)
        if q0 is None:
            q0 = self._radial_start(target)
        return super().inverse_info(target, self._inside_start(q0), **kw)

    def _inside_start(self, q0, steps=40):
        """``q0`` (N, 2) with every finite point beyond the domain moved along its line to the
        centre to the farthest place where the model is defined (bisection on the fraction of its
        offset from the centre, ``steps`` halvings; the centre itself is always inside)."""
        bad = np.flatnonzero(np.all(np.isfinite(q0), axis=1) & ~self.valid(q0))
        if not bad.size:
            return q0
        q0 = q0.copy()
        d = q0[bad] - self.centre
        lo, hi = np.zeros(len(bad)), np.ones(len(bad))
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            ok = self.valid(self.centre + mid[:, None] * d)
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        q0[bad] = self.centre + lo[:, None] * d
        return q0

    def _radial_start(self, t):
        S, c = self.scale, self.centre
        xp = (t - c) / S
        rp = np.hypot(xp[:, 0], xp[:, 1])
        m = abs(float(self.coeffs[0]))
        th = rp * _atan_ratio(m * rp)
        k = self.coeffs[1:1 + self.config["radial"]]
        r = th.copy()
        with np.errstate(invalid="ignore", divide="ignore"):
            for _ in range(8):
                P, dP = horner(k, r * r)
                r = np.maximum(r - (r * P - th) / (P + 2 * r * r * dP), 0.0)
            scale = np.where(rp > 0, r / np.where(rp > 0, rp, 1.0), 1.0)
        return c + S * xp * scale[:, None]

    def closed_form_coeffs(self, x_in, x_out, grid=357, brackets=6, polish=4):
        """Coefficients (m, k, p) from normalised pairs distorted ``x_in`` -> ideal ``x_out`` (N, 2).

        Tangential (if on): ``x' = x - T(x)`` is parallel to ``x_out``, so with ``n`` the unit
        normal of ``x_out``, ``n . T(x) = n . x`` is linear in (p1, p2), whatever m and k; one
        solve. Then for fixed ``m`` the angle is known from the ideal radius,
        ``theta = atan(m r_p)/m``, and ``theta(r') - r' = sum_i k_i r'^(2i+1)`` is linear in k (one
        solve, residual in units of the distorted radius; the design does not depend on m, so it
        is factored once). ``m`` minimises that residual: a scan of ``grid`` values (the median ideal
        point's angle 0..89.9 degrees in equal steps, m = 0 included; beyond :data:`SCAN_PAIRS`
        pairs on every k-th, then from each of its minima down the grid on all pairs, or on all when
        one ends beyond the domain: :func:`_scan_subsampled`), then bounded Brent
        around the ``brackets`` lowest local minima of the scan (the residual is multimodal in m
        when k absorbs most of tan's curvature), then up to ``polish`` Gauss-Newton steps on m.
        A solution that would put a pair beyond 90 degrees is moved down to the largest m that
        keeps every pair inside (m = 0 always does), so the start is finite on its data. Exact for noise-free pairs of the family.
        Returns ``m >= 0``.
        """
        X, Y = x_in[:, 0], x_in[:, 1]
        U, V = x_out[:, 0], x_out[:, 1]
        rp = np.hypot(U, V)
        out = []
        if self.config["tangential"]:
            pos = rp > 0
            nx, ny = -V[pos] / rp[pos], U[pos] / rp[pos]
            _, _, BT = tangential_prism_xy(X[pos], Y[pos], (0.0, 0.0), None, 2)
            A = np.column_stack([nx * bx + ny * by for bx, by in BT])
            p = least_squares([A], [nx * X[pos] + ny * Y[pos]])
            (Tx, Ty), _, _ = tangential_prism_xy(X, Y, tuple(p), None, 0)
            Xp, Yp = X - Tx, Y - Ty
            out = [p]
        else:
            Xp, Yp = X, Y
        r = np.hypot(Xp, Yp)
        nk = self.config["radial"]
        A = np.column_stack([r ** (2 * i + 1) for i in range(1, nk + 1)]) if nk else np.zeros((len(r), 0))
        norms = np.maximum(np.linalg.norm(A, axis=0), 1e-300)
        Q, Rf = np.linalg.qr(A / norms)

        def rhs(m):
            return rp * _atan_ratio(m * rp) - r

        def residual(m):  # the residual of the linear solve for k, through A's fixed QR factor
            b = rhs(m)
            return b - Q @ (Q.T @ b)

        def objective(m):
            res = residual(m)
            return float(res @ res)

        def inside(m):  # the fitted angle m theta(r') = m (theta_p - res) below 90 degrees at every pair
            b = rhs(m)
            return bool(np.all(np.abs(m * (b + r - (b - Q @ (Q.T @ b)))) < np.pi / 2 - 1e-9))

        def scan(ms, rows=slice(None)):
            """``objective(m)`` where ``inside(m)``, else inf, for every m of ``ms``, on the pairs
            ``rows`` (their own QR factor), :data:`SCAN_ENTRIES` (m, pair) entries at a time."""
            rr, rpr = r[rows], rp[rows]
            Qr = Q if rows == slice(None) else np.linalg.qr(A[rows] / norms)[0]
            batch = max(1, SCAN_ENTRIES // max(len(rr), 1))
            out = np.empty(len(ms))
            for s in range(0, len(ms), batch):
                mb = ms[s:s + batch, None]
                b = rpr * _atan_ratio(mb * rpr) - rr
                res = b - (b @ Qr) @ Qr.T
                ok = np.all(np.abs(mb * (b + rr - res)) < np.pi / 2 - 1e-9, axis=1)
                out[s:s + batch] = np.where(ok, np.einsum("ij,ij->i", res, res), np.inf)
            return out

        pos = rp[rp > 0]
        m_best = 0.0
        if pos.size:
            ms = np.tan(np.radians(np.linspace(0.0, 89.9, grid))) / float(np.median(pos))
            # every local minimum of the scan (the objective is multimodal where k absorbs most of
            # tan's curvature; pairs beyond 90 degrees count as infinite), the lowest few polished
            # by bounded Brent; a polished m beyond the domain goes back to its boundary (bisection)
            def lowest_minima(errs):
                fin = np.isfinite(errs)
                inner = np.flatnonzero(fin[1:-1] & (errs[1:-1] <= errs[:-2]) & (errs[1:-1] <= errs[2:])) + 1
                return sorted(set(inner.tolist()) | {int(np.argmin(errs))}, key=lambda j: errs[j])[:brackets]

            errs, cands = _scan_subsampled(scan, ms, len(r), lowest_minima)
            if cands is None:
                errs = scan(ms)
                cands = lowest_minima(errs)
            fin = np.isfinite(errs)
            best_err = np.inf
            for j in cands:
                if not fin[j]:
                    continue
                lo, hi = ms[max(j - 1, 0)], ms[min(j + 1, grid - 1)]
                res = scipy.optimize.minimize_scalar(objective, bounds=(lo, hi), method="bounded",
                                                     options={"xatol": 1e-15 * max(hi, 1.0), "maxiter": 200})
                mj, ej = float(res.x), float(res.fun)
                if not ej <= errs[j]:
                    mj, ej = float(ms[j]), float(errs[j])
                elif not inside(mj):
                    good, bad = float(ms[j]), mj
                    for _ in range(40):
                        mid = 0.5 * (good + bad)
                        good, bad = (mid, bad) if inside(mid) else (good, mid)
                    mj, ej = good, objective(good)
                if ej < best_err:
                    m_best, best_err = mj, ej
            # Brent stops at ~sqrt(eps) relative; Gauss-Newton on m (variable projection, the
            # derivative by central differences) takes it to the solution's own precision
            res = residual(m_best)
            for _ in range(polish):
                h = 1e-6 * max(m_best, 1e-2)
                d = (residual(m_best + h) - residual(m_best - h)) / (2 * h)
                dd = float(d @ d)
                if not dd > 0:
                    break
                cand = m_best - float(res @ d) / dd
                rc = residual(cand)
                ec = float(rc @ rc)
                if not (ec < best_err and inside(cand)):
                    break
                m_best, res, best_err = cand, rc, ec
        # k from the same factor as the angles checked above (R is triangular, nk x nk)
        k = scipy.linalg.solve_triangular(Rf, Q.T @ rhs(m_best)) / norms if nk else np.zeros(0)
        return np.concatenate([[m_best], k] + out)
