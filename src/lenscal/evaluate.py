"""Accuracy metrics (paper section 5.1) and train/test splits. Each says what it measures, in
which unit, and on which data.

Metrics of a :class:`~lenscal.calibration.Calibration` on observations ``obs`` (usually test views
the calibration never saw):

- :func:`test_error` — e_d (eq. 17), mean distance in *distorted* pixels between the observed
  corners and the board re-projected through K + distortion, each view's pose estimated from its
  own corners with the calibrated model.
- :func:`nce` — Weng's normalized calibration error (eq. 18, with the z^2 of Weng 1992):
  back-projection error at the point's depth divided by the size of a pixel's digitisation noise
  at that depth (dimensionless; 1 = "as good as digitisation").
- :func:`straightness_error`, :func:`cross_ratio_error` — residual distortion without any pinhole
  model: how straight the undistorted rows/columns are (px) and how far their cross-ratios are
  from the board's (dimensionless).
- with the truth (simulation): :func:`field_error` / :func:`field_errors` (residual distortion
  field, whole image and training region, px) and :func:`parameter_errors`.
- :func:`evaluate` bundles them as JSON data; :func:`split_views` and :func:`cross_validate` make
  the train/test table of the paper's Table 1.

Every function checks that the observations fit the model (same board, same image size) and
raises :class:`~lenscal.errors.InputError` naming the mismatch otherwise.
"""
from __future__ import annotations

import inspect
import os
import time

import numpy as np

from .board import Board
from .calibration import Calibration, _jsonable
from .models import DistortionModel, PolynomialModel, model_from_dict
from .errors import EstimationError, InputError
from .observations import Observations
from .estimation.pinhole import apply_homography, fit_homography, project, project_views, rodrigues, solve_pnp

__all__ = ["image_grid", "field_error", "field_errors", "training_region", "test_error", "nce",
           "straightness_error", "cross_ratio_error", "parameter_errors", "evaluate", "split_views",
           "cross_validate", "check_compatible", "as_truth", "NCE_MODES"]

NCE_MODES = ("pnp", "paper", "aligned")


# --------------------------------------------------------------------------- field error
def image_grid(image_size, nx=33, ny=25) -> np.ndarray:
    """(nx*ny, 2) pixels spanning the whole image, corners included, row-major."""
    w, h = image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, nx), np.linspace(0, h - 1, ny))
    return np.column_stack([u.ravel(), v.ravel()])


def _best_homography(src, dst):
    """Least-squares homography src -> dst in the geometric (pixel) sense: DLT then Gauss-Newton."""
    import cv2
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
    A = _best_homography(qe[ok], qt[ok])
    res = np.full_like(q, np.nan)
    res[ok] = apply_homography(A, qe[ok]) - qt[ok]
    d = np.hypot(res[ok, 0], res[ok, 1])
    return {"rms": float(np.sqrt(np.mean(d ** 2))), "max": float(d.max()), "A": A, "residual": res,
            "failed": int((~ok).sum())}


def training_region(train) -> np.ndarray:
    """Convex hull (M, 2) of every detected corner of the training observations ``train``
    (distorted pixels), counter-clockwise. ``train`` is an :class:`Observations` or an (N, 2) array."""
    from scipy.spatial import ConvexHull
    pts = np.concatenate([v.corners for v in train.views]) if isinstance(train, Observations) \
        else np.asarray(train, float).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), 1)]
    if len(pts) < 3:
        raise InputError(f"the training region needs at least 3 corners, got {len(pts)}")
    try:
        hull = ConvexHull(pts)
    except Exception:  # qhull: all points collinear
        raise InputError("the training corners are collinear; they cover no region") from None
    return pts[hull.vertices]


def _inside(points, polygon):
    """Points (N, 2) inside (or on) the convex, counter-clockwise ``polygon`` (M, 2)."""
    a = np.asarray(polygon, float)
    e = np.roll(a, -1, axis=0) - a  # edges
    rel = np.asarray(points, float)[:, None, :] - a[None]
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    return np.all(cross >= -1e-9, axis=1)


def _training_corners_from_poses(calib):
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
    cal = _check_calibration(calib)
    t = as_truth(truth)
    if tuple(t["image_size"]) != tuple(cal.image_size):
        raise InputError(f"the truth is for {_size(t['image_size'])} images but the model is for "
                         f"{_size(cal.image_size)}")
    out = {}
    fe = field_error(cal.distortion, t["distortion"], cal.image_size, nx=nx, ny=ny)
    out["image"] = {"rms_px": fe["rms"], "max_px": fe["max"], "points": nx * ny - fe["failed"],
                    "failed": fe["failed"]}
    if train is not None:
        check_compatible(cal, train, "train")
        corners = np.concatenate([v.corners for v in train.views])
        source = "train observations"
    else:
        corners = _training_corners_from_poses(cal)
        source = "calibration poses"
    region = None
    if corners is not None and len(corners) >= 3:
        try:
            hull = training_region(corners)
        except InputError:
            hull = None
        if hull is not None:
            grid = image_grid(cal.image_size, region_nx, region_ny)
            pts = grid[_inside(grid, hull)]
            if len(pts) >= 8:
                fr = field_error(cal.distortion, t["distortion"], cal.image_size, points=pts)
                region = {"rms_px": fr["rms"], "max_px": fr["max"], "points": len(pts) - fr["failed"],
                          "failed": fr["failed"], "source": source,
                          "area_fraction": float(len(pts) / len(grid))}
    out["train_region"] = region
    return out


# --------------------------------------------------------------------------- input checks
def _size(s):
    return f"{int(s[0])}x{int(s[1])} px"


def _check_calibration(calib) -> Calibration:
    if not isinstance(calib, Calibration):
        raise InputError(f"`calib` must be a lenscal.Calibration, got {type(calib).__name__}")
    return calib


def check_compatible(calib: Calibration, obs: Observations, name: str = "obs") -> None:
    """InputError unless ``obs`` (argument ``name``) is a lenscal.Observations of the model's board
    and image size."""
    _check_calibration(calib)
    if not isinstance(obs, Observations):
        raise InputError(f"`{name}` must be lenscal.Observations, got {type(obs).__name__}")
    if tuple(obs.image_size) != tuple(calib.image_size):
        raise InputError(f"`{name}` images are {_size(obs.image_size)} but the model was calibrated on "
                         f"{_size(calib.image_size)} images")
    if calib.board is not None and obs.board != calib.board:
        raise InputError(f"`{name}` board {obs.board!r} differs from the model's board {calib.board!r}")


