"""What gross outliers do to the default calibration, with and without its robust step.

    python benchmarks/bench_outliers.py [--seeds 5] [--levels hard soft] [--sigma 0.1] [--fraction 0.01]

For every seed: ``simulate(level, sigma, rng=seed)``; a clean run (default hmldc, outliers
rejected), then ``fraction`` of the training corners moved by ``shift`` px (5 and 30, random
direction) and calibrated with ``outliers="reject"`` (the default) and ``outliers="keep"``.
Prints a markdown table: whole-image field error against the truth (px RMS, 33x25 grid, best
homography removed) as a ratio to the clean run, mean and max over seeds, and the recall and
precision of the moved corners among ``diagnostics["outliers"]``, beside the oracle (the moved
corners deleted before calibrating: what a perfect detector of them would give); and the share of corners the
clean runs flag (Gaussian noise only). The model is the paper's (radial 2 + tangential) so that
the ratios measure the outliers, not a change of the chosen model (``--select`` lets the default
choose).

``--real DIR`` instead: every ``DIR/*/corners.*.json`` calibrated by the default (model chosen,
outliers rejected): corners flagged, the worst residual, the training RMS with and without them.
"""
import argparse
from pathlib import Path

import numpy as np

from lenscal.evaluation import field_error
from lenscal.evaluation.synthetic import simulate
from lenscal.methods import calibrate
from lenscal.methods.outliers import outlier_mask, without
from lenscal.observations import Observations, View, load_observations


def corrupt(obs, fraction, shift, rng):
    """``obs`` with ``fraction`` of its corners moved ``shift`` px in random directions, and the
    mask (V, N) of the moved corners. A corner the move would take out of the image goes the other
    way (then, if need be, stops at the border): corners outside the image are refused as bad
    input, not outliers."""
    c = obs.corners().copy()
    valid = np.flatnonzero(np.isfinite(c[..., 0]).ravel())
    pick = rng.choice(valid, size=max(1, int(round(fraction * valid.size))), replace=False)
    angle = rng.uniform(0, 2 * np.pi, pick.size)
    flat = c.reshape(-1, 2)
    step = shift * np.column_stack([np.cos(angle), np.sin(angle)])
    hi = np.array(obs.image_size, float) - 1.0
    moved = flat[pick] + step
    out = np.any((moved < 0) | (moved > hi), axis=1)
    moved[out] = flat[pick][out] - step[out]
    flat[pick] = np.clip(moved, 0.0, hi)
    mask = np.zeros(flat.shape[0], bool)
    mask[pick] = True
    views = [View(v.name, c[i]) for i, v in enumerate(obs.views)]
    return Observations(obs.image_size, obs.board, views), mask.reshape(c.shape[:2])


def real(data: Path):
    """The ``--real`` table."""
    print("| data set | corners | flagged | worst residual px | chosen model |")
    print("|---|---|---|---|---|")
    for f in sorted(data.glob("*/corners.*.json")):
        obs = load_observations(f, skip_empty=True)
        c = calibrate(obs, method="hmldc")
        out = c.diagnostics.get("outliers", [])
        n = int(np.isfinite(obs.corners()[..., 0]).sum())
        worst = f"{out[0]['residual_px']:.2f}" if out else "-"
        chosen = c.diagnostics.get("model_selection", {}).get("chosen", "?")
        print(f"| {f.parent.name}[{f.name[8:-5]}] | {n} | {len(out)} ({100 * len(out) / n:.2f} %) | {worst} | {chosen} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--levels", nargs="+", default=["hard", "soft"])
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--fraction", type=float, default=0.01)
    ap.add_argument("--shifts", type=float, nargs="+", default=[5.0, 30.0])
    ap.add_argument("--select", action="store_true", help="let the default choose the model")
    ap.add_argument("--real", type=Path, metavar="DIR", help="the real corner files instead (../shared/data)")
    a = ap.parse_args()
    if a.real:
        return real(a.real)
    model = {} if a.select else {"radial": 2}
    print(f"{a.fraction:.0%} of the corners moved, sigma {a.sigma} px, seeds 0-{a.seeds - 1}; "
          f"field error / clean run's (mean, max); recall and precision of the moved corners (min over seeds)\n")
    print("| lens | shift px | reject (default): field ratio mean / max | recall / precision | "
          "oracle: ratio mean / max | keep: ratio mean / max |")
    print("|---|---|---|---|---|---|")
    clean_flags = []
    for level in a.levels:
        rows = {s: {"rr": [], "kr": [], "or": [], "rec": [], "prec": []} for s in a.shifts}
        for seed in range(a.seeds):
            sim = simulate(level, a.sigma, rng=seed)
            truth, size = sim.camera.distortion, sim.train.image_size
            clean = calibrate(sim.train, method="hmldc", **model)
            e0 = field_error(clean.distortion, truth, size)["rms"]
            n = int(np.isfinite(sim.train.corners()[..., 0]).sum())
            clean_flags.append(len(clean.diagnostics.get("outliers", [])) / n)
            for shift in a.shifts:
                rng = np.random.default_rng(1000 + seed)
                bad, moved = corrupt(sim.train, a.fraction, shift, rng)
                rej = calibrate(bad, method="hmldc", **model)
                keep = calibrate(bad, method="hmldc", outliers="keep", **model)
                oracle = calibrate(without(bad, moved), method="hmldc", **model)
                flagged = outlier_mask(bad, rej.diagnostics.get("outliers", []))
                hit = int((flagged & moved).sum())
                r = rows[shift]
                r["rr"].append(field_error(rej.distortion, truth, size)["rms"] / e0)
                r["or"].append(field_error(oracle.distortion, truth, size)["rms"] / e0)
                r["kr"].append(field_error(keep.distortion, truth, size)["rms"] / e0)
                r["rec"].append(hit / moved.sum())
                r["prec"].append(hit / flagged.sum() if flagged.any() else 1.0)
        for shift in a.shifts:
            r = rows[shift]
            print(f"| {level} | {shift:g} | {np.mean(r['rr']):.2f} / {np.max(r['rr']):.2f} | "
                  f"{np.min(r['rec']):.2f} / {np.min(r['prec']):.3f} | "
                  f"{np.mean(r['or']):.2f} / {np.max(r['or']):.2f} | "
                  f"{np.mean(r['kr']):.2f} / {np.max(r['kr']):.2f} |")
    print(f"\nclean data: corners flagged {100 * np.mean(clean_flags):.3f} % (mean), "
          f"{100 * np.max(clean_flags):.3f} % (max over runs)")


if __name__ == "__main__":
    main()
