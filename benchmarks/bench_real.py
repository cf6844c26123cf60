"""Real photos: our detections vs OpenCV's, and the calibrations from each, on held-out views.

For every dataset of ``../shared/data`` (or ``--data``) with OpenCV's detections
``corners.opencv.json`` (the images, lenscal.observations/1; see each SOURCE.md):

1. Boards found: ours (:func:`lenscal.detect.detect_images`, defaults, one process) vs OpenCV's
   file; detection ms per image (median, wall and CPU).
2. Held-out error on the views both found (same views, same order, so both corner sets get the
   same k-fold split; k = min(5, views // 2), seed 0): for hmldc (ours) and fccm (OpenCV's full
   calibration, for reference) calibrated on each corner set's training views:

   - **own corners** — each calibration tested on the held-out views of the corner set it was
     trained on (as :func:`lenscal.evaluation.cross_validate`); this mixes each detector's noise into
     its test;
   - **same corners** — both calibrations tested on the SAME held-out corners, once on ours and
     once on OpenCV's: the calibration that is closer to the camera wins on both.

   Metrics (:func:`lenscal.evaluation.metrics.evaluate` on the test views, the pose of each test view fitted
   to its corners): e_d = mean reprojection distance (px), NCE = normalised calibration error;
   means over the folds.

Run: ``python benchmarks/bench_real.py [--data DIR] [--only NAME ...] [--kfold K]``.
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

from lenscal.detect import detect_images, image_files
from lenscal.evaluation import evaluate, split_views
from lenscal.methods import calibrate
from lenscal.observations import Observations, load_observations

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
METHODS = ("hmldc", "fccm")


def _common(ours: Observations, ref: Observations):
    """Both observation sets reduced to the views both have, in the same order."""
    names = [v for v in ours.names if v in set(ref.names)]
    return ours.subset(names), ref.subset(names)


def _metrics(calib, obs):
    m = evaluate(calib, obs)
    return m["e_d"]["mean_px"], m["nce"]["mean"] if isinstance(m.get("nce"), dict) else np.nan


def held_out(ours: Observations, ref: Observations, method: str, kfold: int, seed: int = 0):
    """Per fold, calibrate ``method`` on the training views of each corner set and test both
    calibrations on the test views of both sets. Returns {(trained_on, tested_on): (e_d, nce)}
    averaged over the folds, and the number of folds."""
    so = split_views(ours, kfold=kfold, seed=seed)
    sr = split_views(ref, kfold=kfold, seed=seed)
    acc = {}
    for (tr_o, te_o), (tr_r, te_r) in zip(so, sr):
        assert tr_o.names == tr_r.names and te_o.names == te_r.names
        cal = {"ours": calibrate(tr_o, method=method), "opencv": calibrate(tr_r, method=method)}
        for a, c in cal.items():
            for b, te in (("ours", te_o), ("opencv", te_r)):
                acc.setdefault((a, b), []).append(_metrics(c, te))
    return {k: tuple(np.mean(np.array(v, float), axis=0)) for k, v in acc.items()}, len(so)


def bench_dataset(ds: Path, kfold: int | None):
    ref_all = load_observations(ds / "corners.opencv.json", skip_empty=True)
    files = image_files(ds)
    b = ref_all.board
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ours_all, failures = detect_images(files, b.cols, b.rows, spacing=b.spacing, unit=b.unit,
                                           workers=1, progress=False)
    wall = (time.perf_counter() - t0) / len(files) * 1e3
    cpu = (time.process_time() - c0) / len(files) * 1e3
    ours, ref = _common(ours_all, ref_all)
    k = kfold or max(2, min(5, len(ours) // 2))
    res = {}
    for m in METHODS:
        try:
            res[m] = held_out(ours, ref, m, k)
        except Exception as e:  # noqa: BLE001 - a benchmark row, not a crash
            res[m] = (None, f"{type(e).__name__}: {e}")
    return {"name": ds.name, "images": len(files), "board": f"{b.cols}x{b.rows}", "size": ours_all.image_size,
            "ours": len(ours_all), "opencv": len(ref_all), "both": len(ours), "kfold": k,
            "ms_wall": wall, "ms_cpu": cpu, "failures": failures, "res": res}


def _cell(r, key, i):
    v = r[key][i] if r and key in r else np.nan
    return f"{v:.3f}"


def print_tables(rows):
    print("### Boards found\n")
    print("| dataset | images | board | image size | found: ours | found: OpenCV | both | detection ms/img (wall / CPU) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        w, h = r["size"]
        print(f"| {r['name']} | {r['images']} | {r['board']} | {w}x{h} | {r['ours']} | {r['opencv']} | {r['both']} | "
              f"{r['ms_wall']:.0f} / {r['ms_cpu']:.0f} |")
    for m in METHODS:
        print(f"\n### {m}: held-out error (k-fold over the views both found; mean over folds)\n")
        print("| dataset | folds | own corners: e_d px, ours / OpenCV | own corners: NCE, ours / OpenCV "
              "| on our test corners: e_d px, calib. from ours / OpenCV | on OpenCV's test corners: "
              "e_d px, calib. from ours / OpenCV | same corners: NCE on ours (ours / OpenCV calib.) "
              "| same corners: NCE on OpenCV's (ours / OpenCV calib.) |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            res, folds = r["res"][m]
            if res is None:
                print(f"| {r['name']} | {r['kfold']} | failed: {folds} | | | | | |")
                continue
            oo, oc, co, cc = res["ours", "ours"], res["ours", "opencv"], res["opencv", "ours"], res["opencv", "opencv"]
            print(f"| {r['name']} | {folds} | {oo[0]:.3f} / {cc[0]:.3f} | {oo[1]:.3f} / {cc[1]:.3f} | "
                  f"{oo[0]:.3f} / {co[0]:.3f} | {oc[0]:.3f} / {cc[0]:.3f} | {oo[1]:.3f} / {co[1]:.3f} | "
                  f"{oc[1]:.3f} / {cc[1]:.3f} |")
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--only", nargs="*", help="dataset names")
    ap.add_argument("--kfold", type=int, help="folds (default min(5, views // 2))")
    a = ap.parse_args(argv)
    cv2.setNumThreads(1)
    try:
        from lenscal._runtime import single_thread_blas
        ctx = single_thread_blas()
    except (ImportError, AttributeError):
        import contextlib
        ctx = contextlib.nullcontext()
    if not a.data.is_dir():
        print(f"(no data: {a.data} not found)")
        return 0
    sets = sorted(p for p in a.data.iterdir() if (p / "corners.opencv.json").exists()
                  and (not a.only or p.name in a.only))
    print(f"## Real data ({a.data}); OpenCV {cv2.__version__}, numpy {np.__version__}\n")
    rows = []
    with ctx:
        for ds in sets:
            t = time.perf_counter()
            rows.append(bench_dataset(ds, a.kfold))
            print(f"<!-- {ds.name}: {time.perf_counter() - t:.1f} s -->", flush=True)
    print()
    print_tables(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
