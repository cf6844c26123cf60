"""Command-line interface: ``lenscal <command> ...``; :func:`main` (argv) -> exit code.

Exit codes: 0 success, 2 bad input (files, options, data), 1 estimation failed. Errors are one
line on stderr; ``--debug`` shows the traceback. Every output file is written to a temporary
file and renamed, so a failed run leaves no half-written file and an existing one untouched.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import traceback
from pathlib import Path

import numpy as np

from ._io import write_atomic
from .errors import EstimationError, InputError, LenscalError

__all__ = ["main", "entry_point", "read_points_csv", "points_csv"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        raise InputError(f"{message} (see `{self.prog} --help`)")


# ------------------------------------------------------------------ CSV points
def read_points_csv(path) -> np.ndarray:
    """Read a CSV file with header ``u,v`` and one point per line -> (N, 2) float64."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"points file '{path}' does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"points file '{path}' cannot be read: {e}") from None
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"points file '{path}' is empty; expected a header `u,v` and one point per line")
    header = [c.strip().lower() for c in rows[0]]
    if header != ["u", "v"]:
        raise InputError(f"points file '{path}': header must be `u,v`, got `{','.join(rows[0])}`")
    out = np.empty((len(rows) - 1, 2))
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != 2:
            raise InputError(f"points file '{path}' line {i}: expected 2 values, got {len(r)}")
        try:
            out[i - 2] = [float(r[0]), float(r[1])]
        except ValueError:
            raise InputError(f"points file '{path}' line {i}: not numbers: {','.join(r)}") from None
        if not np.all(np.isfinite(out[i - 2])):
            raise InputError(f"points file '{path}' line {i}: coordinates must be finite")
    return out


def points_csv(q) -> str:
    """CSV text ``u,v`` for (N, 2) points; NaN (not converged) is written as ``nan``."""
    lines = ["u,v"] + [f"{float(u)!r},{float(v)!r}" if np.isfinite(u) and np.isfinite(v) else "nan,nan"
                       for u, v in np.asarray(q, float)]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ commands
