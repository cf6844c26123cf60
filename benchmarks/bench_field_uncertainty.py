"""Monte Carlo check of the predicted field uncertainty (``diagnostics["field_uncertainty"]``)
against the measured field error on the paper's simulation.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=src python3 benchmarks/bench_field_uncertainty.py [--seeds 20]

Per lens (hard, soft), noise sigma (0.5, 0.1) and seed: simulate(lens, sigma, rng=seed), calibrate
with hmldc (the default: model chosen by cross-validation; and the lens's true model forced:
hard radial 2 + tangential, soft radial 1 without tangential), and compare

- predicted: ``field_uncertainty["rms_px"]``, the RMS over the 33 x 25 whole-image grid of
  ``Calibration.field_std`` (gauge: the same grid);
- measured: the field error against the truth over the same grid after the best homography
  (``evaluation.field_error``: the same grid, the same gauge);

and the same inside the training boards' hull (``board_rms_px`` vs ``field_errors(...)["train_region"]``).
The prediction is of the root mean square (``E[measured^2] = predicted^2``), so the table gives the
mean prediction over the RMS of the measured values across seeds (``ratio``, the calibrated
comparison) and the mean of the per-seed ratios (biased upwards by the spread of the measured
values: ``E[1/x] > 1/E[x]``). It covers noise only: a model other than the truth adds model error.
"""
import argparse
import time

import numpy as np

from lenscal.evaluation import field_error, field_errors
from lenscal.evaluation.synthetic import simulate
from lenscal.methods import calibrate

SIZE = (640, 480)
TRUE_MODEL = {"hard": {"radial": 2}, "soft": {"radial": 1, "tangential": False}}  # the lenses' own configurations


def run(level, sigma, seeds, forced):
    """Rows (predicted, measured, board predicted, board measured, true model chosen) over ``seeds``."""
    rows = []
    for seed in seeds:
        s = simulate(level, sigma, rng=seed)
        c = calibrate(s.train, method="hmldc", **(TRUE_MODEL[level] if forced else {}))
        fu = c.diagnostics["field_uncertainty"]
        fe = field_error(c.distortion, s.camera.distortion, SIZE)["rms"]
        region = field_errors(c, s, train=s.train)["train_region"]
        cfg = c.distortion.config
        true = c.distortion.name == "polynomial" and cfg.get("radial") == TRUE_MODEL[level].get("radial", 2) \
            and cfg.get("tangential") == TRUE_MODEL[level].get("tangential", True) and not cfg.get("prism")
        rows.append((fu["rms_px"], fe, fu["board_rms_px"], region["rms_px"] if region else np.nan, true,
                     fu["seconds"], c.diagnostics["seconds"]))
    return np.array(rows, float)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    a = ap.parse_args()
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    t0 = time.process_time()
    print(f"| lens | sigma px | model | seeds | true model chosen | predicted RMS px (mean) | measured RMS px "
          f"(RMS over seeds) | ratio | mean of per-seed ratios | board: predicted | board: measured | board ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    cost = []
    for level in ("hard", "soft"):
        for sigma in (0.5, 0.1):
            for forced in (False, True):
                r = run(level, sigma, seeds, forced)
                pred, meas = np.mean(r[:, 0]), np.sqrt(np.mean(r[:, 1] ** 2))
                bp, bm = np.mean(r[:, 2]), np.sqrt(np.nanmean(r[:, 3] ** 2))
                cost.append(r[:, 5] / r[:, 6])
                name = "true (forced)" if forced else "default (chosen)"
                print(f"| {level} | {sigma} | {name} | {a.first_seed}-{seeds[-1]} | {int(r[:, 4].sum())}/{len(r)} | "
                      f"{pred:.4f} | {meas:.4f} | {pred / meas:.2f} | {np.mean(r[:, 0] / r[:, 1]):.2f} | "
                      f"{bp:.4f} | {bm:.4f} | {bp / bm:.2f} |")
    cost = np.concatenate(cost)
    print()
    print(f"field uncertainty: {np.median(cost):.1%} of the calibration time (median; max {np.max(cost):.1%}); "
          f"CPU {time.process_time() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
