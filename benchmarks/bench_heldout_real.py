"""Held-out reprojection error on real data: OpenCV's models vs lenscal, one fixed protocol.

Run (from the repo root)::

    PYTHONPATH=src python benchmarks/bench_heldout_real.py [--data ../shared/data] [--json out.json]
        [--lenscal "default:" --lenscal "r4p:radial=4,prism=true" ...] [--only NAME ...]

Data: every ``DIR/*/corners.<detector>.json`` (``lenscal.observations/1``), loaded with
``skip_empty=True`` (views with no detected corner are dropped, for every method); a row is
``dir[detector]``. Skips cleanly when DIR is absent.

Protocol (:func:`heldout_rms`):

- 4 folds over the views in file order: fold i = views i, i+4, i+8, ...; fit on the other folds.
- Pose of each held-out view with the fitted model (K, undistort, distort): undistort its
  corners, ``cv2.solvePnP`` (IPPE, then ``solvePnPRefineLM``) on the ideal points with K and no
  distortion, then Levenberg-Marquardt over the 6 pose parameters (scipy ``least_squares``,
  method="lm", finite differences) on the reprojection error IN THE DISTORTED IMAGE:
  residual = distort(K proj(R p + t)) - observed corner. The same pose procedure for every method.
- Metric: per-corner RMS (sqrt of the mean squared 2-D distance) pooled over all held-out corners
  of all folds.

Methods: ``cv2.calibrateCamera`` with 5 coefficients (flags 0), rational (CALIB_RATIONAL_MODEL),
rational + thin prism; ``cv2.fisheye.calibrate`` (4 coefficients; RECOMPUTE_EXTRINSIC | FIX_SKEW |
USE_INTRINSIC_GUESS from the 5-coefficient K of the same training views, D = 0). All with criteria
(COUNT+EPS, 1000, 1e-14). Their "undistort" is the converged inverse (``cv2.undistortPoints`` /
``cv2.fisheye.undistortPoints`` with criteria (COUNT+EPS, 100, 1e-12); points whose round trip
misses by > 1e-3 px are NaN and left out of the PnP start only), "distort" is
``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``. lenscal: ``lenscal.calibrate(obs,
method="hmldc", **options)`` per ``--lenscal NAME:key=value,...`` (values JSON scalars).
A fit that raises is reported as failed with its reason.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

import lenscal

ROOT = Path(__file__).resolve().parents[1]
CRIT_FIT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-14)
CRIT_INV = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
DEFAULT_LENSCAL = ["default:", "paper:radial=2", "r4p:radial=4,prism=true", "rational:model=rational",
                   "fisheye:model=fisheye"]
OPENCV = {"cv5": 0, "cv-rational": cv2.CALIB_RATIONAL_MODEL,
          "cv-rational+prism": cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL, "cv-fisheye": None}


# ---------------------------------------------------------------- protocol

def _project(K, rvec, tvec, p3):
    """Ideal pixels of board points p3 (N, 3) under pose (rvec, tvec)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    x = p3 @ R.T + np.asarray(tvec, float).ravel()
    xn = np.column_stack([x[:, 0] / x[:, 2], x[:, 1] / x[:, 2], np.ones(len(x))])
    return (xn @ K.T)[:, :2]


def view_pose(K, undistort, distort, p3, q):
    """Pose (rvec, tvec) of one view with corners q (N, 2, all valid) of board points p3 (N, 3)."""
    ideal = undistort(q)
    ok = np.all(np.isfinite(ideal), axis=1)
    if ok.sum() < 4:
        raise RuntimeError(f"undistort converged on only {ok.sum()} corners")
    obj, img = p3[ok].astype(np.float64), ideal[ok].astype(np.float64)
    flag = cv2.SOLVEPNP_IPPE if np.allclose(p3[:, 2], 0) else cv2.SOLVEPNP_ITERATIVE
    good, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=flag)
    if not good:
        raise RuntimeError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)

    def resid(x):
        r = distort(_project(K, x[:3], x[3:], p3)) - q
        return np.where(np.isfinite(r), r, 1e3).ravel()  # NaN = the model's inverse did not converge

    sol = least_squares(resid, np.r_[rvec.ravel(), tvec.ravel()], method="lm", xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=2000)
    return sol.x[:3], sol.x[3:]


def heldout_squared_errors(obs, K, undistort, distort, views):
    """Squared reprojection errors px^2 of every corner of ``views`` (indices), each view posed by
    :func:`view_pose` with the fitted model (K, undistort, distort)."""
    p3_all = obs.board.object_points()
    d2 = []
    for j in views:
        v = obs.views[j]
        q, p3 = v.corners[v.valid], p3_all[v.valid]
        rvec, tvec = view_pose(K, undistort, distort, p3, q)
        d2.append(np.sum((distort(_project(K, rvec, tvec, p3)) - q) ** 2, axis=1))
    return np.concatenate(d2)


