"""ChArUco boards: lenscal's detector against OpenCV's, and what views reaching the image corners
bring to the calibration (issue 12).

1. Detection: a 12 x 9-square ChArUco board (20 mm squares, 15 mm DICT_5X5_100 markers) in
   ``--views`` rendered, distorted 640 x 480 views of the paper's "hard" lens (and ``--level``
   others), half of them cut by the image border across an image corner
   (:func:`lenscal.evaluation.render_charuco.charuco_poses`), with exact truth; clean and with
   blur 0.7 px + noise sigma 2 grey levels. Per detector: the share of the visible corners found,
   corners more than 1 px from the truth of their id ("wrong"), RMS and max error of the others,
   and ms per image (best of ``--repeat``, one thread, with the ratio to OpenCV's). Detectors:
   lenscal's :func:`lenscal.detect.charuco.detect_charuco`; OpenCV's ``cv2.aruco.CharucoDetector``
   (``detectBoard``, default parameters); OpenCV's then ``cv2.cornerSubPix`` (half-window 0.2 of
   the local square: inside the white gap and the markers' black border, 0.23 squares here).
2. Calibration, the whole-image field error (``lenscal.evaluation.field.field_error``: the residual
   distortion against the truth over a 33 x 25 grid spanning the image, after the best homography)
   of lenscal's default calibration (hmldc, model chosen from the data) from ``--calib-views``
   ChArUco views reaching the image corners (half cut across a corner, as above) against the same
   number of views of the whole board (all inside the image), same tilts, same noise:
   (a) rendered with blur 0.7 + noise 2 and detected by lenscal, ``--seeds`` pose sets;
   (b) the truth corners plus Gaussian noise sigma 0.1 px (the visible ones), ``--seeds-noise`` sets.

Run: ``python benchmarks/bench_charuco.py [--quick] [--views 24] [--level hard ...] [--no-calib | --no-detection]``;
``--write-views DIR --views N`` writes N rendered views (hard lens) and their truth for the CLI.
"""
from __future__ import annotations

import argparse
import time
import warnings

import cv2
import numpy as np

import lenscal
from lenscal.board import CharucoBoard
from lenscal.detect.charuco import detect_charuco, opencv_charuco
from lenscal.evaluation.coverage import image_coverage
from lenscal.evaluation.field import field_error
from lenscal.evaluation.render_charuco import charuco_poses, render_charuco_views, visible_corners
from lenscal.evaluation.synthetic import level_focal, truth_model
from lenscal.estimation.pinhole import project
from lenscal.observations import Observations, View

SIZE = (640, 480)
CB = CharucoBoard(12, 9, spacing=20, marker=15, dictionary="DICT_5X5_100", unit="mm")
CONDITIONS = {"clean": {}, "blur 0.7 + noise 2": {"blur_px": 0.7, "noise_grey": 2.0}}


def _camera(level):
    f = level_focal(level)
    return np.array([[f, 0, SIZE[0] / 2], [0, f, SIZE[1] / 2], [0, 0, 1.0]]), truth_model(level)


def _opencv_subpix(img):
    q = opencv_charuco(img, CB)
    ok = np.all(np.isfinite(q), 1)
    if ok.sum() < 2:
        return q
    G = q.reshape(CB.rows - 1, CB.cols - 1, 2)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        step = np.nanmedian(np.hypot(*np.diff(G, axis=1).reshape(-1, 2).T))
    win = int(np.clip(round(0.2 * step), 2, 11)) if np.isfinite(step) else 3
    out = q.copy()
    out[ok] = cv2.cornerSubPix(img, q[ok].astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)).reshape(-1, 2)
    return out


DETECTORS = {
    "lenscal": lambda img: detect_charuco(img, CB).corners,
    "OpenCV CharucoDetector": lambda img: opencv_charuco(img, CB),
    "OpenCV + cornerSubPix": _opencv_subpix,
}


def _timed(fn, repeat):
    best = np.inf
    for _ in range(max(repeat, 1)):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best * 1e3


def detection_table(level, n_views, repeat, seed=0):
    K, d = _camera(level)
    poses = charuco_poses(CB, K, d, SIZE, n_views, rng=seed)
    rows = []
    for cond, opts in CONDITIONS.items():
        images, truth, visible = render_charuco_views(CB, K, d, SIZE, poses, rng=seed + 1, **opts)
        for name, fn in DETECTORS.items():
            found = seen = wrong = 0
            err, ms = [], []
            fpart = spart = 0
            for img, q, vis, p in zip(images, truth, visible, poses):
                c, t = _timed(lambda: fn(img), repeat)
                ms.append(t)
                ok = np.all(np.isfinite(c), 1)
                e = np.hypot(*(c - q).T)
                wrong += int((ok & ~(e <= 1.0)).sum())
                found += int((ok & vis).sum())
                seen += int(vis.sum())
                if p["partial"]:
                    fpart += int((ok & vis).sum())
                    spart += int(vis.sum())
                err.append(e[ok & (e <= 1.0)])
            e = np.concatenate(err)
            rows.append({"level": level, "condition": cond, "detector": name, "found": found / seen,
                         "found_partial": fpart / max(spart, 1), "wrong": wrong,
                         "rms": float(np.sqrt(np.mean(e ** 2))), "max": float(e.max()),
                         "ms": float(np.median(ms))})
        ref = next(r["ms"] for r in rows if r["condition"] == cond and r["level"] == level
                   and r["detector"] == "OpenCV CharucoDetector")
        for r in rows:
            if r["condition"] == cond and r["level"] == level:
                r["ratio"] = r["ms"] / ref
    return rows