def _need_K(calib, metric):
    K = calib.camera_matrix
    if K is None:
        raise InputError(f"{metric} needs the model's camera matrix K; this calibration "
                         f"({calib.method or 'unknown method'}) has none")
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{metric}: the model's camera matrix is not a valid 3x3 K")
    return K


def as_truth(truth) -> dict:
    """Normalise a ground truth to a dict ``K`` (3x3), ``distortion`` (model), ``image_size``,
    ``board``, ``poses`` {view name: (rvec, tvec)}.

    Accepts a :class:`~lenscal.synthetic.Simulation`, the path of a ``lenscal.truth/1`` file, the
    dict :func:`~lenscal.synthetic.load_truth` returns, or the raw file dict
    (``Simulation.truth_dict()``). Anything else -> InputError.
    """
    if isinstance(truth, dict) and truth.get("_lenscal_truth"):
        return truth
    if hasattr(truth, "camera") and hasattr(truth, "views") and hasattr(truth, "train"):  # Simulation
        d = {"K": np.asarray(truth.camera.K, float), "distortion": truth.camera.distortion,
             "image_size": tuple(truth.camera.image_size), "board": truth.train.board, "views": truth.views}
    elif isinstance(truth, (str, os.PathLike)):
        from .synthetic import load_truth
        d = load_truth(truth)
    elif isinstance(truth, dict):
        d = dict(truth)
        try:
            if "K" not in d and "camera_matrix" in d:
                d["K"] = np.array(d["camera_matrix"], float).reshape(3, 3)
            if isinstance(d.get("distortion"), dict):
                d["distortion"] = model_from_dict(d["distortion"])
            if isinstance(d.get("board"), dict):
                d["board"] = Board.from_dict(d["board"])
        except (TypeError, ValueError) as e:  # InputError is a ValueError
            raise InputError(f"truth is malformed: {e}") from None
    else:
        raise InputError("`truth` must be a Simulation, a lenscal.truth/1 file path or its dict, "
                         f"got {type(truth).__name__}")
    for key in ("K", "distortion", "image_size", "board"):
        if d.get(key) is None:
            raise InputError(f"truth is missing `{key}`")
    if not isinstance(d["distortion"], DistortionModel):
        raise InputError("truth `distortion` must be a distortion model")
    if not isinstance(d["board"], Board):
        raise InputError("truth `board` must be a board")
    K = np.asarray(d["K"], float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError("truth `camera_matrix` must be a finite 3x3 matrix")
    try:
        size = tuple(int(v) for v in d["image_size"])
    except (TypeError, ValueError):
        raise InputError("truth `image_size` must be [width, height]") from None
    poses = {}
    for k, v in enumerate(d.get("views") or []):
        try:
            poses[str(v["name"])] = (np.asarray(v["rvec"], float).reshape(3), np.asarray(v["tvec"], float).reshape(3))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"truth view {k} must have `name`, `rvec` (3) and `tvec` (3)") from None
    return {"_lenscal_truth": True, "K": K, "distortion": d["distortion"], "image_size": size,
            "board": d["board"], "poses": poses}


def _check_truth(t, obs, name="obs", need_poses=True):
    if tuple(t["image_size"]) != tuple(obs.image_size):
        raise InputError(f"the truth is for {_size(t['image_size'])} images but `{name}` images are "
                         f"{_size(obs.image_size)}")
    if t["board"] != obs.board:
        raise InputError(f"the truth's board {t['board']!r} differs from the board of `{name}` {obs.board!r}")
    if need_poses:
        missing = [n for n in obs.names if n not in t["poses"]]
        if missing:
            raise InputError(f"view {missing[0]!r} of `{name}` is not in the truth "
                             f"({len(missing)} of {len(obs.names)} views missing)")


# --------------------------------------------------------------------------- poses
def _rvecs(R):
    """Rotation vectors (V, 3) of rotation matrices (V, 3, 3) (cv2.Rodrigues per view)."""
    import cv2
    return np.array([cv2.Rodrigues(np.ascontiguousarray(r))[0].ravel() for r in R]).reshape(-1, 3)


def _scatter(a, vi, pi, k, N):
    """Values ``a`` (..., M) of the masked points (view ``vi``, point ``pi``) into (..., k*N), zeros elsewhere."""
    out = np.zeros(a.shape[:-1] + (k, N))
    out[..., vi, pi] = a
    return out.reshape(a.shape[:-1] + (k * N,))


