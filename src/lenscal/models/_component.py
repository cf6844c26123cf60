"""Shared machinery for families written component-major (the rational and fisheye models).

A family subclassing :class:`ComponentMajorModel` implements one method, :meth:`_parts_xy`: ``g``
and its Jacobians in normalised coordinates given as two arrays ``X``, ``Y`` of any one shape.
The pixel-level :meth:`forward_xy`, :meth:`forward`, :meth:`forward_dq` and the contract's
:meth:`_g` are all assembled from it, so they agree to the last bit. Also the tangential
(decentring) and thin-prism terms of the paper's model, component-major, for reuse.
"""
from __future__ import annotations

import numpy as np

from .._checks import check_points
from ..estimation.linalg import stack2x2
from .base import DistortionModel

__all__ = ["ComponentMajorModel", "tangential_prism_xy", "horner"]


def horner(coeffs, s):
    """``V = 1 + sum_i c_i s^i`` (i = 1..n, ``coeffs`` = c_1..c_n) and ``dV/ds``, by Horner's rule."""
    n = len(coeffs)
    if n == 0:
        return np.ones(np.shape(s)), np.zeros(np.shape(s))
    Q = np.full(np.shape(s), float(coeffs[n - 1]))
    dV = np.full(np.shape(s), n * float(coeffs[n - 1]))
    for i in range(n - 1, 0, -1):  # c_i = coeffs[i - 1]
        Q = Q * s + coeffs[i - 1]
        dV = dV * s + i * coeffs[i - 1]
    return Q * s + 1.0, dV


def tangential_prism_xy(X, Y, p, s, level):
    """The paper's tangential ``p1 (3x^2+y^2, 2xy) + p2 (2xy, x^2+3y^2)`` and prism
    ``s1 (r^2, 0) + s2 (0, r^2)`` terms (``p`` / ``s``: two numbers or None for absent terms).

    Returns ``(Tx, Ty)``, the Jacobian entries ``(a, b, c, d)`` of ``d T/dx`` (level >= 1, else
    None) and the basis ``dT/d(p, s)`` as a list of ``(bx, by)`` pairs, one per coefficient
    (level >= 2, else None)."""
    XX, YY, XY2 = X * X, Y * Y, 2 * (X * Y)
    r2 = XX + YY
    Tx, Ty = np.zeros(X.shape), np.zeros(X.shape)
    J = [0.0, 0.0, 0.0, 0.0]
    basis = []
    if p is not None:
        p1, p2 = p
        a1, a2 = 3 * XX + YY, XX + 3 * YY
        Tx = Tx + p1 * a1 + p2 * XY2
        Ty = Ty + p1 * XY2 + p2 * a2
        if level >= 1:
            off = 2 * (p1 * Y + p2 * X)
            J = [J[0] + (6 * p1) * X + (2 * p2) * Y, J[1] + off, J[2] + off, J[3] + (2 * p1) * X + (6 * p2) * Y]
        basis += [(a1, XY2), (XY2, a2)]
    if s is not None:
        s1, s2 = s
        Tx = Tx + s1 * r2
        Ty = Ty + s2 * r2
        if level >= 1:
            J = [J[0] + (2 * s1) * X, J[1] + (2 * s1) * Y, J[2] + (2 * s2) * X, J[3] + (2 * s2) * Y]
        zero = np.zeros(X.shape)
        basis += [(r2, zero), (zero, r2)]
    return (Tx, Ty), (tuple(J) if level >= 1 else None), (basis if level >= 2 else None)


class XYAssembledModel(DistortionModel):
    """A :class:`DistortionModel` whose ``forward`` and ``forward_dq`` are assembled from its
    component-major :meth:`forward_xy` (value, ``d/dq``, ``d/dtheta``)."""

    def forward(self, q, jacobians=False):
        """As :meth:`DistortionModel.forward`, assembled from :meth:`forward_xy`."""
        q = check_points(q)
        (ux, uy), dq, dt = self.forward_xy(q[:, 0], q[:, 1], 2 if jacobians else 0)
        out = np.column_stack([ux, uy])
        if not jacobians:
            return out
        return out, stack2x2(dq), dt.transpose(2, 0, 1).copy()

    def forward_dq(self, q):
        (ux, uy), dq, _ = self.forward_xy(q[:, 0], q[:, 1], 1)
        return np.column_stack([ux, uy]), stack2x2(dq)


class ComponentMajorModel(XYAssembledModel):
    """A :class:`DistortionModel` whose closed form is written once, component-major, in
    :meth:`_parts_xy`; everything else is assembled from it."""

    def _parts_xy(self, X, Y, level, values=True):
        """``(gx, gy)`` (None with ``values=False``), the entries ``(a, b, c, d)`` of ``dg/dx``
        (level >= 1, else None) and ``dg/dcoeffs`` (2, P) + shape (level 2, else None) at
        normalised coordinates ``X``, ``Y`` (dimensionless, any one shape)."""
        raise NotImplementedError

    def forward_xy(self, qx, qy, level, values=True):
        """As :meth:`DistortionModel.forward_xy` (pixels in, pixels out), from :meth:`_parts_xy`:
        ``out = c + S g``, ``d out_i/dq_j = S_i/S_j dg_i/dx_j``, ``d out/dcoeffs = S dg/dcoeffs``,
        ``d out/dc = I - d out/dq``."""
        S, c = self.scale, self.centre
        qx = np.asarray(qx, dtype=float)
        qy = np.asarray(qy, dtype=float)
        G, Jg, B = self._parts_xy((qx - c[0]) / S[0], (qy - c[1]) / S[1], level, values)
        out = None if G is None else (c[0] + S[0] * G[0], c[1] + S[1] * G[1])
        if level < 1:
            return out, None, None
        rho = S[0] / S[1]
        a, b, cc, d = (e if np.shape(e) == qx.shape else np.full(qx.shape, e) for e in Jg)
        dq = (a, b * rho, cc / rho, d)
        if level < 2:
            return out, dq, None
        P = B.shape[1]
        dt = np.empty((2, P + 2) + qx.shape)
        np.multiply(B[0], S[0], out=dt[0, :P])
        np.multiply(B[1], S[1], out=dt[1, :P])
        dt[0, P], dt[0, P + 1], dt[1, P], dt[1, P + 1] = 1 - dq[0], -dq[1], -dq[2], 1 - dq[3]
        return out, dq, dt


    def _g(self, x, level=2):
        x = np.asarray(x, dtype=float)
        G, Jg, B = self._parts_xy(x[:, 0], x[:, 1], level)
        g = np.column_stack(G)
        if level < 1:
            return g, None, None
        J = stack2x2(tuple(np.broadcast_to(e, (len(x),)) for e in Jg))
        return g, J, (np.ascontiguousarray(B.transpose(2, 0, 1)) if level >= 2 else None)
