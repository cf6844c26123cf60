"""Speed and accuracy of hmldc against OpenCV's calibrateCamera on the paper's simulation.

    python benchmarks/bench_hmldc.py [--seeds 5] [--repeat 3] [--time-seeds 10]

Prints markdown tables: (1) seconds (wall and CPU, best of --repeat) for 15 views x 1120 corners
of simulate(level, sigma, rng=0), with the ratios to cv2.calibrateCamera (k1 k2 p1 p2, OpenCV's
default termination; also run to convergence, 1000 iterations / 1e-14) on the same points in the
same process: hmldc's default (model chosen from the data), the paper's fixed model, refine=none; (1b) the wall ratio over seeds
0..time-seeds-1 (median, max) and the refinement's LM trial steps (median, max): the soft lens's
flat centre valley makes the iteration count vary from data set to data set; (2) field error
(residual distortion over a 33x25 grid of the whole image after removing the best homography,
px RMS), mean over seeds: the default, the paper's model, the lens's true configuration (hard:
radial 2 + tangential; soft: radial 1, no tangential), refine=none, OpenCV; (3) noise-free parameter
errors (the truth's configuration).
"""
import argparse
import time

import cv2
import numpy as np

from lenscal.models import OpenCVModel
from lenscal.evaluation import field_error
from lenscal.methods import calibrate
from lenscal.evaluation.synthetic import simulate

SIZE = (640, 480)


CONVERGED = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-14)  # issue 10's "run to convergence"
TRUE_MODEL = {"hard": {"radial": 2}, "soft": {"radial": 1, "tangential": False}}  # the lenses' own configurations


def opencv(sim, criteria=None):
    """cv2.calibrateCamera with k1 k2 p1 p2 (OpenCV's default termination, or ``criteria``)."""
    obj = [sim.train.board.object_points().astype(np.float32)] * len(sim.train)
    img = [v.corners.astype(np.float32) for v in sim.train.views]
    crit = criteria or (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, np.finfo(float).eps)  # OpenCV's defaults
    _, K, d, _, _ = cv2.calibrateCamera(obj, img, SIZE, None, None, flags=cv2.CALIB_FIX_K3, criteria=crit)
    return OpenCVModel(d.ravel()[:4], centre=K[:2, 2], scale=(K[0, 0], K[1, 1]), n=4)


def hmldc(obs, **options):
    return calibrate(obs, method="hmldc", **options)


def best_time(fn, repeat):
    """Best wall and best CPU (process) seconds of ``repeat`` runs, and the last result."""
    walls, cpus = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus), out


def time_over_seeds(a):
    """Table (1b): the wall ratio and refinement iterations over seeds 0..a.time_seeds-1."""
    print()
    print(f"| data, seeds 0-{a.time_seeds - 1} | wall ratio hmldc / cv2.calibrateCamera: median | max | "
          f"LM trial steps: median | max |")
    print("|---|---|---|---|---|")
    for level, sigma in (("hard", 0.1), ("soft", 0.5), ("hard", 0.5), ("hard", 1.0), ("soft", 0.1), ("soft", 1.0)):
        ratios, its = [], []
        for seed in range(a.time_seeds):
            sim = simulate(level, sigma, rng=seed)
            w_cv = best_time(lambda: opencv(sim), a.repeat)[0]
            w, _, c = best_time(lambda: hmldc(sim.train), a.repeat)
            ratios.append(w / w_cv)
            its.append(c.diagnostics["refine"]["iterations"])
        print(f"| {level} {sigma} | {np.median(ratios):.2f} | {np.max(ratios):.2f} | {np.median(its):.0f} | "
              f"{np.max(its)} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--time-seeds", type=int, default=10)
    a = ap.parse_args()
    print("| data (15 x 1120 corners) | method | wall s | CPU s | wall ratio to cv2.calibrateCamera | CPU ratio |")
    print("|---|---|---|---|---|---|")
    for level, sigma in (("hard", 0.1), ("soft", 0.5), ("hard", 0.5), ("hard", 1.0)):
        sim = simulate(level, sigma, rng=0)
        w_cv, c_cv, _ = best_time(lambda: opencv(sim), a.repeat)
        print(f"| {level} {sigma} | cv2.calibrateCamera k1 k2 p1 p2 | {w_cv:.3f} | {c_cv:.3f} | 1.00 | 1.00 |")
        w, c, _ = best_time(lambda: opencv(sim, CONVERGED), a.repeat)
        print(f"| {level} {sigma} | cv2.calibrateCamera, run to convergence (1000 it., 1e-14) | {w:.3f} | {c:.3f} | "
              f"{w / w_cv:.2f} | {c / c_cv:.2f} |")
        for name, opts in (("hmldc (default: model chosen, refine=full)", {}), ("hmldc paper model (radial=2)",
                                                                              {"radial": 2}),
                           ("hmldc refine=none", {"refine": "none"})):
            w, c, _ = best_time(lambda: hmldc(sim.train, **opts), a.repeat)
            print(f"| {level} {sigma} | {name} | {w:.3f} | {c:.3f} | {w / w_cv:.2f} | {c / c_cv:.2f} |")
    if a.time_seeds > 0:
        time_over_seeds(a)
    print()
    print(f"| level, sigma | hmldc default (model chosen) | paper model (radial 2) | the lens's true model | "
          f"hmldc refine=none | OpenCV k1k2p1p2 | default / OpenCV | default / true model |  (mean of {a.seeds} seeds)")
    print("|---|---|---|---|---|---|---|---|")
    for level, sigma in (("hard", 0.1), ("soft", 0.5), ("hard", 0.5), ("soft", 0.1)):
        ours, paper, true, ours_n, cv = [], [], [], [], []
        for seed in range(a.seeds):
            s = simulate(level, sigma, rng=seed)
            truth = s.camera.distortion
            ours.append(field_error(hmldc(s.train).distortion, truth, SIZE)["rms"])
            paper.append(field_error(hmldc(s.train, radial=2).distortion, truth, SIZE)["rms"])
            true.append(field_error(hmldc(s.train, **TRUE_MODEL[level]).distortion, truth, SIZE)["rms"])
            ours_n.append(field_error(hmldc(s.train, refine="none").distortion, truth, SIZE)["rms"])
            cv.append(field_error(opencv(s), truth, SIZE)["rms"])
        print(f"| {level} {sigma} | {np.mean(ours):.4f} | {np.mean(paper):.4f} | {np.mean(true):.4f} | "
              f"{np.mean(ours_n):.4f} | {np.mean(cv):.4f} | {np.mean(ours) / np.mean(cv):.2f} | "
              f"{np.mean(ours) / np.mean(true):.2f} |")
    print()
    s = simulate("hard", 0.0, rng=1)
    c = hmldc(s.train, radial=2)  # the truth's configuration, to compare coefficients
    est = c.distortion.rescaled(750.0)
    err = np.abs(np.concatenate([est.coeffs - s.camera.distortion.coeffs, est.centre - s.camera.distortion.centre]))
    print("| noise-free hard | max |coefficient error| | max |centre error| px | field RMS px |")
    print("|---|---|---|---|")
    print(f"| hmldc | {err[:-2].max():.2e} | {err[-2:].max():.2e} | "
          f"{field_error(c.distortion, s.camera.distortion, SIZE)['rms']:.2e} |")


if __name__ == "__main__":
    main()
