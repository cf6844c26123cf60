"""Export a calibration: lenscal model JSON, OpenCV FileStorage YAML, ROS camera_info YAML.

The paper's polynomial model is not OpenCV's: it is closed form in the other direction
(distorted -> ideal) and has its own distortion centre, while OpenCV's Brown-Conrady model maps
ideal -> distorted about the principal point. Exporting to OpenCV or ROS therefore *fits* the
closest OpenCV model (5, 8, 12 or 14 coefficients, or ``cv2.fisheye``'s 4), with the
calibration's camera matrix ``K`` kept, and reports how far it is from ours — never a silent
approximation:

- fit: a grid over the whole captured image (every ``grid_step`` px, borders included) gives
  pairs (distorted q, ideal U(q)) from our model; closed-form start (:func:`lenscal.methods.fit.fit_closed_form`)
  then LM (:func:`lenscal.methods.fit.fit_pairs`) with the centre fixed at ``(cx, cy)`` and scale ``(fx, fy)``.
- error, measured at *every pixel* of the captured image: ``|D_cv(U(q)) - q|`` (distorted image,
  ``rms_px``/``max_px``, the numbers written as ``conversion_error_px: {rms, max}``), and
  ``|U_cv(q) - U(q)|`` (ideal image, ``max_ideal_px``: what ``cv2.undistortPoints`` would differ by).

A calibration whose model already is an ``OpenCVModel`` about K's principal point with K's focal
lengths exports exactly (error 0).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ._io import dumps, write_atomic
from ._runtime import stage
from .calibration import Calibration
from .models import KannalaBrandtModel, OpenCVModel
from .errors import EstimationError, InputError
from .methods.fit import fit_closed_form, fit_pairs

__all__ = ["OpenCVConversion", "convert_to_opencv", "best_conversion", "boards_region", "export_opencv", "export_ros",
           "export_json", "write_export", "export_warning", "EXPORT_FORMATS", "EXPORT_CANDIDATES", "ROS_MODELS"]

EXPORT_FORMATS = ("opencv", "ros", "json")
_N_OPENCV = (4, 5, 8, 12, 14)
FAITHFUL_RMS_PX = 0.1  # an export reproduces the model inside the boards' hull to this RMS ...
FAITHFUL_MAX_PX = 0.5  # ... and this maximum (px, distorted image); else the file gets a WARNING line
# the LM fits of the rational (and tilted) models: a coefficient of magnitude k costs as much as
# RIDGE_PX * k px RMS of conversion error (:func:`lenscal.methods.fit.fit_pairs`): without it the
# nearly degenerate numerator / denominator pair ran to 1e7-1e11 for 0.005 px (opencsp)
RIDGE_PX = 1e-5
# best_conversion compares a model's two fits at every COMPARE_STEP-th pixel, then measures the
# better one at every pixel
COMPARE_STEP = 3


@dataclass(frozen=True, eq=False)
class OpenCVConversion:
    """The OpenCV model closest to a calibration's distortion, with the conversion error.

    ``model``: an :class:`~lenscal.models.OpenCVModel` (``cv2.calibrateCamera``'s model) or a
    :class:`~lenscal.models.KannalaBrandtModel` (``cv2.fisheye``'s) about ``(cx, cy)`` with scale
    ``(fx, fy)`` of ``camera_matrix``; ``rms_px``/``max_px``: ``|D_cv(U(q)) - q|`` over every pixel
    ``q`` of the captured image where both models are defined (distorted pixels);
    ``max_ideal_px``: ``max |U_cv(q) - U(q)|`` (ideal pixels); ``board_rms_px``/``board_max_px``:
    the same distorted-image error over the pixels inside the training boards' hull (None when the
    calibration holds no poses); ``region``: where the model was fitted ("boards": the boards'
    hull, "image": the whole image); ``exact``: no fit was needed; ``pixels``: pixels measured;
    ``unsolved``: pixels left out (a model undefined or not invertible there, e.g. beyond a
    fisheye's field of view); ``fit``: the LM outcome (empty if exact); ``faithful_fraction``: the
    share of the pixels the calibration's model undistorts where the distorted-image error is at
    most :data:`FAITHFUL_MAX_PX` and OpenCV's own undistortion converges (where over the whole image
    the file can be trusted, both ways).
    """

    model: object
    camera_matrix: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    max_px: float
    max_ideal_px: float
    exact: bool
    pixels: int
    unsolved: int = 0
    fit: dict = field(default_factory=dict)
    board_rms_px: float | None = None
    board_max_px: float | None = None
    board_pixels: int = 0
    region: str = "image"
    faithful_fraction: float | None = None

    @property
    def coefficients(self) -> np.ndarray:
        """Distortion coefficients in the order cv2 functions take them."""
        return self.model.opencv_vector()

    @property
    def kind(self) -> str:
        """"fisheye" for ``cv2.fisheye``'s model, "opencv" for ``cv2.calibrateCamera``'s."""
        return "fisheye" if isinstance(self.model, KannalaBrandtModel) else "opencv"

    @property
    def n(self):
        """The OpenCV model's coefficient count (4, 5, 8, 12, 14), or "fisheye"."""
        return "fisheye" if self.kind == "fisheye" else self.model.config["n"]

    @property
    def label(self) -> str:
        return ("cv2.fisheye 4-coefficient" if self.kind == "fisheye"
                else f"OpenCV {self.n}-coefficient")

    @property
    def region_errors(self) -> tuple[float, float]:
        """(RMS, max) px where the export must be faithful: inside the boards' hull, or over the
        image when the calibration holds no poses."""
        return ((self.board_rms_px, self.board_max_px) if self.board_rms_px is not None
                else (self.rms_px, self.max_px))

    @property
    def faithful(self) -> bool:
        """Does it reproduce the calibration to :data:`FAITHFUL_RMS_PX` RMS and
        :data:`FAITHFUL_MAX_PX` max in :attr:`region_errors`' region?"""
        rms, mx = self.region_errors
        return bool(np.isfinite(rms) and np.isfinite(mx) and rms <= FAITHFUL_RMS_PX and mx <= FAITHFUL_MAX_PX)

    def error_dict(self) -> dict:
        return {"rms": self.rms_px, "max": self.max_px, "max_ideal": self.max_ideal_px, "exact": self.exact,
                "pixels": self.pixels, "unsolved": self.unsolved, "board_rms": self.board_rms_px,
                "board_max": self.board_max_px, "board_pixels": self.board_pixels, "fitted_over": self.region,
                "faithful_fraction": self.faithful_fraction}

    def describe(self) -> str:
        if self.exact:
            return "exact: the calibration's model is this OpenCV model"
        w, h = self.image_size
        board = ("" if self.board_rms_px is None else
                 f"inside the boards' hull rms {self.board_rms_px:.3g} px, max {self.board_max_px:.3g} px; ")
        left = f"; {self.unsolved} pixels beyond a model's field of view left out" if self.unsolved else ""
        share = ("" if self.faithful_fraction is None else
                 f", within {FAITHFUL_MAX_PX:g} px at {100 * self.faithful_fraction:.3g}% of the pixels lenscal's "
                 f"model undistorts")
        return (f"{self.label} fit over the {'boards' if self.region == 'boards' else 'whole image'}: "
                f"distorted-image error {board}over the whole {w}x{h} image rms {self.rms_px:.3g} px, "
                f"max {self.max_px:.3g} px{share} (ideal-image max {self.max_ideal_px:.3g} px){left}")

    def __repr__(self):
        return f"OpenCVConversion({self.describe()})"


# --------------------------------------------------------------------------- conversion
def _camera_matrix(calib):
    if not isinstance(calib, Calibration):
        raise InputError("`calib` must be a lenscal.Calibration")
    if calib.camera_matrix is None:
        raise InputError("the calibration has no camera matrix; OpenCV and ROS formats need one "
                         "(export it as json, or calibrate with a method that estimates K)")
    K = np.asarray(calib.camera_matrix, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 \
            or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"`calib.camera_matrix` must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                         f"got {K.tolist()}")
    return K


def _check_n(n, allowed=_N_OPENCV, what="coefficients"):
    if n == "fisheye" and "fisheye" in allowed:
        return n
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) not in allowed:
        raise InputError(f"`{what}` must be one of {', '.join(map(str, allowed))}, got {n!r}")
    return int(n)


def _matches_K(model, K):
    """A model whose centre/scale are K's principal point/focal lengths (to 1e-12 relative)."""
    ref = np.array([K[0, 2], K[1, 2], K[0, 0], K[1, 1]])
    got = np.concatenate([model.centre, model.scale])
    return bool(np.allclose(got, ref, rtol=1e-12, atol=1e-9)) and abs(K[0, 1]) <= 1e-12 * K[0, 0]


def _pixel_grid(size, step=1.0):
    w, h = size
    xs = np.linspace(0.0, w - 1.0, max(2, int(math.ceil((w - 1) / step)) + 1))
    ys = np.linspace(0.0, h - 1.0, max(2, int(math.ceil((h - 1) / step)) + 1))
    u, v = np.meshgrid(xs, ys)
    return np.column_stack([u.ravel(), v.ravel()])


def boards_region(calib):
    """The convex hull (M, 2) of the training boards' corners (distorted px), re-created from the
    calibration's poses, K and distortion; None when the calibration holds no poses."""
    from .evaluation.field import training_corners_from_poses, training_region
    corners = training_corners_from_poses(calib)
    if corners is None or len(corners) < 3:
        return None
    try:
        return training_region(corners)
    except InputError:
        return None


def _undistort_cv(m, q, ideal, tol):
    """``U_cv(q)`` of OpenCV model ``m`` (its converged inverse: ``cv2.undistortPoints`` or
    ``cv2.fisheye.undistortPoints`` iterated, then the shared Newton solver where they miss
    ``tol``), started or checked at ``ideal``; returns (points, converged mask)."""
    Kc = np.array([[m.scale[0], 0, m.centre[0]], [0, m.scale[1], m.centre[1]], [0, 0, 1.0]])
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 0.1 * tol)
    if isinstance(m, KannalaBrandtModel):
        x = cv2.fisheye.undistortPoints(q.reshape(-1, 1, 2), Kc, m.opencv_vector(), P=Kc, criteria=crit)
    else:
        x = cv2.undistortPoints(q.reshape(-1, 1, 2), Kc, m.opencv_vector(), P=Kc, criteria=crit)
    x = x.reshape(-1, 2)
    r1 = m.forward(np.where(np.isfinite(x), x, ideal)) - q
    redo = ~(np.hypot(r1[:, 0], r1[:, 1]) <= tol)
    conv = np.ones(len(q), bool)
    if redo.any():
        inv = m.inverse_info(q[redo], q0=ideal[redo])
        x[redo] = inv.q
        conv[redo] = inv.converged
    return x, conv


