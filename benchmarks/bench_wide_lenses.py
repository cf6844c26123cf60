"""Strongly distorted simulated lenses: lenscal's default against OpenCV's models and every fixed
lenscal model, by the residual distortion field against the truth.

Run (from the repo root)::

    python benchmarks/bench_wide_lenses.py [--seeds 5] [--sigmas 0.1 0.5] [--levels fisheye rational division]
    python benchmarks/bench_wide_lenses.py --levels mustache tilted decentred equisolid telephoto
        [--json out.json]

Data: ``lenscal.simulate(level, sigma, rng=seed)`` (15 training views, 28 x 40 corners,
640 x 480, tilts to 70 degrees) for the simulator's wide lenses: "fisheye" (Kannala-Brandt,
f = 330 px, ~136 degrees diagonal), "rational" (OpenCV's 8-coefficient model, ~133 degrees),
"division" (rational 0/1, k = -0.35); and lenses never tuned on (:data:`UNSEEN`: "mustache",
"tilted", "decentred", "equisolid", "telephoto"). Metric (:func:`lenscal.evaluation.field_error`): the
undistortion of each calibration against the true one after the best homography (any homography
of an ideal image is equally pinhole), px RMS, over

- ``image``: a 33 x 25 grid over the whole image;
- ``boards``: the pixels of a 65 x 49 grid inside the convex hull of the training corners (the
  homography fitted there).

Also the whole image's error in the captured image (``lenscal.methods.spread.ray_distances``
against the truth: where each model's ray lands, px of the image; the ideal image magnifies a wide
lens's periphery by sec^2 of the angle). Points where a model's undistortion fails (no converged inverse, beyond its domain) are counted;
the RMS is given over the points every method undistorts (the fair comparison: OpenCV's inverses
fail at the corners of wide images, and scored without them a model looks better than it is) and
over each method's own points. Methods: lenscal's default (``lenscal.calibrate(obs)``, the model chosen from the
data); every fixed lenscal model of :data:`FIXED`; OpenCV's ``cv2.calibrateCamera`` with 5
coefficients, rational (8), rational + thin prism (12), and ``cv2.fisheye.calibrate`` (as in
``bench_heldout_real.py``: criteria 1000 iterations / 1e-14, fisheye started from the
5-coefficient K; undistortion = the converged inverse, NaN where its round trip misses by more
than 1e-3 px). Printed: per level and noise, the mean over seeds of each method's errors, the
best OpenCV model and the best fixed lenscal model (by the mean over seeds), and the ratios the
targets of issue 10 name.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import lenscal
from lenscal.evaluation.field import field_error, image_grid, inside_polygon, training_region
from lenscal.models import make_model
from lenscal.methods.spread import ray_distances

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_heldout_real import OPENCV, fit_fisheye, fit_opencv  # noqa: E402

FIXED = {
    "poly r2t": dict(radial=2), "poly r3t": dict(radial=3), "poly r4t": dict(radial=4), "poly r5t": dict(radial=5),
    "poly r6t": dict(radial=6), "poly r6tp": dict(radial=6, prism=True),
    "rational 0/1t": dict(model="rational", num=0, den=1), "rational 1/2t": dict(model="rational", num=1, den=2),
    "rational 2/2t": dict(model="rational", num=2, den=2), "rational 3/3t": dict(model="rational", num=3, den=3),
    "rational 2/2tp": dict(model="rational", num=2, den=2, prism=True),
    "fisheye r2t": dict(model="fisheye", radial=2), "fisheye r3t": dict(model="fisheye", radial=3),
    "fisheye r4t": dict(model="fisheye", radial=4),
}


# Lenses the selection was never tuned on (``--levels`` names beside the simulator's own): each
# is (family, options, coefficients, centre px, focal px) on the same 640 x 480 sensor, the
# coefficients on the scale of the focal length.
UNSEEN = {
    # a "mustache" lens: barrel in the centre, pincushion towards the corners (OpenCV's k1 < 0 < k2)
    "mustache": ("opencv", {"n": 5}, [-0.25, 0.35, 0.0, 0.0, 0.0], (322.0, 238.0), 500.0),
    # a tilted sensor (OpenCV's 14 coefficients, tauX 1.1 deg, tauY -1.7 deg) on a moderate barrel lens
    "tilted": ("opencv", {"n": 14}, [-0.2, 0.05, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.02, -0.03], (320.0, 240.0), 600.0),
    # strong decentring: the paper's polynomial about a centre 29 px off the principal point
    "decentred": ("polynomial", {"radial": 2, "tangential": True}, [-0.25, 0.02, 0.004, -0.003], (345.0, 225.0),
                  700.0),
    # an equisolid fisheye (r = 2 f sin(theta / 2): cv2.fisheye's series of it) of ~167 degrees diagonal
    "equisolid": ("kannala_brandt", {}, [-1 / 24, 1 / 1920, -1 / 322560, 1 / 92897280], (321.0, 241.0), 300.0),
    # a long lens with a little pincushion (focal 2000 px: weak perspective)
    "telephoto": ("polynomial", {"radial": 1, "tangential": False}, [0.02], (318.0, 243.0), 2000.0),
}


def simulate_lens(level, sigma, seed):
    """The simulator's ``level`` or an :data:`UNSEEN` lens."""
    if level not in UNSEEN:
        return lenscal.simulate(level, sigma, rng=seed)
    family, config, coeffs, centre, focal = UNSEEN[level]
    truth = make_model(family, centre=centre, scale=focal, coeffs=coeffs, **config)
    return lenscal.simulate("hard", sigma, rng=seed, distortion=truth, focal=focal)


