"""Export a calibration: lenscal model JSON, OpenCV FileStorage YAML, ROS camera_info YAML.

The paper's polynomial model is not OpenCV's: it is closed form in the other direction
(distorted -> ideal) and has its own distortion centre, while OpenCV's Brown-Conrady model maps
ideal -> distorted about the principal point. Exporting to OpenCV or ROS therefore *fits* the
closest OpenCV model (``k1 k2 p1 p2 k3`` by default, or the 8 rational coefficients), with the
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
from dataclasses import dataclass, field

import cv2
import numpy as np

from ._io import dumps, write_atomic
from .calibration import Calibration
from .models import OpenCVModel
from .errors import EstimationError, InputError
from .methods.fit import fit_closed_form, fit_pairs

__all__ = ["OpenCVConversion", "convert_to_opencv", "export_opencv", "export_ros", "export_json",
           "write_export", "EXPORT_FORMATS"]

EXPORT_FORMATS = ("opencv", "ros", "json")
_N_OPENCV = (4, 5, 8, 12)
_WARN_PX = 0.1  # a conversion worse than this gets a WARNING line in the exported file


@dataclass(frozen=True, eq=False)
class OpenCVConversion:
    """The OpenCV model closest to a calibration's distortion, with the conversion error.

    ``model``: an :class:`~lenscal.models.base.OpenCVModel` about ``(cx, cy)`` with scale
    ``(fx, fy)`` of ``camera_matrix``; ``rms_px``/``max_px``: ``|D_cv(U(q)) - q|`` over every pixel
    ``q`` of the captured image (distorted pixels); ``max_ideal_px``: ``max |U_cv(q) - U(q)|``
    (ideal pixels); ``exact``: no fit was needed; ``pixels``: pixels measured; ``unsolved``: pixels
    left out because a model could not be inverted there; ``fit``: the LM outcome (empty if exact).
    """

    model: OpenCVModel
    camera_matrix: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    max_px: float
    max_ideal_px: float
    exact: bool
    pixels: int
    unsolved: int = 0
    fit: dict = field(default_factory=dict)

    @property
    def coefficients(self) -> np.ndarray:
        """Distortion coefficients in the order cv2 functions take them."""
        return self.model.opencv_vector()

    @property
    def n(self) -> int:
        return self.model.config["n"]

    def error_dict(self) -> dict:
        return {"rms": self.rms_px, "max": self.max_px, "max_ideal": self.max_ideal_px, "exact": self.exact,
                "pixels": self.pixels, "unsolved": self.unsolved}

    def describe(self) -> str:
        if self.exact:
            return "exact: the calibration's model is this OpenCV model"
        return (f"OpenCV {self.n}-coefficient fit over the whole {self.image_size[0]}x{self.image_size[1]} image: "
                f"distorted-image error rms {self.rms_px:.3g} px, max {self.max_px:.3g} px "
                f"(ideal-image max {self.max_ideal_px:.3g} px)")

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
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) not in allowed:
        raise InputError(f"`{what}` must be one of {', '.join(map(str, allowed))}, got {n!r}")
    return int(n)


def _matches_K(model, K):
    """An OpenCVModel whose centre/scale are K's principal point/focal lengths (to 1e-12 relative)."""
    ref = np.array([K[0, 2], K[1, 2], K[0, 0], K[1, 1]])
    got = np.concatenate([model.centre, model.scale])
    return bool(np.allclose(got, ref, rtol=1e-12, atol=1e-9)) and abs(K[0, 1]) <= 1e-12 * K[0, 0]


def _pixel_grid(size, step=1.0):
    w, h = size
    xs = np.linspace(0.0, w - 1.0, max(2, int(math.ceil((w - 1) / step)) + 1))
    ys = np.linspace(0.0, h - 1.0, max(2, int(math.ceil((h - 1) / step)) + 1))
    u, v = np.meshgrid(xs, ys)
    return np.column_stack([u.ravel(), v.ravel()])


