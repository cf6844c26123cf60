"""OpenCV's fisheye model (``cv2.fisheye``, Kannala-Brandt with 4 coefficients), closed form
ideal -> distorted, normalised by the focal lengths ``scale = (fx, fy)`` about the principal
point ``centre = (cx, cy)``:

    theta = atan(r),  r = |x|  (x the ideal normalised coordinates),
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
    x_d = x theta_d / r.

It maps the whole ideal plane (every ray in front of the camera, below 90 degrees from the axis)
into the distorted image. lenscal uses it for ``cv2.fisheye`` exports and as the true lens of
simulated fisheyes; lenscal's own fisheye family (:mod:`.fisheye`) is its counterpart in the
undistort direction.
"""
from __future__ import annotations

import numpy as np

from .base import DistortionModel

__all__ = ["KannalaBrandtModel"]


class KannalaBrandtModel(DistortionModel):
    """``cv2.fisheye``'s model (no options; coefficients ``k1 k2 k3 k4``, OpenCV's ``D``)."""

    name = "kannala_brandt"
    closed_form = "distort"
    zero_is_identity = False  # zero coefficients: the equidistant fisheye, theta_d = theta
    _NAMES = ("k1", "k2", "k3", "k4")

    @classmethod
    def _check_config(cls):
        return {}

    @property
    def param_names(self):
        return self._NAMES

    def opencv_vector(self) -> np.ndarray:
        """``D`` as ``cv2.fisheye`` functions take it (4,)."""
        return np.array(self.coeffs)

    def _g(self, x, level=2):
        k1, k2, k3, k4 = self.coeffs
        X, Y = x[:, 0], x[:, 1]
        r2 = X * X + Y * Y
        r = np.sqrt(r2)
        small = r < 1e-8
        rs = np.where(small, 1.0, r)
        th = np.arctan(r)
        t2 = th * th
        poly = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        thd = th * poly
        # f = theta_d / r (-> 1 at r = 0, its derivative in r -> 0)
        f = np.where(small, 1.0, thd / rs)
        g = np.column_stack([X * f, Y * f])
        if level == 0:
            return g, None, None
        dthd_dth = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        dth_dr = 1 / (1 + r2)
        # df/dr = (dthd/dr r - thd) / r^2; as a factor of x/r: dg_i/dx_j = f d_ij + x_i x_j (df/dr) / r
        dfdr_over_r = np.where(small, 0.0, (dthd_dth * dth_dr * rs - thd) / rs ** 3)
        J = np.empty((len(x), 2, 2))
        J[:, 0, 0] = f + X * X * dfdr_over_r
        J[:, 0, 1] = J[:, 1, 0] = X * Y * dfdr_over_r
        J[:, 1, 1] = f + Y * Y * dfdr_over_r
        if level == 1:
            return g, J, None
        B = np.empty((len(x), 2, 4))
        tp = np.where(small, 0.0, th / rs) * t2  # theta^3 / r, the r^2 -> 0 limit 0
        for i in range(4):
            B[:, 0, i] = X * tp
            B[:, 1, i] = Y * tp
            tp = tp * t2
        return g, J, B
