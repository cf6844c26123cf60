"""Seconds of one Fig. 5 sweep trial, per method: calibration and evaluation, wall and CPU.

    python benchmarks/bench_trial.py [--methods mldc,hmldc,fccm,nmldc] [--repeat 2] [--seed 123]
                                     [--workers 2]

One trial is what ``lenscal experiment noise`` runs per (level, sigma, trial)
(:func:`lenscal.experiments._run_sim_task`): the simulation (15 training + 5 test views of the
28x40 board), then per method the calibration and ``_sim_metrics`` (NCE in 3 modes and e_d on
the train and test views, the field errors, the parameter errors). For hard and soft at
sigma = 0, 0.5 and 1.0 it prints a markdown table of wall and CPU (``time.process_time``)
seconds, best of ``--repeat`` runs of the same trial, and extrapolates the full Fig. 5 sweep
(2 levels x 11 sigmas x 25 trials = 550 trials) to a wall time on ``--workers`` processes: the
mean CPU seconds of a trial at each level (over the three sigmas) x 275, divided by the workers
(each worker single-threaded, as the sweep runs them; assumes that many idle cores).
BLAS is limited to one thread.
"""
import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

SIGMAS = (0.0, 0.5, 1.0)
LEVELS = ("hard", "soft")
FIG5_TRIALS_PER_LEVEL = 11 * 25


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def one_trial(level, sigma, seed, methods):
    """-> {"simulate": (wall, cpu), method: {"calib": (wall, cpu), "eval": (wall, cpu), "status"}}."""
    from lenscal.evaluation import as_truth
    from lenscal.experiments.trials import _call_method, _method_table, _sim_metrics
    from lenscal.evaluation.synthetic import simulate
    table = _method_table()
    sim, w, c = timed(lambda: simulate(level, sigma, rng=seed, n_train=15, n_test=5))
    truth = as_truth(sim)
    out = {"simulate": (w, c)}
    for name, opts in methods:
        calib, status, _, err, w, c = _call_method(name, table[name], sim.train, opts, None)
        row = {"calib": (w, c), "eval": (float("nan"), float("nan")),
               "status": status if not err else f"{status}: {err}"}
        if calib is not None:
            (_, errs), w2, c2 = timed(lambda: _sim_metrics(calib, sim.train, truth, sim.test, truth))
            row["eval"] = (w2, c2)
            if errs:
                row["status"] = "metric_failed: " + "; ".join(errs)[:120]
        out[name] = row
    return out


def best(runs, key, sub=None):
    vals = [r[key] if sub is None else r[key][sub] for r in runs]
    return min(v[0] for v in vals), min(v[1] for v in vals)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="mldc,hmldc,fccm,nmldc")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each trial; the best is reported")
    ap.add_argument("--seed", type=int, default=123, help="simulation seed of the trial")
    ap.add_argument("--workers", type=int, default=2, help="worker processes for the extrapolation")
    args = ap.parse_args(argv)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except ImportError:
        pass
    import cv2
    cv2.setNumThreads(1)
    from lenscal.experiments import resolve_methods
    methods = resolve_methods([m.strip() for m in args.methods.split(",") if m.strip()])
    names = [m for m, _ in methods]
    one_trial("hard", 0.1, args.seed + 1, methods)  # warm up: imports, caches
    print(f"One sweep trial (15 train + 5 test views, 28x40 board), seconds, best of {args.repeat}; "
          f"calibration + evaluation (_sim_metrics), wall / CPU\n")
    print("| level | sigma | simulate | " + " | ".join(f"{n} calib | {n} eval" for n in names)
          + " | trial total |")
    print("|---|---|---|" + "---|---|" * len(names) + "---|")
    per_level = {lv: [] for lv in LEVELS}
    worst_eval = {n: 0.0 for n in names}
    for level in LEVELS:
        for sigma in SIGMAS:
            runs = [one_trial(level, sigma, args.seed, methods) for _ in range(max(1, args.repeat))]
            sw, sc = best(runs, "simulate")
            cells, tw, tc = [f"{sw:.2f} / {sc:.2f}"], sw, sc
            for n in names:
                cw, cc = best(runs, n, "calib")
                ew, ec = best(runs, n, "eval")
                worst_eval[n] = max(worst_eval[n], ec)
                st = runs[0][n]["status"]
                flag = "" if st == "ok" else f" ({st[:40]})"
                cells += [f"{cw:.2f} / {cc:.2f}{flag}", f"{ew:.3f} / {ec:.3f}"]
                tw += cw + (ew if ew == ew else 0.0)
                tc += cc + (ec if ec == ec else 0.0)
            per_level[level].append(tc)
            print(f"| {level} | {sigma:g} | " + " | ".join(cells) + f" | {tw:.2f} / {tc:.2f} |")
    total_cpu = sum(FIG5_TRIALS_PER_LEVEL * sum(v) / len(v) for v in per_level.values())
    wall = total_cpu / max(1, args.workers)
    print("\nWorst evaluation CPU per method: " + ", ".join(f"{n} {v:.3f} s" for n, v in worst_eval.items()))
    print("Mean CPU per trial: " + ", ".join(f"{lv} {sum(v) / len(v):.2f} s" for lv, v in per_level.items()))
    print(f"Extrapolated full Fig. 5 sweep (550 trials x {len(names)} methods): {total_cpu / 60:.1f} CPU-min, "
          f"~{wall / 60:.1f} min wall on {args.workers} workers (target <= 15 min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
