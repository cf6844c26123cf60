"""Which lenscal model family can represent which lens: a study, not a test.

Four "true" lenses on a 640x480 image, each written here independently of lenscal's families:

- ``kb-fisheye``: OpenCV ``cv2.fisheye`` (Kannala-Brandt) in its distort direction,
  ``r_d = f (t + k1 t^3 + k2 t^5 + k3 t^7 + k4 t^9)``, ``t`` the ray's angle, ``f = 358`` px,
  k = (0.021, -0.0068, 0.0011, -0.00012): ~126 degrees over the diagonal. (With f ~ 250 px the
  corners of 640x480 would be beyond 90 degrees, where no pinhole image exists.)
- ``kb-fisheye-150``: the same coefficients with ``f = 300`` px, ~150 degrees over the diagonal.
- ``cv-rational``: OpenCV's 8-coefficient rational model (distort direction), strong barrel of the
  kind wide-angle rational fits give (large, nearly cancelling numerator and denominator):
  k1 1.8, k2 0.35, k3 0.004, k4 2.2, k5 0.9, k6 0.06, p1 4e-4, p2 -3e-4, f = 420 px.
- ``division``: ``x_u = x_d / (1 + lambda r_d^2)``, lambda = -0.3 on the half-diagonal (400 px).
- ``paper-hard``: the paper's hard polynomial (``lenscal.evaluation.synthetic.truth_model("hard")``).

Dense noise-free pairs (distorted grid every 4 px, ideal = the truth's undistortion) are fitted by
every family configuration: the closed form (``fit_closed_form``, centre at the image centre,
scale = half-diagonal), then LM over coefficients and centre (``fit_pairs``), then once more the
closed form at the LM's centre and LM again, keeping the better fit (the fisheye's objective has
local minima along its m-k1 valley: from the image centre LM can stop in one). Any homography of an
ideal image is equally pinhole, so the residual is measured after the best homography from the
fitted to the true ideal points (``cv2.findHomography``, all points): RMS and max in ideal pixels,
for the closed-form start and the refined fit, and the refined fit's RMS carried back to the
distorted image (``|D_true(H U_fit(q_d)) - q_d|``, the units of corner noise).
Run: ``PYTHONPATH=src python benchmarks/bench_model_families.py [--step 4]``.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from lenscal.errors import LenscalError
from lenscal.methods.fit import fit_closed_form, fit_pairs
from lenscal.models import make_model
from lenscal.evaluation.synthetic import truth_model

W, H = 640, 480
SIZE = (W, H)
S = float(np.hypot(W, H)) / 2  # lenscal's automatic scale, the half-diagonal


# ---------------------------------------------------------------------------- the true lenses
class KBFisheye:
    """cv2.fisheye: ideal x_u = (q_p - c)/f, angle t = atan|x_u|, r_d = t (1 + k1 t^2 + ...)."""

    def __init__(self, f, c, k):
        self.f, self.c, self.k = f, np.asarray(c, float), np.asarray(k, float)

    def _poly(self, t):
        t2 = t * t
        v = t * (1 + t2 * (self.k[0] + t2 * (self.k[1] + t2 * (self.k[2] + t2 * self.k[3]))))
        dv = 1 + t2 * (3 * self.k[0] + t2 * (5 * self.k[1] + t2 * (7 * self.k[2] + t2 * 9 * self.k[3])))
        return v, dv

    def distort(self, qp):
        d = (qp - self.c) / self.f
        ru = np.hypot(d[:, 0], d[:, 1])
        rd, _ = self._poly(np.arctan(ru))
        return self.c + self.f * d * np.where(ru > 0, rd / np.where(ru > 0, ru, 1), 1)[:, None]

    def undistort(self, qd):
        d = (qd - self.c) / self.f
        rd = np.hypot(d[:, 0], d[:, 1])
        t = rd.copy()
        for _ in range(30):
            v, dv = self._poly(t)
            t = t - (v - rd) / dv
        ru = np.tan(t)
        return self.c + self.f * d * np.where(rd > 0, ru / np.where(rd > 0, rd, 1), 1)[:, None]


class CVRational:
    """OpenCV's 8-coefficient model, closed form ideal -> distorted; undistortion by lenscal's
    OpenCVModel (Newton), which tests/test_models.py checks against cv2.undistortPoints."""

    def __init__(self, f, c, dist):
        self.m = make_model("opencv", centre=c, scale=f, coeffs=dist, n=8)

    def distort(self, qp):
        return self.m.distort(qp)

    def undistort(self, qd):
        return self.m.undistort(qd)


class Division:
    """x_u = x_d / (1 + lam r_d^2) on scale s; distortion by the quadratic's root."""

    def __init__(self, lam, c, s):
        self.lam, self.c, self.s = lam, np.asarray(c, float), s

    def undistort(self, qd):
        x = (qd - self.c) / self.s
        return self.c + self.s * x / (1 + self.lam * np.sum(x * x, axis=1))[:, None]

    def distort(self, qp):
        x = (qp - self.c) / self.s
        ru = np.hypot(x[:, 0], x[:, 1])
        safe = np.where(ru > 0, ru, 1.0)
        rd = np.where(ru > 0, (1 - np.sqrt(1 - 4 * self.lam * ru * ru)) / (2 * self.lam * safe), 0.0)
        return self.c + self.s * x * np.where(ru > 0, rd / safe, 1.0)[:, None]