def _measure(calib, m, size, tol=1e-6, ideal=None):
    """Conversion errors of OpenCV model ``m`` against ``calib`` at every pixel ``q`` of the image.

    Distorted image: ``|D_cv(U(q)) - q|`` (both closed form). Ideal image: ``|U_cv(q) - U(q)|``
    with ``U_cv`` from ``cv2.undistortPoints`` iterated to convergence (the very function users
    will call), each result checked against ``D_cv``; points whose residual exceeds ``tol`` px are
    re-solved by the shared damped Newton solver, which reports non-convergence.
    """
    q = _pixel_grid(size)
    ideal = calib.undistort(q) if ideal is None else ideal
    ok = np.all(np.isfinite(ideal), axis=1)
    q, ideal = q[ok], ideal[ok]
    if not len(q):
        raise EstimationError("the calibration's model cannot undistort any pixel of the image")
    r = m.forward(ideal) - q
    d = np.hypot(r[:, 0], r[:, 1])
    Kc = np.array([[m.scale[0], 0, m.centre[0]], [0, m.scale[1], m.centre[1]], [0, 0, 1.0]])
    x = cv2.undistortPoints(q.reshape(-1, 1, 2), Kc, m.opencv_vector(), P=Kc,
                            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 0.1 * tol)
                            ).reshape(-1, 2)
    r1 = m.forward(np.where(np.isfinite(x), x, ideal)) - q
    redo = ~(np.hypot(r1[:, 0], r1[:, 1]) <= tol)
    conv = np.ones(len(q), bool)
    if redo.any():
        inv = m.inverse_info(q[redo], q0=ideal[redo])
        x[redo] = inv.q
        conv[redo] = inv.converged
    di = np.hypot(*(x[conv] - ideal[conv]).T)
    unsolved = int((~ok).sum() + (~conv).sum())
    max_ideal = float(di.max()) if di.size else float("nan")
    return float(np.sqrt(np.mean(d * d))), float(d.max()), max_ideal, int(ok.size), unsolved


def convert_to_opencv(calib: Calibration, *, coefficients=None, grid_step=8.0, max_iter=200) -> OpenCVConversion:
    """The OpenCV model closest to ``calib.distortion``, with K kept, and its conversion error.

    ``coefficients``: 4, 5 (k1 k2 p1 p2 k3, the default), 8 (+ k4 k5 k6, rational) or 12 (+ thin
    prism s1..s4); None = the model's own count when it already is an OpenCV model, else 5.
    ``grid_step``: spacing (px) of the fitting grid over the image (borders included). The error is
    always measured at every pixel. An OpenCV model about K's centre with K's focal lengths
    converts exactly.

    Without the rational terms k4..k6 the OpenCV model is linear in its coefficients, so the
    closed form (eq. 15 applied to OpenCV's direction) is already the least-squares optimum; LM
    (:func:`lenscal.methods.fit.fit_pairs`, centre fixed) confirms it. With them the problem is nearly
    degenerate (the denominator duplicates the numerator's terms): LM buys a slightly lower RMS
    with huge, cancelling coefficients and sometimes a *larger* worst case or a pole inside the
    image. So the rational fit is kept only if it lowers the every-pixel maximum error by at least
    10% over the best model with k4 = k5 = k6 = 0; otherwise those stay zero.
    """
    K = _camera_matrix(calib)
    size = tuple(int(v) for v in calib.image_size)
    src = calib.distortion
    if coefficients is None:
        n = src.config["n"] if isinstance(src, OpenCVModel) else 5
    else:
        n = _check_n(coefficients)
    if not (isinstance(grid_step, (int, float)) and not isinstance(grid_step, bool) and grid_step > 0):
        raise InputError(f"`grid_step` must be a positive number of pixels, got {grid_step!r}")
    centre, scale = (K[0, 2], K[1, 2]), (K[0, 0], K[1, 1])
    if isinstance(src, OpenCVModel) and _matches_K(src, K):
        full = np.zeros(12)
        full[: src.config["n"]] = src.coeffs
        if not np.any(full[n:]):
            m = OpenCVModel(full[:n], centre=centre, scale=scale, n=n)
            return OpenCVConversion(m, K.copy(), size, 0.0, 0.0, 0.0, True, size[0] * size[1])
    q_d = _pixel_grid(size, float(grid_step))
    q_p = calib.undistort(q_d)
    ok = np.all(np.isfinite(q_p), axis=1)
    if ok.sum() < 2 * n:
        raise EstimationError("the calibration's model cannot undistort enough of the image to fit an OpenCV model")
    q_d, q_p = q_d[ok], q_p[ok]
    template = OpenCVModel(None, centre=centre, scale=scale, n=n)
    lin = fit_closed_form(q_d, q_p, template)
    ideal = None
    if n > 5:
        # at zero coefficients the k4..k6 columns are minus the k1, k2, k3 ones: fold them in, which
        # gives the exact least-squares model with k4 = k5 = k6 = 0
        c = np.array(lin.coeffs)
        c[[0, 1, 4]] -= c[[5, 6, 7]]
        c[5:8] = 0.0
        lin = lin.with_coeffs(c)
        fit_lin = {"success": True, "status": "linear", "iterations": 0,
                   "message": "linear least squares with k4 = k5 = k6 = 0 (exact optimum of that model)"}
        m, res = fit_pairs(q_d, q_p, lin, fix_centre=True, max_iter=max_iter)
        fit_lm = {"success": bool(res.success), "status": res.status, "iterations": int(res.nit),
                  "message": res.message}
        q_all = _pixel_grid(size)
        ideal = calib.undistort(q_all)
        good = np.all(np.isfinite(ideal), axis=1)
        errs = []
        for mm in (lin, m):
            e = np.hypot(*(mm.forward(ideal[good]) - q_all[good]).T)
            errs.append(float(e.max()) if e.size and np.all(np.isfinite(e)) else np.inf)
        if errs[1] <= 0.9 * errs[0]:
            fit, chosen = dict(fit_lm, start="linear (k4..k6 = 0), then LM", rational_kept=True,
                               max_px_without_rational=errs[0]), m
        else:
            fit, chosen = dict(fit_lin, start="linear", rational_kept=False, max_px_with_rational=errs[1]), lin
    else:
        chosen, res = fit_pairs(q_d, q_p, lin, fix_centre=True, max_iter=max_iter)
        fit = {"success": bool(res.success), "status": res.status, "iterations": int(res.nit),
               "message": res.message, "start": "linear"}
    d = np.hypot(*(chosen.forward(q_p) - q_d).T)
    fit.update(grid_step_px=float(grid_step), fit_points=int(len(q_d)), fit_rms_px=float(np.sqrt(np.mean(d * d))))
    rms, mx, mxi, pixels, unsolved = _measure(calib, chosen, size, ideal=ideal)
    return OpenCVConversion(chosen, K.copy(), size, rms, mx, mxi, False, pixels, unsolved, fit)