class _Shared:
    """What every conversion of one calibration measures against, computed once: the boards'
    hull, every pixel of the image, its ideal position U(q) and whether it is inside the hull."""

    def __init__(self, calib):
        self.calib = calib
        self._hull = None
        self._pixels = {}

    @property
    def hull(self):
        if self._hull is None:
            self._hull = (boards_region(self.calib),)
        return self._hull[0]

    def pixels(self, size, step=1):
        """(pixels q, U(q), inside the hull or None) over the grid of every ``step``-th pixel."""
        if step not in self._pixels:
            from .evaluation.field import inside_polygon
            q = _pixel_grid(size, float(step))
            ideal = self.calib.undistort(q)
            self._pixels[step] = (q, ideal, inside_polygon(q, self.hull) if self.hull is not None else None)
        return self._pixels[step]


def _measure(calib, m, size, tol=1e-6, shared=None, step=1):
    """Conversion errors of OpenCV model ``m`` against ``calib`` at every pixel ``q`` of the image
    (and of the boards' hull): distorted image ``|D_cv(U(q)) - q|`` (both closed form); ideal
    image ``|U_cv(q) - U(q)|`` with ``U_cv`` as users will compute it (:func:`_undistort_cv`).
    Pixels where the calibration's model is undefined (beyond its field of view) are left out.
    ``step`` > 1: at every ``step``-th pixel only (a cheaper comparison of two fits; the counts
    are then of that grid)."""
    q, ideal, in_hull = (shared or _Shared(calib)).pixels(size, step)
    ok = np.all(np.isfinite(ideal), axis=1)
    q, ideal = q[ok], ideal[ok]
    if not len(q):
        raise EstimationError("the calibration's model cannot undistort any pixel of the image")
    fwd = m.forward(ideal)
    r = fwd - q
    d = np.hypot(r[:, 0], r[:, 1])
    fin = np.isfinite(d)
    x, conv = _undistort_cv(m, q, ideal, tol)
    conv &= np.all(np.isfinite(x), 1)
    di = np.hypot(*(x[conv] - ideal[conv]).T)
    unsolved = int((~ok).sum() + (~conv).sum())
    max_ideal = float(di.max()) if di.size else float("nan")
    dd = d[fin]
    out = {"rms": float(np.sqrt(np.mean(dd * dd))) if dd.size else float("nan"),
           "max": float(dd.max()) if dd.size else float("nan"), "max_ideal": max_ideal, "pixels": int(ok.size),
           "unsolved": unsolved, "board_rms": None, "board_max": None, "board_pixels": 0,
           "faithful_fraction": float(np.mean(fin & (d <= FAITHFUL_MAX_PX) & conv))}
    if in_hull is not None:
        hb = in_hull[ok] & fin
        if hb.any():
            e = d[hb]
            out.update(board_rms=float(np.sqrt(np.mean(e * e))), board_max=float(e.max()), board_pixels=int(hb.sum()))
    return out


