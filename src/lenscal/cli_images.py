"""CLI commands on images and exports: ``lenscal undistort`` and ``lenscal export``.

Registered into :mod:`lenscal.cli` through :func:`register_cli`.
"""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path



from .errors import EstimationError, InputError, LenscalError
from .images import output_image_name, write_image
from .remap import undistort_image

__all__ = ["register_cli", "run_output_dir", "OUTPUT_DIR_FILES"]


def _cmd_export(args) -> int:
    from .calibration import load_model
    from .export import write_export
    calib = load_model(args.model)
    out = args.output or f"{Path(args.model).with_suffix('')}.{ {'opencv': 'yaml', 'ros': 'yaml', 'json': 'json'}[args.format] }"
    options = {}
    if args.format in ("opencv", "ros") and args.coefficients is not None:
        options["coefficients"] = args.coefficients
    if args.format == "ros" and args.camera_name:
        options["camera_name"] = args.camera_name
    if args.max_error is not None and args.format != "json":
        options["max_error_px"] = args.max_error
    conv = write_export(calib, args.format, out, **options)
    if conv is not None:
        print(f"conversion to OpenCV's model ({conv.n} coefficients): " + conv.describe(), file=sys.stderr)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _read_colour(path):
    from .images import read_raw
    return read_raw(path)


def _undistort_files(calib, files, out_dir, maps, *, first=None, quiet=()):
    """Undistort every image of ``files`` into ``out_dir`` (atomic per file). Images that cannot be
    read or have another size are reported by name (unless their name is in ``quiet``).
    Returns (number written, {name: reason})."""
    failures = {}
    done = 0
    w, h = calib.image_size
    for i, p in enumerate(files):
        p = Path(p)
        try:
            img = first if (i == 0 and first is not None) else _read_colour(p)
            if img.shape[1] != w or img.shape[0] != h:
                raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, the model is for {w}x{h}")
            und = undistort_image(img, maps)
            write_image(out_dir / output_image_name(p), und)
            done += 1
        except InputError as e:
            failures[p.name] = str(e)
            if p.name not in quiet:
                print(f"{p.name}: not undistorted: {e}", file=sys.stderr)
    return done, failures