def _conversion_for(calib, coefficients, conversion, max_error_px, allowed=_N_OPENCV):
    if conversion is None:
        conversion = convert_to_opencv(calib, coefficients=coefficients)
    elif not isinstance(conversion, OpenCVConversion):
        raise InputError("`conversion` must be an OpenCVConversion from convert_to_opencv")
    elif coefficients is not None and _check_n(coefficients) != conversion.n:
        raise InputError(f"`conversion` has {conversion.n} coefficients but {coefficients} were asked for")
    if conversion.n not in allowed:
        raise InputError(f"this format takes {' or '.join(map(str, allowed))} distortion coefficients, "
                         f"the conversion has {conversion.n}")
    if max_error_px is not None and not conversion.max_px <= float(max_error_px):
        raise EstimationError(f"the OpenCV model differs from the calibration by up to {conversion.max_px:.3g} px "
                              f"(more than max_error_px={max_error_px}); try coefficients=12 (thin prism, OpenCV "
                              f"format only) or use the lenscal model (json)")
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


def _header_comments(calib, conv):
    w, h = calib.image_size
    lines = [f"# lenscal calibration, method {calib.method or 'unknown'}, image {w}x{h} (pixel (0,0) = centre "
             "of the top-left pixel)",
             f"# distortion: lenscal '{calib.distortion.name}' model; exported as OpenCV "
             f"{' '.join(conv.model.param_names)}",
             f"# conversion: {conv.describe()}"]
    if not conv.exact:
        lines.append("# conversion error measured at every pixel: |D_opencv(U_lenscal(q)) - q| (distorted px); "
                     "max_ideal = max |U_opencv(q) - U_lenscal(q)| (ideal px)")
        if conv.max_px > _WARN_PX:
            lines.append(f"# WARNING: this OpenCV model is off by up to {conv.max_px:.3g} px; "
                         "use the lenscal model (json) where accuracy matters")
    if conv.unsolved:
        lines.append(f"# {conv.unsolved} pixels could not be compared (a model is not invertible there)")
    return lines


def _error_block(conv, indent):
    p = " " * indent
    e = conv.error_dict()
    mi = e["max_ideal"]
    return ["conversion_error_px:", f"{p}rms: {_num(e['rms'])}", f"{p}max: {_num(e['max'])}",
            f"{p}max_ideal: {_num(mi) if math.isfinite(mi) else '.nan'}", f"{p}exact: {int(e['exact'])}",
            f"{p}pixels: {e['pixels']}"]


