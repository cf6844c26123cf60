"""``lenscal evaluate``: metrics of a model on observations, or train/test splits."""
from __future__ import annotations

import sys

from .._io import dumps, write_atomic
from ..errors import InputError

__all__ = ["register_cli", "format_metrics"]


def _num(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return float("nan")
        d = d[k]
    return float(d)


def format_metrics(m: dict) -> str:
    """A few lines of text with the headline metrics of :func:`lenscal.evaluation.metrics.evaluate`."""
    lines = [f"views {m.get('n_views')}, corners {m.get('n_points')}",
             f"e_d (eq. 17, distorted px): mean {_num(m, 'e_d', 'mean_px'):.4f}  rms {_num(m, 'e_d', 'rms_px'):.4f}"
             f"  max {_num(m, 'e_d', 'max_px'):.4f}",
             f"NCE (eq. 18, PnP poses): {_num(m, 'nce', 'mean'):.4f}",
             f"straightness (px, no pinhole model): rms {_num(m, 'straightness', 'rms_px'):.4f}",
             f"cross-ratio residual rms: {_num(m, 'cross_ratio', 'rms'):.2e}"]
    if "nce_truth" in m:
        lines += [f"NCE vs truth: aligned {_num(m, 'nce_truth', 'mean'):.4f}, paper {_num(m, 'nce_paper', 'mean'):.4f}",
                  f"field error vs truth (px): image rms {_num(m, 'field', 'image', 'rms_px'):.4f} "
                  f"max {_num(m, 'field', 'image', 'max_px'):.4f}; training region rms "
                  f"{_num(m, 'field', 'train_region', 'rms_px'):.4f}"]
    return "\n".join(lines)


def _split_arg(text):
    if text is None:
        return {}
    if text.isdigit():
        return {"kfold": int(text)}
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise InputError(f"--split must be a number of folds or a comma-separated list of view names, got {text!r}")
    return {"test": names}


def _cmd_evaluate(args) -> int:
    from ..calibration import load_model
    from ..evaluation import cross_validate, evaluate
    from ..observations import load_observations
    obs = load_observations(args.observations, skip_empty=args.skip_empty_views)
    truth = args.truth
    if args.split is not None or args.model is None:
        if args.model is not None:
            raise InputError("give either --model (evaluate it) or --split with --method (calibrate per fold)")
        split = _split_arg(args.split or "4")
        res = cross_validate(obs, args.method, truth=truth, **split)
        print(f"{args.method}: {len(res['folds'])} fold(s); train vs test (paper Table 1 style)")
        keys = [k for k in res["mean"] if k.startswith("train_") or k.startswith("test_")]
        for k in sorted(keys, key=lambda s: (s.split("_", 1)[1], s)):
            v = res["mean"][k]
            print(f"  {k:32s} {'n/a' if v is None else format(v, '.5g')}")
        out = res
    else:
        calib = load_model(args.model)
        out = evaluate(calib, obs, truth=truth)
        print(format_metrics(out))
    if args.output:
        write_atomic(args.output, dumps(out))
        print(f"wrote {args.output}", file=sys.stderr)
    return 0


def register_cli(sub) -> None:
    e = sub.add_parser("evaluate", help="accuracy of a model on (test) observations, or train/test splits",
                       description="With --model: e_d (eq. 17, poses by PnP with the model), Weng's NCE (eq. 18, "
                       "with z^2), straightness and cross-ratio residuals, and with --truth the residual "
                       "distortion field and parameter errors. With --split (and --method): calibrate on each "
                       "training split and report training and testing errors side by side.")
    e.add_argument("--model", metavar="FILE", help="lenscal.model/1 file to evaluate")
    e.add_argument("--observations", required=True, metavar="FILE", help="observations to evaluate on")
    e.add_argument("--truth", metavar="FILE", help="lenscal.truth/1 file (from `lenscal simulate`)")
    e.add_argument("--split", metavar="K|NAMES", help="k folds (a number) or the test views (comma-separated names)")
    e.add_argument("--method", default="hmldc", help="method for --split (default hmldc)")
    e.add_argument("--skip-empty-views", action="store_true", help="ignore views with no detected corner")
    e.add_argument("--output", metavar="FILE", help="also write every metric as JSON")
    e.set_defaults(run=_cmd_evaluate)