def heldout_rms(obs, fit, folds=4) -> dict:
    """Held-out RMS of ``fit(obs_train) -> (K, undistort_fn, distort_fn)`` on ``obs``: fold i =
    views i, i+folds, ...; each held-out view's pose by :func:`view_pose`; RMS pooled over all
    held-out corners. Returns rms_px, n_corners, fold_rms_px, fit_seconds (per fold), failed
    (None or the first failure's reason)."""
    sq, n, fold_rms, secs = 0.0, 0, [], []
    idx = np.arange(len(obs.views))
    for i in range(folds):
        test, train = idx[idx % folds == i], idx[idx % folds != i]
        if not len(test):
            continue
        try:
            t0 = time.perf_counter()
            K, und, dist = fit(obs.subset(train.tolist()))
            secs.append(time.perf_counter() - t0)
            d2 = heldout_squared_errors(obs, K, und, dist, test)
            if not np.all(np.isfinite(d2)):
                raise RuntimeError(f"{int((~np.isfinite(d2)).sum())} held-out corners could not be distorted")
        except Exception as e:  # noqa: BLE001 - a failed fit is a result of the benchmark
            return dict(rms_px=None, n_corners=None, fold_rms_px=fold_rms, fit_seconds=secs,
                        failed=f"fold {i}: {type(e).__name__}: {e}")
        fold_rms.append(float(np.sqrt(d2.mean())))
        sq, n = sq + float(d2.sum()), n + d2.size
    return dict(rms_px=float(np.sqrt(sq / n)), n_corners=n, fold_rms_px=fold_rms, fit_seconds=secs, failed=None)


# ---------------------------------------------------------------- methods

def _cv_points(obs):
    p3 = obs.board.object_points().astype(np.float64)
    objs, imgs = [], []
    for v in obs.views:
        ok = v.valid
        objs.append(p3[ok].reshape(-1, 1, 3))
        imgs.append(v.corners[ok].astype(np.float64).reshape(-1, 1, 2))
    return objs, imgs


def _round_trip_nan(undistort, distort):
    def und(q):
        u = undistort(q)
        bad = ~(np.linalg.norm(distort(u) - q, axis=1) <= 1e-3)
        u[bad] = np.nan
        return u
    return und


def fit_opencv(flags):
    """fit(obs) for ``cv2.calibrateCamera`` with ``flags``."""
    def fit(obs):
        objs, imgs = _cv_points(obs)
        _, K, D, _, _ = cv2.calibrateCamera(objs, imgs, obs.image_size, None, None, flags=flags, criteria=CRIT_FIT)
        Kinv = np.linalg.inv(K)

        def distort(q):
            x = np.column_stack([q, np.ones(len(q))]) @ Kinv.T
            return cv2.projectPoints(x / x[:, 2:], np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)

        def undistort(q):
            src = np.ascontiguousarray(q, np.float64).reshape(-1, 1, 2)
            return cv2.undistortPoints(src, K, D, P=K, criteria=CRIT_INV).reshape(-1, 2)
        return K, _round_trip_nan(undistort, distort), distort
    return fit


def fit_fisheye(obs):
    """fit(obs) for ``cv2.fisheye.calibrate`` started from the 5-coefficient K."""
    objs, imgs = _cv_points(obs)
    _, K0, _, _, _ = cv2.calibrateCamera(objs, imgs, obs.image_size, None, None, flags=0, criteria=CRIT_FIT)
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    _, K, D, _, _ = cv2.fisheye.calibrate(objs, imgs, obs.image_size, K0.copy(), np.zeros((4, 1)), flags=flags,
                                          criteria=CRIT_FIT)
    Kinv = np.linalg.inv(K)

    def distort(q):
        x = np.column_stack([q, np.ones(len(q))]) @ Kinv.T
        x = (x / x[:, 2:]).reshape(-1, 1, 3)
        return cv2.fisheye.projectPoints(x, np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)

    def undistort(q):
        src = np.ascontiguousarray(q, np.float64).reshape(-1, 1, 2)
        return cv2.fisheye.undistortPoints(src, K, D, P=K, criteria=CRIT_INV).reshape(-1, 2)
    return K, _round_trip_nan(undistort, distort), distort


def fit_lenscal(options):
    def fit(obs):
        c = lenscal.calibrate(obs, method="hmldc", **options)
        return np.asarray(c.camera_matrix, float), c.undistort, c.distort
    return fit