def _template(n, centre, scale):
    if n == "fisheye":
        return KannalaBrandtModel(None, centre=centre, scale=scale)
    return OpenCVModel(None, centre=centre, scale=scale, n=n)


def convert_to_opencv(calib: Calibration, *, coefficients=None, grid_step=8.0, max_iter=200,
                      region="auto") -> OpenCVConversion:
    """The OpenCV model closest to ``calib.distortion``, with K kept, and its conversion error.

    ``coefficients``: 4, 5 (k1 k2 p1 p2 k3), 8 (+ k4 k5 k6, rational), 12 (+ thin prism s1..s4),
    14 (+ the sensor's tilt tauX tauY: ``cv2.CALIB_TILTED_MODEL``) or "fisheye" (``cv2.fisheye``'s
    4 coefficients); None = the model's own count when it already is an OpenCV model, else 5
    (:func:`best_conversion` chooses instead). ``region``: where the fit matters: "boards" (the
    training boards' hull, :func:`boards_region`: what lenscal's model was fitted on), "image"
    (the whole image), "auto" (the boards when the calibration holds poses, else the image).
    ``grid_step``: spacing (px) of the fitting grid. The error is always measured at every pixel,
    over the whole image and inside the boards' hull. An OpenCV model about K's centre with K's
    focal lengths converts exactly.

    Without the rational terms k4..k6 the OpenCV model is linear in its coefficients, so the
    closed form is already the least-squares optimum; LM (:func:`lenscal.methods.fit.fit_pairs`,
    centre fixed) confirms it. With them the problem is nearly degenerate (the denominator
    duplicates the numerator's terms): LM buys a slightly lower RMS with huge, cancelling
    coefficients and sometimes a *larger* worst case or a pole. So the LM penalises the
    coefficients' size (:data:`RIDGE_PX`) and the rational fit is kept only if it lowers the
    region's maximum error by at least 10% over the best model with k4 = k5 = k6 = 0.
    The tilted model (14) starts from the 12-coefficient fit with zero tilt (k4..k6 held at zero
    unless that fit kept them); its LM is kept when it lowers the region's maximum error.
    """
    # poles, the fisheye's edge and unsolvable pixels are handled as non-finite values (left out and
    # counted), never as numpy warnings reaching the user
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _convert(calib, coefficients, grid_step, max_iter, region, _Shared(calib))


