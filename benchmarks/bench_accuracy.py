"""Accuracy of every method on the paper's simulation (section 5.2): method x level x sigma.

For each distortion level (soft, hard), training noise sigma (0, 0.1, 0.5, 1.0 px; 2 sigma at 70
deg tilt) and seed, ``simulate`` gives 15 training and 5 noise-free test views; each method
calibrates on the training views and is scored on the test views against the truth:

- field RMS (px): residual distortion field over the whole image, after the best homography
  (:func:`lenscal.evaluation.field_errors`), and over the training boards' convex hull;
- NCE: Weng's normalized calibration error on the test views (eq. 18 with z^2), "aligned" to the
  true ideal image (:func:`lenscal.evaluation.metrics.nce`, the default with a truth), and "pnp" (estimated
  K, poses by PnP: what one can compute on real data);
- e_d (px): eq. 17 on the test views, poses by PnP refined on the distorted reprojection error;
- seconds: calibration time.

Means over ``--trials`` seeds; a method that raises is reported "n/a" with its error below the
table. Run: ``python benchmarks/bench_accuracy.py [--trials 3] [--methods hmldc fccm ...]``.
"""
from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from contextlib import contextmanager

import numpy as np

from lenscal.methods import fccm, nmldc
from lenscal.evaluation import evaluate
from lenscal.evaluation.synthetic import simulate


def _methods():
    from lenscal import methods as M
    return {
        "hmldc": lambda o: M.hmldc(o),  # default: refine="full"
        "hmldc-none": lambda o: M.hmldc(o, refine="none"),  # the distortion in isolation
        "mldc": lambda o: M.mldc(o),
        "fccm": lambda o: fccm(o),  # OpenCV k1 k2 p1 p2, as in the paper
        "fccm-k3": lambda o: fccm(o, variant="k3"),
        "fccm-rational": lambda o: fccm(o, variant="rational"),
        "fccm-thin_prism": lambda o: fccm(o, variant="thin_prism"),
        "nmldc": lambda o: nmldc(o),
    }


class Timeout(Exception):
    pass


@contextmanager
def time_limit(seconds):
    if not seconds or not hasattr(signal, "SIGALRM"):
        yield
        return

    def handler(signum, frame):
        raise Timeout(f"no result within {seconds} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.alarm(int(seconds))
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


METRICS = (("field_rms_px", "field RMS px"), ("field_train_rms_px", "field RMS (train hull) px"),
           ("test_nce", "test NCE (aligned)"), ("test_nce_pnp", "test NCE (pnp)"),
           ("test_e_d_px", "test e_d px"), ("seconds", "s"))


def run_one(fn, sim, timeout):
    t0 = time.perf_counter()
    with time_limit(timeout):
        calib = fn(sim.train)
    secs = time.perf_counter() - t0
    r = evaluate(calib, sim.test, truth=sim, train=sim.train)
    tr = r["field"]["train_region"]
    return {"field_rms_px": r["field"]["image"]["rms_px"],
            "field_train_rms_px": tr["rms_px"] if tr else None,
            "test_nce": r["nce_truth"]["mean"], "test_nce_pnp": r["nce"]["mean"],
            "test_e_d_px": r["e_d"]["mean_px"], "seconds": secs}


def _fmt(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 100:
        return f"{v:.0f}"
    if a >= 0.01:
        return f"{v:.3f}"
    return f"{v:.1e}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="seeds per cell (default 3)")
    ap.add_argument("--methods", nargs="+", default=list(_methods()), help="methods to run")
    ap.add_argument("--levels", nargs="+", default=["soft", "hard"])
    ap.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 0.1, 0.5, 1.0])
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--timeout", type=float, default=300,
                    help="seconds per calibration; a method that exceeds it is skipped from then on (0 = none)")
    ap.add_argument("--json", help="also write every trial's numbers to this JSON file")
    args = ap.parse_args(argv)
    table = _methods()
    unknown = [m for m in args.methods if m not in table]
    if unknown:
        print(f"unknown method(s): {', '.join(unknown)}; known: {', '.join(table)}", file=sys.stderr)
        return 2
    results, errors = {}, {}
    for level in args.levels:
        for sigma in args.sigmas:
            sims = [simulate(level, sigma, rng=args.seed + k) for k in range(args.trials)]
            for name in args.methods:
                runs = []
                for k, sim in enumerate(sims):
                    if name in errors and errors[name][1] == "permanent":
                        runs.append(None)
                        continue
                    try:
                        runs.append(run_one(table[name], sim, args.timeout))
                    except Exception as e:  # noqa: BLE001 - a benchmark reports every failure
                        msg = f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}"
                        # missing code, or too slow: skip the method from here on
                        perm = isinstance(e, (ImportError, NotImplementedError, AttributeError, Timeout))
                        errors.setdefault(name, (msg, "permanent" if perm else "sometimes"))
                        runs.append(None)
                results[(name, level, sigma)] = runs
                ok = [r for r in runs if r]
                print(f"  {name:11s} {level:4s} sigma={sigma:<4g} {len(ok)}/{len(runs)} ok"
                      + (f"  NCE {np.mean([r['test_nce'] for r in ok]):.3g}" if ok else ""), file=sys.stderr,
                      flush=True)

    head = ["method", "level", "sigma"] + [h for _, h in METRICS] + ["ok"]
    print(f"\nTest views noise-free; {args.trials} seed(s) per cell, means.\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")
    for name in args.methods:
        for level in args.levels:
            for sigma in args.sigmas:
                runs = results.get((name, level, sigma), [])
                ok = [r for r in runs if r]
                cells = []
                for key, _ in METRICS:
                    vals = [r[key] for r in ok if r.get(key) is not None]
                    cells.append(_fmt(float(np.mean(vals))) if vals else "n/a")
                print(f"| {name} | {level} | {sigma:g} | " + " | ".join(cells) + f" | {len(ok)}/{args.trials} |")
    if errors:
        print()
        for name, (msg, _) in errors.items():
            print(f"- {name}: {msg}")
    if args.json:
        out = [{"method": n, "level": l, "sigma": s, "trials": runs} for (n, l, s), runs in results.items()]
        with open(args.json, "w") as f:
            json.dump({"results": out, "errors": {k: v[0] for k, v in errors.items()}}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
