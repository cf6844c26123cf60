"""``lenscal experiment noise|points|table1``: the paper's figures and tables, regenerated."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import InputError
from ..experiments import (DEFAULT_METHODS, GRID_STEPS, VIEW_COUNTS, SweepResult, default_workers, noise_experiment,
                           parse_sigmas, points_experiment, table1_experiment, write_sweep, write_table1)
from ..experiments.trials import DEFAULT_TIMEOUT, parse_levels, parse_method_options

__all__ = ["register_cli"]


def _common_args(p, *, sim=True):
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma list (default {','.join(DEFAULT_METHODS)}); any of lenscal.methods.METHODS")
    p.add_argument("--set", action="append", metavar="METHOD:KEY=VALUE",
                   help="a method option, e.g. --set hmldc:refine=full (repeatable)")
    p.add_argument("--output", required=True, metavar="DIR", help="folder to write the results into (created)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"worker processes (default: all cores, here {default_workers()}); 0 = in this process")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask cluster (e.g. tcp://host:8786) instead")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"seconds per method call before it is recorded as a timeout (default {DEFAULT_TIMEOUT:g}; "
                        "0 = none; not enforced on Dask workers)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from <output>/<experiment>.partial.jsonl")
    p.add_argument("--no-progress", action="store_true", help="no progress output on stderr")
    if sim:
        p.add_argument("--level", choices=["soft", "hard", "both"], default="both", help="distortion level (both)")
        p.add_argument("--trials", type=int, default=25, help="trials per point (default 25, as the paper)")
        p.add_argument("--n-train", type=int, default=15, help="training views per simulation (15)")
        p.add_argument("--n-test", type=int, default=5, help="noise-free test views per simulation (5)")


def _command_line(args) -> str:
    """The command as parsed, defaults included (reproducible from the meta data alone)."""
    import shlex
    parts = ["lenscal", "experiment", str(args.experiment)]
    for k, v in sorted(vars(args).items()):
        if k in ("run", "command", "experiment", "debug") or v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        if v is True:
            parts.append(flag)
        elif isinstance(v, list):
            for item in v:
                parts += [flag, str(item)]
        else:
            parts += [flag, str(v)]
    return " ".join(shlex.quote(x) for x in parts)


def _finish_sweep(res: SweepResult, args) -> int:
    files = write_sweep(res, args.output)
    ck = Path(args.output) / f"{res.experiment}.partial.jsonl"
    ck.unlink(missing_ok=True)
    n_fail = len(res.failures)
    print(f"{res.experiment}: {len(res.rows)} rows in {res.meta['wall_seconds']:.1f} s"
          + (f"; {n_fail} rows with failures ({', '.join(f'{k} x{v}' for k, v in res.meta['failures'].items())})"
             if n_fail else ""), file=sys.stderr)
    print("wrote " + ", ".join(str(f) for f in files), file=sys.stderr)
    return 1 if res.rows and n_fail == len(res.rows) else 0


def _prepare_output(args, name):
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise InputError(f"--output '{out}' exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out / f"{name}.partial.jsonl"


def _cmd_noise(args) -> int:
    ck = _prepare_output(args, "noise")
    res = noise_experiment(parse_levels(args.level), parse_sigmas(args.sigmas), trials=args.trials, methods=args.methods,
                           seed=args.seed, options=parse_method_options(args.set), workers=args.workers,
                           scheduler=args.scheduler, timeout=args.timeout or None, paired_sigma=args.paired_sigma,
                           n_train=args.n_train, n_test=args.n_test, progress=not args.no_progress, checkpoint=ck,
                           resume=args.resume, command=_command_line(args))
    return _finish_sweep(res, args)


def _cmd_points(args) -> int:
    ck = _prepare_output(args, "points")
    res = points_experiment(parse_levels(args.level), sigma=args.sigma, vary=args.vary, steps=args.steps, views=args.views,
                            trials=args.trials, methods=args.methods, seed=args.seed, options=parse_method_options(args.set),
                            workers=args.workers, scheduler=args.scheduler, timeout=args.timeout or None,
                            n_train=args.n_train, n_test=args.n_test, progress=not args.no_progress, checkpoint=ck,
                            resume=args.resume, command=_command_line(args))
    return _finish_sweep(res, args)


def _cmd_table1(args) -> int:
    ck = _prepare_output(args, "table1")
    res = table1_experiment(args.data, args.methods, seed=args.seed, test_fraction=args.test_fraction,
                            kfold=args.kfold, options=parse_method_options(args.set), workers=args.workers,
                            scheduler=args.scheduler, timeout=args.timeout or None, pattern=args.pattern,
                            progress=not args.no_progress, checkpoint=ck, resume=args.resume,
                            command=_command_line(args))
    files = write_table1(res, args.output)
    ck.unlink(missing_ok=True)
    bad = [r for r in res.rows if r.get("status") != "ok"]
    print(f"table1: {len(res.rows)} rows in {res.meta['wall_seconds']:.1f} s"
          + (f"; {len(bad)} failed" if bad else ""), file=sys.stderr)
    print("wrote " + ", ".join(str(f) for f in files), file=sys.stderr)
    return 1 if res.rows and len(bad) == len(res.rows) else 0


def _cmd_no_experiment(args) -> int:
    raise InputError("give an experiment: noise, points or table1 (see `lenscal experiment --help`)")


def register_cli(subparsers) -> None:
    """Add ``lenscal experiment noise|points|table1`` to the CLI's sub-parsers."""
    e = subparsers.add_parser("experiment", help="regenerate the paper's Figs. 5-8 and Table 1",
                              description="The paper's section 5 regenerated: noise (Figs. 5-6), points "
                              "(Figs. 7-8) on the simulation, table1 on real data. Outputs: CSV per trial, "
                              "summary CSV/markdown, PNG plots, JSON sidecar with seed, versions, options, wall time.")
    e.set_defaults(run=_cmd_no_experiment)
    sub = e.add_subparsers(dest="experiment", metavar="EXPERIMENT")

    n = sub.add_parser("noise", help="Figs. 5-6: NCE vs training noise sigma",
                       description="NCE (eq. 18; train and noise-free test views) vs the corner noise sigma, "
                       "mean over trials, for each method and distortion level.")
    n.add_argument("--sigmas", default="0:1:11", help="START:STOP:COUNT or comma list, px (default 0:1:11)")
    n.add_argument("--paired-sigma", action="store_true",
                   help="same poses and noise pattern at every sigma within a trial (seed without sigma)")
    _common_args(n)
    n.set_defaults(run=_cmd_noise)

    p = sub.add_parser("points", help="Figs. 7-8: NCE vs number of training points at sigma 0.1",
                       description="NCE vs the number of training points: every step-th row/column of the board "
                       "in all training views (--vary grid, default) or the first N training views (--vary views).")
    p.add_argument("--sigma", type=float, default=0.1, help="training noise, px (default 0.1)")
    p.add_argument("--vary", choices=["grid", "views"], default="grid", help="what is reduced (default grid)")
    p.add_argument("--steps", default=",".join(map(str, GRID_STEPS)),
                   help=f"--vary grid: board subsampling steps (default {','.join(map(str, GRID_STEPS))})")
    p.add_argument("--views", default=",".join(map(str, VIEW_COUNTS)),
                   help=f"--vary views: training view counts (default {','.join(map(str, VIEW_COUNTS))})")
    _common_args(p)
    p.set_defaults(run=_cmd_points)

    t = sub.add_parser("table1", help="Table 1 on real data: parameters, training/testing error",
                       description="For each data set (a folder with corners.*.json) and method: parameters and "
                       "training/testing NCE and e_d on a fixed seeded 3:1 split of the views, plus k-fold means.")
    t.add_argument("--data", required=True, metavar="DIR", help="folder of data sets (e.g. ../shared/data)")
    t.add_argument("--pattern", default="corners.*.json", help="corner file pattern (default corners.*.json)")
    t.add_argument("--test-fraction", type=float, default=0.25, help="fraction of views for testing (0.25 = 3:1)")
    t.add_argument("--kfold", type=int, default=4, help="k-fold cross-validation folds (default 4; 0 = off)")
    _common_args(t, sim=False)
    t.set_defaults(run=_cmd_table1)
