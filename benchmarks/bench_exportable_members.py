"""Held-out error against export fidelity, member by member, on the real corner files.

    python benchmarks/bench_exportable_members.py [--data ../shared/data] [--only NAME ...]
        [--opencv-cache FILE] [--member NAME:key=value,... ...]

For every ``DATA/*/corners.*.json`` and every lenscal variant (default: the default, the
default without the residual field, and fixed members with and without tangential / thin-prism
terms): its held-out RMS in the issue's 4-fold protocol (:mod:`bench_heldout_real`) over the best
of OpenCV's four models, and whether the files ``lenscal export --format opencv`` and ``--format
ros`` would write for its all-view fit are faithful (inside the boards' hull <= 0.1 px RMS and
<= 0.5 px max, :func:`lenscal.export.best_conversion`), with their errors. It shows which models
both predict held-out views and can be written for OpenCV / ROS (the trade-off behind hmldc's
``exportable``; session 12: the thin prism almost never converts, fisheye radial 3 and rational
2/2 without tangential terms convert best).
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import lenscal
from lenscal.errors import EstimationError, InputError
from lenscal.export import best_conversion

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_heldout_real as H  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MEMBERS = ["default:", "no-field:residual=none", "p2t:radial=2", "p3t:radial=3", "p3tp:radial=3,prism=true",
           "p5tp:radial=5,prism=true", "r12t:model=rational,num=1,den=2,tangential=true",
           "r22:model=rational,num=2,den=2,tangential=false", "fe3:model=fisheye,radial=3",
           "fe3t:model=fisheye,radial=3,tangential=true"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--only", nargs="*", default=())
    ap.add_argument("--opencv-cache", type=Path, help="OpenCV's held-out results, as bench_heldout_real keeps them")
    ap.add_argument("--member", action="append", help="NAME:key=value,... (repeatable; default: a fixed set)")
    a = ap.parse_args()
    variants = [H.parse_variant(v) for v in (a.member or MEMBERS)]
    cache = json.loads(a.opencv_cache.read_text()) if a.opencv_cache and a.opencv_cache.exists() else {}
    print("| data set | variant | held-out / best OpenCV | opencv.yaml: faithful, hull RMS / max px | "
          "ros.yaml: faithful, hull RMS / max px |")
    print("|---|---|---|---|---|")
    for name, path in H.datasets(a.data, a.only):
        obs = lenscal.load_observations(path, skip_empty=True)
        best = []
        for m, flags in H.OPENCV.items():
            key = f"{name}|{m}|4"
            if key not in cache:
                cache[key] = H.heldout_rms(obs, H.fit_fisheye if m == "cv-fisheye" else H.fit_opencv(flags))
            if cache[key]["rms_px"] is not None:
                best.append(cache[key]["rms_px"])
        for label, opts in variants:
            h = H.heldout_rms(obs, H.fit_lenscal(opts))
            ratio = "failed" if h["rms_px"] is None else f"{h['rms_px'] / min(best):.4f}"
            try:
                calib = lenscal.calibrate(obs, method="hmldc", **opts)
                cv, table = best_conversion(calib, "opencv")
                ros, _ = best_conversion(calib, "ros", conversions=table)
                cells = ["{} ({}), {:.3f} / {:.3f}".format("Y" if c.faithful else "-", c.label, *c.region_errors)
                         for c in (cv, ros)]
            except (InputError, EstimationError) as e:
                cells = [f"failed: {e}"[:80]] * 2
            print(f"| {name} | {label} | {ratio} | {cells[0]} | {cells[1]} |", flush=True)
    if a.opencv_cache:
        a.opencv_cache.write_text(json.dumps(cache))


if __name__ == "__main__":
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main()
