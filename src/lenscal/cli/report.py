"""``lenscal report``: the HTML report of a model from files."""
from __future__ import annotations

import sys
import warnings

from ..report import write_report

__all__ = ["register_cli"]


def _cmd_report(args) -> int:
    from ..calibration import load_model
    from ..observations import load_observations
    calib = load_model(args.model)
    obs = load_observations(args.observations, skip_empty=args.skip_empty_views)
    test = load_observations(args.test, skip_empty=args.skip_empty_views) if args.test else None
    truth = None
    if args.truth:
        from ..evaluation import as_truth
        truth = as_truth(str(args.truth))
    sources = {"model": args.model, "observations": args.observations, "test": args.test, "truth": args.truth,
               "images": args.images}
    with warnings.catch_warnings():  # no raw numpy warning reaches the user (as calibrate --output-dir)
        warnings.simplefilter("ignore", RuntimeWarning)
        path = write_report(calib, obs, args.output, test=test, truth=truth, images=args.images, title=args.title,
                            sources=sources)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    return 0


def register_cli(subparsers) -> None:
    """Add ``lenscal report`` to the CLI's subparsers."""
    p = subparsers.add_parser("report", help="one self-contained HTML page of a calibration",
                              description="Write one self-contained HTML page (figures embedded) showing a "
                              "calibration: coverage of the image, residuals, the distortion field, per-view "
                              "errors, train/test metrics, parameters with their uncertainty, and the error of "
                              "the OpenCV/ROS exports.")
    p.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    p.add_argument("--observations", required=True, metavar="FILE",
                   help="the training observations (lenscal.observations/1)")
    p.add_argument("--test", metavar="FILE", help="held-out observations to evaluate on")
    p.add_argument("--skip-empty-views", action="store_true", help="ignore views with no detected corner")
    p.add_argument("--truth", metavar="FILE", help="lenscal.truth/1 file of a simulation (field and parameter errors)")
    p.add_argument("--images", metavar="DIR", help="folder of the calibration images: one or two are shown undistorted")
    p.add_argument("--title", help="page title")
    p.add_argument("--output", required=True, metavar="FILE", help="HTML file to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(run=_cmd_report)