class _Undistort:
    """A duck-typed model for field_error: only ``undistort``."""

    def __init__(self, fn):
        self.undistort = fn


def field(undistort_model, truth, size, region):
    """Per place ("image", "boards"): the residual distance px at every point (NaN where the model
    fails), the RMS over the points it undistorts and their failures."""
    out = {}
    for name, pts in (("image", image_grid(size)), ("boards", region)):
        try:
            fe = field_error(undistort_model, truth, size, points=pts)
            d = np.hypot(fe["residual"][:, 0], fe["residual"][:, 1])
            out[name] = {"rms": fe["rms"], "failed": fe["failed"], "points": len(pts), "d": d.tolist()}
        except Exception as e:  # noqa: BLE001 - a failed model is a result
            out[name] = {"rms": None, "failed": len(pts), "points": len(pts), "error": str(e),
                         "d": [float("nan")] * len(pts)}
    # where the model's rays land in the captured image, against the truth's (px of the image)
    try:
        dc = ray_distances(undistort_model, truth, image_grid(size))
        dc = None if dc is None else dc[np.isfinite(dc)]
        out["image"]["captured"] = float(np.sqrt(np.mean(dc ** 2))) if dc is not None and dc.size else None
    except Exception:  # noqa: BLE001
        out["image"]["captured"] = None
    return out


def run_one(level, sigma, seed):
    sim = simulate_lens(level, sigma, seed)
    size = sim.train.image_size
    truth = sim.camera.distortion
    hull = training_region(sim.train)
    g = image_grid(size, 65, 49)
    region = g[inside_polygon(g, hull)]
    rows = {}
    t0 = time.perf_counter()
    calib = lenscal.calibrate(sim.train)
    rows["lenscal default"] = field(calib.distortion, truth, size, region)
    rows["lenscal default"]["seconds"] = time.perf_counter() - t0
    rows["lenscal default"]["chosen"] = calib.diagnostics.get("model_selection", {}).get("chosen")
    for name, opts in FIXED.items():
        try:
            c = lenscal.calibrate(sim.train, **opts)
            rows[name] = field(c.distortion, truth, size, region)
        except lenscal.LenscalError as e:
            rows[name] = {"image": {"rms": None, "d": None}, "boards": {"rms": None, "d": None}, "error": str(e)}
    for name, flags in OPENCV.items():
        try:
            fit = fit_fisheye if flags is None else fit_opencv(flags)
            _, und, _ = fit(sim.train)
            rows[name] = field(_Undistort(und), truth, size, region)
        except Exception as e:  # noqa: BLE001
            rows[name] = {"image": {"rms": None, "d": None}, "boards": {"rms": None, "d": None}, "error": str(e)}
    # the points every method undistorts: the fair comparison (a model that fails at the image
    # corners would else be scored without them)
    for where in ("image", "boards"):
        ds = [np.asarray(r[where]["d"], float) for r in rows.values() if r[where].get("d") is not None]
        common = np.all([np.isfinite(d) for d in ds], axis=0)
        for r in rows.values():
            d = r[where].get("d")
            r[where]["rms_common"] = (float(np.sqrt(np.mean(np.asarray(d)[common] ** 2))) if d is not None
                                      and common.any() else None)
            r[where]["common_points"] = int(common.sum())
    return rows