def parse_variant(spec):
    """'name:key=value,...' -> (name, options); values as JSON scalars, else strings."""
    name, _, rest = spec.partition(":")
    opts = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        k, eq, val = item.partition("=")
        if not eq:
            raise SystemExit(f"--lenscal {spec!r}: expected key=value, got {item!r}")
        try:
            opts[k.strip()] = json.loads(val)
        except json.JSONDecodeError:
            opts[k.strip()] = val.strip()
    return name.strip() or "default", opts


# ---------------------------------------------------------------- driver

def datasets(data: Path, only):
    for f in sorted(data.glob("*/corners.*.json")):
        name = f"{f.parent.name}[{f.name[len('corners.'):-len('.json')]}]"
        if not only or any(o in name for o in only):
            yield name, f


def run(data: Path, variants, only=(), folds=4, opencv_cache=None):
    """Every method on every data set. ``opencv_cache``: a JSON file keeping OpenCV's results
    between runs (they do not change with lenscal; cv2.fisheye takes most of the time)."""
    methods = {"cv5": fit_opencv(OPENCV["cv5"]), "cv-rational": fit_opencv(OPENCV["cv-rational"]),
               "cv-rational+prism": fit_opencv(OPENCV["cv-rational+prism"]), "cv-fisheye": fit_fisheye}
    methods.update({f"lenscal {name}": fit_lenscal(opts) for name, opts in variants})
    cache = json.loads(opencv_cache.read_text()) if opencv_cache and opencv_cache.exists() else {}
    out = {}
    for name, path in datasets(data, only):
        obs = lenscal.load_observations(path, skip_empty=True)
        row = {"views": len(obs.views), "methods": {}}
        for m, fit in methods.items():
            key = f"{name}|{m}|{folds}"
            if m in OPENCV and key in cache:
                row["methods"][m] = cache[key]
                continue
            t0 = time.perf_counter()
            r = heldout_rms(obs, fit, folds)
            r["seconds"] = time.perf_counter() - t0
            row["methods"][m] = r
            if m in OPENCV:
                cache[key] = r
            status = f"{r['rms_px']:.4f} px" if r["failed"] is None else f"FAILED {r['failed']}"
            print(f"  {name:36s} {m:22s} {status}  ({r['seconds']:.1f} s)", flush=True)
        cv = {m: r["rms_px"] for m, r in row["methods"].items() if m in OPENCV and r["rms_px"] is not None}
        row["best_opencv"] = min(cv, key=cv.get) if cv else None
        out[name] = row
    if opencv_cache:
        opencv_cache.write_text(json.dumps(cache))
    return out


def table(results, variants):
    lc = [f"lenscal {n}" for n, _ in variants]
    cols = list(OPENCV) + lc
    head = ["data set", "views"] + cols + ["best OpenCV"] + [f"{n} / best" for n, _ in variants]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    notes = []
    for name, row in results.items():
        ms = row["methods"]
        cells = [name, str(row["views"])]
        for m in cols:
            r = ms[m]
            if r["failed"] is None:
                cells.append(f"{r['rms_px']:.3f}")
            else:
                cells.append(f"failed [{len(notes) + 1}]")
                notes.append(f"[{len(notes) + 1}] {name} {m}: {r['failed']}")
        best = row["best_opencv"]
        b = ms[best]["rms_px"] if best else None
        cells.append(f"{b:.3f} ({best})" if best else "-")
        for m in lc:
            v = ms[m]["rms_px"]
            cells.append(f"{v / b:.2f}x" if (b and v is not None) else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + [""] + notes)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--lenscal", action="append", metavar="NAME:key=value,...",
                    help=f"lenscal variant (repeatable); default {' '.join(DEFAULT_LENSCAL)}")
    ap.add_argument("--only", nargs="*", default=(), help="data sets whose row name contains any of these")
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--json", type=Path, help="write all numbers to this file")
    ap.add_argument("--opencv-cache", type=Path, metavar="FILE",
                    help="keep OpenCV's results in FILE between runs (computed when absent)")
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"no data directory {a.data}; skipped")
        return 0
    variants = [parse_variant(s) for s in (a.lenscal or DEFAULT_LENSCAL)]
    t0 = time.perf_counter()
    print(f"OpenCV {cv2.__version__}, lenscal {lenscal.__version__}; {a.folds} folds; data {a.data}", flush=True)
    results = run(a.data, variants, a.only, a.folds, a.opencv_cache)
    wall = time.perf_counter() - t0
    print("\nHeld-out RMS px (pooled over all held-out corners; pose by PnP + LM in the distorted image)\n")
    print(table(results, variants))
    print(f"\ntotal wall time {wall:.1f} s")
    if a.json:
        a.json.write_text(json.dumps({"opencv": cv2.__version__, "folds": a.folds, "wall_seconds": wall,
                                      "lenscal_variants": {n: o for n, o in variants}, "results": results},
                                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