class _PoseProblem:
    """Distorted (or, ``model`` None, ideal) reprojection residuals of every view at once.

    ``q_obs`` (V, N, 2) observed pixels, ``mask`` (V, N) the corners that count, ``p3`` (N, 3)
    board points. :meth:`evaluate` takes poses ``R`` (V, 3, 3), ``t`` (V, 3) of a subset of views
    and returns per view the cost 0.5 |r|^2, the 6x6 normal matrix and gradient of the local pose
    increment (w, dt) acting in the camera frame (``p_cam' = exp([w]x) p_cam + dt``, i.e.
    ``R' = exp([w]x) R``, ``t' = exp([w]x) t + dt``; analytic Jacobians), the
    distorted re-projections and a per-view flag of points whose distortion could not be solved.
    For a model closed form in the undistort direction, ``D = U^-1`` is solved per point by
    Newton from ``q_start`` (the previous re-projection), to ``tol`` px at an orientation-
    preserving root, as :func:`lenscal.models.base.invert`.
    """

    def __init__(self, model, K, p3, q_obs, mask, tol=1e-10, newton_iter=20):
        self.model, self.K = model, np.asarray(K, float)
        self.p3 = np.asarray(p3, float)
        self.q_obs, self.mask = q_obs, mask
        self.V, self.N = mask.shape
        self.tol, self.newton_iter = tol, newton_iter
        self.iterative = model is not None and model.closed_form == "undistort"

    def evaluate(self, views, R, t, q_start, fj_start=None):
        """``views`` (k,) view indices, ``R`` (k,3,3), ``t`` (k,3), ``q_start`` (k, N, 2) or None,
        ``fj_start`` (k, N, 6) the model's value and d/dq at ``q_start`` when known (the ``fj``
        this method returned with it). Returns cost, A, g, q, failed, fj."""
        k, N = len(views), self.N
        msk = self.mask[views]  # (k, N)
        full = bool(msk.all())
        sel = None if full else msk.ravel()

        def pick(a):  # (k, N, ...) -> the masked points, view-major (M, ...)
            a = a.reshape((k * N,) + a.shape[2:])
            return a if full else a[sel]

        # camera-frame points, one (N, 3) x (3, 3k) product for all views
        pc = (self.p3 @ R.reshape(3 * k, 3).T).reshape(N, k, 3).transpose(1, 0, 2) + t[:, None, :]
        pc = pick(pc)
        X, Y, Z = pc[:, 0], pc[:, 1], pc[:, 2]
        iz = 1.0 / Z
        x, y = X * iz, Y * iz
        fx, s, cx, fy, cy = self.K[0, 0], self.K[0, 1], self.K[0, 2], self.K[1, 1], self.K[1, 2]
        qi = np.column_stack([fx * x + s * y + cx, fy * y + cy])
        # local pose increment acting in the camera frame: d p_cam = w x p_cam + dt;
        # d(x, y)/d p_cam = [[1/z, 0, -x/z], [0, 1/z, -y/z]]. Rows of Jx, Jy: d/d(w1 w2 w3 t1 t2 t3).
        Ju, Jv = np.empty((6, len(x))), np.empty((6, len(x)))
        np.multiply(x, y, out=Jv[1])
        np.multiply(Jv[1], -fx, out=Ju[0])
        np.multiply(x, x, out=Ju[1])
        Ju[1] += 1.0
        Ju[1] *= fx
        np.multiply(y, -fx, out=Ju[2])
        np.multiply(iz, fx, out=Ju[3])
        Ju[4] = 0.0
        np.multiply(x, iz, out=Ju[5])
        Ju[5] *= -fx
        np.multiply(y, y, out=Jv[0])
        Jv[0] += 1.0
        Jv[0] *= -fy
        Jv[1] *= fy
        np.multiply(x, fy, out=Jv[2])
        Jv[3] = 0.0
        np.multiply(iz, fy, out=Jv[4])
        np.multiply(y, iz, out=Jv[5])
        Jv[5] *= -fy
        if s:  # skew: u = fx x + s y + cx
            Ju += (s / fy) * Jv
        bad = ~(Z > 0)
        if self.model is None:
            qd = qi
            Ja, Jb = Ju, Jv
        else:
            if not self.iterative:
                qd, Dq = self.model.forward_dq(qi)
            else:
                qd, Dq, fj = self._solve(qi, pick(q_start) if q_start is not None else None,
                                         pick(fj_start) if fj_start is not None else None, bad)
            Ja = Dq[:, 0, 0] * Ju + Dq[:, 0, 1] * Jv
            Jb = Dq[:, 1, 0] * Ju + Dq[:, 1, 1] * Jv
        qo = pick(self.q_obs[views])
        ru, rv = qd[:, 0] - qo[:, 0], qd[:, 1] - qo[:, 1]
        bad |= ~(np.isfinite(ru) & np.isfinite(rv) & np.isfinite(Ja).all(0) & np.isfinite(Jb).all(0))
        if bad.any():
            vid = pick(np.broadcast_to(np.arange(k)[:, None], (k, N)))
            failed = np.bincount(vid[bad], minlength=k) > 0
            ru, rv = np.where(bad, 0.0, ru), np.where(bad, 0.0, rv)
            Ja, Jb = np.where(bad, 0.0, Ja), np.where(bad, 0.0, Jb)
        else:
            failed = np.zeros(k, bool)
        if not full:  # zero rows for the points that do not count
            vi, pi = np.nonzero(msk)
            Ja, Jb, ru, rv = (_scatter(a, vi, pi, k, N) for a in (Ja, Jb, ru, rv))
        a, b = Ja.reshape(6, k, N).transpose(1, 0, 2), Jb.reshape(6, k, N).transpose(1, 0, 2)  # (k, 6, N)
        A = np.matmul(a, a.transpose(0, 2, 1)) + np.matmul(b, b.transpose(0, 2, 1))
        ru, rv = ru.reshape(k, N), rv.reshape(k, N)
        g = np.matmul(a, ru[:, :, None])[:, :, 0] + np.matmul(b, rv[:, :, None])[:, :, 0]
        cost = 0.5 * (np.einsum("kn,kn->k", ru, ru) + np.einsum("kn,kn->k", rv, rv))
        if full:
            qfull = qd.reshape(k, N, 2)
            fjfull = fj.reshape(k, N, 6) if self.iterative else None
        else:
            qfull = np.full((k * N, 2), np.nan)
            qfull[sel] = qd
            qfull = qfull.reshape(k, N, 2)
            fjfull = None
            if self.iterative:
                fjfull = np.full((k * N, 6), np.nan)
                fjfull[sel] = fj
                fjfull = fjfull.reshape(k, N, 6)
        return cost, A, g, qfull, failed, fjfull

    def _solve(self, qi, qd, fj, bad):
        """Distorted pixels ``D(qi) = U^-1(qi)`` by Newton from ``qd`` (or qi), and ``dD/dqi``;
        points that do not converge go to the shared damped solver from the same start.
        ``fj`` (M, 6): U and dU/dq at ``qd`` when known (saves one evaluation); returned for the
        solution."""
        from .estimation.linalg import inv2x2
        if qd is None:
            qd = qi.copy()
        else:
            qd = qd.copy()
            start_bad = ~np.all(np.isfinite(qd), 1)
            qd[start_bad] = qi[start_bad]
        qd0 = qd.copy()
        for it in range(self.newton_iter + 1):
            if it == 0 and fj is not None and np.isfinite(fj).all():
                f, Jf = fj[:, :2], fj[:, 2:].reshape(-1, 2, 2)
            else:
                f, Jf = self.model.forward_dq(qd)
            eu, ev = qi[:, 0] - f[:, 0], qi[:, 1] - f[:, 1]
            conv = np.hypot(eu, ev) < self.tol
            if conv.all() or it == self.newton_iter:
                break
            det = Jf[:, 0, 0] * Jf[:, 1, 1] - Jf[:, 0, 1] * Jf[:, 1, 0]
            su = (Jf[:, 1, 1] * eu - Jf[:, 0, 1] * ev) / det
            sv = (Jf[:, 0, 0] * ev - Jf[:, 1, 0] * eu) / det
            fin = np.isfinite(su) & np.isfinite(sv)
            qd[:, 0] += np.where(fin, su, 0.0)
            qd[:, 1] += np.where(fin, sv, 0.0)
        det = Jf[:, 0, 0] * Jf[:, 1, 1] - Jf[:, 0, 1] * Jf[:, 1, 0]
        nc = np.flatnonzero(~(conv & (det > 0) & (Jf[:, 0, 0] + Jf[:, 1, 1] > 0)) & np.all(np.isfinite(qi), 1))
        if nc.size:  # the shared damped solver decides, from the same start (it is per point)
            res = self.model.inverse_info(qi[nc], q0=qd0[nc])
            qd[nc] = res.q
            good = nc[res.converged]
            f, Jf = f.copy(), Jf.copy()
            f[nc], Jf[nc] = np.nan, np.nan
            if good.size:
                f[good], Jf[good] = self.model.forward_dq(qd[good])
            bad[nc[~res.converged]] = True
        return qd, inv2x2(Jf), np.concatenate([f, Jf.reshape(-1, 4)], 1)


