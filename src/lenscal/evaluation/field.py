"""The residual distortion field against a known truth (simulation): what is left of the distortion
after removing the best homography between the estimated and the true ideal image (any homography
of an ideal image is equally pinhole), over the whole image and over the training boards' hull."""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from ..estimation.pinhole import apply_homography, project
from ..models import DistortionModel
from ..observations import Observations
from ..uncertainty import convex_hull, hull_pixels, image_grid, inside_polygon
from .truth import as_truth, check_calibration, check_compatible, size_label

__all__ = ["image_grid", "field_error", "field_errors", "training_region", "inside_polygon", "best_homography",
           "training_corners_from_poses"]


def best_homography(src, dst):
    """Least-squares homography src -> dst in the geometric (pixel) sense: DLT then Gauss-Newton."""
    H, _ = cv2.findHomography(src, dst, 0)
    return H


def field_error(estimated: DistortionModel, truth: DistortionModel, image_size, *, points=None,
                nx=33, ny=25) -> dict:
    """Residual distortion of ``estimated`` against ``truth``, in ideal pixels of the truth.

    Over a grid of distorted pixels (``nx`` x ``ny`` across the whole image, or ``points``), both
    models undistort; the best homography A mapping the estimated ideal points onto the true ones
    is removed (any homography of an ideal image is equally pinhole), and what is left,
    ``A(U_est(q)) - U_true(q)``, is the residual field. Returns ``rms``, ``max`` (px), the
    homography ``A`` and the per-point ``residual`` (N, 2). Points where either model fails are
    counted in ``failed`` and left out.
    """
    q = image_grid(image_size, nx, ny) if points is None else np.asarray(points, float)
    qe = estimated.undistort(q)
    qt = truth.undistort(q)
    ok = np.all(np.isfinite(qe), 1) & np.all(np.isfinite(qt), 1)
    A = best_homography(qe[ok], qt[ok])
    res = np.full_like(q, np.nan)
    res[ok] = apply_homography(A, qe[ok]) - qt[ok]
    d = np.hypot(res[ok, 0], res[ok, 1])
    return {"rms": float(np.sqrt(np.mean(d ** 2))), "max": float(d.max()), "A": A, "residual": res,
            "failed": int((~ok).sum())}


def training_region(train) -> np.ndarray:
    """Convex hull (M, 2) of every detected corner of the training observations ``train``
    (distorted pixels), counter-clockwise. ``train`` is an :class:`Observations` or an (N, 2) array."""
    pts = np.concatenate([v.corners for v in train.views]) if isinstance(train, Observations) \
        else np.asarray(train, float).reshape(-1, 2)
    n = int(np.all(np.isfinite(pts), 1).sum())
    if n < 3:
        raise InputError(f"the training region needs at least 3 corners, got {n}")
    hull = convex_hull(pts)
    if hull is None:
        raise InputError("the training corners are collinear; they cover no region")
    return hull


def training_corners_from_poses(calib):
    """The training boards' corners (distorted px) re-created from the calibration's own poses."""
    if calib.camera_matrix is None or not calib.poses or calib.board is None:
        return None
    p3 = calib.board.object_points()
    pts = []
    for pose in calib.poses.values():
        try:
            rv, tv = np.asarray(pose["rvec"], float), np.asarray(pose["tvec"], float)
        except (KeyError, TypeError, ValueError):
            continue
        if rv.size == 3 and tv.size == 3 and np.all(np.isfinite(rv)) and np.all(np.isfinite(tv)):
            pts.append(calib.distort(project(p3, calib.camera_matrix, rv, tv)))
    if not pts:
        return None
    pts = np.concatenate(pts)
    return pts[np.all(np.isfinite(pts), 1)]


def field_errors(calib, truth, *, train=None, nx=33, ny=25, region_nx=65, region_ny=49) -> dict:
    """Residual distortion field of ``calib`` against the true distortion (see :func:`field_error`),
    in ideal pixels of the truth, over

    - ``image``: the whole image (``nx`` x ``ny`` grid);
    - ``train_region``: the pixels of a ``region_nx`` x ``region_ny`` grid inside the convex hull of
      the training corners (``train`` observations; if None, the training boards re-projected
      through the calibration's own poses, K and distortion; None when neither is available). The
      homography A is fitted over the region's points only, so this is the error where the
      calibration had data.

    Each entry: ``rms_px``, ``max_px``, ``points`` used and ``failed`` (pixels where a model's
    iterative direction did not converge).
    """
    cal = check_calibration(calib)
    t = as_truth(truth)
    if tuple(t["image_size"]) != tuple(cal.image_size):
        raise InputError(f"the truth is for {size_label(t['image_size'])} images but the model is for "
                         f"{size_label(cal.image_size)}")
    out = {}
    fe = field_error(cal.distortion, t["distortion"], cal.image_size, nx=nx, ny=ny)
    out["image"] = {"rms_px": fe["rms"], "max_px": fe["max"], "points": nx * ny - fe["failed"],
                    "failed": fe["failed"]}
    if train is not None:
        check_compatible(cal, train, "train")
        corners = np.concatenate([v.corners for v in train.views])
        source = "train observations"
    else:
        corners = training_corners_from_poses(cal)
        source = "calibration poses"
    region = None
    if corners is not None and len(corners) >= 3:
        try:
            hull = training_region(corners)
        except InputError:
            hull = None
        pts = hull_pixels(cal.image_size, hull, (region_nx, region_ny))
        if pts is not None:
            fr = field_error(cal.distortion, t["distortion"], cal.image_size, points=pts)
            region = {"rms_px": fr["rms"], "max_px": fr["max"], "points": len(pts) - fr["failed"],
                      "failed": fr["failed"], "source": source,
                      "area_fraction": float(len(pts) / (region_nx * region_ny))}
    out["train_region"] = region
    return out
