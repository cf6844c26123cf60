"""The residual field (``hmldc(residual=...)``): does it help where no parametric family fits, and
never hurt where one does?

Run (from the repo root)::

    PYTHONPATH=src python benchmarks/bench_spline.py sim [--seeds 0 1 2 3 4] [--sigmas 0.1 0.5]
    PYTHONPATH=src python benchmarks/bench_spline.py real [--only opencsp yakir12 fisheye-stereo-left | --all]
        [--opencv-cache FILE]

``sim``: the paper's simulation (``simulate(level, sigma, rng=seed)``, 15 training views, the
paper's board), lenses "hard" and "soft": the parametric choice alone (``residual="none"``), the
default (the field tried, kept when held-out views say so) and the field forced on top
(``residual="spline"``): whether the default keeps it, its held-out gain over the parametric model
(leave-one-view-out, in standard errors; negative = worse), and the whole-image field error
(:func:`lenscal.evaluation.field.field_errors`) of each.

``real``: :mod:`bench_heldout_real`'s protocol (4 folds over the views, exact refits, pose of each
held-out view by PnP + LM in the distorted image) for the parametric choice alone
(``residual="none"``: lenscal's default before the field), the default (field allowed) and the
field forced on the chosen model (``residual="spline"``), next to OpenCV's four models.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import lenscal
from lenscal.evaluation.field import field_errors
from lenscal.evaluation.synthetic import simulate

ROOT = Path(__file__).resolve().parent


def field_row(calib):
    return [r for r in calib.diagnostics["model_selection"]["candidates"] if r["family"] == "spline"][0]


def run_sim(levels, sigmas, seeds):
    print("| lens | sigma px | seed | parametric choice | field kept by the default | held-out gain (SE) | "
          "field err parametric px | field err forced field px | field err default px |")
    print("|---|---|---|---|---|---|---|---|---|")
    worse = 0
    for level in levels:
        for sigma in sigmas:
            for seed in seeds:
                sim = simulate(level, sigma, rng=seed)
                truth = sim.truth_dict()
                d = lenscal.calibrate(sim.train, residual="none")
                a = lenscal.calibrate(sim.train)
                f = lenscal.calibrate(sim.train, residual="spline")
                row = field_row(f)
                assert (a.distortion.name == "spline") == row["kept_by_auto"]
                ed = field_errors(d, truth, train=sim.train)["image"]["rms_px"]
                ef = field_errors(f, truth, train=sim.train)["image"]["rms_px"]
                ea = field_errors(a, truth, train=sim.train)["image"]["rms_px"]
                worse += ea > ed * 1.001
                gain = row.get("heldout_gain_px2")
                se = row.get("heldout_gain_se_px2")
                g = "-" if gain is None else f"{gain / se:+.2f}" if se else f"{gain:+.3g}"
                print(f"| {level} | {sigma:g} | {seed} | {d.diagnostics['model_selection']['chosen']} | "
                      f"{'yes' if row['kept_by_auto'] else 'no'} | {g} | {ed:.4f} | {ef:.4f} | {ea:.4f} |", flush=True)
    print(f"\nthe default worse than the parametric choice over the image: {worse} case(s)")


def run_real(only, data, opencv_cache=None):
    sys.path.insert(0, str(ROOT))
    import bench_heldout_real as bh
    variants = [("parametric", {"residual": "none"}), ("default", {}), ("forced-field", {"residual": "spline"})]
    results = bh.run(data, variants, only, opencv_cache=opencv_cache)
    print("\nHeld-out RMS px (bench_heldout_real's protocol)\n")
    print(bh.table(results, variants))
    print("\nPer fold, against the parametric choice: mean difference of the fold RMS px +- its standard error "
          "(folds better)\n")
    for name, row in results.items():
        ms = row["methods"]
        base = np.array(ms["lenscal parametric"]["fold_rms_px"])
        cells = []
        for m in ("lenscal default", "lenscal forced-field"):
            f = np.array(ms[m]["fold_rms_px"])
            if len(f) != len(base) or len(f) < 2:
                cells.append(f"{m}: -")
                continue
            d = f - base
            cells.append(f"{m}: {d.mean():+.4f} +- {d.std(ddof=1) / np.sqrt(len(d)):.4f} ({int((d < 0).sum())}/{len(d)})")
        print(f"  {name:36s} " + "; ".join(cells))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    s = sub.add_parser("sim")
    s.add_argument("--levels", nargs="*", default=["hard", "soft"])
    s.add_argument("--sigmas", nargs="*", type=float, default=[0.1, 0.5])
    s.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2, 3, 4])
    r = sub.add_parser("real")
    r.add_argument("--only", nargs="*", default=["opencsp", "yakir12", "fisheye-stereo-left"])
    r.add_argument("--data", type=Path, default=ROOT.parents[0].parent / "shared" / "data")
    r.add_argument("--opencv-cache", type=Path, metavar="FILE", help="as bench_heldout_real's")
    r.add_argument("--all", action="store_true", help="every data set")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    if a.what == "sim":
        run_sim(a.levels, a.sigmas, a.seeds)
    else:
        if not a.data.is_dir():
            print(f"no data directory {a.data}; skipped")
            return 0
        run_real(() if a.all else a.only, a.data, a.opencv_cache)
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
