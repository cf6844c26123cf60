"""The numbers of the report, computed (no figures, no HTML): metrics, residuals, uncertainty, the
distortion field, the images to show."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .._io import jsonable
from ..calibration import Calibration
from ..errors import EstimationError, InputError, LenscalError
from ..images import IMAGE_EXTENSIONS
from ..models import OpenCVModel, PolynomialModel
from .markup import _esc, _isnum

_MAX_IMAGES = 2


def _safe(fn, *args, **kw):
    """(value, None) or (None, message) when the metric cannot be computed for this data."""
    try:
        return fn(*args, **kw), None
    except InputError:
        raise
    except (EstimationError, LenscalError, ImportError, np.linalg.LinAlgError) as e:
        return None, f"{type(e).__name__}: {e}"


def _nice_down(x) -> float:
    """The largest of 1, 2, 5 x 10^k not above ``x`` (> 0)."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10 ** e <= x * (1 + 1e-12):
            return float(m * 10 ** e)
    return float(10 ** e)


def _check_inputs(calib, obs, test, truth):
    from ..evaluation import as_truth, check_compatible
    if not isinstance(calib, Calibration):
        raise InputError(f"`calib` must be a lenscal.Calibration, got {type(calib).__name__}")
    check_compatible(calib, obs, "obs")
    if len(obs) == 0:
        raise InputError("`obs` has no views: the report needs the training observations")
    if test is not None:
        check_compatible(calib, test, "test")
        if test.board != obs.board:
            raise InputError(f"`test` board {test.board!r} differs from the board of `obs` {obs.board!r}")
        if len(test) == 0:
            raise InputError("`test` has no views")
    t = None
    if truth is not None:
        t = as_truth(truth)
        if tuple(t["image_size"]) != tuple(calib.image_size):
            raise InputError(f"the truth is for {t['image_size'][0]}x{t['image_size'][1]} px images but the model "
                             f"is for {calib.image_size[0]}x{calib.image_size[1]} px images")
        if t["board"] != obs.board:
            raise InputError(f"the truth's board {t['board']!r} differs from the board of `obs` {obs.board!r}")
        for name, o in (("obs", obs), ("test", test)):
            if o is None:
                continue
            missing = [n for n in o.names if n not in t["poses"]]
            if missing:
                raise InputError(f"view {missing[0]!r} of `{name}` is not in the truth "
                                 f"({len(missing)} of {len(o)} views missing)")
    return t


def _has_K(calib) -> bool:
    K = calib.camera_matrix
    return K is not None and np.shape(K) == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0


def _metrics(calib, obs, truth, train):
    """evaluate() when the model has K; else the pinhole-free metrics only. Errors as notes."""
    from lenscal import evaluation as ev
    notes = []
    if _has_K(calib):
        m, err = _safe(ev.evaluate, calib, obs, truth=truth, train=train)
        if m is not None:
            return m, notes
        few = [v.name for v in obs.views if v.count < 6]
        if few and len(few) < len(obs):  # retry without the views that have too few corners for a pose
            m, _ = _safe(ev.evaluate, calib, obs.subset([v.name for v in obs.views if v.count >= 6]),
                         truth=truth, train=train)
            if m is not None:
                notes.append(f"{len(few)} view(s) with fewer than 6 corners are left out of the metrics "
                             f"({_esc(', '.join(few[:5]))}{', ...' if len(few) > 5 else ''}): {_esc(err)}")
                return m, notes
        notes.append(f"e_d and NCE could not be computed: {_esc(err)}")
    else:
        notes.append("the model has no camera matrix K: e_d and NCE (which need a pose) are not available; "
                     "residuals use a per-view homography")
    m = {"method": calib.method, "n_views": len(obs), "n_points": int(sum(v.count for v in obs.views)),
         "views": obs.names, "e_d": None, "nce": None}
    for key, fn in (("straightness", ev.straightness_error), ("cross_ratio", ev.cross_ratio_error)):
        m[key], err = _safe(fn, calib, obs)
        if err:
            notes.append(f"{key}: {_esc(err)}")
    if truth is not None:
        m["field"], err = _safe(ev.field_errors, calib, truth, train=train)
        if err:
            notes.append(f"field error: {_esc(err)}")
        m["parameters"], err = _safe(ev.parameter_errors, calib, truth["distortion"], truth_K=truth["K"])
    return jsonable(m), notes


