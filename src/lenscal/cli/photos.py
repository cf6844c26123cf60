"""``lenscal calibrate PHOTOS --output-dir OUT``: after detection and calibration, everything a
user needs next, written all or nothing: observations, model, undistorted photos, report,
exports, and a summary with the held-out error."""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

from ..errors import EstimationError, InputError, LenscalError
from ..evaluation.coverage import coverage_advice, image_coverage
from ..uncertainty import summary_line
from .common import OUTPUT_DIR_FILES, check_output_dir, fit_options
from .images import undistort_files

__all__ = ["run_output_dir"]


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
    from ..evaluation import cross_validate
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
    from ..calibration import save_model
    from ..images import image_files, view_names
    from ..evaluation import test_error
    from ..export import ROS_MODELS, best_conversion, write_export
    from ..observations import save_observations
    from ..remap import undistort_maps
    out = Path(args.output_dir)
    check_output_dir(out)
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
        maps = undistort_maps(calib, new_camera="keep" if alpha is None else float(alpha))
        n_und, und_fail = undistort_files(calib, files, tmp / "undistorted", maps,
                                           quiet=set(failures) | {Path(n).name for n in failures})
        # exports: the OpenCV model that reproduces the calibration best inside the boards' region, for
        # each format (the candidates fitted once for both)
        conv = conv_ros = None
        if has_K:
            conv, table = best_conversion(calib, "opencv")
            conv_ros, _ = best_conversion(calib, "ros", conversions=table)
            write_export(calib, "opencv", tmp / "opencv.yaml", conversion=conv)
            write_export(calib, "ros", tmp / "ros.yaml", conversion=conv_ros)
        # held-out error
        cv, cv_why = _held_out(obs, args.method, fit_options(args), args.kfold)
        # report
        report_note = "--no-report" if getattr(args, "no_report", False) else None
        if report_note is None:
            try:
                from ..report import write_report
                sources = {"images": ", ".join(str(p) for p in args.images), "model": "model.json",
                           "observations": "observations.json", "method": args.method}
                where = Path(args.images[0]).name if len(args.images) == 1 and Path(args.images[0]).is_dir() \
                    else out.name
                title = f"{where} ({len(obs)} views, {obs.board.cols}x{obs.board.rows})"
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    write_report(calib, obs, tmp / "report.html",
                                 images=[files[names.index(v)] for v in obs.names],
                                 title=title, sources=sources, conversions=table if has_K else None)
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
    p(coverage_advice(image_coverage(obs)))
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
    p(summary_line(calib.diagnostics.get("field_uncertainty")))
    if conv is not None:
        p("OpenCV export (opencv.yaml): conversion error " + conv.describe())
        p("ROS export (ros.yaml, " + ROS_MODELS[conv_ros.n if conv_ros.n != 4 else 5] + "): conversion error "
          + conv_ros.describe())
    else:
        p("OpenCV/ROS exports: not written (the model has no camera matrix)")
    p(f"undistorted {n_und} of {n_img} images ({maps.valid_fraction:.1%} of output pixels have a source)")
    if report_note:
        p(f"report: not written ({report_note})")
    p(f"wrote {out}/: " + ", ".join(n + ("/" if n == "undistorted" else "") for n in written))
    if args.output:
        p(f"wrote {args.output}")
    return 0