def _value(text):
    """KEY=VALUE option values: JSON scalars (numbers, true/false, null) or plain strings."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _options(args) -> dict:
    opts = {}
    for name in ("radial", "centre_sigma", "scale", "refine", "loss", "f_scale", "max_iter"):
        v = getattr(args, name, None)
        if v is not None:
            opts[name] = v
    if getattr(args, "no_tangential", False):
        opts["tangential"] = False
    if getattr(args, "prism", False):
        opts["prism"] = True
    if getattr(args, "fix_centre", False):
        opts["fix_centre"] = True
    for kv in getattr(args, "set", None) or []:
        if "=" not in kv:
            raise InputError(f"--set takes KEY=VALUE, got {kv!r}")
        k, v = kv.split("=", 1)
        opts[k.strip().replace("-", "_")] = _value(v)
    if opts.get("centre_sigma") == "none":
        opts["centre_sigma"] = None
    return opts


def _cmd_calibrate(args) -> int:
    from .calibration import save_model
    from .methods import calibrate
    from .observations import load_observations
    if args.output is None and args.output_dir is None:
        raise InputError("give --output FILE (the model) or, with images, --output-dir DIR (everything)")
    if args.output_dir is None and (args.kfold is not None or args.alpha is not None or args.no_report):
        raise InputError("--kfold, --alpha and --no-report go with --output-dir")
    if args.kfold is not None and (args.kfold < 0 or args.kfold == 1):
        raise InputError(f"--kfold must be 0 (no cross-validation) or >= 2, got {args.kfold}")
    if args.alpha is not None and not 0 <= args.alpha <= 1:
        raise InputError(f"--alpha must be in [0, 1], got {args.alpha}")
    failures = {}
    if args.images:
        if args.observations is not None:
            raise InputError("give either images (with --board) or --observations, not both")
        from .cli_images import _check_output_dir, detect_from_args
        from .observations import save_observations
        if args.output_dir is not None:
            _check_output_dir(Path(args.output_dir))  # before the detection, not after
        obs, failures = detect_from_args(args, with_failures=True)
        if args.save_observations:
            save_observations(obs, args.save_observations)
    elif args.observations is None:
        raise InputError("give --observations FILE (lenscal.observations/1) or images with --board COLSxROWS")
    elif args.output_dir is not None:
        raise InputError("--output-dir needs the images (it writes them undistorted); with --observations use --output")
    else:
        obs = load_observations(args.observations, skip_empty=args.skip_empty_views)
    calib = calibrate(obs, method=args.method, **_options(args))
    if args.output_dir is not None:
        from .cli_images import run_output_dir
        for w in calib.diagnostics.get("warnings", []):
            print(f"warning: {w}", file=sys.stderr)
        return run_output_dir(args, obs, failures, calib)
    save_model(calib, args.output)
    d = calib.distortion
    fit = calib.diagnostics.get("distortion_fit", {})
    print(f"{args.method}: {len(obs)} views, {sum(v.count for v in obs.views)} corners; "
          f"fit rms {fit.get('rms_px', float('nan')):.4f} px; centre ({d.centre[0]:.2f}, {d.centre[1]:.2f}); "
          + ", ".join(f"{k}={v:.6g}" for k, v in d.params().items()), file=sys.stderr)
    for w in calib.diagnostics.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def _cmd_undistort_points(args) -> int:
    from .calibration import load_model
    calib = load_model(args.model)
    q = read_points_csv(args.input)
    out = calib.undistort(q) if args.direction == "undistort" else calib.distort(q)
    bad = int((~np.all(np.isfinite(out), 1)).sum())
    write_atomic(args.output, points_csv(out))
    if bad:
        print(f"warning: {bad} of {len(q)} points did not converge (written as nan)", file=sys.stderr)
    print(f"wrote {len(q)} points to {args.output}", file=sys.stderr)
    return 0


def _cmd_simulate(args) -> int:
    from .synthetic import save_simulation, simulate
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise InputError(f"--output '{out}' exists and is not a folder")
    sim = simulate(args.level, args.sigma, rng=args.seed, n_train=args.train, n_test=args.test)
    paths = save_simulation(sim, out)
    print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return 0


def _add_fit_options(p):
    g = p.add_argument_group("model and fit options (hmldc/mldc)")
    g.add_argument("--radial", type=int, help="radial order 0-6 (k1..k6), default 2")
    g.add_argument("--no-tangential", action="store_true", help="drop the tangential terms p1, p2")
    g.add_argument("--prism", action="store_true", help="add thin-prism terms s1, s2")
    g.add_argument("--fix-centre", action="store_true", help="distortion centre fixed at the image centre")
    g.add_argument("--centre-sigma", type=_value, metavar="PX",
                   help="hmldc: std of the Gaussian prior of the distortion centre about the image centre "
                        "(principal point in the final refinement), px ('auto' = 2%% of the diagonal, "
                        "'none' = pure ML)")
    g.add_argument("--scale", type=_value, metavar="PX", help="normalisation scale during the fit ('auto')")
    g.add_argument("--refine", choices=["none", "full"],
                   help="hmldc: 'full' = joint refinement of K, poses and distortion at the end")
    g.add_argument("--loss", choices=["linear", "huber", "cauchy"], help="robust loss on corner residuals")
    g.add_argument("--f-scale", type=float, metavar="PX", help="robust loss scale, px (default 1)")
    g.add_argument("--max-iter", type=int, help="LM iteration limit")
    g.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any other method option, e.g. --set variant=rational for fccm (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="lenscal", description="Metric lens-distortion calibration from chessboard corners "
                "(Ricolfe-Viala & Sanchez-Salmeron 2010), distortion first and on its own, then the pinhole model.",
                epilog="Exit codes: 0 success, 2 bad input, 1 estimation failed. --debug shows tracebacks.")
    p.add_argument("--debug", action="store_true", help="show the traceback of errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    c = sub.add_parser("calibrate", help="calibrate distortion then pinhole from observations",
                       description="Calibrate from a lenscal.observations/1 file (or from images: detection first) "
                       "and write a lenscal.model/1 file. "
                       "Methods: hmldc (default; homography-constrained, well posed), mldc (the paper's method "
                       "exactly; its step 1 is ill-posed and leaves pixels of residual distortion), and the "
                       "baselines fccm (OpenCV's full calibration), nmldc (straight lines).")
    c.add_argument("--observations", metavar="FILE", help="corners, lenscal.observations/1 JSON")
    from .cli_images import add_detect_options
    add_detect_options(c, images_required=False)
    c.add_argument("--save-observations", metavar="FILE", help="with images: also write the detected corners")
    c.add_argument("--method", default="hmldc", help="hmldc (default), mldc, fccm, nmldc")
    c.add_argument("--output", metavar="FILE", help="model file to write (lenscal.model/1 JSON)")
    g = c.add_argument_group("one command from photos to results (with images)")
    g.add_argument("--output-dir", metavar="DIR",
                   help="write DIR/observations.json, model.json, undistorted/, report.html, opencv.yaml, ros.yaml "
                        "(all or nothing) and print a summary with the held-out error")
    g.add_argument("--kfold", type=int, metavar="K",
                   help="with --output-dir: K-fold cross-validation for the held-out error (default 5; 0 = none; "
                        "needs 6+ views)")
    g.add_argument("--no-report", action="store_true", help="with --output-dir: skip report.html (the slowest part)")
    g.add_argument("--alpha", type=float, metavar="A",
                   help="with --output-dir: output camera of the undistorted images, as `lenscal undistort --alpha`")
    c.add_argument("--skip-empty-views", action="store_true", help="ignore views with no detected corner")
    _add_fit_options(c)
    c.set_defaults(run=_cmd_calibrate)

    u = sub.add_parser("undistort-points", help="map CSV points through a model",
                       description="Distorted -> ideal pixels (or back with --direction distort). CSV with header u,v.")
    u.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    u.add_argument("--input", required=True, metavar="CSV", help="points to map, header u,v")
    u.add_argument("--output", required=True, metavar="CSV", help="file to write, header u,v")
    u.add_argument("--direction", choices=["undistort", "distort"], default="undistort",
                   help="undistort: distorted -> ideal (default); distort: ideal -> distorted")
    u.set_defaults(run=_cmd_undistort_points)

    s = sub.add_parser("simulate", help="the paper's simulation: train.json, test.json, truth.json",
                       description="The paper's section 5.2: 640x480, alpha=beta=750 px, 28x40 corners of 7.5 mm, "
                       "tilts up to 70 deg, noise sigma growing to 2 sigma at 70 deg; test views noise-free.")
    s.add_argument("--level", choices=["hard", "soft", "none"], default="hard", help="distortion level")
    s.add_argument("--sigma", type=float, default=0.1, help="corner noise of a fronto-parallel board, px")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--train", type=int, default=15, help="training views (15)")
    s.add_argument("--test", type=int, default=5, help="test views (5)")
    s.add_argument("--output", required=True, metavar="DIR", help="folder to write into")
    s.set_defaults(run=_cmd_simulate)

    for register in _extra_commands():
        register(sub)
    return p


def _extra_commands():
    """Functions(subparsers) adding the commands that live in other modules."""
    from . import cli_eval, cli_images, experiments, report
    return [cli_eval.register_cli, cli_images.register_cli, report.register_cli, experiments.register_cli]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        if not argv:
            parser.print_help(sys.stderr)
            return 2
        try:
            args = parser.parse_args(argv)
        except SystemExit as e:  # --help
            return int(e.code or 0)
        if not getattr(args, "run", None):
            raise InputError("give a command (see `lenscal --help`)")
        return int(args.run(args) or 0)
    except InputError as e:
        _fail(e, debug)
        return 2
    except (EstimationError, LenscalError) as e:
        _fail(e, debug)
        return 1
    except OSError as e:
        _fail(f"{e.strerror or e}: {e.filename}" if getattr(e, "filename", None) else e, debug)
        return 2
    except KeyboardInterrupt:
        print("lenscal: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug: still one line unless --debug
        _fail(f"internal error ({type(e).__name__}: {e}); rerun with --debug and report it", debug)
        return 1


def _fail(e, debug):
    if debug:
        traceback.print_exc()
    msg = str(e).strip().replace("\n", " ") or type(e).__name__
    print(f"lenscal: error: {msg}", file=sys.stderr)


def entry_point():
    sys.exit(main())