def _convert(calib, coefficients, grid_step, max_iter, region, shared, measure_step=1) -> OpenCVConversion:
    K = _camera_matrix(calib)
    size = tuple(int(v) for v in calib.image_size)
    src = calib.distortion
    if coefficients is None:
        n = src.config["n"] if isinstance(src, OpenCVModel) else ("fisheye" if isinstance(src, KannalaBrandtModel)
                                                                  else 5)
    else:
        n = _check_n(coefficients, _N_OPENCV + ("fisheye",))
    if not (isinstance(grid_step, (int, float)) and not isinstance(grid_step, bool) and grid_step > 0):
        raise InputError(f"`grid_step` must be a positive number of pixels, got {grid_step!r}")
    if region not in ("auto", "boards", "image"):
        raise InputError(f"`region` must be 'auto', 'boards' or 'image', got {region!r}")
    hull = shared.hull
    if region == "boards" and hull is None:
        raise InputError("the calibration holds no training poses: the boards' region is unknown (use region='image')")
    fit_region = "boards" if (region == "boards" or (region == "auto" and hull is not None)) else "image"
    centre, scale = (K[0, 2], K[1, 2]), (K[0, 0], K[1, 1])
    if _matches_K(src, K) and ((isinstance(src, OpenCVModel) and n != "fisheye")
                               or (isinstance(src, KannalaBrandtModel) and n == "fisheye")):
        if n == "fisheye":
            m = KannalaBrandtModel(src.coeffs, centre=centre, scale=scale)
            exact = True
        else:
            full = np.zeros(14)
            full[: src.config["n"]] = src.coeffs
            exact = not np.any(full[n:])
            m = OpenCVModel(full[:n], centre=centre, scale=scale, n=n)
        if exact:
            e = _measure(calib, m, size, shared=shared) if hull is not None else None
            return OpenCVConversion(m, K.copy(), size, 0.0, 0.0, 0.0, True, size[0] * size[1],
                                    board_rms_px=0.0 if e else None, board_max_px=0.0 if e else None,
                                    board_pixels=e["board_pixels"] if e else 0, region=fit_region,
                                    faithful_fraction=e["faithful_fraction"] if e else 1.0)
    q_d = _pixel_grid(size, float(grid_step))
    if fit_region == "boards":
        from .evaluation.field import inside_polygon
        q_d = q_d[inside_polygon(q_d, hull)]
        if len(q_d) < 200:  # a small hull: a finer grid inside it
            q_d = _pixel_grid(size, max(1.0, float(grid_step) / 4))
            q_d = q_d[inside_polygon(q_d, hull)]
    q_p = calib.undistort(q_d)
    ok = np.all(np.isfinite(q_p), axis=1)
    n_coef = 4 if n == "fisheye" else n
    if ok.sum() < 2 * n_coef:
        raise EstimationError("the calibration's model cannot undistort enough of the image to fit an OpenCV model")
    q_d, q_p = q_d[ok], q_p[ok]
    if n != "fisheye" and n > 5:
        chosen, fit = _fit_rational(q_d, q_p, OpenCVModel(None, centre=centre, scale=scale, n=min(n, 12)), max_iter)
        if n == 14:
            chosen, fit = _fit_tilt(q_d, q_p, chosen, fit, max_iter)
    else:
        template = _template(n, centre, scale)
        chosen, res = fit_pairs(q_d, q_p, fit_closed_form(q_d, q_p, template), fix_centre=True, max_iter=max_iter)
        fit = dict(_lm_summary(res), start="linear")
    d = _pair_errors(chosen, q_d, q_p)
    fit.update(grid_step_px=float(grid_step), fit_points=int(len(q_d)), fit_rms_px=float(np.sqrt(np.mean(d * d))))
    return _measured(calib, OpenCVConversion(chosen, K.copy(), size, 0.0, 0.0, 0.0, False, 0, 0, fit,
                                             region=fit_region), shared, measure_step)


