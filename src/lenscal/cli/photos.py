"""``lenscal calibrate PHOTOS --output-dir OUT``: after detection and calibration, everything a
user needs next, written all or nothing: observations, model, undistorted photos, report,
exports, and a summary with the held-out error."""
from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path

from ..errors import EstimationError, InputError, LenscalError
from ..evaluation.coverage import coverage_advice, image_coverage
from ..evaluation.crossval import held_out_line, held_out_summary
from ..uncertainty import summary_line
from .common import OUTPUT_DIR_FILES, check_output_dir, fit_options
from .images import undistort_files

__all__ = ["run_output_dir", "commit_dir", "read_manifest", "MANIFEST"]


MANIFEST = ".lenscal-manifest.json"  # in OUT: the files lenscal wrote there, with their SHA-256
MANIFEST_FORMAT = "lenscal.manifest/1"


def _sha256(path: Path) -> str:
    import hashlib
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tree(root: Path) -> tuple[list[str], list[str]]:
    """The folders and the files under ``root`` (relative POSIX paths, sorted; hidden top-level
    entries, the manifest and temporaries, left out)."""
    dirs, files = [], []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if rel.parts[0].startswith("."):
            continue
        (dirs if p.is_dir() else files).append(rel.as_posix())
    return dirs, files


def _write_manifest(folder: Path, files: dict) -> None:
    from .._io import dumps, write_atomic
    write_atomic(folder / MANIFEST, dumps({
        "format": MANIFEST_FORMAT,
        "about": "the files `lenscal calibrate --output-dir` wrote in this folder; a re-run removes only "
                 "these (unchanged), never another file",
        "files": dict(sorted(files.items()))}))


def read_manifest(out: Path) -> dict:
    """``{relative path: sha256}`` of the files an earlier run wrote in ``out`` (its manifest), only
    paths inside ``out``; {} when there is none or it is unreadable (then nothing is removed)."""
    from pathlib import PurePosixPath
    try:
        d = json.loads((out / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    files = d.get("files") if isinstance(d, dict) and d.get("format") == MANIFEST_FORMAT else None
    if not isinstance(files, dict):
        return {}
    ok = {}
    for rel, digest in files.items():
        pp = PurePosixPath(rel)
        if rel and isinstance(digest, str) and not pp.is_absolute() and ".." not in pp.parts \
                and not pp.parts[0].startswith("."):
            ok[rel] = digest
    return ok


def commit_dir(tmp: Path, out: Path) -> None:
    """Move the finished results from ``tmp`` into ``out``, keeping every file lenscal did not write.

    ``out`` missing: one rename (the manifest inside). Else file by file (each a rename), then the
    files an earlier run wrote (listed in ``out``'s manifest, content unchanged) that this run did
    not make are removed (e.g. report.html with --no-report, the undistorted image of a photo no
    longer given): they would describe another model. Every other file in ``out``, inside
    sub-folders too, is left alone. The manifest lists the union while files move, so an
    interrupted commit still knows what is lenscal's."""
    dirs, files = _tree(tmp)
    digests = {rel: _sha256(tmp / rel) for rel in files}
    _write_manifest(tmp, digests)
    if not out.exists():
        try:
            tmp.rename(out)
            return
        except OSError:
            if not out.is_dir():  # not a race with another run creating it
                raise
    for rel in dirs + files:  # refuse before moving anything
        dest = out / rel
        if dest.exists() and dest.is_dir() != (rel in dirs):
            raise InputError(f"'{dest}' exists and is {'not ' if rel in dirs else ''}a folder; "
                             f"lenscal writes a {'folder' if rel in dirs else 'file'} there")
    old = read_manifest(out)
    _write_manifest(out, {**old, **digests})
    for rel in dirs:
        (out / rel).mkdir(exist_ok=True)
    for rel in files:
        os.replace(tmp / rel, out / rel)
    for rel in sorted(set(old) - set(digests)):
        stale = out / rel
        try:
            if stale.is_file() and not stale.is_symlink() and _sha256(stale) == old[rel]:
                stale.unlink()
        except OSError:
            pass
    _write_manifest(out, digests)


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
    into a temporary folder beside OUT first, moved into OUT only when everything succeeded (a
    re-run removes only what OUT's manifest says lenscal wrote, :func:`commit_dir`) — and print a summary (views used/failed, RMS, held-out error by k-fold cross-validation)."""
    import shutil
    import tempfile
    from ..calibration import save_model
    from ..images import image_files, view_names
    from ..evaluation import test_error
    from ..export import ROS_MODELS, best_conversion, export_warning, write_export
    from ..observations import save_observations
    from ..remap import undistort_maps
    out = Path(args.output_dir)
    check_output_dir(out)
    files = image_files(args.images)
    names = view_names(files)
    n_img = len(files)
    has_K = getattr(calib, "camera_matrix", None) is not None
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.absolute().parent))
    except OSError as e:  # named by the folder asked for, not the temporary one beside it
        raise InputError(f"--output-dir {args.output_dir}: cannot write beside it: {e.strerror or e}") from None
    try:
        umask = os.umask(0o022)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it 0700: give it the mode mkdir would
        save_observations(obs, tmp / "observations.json")
        # held-out error: in model.json's diagnostics, where the summary and the report read it
        cv, cv_why = _held_out(obs, args.method, fit_options(args), args.kfold)
        calib.diagnostics["held_out"] = held_out_summary(cv, skipped=cv_why)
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
        commit_dir(tmp, out)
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
    p(held_out_line(calib.diagnostics["held_out"]))
    p(summary_line(calib.diagnostics.get("field_uncertainty")))
    if conv is not None:
        p("OpenCV export (opencv.yaml): conversion error " + conv.describe())
        p("ROS export (ros.yaml, " + ROS_MODELS[conv_ros.n if conv_ros.n != 4 else 5] + "): conversion error "
          + conv_ros.describe())
        for name, c in (("opencv.yaml", conv), ("ros.yaml", conv_ros)):
            warning = export_warning(calib, c)
            if warning:
                p(f"warning: {name}: {warning}")
    else:
        p("OpenCV/ROS exports: not written (the model has no camera matrix)")
    p(f"undistorted {n_und} of {n_img} images ({maps.valid_fraction:.1%} of output pixels have a source)")
    if report_note:
        p(f"report: not written ({report_note})")
    p(f"wrote {out}/: " + ", ".join(n + ("/" if n == "undistorted" else "") for n in written))
    if args.output:
        p(f"wrote {args.output}")
    return 0
