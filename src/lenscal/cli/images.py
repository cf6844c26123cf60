"""``lenscal detect`` (corners of images), ``lenscal undistort`` (images through a model) and
``lenscal export`` (the model for OpenCV, ROS or as JSON)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import InputError
from ..images import image_files, output_image_names, read_raw, write_image
from ..remap import undistort_image
from .common import add_detect_options, check_alpha, detect_from_args

__all__ = ["register_cli", "undistort_files", "conversion_lines"]


def _cmd_export(args) -> int:
    from ..calibration import load_model
    from ..export import export_warning, write_export
    calib = load_model(args.model)
    out = args.output or f"{Path(args.model).with_suffix('')}.{ {'opencv': 'yaml', 'ros': 'yaml', 'json': 'json'}[args.format] }"
    options = {}
    if args.format in ("opencv", "ros") and args.coefficients is not None:
        options["coefficients"] = args.coefficients
    if args.format == "ros" and args.camera_name:
        options["camera_name"] = args.camera_name
    if args.max_error is not None and args.format != "json":
        options["max_error_px"] = args.max_error
    if args.format != "json" and args.coefficients is None and calib.camera_matrix is not None:
        from ..export import best_conversion
        conv, table = best_conversion(calib, args.format)
        for line in conversion_lines(table, conv, args.format):
            print(line, file=sys.stderr)
        options["conversion"] = conv
    conv = write_export(calib, args.format, out, **options)
    if conv is not None:
        print(f"wrote the {conv.label} model: conversion error " + conv.describe(), file=sys.stderr)
        warning = export_warning(calib, conv)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _coefficients(text):
    if text == "fisheye":
        return text
    if text in ("4", "5", "8", "12", "14"):
        return int(text)
    raise InputError(f"--coefficients must be 4, 5, 8, 12, 14 or fisheye, got {text!r}")


def conversion_lines(table, chosen, fmt) -> list[str]:
    """The export candidates of :func:`lenscal.export.best_conversion` as text lines, the chosen
    marked: the OpenCV model, its error inside the boards' hull and over the whole image, and the
    share of the pixels with a ray where it is within :data:`lenscal.export.FAITHFUL_MAX_PX`."""
    from ..export import FAITHFUL_MAX_PX
    out = [f"{fmt} export: the OpenCV model reproducing the calibration best inside the boards' region"]
    for n, c in table.items():
        if isinstance(c, str):
            out.append(f"  {str(n):8s} failed: {c}")
            continue
        board = "n/a" if c.board_rms_px is None else f"rms {c.board_rms_px:.3f} max {c.board_max_px:.3f}"
        mark = "  <- written" if c is chosen else ""
        share = ("" if c.faithful_fraction is None else
                 f", within {FAITHFUL_MAX_PX:g} px at {100 * c.faithful_fraction:.3g}% of the pixels with a ray")
        out.append(f"  {c.label:28s} boards {board} px; image rms {c.rms_px:.3g} max {c.max_px:.3g} px{share}{mark}")
    return out


def undistort_files(calib, files, out_dir, maps, *, first=None, quiet=()):
    """Undistort every image of ``files`` into ``out_dir`` (atomic per file). Images that cannot be
    read or have another size are reported by name (unless their name is in ``quiet``).
    Returns (number written, {name: reason})."""
    failures = {}
    done = 0
    w, h = calib.image_size
    names = output_image_names(files)
    for i, p in enumerate(files):
        p = Path(p)
        try:
            img = first if (i == 0 and first is not None) else read_raw(p)
            if img.shape[1] != w or img.shape[0] != h:
                raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, the model is for {w}x{h}")
            und = undistort_image(img, maps)
            write_image(out_dir / names[i], und)
            done += 1
        except InputError as e:
            failures[p.name] = str(e)
            if p.name not in quiet:
                print(f"{p.name}: not undistorted: {e}", file=sys.stderr)
    return done, failures


def _cmd_undistort(args) -> int:
    from ..calibration import load_model
    from ..remap import opencv_map_format, save_maps, undistort_maps
    calib = load_model(args.model)
    out_dir = Path(args.output)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"--output '{out_dir}' exists and is not a folder")
    check_alpha(args.alpha)
    if args.save_maps:
        opencv_map_format(args.save_maps)  # a name OpenCV could not read back fails before any work
    images = image_files(args.images)  # files, or folders of them
    output_image_names(images)  # no two written under one name
    first = read_raw(images[0])  # fail early on an unreadable first image
    maps = undistort_maps(calib, new_camera="keep" if args.alpha is None else float(args.alpha))
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.save_maps:
        save_maps(maps, args.save_maps)
    done, failures = undistort_files(calib, images, out_dir, maps, first=first)
    print(f"undistorted {done} of {len(images)} images into {out_dir} "
          f"({maps.valid_fraction:.1%} of output pixels have a source)", file=sys.stderr)
    if done == 0:
        raise InputError(f"no image could be undistorted ({len(failures)} failed)")
    return 0


def _cmd_detect(args) -> int:
    from ..observations import save_observations
    obs = detect_from_args(args)
    save_observations(obs, args.output)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


def register_cli(sub) -> None:
    d = sub.add_parser("detect", help="find chessboard (or ChArUco) corners in images",
                       description="lenscal's grid detector (OpenCV's detectors as fallbacks), then its own sub-pixel refinement; consistent corner "
                       "order across views; per-image failures reported by name without stopping the run. With --charuco: "
                       "ChArUco boards (markers decoded by OpenCV, corners refined and checked by lenscal), boards cut "
                       "by the image border kept as partial views.")
    add_detect_options(d, images_required=True)
    d.add_argument("--output", required=True, metavar="FILE", help="observations file to write")
    d.set_defaults(run=_cmd_detect)

    e = sub.add_parser("export", help="write the model for OpenCV, ROS or as JSON",
                       description="OpenCV FileStorage YAML (camera_matrix, distortion_coefficients), ROS "
                       "camera_info YAML, or lenscal.model/1 JSON. lenscal's polynomial model is not OpenCV's: "
                       "OpenCV's models are fitted to it, the one that carries it best is written (faithful inside the "
                       "boards' hull, 0.1 px RMS and 0.5 px max, and straying least outside it) and its conversion "
                       "error (px, RMS and max, inside the hull and over the image) is written into the file and printed.")
    e.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    e.add_argument("--format", required=True, choices=["opencv", "ros", "json"], help="output format")
    e.add_argument("--output", metavar="FILE", help="file to write (default: next to the model)")
    e.add_argument("--coefficients", type=_coefficients, metavar="{4,5,8,12,14,fisheye}",
                   help="the OpenCV model to fit: 4/5 (k1 k2 p1 p2 [k3]), 8 (rational), 12 (rational + thin prism; "
                        "OpenCV only), 14 (+ tilted sensor tauX tauY; OpenCV only), fisheye (cv2.fisheye / ROS equidistant); default: among those faithful inside the boards' "
                        "hull, the one that strays least over the image; without one, the closest inside the hull")
    e.add_argument("--camera-name", help="ROS camera_name (default 'camera')")
    e.add_argument("--max-error", type=float, metavar="PX",
                   help="fail (exit 1) if the conversion error exceeds this, px")
    e.set_defaults(run=_cmd_export)

    u = sub.add_parser("undistort", help="undistort images with a model",
                       description="Remap images to the ideal (pinhole) image of the model. The look-up tables "
                       "are built once; every image must have the model's size.")
    u.add_argument("images", nargs="+", metavar="IMAGE",
                   help="PNG/JPG/TIFF images, or folders of them (written under the same names)")
    u.add_argument("--model", required=True, metavar="FILE", help="lenscal.model/1 file")
    u.add_argument("--output", required=True, metavar="DIR", help="folder for the undistorted images")
    u.add_argument("--alpha", type=float, metavar="A",
                   help="output camera like getOptimalNewCameraMatrix: 0 = every output pixel valid, "
                        "1 = every source pixel kept (default: keep the model's K)")
    u.add_argument("--save-maps", metavar="FILE",
                   help="also save the remap tables: .npz, or OpenCV FileStorage (.yml, .xml, .json, each "
                        "optionally .gz) that cv::remap applies exactly, residual field included")
    u.set_defaults(run=_cmd_undistort)
