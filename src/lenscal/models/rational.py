"""The rational model, closed form distorted -> ideal (undistort direction)::

    g(x) = x N(r^2) / D(r^2) - T(x) - P(x),   x = (q_d - c) / S,  r = |x|,  q_p = c + S g(x)
    N = 1 + a1 r^2 + a2 r^4 + a3 r^6          (option ``num``: 0..3 coefficients a_i)
    D = 1 + b1 r^2 + b2 r^4 + b3 r^6          (option ``den``: 0..3 coefficients b_i)

with ``T`` and ``P`` the paper's tangential ``p1 (3x^2+y^2, 2xy) + p2 (2xy, x^2+3y^2)`` and thin
prism ``s1 (r^2, 0) + s2 (0, r^2)`` terms (options ``tangential``, ``prism``), in the distorted
normalised coordinates like the polynomial model's. ``x`` is dimensionless (pixels over the scale
``S``), so are all coefficients; ``c`` is the centre in pixels. ``num=0, den=1`` is the division
model ``x / (1 + b1 r^2)``; ``num=k, den=0`` is the polynomial model with radial ``k``. Zero
coefficients are the identity. Valid inside the first root of ``D`` (where the ideal radius goes to
infinity: the ray reaches 90 degrees); beyond it the map is NaN, outside the field of view.
"""
from __future__ import annotations

import numpy as np

from .._checks import check_flag, check_int, check_points
from ..estimation.linalg import least_squares
from ._component import ComponentMajorModel, horner, tangential_prism_xy

__all__ = ["RationalModel"]