class Lenscal:
    def __init__(self, model):
        self.m = model

    def undistort(self, qd):
        return self.m.undistort(qd)

    def distort(self, qp):
        return self.m.distort(qp)


def truths():
    return {
        "kb-fisheye": KBFisheye(358.0, (318.7, 242.1), (0.021, -0.0068, 0.0011, -0.00012)),
        "kb-fisheye-150": KBFisheye(300.0, (318.7, 242.1), (0.021, -0.0068, 0.0011, -0.00012)),
        "cv-rational": CVRational(420.0, (322.6, 236.4), [1.8, 0.35, 4e-4, -3e-4, 0.004, 2.2, 0.9, 0.06]),
        "division": Division(-0.3, (316.2, 243.9), S),
        "paper-hard": Lenscal(truth_model("hard")),
    }


# ---------------------------------------------------------------------------- the families
def families():
    out = []
    for r in (2, 3, 4, 6):
        for prism in (False, True):
            out.append((f"poly r{r}{' +prism' if prism else ''}", "polynomial",
                        dict(radial=r, tangential=True, prism=prism)))
    for num, den in ((0, 1), (0, 2), (1, 1), (1, 2), (2, 2), (2, 3), (3, 3)):
        out.append((f"rational {num}/{den}", "rational", dict(num=num, den=den, tangential=True, prism=False)))
    for r in (2, 3, 4):
        out.append((f"fisheye r{r}", "fisheye", dict(radial=r, tangential=True)))
    return out


def after_homography(fit_ideal, true_ideal):
    """Residual vectors (N, 2) px of the best homography from the fitted to the true ideal points."""
    Hm, _ = cv2.findHomography(fit_ideal.reshape(-1, 1, 2), true_ideal.reshape(-1, 1, 2), 0)
    p = np.column_stack([fit_ideal, np.ones(len(fit_ideal))]) @ Hm.T
    return p[:, :2] / p[:, 2:] - true_ideal, Hm