def _measured(calib, conv, shared, step=1):
    """``conv`` (a fitted, not exact, conversion) with its errors measured at every ``step``-th pixel."""
    e = _measure(calib, conv.model, conv.image_size, shared=shared, step=step)
    return OpenCVConversion(conv.model, conv.camera_matrix, conv.image_size, e["rms"], e["max"], e["max_ideal"], False,
                            e["pixels"], e["unsolved"], conv.fit, e["board_rms"], e["board_max"], e["board_pixels"],
                            conv.region, e["faithful_fraction"])


def _pair_errors(m, q_d, q_p):
    """(N,) px: ``|D_cv(q_p) - q_d|`` of OpenCV model ``m`` on the fitting pairs."""
    return np.hypot(*(m.forward(q_p) - q_d).T)


def _max_error(m, q_d, q_p):
    e = _pair_errors(m, q_d, q_p)
    return float(e.max()) if e.size and np.all(np.isfinite(e)) else np.inf


def _lm_summary(res) -> dict:
    """The fit record's LM part (:class:`lenscal.estimation.lm.LMResult`)."""
    return {"success": bool(res.success), "status": res.status, "iterations": int(res.nit), "message": res.message}


def _fit_rational(q_d, q_p, template, max_iter):
    """The 8 or 12-coefficient fit of :func:`convert_to_opencv` (its docstring says why the LM's
    rational terms are kept only when they lower the maximum error by 10 %): (model, fit dict)."""
    lin = fit_closed_form(q_d, q_p, template)
    # at zero coefficients the k4..k6 columns are minus the k1, k2, k3 ones: fold them in, which
    # gives the exact least-squares model with k4 = k5 = k6 = 0
    c = np.array(lin.coeffs)
    c[[0, 1, 4]] -= c[[5, 6, 7]]
    c[5:8] = 0.0
    lin = lin.with_coeffs(c)
    m, res = fit_pairs(q_d, q_p, lin, fix_centre=True, max_iter=max_iter, ridge_px=RIDGE_PX)
    errs = [_max_error(mm, q_d, q_p) for mm in (lin, m)]
    if errs[1] <= 0.9 * errs[0]:
        return m, dict(_lm_summary(res), start="linear (k4..k6 = 0), then LM", rational_kept=True,
                       max_px_without_rational=errs[0])
    return lin, {"success": True, "status": "linear", "iterations": 0, "start": "linear", "rational_kept": False,
                 "message": "linear least squares with k4 = k5 = k6 = 0 (exact optimum of that model)",
                 "max_px_with_rational": errs[1]}


def _fit_tilt(q_d, q_p, model12, fit12, max_iter):
    """The 14-coefficient (tilted) fit: LM from the 12-coefficient fit with tauX = tauY = 0, its
    rational terms k4..k6 held at zero where the 12's fit did not keep them (free, the LM trades
    the tilt against huge cancelling rational coefficients); the tilt is kept when it lowers the
    maximum error, else the 12-coefficient model is returned as 14 coefficients with zero tilt
    (:func:`best_conversion` then prefers the 12)."""
    start = OpenCVModel(np.r_[model12.coeffs, 0.0, 0.0], centre=model12.centre, scale=model12.scale, n=14)
    hold = () if fit12.get("rational_kept") else ("k4", "k5", "k6")
    m, res = fit_pairs(q_d, q_p, start, fix_centre=True, max_iter=max_iter, hold=hold, ridge_px=RIDGE_PX)
    errs = [_max_error(mm, q_d, q_p) for mm in (start, m)]
    fit = dict(_lm_summary(res), start=f"the 12-coefficient fit ({fit12['start']}) with zero tilt, then LM",
               rational_kept=bool(fit12.get("rational_kept")))
    if errs[1] < errs[0]:
        return m, dict(fit, tilt_kept=True, max_px_without_tilt=errs[0])
    return start, dict(fit, tilt_kept=False, max_px_with_tilt=errs[1])


EXPORT_CANDIDATES = {"opencv": (5, 8, 12, 14, "fisheye"), "ros": (5, 8, "fisheye")}
ROS_MODELS = {5: "plumb_bob", 8: "rational_polynomial", "fisheye": "equidistant"}


