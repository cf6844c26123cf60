"""The paper's polynomial model (NLPD, eqs. 2 and 13), closed form distorted -> undistorted:
``q_p = q_d - S * delta(x)``, ``x = (q_d - c)/S``, with radial ``k1..k6`` (``x * sum k_i r^2i``),
tangential ``p1 (3x^2+y^2, 2xy) + p2 (2xy, x^2+3y^2)`` and thin prism ``s1 (r^2, 0) + s2 (0, r^2)``.
"""
from __future__ import annotations

import numpy as np

from .._checks import check_flag, check_int
from ..errors import InputError
from ..estimation.linalg import least_squares
from ._component import XYAssembledModel

__all__ = ["PolynomialModel"]


class PolynomialModel(XYAssembledModel):
    """The paper's polynomial model (eq. 2/13), closed form distorted -> undistorted.

    Options: ``radial`` 0-6 (k1..k6), ``tangential`` (p1, p2), ``prism`` (s1, s2).
    """

    name = "polynomial"
    closed_form = "undistort"

    @classmethod
    def _check_config(cls, radial=2, tangential=True, prism=False):
        return {"radial": check_int(radial, "model option `radial`", 0, 6), "tangential": check_flag(tangential, "model option `tangential`"),
                "prism": check_flag(prism, "model option `prism`")}

    @property
    def param_names(self):
        c = self.config
        return (tuple(f"k{i + 1}" for i in range(c["radial"]))
                + (("p1", "p2") if c["tangential"] else ()) + (("s1", "s2") if c["prism"] else ()))

    def _delta_parts(self, x, level):
        """Component-major pieces of :meth:`delta`: ``(Du, Dv)``, ``(J00, J01, J10, J11)`` (or None,
        level 0) and the basis ``B`` (2, P, N) (or None below level 2), every array contiguous."""
        return self._delta_xy(x[:, 0], x[:, 1], level)

    def _delta_xy(self, X, Y, level, values=True):
        """:meth:`_delta_parts` of normalised coordinates given as two arrays ``X``, ``Y`` of any
        (equal) shape ``s``: the pieces have shape ``s``, the basis (2, P) + ``s``.
        ``values=False`` skips ``(Du, Dv)`` (returned as None; for Jacobian-only calls).
        Radial sums by Horner's rule: ``R = sum k_i r^2i``, ``dR = dR/d(r^2)``."""
        c = self.config
        k = self.coeffs
        nr, tang, prism = c["radial"], c["tangential"], c["prism"]
        XX, YY = X * X, Y * Y
        r2 = XX + YY
        zero = np.zeros(X.shape)
        R = dR = zero
        if nr:
            R = np.full(X.shape, k[nr - 1])
            dR = np.full(X.shape, nr * k[nr - 1]) if nr > 1 else R
            for i in range(nr - 2, -1, -1):
                R = R * r2 + k[i]
                dR = dR * r2 + (i + 1) * k[i]
            R = R * r2
        if tang:
            p1, p2 = k[nr], k[nr + 1]
            XY2 = 2 * (X * Y)
        B = None
        if level >= 2:
            B = np.empty((2, len(k)) + X.shape)
            rp = r2
            for i in range(nr):
                if i:
                    rp = rp * r2
                np.multiply(X, rp, out=B[0, i])
                np.multiply(Y, rp, out=B[1, i])
            if tang:
                B[0, nr] = 3 * XX + YY
                B[1, nr] = B[0, nr + 1] = XY2
                B[1, nr + 1] = XX + 3 * YY
            if prism:
                B[0, -2] = B[1, -1] = r2
                B[1, -2] = B[0, -1] = 0.0
        D = None
        if values:
            Du, Dv = X * R, Y * R
            if tang:
                Du += p1 * (3 * XX + YY) + p2 * XY2
                Dv += p1 * XY2 + p2 * (XX + 3 * YY)
            if prism:
                Du += k[-2] * r2
                Dv += k[-1] * r2
            D = (Du, Dv)
        if level < 1:
            return D, None, None
        dR2 = 2 * dR
        J00 = R + XX * dR2
        J11 = R + YY * dR2
        J01 = X * Y * dR2 if nr else zero
        if tang:
            off = 2 * (p1 * Y + p2 * X)
            J00 = J00 + (6 * p1) * X + (2 * p2) * Y
            J11 = J11 + (2 * p1) * X + (6 * p2) * Y
            J01 = J01 + off
        J10 = J01
        if prism:
            s1, s2 = k[-2], k[-1]
            J00 = J00 + (2 * s1) * X
            J10 = J01 + (2 * s2) * X
            J01 = J01 + (2 * s1) * Y
            J11 = J11 + (2 * s2) * Y
        return D, (J00, J01, J10, J11), B

    def delta(self, x, level=2):
        """``delta(x)`` (N,2), ``d delta/dx`` (N,2,2), basis ``d delta/dcoeffs`` (N,2,P).
        ``level`` as in :meth:`DistortionModel._g` (Jacobians not asked for are None)."""
        (Du, Dv), Jc, B = self._delta_parts(x, level)
        D = np.column_stack([Du, Dv])
        if Jc is None:
            return D, None, None
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1] = Jc
        return D, J, (np.ascontiguousarray(B.transpose(2, 0, 1)) if level >= 2 else None)

    def forward_xy(self, qx, qy, level, values=True):
        """The closed form at pixels given as two arrays ``qx``, ``qy`` of one shape ``s``,
        component-major: ``(ux, uy)`` (None with ``values=False``), ``d out/dq`` as the four
        entries ``(a, b, c, d)`` of ``[[a, b], [c, d]]`` (level >= 1, else None) and ``d out/dtheta``
        (2, P + 2) + ``s`` (level 2, else None). ``out = q - S delta``, ``d out/dq = I - S
        (d delta/dx) / S``, ``d out/dcoeffs = -S B``, ``d out/dc = S (d delta/dx) / S``."""
        S, c = self.scale, self.centre
        D, Jc, B = self._delta_xy((qx - c[0]) / S[0], (qy - c[1]) / S[1], level, values)
        out = None if D is None else (qx - S[0] * D[0], qy - S[1] * D[1])
        if level < 1:
            return out, None, None
        J00, J01, J10, J11 = Jc
        rho = S[0] / S[1]
        dq = (1 - J00, -J01 * rho, -J10 / rho, 1 - J11)
        if level < 2:
            return out, dq, None
        P = B.shape[1]
        dt = np.empty((2, P + 2) + np.shape(qx))
        np.multiply(B[0], -S[0], out=dt[0, :P])
        np.multiply(B[1], -S[1], out=dt[1, :P])
        dt[0, P], dt[0, P + 1], dt[1, P], dt[1, P + 1] = J00, J01 * rho, J10 / rho, J11
        return out, dq, dt


    def closed_form_coeffs(self, x_in, x_out):
        """Eq. 15: ``x_out = x_in - B(x_in) k`` is linear in ``k``; the basis component-major."""
        _, _, B = self._delta_xy(x_in[:, 0], x_in[:, 1], 2, values=False)
        return least_squares([-B[0].T, -B[1].T], [x_out[:, 0] - x_in[:, 0], x_out[:, 1] - x_in[:, 1]])

    def rescaled(self, new_scale: float) -> "PolynomialModel":
        """The same pixel map with coefficients expressed on another (isotropic) normalisation scale.

        Exact: a radial coefficient of degree 2i scales by (S'/S)^(2i), tangential and prism ones by S'/S.
        """
        if self.scale[0] != self.scale[1]:
            raise InputError("only an isotropic scale can be changed exactly")
        f = float(new_scale) / self.scale[0]
        c = np.array(self.coeffs)
        j = 0
        for i in range(1, self.config["radial"] + 1):
            c[j] *= f ** (2 * i)
            j += 1
        c[j:] *= f
        return PolynomialModel(c, centre=self.centre, scale=float(new_scale), **self.config)

    def _g(self, x, level=2):
        D, J, B = self.delta(x, level)
        return x - D, (np.eye(2)[None] - J) if level >= 1 else None, -B if level >= 2 else None
