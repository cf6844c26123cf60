"""``lenscal undistort-points`` (CSV points through a model) and ``lenscal simulate`` (the paper's
simulation as files)."""
from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

import numpy as np

from .._io import write_atomic
from ..errors import InputError
from ..evaluation.synthetic import LEVELS

__all__ = ["read_points_csv", "points_csv", "register_cli"]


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


def _cmd_undistort_points(args) -> int:
    from ..calibration import load_model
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
    from ..evaluation.synthetic import save_simulation, simulate
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise InputError(f"--output '{out}' exists and is not a folder")
    sim = simulate(args.level, args.sigma, rng=args.seed, n_train=args.train, n_test=args.test)
    paths = save_simulation(sim, out)
    print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return 0


def register_cli(sub) -> None:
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
    s.add_argument("--level", choices=list(LEVELS), default="hard",
                   help="the lens: the paper's hard, soft, none, or our wide fisheye, rational, division")
    s.add_argument("--sigma", type=float, default=0.1, help="corner noise of a fronto-parallel board, px")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--train", type=int, default=15, help="training views (15)")
    s.add_argument("--test", type=int, default=5, help="test views (5)")
    s.add_argument("--output", required=True, metavar="DIR", help="folder to write into")
    s.set_defaults(run=_cmd_simulate)