def _residuals(calib, obs, metrics):
    """Per view: (observed corners (N, 2), residual observed - reprojected (N, 2), NaN = none), and
    how the pose was obtained."""
    from ..estimation.pinhole import apply_homography, fit_homography, project
    p3 = obs.board.object_points()
    ed = (metrics or {}).get("e_d") or {}
    poses = ed.get("views") or {}
    out = {}
    source = "pose" if poses else "homography"
    for v in obs.views:
        q = np.asarray(v.corners, float)
        qr = None
        pv = poses.get(v.name)
        if pv and pv.get("rvec") is not None:
            qr = calib.distort(project(p3, calib.camera_matrix, np.asarray(pv["rvec"], float),
                                       np.asarray(pv["tvec"], float)))
        else:
            qi = calib.undistort(q)
            try:
                H = fit_homography(p3[:, :2], qi)
                qr = calib.distort(apply_homography(H, p3[:, :2]))
            except EstimationError:
                qr = None
        r = np.full_like(q, np.nan) if qr is None else q - qr
        out[v.name] = (q, r)
    return out, source


def _stack(res):
    if not res:
        return np.zeros((0, 2)), np.zeros((0, 2))
    q = np.concatenate([a for a, _ in res.values()])
    r = np.concatenate([b for _, b in res.values()])
    ok = np.all(np.isfinite(q), 1) & np.all(np.isfinite(r), 1)
    return q[ok], r[ok]


def _rms(r):
    r = np.asarray(r, float)
    r = r[np.all(np.isfinite(r), 1)] if r.ndim == 2 else r[np.isfinite(r)]
    if r.size == 0:
        return None
    d2 = np.sum(r * r, axis=1) if r.ndim == 2 else r * r
    return float(np.sqrt(d2.mean()))


def _uncertainty(calib):
    """Standard deviations by theta name (on the model's own scale), correlation, condition number."""
    d = calib.diagnostics or {}
    fit = d.get("distortion_fit") if isinstance(d.get("distortion_fit"), dict) else {}
    refined = isinstance(d.get("refine"), dict) and isinstance(d["refine"].get("uncertainty"), dict)
    u = d["refine"]["uncertainty"] if refined else fit.get("uncertainty")
    out = {"std": {}, "names": [], "corr": None, "cond": None, "sigma_px": None, "source": None, "notes": []}
    m = calib.distortion
    if isinstance(u, dict) and u.get("names") and u.get("std") is not None:
        try:
            names = [str(n) for n in u["names"]]
            std = np.asarray(u["std"], float).ravel()
            if std.size != len(names):
                raise ValueError("std and names differ in length")
            corr = u.get("correlation")
            corr = None if corr is None else np.asarray(corr, float)
            if corr is not None and corr.shape != (len(names), len(names)):
                corr = None
            s_fit = u.get("scale_px", fit.get("scale_during_fit"))  # lenscal >= 0.1 stores it on the model's scale
            if isinstance(m, PolynomialModel) and _isnum(s_fit) and s_fit > 0 and m.scale[0] == m.scale[1] \
                    and abs(m.scale[0] / s_fit - 1) > 1e-12:
                f = float(m.scale[0]) / float(s_fit)
                for i, n in enumerate(names):
                    if n.startswith("k") and n[1:].isdigit():
                        std[i] *= f ** (2 * int(n[1:]))
                    elif n[:1] in ("p", "s") and n[1:].isdigit():
                        std[i] *= f
                out["notes"].append(f"standard deviations re-expressed from the fit's normalisation scale "
                                    f"{float(s_fit):.6g} px to the model's {float(m.scale[0]):.6g} px")
            out.update(std=dict(zip(names, std.tolist())), names=names, corr=corr,
                       cond=float(u["condition_number"]) if _isnum(u.get("condition_number")) else None,
                       sigma_px=float(u["sigma_px"]) if _isnum(u.get("sigma_px")) else None,
                       source=("full joint refinement" if refined else "distortion fit")
                       + " (Gauss-Newton covariance, residual variance from the fit)")
            if isinstance(d.get("refine"), dict) and not refined:
                out["notes"].append("these come from the distortion fit before the full joint refinement "
                                    "(refine='full'); the refined parameters may differ by about that much")
        except (TypeError, ValueError, KeyError) as e:
            out["notes"].append(f"diagnostics.distortion_fit.uncertainty is unreadable ({_esc(e)})")
    elif isinstance(d.get("std"), dict):
        std = {str(k): float(v) for k, v in d["std"].items() if _isnum(v)}
        out.update(std=std, names=list(std), source="the method's own standard deviations (diagnostics.std)")
    return out