def stats(res):
    e = np.hypot(res[:, 0], res[:, 1])
    return float(np.sqrt(np.mean(e * e))), float(e.max())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--step", type=float, default=4.0, help="grid step of the distorted points (px)")
    args = ap.parse_args(argv)
    u, v = np.meshgrid(np.arange(0, W, args.step), np.arange(0, H, args.step))
    qd = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    corner = np.array([[0.0, 0.0], [W - 1.0, H - 1.0]])
    centre = ((W - 1) / 2.0, (H - 1) / 2.0)
    print(f"{len(qd)} pairs per lens, scale {S:g} px, start centre {centre}")
    for lname, truth in truths().items():
        qp = truth.undistort(qd)
        assert np.isfinite(qp).all(), lname
        back = truth.distort(qp)
        cq = truth.undistort(corner)
        stretch = np.hypot(*(cq[1] - cq[0])) / np.hypot(*(corner[1] - corner[0]))
        extra = ""
        if isinstance(truth, KBFisheye):
            ang = np.degrees(np.arctan(np.hypot(*((cq - truth.c) / truth.f).T)))
            extra = f", diagonal FOV {ang.sum():.1f} deg"
        print(f"\n== {lname}: ideal diagonal / distorted diagonal {stretch:.3f}{extra}; "
              f"truth round trip {np.max(np.abs(back - qd)):.1e} px")
        print(f"{'family':<18} {'P':>2}  {'start rms':>10} {'start max':>10}  {'fit rms':>9} {'fit max':>9}  "
              f"{'dist rms':>9}  {'centre err':>10}  {'nit':>4} {'s':>5}  {'S/m':>6}")
        for label, name, cfg in families():
            template = make_model(name, centre=centre, scale=S, **cfg)
            t0 = time.perf_counter()
            try:
                start = fit_closed_form(qd, qp, template)
                us = start.undistort(qd)
                s_rms, s_max = stats(after_homography(us, qp)[0]) if np.isfinite(us).all() else (np.nan, np.nan)
                fitted, lm = fit_pairs(qd, qp, start, image_size=SIZE, max_iter=1000)
                nit = lm.nit
                again, lm2 = fit_pairs(qd, qp, fit_closed_form(qd, qp, fitted), image_size=SIZE, max_iter=1000)
                nit += lm2.nit
                if lm2.cost < lm.cost:
                    fitted = again
                uf = fitted.undistort(qd)
                res, Hm = after_homography(uf, qp)
                f_rms, f_max = stats(res)
                qd_back = truth.distort(qp + res)
                d_rms = stats(qd_back - qd)[0]
                c_err = float(np.hypot(*(fitted.centre - getattr(truth, "c", getattr(getattr(truth, "m", None),
                                                                                     "centre", fitted.centre)))))
            except (LenscalError, np.linalg.LinAlgError, cv2.error) as e:
                print(f"{label:<18} {len(template.param_names):>2}  failed: {type(e).__name__}: {str(e)[:60]}")
                continue
            dt = time.perf_counter() - t0
            focal = (f"{S / start.coeffs[0]:6.1f}->{S / fitted.coeffs[0]:.1f}"
                     if name == "fisheye" and fitted.coeffs[0] > 0 else "")
            print(f"{label:<18} {len(template.param_names):>2}  {s_rms:10.2e} {s_max:10.2e}  {f_rms:9.2e} "
                  f"{f_max:9.2e}  {d_rms:9.2e}  {c_err:10.3f}  {nit:4d} {dt:5.1f}  {focal}")
    speed()


def speed(repeats=20):
    """forward_xy (the refinement's hot path) per family, on 20 views x 400 corners."""
    rng = np.random.default_rng(0)
    qx, qy = rng.uniform(0, W - 1, (20, 400)), rng.uniform(0, H - 1, (20, 400))
    cases = [("polynomial r2", "polynomial", dict(radial=2), [-0.3, -0.04, -0.005, 0.001]),
             ("polynomial r6+prism", "polynomial", dict(radial=6, prism=True), [-0.3, -0.04, -0.01, -0.002, -4e-4,
                                                                                 -1e-4, -0.005, 0.001, 1e-3, 1e-3]),
             ("rational 1/2", "rational", dict(), [0.05, -0.25, 0.02, -0.002, 0.001]),
             ("rational 3/3+prism", "rational", dict(num=3, den=3, prism=True),
              [0.05, -0.01, 0.002, -0.25, 0.02, -0.003, -0.002, 0.001, 8e-4, -5e-4]),
             ("fisheye r3", "fisheye", dict(), [1.12, -0.06, 0.008, -0.001]),
             ("fisheye r4+tangential", "fisheye", dict(radial=4, tangential=True),
              [1.12, -0.06, 0.008, -0.001, 1e-4, -0.002, 0.001])]
    print(f"\nforward_xy on 20 x 400 points, ms (min of {repeats}); level 0 / 1 / 2")
    base = None
    for label, name, cfg, coeffs in cases:
        m = make_model(name, centre=(319.5, 239.5), scale=S, coeffs=coeffs, **cfg)
        row = []
        for level in (0, 1, 2):
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                m.forward_xy(qx, qy, level)
                ts.append(time.perf_counter() - t0)
            row.append(1e3 * min(ts))
        base = base or row
        print(f"{label:<22} " + " / ".join(f"{v:6.3f}" for v in row)
              + "   (x" + " / ".join(f"{v / b:.1f}" for v, b in zip(row, base)) + " polynomial r2)")


if __name__ == "__main__":
    main()