def best_conversion(calib: Calibration, fmt: str = "opencv", *, conversions=None):
    """The OpenCV model that carries ``calib`` best, among what the format ``fmt`` can carry
    (:data:`EXPORT_CANDIDATES`: OpenCV 5, 8 rational, 12 rational + thin prism, 14 + tilt, or
    ``cv2.fisheye``; ROS plumb_bob, rational_polynomial or equidistant).

    Every model is fitted twice, over the boards' hull and over the whole image (the two compared
    at every :data:`COMPARE_STEP`-th pixel, the better measured at every pixel). The fits that
    reproduce ``calib`` inside the hull to :data:`FAITHFUL_RMS_PX` RMS and :data:`FAITHFUL_MAX_PX`
    max are *faithful*; of those, the one that strays least over the whole image wins (fewest
    pixels it cannot undistort, then the lowest whole-image RMS: a fit to the boards alone can
    explode outside them, e.g. 5 coefficients on opencv-stereo-left: 4.97 px RMS over the image
    from the boards' fit, 0.080 px from 12 coefficients fitted over the image, both faithful in
    the hull); without a faithful one, the lowest RMS inside the hull (the whole image when the
    hull is unknown). A simpler model is kept while within 5 % of the chosen score.
    ``conversions``: {coefficients: OpenCVConversion} already computed (each model's better fit;
    others are computed and added). Returns ``(chosen, {coefficients: OpenCVConversion or the
    error message})``."""
    if fmt not in EXPORT_CANDIDATES:
        raise InputError(f"no OpenCV conversion for the {fmt!r} format")
    table = {} if conversions is None else conversions
    shared = _Shared(calib)
    todo = [n for n in EXPORT_CANDIDATES[fmt] if n not in table]
    with stage("exports: OpenCV models fitted", total=2 * len(todo), unit="fit") as bar, \
            np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # as convert_to_opencv
        for n in todo:
            fits, errors = [], []
            for region in ("auto", "image"):
                bar.set_postfix_str(f"{n} coefficients, {region}" if n != "fisheye" else f"fisheye, {region}",
                                    refresh=False)
                try:
                    fits.append(_convert(calib, n, 8.0, 200, region, shared, measure_step=COMPARE_STEP))
                except EstimationError as e:
                    errors.append(str(e))
                bar.update(1)
                if fits and fits[0].region == "image":  # no boards' hull: one fit is all there is
                    bar.update(1)
                    break
            if fits:  # the two fits compared on the subgrid, the better one measured at every pixel
                pick = _preferred(fits)
                table[n] = pick if pick.exact else _measured(calib, pick, shared)
            else:
                table[n] = errors[0]
    ok = [table[n] for n in EXPORT_CANDIDATES[fmt] if isinstance(table[n], OpenCVConversion)]
    if not ok:
        raise EstimationError(f"no OpenCV model could be fitted to this calibration ({table})")
    return _preferred(ok), table


def _preferred(candidates):
    """The rule of :func:`best_conversion` over ``candidates`` (simplest first)."""
    def inside(c):
        v = c.region_errors[0]
        return v if np.isfinite(v) else np.inf

    good = [c for c in candidates if c.faithful]
    if good:
        fewest = min(c.unsolved for c in good)
        good = [c for c in good if c.unsolved <= fewest + 0.01 * c.pixels]
        def whole(c):
            return c.rms_px if np.isfinite(c.rms_px) else np.inf
        best = min(whole(c) for c in good)
        return next(c for c in good if whole(c) <= 1.05 * best)
    best = min(inside(c) for c in candidates)
    return next(c for c in candidates if inside(c) <= 1.05 * best)


def _conversion_for(calib, coefficients, conversion, max_error_px, allowed=_N_OPENCV + ("fisheye",), fmt="opencv"):
    """The conversion to write: the given one, the one of ``coefficients``, or the best for
    ``fmt`` (:func:`best_conversion`); ``max_error_px`` bounds its error inside the boards' region
    (the whole image without poses)."""
    if conversion is None:
        conversion = (convert_to_opencv(calib, coefficients=coefficients) if coefficients is not None
                      else best_conversion(calib, fmt)[0])
    elif not isinstance(conversion, OpenCVConversion):
        raise InputError("`conversion` must be an OpenCVConversion from convert_to_opencv")
    elif coefficients is not None and _check_n(coefficients, allowed) != conversion.n:
        raise InputError(f"`conversion` has {conversion.n} coefficients but {coefficients} were asked for")
    if conversion.n not in allowed:
        raise InputError(f"this format takes {' or '.join(map(str, allowed))} distortion coefficients, "
                         f"the conversion has {conversion.n}")
    worst = conversion.region_errors[1]
    if max_error_px is not None and not worst <= float(max_error_px):
        raise EstimationError(f"the {conversion.label} model differs from the calibration by up to {worst:.3g} px "
                              f"(more than max_error_px={max_error_px}); use the lenscal model (json)")
    return conversion


# --------------------------------------------------------------------------- text helpers
def _num(x) -> str:
    """A float as text both YAML 1.1 (PyYAML) and OpenCV read back exactly (always with a dot)."""
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"cannot export the non-finite number {x}")
    s = repr(x)
    if "e" in s and "." not in s.split("e")[0]:
        a, b = s.split("e")
        s = f"{a}.0e{b}"
    return s


def _seq(values) -> str:
    return "[ " + ", ".join(_num(v) for v in np.ravel(values)) + " ]"