def _views_noise(poses, K, d, sigma, rng):
    board = CB.board
    views = []
    for j, p in enumerate(poses):
        qi = project(board.object_points(), K, p["rvec"], p["tvec"])
        q = d.distort(qi)
        vis = visible_corners(q, qi, d, SIZE, margin=3.0)
        c = q + rng.normal(0, sigma, q.shape)
        c[~vis] = np.nan
        if vis.sum() >= 6:
            views.append(View(f"v{j:02d}", c))
    return Observations(SIZE, board, views)


def _views_rendered(poses, K, d, seed):
    images, _, _ = render_charuco_views(CB, K, d, SIZE, poses, rng=seed, supersample=3, **CONDITIONS["blur 0.7 + noise 2"])
    views = []
    for j, img in enumerate(images):
        r = detect_charuco(img, CB)
        if r.found:
            views.append(View(f"v{j:02d}", r.corners))
    return Observations(SIZE, CB.board, views)


def _field(obs, d):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        calib = lenscal.calibrate(obs)
    fe = field_error(calib.distortion, d, SIZE)
    cov = image_coverage(obs)
    return fe["rms"], fe["max"], cov


def calibration_table(level, n_views, seeds, seeds_noise):
    K, d = _camera(level)
    out = {}
    for kind, n_seeds in (("rendered + detected", seeds), ("truth + noise 0.1 px", seeds_noise)):
        for label, partial in (("whole boards only", 0.0), ("half reaching the image corners", 0.5)):
            rms, mx, cover, corners = [], [], [], []
            for s in range(n_seeds):
                poses = charuco_poses(CB, K, d, SIZE, n_views, partial=partial, rng=100 + s)
                obs = (_views_rendered(poses, K, d, 200 + s) if kind.startswith("rendered")
                       else _views_noise(poses, K, d, 0.1, np.random.default_rng(300 + s)))
                r, m, cov = _field(obs, d)
                rms.append(r)
                mx.append(m)
                cover.append(_coverage_fraction(cov))
                corners.append(sum(v.count for v in obs.views))
            out[(kind, label)] = {"rms": float(np.median(rms)), "rms_mean": float(np.mean(rms)),
                                  "max": float(np.median(mx)), "coverage": float(np.mean(cover)),
                                  "corners": float(np.mean(corners)), "seeds": n_seeds}
    return out


def _coverage_fraction(cov):
    """The share of the image's cells (16 x 12) holding corners."""
    return float(cov["filled_fraction"])


def write_views(folder, n, level="hard", seed=0):
    """Write ``n`` rendered ChArUco views (half cut across an image corner; blur 0.7 + noise 2) as
    ``folder/view00.png ...`` and their truth ``folder/truth.json`` (K, distortion, poses, corners)."""
    import json
    from pathlib import Path
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    K, d = _camera(level)
    poses = charuco_poses(CB, K, d, SIZE, n, rng=seed)
    images, truth, visible = render_charuco_views(CB, K, d, SIZE, poses, rng=seed + 1, **CONDITIONS["blur 0.7 + noise 2"])
    for j, img in enumerate(images):
        cv2.imwrite(str(out / f"view{j:02d}.png"), img)
    (out / "truth.json").write_text(json.dumps({
        "board": CB.to_dict(), "image_size": list(SIZE), "camera_matrix": K.tolist(), "distortion": d.to_dict(),
        "views": [dict(p, name=f"view{j:02d}.png", corners=[c.tolist() if v else None for c, v in zip(q, vis)])
                  for j, (p, q, vis) in enumerate(zip(poses, truth, visible))]}))
    print(f"wrote {n} views and truth.json into {out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--level", nargs="+", default=["hard"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--calib-views", type=int, default=12)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--seeds-noise", type=int, default=20)
    ap.add_argument("--no-calib", action="store_true")
    ap.add_argument("--no-detection", action="store_true", help="only the calibration tables")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--write-views", metavar="DIR", help="only write --views rendered views (hard lens) and their truth")
    a = ap.parse_args()
    if a.write_views:
        write_views(a.write_views, a.views)
        return
    if a.quick:
        a.views, a.repeat, a.seeds, a.seeds_noise = 8, 1, 1, 3
    cv2.setNumThreads(1)
    if not a.no_detection:
        print(f"## Detection: {CB!r}, {a.views} views of 640x480 (half cut across an image corner)\n")
        print("| lens | condition | detector | found (partial views) | wrong >1 px | RMS px | max px | ms/image | x OpenCV |")
        print("|---|---|---|---|---|---|---|---|---|")
    for level in ([] if a.no_detection else a.level):
        for r in detection_table(level, a.views, a.repeat):
            print(f"| {r['level']} | {r['condition']} | {r['detector']} | {100 * r['found']:.1f} % "
                  f"({100 * r['found_partial']:.1f} %) | {r['wrong']} | {r['rms']:.4f} | {r['max']:.3f} | "
                  f"{r['ms']:.1f} | {r['ratio']:.1f} |", flush=True)
    if a.no_calib:
        return
    for level in a.level:
        print(f"\n## Whole-image field error, {level} lens: {a.calib_views} views per calibration, "
              "lenscal.calibrate (hmldc, model from the data)\n")
        print("| corners | views | corners used | image cells covered | field RMS px (median) | mean | "
              "field max px (median) | seeds |")
        print("|---|---|---|---|---|---|---|---|")
        for (kind, label), r in calibration_table(level, a.calib_views, a.seeds, a.seeds_noise).items():
            print(f"| {kind} | {label} | {r['corners']:.0f} | {100 * r['coverage']:.0f} % | {r['rms']:.4f} | "
                  f"{r['rms_mean']:.4f} | "
                  f"{r['max']:.3f} | {r['seeds']} |", flush=True)


if __name__ == "__main__":
    main()
