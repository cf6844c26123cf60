"""What the commands share: the argument parser that fails in one line, option values, the fit
options, the detection options and the detection itself, and the checks of --alpha and of an
output folder."""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from ..errors import EstimationError, InputError
from ..methods.spread import spread_line

__all__ = ["Parser", "option_value", "fit_options", "add_fit_options", "parse_board", "add_detect_options",
           "detect_from_args", "charuco_from_args", "check_alpha", "OUTPUT_DIR_FILES", "check_output_dir",
           "selection_lines", "OUTPUT_FILE_OPTIONS", "check_output_files", "cli_option_names", "FIT_FLAGS"]


class Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line and exit code 2 (an InputError)."""

    def error(self, message):
        raise InputError(f"{message} (see `{self.prog} --help`)")


def option_value(text):
    """KEY=VALUE option values: JSON scalars (numbers, true/false, null) or plain strings."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


FIT_FLAGS = ("model", "radial", "centre_sigma", "scale", "refine", "loss", "f_scale", "max_iter", "outliers",
             "residual", "exportable")


def fit_options(args) -> dict:
    """The method options given on the command line (the fit option group and ``--set``)."""
    opts = {}
    for name in FIT_FLAGS:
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
        opts[k.strip().replace("-", "_")] = option_value(v)
    if opts.get("centre_sigma") == "none":
        opts["centre_sigma"] = None
    return opts


def add_fit_options(p):
    g = p.add_argument_group("model and fit options (hmldc/mldc)",
                             "Without --model, --radial, --no-tangential or --prism, hmldc chooses the distortion model "
                             "from the data (cross-validated held-out error) and prints its choice; any of them "
                             "forces one.")
    g.add_argument("--model", choices=["auto", "polynomial", "rational", "fisheye"],
                   help="hmldc: the distortion family ('auto' = chosen from the data, the default; rational and fisheye "
                        "take --set num=.. den=.. / --radial)")
    g.add_argument("--radial", type=int, help="radial order: polynomial 0-6 (k1..k6, default 2), fisheye 0-4")
    g.add_argument("--no-tangential", action="store_true", help="drop the tangential terms p1, p2")
    g.add_argument("--prism", action="store_true", help="add thin-prism terms s1, s2")
    g.add_argument("--fix-centre", action="store_true", help="distortion centre fixed at the image centre")
    g.add_argument("--centre-sigma", type=option_value, metavar="PX",
                   help="hmldc: std of the Gaussian prior of the distortion centre about the image centre "
                        "(principal point in the final refinement), px ('auto' = 2%% of the diagonal, "
                        "'none' = pure ML)")
    g.add_argument("--scale", type=option_value, metavar="PX", help="normalisation scale during the fit ('auto')")
    g.add_argument("--refine", choices=["none", "full"],
                   help="hmldc: 'full' = joint refinement of K, poses and distortion at the end")
    g.add_argument("--loss", choices=["linear", "huber", "cauchy"], help="robust loss on corner residuals")
    g.add_argument("--f-scale", type=float, metavar="PX", help="robust loss scale, px (default 1)")
    g.add_argument("--max-iter", type=int, help="LM iteration limit")
    g.add_argument("--outliers", choices=["reject", "keep"],
                   help="hmldc: 'reject' (default) sets aside corners beyond 4.5 robust standard deviations of "
                        "their view (more with more than ~1250 corners, so that clean data lose 0.05 corners in "
                        "expectation) and names them; 'keep' fits every corner")
    g.add_argument("--residual", choices=["none", "spline", "auto"],
                   help="hmldc: a smooth residual field (cubic B-spline over the image) on top of the model: 'spline' "
                        "always, 'auto' when held-out views say it helps (--set residual_cells=[nx,ny], default 8 "
                        "along u)")
    g.add_argument("--exportable", choices=["opencv", "ros"],
                   help="hmldc: choose the model among those `lenscal export --format opencv|ros` writes faithfully "
                        "(0.1 px RMS, 0.5 px max inside the boards' hull; no residual field); a forced model gets a "
                        "warning when the format does not carry it")
    g.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any other method option, e.g. --set variant=rational for fccm (repeatable)")


def check_alpha(alpha) -> None:
    """``--alpha`` (the output camera of undistorted images) must be None or in [0, 1]."""
    if alpha is not None and not 0 <= alpha <= 1:
        raise InputError(f"--alpha must be in [0, 1], got {alpha}")


def parse_board(text):
    """``COLSxROWS`` (inner corners) -> (cols, rows)."""
    try:
        c, r = text.lower().split("x")
        return int(c), int(r)
    except (ValueError, AttributeError):
        raise InputError(f"--board must be COLSxROWS inner corners, e.g. 9x6; got {text!r}") from None