# --------------------------------------------------------------------------- formats
def export_opencv(calib: Calibration, *, coefficients=None, conversion=None, max_error_px=None) -> str:
    """OpenCV FileStorage YAML (readable by ``cv2.FileStorage``): ``image_width``, ``image_height``,
    ``camera_matrix``, ``distortion_coefficients`` and ``conversion_error_px`` {rms, max, max_ideal}.

    ``coefficients`` 4/5/8/12 (see :func:`convert_to_opencv`), or a precomputed ``conversion``.
    ``max_error_px``: raise EstimationError if the conversion is worse than this.
    """
    conv = _conversion_for(calib, coefficients, conversion, max_error_px)
    K = conv.camera_matrix
    w, h = calib.image_size
    lines = ["%YAML:1.0", "---"] + _header_comments(calib, conv) + [
        f"image_width: {int(w)}", f"image_height: {int(h)}",
        "camera_matrix: !!opencv-matrix", "   rows: 3", "   cols: 3", "   dt: d", f"   data: {_seq(K)}",
        "distortion_coefficients: !!opencv-matrix", "   rows: 1", f"   cols: {conv.n}", "   dt: d",
        f"   data: {_seq(conv.coefficients)}",
        f"distortion_names: \"{' '.join(conv.model.param_names)}\""]
    lines += _error_block(conv, 3)
    lines.append(f"lenscal_method: {json.dumps(calib.method or '')}")
    return "\n".join(lines) + "\n"


_ROS_NAME = re.compile(r"^[A-Za-z0-9_]+$")


def export_ros(calib: Calibration, *, camera_name="camera", coefficients=None, projection=None, conversion=None,
               max_error_px=None) -> str:
    """ROS ``camera_info`` YAML (camera_calibration_parsers layout).

    ``distortion_model`` is "plumb_bob" (5 coefficients, the default) or "rational_polynomial"
    (``coefficients=8``); ``rectification_matrix`` is the identity; ``projection_matrix`` is
    ``[P | 0]`` with ``P = projection`` (3x3, e.g. ``undistort_maps(...).camera_matrix``) or K.
    The conversion error is written as ``conversion_error_px`` (ROS parsers ignore unknown keys)
    and as comments.
    """
    if not isinstance(camera_name, str) or not _ROS_NAME.match(camera_name):
        raise InputError(f"`camera_name` must be letters, digits and underscores, got {camera_name!r}")
    if coefficients is not None:
        coefficients = _check_n(coefficients, (5, 8))
    elif conversion is None:
        coefficients = _ros_n(calib, None)
    conv = _conversion_for(calib, coefficients, conversion, max_error_px, allowed=(4, 5, 8))
    if conv.n == 4:  # plumb_bob has 5: k3 = 0 is exact
        conv = OpenCVConversion(OpenCVModel(np.append(conv.coefficients, 0.0), centre=conv.model.centre,
                                            scale=conv.model.scale, n=5), conv.camera_matrix, conv.image_size,
                                conv.rms_px, conv.max_px, conv.max_ideal_px, conv.exact, conv.pixels,
                                conv.unsolved, conv.fit)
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
    model = "plumb_bob" if conv.n == 5 else "rational_polynomial"
    lines = _header_comments(calib, conv) + [
        f"image_width: {int(w)}", f"image_height: {int(h)}", f"camera_name: {camera_name}",
        "camera_matrix:", "  rows: 3", "  cols: 3", f"  data: {_seq(K)}",
        f"distortion_model: {model}",
        "distortion_coefficients:", "  rows: 1", f"  cols: {conv.n}", f"  data: {_seq(conv.coefficients)}",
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
    the format's exporter. Returns the OpenCV conversion (None for json) so callers can report it.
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
    if conv is None:
        conv = convert_to_opencv(calib, coefficients=options.get("coefficients") if fmt == "opencv"
                                 else _ros_n(calib, options.get("coefficients")))
    text = (export_opencv if fmt == "opencv" else export_ros)(calib, conversion=conv, **options)
    write_atomic(path, text)
    return conv


def _ros_n(calib, coefficients):
    if coefficients is not None:
        return _check_n(coefficients, (5, 8))
    src = calib.distortion if isinstance(calib, Calibration) else None
    return 8 if isinstance(src, OpenCVModel) and src.config["n"] > 5 else 5