_POLY_MEANING = {"k": "radial, term x&middot;r<sup>{e}</sup>", "p1": "tangential (decentring), "
                 "(3x&sup2;+y&sup2;, 2xy)", "p2": "tangential (decentring), (2xy, x&sup2;+3y&sup2;)",
                 "s1": "thin prism, (r&sup2;, 0)", "s2": "thin prism, (0, r&sup2;)"}


_CV_MEANING = {"k1": "radial numerator, r&sup2;", "k2": "radial numerator, r<sup>4</sup>",
               "k3": "radial numerator, r<sup>6</sup>", "k4": "radial denominator, r&sup2;",
               "k5": "radial denominator, r<sup>4</sup>", "k6": "radial denominator, r<sup>6</sup>",
               "p1": "tangential, (2xy, r&sup2;+2y&sup2;)", "p2": "tangential, (r&sup2;+2x&sup2;, 2xy)",
               "s1": "thin prism, u: r&sup2;", "s2": "thin prism, u: r<sup>4</sup>",
               "s3": "thin prism, v: r&sup2;", "s4": "thin prism, v: r<sup>4</sup>"}


def _meaning(model, name):
    if isinstance(model, PolynomialModel):
        if name.startswith("k"):
            return _POLY_MEANING["k"].format(e=2 * int(name[1:]))
        return _POLY_MEANING.get(name, "")
    if isinstance(model, OpenCVModel):
        return _CV_MEANING.get(name, "")
    return ""


def _corner_effects(model, size):
    """Per coefficient: the largest |d q / d coeff| (px per unit) over the four image corners."""
    w, h = size
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
    try:
        _, _, dth = model.forward(corners, jacobians=True)
    except (LenscalError, ValueError, FloatingPointError):
        return {}
    n = len(model.param_names)
    mag = np.hypot(dth[:, 0, :n], dth[:, 1, :n]).max(axis=0)
    return dict(zip(model.param_names, mag.tolist()))


def _distortion_field(calib, size, nx, ny):
    from ..evaluation import image_grid
    q = image_grid(size, nx, ny)
    d = calib.undistort(q) - q
    return q, d


def _cells(size):
    w, h = size
    nxc = 16
    nyc = max(2, int(round(nxc * h / w)))
    return nxc, nyc


def _exaggeration(r_all, size, frac):
    """A 1-2-5 exaggeration that draws the 95th-percentile residual at ``frac`` of the image width."""
    d = np.hypot(r_all[:, 0], r_all[:, 1]) if len(r_all) else np.zeros(0)
    p95 = float(np.percentile(d, 95)) if d.size else 0.0
    if p95 <= 0:
        return 1.0, 1.0
    exag = _nice_down(frac * size[0] / p95)
    return exag, _nice_down(p95 * 2)


def _stride(board, n_views, max_arrows):
    """Board mask keeping every s-th corner along rows and columns, s the smallest stride that
    leaves at most ``max_arrows`` arrows over ``n_views`` views (s = 1 keeps all)."""
    s = 1
    while n_views * math.ceil(board.rows / s) * math.ceil(board.cols / s) > max_arrows:
        s += 1
    r, c = np.divmod(np.arange(board.size), board.cols)
    return s, (r % s == 0) & (c % s == 0)


def _image_paths(images, view_names):
    """Up to two image files: views named like the file first, then in name order."""
    if images is None:
        return [], []
    if isinstance(images, (str, Path)) or hasattr(images, "__fspath__"):
        folder = Path(images)
        if not folder.exists():
            raise InputError(f"images folder '{folder}' does not exist")
        if not folder.is_dir():
            raise InputError(f"--images '{folder}' is not a folder")
        paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    else:
        try:
            paths = [Path(p) for p in images]
        except TypeError:
            raise InputError("`images` must be a folder or a list of image files") from None
    notes = []
    if not paths:
        notes.append("no image files (" + ", ".join(IMAGE_EXTENSIONS) + ") were found")
    names = set(view_names)
    matched = [p for p in paths if p.name in names or p.stem in names or str(p) in names]
    rest = [p for p in paths if p not in matched]
    return (matched + rest)[:_MAX_IMAGES], notes


def _view_for_path(p, obs_sets):
    for label, o in obs_sets:
        if o is None:
            continue
        for v in o.views:
            if v.name in (p.name, p.stem, str(p)):
                return label, v
    return None, None


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d