def detect_from_args(args, *, with_failures=False):
    """Run detection for ``lenscal detect`` / ``lenscal calibrate IMAGES``; returns Observations
    (and the {name: reason} of the images without a board if ``with_failures``).
    Per-image failures are printed by name; nothing usable -> InputError (exit 2)."""
    from ..detect import detect_images
    cboard = charuco_from_args(args)
    if not args.board:
        raise InputError("give --board COLSxROWS (inner corners) with images")
    if cboard is None:
        cols, rows = parse_board(args.board)
    if args.overlays:
        Path(args.overlays).mkdir(parents=True, exist_ok=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # empty-slice means inside the refinement
            if cboard is not None:
                obs, failures = detect_images(args.images, charuco=cboard, workers=args.workers,
                                              progress=not args.no_progress, overlay_dir=args.overlays)
            else:
                obs, failures = detect_images(args.images, cols, rows, spacing=args.spacing, unit=args.unit,
                                              workers=args.workers, progress=not args.no_progress,
                                              overlay_dir=args.overlays)
    except EstimationError as e:
        for name, why in getattr(e, "failures", {}).items():
            print(f"{name}: {why}", file=sys.stderr)
        raise InputError(str(e)) from None
    except InputError as e:
        seen = getattr(e, "board_seen", None)
        if seen is None:  # (the ChArUco layout's option named as the flag)
            raise InputError(cli_option_names(str(e), ("legacy",))) from None
        raise InputError(f"the board seen has {seen[0]}x{seen[1]} inner corners, --board says {cols}x{rows} "
                         f"(in {len(e.images)} of {e.n_images} images, e.g. {e.example}): "
                         f"give --board {seen[0]}x{seen[1]}") from None
    for name, why in failures.items():
        print(f"{name}: {why}", file=sys.stderr)
    print(f"board found in {len(obs)} of {len(obs) + len(failures)} images", file=sys.stderr)
    if cboard is not None:
        n = sum(v.count for v in obs.views)
        print(f"ChArUco: {n} corners in {len(obs)} views ({n / (len(obs) * obs.board.size):.0%} of the board's "
              f"{obs.board.size} per view; {sum(v.count < obs.board.size for v in obs.views)} partial views)",
              file=sys.stderr)
    return (obs, failures) if with_failures else obs


def charuco_from_args(args):
    """The :class:`lenscal.board.CharucoBoard` of ``--charuco --board --spacing --marker
    --dictionary`` (None without ``--charuco``); InputError for inconsistent options."""
    from ..board import CharucoBoard
    charuco = getattr(args, "charuco", False)
    if not charuco:
        if getattr(args, "marker", None) is not None or getattr(args, "dictionary", None) is not None \
                or getattr(args, "legacy", False):
            raise InputError("--marker, --dictionary and --legacy go with --charuco")
        return None
    if not args.board:
        raise InputError("give --board COLSxROWS (squares of the ChArUco board, e.g. 12x9) with --charuco")
    try:
        c, r = args.board.lower().split("x")
        cols, rows = int(c), int(r)
    except (ValueError, AttributeError):
        raise InputError(f"--board must be COLSxROWS squares with --charuco, e.g. 12x9; got {args.board!r}") from None
    if args.marker is None or args.dictionary is None:
        raise InputError("--charuco needs --marker (marker size, unit of --spacing) and --dictionary "
                         "(an OpenCV name, e.g. DICT_5X5_100)")
    return CharucoBoard(cols=cols, rows=rows, spacing=args.spacing, marker=args.marker, dictionary=args.dictionary,
                        unit=args.unit, legacy=bool(getattr(args, "legacy", False)))


def add_detect_options(p, *, images_required):
    p.add_argument("images", nargs="+" if images_required else "*", metavar="IMAGE",
                   help="chessboard images (PNG/JPG/TIFF, grey or colour, 8/16 bit) or folders of them")
    p.add_argument("--board", metavar="COLSxROWS",
                   help="inner corners per row x per column, e.g. 9x6; with --charuco the squares, as OpenCV's "
                        "CharucoBoard takes them, e.g. 12x9")
    p.add_argument("--spacing", type=float, default=1.0, help="square size (default 1)")
    g = p.add_argument_group("ChArUco boards (corners identified by markers: boards cut by the image border count)")
    g.add_argument("--charuco", action="store_true",
                   help="the board is a ChArUco board; the observations hold its (cols-1)x(rows-1) inner corners "
                        "by ChArUco id, null where not seen")
    g.add_argument("--marker", type=float, metavar="SIZE", help="with --charuco: marker size (unit of --spacing)")
    g.add_argument("--dictionary", metavar="NAME", help="with --charuco: OpenCV's ArUco dictionary, e.g. DICT_5X5_100")
    g.add_argument("--legacy", action="store_true",
                   help="with --charuco: the board has OpenCV's legacy layout (before 4.6; calib.io boards); it "
                        "differs only with an even number of rows, and a wrong layout is refused")
    p.add_argument("--unit", default="square", help="unit of --spacing, e.g. mm (default 'square')")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--overlays", metavar="DIR", help="write an image per view showing the detected corners")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


OUTPUT_DIR_FILES = ("observations.json", "model.json", "undistorted", "report.html", "opencv.yaml", "ros.yaml")


def check_output_dir(out: Path) -> None:
    """Fail before any work when ``out`` cannot take the results."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--output-dir '{out}' exists and is not a folder")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise InputError(f"the folder of --output-dir '{out}' ('{parent}') does not exist")
    if out.is_dir():
        for name in OUTPUT_DIR_FILES:
            p = out / name
            if p.exists() and p.is_dir() != (name == "undistorted"):
                raise InputError(f"'{p}' exists and is {'not ' if name == 'undistorted' else ''}a folder")


# the options naming a file a command writes, by command: checked before any work
OUTPUT_FILE_OPTIONS = {"calibrate": ("output", "save_observations"), "detect": ("output",), "export": ("output",),
                       "undistort": ("save_maps",), "undistort-points": ("output",), "evaluate": ("output",),
                       "report": ("output",)}


def check_output_files(args) -> None:
    """Every output file option of the command must name a file that can be written: not a folder,
    in a folder that exists. The message names the option and the path as given."""
    for dest in OUTPUT_FILE_OPTIONS.get(getattr(args, "command", None), ()):
        value = getattr(args, dest, None)
        if value is None:
            continue
        opt = "--" + dest.replace("_", "-")
        p = Path(value)
        if p.is_dir():
            raise InputError(f"{opt} {value}: is a folder, expected a file to write")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise InputError(f"{opt} {value}: the folder '{parent}' does not exist")


def cli_option_names(message: str, flags) -> str:
    """A method's error message with its option names (`max_iter`) as the command line's
    (--max-iter) for the options given as flags (``flags``: their option names)."""
    import re

    def sub(m):
        name = m.group(2)
        return f"--{name.replace('_', '-')}" if name in flags else m.group(0)

    def sub_value(m):  # `outliers="keep"` -> `--outliers keep`
        name, value = m.group(1), m.group(2)
        return f"`--{name.replace('_', '-')} {value}`" if name in flags else m.group(0)
    message = re.sub(r'`([a-z_]+)="?([\w.-]+)"?`', sub_value, message)
    return re.sub(r"(model option |option )?`([a-z_]+)`", sub, message)


def selection_lines(selection: dict, limit: int = 6, printed=()) -> list[str]:
    """The model-selection table of ``diagnostics["model_selection"]`` as text lines: the criterion,
    then the chosen candidate, every one the outer-corner test scored (its note names them) and
    the best others by held-out error (at most ``limit`` besides the chosen), one per line: model,
    coefficients, held-out RMS, outer-corner RMS, chosen; then the notes not in ``printed``
    (e.g. the warnings, which the caller prints itself)."""
    rows = [r for r in selection.get("candidates", []) if r.get("heldout_rms_px") is not None
            or r.get("train_rms_px") is not None]

    def err(r):
        v = r.get("heldout_rms_px")
        return v if v is not None else r.get("train_rms_px") or float("inf")
    chosen = [r for r in rows if r.get("chosen")]
    scored = [r for r in rows if not r.get("chosen") and r.get("extrapolation_rms_px") is not None]
    others = sorted((r for r in rows if not r.get("chosen") and r.get("one_to_one") is not False
                     and r.get("extrapolation_rms_px") is None), key=err)
    shown = scored + others[:max(0, limit - len(scored))]
    rejected = [r for r in rows if r.get("one_to_one") is False]
    outer = any(r.get("extrapolation_rms_px") is not None for r in rows)  # the wide-lens tie-break ran
    out = [f"model selection: {selection.get('criterion', '')}",
           f"  {'model':42s} {'coeffs':>6s}  {'held-out RMS px':>15s}" + (f"  {'outer corners px':>16s}" if outer else "")]
    for r in sorted(chosen + shown, key=err):
        mark = "  <- chosen" if r.get("chosen") else ""
        v = err(r)
        x = r.get("extrapolation_rms_px")
        col = (f"  {x:16.5f}" if x is not None else f"  {'':16s}") if outer else ""
        out.append(f"  {r['model']:42s} {r['coefficients']:6d}  {v:15.5f}{col}{mark}")
    if rejected:
        out.append(f"  ({len(rejected)} candidate(s) rejected: not one-to-one over the image, e.g. "
                   f"{rejected[0]['model']}: {rejected[0].get('rejected', '')})")
    for n in selection.get("notes", []):
        if n not in printed:
            out.append(f"  note: {n}")
    spread = spread_line(selection.get("spread"))
    if spread:
        out.append(f"  {spread}")
    return out
