"""OpenCV's Brown-Conrady model, closed form undistorted -> distorted, coefficients
``k1 k2 p1 p2 [k3] [k4 k5 k6] [s1 s2 s3 s4] [tauX tauY]`` (4, 5, 8, 12 or 14 of them); its centre
is the principal point ``(cx, cy)`` and its scale the focal lengths ``(fx, fy)``.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .base import DistortionModel

__all__ = ["OpenCVModel", "tilt_matrix"]


class OpenCVModel(DistortionModel):
    """OpenCV's model (calib3d docs), closed form undistorted -> distorted, normalised by
    the focal lengths ``scale = (fx, fy)`` about the principal point ``centre = (cx, cy)``.

    Option ``n`` = number of coefficients, 4 (k1 k2 p1 p2), 5 (+k3), 8 (+k4 k5 k6, rational),
    12 (+s1 s2 s3 s4, thin prism) or 14 (+tauX tauY, radians: the tilted sensor of
    ``cv2.CALIB_TILTED_MODEL``, a homography of the distorted normalised point that keeps the
    principal point), in OpenCV's order.
    """

    name = "opencv"
    closed_form = "distort"
    _NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tauX", "tauY")

    @classmethod
    def _check_config(cls, n=5):
        if isinstance(n, bool) or n not in (4, 5, 8, 12, 14):
            raise InputError(f"model option `n` of the opencv model must be 4, 5, 8, 12 or 14, got {n!r}")
        return {"n": int(n)}

    @property
    def param_names(self):
        return self._NAMES[: self.config["n"]]

    def opencv_vector(self) -> np.ndarray:
        """The coefficients in the order cv2 functions take them."""
        return np.array(self.coeffs)

    def _g(self, x, level=2):
        n = self.config["n"]
        g, J, B = self._g_untilted(x, level)
        if n < 14:
            return g, J, (None if B is None else B[:, :, :n])
        return _tilted(g, J, B, *self.coeffs[12:14], level)

    def _g_untilted(self, x, level):
        """The map up to the tilt: value, d/dx, d/dk for the 12 coefficients k1..s4."""
        k = np.zeros(12)
        m = min(self.config["n"], 12)
        k[:m] = self.coeffs[:m]
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = k
        X, Y = x[:, 0], x[:, 1]
        r2 = X * X + Y * Y
        r4 = r2 * r2
        r6 = r4 * r2
        num = 1 + k1 * r2 + k2 * r4 + k3 * r6
        den = 1 + k4 * r2 + k5 * r4 + k6 * r6
        rad = num / den
        drad = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) * den - num * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / den ** 2
        g = np.empty_like(x)
        g[:, 0] = X * rad + 2 * p1 * X * Y + p2 * (r2 + 2 * X * X) + s1 * r2 + s2 * r4
        g[:, 1] = Y * rad + p1 * (r2 + 2 * Y * Y) + 2 * p2 * X * Y + s3 * r2 + s4 * r4
        if level == 0:
            return g, None, None
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0] = rad + 2 * X * X * drad + 2 * p1 * Y + 6 * p2 * X + (2 * s1 + 4 * s2 * r2) * X
        J[:, 0, 1] = 2 * X * Y * drad + 2 * p1 * X + 2 * p2 * Y + (2 * s1 + 4 * s2 * r2) * Y
        J[:, 1, 0] = 2 * X * Y * drad + 2 * p1 * X + 2 * p2 * Y + (2 * s3 + 4 * s4 * r2) * X
        J[:, 1, 1] = rad + 2 * Y * Y * drad + 6 * p1 * Y + 2 * p2 * X + (2 * s3 + 4 * s4 * r2) * Y
        if level == 1:
            return g, J, None
        B = np.zeros((len(x), 2, 12))
        for col, rp in ((0, r2), (1, r4), (4, r6)):
            B[:, 0, col] = X * rp / den
            B[:, 1, col] = Y * rp / den
        for col, rp in ((5, r2), (6, r4), (7, r6)):
            B[:, 0, col] = -X * rad * rp / den
            B[:, 1, col] = -Y * rad * rp / den
        B[:, 0, 2], B[:, 1, 2] = 2 * X * Y, r2 + 2 * Y * Y
        B[:, 0, 3], B[:, 1, 3] = r2 + 2 * X * X, 2 * X * Y
        B[:, 0, 8], B[:, 0, 9] = r2, r4
        B[:, 1, 10], B[:, 1, 11] = r2, r4
        return g, J, B


def tilt_matrix(tau_x, tau_y):
    """OpenCV's tilt projection ``T`` (3, 3) for angles ``tau_x``, ``tau_y`` (radians) and its
    derivatives ``dT/dtau_x``, ``dT/dtau_y``: ``T = P_z(R) R`` with ``R = R_y(tau_y) R_x(tau_x)``
    and ``P_z(R) = [[R22, 0, -R02], [0, R22, -R12], [0, 0, 1]]`` (calib3d's tilted model: the
    distorted normalised point ``x''`` becomes ``T (x'', 1)`` dehomogenised; T keeps the origin)."""
    cx, sx, cy, sy = np.cos(tau_x), np.sin(tau_x), np.cos(tau_y), np.sin(tau_y)
    R = np.array([[cy, sy * sx, -sy * cx], [0.0, cx, sx], [sy, -cy * sx, cy * cx]])
    dR = (np.array([[0.0, sy * cx, sy * sx], [0.0, -sx, cx], [0.0, -cy * cx, -cy * sx]]),
          np.array([[-sy, cy * sx, -cy * cx], [0.0, 0.0, 0.0], [cy, sy * sx, -sy * cx]]))

    def proj(M, const):
        return np.array([[M[2, 2], 0.0, -M[0, 2]], [0.0, M[2, 2], -M[1, 2]], [0.0, 0.0, const]])
    P = proj(R, 1.0)
    return P @ R, tuple(proj(d, 0.0) @ R + P @ d for d in dR)


def _tilted(g, J, B, tau_x, tau_y, level):
    """The tilt applied to the untilted map's value ``g`` (N, 2), ``J`` = dg/dx (N, 2, 2) and
    ``B`` = dg/dk (N, 2, 12): value, d/dx and d/d(k, tauX, tauY) (N, 2, 14)."""
    T, dT = tilt_matrix(tau_x, tau_y)
    h = g @ T[:, :2].T + T[:, 2]
    w = h[:, 2]
    out = h[:, :2] / w[:, None]
    if level == 0:
        return out, None, None
    # d out_i / d g_j = (T_ij - out_i T_2j) / w
    D = (T[None, :2, :2] - out[:, :, None] * T[None, 2:3, :2]) / w[:, None, None]
    Jt = np.einsum("nij,njk->nik", D, J)
    if level == 1:
        return out, Jt, None
    Bt = np.empty((len(g), 2, 14))
    Bt[:, :, :12] = np.einsum("nij,njk->nik", D, B)
    for col, dTk in zip((12, 13), dT):
        dh = g @ dTk[:, :2].T + dTk[:, 2]
        Bt[:, :, col] = (dh[:, :2] - out * dh[:, 2:3]) / w[:, None]
    return out, Jt, Bt
