"""Few views on real lenses: random subsets of each real corner file's views, held-out error on the rest.

Run (from the repo root)::

    python benchmarks/bench_few_views_real.py [--views 5] [--subsets 6] [--min-cv-views 6]
        [--data ../shared/data] [--json out.json]

For every ``DATA/*/corners.opencv.json`` with more views than ``--views`` (loaded with
``skip_empty=True``): ``--subsets`` random subsets of ``--views`` views (``numpy`` generator seeded
7, the same subsets for every method), each method fitted on the subset, and every other view
held out: its pose by PnP + LM in the distorted image with the fitted model
(``bench_heldout_real.view_pose``, the protocol of issue 10), the per-corner RMS pooled over the
held-out views. A method whose model cannot pose a held-out view (fewer than 4 of its corners
undistorted) scores NaN there. Methods: OpenCV's 5-coefficient and rational models and
``cv2.fisheye`` (as in ``bench_heldout_real.py``), lenscal's default, and lenscal's paper model
(radial 2 + tangential). With fewer than ``lenscal.methods.select.MIN_CV_VIEWS`` views the default
chooses its model by BIC; ``--min-cv-views N`` sets that constant of the model choice for the run
(N = 3: leave-one-view-out cross-validation from 4 views; the residual field's gate keeps its
6 views), to compare the two criteria. Printed: per data set, each lenscal
method's held-out RMS over the best OpenCV model's on the same subset (geometric mean, max, subsets
above 1.01), and over all subsets.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import lenscal
import lenscal.methods.residual  # noqa: F401 - binds its own MIN_CV_VIEWS now: --min-cv-views leaves the field's gate
import lenscal.methods.select as select

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_heldout_real import OPENCV, fit_fisheye, fit_lenscal, fit_opencv, heldout_squared_errors  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OPENCV_METHODS = {"cv5": fit_opencv(OPENCV["cv5"]), "cv-rational": fit_opencv(OPENCV["cv-rational"]),
                  "cv-fisheye": fit_fisheye}
LENSCAL_METHODS = {"default": fit_lenscal({}), "paper": fit_lenscal({"radial": 2})}


def heldout_rms(obs, fit, train, test):
    """Pooled held-out RMS px of ``fit`` trained on views ``train``, posed on views ``test``."""
    d2 = heldout_squared_errors(obs, *fit(obs.subset(train)), test)
    return float(np.sqrt(np.mean(d2))) if np.all(np.isfinite(d2)) else float("nan")


def run(data, n_views, n_subsets):
    out = {}
    for path in sorted(data.glob("*/corners.opencv.json")):
        obs = lenscal.load_observations(path, skip_empty=True)
        V = len(obs.views)
        if V <= n_views:
            continue
        rng = np.random.default_rng(7)
        rows = []
        for _ in range(n_subsets):
            train = sorted(rng.choice(V, n_views, replace=False).tolist())
            test = [j for j in range(V) if j not in train]
            row = {}
            for name, fit in {**OPENCV_METHODS, **LENSCAL_METHODS}.items():
                try:
                    row[name] = heldout_rms(obs, fit, train, test)
                except Exception:  # noqa: BLE001 - a method that cannot pose a view scores NaN
                    row[name] = float("nan")
            rows.append(row)
            print(path.parent.name, train, {k: round(v, 4) for k, v in row.items()}, flush=True)
        out[path.parent.name] = rows
    return out


def _best_opencv(row):
    """The lowest held-out RMS of OpenCV's models on one subset (NaN when all failed)."""
    v = [row[c] for c in OPENCV_METHODS if np.isfinite(row[c])]
    return min(v) if v else float("nan")


def _cell(ratios):
    """One table cell of ratios to the best OpenCV model: geometric mean, max, count above 1.01, NaNs."""
    r = np.asarray(ratios, float)
    ok = np.isfinite(r)
    if not ok.any():
        return "all NaN"
    return (f"{np.exp(np.mean(np.log(r[ok]))):.3f}, {r[ok].max():.2f}, {int(np.sum(r[ok] > 1.01))}, "
            f"{int(np.sum(~ok))}")


def summary(results):
    lines = ["| data set | subsets | " + " | ".join(f"{m} / best OpenCV: geo-mean, max, > 1.01, NaN"
                                                 for m in LENSCAL_METHODS) + " |",
             "|---|---|" + "---|" * len(LENSCAL_METHODS)]
    ratios = {name: {m: [row[m] / _best_opencv(row) for row in rows] for m in LENSCAL_METHODS}
              for name, rows in results.items()}
    for name, rows in results.items():
        lines.append(f"| {name} | {len(rows)} | " + " | ".join(_cell(ratios[name][m]) for m in LENSCAL_METHODS) + " |")
    pooled = [_cell([x for r in ratios.values() for x in r[m]]) for m in LENSCAL_METHODS]
    lines.append(f"| all | {sum(len(r) for r in results.values())} | " + " | ".join(pooled) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--subsets", type=int, default=6)
    ap.add_argument("--min-cv-views", type=int, default=None, help="lenscal.methods.select.MIN_CV_VIEWS for the run")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"no data at {a.data}: nothing to do")
        return
    if a.min_cv_views is not None:
        select.MIN_CV_VIEWS = a.min_cv_views
    print(f"{a.views} training views, {a.subsets} subsets per data set; MIN_CV_VIEWS {select.MIN_CV_VIEWS}", flush=True)
    results = run(a.data, a.views, a.subsets)
    print()
    print(summary(results))
    if a.json:
        a.json.write_text(json.dumps({"views": a.views, "min_cv_views": select.MIN_CV_VIEWS, "results": results}))


if __name__ == "__main__":
    main()