def export_warning(calib: Calibration, conv: OpenCVConversion) -> str | None:
    """One line for an export that does not reproduce ``calib`` faithfully
    (:attr:`OpenCVConversion.faithful`), naming what it cannot carry; None when it does."""
    if conv.faithful:
        return None
    where = "inside the boards' hull" if conv.board_rms_px is not None else "over the image"
    rms, mx = conv.region_errors
    line = (f"the {conv.label} model is off by {rms:.3g} px RMS, up to {mx:.3g} px, {where} (faithful: at most "
            f"{FAITHFUL_RMS_PX:g} px RMS and {FAITHFUL_MAX_PX:g} px max): use the lenscal model (json) where accuracy "
            f"matters{_exportable_hint(calib)}")
    if calib.distortion.name == "spline":
        line += ("; no OpenCV model carries lenscal's residual field (the spline on top of the parametric model); "
                 "for images, `lenscal undistort --save-maps maps.yml.gz` writes remap tables OpenCV reads that "
                 "carry the whole model")
    return line


def _exportable_hint(calib) -> str:
    """What ``export_warning`` suggests about hmldc's ``exportable``: the option, for a model chosen
    from the data without it; what it found, for one chosen with it; nothing for a forced model."""
    from .methods.common import chooses_model
    opts = getattr(calib, "options", None) or {}
    if getattr(calib, "method", "") != "hmldc" or not chooses_model(opts):
        return ""
    used = opts.get("exportable")
    if used is None:
        return ", or `lenscal calibrate --exportable opencv` (or `ros`), which chooses among the models the format carries"
    record = (getattr(calib, "diagnostics", None) or {}).get("model_selection", {}).get("exportable", {})
    if not record.get("found", True) or record.get("final", {}).get("faithful") is False:
        return (f"; it was chosen with `--exportable {used}` and no model the selection fitted is carried "
                f"faithfully (diagnostics.model_selection.exportable)")
    if used == "opencv":  # exported for ROS, whose models are among OpenCV's
        return "; it was chosen for the opencv format: `lenscal calibrate --exportable ros` chooses for ROS"
    return ""


def _header_comments(calib, conv):
    w, h = calib.image_size
    lines = [f"# lenscal calibration, method {calib.method or 'unknown'}, image {w}x{h} (pixel (0,0) = centre "
             "of the top-left pixel)",
             f"# distortion: lenscal '{calib.distortion.name}' model; exported as {conv.label} "
             f"{' '.join(conv.model.param_names)}" + (" (read it with cv2.fisheye)" if conv.kind == "fisheye" else ""),
             f"# conversion: {conv.describe()}"]
    if not conv.exact:
        lines.append("# conversion error measured at every pixel: |D_opencv(U_lenscal(q)) - q| (distorted px), inside "
                     "the boards' hull (board_*) and over the image; max_ideal = max |U_opencv(q) - U_lenscal(q)|")
        warning = export_warning(calib, conv)
        if warning:
            lines.append(f"# WARNING: {warning}")
    if conv.unsolved:
        lines.append(f"# {conv.unsolved} pixels could not be compared (beyond a model's field of view, or not "
                     "invertible there)")
    return lines


def _error_block(conv, indent):
    p = " " * indent
    e = conv.error_dict()

    def num(v):
        return _num(v) if v is not None and math.isfinite(v) else ".nan"
    return ["conversion_error_px:", f"{p}rms: {num(e['rms'])}", f"{p}max: {num(e['max'])}",
            f"{p}max_ideal: {num(e['max_ideal'])}", f"{p}board_rms: {num(e['board_rms'])}",
            f"{p}board_max: {num(e['board_max'])}", f"{p}exact: {int(e['exact'])}",
            f"{p}pixels: {e['pixels']}", f"{p}unsolved: {e['unsolved']}", f"{p}fitted_over: {e['fitted_over']}",
            f"{p}faithful_fraction: {num(e['faithful_fraction'])}"]


# --------------------------------------------------------------------------- formats
def export_opencv(calib: Calibration, *, coefficients=None, conversion=None, max_error_px=None) -> str:
    """OpenCV FileStorage YAML (readable by ``cv2.FileStorage``): ``image_width``, ``image_height``,
    ``camera_matrix``, ``distortion_model`` ("opencv": ``cv2.calibrateCamera``'s model, or
    "fisheye": ``cv2.fisheye``'s), ``distortion_coefficients`` and ``conversion_error_px``.

    ``coefficients`` 4/5/8/12/14/"fisheye" (see :func:`convert_to_opencv`), a precomputed
    ``conversion``, or neither: the model that reproduces the calibration best inside the boards'
    region (:func:`best_conversion`). ``max_error_px``: raise EstimationError if the conversion is
    worse than this inside the boards' region.
    """
    conv = _conversion_for(calib, coefficients, conversion, max_error_px, fmt="opencv")
    K = conv.camera_matrix
    w, h = calib.image_size
    lines = ["%YAML:1.0", "---"] + _header_comments(calib, conv) + [
        f"image_width: {int(w)}", f"image_height: {int(h)}",
        "camera_matrix: !!opencv-matrix", "   rows: 3", "   cols: 3", "   dt: d", f"   data: {_seq(K)}",
        f"distortion_model: {conv.kind}",
        "distortion_coefficients: !!opencv-matrix", "   rows: 1", f"   cols: {len(conv.coefficients)}", "   dt: d",
        f"   data: {_seq(conv.coefficients)}",
        f"distortion_names: \"{' '.join(conv.model.param_names)}\""]
    lines += _error_block(conv, 3)
    lines.append(f"lenscal_method: {json.dumps(calib.method or '')}")
    return "\n".join(lines) + "\n"


