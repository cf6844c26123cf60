"""``fccm``, the paper's baseline FCCM: Zhang's calibration with the distortion estimated jointly
with K and the poses (OpenCV's ``calibrateCamera``), k1 k2 p1 p2 by default as in the paper; the
result is an :class:`~lenscal.models.OpenCVModel`.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from .._checks import check_flag, check_int
from ..calibration import Calibration
from ..errors import EstimationError, InputError
from ..estimation.pinhole import project
from ..models import OpenCVModel
from ..observations import Observations
from .validate import method_entry

__all__ = ["fccm", "FCCM_VARIANTS"]


# --------------------------------------------------------------------------- FCCM
FCCM_VARIANTS = {
    # name: (number of OpenCV coefficients kept, calibrateCamera flags)
    "k1k2p1p2": (4, cv2.CALIB_FIX_K3),
    "k3": (5, 0),
    "rational": (8, cv2.CALIB_RATIONAL_MODEL),
    "thin_prism": (12, cv2.CALIB_THIN_PRISM_MODEL),
    "rational_thin_prism": (12, cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL),
    "tilted": (14, cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL),
}


@method_entry
def fccm(obs: Observations, *, variant="k1k2p1p2", fix_principal_point=False, fix_aspect_ratio=False,
         max_iter=500, eps=1e-14) -> Calibration:
    """Full camera calibration method (FCCM): Zhang's closed form then one LM over K, the poses and
    the distortion together (OpenCV ``calibrateCameraExtended``), the distortion centre being the
    principal point.

    Options:

    - ``variant``: which OpenCV coefficients are estimated —
      ``"k1k2p1p2"`` (default, the paper's second-order radial + tangential, ``CALIB_FIX_K3``, n=4),
      ``"k3"`` (+k3, n=5), ``"rational"`` (k1..k6 p1 p2, n=8),
      ``"thin_prism"`` (k1 k2 p1 p2 k3 + s1..s4, k4..k6 held at 0, n=12),
      ``"rational_thin_prism"`` (all 12), ``"tilted"`` (all 14: + the sensor's tilt tauX tauY).
    - ``fix_principal_point``, ``fix_aspect_ratio``: OpenCV's flags of the same names.
    - ``max_iter`` / ``eps``: LM termination (OpenCV's default of 30 iterations is raised; ``eps``
      is OpenCV's relative parameter-change threshold).

    Returns a Calibration whose ``distortion`` is an :class:`OpenCVModel` (centre = (cx, cy),
    scale = (fx, fy)), ``camera_matrix`` K (zero skew), the training ``poses`` and diagnostics:
    ``rms_px`` (OpenCV's RMS reprojection error), ``view_rms_px`` (OpenCV's per-view errors),
    ``rms_px_lenscal`` (the same RMS recomputed with lenscal's model, a consistency check),
    standard deviations of the intrinsics. Undistortion goes through the model's converged Newton
    inverse (:meth:`DistortionModel.undistort`), never OpenCV's fixed 5 iterations.
    Note: OpenCV's calibration stores points in float32 internally (~1e-5 px quantisation).
    """
    t0 = time.perf_counter()
    if variant not in FCCM_VARIANTS:
        raise InputError(f"option `variant` must be one of {', '.join(FCCM_VARIANTS)}, got {variant!r}")
    fix_principal_point = check_flag(fix_principal_point, "option `fix_principal_point`")
    fix_aspect_ratio = check_flag(fix_aspect_ratio, "option `fix_aspect_ratio`")
    max_iter = check_int(max_iter, "option `max_iter`", 1)
    try:
        eps = float(eps)
    except (TypeError, ValueError):
        raise InputError(f"option `eps` must be a non-negative number, got {eps!r}") from None
    if not (np.isfinite(eps) and eps >= 0):
        raise InputError(f"option `eps` must be a non-negative number, got {eps!r}")
    options = dict(variant=variant, fix_principal_point=fix_principal_point, fix_aspect_ratio=fix_aspect_ratio,
                   max_iter=max_iter, eps=eps)
    n, flags = FCCM_VARIANTS[variant]
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    p3 = obs.board.object_points()
    obj, img, masks = [], [], []
    for v in obs.views:
        ok = v.valid
        masks.append(ok)
        obj.append(np.ascontiguousarray(p3[ok], np.float64))
        img.append(np.ascontiguousarray(v.corners[ok], np.float64))
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, max_iter, eps)
    K0 = None
    if fix_aspect_ratio or fix_principal_point:  # these flags read the initial K
        w, h = obs.image_size
        f0 = float(max(w, h))
        K0 = np.array([[f0, 0, (w - 1) / 2.0], [0, f0, (h - 1) / 2.0], [0, 0, 1.0]])
    try:
        out = cv2.calibrateCameraExtended(obj, img, tuple(int(s) for s in obs.image_size), K0, None,
                                          flags=flags, criteria=crit)
    except cv2.error as e:
        raise EstimationError(f"fccm: OpenCV calibration failed: {str(e).strip().splitlines()[-1]}") from None
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = out
    K = np.asarray(K, float)
    dist = np.asarray(dist, float).ravel()
    coeffs = np.zeros(n)
    coeffs[: min(n, dist.size)] = dist[:n]
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(coeffs))):
        raise EstimationError("fccm: OpenCV calibration returned non-finite parameters")
    model = OpenCVModel(coeffs, centre=(K[0, 2], K[1, 2]), scale=(K[0, 0], K[1, 1]), n=n)
    poses, sq, view_rms_ours = {}, [], {}
    for j, v in enumerate(obs.views):
        rv, tv = np.ravel(rvecs[j]), np.ravel(tvecs[j])
        poses[v.name] = {"rvec": rv.tolist(), "tvec": tv.tolist()}
        qd = model.distort(project(p3[masks[j]], K, rv, tv))
        d2 = np.sum((qd - v.corners[masks[j]]) ** 2, 1)
        sq.append(d2)
        view_rms_ours[v.name] = float(np.sqrt(d2.mean()))
    std_in = np.asarray(std_in, float).ravel()
    std_names = ["fx", "fy", "cx", "cy"] + list(OpenCVModel._NAMES[:min(14, max(0, std_in.size - 4))])
    diag = {"rms_px": float(rms),
            "view_rms_px": {v.name: float(np.ravel(per_view)[j]) for j, v in enumerate(obs.views)},
            "rms_px_lenscal": float(np.sqrt(np.concatenate(sq).mean())),
            "view_rms_px_lenscal": view_rms_ours,
            "std": {k: float(s) for k, s in zip(std_names, std_in) if k in ("fx", "fy", "cx", "cy")
                    or k in model.param_names},
            "opencv_flags": int(flags), "criteria": {"max_iter": max_iter, "eps": eps},
            "seconds": time.perf_counter() - t0}
    return Calibration(distortion=model, image_size=obs.image_size, camera_matrix=K, board=obs.board,
                       method="fccm", options=options, diagnostics=diag, poses=poses)
