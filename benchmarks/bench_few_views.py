"""The model choice with few views (fewer than MIN_CV_VIEWS: the Bayesian information criterion
instead of cross-validation) against fixed models, on the paper's simulated lenses.

    python benchmarks/bench_few_views.py [--views 4 5] [--seeds 8] [--sigma 0.3] [--levels hard soft]

For each lens and view count: ``lenscal.simulate(level, sigma, rng=seed, n_train=views)`` for
seeds 0..seeds-1; the default (model chosen from the data) and fixed polynomial models (radial 1,
2, 3 with tangential terms) calibrated on the training views; the field error against the truth
after the best homography (``lenscal.evaluation.field_errors``), px RMS over the whole image and
inside the boards' hull, median and mean over seeds; and what the default chose. Prints markdown.
"""
import argparse
import warnings
from collections import Counter

import numpy as np

import lenscal
from lenscal.evaluation import field_errors

FIXED = {"radial 1": {"radial": 1}, "radial 2 (paper)": {"radial": 2}, "radial 3": {"radial": 3}}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, nargs="+", default=[4, 5])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--sigma", type=float, default=0.3)
    ap.add_argument("--levels", nargs="+", default=["hard", "soft"])
    a = ap.parse_args()
    print(f"| lens, views | method | whole image px: median / mean | boards px: median / mean | chosen (seeds {a.seeds}) |")
    print("|---|---|---|---|---|")
    for level in a.levels:
        for nv in a.views:
            errs = {k: [] for k in ["default", *FIXED]}
            chosen = Counter()
            for seed in range(a.seeds):
                sim = lenscal.simulate(level, a.sigma, rng=seed, n_train=nv, n_test=3)
                for name, opts in [("default", {}), *FIXED.items()]:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        c = lenscal.calibrate(sim.train, **opts)
                    fe = field_errors(c, sim)
                    errs[name].append((fe["image"]["rms_px"], fe["train_region"]["rms_px"]))
                    if name == "default":
                        chosen[c.diagnostics["model_selection"]["chosen"]] += 1
            for name, v in errs.items():
                v = np.array(v)
                pick = ", ".join(f"{k} x{n}" for k, n in chosen.most_common()) if name == "default" else ""
                print(f"| {level} σ {a.sigma:g}, {nv} views | {name} | {np.median(v[:, 0]):.4f} / {np.mean(v[:, 0]):.4f} | "
                      f"{np.median(v[:, 1]):.4f} / {np.mean(v[:, 1]):.4f} | {pick} |")


if __name__ == "__main__":
    main()