_ROS_NAME = re.compile(r"^[A-Za-z0-9_]+$")


def export_ros(calib: Calibration, *, camera_name="camera", coefficients=None, projection=None, conversion=None,
               max_error_px=None) -> str:
    """ROS ``camera_info`` YAML (camera_calibration_parsers layout).

    ``distortion_model`` is "plumb_bob" (5 coefficients), "rational_polynomial" (8) or
    "equidistant" (``cv2.fisheye``'s 4): ``coefficients`` 5, 8 or "fisheye" forces one, else the
    one that reproduces the calibration best inside the boards' region (:func:`best_conversion`).
    ``rectification_matrix`` is the identity; ``projection_matrix`` is ``[P | 0]`` with
    ``P = projection`` (3x3, e.g. ``undistort_maps(...).camera_matrix``) or K. The conversion error
    is written as ``conversion_error_px`` (ROS parsers ignore unknown keys) and as comments.
    """
    if not isinstance(camera_name, str) or not _ROS_NAME.match(camera_name):
        raise InputError(f"`camera_name` must be letters, digits and underscores, got {camera_name!r}")
    if coefficients is not None:
        coefficients = _check_n(coefficients, (5, 8, "fisheye"))
    conv = _conversion_for(calib, coefficients, conversion, max_error_px, allowed=(4, 5, 8, "fisheye"), fmt="ros")
    if conv.n == 4:  # plumb_bob has 5: k3 = 0 is exact
        conv = replace(conv, model=OpenCVModel(np.append(conv.coefficients, 0.0), centre=conv.model.centre,
                                              scale=conv.model.scale, n=5))
    K = conv.camera_matrix
    if projection is None:
        P3 = K
    else:
        try:
            P3 = np.array(projection, dtype=float)
        except (TypeError, ValueError):
            raise InputError("`projection` must be a 3x3 camera matrix") from None
        if P3.shape != (3, 3) or not np.all(np.isfinite(P3)):
            raise InputError(f"`projection` must be a finite 3x3 camera matrix, got shape {P3.shape}")
    P = np.hstack([P3, np.zeros((3, 1))])
    w, h = calib.image_size
    lines = _header_comments(calib, conv) + [
        f"image_width: {int(w)}", f"image_height: {int(h)}", f"camera_name: {camera_name}",
        "camera_matrix:", "  rows: 3", "  cols: 3", f"  data: {_seq(K)}",
        f"distortion_model: {ROS_MODELS[conv.n]}",
        "distortion_coefficients:", "  rows: 1", f"  cols: {len(conv.coefficients)}",
        f"  data: {_seq(conv.coefficients)}",
        "rectification_matrix:", "  rows: 3", "  cols: 3", f"  data: {_seq(np.eye(3))}",
        "projection_matrix:", "  rows: 3", "  cols: 4", f"  data: {_seq(P)}"] + _error_block(conv, 2)
    return "\n".join(lines) + "\n"


def export_json(calib: Calibration) -> str:
    """The ``lenscal.model/1`` JSON text of ``calib`` (``calib.to_dict()``), exact."""
    if not isinstance(calib, Calibration):
        raise InputError("`calib` must be a lenscal.Calibration")
    return dumps(calib.to_dict())


def write_export(calib: Calibration, fmt: str, path, **options) -> OpenCVConversion | None:
    """Export ``calib`` as ``fmt`` ("opencv", "ros" or "json") to ``path``, atomically (temporary
    file, then rename: a failure leaves no file and an existing one untouched). ``options`` go to
    the format's exporter; without ``coefficients`` or ``conversion`` the OpenCV/ROS model is the
    one that reproduces the calibration best inside the boards' region (:func:`best_conversion`).
    Returns the OpenCV conversion written (None for json) so callers can report it.
    """
    if fmt not in EXPORT_FORMATS:
        raise InputError(f"unknown export format {fmt!r}; known: {', '.join(EXPORT_FORMATS)}")
    if fmt == "json":
        if options:
            raise InputError(f"the json export takes no options, got {', '.join(sorted(options))}")
        write_atomic(path, export_json(calib))
        return None
    allowed = {"opencv": ("coefficients", "conversion", "max_error_px"),
               "ros": ("camera_name", "coefficients", "projection", "conversion", "max_error_px")}[fmt]
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise InputError(f"unknown option(s) {', '.join(bad)} for the {fmt} export; known: {', '.join(allowed)}")
    conv = options.pop("conversion", None)
    coefficients = options.get("coefficients")
    if conv is None:
        if coefficients is not None:
            conv = convert_to_opencv(calib, coefficients=_check_n(coefficients, _N_OPENCV + ("fisheye",)))
        else:
            conv = best_conversion(calib, fmt)[0]
    text = (export_opencv if fmt == "opencv" else export_ros)(calib, conversion=conv, **options)
    write_atomic(path, text)
    return conv