def _mean(runs, method, where, key="rms_common"):
    v = [r[method][where].get(key) for r in runs]
    return None if any(x is None for x in v) else float(np.mean(v))


def _failed(runs, method, where):
    return sum(int(r[method][where].get("failed") or 0) for r in runs if where in r[method])


def summarise(level, sigma, runs):
    methods = list(runs[0])
    fixed = [m for m in methods if m in FIXED]
    cv = [m for m in methods if m in OPENCV]
    print(f"\n### {level}, sigma {sigma} px ({len(runs)} seeds)\n")
    print("| method | whole image: RMS px, common points | own points | failed | captured px, own points | "
          "inside the boards: RMS px, common points | own points | failed |")
    print("|---|---|---|---|---|---|---|---|")
    f = lambda x: "fails" if x is None else f"{x:.4f}"  # noqa: E731
    for m in methods:
        print(f"| {m} | {f(_mean(runs, m, 'image'))} | {f(_mean(runs, m, 'image', 'rms'))} | "
              f"{_failed(runs, m, 'image')} | {f(_mean(runs, m, 'image', 'captured'))} | "
              f"{f(_mean(runs, m, 'boards'))} | {f(_mean(runs, m, 'boards', 'rms'))} | {_failed(runs, m, 'boards')} |")
    pts = {w: int(np.mean([r["lenscal default"][w]["common_points"] for r in runs])) for w in ("image", "boards")}
    print(f"\ncommon points (mean per seed): image {pts['image']} of 825, boards {pts['boards']}")
    chosen = {}
    for r in runs:
        chosen[r["lenscal default"]["chosen"]] = chosen.get(r["lenscal default"]["chosen"], 0) + 1
    secs = np.mean([r["lenscal default"]["seconds"] for r in runs])
    print(f"\nchosen: {', '.join(f'{k} x{n}' for k, n in chosen.items())}; default's mean time {secs:.2f} s")
    out = {}
    for where in ("image", "boards"):
        d = _mean(runs, "lenscal default", where)
        ok = lambda ms: [m for m in ms if _mean(runs, m, where) is not None]  # noqa: E731
        best_cv = min(ok(cv), key=lambda m: _mean(runs, m, where), default=None)
        best_fx = min(ok(fixed), key=lambda m: _mean(runs, m, where), default=None)
        bc = _mean(runs, best_cv, where) if best_cv else None
        bf = _mean(runs, best_fx, where) if best_fx else None
        out[where] = dict(default=d, best_opencv=best_cv, best_opencv_rms=bc, best_fixed=best_fx, best_fixed_rms=bf)
        print(f"{where}: default {f(d)}; best OpenCV {best_cv} {f(bc)} (default / it = "
              f"{d / bc if d and bc else float('nan'):.2f}); best fixed lenscal {best_fx} {f(bf)} "
              f"(default / it = {d / bf if d and bf else float('nan'):.2f})")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.1, 0.5])
    ap.add_argument("--levels", nargs="+", default=["fisheye", "rational", "division"])
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    results = {}
    for level in a.levels:
        for sigma in a.sigmas:
            runs = [run_one(level, sigma, s) for s in range(a.seeds)]
            results[f"{level} {sigma}"] = {"summary": summarise(level, sigma, runs), "runs": runs}
            sys.stdout.flush()
    if a.json:
        for res in results.values():  # the per-point distances stay out of the file
            for run in res["runs"]:
                for r in run.values():
                    for w in ("image", "boards"):
                        r[w].pop("d", None)
        a.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
