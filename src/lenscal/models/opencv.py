"""OpenCV's Brown-Conrady model, closed form undistorted -> distorted, coefficients
``k1 k2 p1 p2 [k3] [k4 k5 k6] [s1 s2 s3 s4]`` (4, 5, 8 or 12 of them); its centre is the
principal point ``(cx, cy)`` and its scale the focal lengths ``(fx, fy)``.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from .base import DistortionModel

__all__ = ["OpenCVModel"]


class OpenCVModel(DistortionModel):
    """OpenCV's model (calib3d docs), closed form undistorted -> distorted, normalised by
    the focal lengths ``scale = (fx, fy)`` about the principal point ``centre = (cx, cy)``.

    Option ``n`` = number of coefficients, 4 (k1 k2 p1 p2), 5 (+k3), 8 (+k4 k5 k6, rational) or
    12 (+s1 s2 s3 s4, thin prism), in OpenCV's order.
    """

    name = "opencv"
    closed_form = "distort"
    _NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")

    @classmethod
    def _check_config(cls, n=5):
        if isinstance(n, bool) or n not in (4, 5, 8, 12):
            raise InputError(f"model option `n` of the opencv model must be 4, 5, 8 or 12, got {n!r}")
        return {"n": int(n)}

    @property
    def param_names(self):
        return self._NAMES[: self.config["n"]]

    def opencv_vector(self) -> np.ndarray:
        """The coefficients in the order cv2 functions take them."""
        return np.array(self.coeffs)

    def _g(self, x, level=2):
        n = self.config["n"]
        k = np.zeros(12)
        k[:n] = self.coeffs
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
        return g, J, B[:, :, :n]