def _refine_poses(model, K, p3, q_obs, mask, rvecs, tvecs, *, max_iter=50, ftol=1e-12, xtol=1e-12,
                  gtol=1e-10):
    """Poses of all views at once minimising each view's reprojection error
    ``sum |D(K [R|t] p) - q_obs|^2`` over its ``mask``-ed corners (``model`` None: the ideal error
    ``sum |K [R|t] p - q_obs|^2``, i.e. PnP refinement), by one vectorised Levenberg-Marquardt
    with a 6x6 block per view (the same damping and acceptance rule as :mod:`lenscal.estimation.lm`), each view
    stopping on its own. Returns ``rvecs`` (V, 3), ``tvecs`` (V, 3), ``success`` (V,),
    ``failed`` (V,: the distortion could not be solved at some re-projected corner; the pose is
    the start) and the re-projections ``q`` (V, N, 2) at the final poses (NaN off-mask)."""
    prob = _PoseProblem(model, K, p3, q_obs, mask)
    V = len(rvecs)
    R = rodrigues(rvecs)[0]
    t = np.array(tvecs, float).reshape(V, 3)
    allv = np.arange(V)
    start = q_obs if prob.iterative else None
    cost, A, g, q, failed, fj = prob.evaluate(allv, R, t, start)
    success = np.zeros(V, bool)
    active = ~failed
    D = np.maximum(np.diagonal(A, axis1=1, axis2=2), 1e-12).copy()
    lam = np.full(V, 1e-4)
    nu = np.full(V, 2.0)
    eye = np.eye(6)[None]
    for _ in range(max_iter):
        # gradient test
        gn = np.max(np.abs(g) / np.sqrt(D), 1)
        done = active & (gn <= gtol * np.maximum(1.0, np.sqrt(2 * cost)))
        success |= done
        active &= ~done
        idx = np.flatnonzero(active)
        if not idx.size:
            break
        M = A[idx] + (lam[idx, None] * D[idx])[:, :, None] * eye
        try:
            dx = np.linalg.solve(M, -g[idx][:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            dx = np.stack([np.linalg.lstsq(m, -b, rcond=None)[0] for m, b in zip(M, g[idx])])
        # the damped Gauss-Newton model predicts no decrease worth a step: converged
        predicted = 0.5 * np.einsum("ki,ki->k", dx, lam[idx, None] * D[idx] * dx - g[idx])
        flat = predicted <= ftol * cost[idx]
        if flat.any():
            success[idx[flat]] = True
            active[idx[flat]] = False
            idx, dx, predicted = idx[~flat], dx[~flat], predicted[~flat]
            if not idx.size:
                break
        dR = rodrigues(dx[:, :3])[0]  # the increment acts in the camera frame: pc' = dR pc + dt
        Rn = np.matmul(dR, R[idx])
        tn = np.matmul(dR, t[idx][:, :, None])[:, :, 0] + dx[:, 3:]
        cn, An, gn_, qn, fn, fjn = prob.evaluate(idx, Rn, tn, q[idx] if prob.iterative else None,
                                                 fj[idx] if fj is not None else None)
        cn = np.where(fn | ~np.isfinite(cn), np.inf, cn)
        gain = np.where(predicted > 0, (cost[idx] - cn) / np.where(predicted > 0, predicted, 1.0), -1.0)
        acc = np.isfinite(cn) & (cn < cost[idx]) & (gain > 0)
        xnorm = np.linalg.norm(np.concatenate([_rvecs(R[idx]), t[idx]], 1), axis=1)
        small_step = np.linalg.norm(dx, axis=1) <= xtol * (xnorm + xtol)
        small_dec = (cost[idx] - cn) <= ftol * cost[idx]
        a = idx[acc]
        R[a], t[a], q[a] = Rn[acc], tn[acc], qn[acc]
        if fj is not None:
            fj[a] = fjn[acc]
        cost[a], A[a], g[a] = cn[acc], An[acc], gn_[acc]
        D[a] = np.maximum(D[a], np.diagonal(An[acc], axis1=1, axis2=2))
        lam[a] *= np.maximum(1 / 30, 1 - (2 * gain[acc] - 1) ** 3)
        nu[a] = 2.0
        fin = a[(small_step | small_dec)[acc]]
        success[fin] = True
        active[fin] = False
        rj = idx[~acc]
        lam[rj] *= nu[rj]
        nu[rj] *= 2
        # no downhill step even with heavy damping: at a minimum to machine precision when the step
        # or the gradient is negligible, else stalled (not converged)
        heavy = rj[lam[rj] > 1e16]
        if heavy.size:
            gh = np.max(np.abs(g[heavy]) / np.sqrt(D[heavy]), 1)
            ok = (small_step[~acc][lam[rj] > 1e16]) | (cost[heavy] == 0) | \
                (gh <= 1e-6 * np.maximum(1.0, np.sqrt(2 * cost[heavy])))
            success[heavy[ok]] = True
            active[heavy] = False
    return _rvecs(R), t, success, failed, q


def _view_geometry(calib, obs, *, refine=True):
    """Per view: observed corners, ideal (undistorted) corners, the PnP pose on the ideal corners
    and (``refine``) the pose refined on the distorted reprojection error.

    Computed for all views at once: one undistortion of every corner; PnP as
    :func:`lenscal.estimation.pinhole.solve_pnp` (IPPE, then the ideal reprojection error minimised, here by
    the vectorised :func:`_refine_poses`; a view where IPPE fails goes through ``solve_pnp``
    itself); the refinement on the distorted error by :func:`_refine_poses` too (a view whose
    distortion cannot be solved at the re-projections of its PnP pose keeps that pose, unrefined,
    with ``refine_success`` False, as a per-view LM would). Share the result
    between metrics (their ``_geometry=``).
    """
    import cv2
    K = _need_K(calib, "this metric")
    p3 = obs.board.object_points()
    views = list(obs.views)
    if not views:
        return []
    V, N = len(views), len(p3)
    q = np.stack([np.asarray(v.corners, float) for v in views])
    qi = calib.undistort(q.reshape(-1, 2)).reshape(V, N, 2)
    ok = np.all(np.isfinite(qi), 2)
    r0, t0, exact = np.zeros((V, 3)), np.zeros((V, 3)), np.zeros(V, bool)
    for j, v in enumerate(views):
        n_ok = int(ok[j].sum())
        if n_ok < 4:
            raise EstimationError(f"view {v.name!r}: only {n_ok} corners could be undistorted; PnP needs 4")
        good, rv, tv = cv2.solvePnP(p3[ok[j]], qi[j][ok[j]], K, None, flags=cv2.SOLVEPNP_IPPE)
        if not good:
            try:
                rv, tv = solve_pnp(qi[j], p3, K)
            except EstimationError as e:
                raise EstimationError(f"view {v.name!r}: {e}") from None
            exact[j] = True
        r0[j], t0[j] = np.ravel(rv), np.ravel(tv)
    rp, tp, _, bad, _ = _refine_poses(None, K, p3, qi, ok, r0, t0)
    for j in np.flatnonzero(bad & ~exact):  # a board point behind the camera: OpenCV's own refinement
        rp[j], tp[j] = solve_pnp(qi[j], p3, K)
    rp[exact], tp[exact] = r0[exact], t0[exact]
    if refine:
        rr, tr, success, failed, qd = _refine_poses(calib.distortion, K, p3, q, ok, rp, tp)
    out = []
    for j, v in enumerate(views):
        g = {"name": v.name, "q": q[j], "q_ideal": qi[j], "ok": ok[j], "pnp": (rp[j].copy(), tp[j].copy()),
             "refined": None, "refine_success": None, "q_reproj": None}
        if refine:
            if failed[j]:  # as the per-view LM: the PnP pose, not refined
                g["refined"], g["refine_success"] = (rp[j].copy(), tp[j].copy()), False
            else:
                g["refined"], g["refine_success"], g["q_reproj"] = (rr[j].copy(), tr[j].copy()), bool(success[j]), qd[j]
        out.append(g)
    return out


# --------------------------------------------------------------------------- e_d
def _stats(d):
    d = np.asarray(d, float)
    if d.size == 0:
        return {"mean_px": None, "rms_px": None, "max_px": None, "n_points": 0}
    return {"mean_px": float(d.mean()), "rms_px": float(np.sqrt(np.mean(d ** 2))), "max_px": float(d.max()),
            "n_points": int(d.size)}


def test_error(calib: Calibration, obs: Observations, *, refine_pose=True, _geometry=None) -> dict:
    """e_d (paper eq. 17): mean distance, in distorted (observed) pixels, between the observed
    corners and the board points re-projected through the full model, ``D(K [R|t] p)``.

    The pose of each view is estimated from the view itself with the calibrated model: the
    observed corners are undistorted (the model's converged inverse when needed), PnP with K gives
    the pose that fits the ideal corners (:func:`lenscal.estimation.pinhole.solve_pnp`), and with
    ``refine_pose`` (default) that pose is refined by LM (:mod:`lenscal.estimation.lm`) on the distorted
    reprojection error itself, so e_d is the best any pose can do with this K + distortion.
    ``pose`` in the result says which ("pnp+refined" or "pnp").

    Returns ``mean_px`` (e_d), ``rms_px``, ``max_px``, ``n_points``, ``failed`` (corners whose
    undistortion or re-projection did not converge; left out), and ``views``: the same per view
    plus its pose (rvec, tvec). Needs the model's K; test views of another board or image size ->
    InputError.
    """
    check_compatible(calib, obs)
    K = _need_K(calib, "e_d (test_error)")
    geo = _geometry if _geometry is not None else _view_geometry(calib, obs, refine=refine_pose)
    p3 = obs.board.object_points()
    all_d, views, failed = [], {}, 0
    if not geo:
        qrs = []
    else:
        use = [(refine_pose and g["refined"] is not None) for g in geo]
        poses = [g["refined"] if u else g["pnp"] for g, u in zip(geo, use)]
        # the refinement's re-projections at its final poses are D(K [R|t] p) already (converged to
        # the solver's tolerance); every other point in one solve for all views
        shape = (len(geo), len(p3), 2)
        qrs = np.stack([g["q_reproj"] if (u and g.get("q_reproj") is not None) else np.full(shape[1:], np.nan)
                        for g, u in zip(geo, use)])
        need = ~np.all(np.isfinite(qrs), 2)
        if need.any():
            V, N = len(poses), len(p3)
            qi = project_views(np.tile(p3, (V, 1)), np.arange(V + 1) * N, np.asarray(K, float),
                               np.array([p[0] for p in poses]), np.array([p[1] for p in poses]), jacobian=False)[0]
            qrs[need] = calib.distort(qi.reshape(V, N, 2)[need])
    for g, qr, (rv, tv) in zip(geo, qrs, poses if geo else []):
        valid = np.all(np.isfinite(g["q"]), 1)
        ok = valid & np.all(np.isfinite(qr), 1) & g["ok"]
        failed += int((valid & ~ok).sum())
        d = np.hypot(*(qr[ok] - g["q"][ok]).T)
        all_d.append(d)
        views[g["name"]] = {**_stats(d), "rvec": rv.tolist(), "tvec": tv.tolist()}
    out = _stats(np.concatenate(all_d) if all_d else [])
    out.update({"failed": failed, "pose": "pnp+refined" if refine_pose else "pnp", "views": views})
    return out


# --------------------------------------------------------------------------- NCE
def _nce_terms(x_est, pc, alpha, beta):
    """Per-point Weng NCE: ``x_est`` (N, 2) normalised back-projected coordinates, ``pc`` (N, 3)
    true camera-frame points; the back-projected point at depth z is ``z * x_est``."""
    z = pc[:, 2]
    dx = z * x_est[:, 0] - pc[:, 0]
    dy = z * x_est[:, 1] - pc[:, 1]
    return np.sqrt((dx * dx + dy * dy) / (z * z * (alpha ** -2 + beta ** -2) / 12.0))


def _normalised(K, q):
    """K^-1 [u v 1]^T for pixels q (N, 2): normalised image coordinates (N, 2)."""
    h = np.column_stack([q, np.ones(len(q))])
    x = np.linalg.solve(K, h.T).T
    return x[:, :2] / x[:, 2:3]


def _camera_points(p3, rvec, tvec):
    import cv2
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    return p3 @ R.T + np.asarray(tvec, float).reshape(1, 3)


def nce(calib: Calibration, obs: Observations, *, truth=None, mode=None, _geometry=None) -> dict:
    """Weng's normalized calibration error (paper eq. 18, with Weng 1992's z^2), dimensionless:

        e_n = 1/n sum_i sqrt( ((x*_i - x_i)^2 + (y*_i - y_i)^2) / (z_i^2 (alpha^-2 + beta^-2) / 12) )

    For each corner, ``p_i = (x_i, y_i, z_i)`` is the board point in camera coordinates and
    ``p*_i = (x*_i, y*_i, z_i)`` the back-projection of its undistorted pixel ``K^-1 U(q_i)`` to
    the same depth. The denominator is the variance of a uniform digitisation error of one pixel
    (1/12 per axis) seen at depth z_i, so NCE ~ 1 means the calibration error is as large as the
    digitisation noise, << 1 smaller. The paper's typesetting prints ``z_i`` without the square;
    with it (Weng) the ratio does not depend on depth: e_n = |x* - x|_normalised / sqrt((a^-2+b^-2)/12),
    i.e. for alpha = beta, ~sqrt(6) x the ideal-pixel error.

    ``mode`` (default "aligned" with a ``truth``, "pnp" without):

    - ``"pnp"``: estimated K and distortion; the pose of each view is PnP on its undistorted corners
      with the estimated K (the pose that minimises this very back-projection error; the paper's
      real-data procedure, no truth needed).
    - ``"paper"``: estimated K and distortion, true 3-D points (true poses of ``truth``); as printed
      in the paper for simulated data. It also charges the calibration for any homography between
      its ideal image and the true one (a rotated camera frame, a shifted principal point), which
      no test data can see.
    - ``"aligned"``: the estimated ideal corners ``U_est(q_i)`` are first mapped by the single
      homography A (8 dof, least squares over all corners of all views of ``obs``) onto the true
      ideal projections ``K_true [R|t]_true p_i``, then back-projected with the TRUE K (alpha, beta
      of K_true) at the true depth. Any homography of an ideal image is equally pinhole (the ideal
      image is only defined up to one), so this charges the calibration only for what a homography
      cannot absorb: the residual distortion field at the test corners plus the corners' noise, the
      quantity "residual distortion vs digitisation noise" of the paper's reading of NCE.

    ``truth`` is a Simulation, a ``lenscal.truth/1`` path or dict (see :func:`as_truth`); its
    image size and board must match ``obs`` and it must hold every view of ``obs``.
    Returns ``mean`` (e_n), ``rms``, ``max``, ``n_points``, ``mode`` and per view ``views``
    {name: {"mean", "n_points"}} (and ``homography`` for "aligned").
    """
    check_compatible(calib, obs)
    if mode is None:
        mode = "aligned" if truth is not None else "pnp"
    if mode not in NCE_MODES:
        raise InputError(f"NCE `mode` must be one of {', '.join(NCE_MODES)}, got {mode!r}")
    K = _need_K(calib, "NCE")
    p3 = obs.board.object_points()
    t = None
    if mode != "pnp":
        if truth is None:
            raise InputError(f"NCE mode {mode!r} needs the truth (`truth=`)")
        t = as_truth(truth)
        _check_truth(t, obs)
    elif truth is not None:
        _check_truth(as_truth(truth), obs, need_poses=False)

    per_view = []  # (name, ideal px (N,2), camera points (N,3))
    if mode == "pnp":
        geo = _geometry if _geometry is not None else _view_geometry(calib, obs, refine=False)
        for g in geo:
            rv, tv = g["pnp"]
            per_view.append((g["name"], g["q_ideal"], _camera_points(p3, rv, tv)))
    else:
        if _geometry is not None:  # the same undistorted corners, already computed
            ideal = [g["q_ideal"] for g in _geometry]
        else:
            q = [np.asarray(v.corners, float) for v in obs.views]
            ideal = np.split(calib.undistort(np.concatenate(q)), np.cumsum([len(x) for x in q])[:-1]) if q else []
        for v, qi in zip(obs.views, ideal):
            rv, tv = t["poses"][v.name]
            per_view.append((v.name, qi, _camera_points(p3, rv, tv)))

    A = None
    if mode == "aligned":
        Kt = t["K"]
        src = np.concatenate([qi for _, qi, _ in per_view])
        dst = np.concatenate([pc[:, :2] / pc[:, 2:3] @ Kt[:2, :2].T + Kt[:2, 2] for _, _, pc in per_view])
        ok = np.all(np.isfinite(src), 1) & np.all(np.isfinite(dst), 1)
        try:
            A = fit_homography(src[ok], dst[ok])
        except EstimationError as e:
            raise EstimationError(f"NCE (aligned): {e}") from None
        Kb = Kt
    else:
        Kb = K
    alpha, beta = float(Kb[0, 0]), float(Kb[1, 1])

    views, allv = {}, []
    for name, qi, pc in per_view:
        ok = np.all(np.isfinite(qi), 1) & (pc[:, 2] > 0)
        q = qi[ok] if A is None else apply_homography(A, qi[ok])
        e = _nce_terms(_normalised(Kb, q), pc[ok], alpha, beta)
        allv.append(e)
        views[name] = {"mean": float(e.mean()) if e.size else None, "n_points": int(e.size)}
    e = np.concatenate(allv) if allv else np.zeros(0)
    out = {"mean": float(e.mean()) if e.size else None, "rms": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
           "max": float(e.max()) if e.size else None, "n_points": int(e.size), "mode": mode, "views": views}
    if A is not None:
        out["homography"] = (A / A[2, 2]).tolist()
    return out


# --------------------------------------------------------------------------- invariants
def _board_lines(board, q, min_points=3):
    """Rows and columns of the board with at least ``min_points`` finite points in ``q``."""
    ok = np.all(np.isfinite(q), 1)
    return [l for l in board.lines() if ok[l].sum() >= min_points]


def straightness_error(calib: Calibration, obs: Observations) -> dict:
    """Residual distortion as line straightness, no pinhole model needed: every row and column of
    every view (with >= 3 detected corners; 2 points are always collinear) is undistorted, fitted
    with its total-least-squares line (:func:`lenscal.estimation.invariants.straightness`), and the signed
    orthogonal distances of its points to that line are collected.

    Returns ``rms_px`` (RMS over all point-line memberships, ideal pixels), ``max_px``,
    ``n_residuals``, ``failed`` (corners whose undistortion did not converge), per view ``views``
    {name: rms_px}. Zero for a perfect model on noise-free views; with noise about sigma*sqrt(1-2/m).
    """
    from .estimation.invariants import straightness
    check_compatible(calib, obs)
    allv, views, failed = [], {}, 0
    for v in obs.views:
        qu = calib.undistort(v.corners)
        failed += int((v.valid & ~np.all(np.isfinite(qu), 1)).sum())
        lines = _board_lines(obs.board, qu)
        if not lines:
            views[v.name] = None
            continue
        s = straightness(qu, lines)
        d = np.asarray(s.distance, float)
        d = d[np.isfinite(d)]
        allv.append(d)
        views[v.name] = float(np.sqrt(np.mean(d ** 2))) if d.size else None
    d = np.concatenate(allv) if allv else np.zeros(0)
    return {"rms_px": float(np.sqrt(np.mean(d ** 2))) if d.size else None,
            "max_px": float(np.abs(d).max()) if d.size else None, "n_residuals": int(d.size),
            "failed": failed, "views": views}


def cross_ratio_error(calib: Calibration, obs: Observations) -> dict:
    """Residual distortion as cross-ratio error, no pinhole model needed: for every 4 consecutive
    collinear corners along the rows and columns (:meth:`Board.quadruples`) of the undistorted
    views, ``CR(image) - CR(board)`` (paper eqs. 5-6, :func:`lenscal.estimation.invariants.cross_ratio_residuals`).

    Returns ``rms`` and ``max`` (dimensionless; a regular board's cross-ratio is 4/3),
    ``n_residuals`` and per view ``views`` {name: rms}.
    """
    from .estimation.invariants import cross_ratio_residuals
    check_compatible(calib, obs)
    allv, views = [], {}
    for v in obs.views:
        r = np.asarray(cross_ratio_residuals(calib.undistort(v.corners), obs.board), float).ravel()
        r = r[np.isfinite(r)]
        allv.append(r)
        views[v.name] = float(np.sqrt(np.mean(r ** 2))) if r.size else None
    r = np.concatenate(allv) if allv else np.zeros(0)
    return {"rms": float(np.sqrt(np.mean(r ** 2))) if r.size else None,
            "max": float(np.abs(r).max()) if r.size else None, "n_residuals": int(r.size), "views": views}


# --------------------------------------------------------------------------- parameters
def parameter_errors(calib, truth_model: DistortionModel, *, truth_K=None) -> dict:
    """Estimated distortion parameters against the true ones.

    ``calib`` is a Calibration or a distortion model. When both are PolynomialModel of the same
    configuration, the estimate is first re-expressed exactly on the truth's (isotropic)
    normalisation scale (:meth:`PolynomialModel.rescaled`), so coefficients are comparable
    (dimensionless); OpenCV models of the same ``n`` are compared as they are (their scales are
    each one's own focal lengths). Other pairs (e.g. an OpenCV estimate of a polynomial truth) are
    not comparable coefficient by coefficient (``comparable`` False; use the field error); the
    centre is compared in every case.

    Returns ``comparable``, ``scale`` used, ``params`` {name: {"estimated", "true", "error"}},
    ``centre_error_px`` [du, dv], ``centre_error_norm_px``; with ``truth_K`` (and a Calibration
    with K) also ``camera_matrix`` errors of fx, fy, cx, cy (px).
    """
    if isinstance(calib, Calibration):
        est = calib.distortion
        K = calib.camera_matrix
    elif isinstance(calib, DistortionModel):
        est, K = calib, None
    else:
        raise InputError(f"`calib` must be a Calibration or a distortion model, got {type(calib).__name__}")
    if not isinstance(truth_model, DistortionModel):
        raise InputError(f"`truth_model` must be a distortion model, got {type(truth_model).__name__}")
    out = {"comparable": False, "scale": None, "params": {}}
    if isinstance(est, PolynomialModel) and isinstance(truth_model, PolynomialModel) \
            and est.config == truth_model.config:
        if truth_model.scale[0] != truth_model.scale[1] or est.scale[0] != est.scale[1]:
            raise InputError("parameter_errors: polynomial models with anisotropic scales cannot be "
                             "compared exactly")
        e2 = est.rescaled(float(truth_model.scale[0])) if est.scale[0] != truth_model.scale[0] else est
        out["comparable"], out["scale"] = True, float(truth_model.scale[0])
    elif type(est) is type(truth_model) and est.config == truth_model.config:
        e2 = est
        out["comparable"], out["scale"] = True, [float(s) for s in truth_model.scale]
    else:
        e2 = None
        out["note"] = (f"{est.name} estimate vs {truth_model.name} truth (or another configuration): "
                       f"coefficients are not comparable; compare the field error")
    if e2 is not None:
        for n, a, b in zip(e2.param_names, e2.coeffs, truth_model.coeffs):
            out["params"][n] = {"estimated": float(a), "true": float(b), "error": float(a - b)}
    dc = est.centre - truth_model.centre
    out["centre_error_px"] = [float(dc[0]), float(dc[1])]
    out["centre_error_norm_px"] = float(np.hypot(*dc))
    if truth_K is not None and K is not None:
        Kt = np.asarray(truth_K, float)
        K = np.asarray(K, float)
        out["camera_matrix"] = {"fx": float(K[0, 0] - Kt[0, 0]), "fy": float(K[1, 1] - Kt[1, 1]),
                                "cx": float(K[0, 2] - Kt[0, 2]), "cy": float(K[1, 2] - Kt[1, 2])}
    return out


# --------------------------------------------------------------------------- bundle
def evaluate(calib: Calibration, obs: Observations, *, truth=None, train=None, refine_pose=True) -> dict:
    """Every metric of ``calib`` on ``obs``, as JSON-serialisable data.

    Always: ``e_d`` (:func:`test_error`, distorted px), ``nce`` (:func:`nce` mode "pnp"),
    ``straightness`` (px) and ``cross_ratio`` (dimensionless) — the last two are None when
    :mod:`lenscal.estimation.invariants` is not available. With ``truth`` also ``nce_truth`` (mode "aligned"),
    ``nce_paper`` (mode "paper"), ``field`` (:func:`field_errors`; training region from ``train``
    or else the calibration's poses) and ``parameters`` (:func:`parameter_errors`).
    Bad input (board / image size / truth mismatch) -> InputError.
    """
    check_compatible(calib, obs)
    if train is not None:
        check_compatible(calib, train, "train")
    t = None
    if truth is not None:
        t = as_truth(truth)
        _check_truth(t, obs)
    geo = _view_geometry(calib, obs, refine=refine_pose)
    out = {"method": calib.method, "n_views": len(obs), "n_points": int(sum(v.count for v in obs.views)),
           "views": obs.names}
    ed = test_error(calib, obs, refine_pose=refine_pose, _geometry=geo)
    out["e_d"] = ed
    out["nce"] = nce(calib, obs, mode="pnp", _geometry=geo)
    try:
        out["straightness"] = straightness_error(calib, obs)
        out["cross_ratio"] = cross_ratio_error(calib, obs)
    except ImportError:
        out["straightness"] = out["cross_ratio"] = None
    if t is not None:
        out["nce_truth"] = nce(calib, obs, truth=t, mode="aligned", _geometry=geo)
        out["nce_paper"] = nce(calib, obs, truth=t, mode="paper", _geometry=geo)
        out["field"] = field_errors(calib, t, train=train)
        out["parameters"] = parameter_errors(calib, t["distortion"], truth_K=t["K"])
    return _jsonable(out)


# --------------------------------------------------------------------------- splits
def split_views(obs: Observations, *, kfold=None, test=None, seed=0) -> list:
    """Train/test splits of the views of ``obs``: a list of ``(train_obs, test_obs)`` pairs.

    Exactly one of: ``kfold`` (int >= 2, at most the number of views): the views are shuffled
    with ``seed`` and dealt into ``kfold`` folds of near-equal size, each fold is the test set
    once (views keep their original order inside each set); ``test`` (list of view names): one
    split, those views for testing, the others for training. Invalid requests -> InputError.
    """
    if not isinstance(obs, Observations):
        raise InputError(f"`obs` must be lenscal.Observations, got {type(obs).__name__}")
    if (kfold is None) == (test is None):
        raise InputError("give exactly one of `kfold` (number of folds) or `test` (list of view names)")
    n = len(obs)
    if test is not None:
        if isinstance(test, str) or not hasattr(test, "__iter__"):
            raise InputError("`test` must be a list of view names")
        test = list(test)
        names = obs.names
        for name in test:
            if name not in names:
                raise InputError(f"test view {name!r} is not in `obs` (views: {', '.join(names)})")
        if len(set(test)) != len(test):
            raise InputError("`test` names a view twice")
        if not test:
            raise InputError("`test` is empty: nothing to test on")
        train = [k for k in names if k not in test]
        if not train:
            raise InputError("`test` takes every view of `obs`: nothing left to train on")
        keep = [k for k in names if k in test]
        return [(obs.subset(train), obs.subset(keep))]
    if isinstance(kfold, bool) or not isinstance(kfold, (int, np.integer)) or kfold < 2:
        raise InputError(f"`kfold` must be an integer >= 2, got {kfold!r}")
    if kfold > n:
        raise InputError(f"`kfold`={kfold} folds need at least {kfold} views, `obs` has {n}")
    perm = np.random.default_rng(seed).permutation(n)
    out = []
    for fold in np.array_split(perm, int(kfold)):
        test_idx = sorted(int(i) for i in fold)
        train_idx = [i for i in range(n) if i not in set(test_idx)]
        out.append((obs.subset(train_idx), obs.subset(test_idx)))
    return out


def _resolve_method(method):
    if callable(method):
        return getattr(method, "__name__", "method"), method
    if isinstance(method, str):
        from .methods import METHODS
        table = dict(METHODS)
        try:
            from .methods.fccm import BASELINES
            for k, f in BASELINES.items():
                table.setdefault(k, f)
        except ImportError:
            pass
        if method not in table:
            raise InputError(f"unknown method {method!r}; known: {', '.join(table)}")
        return method, table[method]
    raise InputError(f"`method` must be a method name or a callable, got {type(method).__name__}")


def _check_options(name, fn, options):
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return
    allowed = [p for p in params if p != "obs"]
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise InputError(f"unknown option(s) {', '.join(bad)} for method {name!r}; known: {', '.join(allowed)}")


_ROW_KEYS = (("e_d", "mean_px", "e_d_px"), ("nce", "mean", "nce"), ("nce_truth", "mean", "nce_truth"),
             ("straightness", "rms_px", "straightness_px"))


def _flat(metrics):
    row = {}
    for key, sub, name in _ROW_KEYS:
        m = metrics.get(key)
        row[name] = m.get(sub) if isinstance(m, dict) else None
    f = metrics.get("field")
    if isinstance(f, dict):
        row["field_rms_px"] = f["image"]["rms_px"]
        row["field_train_rms_px"] = f["train_region"]["rms_px"] if f.get("train_region") else None
    return row


def cross_validate(obs: Observations, method, *, kfold=4, seed=0, test=None, truth=None, **options) -> dict:
    """Calibrate on the training views of each split of ``obs`` and evaluate on both sets, as the
    paper's Table 1 (training error vs testing error).

    ``method`` is a name (lenscal.methods.METHODS or the baselines) or a callable
    ``fn(obs, **options) -> Calibration``; ``options`` go to it. Splits as :func:`split_views`
    (``kfold`` folds with ``seed``, or one split with ``test`` = list of view names; ``test``
    takes precedence). ``truth`` adds the truth metrics (see :func:`evaluate`).

    Returns ``method``, ``options``, ``folds`` (per fold: ``train_views``, ``test_views``,
    ``seconds``, full ``train`` and ``test`` metrics), ``rows`` (flat per-fold numbers: e_d px,
    NCE, NCE vs truth, straightness px, field RMS px, train and test side by side) and ``mean``
    (the rows averaged). Bad splits or options -> InputError; a fold that leaves the method too
    few training views -> EstimationError naming the fold (raised by the method, re-raised with
    the fold's view count).
    """
    name, fn = _resolve_method(method)
    _check_options(name, fn, options)
    splits = split_views(obs, test=test) if test is not None else split_views(obs, kfold=kfold, seed=seed)
    t = as_truth(truth) if truth is not None else None
    if t is not None:
        _check_truth(t, obs)
    folds, rows = [], []
    for k, (tr, te) in enumerate(splits):
        t0 = time.perf_counter()
        try:
            calib = fn(tr, **options)
        except EstimationError as e:
            raise EstimationError(f"fold {k + 1} of {len(splits)} trains {name} on {len(tr)} views: {e}") from None
        secs = time.perf_counter() - t0
        m_train = evaluate(calib, tr, truth=t, train=tr)
        m_test = evaluate(calib, te, truth=t, train=tr)
        folds.append({"fold": k + 1, "train_views": tr.names, "test_views": te.names, "seconds": secs,
                      "train": m_train, "test": m_test})
        row = {"fold": k + 1, "n_train": len(tr), "n_test": len(te), "seconds": secs}
        for side, m in (("train", m_train), ("test", m_test)):
            for key, val in _flat(m).items():
                row[f"{side}_{key}"] = val
        rows.append(row)
    mean = {}
    for key in rows[0]:
        if key == "fold":
            continue
        vals = [r[key] for r in rows if r.get(key) is not None]
        mean[key] = float(np.mean(vals)) if vals else None
    return _jsonable({"method": name, "options": options, "folds": folds, "rows": rows, "mean": mean})


test_error.__test__ = False  # not a pytest test when imported into a test module