def _cmd_undistort(args) -> int:
    from .calibration import load_model
    from .remap import save_maps, undistort_maps
    calib = load_model(args.model)
    out_dir = Path(args.output)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--output '{out_dir}' exists and is not a folder")
    if args.alpha is not None and not 0 <= args.alpha <= 1:
        raise InputError(f"--alpha must be in [0, 1], got {args.alpha}")
    images = [Path(p) for p in args.images]
    if not images:
        raise InputError("give at least one image")
    first = _read_colour(images[0])  # fail early on an unreadable first image
    maps = undistort_maps(calib, new_camera="keep" if args.alpha is None else float(args.alpha))
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.save_maps:
        save_maps(maps, args.save_maps)
    done, failures = _undistort_files(calib, images, out_dir, maps, first=first)
    print(f"undistorted {done} of {len(images)} images into {out_dir} "
          f"({maps.valid_fraction:.1%} of output pixels have a source)", file=sys.stderr)
    if done == 0:
        raise InputError(f"no image could be undistorted ({len(failures)} failed)")
    return 0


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
    from .detect import detect_images
    from .errors import EstimationError
    if not args.board:
        raise InputError("give --board COLSxROWS (inner corners) with images")
    cols, rows = parse_board(args.board)
    if args.overlays:
        Path(args.overlays).mkdir(parents=True, exist_ok=True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # empty-slice means inside the refinement
            obs, failures = detect_images(args.images, cols, rows, spacing=args.spacing, unit=args.unit,
                                          workers=args.workers, progress=not args.no_progress,
                                          overlay_dir=args.overlays)
    except EstimationError as e:
        for name, why in getattr(e, "failures", {}).items():
            print(f"{name}: {why}", file=sys.stderr)
        raise InputError(str(e)) from None
    for name, why in failures.items():
        print(f"{name}: {why}", file=sys.stderr)
    print(f"board found in {len(obs)} of {len(obs) + len(failures)} images", file=sys.stderr)
    return (obs, failures) if with_failures else obs


def add_detect_options(p, *, images_required):
    p.add_argument("images", nargs="+" if images_required else "*", metavar="IMAGE",
                   help="chessboard images (PNG/JPG/TIFF, grey or colour, 8/16 bit) or folders of them")
    p.add_argument("--board", metavar="COLSxROWS", help="inner corners per row x per column, e.g. 9x6")
    p.add_argument("--spacing", type=float, default=1.0, help="square size (default 1)")
    p.add_argument("--unit", default="square", help="unit of --spacing, e.g. mm (default 'square')")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument("--overlays", metavar="DIR", help="write an image per view showing the detected corners")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _cmd_detect(args) -> int:
    from .observations import save_observations
    obs = detect_from_args(args)
    save_observations(obs, args.output)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def register_cli(sub) -> None:
    d = sub.add_parser("detect", help="find chessboard corners in images",
                       description="lenscal's grid detector (OpenCV's detectors as fallbacks), then its own sub-pixel refinement; consistent corner "
                       "order across views; per-image failures reported by name without stopping the run.")
    add_detect_options(d, images_required=True)
    d.add_argument("--output", required=True, metavar="FILE", help="observations file to write")
    d.set_defaults(run=_cmd_detect)

    e = sub.add_parser("export", help="write the model for OpenCV, ROS or as JSON",
                       description="OpenCV FileStorage YAML (camera_matrix, distortion_coefficients), ROS "
                       "camera_info YAML, or lenscal.model/1 JSON. lenscal's polynomial model is not OpenCV's: "
                       "the closest OpenCV model is fitted over the whole image and its conversion error (px, "
                       "RMS and max) is written into the file and printed.")
    e.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    e.add_argument("--format", required=True, choices=["opencv", "ros", "json"], help="output format")
    e.add_argument("--output", metavar="FILE", help="file to write (default: next to the model)")
    e.add_argument("--coefficients", type=int, choices=[4, 5, 8, 12],
                   help="number of OpenCV coefficients to fit (default 5: k1 k2 p1 p2 k3)")
    e.add_argument("--camera-name", help="ROS camera_name (default 'camera')")
    e.add_argument("--max-error", type=float, metavar="PX",
                   help="fail (exit 1) if the conversion error exceeds this, px")
    e.set_defaults(run=_cmd_export)

    u = sub.add_parser("undistort", help="undistort images with a model",
                       description="Remap images to the ideal (pinhole) image of the model. The look-up tables "
                       "are built once; every image must have the model's size.")
    u.add_argument("images", nargs="+", metavar="IMAGE", help="PNG/JPG/TIFF images")
    u.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    u.add_argument("--output", required=True, metavar="DIR", help="folder for the undistorted images")
    u.add_argument("--alpha", type=float, metavar="A",
                   help="output camera like getOptimalNewCameraMatrix: 0 = every output pixel valid, "
                        "1 = every source pixel kept (default: keep the model's K)")
    u.add_argument("--save-maps", metavar="FILE", help="also save the remap tables (.npz)")
    u.set_defaults(run=_cmd_undistort)


# ====================================================================================== one command
OUTPUT_DIR_FILES = ("observations.json", "model.json", "undistorted", "report.html", "opencv.yaml", "ros.yaml")


def _check_output_dir(out: Path) -> None:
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


def _commit_dir(tmp: Path, out: Path) -> None:
    """Move the finished results from ``tmp`` into ``out``: a rename when ``out`` does not exist,
    else entry by entry (each a rename; an old ``undistorted/`` is swapped out whole; results of an
    earlier run that this one did not make, e.g. report.html with --no-report, are removed, as they
    would describe another model; other files in ``out`` are left alone)."""
    import shutil
    if not out.exists():
        try:
            tmp.rename(out)
            return
        except OSError:
            if not out.is_dir():  # not a race with another run creating it
                raise
    made = sorted(e for e in tmp.iterdir() if not e.name.startswith("."))
    for entry in made:
        dest = out / entry.name
        if entry.is_dir() and dest.is_dir():
            old = tmp / f".old-{entry.name}"
            dest.rename(old)
            entry.rename(dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(entry, dest)
    for name in set(OUTPUT_DIR_FILES) - {e.name for e in made}:
        stale = out / name
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
        elif stale.exists():
            stale.unlink()


def _held_out(obs, method, options, kfold):
    """k-fold cross-validation summary (dict) or None with the reason."""
    from .evaluation import cross_validate
    n = len(obs)
    kfold = 5 if kfold is None else kfold
    if kfold == 0:
        return None, "skipped (--kfold 0)"
    k = min(kfold, n)
    if n < 6 or k < 2:
        return None, f"skipped: {n} views, need 6 or more"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            cv = cross_validate(obs, method, kfold=k, seed=0, **options)
    except (EstimationError, InputError) as e:
        return None, f"failed: {e}"
    return cv, None


def run_output_dir(args, obs, failures, calib) -> int:
    """``lenscal calibrate IMAGES --output-dir OUT``: after detection and calibration, write
    OUT/observations.json, model.json, undistorted/*, report.html, opencv.yaml, ros.yaml — all
    into a temporary folder beside OUT first, moved into OUT only when everything succeeded —
    and print a summary (views used/failed, RMS, held-out error by k-fold cross-validation)."""
    import shutil
    import tempfile
    from .calibration import save_model
    from .images import image_files, view_names
    from .evaluation import test_error
    from .export import convert_to_opencv, write_export
    from .observations import save_observations
    from .remap import undistort_maps
    out = Path(args.output_dir)
    _check_output_dir(out)
    files = image_files(args.images)
    names = view_names(files)
    n_img = len(files)
    has_K = getattr(calib, "camera_matrix", None) is not None
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.absolute().parent))
    try:
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700: give it the mode mkdir would
        save_observations(obs, tmp / "observations.json")
        save_model(calib, tmp / "model.json")
        # undistorted photos (every readable image of the right size, boards found or not)
        (tmp / "undistorted").mkdir()
        alpha = getattr(args, "alpha", None)
        if alpha is not None and not 0 <= alpha <= 1:
            raise InputError(f"--alpha must be in [0, 1], got {alpha}")
        maps = undistort_maps(calib, new_camera="keep" if alpha is None else float(alpha))
        n_und, und_fail = _undistort_files(calib, files, tmp / "undistorted", maps,
                                           quiet=set(failures) | {Path(n).name for n in failures})
        # exports: one conversion for both (ROS plumb_bob = OpenCV's 5 coefficients)
        conv = None
        if has_K:
            conv = convert_to_opencv(calib, coefficients=5)
            write_export(calib, "opencv", tmp / "opencv.yaml", conversion=conv)
            write_export(calib, "ros", tmp / "ros.yaml", conversion=conv, coefficients=5)
        # held-out error
        cv, cv_why = _held_out(obs, args.method, _fit_options(args), args.kfold)
        # report
        report_note = "--no-report" if getattr(args, "no_report", False) else None
        if report_note is None:
            try:
                from .report import write_report
                sources = {"images": ", ".join(str(p) for p in args.images), "model": "model.json",
                           "observations": "observations.json", "method": args.method}
                where = Path(args.images[0]).name if len(args.images) == 1 and Path(args.images[0]).is_dir() \
                    else out.name
                title = f"{where} ({len(obs)} views, {obs.board.cols}x{obs.board.rows})"
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    write_report(calib, obs, tmp / "report.html",
                                 images=[files[names.index(v)] for v in obs.names],
                                 title=title, sources=sources)
            except LenscalError as e:  # e.g. no matplotlib: everything else is still useful
                report_note = str(e)
        te = test_error(calib, obs) if has_K else None
        written = [n for n in OUTPUT_DIR_FILES if (tmp / n).exists()]
        _commit_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    if args.output:  # the model also where --output says
        save_model(calib, args.output)

    # ---- summary
    p = lambda s: print(s, file=sys.stderr)  # noqa: E731
    p(f"views: {len(obs)} of {n_img} images used ({sum(v.count for v in obs.views)} corners)"
      + (f"; {len(failures)} failed: " + ", ".join(Path(k).name for k in failures) if failures else ""))
    if te is not None:
        p(f"reprojection error ({args.method}, training views): RMS {te['rms_px']:.4f} px, "
          f"mean {te['mean_px']:.4f} px, max {te['max_px']:.4f} px")
    if cv is not None:
        m = cv["mean"]
        nce = f", NCE {m['test_nce']:.3f}" if m.get("test_nce") is not None else ""
        p(f"held-out ({len(cv['folds'])}-fold cross-validation, views never used to fit): mean error "
          f"{m['test_e_d_px']:.4f} px{nce} (training {m['train_e_d_px']:.4f} px)")
    else:
        p(f"held-out error: {cv_why}")
    if conv is not None:
        p(f"OpenCV/ROS export ({conv.n} coefficients): conversion error " + conv.describe())
    else:
        p("OpenCV/ROS exports: not written (the model has no camera matrix)")
    p(f"undistorted {n_und} of {n_img} images ({maps.valid_fraction:.1%} of output pixels have a source)")
    if report_note:
        p(f"report: not written ({report_note})")
    p(f"wrote {out}/: " + ", ".join(n + ("/" if n == "undistorted" else "") for n in written))
    if args.output:
        p(f"wrote {args.output}")
    return 0


def _fit_options(args):
    from .cli import _options
    return _options(args)