class RationalModel(ComponentMajorModel):
    """Rational radial model ``x N(r^2)/D(r^2) - T(x) - P(x)``, closed form distorted -> ideal.

    Options: ``num`` 0..3 (a1..a3, default 1), ``den`` 0..3 (b1..b3, default 2), ``tangential``
    (p1, p2, default True), ``prism`` (s1, s2, default False). Parameters in that order.
    The default 1/2 is the smallest combination that fits the
    wide lenses of benchmarks/bench_model_families.py to < 1e-3 px RMS on 640x480 (a 126-degree
    Kannala-Brandt fisheye 7.6e-4 px, a division lens exactly, the paper's hard lens 1.5e-5 px);
    ``num=0, den=1`` is the one-parameter division model. Where N and D nearly share a factor
    (e.g. 2/2 and up on a division-like lens) the coefficients are ill-determined though the map
    is not.
    """

    name = "rational"
    closed_form = "undistort"

    @classmethod
    def _check_config(cls, num=1, den=2, tangential=True, prism=False):
        return {"num": check_int(num, "model option `num`", 0, 3), "den": check_int(den, "model option `den`", 0, 3),
                "tangential": check_flag(tangential, "model option `tangential`"),
                "prism": check_flag(prism, "model option `prism`")}

    @property
    def param_names(self):
        c = self.config
        return (tuple(f"a{i + 1}" for i in range(c["num"])) + tuple(f"b{i + 1}" for i in range(c["den"]))
                + (("p1", "p2") if c["tangential"] else ()) + (("s1", "s2") if c["prism"] else ()))

    @property
    def pole_r2(self) -> float:
        """``r^2`` of the first root of the denominator (the model's field of view ends there: the
        ideal radius goes to infinity), inf when D has no positive root."""
        b = self.coeffs[self.config["num"]:self.config["num"] + self.config["den"]]
        if not len(b) or not np.any(b):
            return np.inf
        roots = np.roots(np.concatenate([b[::-1], [1.0]]))
        real = roots.real[(np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots))) & (roots.real > 0)]
        return float(real.min()) if real.size else np.inf

    def inverse_info(self, target, q0=None, **kw):
        """The distort direction by Newton (see :func:`~lenscal.models.base.invert`), started by
        default at the radial inverse (tangential and prism terms ignored): the distorted radius
        ``r`` with ``r N(r^2)/D(r^2) = r_p`` inside the denominator's first root, by bisection, so
        the start lies in the model's domain even where the ideal point is far out."""
        if q0 is None:
            q0 = self._radial_start(check_points(target, "target"))
        return super().inverse_info(target, q0, **kw)

    def _radial_start(self, t, steps=60):
        S, c = self.scale, self.centre
        xp = (t - c) / S
        rp = np.hypot(xp[:, 0], xp[:, 1])
        a, b, _, _ = self._split()
        hi_r2 = self.pole_r2
        hi = np.full(len(rp), np.sqrt(hi_r2) * (1 - 1e-9) if np.isfinite(hi_r2) else 1.0)
        if not np.isfinite(hi_r2):  # no pole: widen the bracket until it holds the ideal radius
            for _ in range(60):
                N, _ = horner(a, hi * hi)
                D, _ = horner(b, hi * hi)
                short = np.isfinite(rp) & (hi * N / D < rp)
                if not short.any():
                    break
                hi = np.where(short, 2 * hi, hi)
        lo = np.zeros(len(rp))
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            N, _ = horner(a, mid * mid)
            D, _ = horner(b, mid * mid)
            below = mid * N / D < rp
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
        r = 0.5 * (lo + hi)
        scale = np.where(rp > 0, r / np.where(rp > 0, rp, 1.0), 1.0)
        return c + S * xp * scale[:, None]

    def _split(self):
        c, k = self.config, self.coeffs
        na, nb = c["num"], c["den"]
        j = na + nb
        p = (k[j], k[j + 1]) if c["tangential"] else None
        s = (k[-2], k[-1]) if c["prism"] else None
        return k[:na], k[na:j], p, s

    def _parts_xy(self, X, Y, level, values=True, domain=True):
        """``g = x R - T - P`` with ``R = N/D``: ``dg/dx = R I + 2 R' x x^T - dT/dx``
        (``R' = dR/d(r^2) = (N' - R D')/D``), ``dg/da_i = x r^2i / D``, ``dg/db_i = -x R r^2i / D``,
        ``dg/d(p, s)`` = minus the tangential/prism basis."""
        a, b, p, s = self._split()
        s2 = X * X + Y * Y
        N, dN = horner(a, s2)
        D, dD = horner(b, s2)
        if domain and len(b):  # beyond the first root of D the ray has passed 90 degrees: outside the domain
            D = np.where(s2 < self.pole_r2, D, np.nan)
        R = N / D
        (Tx, Ty), JT, BT = tangential_prism_xy(X, Y, p, s, level)
        G = (X * R - Tx, Y * R - Ty) if values else None
        if level < 1:
            return G, None, None
        dR2 = 2 * (dN - R * dD) / D
        XY = X * Y * dR2
        Jg = (R + X * X * dR2 - JT[0], XY - JT[1], XY - JT[2], R + Y * Y * dR2 - JT[3])
        if level < 2:
            return G, Jg, None
        B = np.empty((2, len(self.coeffs)) + np.shape(X))
        j = 0
        for n, f in ((len(a), 1.0 / D), (len(b), -R / D)):  # x r^2i / D, then -x R r^2i / D
            for _ in range(n):
                f = f * s2
                np.multiply(X, f, out=B[0, j])
                np.multiply(Y, f, out=B[1, j])
                j += 1
        for bx, by in BT:
            np.negative(bx, out=B[0, j])
            np.negative(by, out=B[1, j])
            j += 1
        return G, Jg, B

    def closed_form_coeffs(self, x_in, x_out, rounds=3, polish=6):
        """Coefficients from normalised pairs distorted ``x_in`` -> ideal ``x_out`` (N, 2).

        Multiplying out the denominator, ``(x_out + T + P) D = x_in N``, i.e.
        ``x_out - x_in = x_in (N - 1) - x_out (D - 1) - (T + P) D``, is linear in (a, b, p, s) but
        for the bilinear cross term ``(T + P)(D - 1)``. The first solve drops it: exact when the
        pairs come from a rational map without tangential/prism terms, a first-order start
        otherwise. Each of ``rounds`` further solves (Steiglitz-McBride) takes the cross term's
        ``D`` from the previous solve and divides the equations by it (the residual becomes the
        error in ``x_out``; the truth is a fixed point, reached linearly, slowly where N and D
        nearly share a factor). Then up to ``polish`` Gauss-Newton steps on ``|g(x_in) - x_out|``
        (accepted while they lower it): exact for noise-free pairs of the same family, tangential
        included. The solution with the smallest ``|g(x_in) - x_out|`` is returned, unless the
        denominator's first root lies among the data (within 1.1 x their largest radius squared):
        then the denominator's coefficients start at zero and the others come from the linear fit.
        """
        X, Y = x_in[:, 0], x_in[:, 1]
        U, V = x_out[:, 0], x_out[:, 1]
        na, nb = self.config["num"], self.config["den"]
        s2 = X * X + Y * Y
        _, _, BT = tangential_prism_xy(X, Y, (0.0, 0.0) if self.config["tangential"] else None,
                                       (0.0, 0.0) if self.config["prism"] else None, 2)
        powers = [s2 ** i for i in range(1, max(na, nb) + 1)]
        if not self.param_names:
            return np.zeros(0)
        Ax = np.column_stack([X * powers[i] for i in range(na)] + [-U * powers[i] for i in range(nb)]
                             + [-bx for bx, _ in BT])
        Ay = np.column_stack([Y * powers[i] for i in range(na)] + [-V * powers[i] for i in range(nb)]
                             + [-by for _, by in BT])
        j = na + nb

        def error(k):
            (gx, gy), _, B = self.with_coeffs(k)._parts_xy(X, Y, 2, domain=False)
            return gx - U, gy - V, B

        Dp = np.ones(len(X))
        best, best_err = None, np.inf
        for _ in range(rounds + 1):
            w = 1.0 / Dp
            Bx, By = Ax * w[:, None], Ay * w[:, None]
            Bx[:, j:], By[:, j:] = Ax[:, j:], Ay[:, j:]  # the cross term (T + P) D_prev, over D_prev
            k = least_squares([Bx, By], [(U - X) * w, (V - Y) * w])
            ex, ey, _ = error(k)
            err = float(np.sum(ex * ex + ey * ey))
            if best is None or err < best_err:
                best, best_err = k, err
            D, _ = horner(k[na:j], s2)
            if not np.all(D > 0):
                break
            Dp = D
        k = best
        ex, ey, B = error(k)
        for _ in range(polish):
            cand = k - least_squares([B[0].T, B[1].T], [ex, ey])
            cx, cy, cB = error(cand)
            err = float(np.sum(cx * cx + cy * cy))
            if not err < best_err:
                break
            k, ex, ey, B, best_err = cand, cx, cy, cB, err
        r2_max = float(np.max(s2)) if len(s2) else 0.0
        if not self.with_coeffs(k).pole_r2 > 1.1 * r2_max:
            # the fit put the denominator's pole among the data (N and D nearly sharing a factor, a
            # narrow lens): start from the denominator's zero instead, the rest linear (always valid)
            free = np.r_[0:na, j:len(k)]
            k = np.zeros(len(k))
            if free.size:
                k[free] = least_squares([Ax[:, free], Ay[:, free]], [U - X, V - Y])
        return k
