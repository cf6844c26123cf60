"""The default calibration's time on the real corner files, against cv2.calibrateCamera in the same process.

    python benchmarks/bench_real_speed.py [--data ../shared/data] [--repeat 3]

For every ``DATA/*/corners.*.json`` (views with no corner dropped): the best wall time of
``--repeat`` runs of ``lenscal.calibrate(obs)`` (the model chosen from the data, outliers screened,
the residual field tried) and of ``cv2.calibrateCamera`` on the same corners with 5 coefficients
and with the rational model (bench_heldout_real.py's fits: criteria 1000 iterations / 1e-14), and
the ratios. Prints a markdown table; skips cleanly when DATA is absent.
"""
import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

import lenscal
from lenscal.observations import load_observations

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_heldout_real import fit_opencv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def best_wall(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    files = sorted(a.data.glob("*/corners.*.json"))
    if not files:
        print(f"no corner files under {a.data}: nothing to time")
        return
    print("| data set | views | corners | lenscal default s | chosen | cv2 5-coef s | cv2 rational s | "
          "default / cv2 rational |")
    print("|---|---|---|---|---|---|---|---|")
    for f in files:
        obs = load_observations(f, skip_empty=True)
        t, calib = best_wall(lambda: lenscal.calibrate(obs), a.repeat)
        t5, _ = best_wall(lambda: fit_opencv(0)(obs), a.repeat)
        t8, _ = best_wall(lambda: fit_opencv(cv2.CALIB_RATIONAL_MODEL)(obs), a.repeat)
        chosen = calib.diagnostics.get("model_selection", {}).get("chosen", "?")
        print(f"| {f.parent.name}[{f.name[8:-5]}] | {len(obs)} | {sum(v.count for v in obs.views)} | {t:.2f} | "
              f"{chosen} | {t5:.3f} | {t8:.3f} | {t / t8:.1f} |", flush=True)


if __name__ == "__main__":
    main()
