"""``lenscal calibrate``: from observations (or images: detection first) to a model file, or with
``--output-dir`` to everything (:mod:`.photos`)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..evaluation.coverage import coverage_advice, image_coverage
from ..errors import InputError
from ..uncertainty import summary_line
from .common import (FIT_FLAGS, add_detect_options, add_fit_options, check_alpha, check_output_dir, cli_option_names,
                     detect_from_args, fit_options, selection_lines)

__all__ = ["register_cli"]


def _cmd_calibrate(args) -> int:
    from ..calibration import save_model
    from ..methods import calibrate
    from ..observations import load_observations
    if args.output is None and args.output_dir is None:
        raise InputError("give --output FILE (the model) or, with images, --output-dir DIR (everything)")
    if args.output_dir is None and (args.kfold is not None or args.alpha is not None or args.no_report):
        raise InputError("--kfold, --alpha and --no-report go with --output-dir")
    if args.kfold is not None and (args.kfold < 0 or args.kfold == 1):
        raise InputError(f"--kfold must be 0 (no cross-validation) or >= 2, got {args.kfold}")
    check_alpha(args.alpha)
    failures = {}
    if args.images:
        if args.observations is not None:
            raise InputError("give either images (with --board) or --observations, not both")
        corner_files = [f for f in args.images if str(f).lower().endswith(".json")]
        if corner_files:
            raise InputError(f"{corner_files[0]} is not an image: a corners file (lenscal.observations/1) goes "
                             f"with --observations {corner_files[0]}")
        from ..observations import save_observations
        if args.output_dir is not None:  # before the detection, not after
            from ..images import image_files, output_image_names
            check_output_dir(Path(args.output_dir))
            output_image_names(image_files(args.images))
        obs, failures = detect_from_args(args, with_failures=True)
        if args.save_observations:
            save_observations(obs, args.save_observations)
    elif args.observations is None:
        raise InputError("give --observations FILE (lenscal.observations/1) or images with --board COLSxROWS")
    elif args.output_dir is not None:
        raise InputError("--output-dir needs the images (it writes them undistorted); with --observations use --output")
    else:
        obs = load_observations(args.observations, skip_empty=args.skip_empty_views)
    try:
        calib = calibrate(obs, method=args.method, **fit_options(args))
    except InputError as e:  # a method's option names as the command line's (`max_iter` -> --max-iter)
        flags = {n for n in FIT_FLAGS if getattr(args, n, None) is not None}
        raise type(e)(cli_option_names(str(e), flags)) from None
    set_aside = calib.diagnostics.get("set_aside_views") or {}
    if set_aside:  # degenerate or duplicate views (named in the warnings): what follows uses the fitted ones
        obs = obs.subset([n for n in obs.names if n not in set_aside])
    if args.output_dir is not None:
        from .photos import run_output_dir
        if "model_selection" in calib.diagnostics:
            for line in selection_lines(calib.diagnostics["model_selection"],
                                        printed=calib.diagnostics.get("warnings", ())):
                print(line, file=sys.stderr)
        for w in calib.diagnostics.get("warnings", []):
            print(f"warning: {cli_option_names(w, FIT_FLAGS)}", file=sys.stderr)
        return run_output_dir(args, obs, failures, calib)
    save_model(calib, args.output)
    d = calib.distortion
    fit = calib.diagnostics.get("distortion_fit", {})
    if "model_selection" in calib.diagnostics:
        for line in selection_lines(calib.diagnostics["model_selection"],
                                        printed=calib.diagnostics.get("warnings", ())):
            print(line, file=sys.stderr)
    print(f"{args.method}: {len(obs)} views, {sum(v.count for v in obs.views)} corners; "
          f"fit rms {fit.get('rms_px', float('nan')):.4f} px; centre ({d.centre[0]:.2f}, {d.centre[1]:.2f}); "
          + (", ".join(f"{k}={v:.6g}" for k, v in d.params().items()) if len(d.param_names) <= 16
             else f"{d.name} model, {len(d.param_names)} coefficients"), file=sys.stderr)
    print(summary_line(calib.diagnostics.get("field_uncertainty")), file=sys.stderr)
    print(coverage_advice(image_coverage(obs)), file=sys.stderr)
    for w in calib.diagnostics.get("warnings", []):
        print(f"warning: {cli_option_names(w, FIT_FLAGS)}", file=sys.stderr)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def register_cli(sub) -> None:
    c = sub.add_parser("calibrate", help="calibrate distortion then pinhole from observations",
                       description="Calibrate from a lenscal.observations/1 file (or from images: detection first) "
                       "and write a lenscal.model/1 file. "
                       "Methods: hmldc (default; homography-constrained, well posed), mldc (the paper's method "
                       "exactly; its step 1 is ill-posed and leaves pixels of residual distortion), and the "
                       "baselines fccm (OpenCV's full calibration), nmldc (straight lines).")
    c.add_argument("--observations", metavar="FILE", help="corners, lenscal.observations/1 JSON")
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
    add_fit_options(c)
    c.set_defaults(run=_cmd_calibrate)
