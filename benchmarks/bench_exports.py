"""How faithfully the OpenCV / ROS exports carry lenscal's model, on the real corner files.

    python benchmarks/bench_exports.py [--data ../shared/data] [--only NAME ...] [--exportable opencv|ros]

For every ``DATA/*/corners.*.json``: the default calibration (model chosen from the data), then
every OpenCV model the formats can carry (5, 8 rational, 12 rational + thin prism, 14 + tilt,
cv2.fisheye)
fitted to it over the boards' hull and over the whole image (:func:`lenscal.export.convert_to_opencv`;
the better fit of each is shown) and the one each format writes by default
(:func:`lenscal.export.best_conversion`). Printed per data set and candidate: the distorted-image
conversion error ``|D_cv(U(q)) - q|`` inside the training boards' hull (RMS / max px) and over
the whole image (RMS / max px, pixels a model cannot undistort left out and counted), the share of
the pixels with a ray (lenscal's model undistorts them) within 0.5 px with OpenCV's undistortion
converged (``faithful_fraction``), and which
candidate ``opencv.yaml`` and ``ros.yaml`` get. Target (issue 10): inside the hull the written
file agrees with the model to <= 0.1 px RMS and <= 0.5 px max. ``--exportable FMT``: the calibration
chosen among the models that format carries (hmldc's ``exportable``). The last lines count the
files written faithfully.
"""
import argparse
from pathlib import Path

from lenscal.export import EXPORT_CANDIDATES, OpenCVConversion, best_conversion
from lenscal.methods import calibrate
from lenscal.observations import load_observations

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--only", nargs="*", default=())
    ap.add_argument("--exportable", choices=["opencv", "ros"], help="calibrate with hmldc's exportable=FMT")
    a = ap.parse_args()
    faithful = {"opencv": [], "ros": []}
    print("| data set | model | OpenCV model | fitted over | hull RMS / max px | whole image RMS / max px | "
          "within 0.5 px (of the pixels with a ray) | pixels left out | written to |")
    print("|---|---|---|---|---|---|---|---|---|")
    for f in sorted(a.data.glob("*/corners.*.json")):
        name = f"{f.parent.name}[{f.name[8:-5]}]"
        if a.only and not any(o in name for o in a.only):
            continue
        opts = {} if a.exportable is None else {"exportable": a.exportable}
        calib = calibrate(load_observations(f, skip_empty=True), method="hmldc", **opts)
        chosen_cv, table = best_conversion(calib, "opencv")
        chosen_ros, _ = best_conversion(calib, "ros", conversions=table)
        model = calib.diagnostics.get("model_selection", {}).get("chosen", "?")
        for fmt, ch in (("opencv", chosen_cv), ("ros", chosen_ros)):
            faithful[fmt].append((name, ch.faithful))
        for n in EXPORT_CANDIDATES["opencv"]:
            c = table[n]
            if not isinstance(c, OpenCVConversion):
                print(f"| {name} | {model} | {n} | failed: {c} | | | | | |")
                continue
            dest = ", ".join(x for x, ch in (("opencv.yaml", chosen_cv), ("ros.yaml", chosen_ros)) if ch is c)
            print(f"| {name} | {model} | {c.label} | {c.region} | {c.board_rms_px:.3f} / {c.board_max_px:.3f} | "
                  f"{c.rms_px:.3g} / {c.max_px:.3g} | {100 * c.faithful_fraction:.1f} % | {c.unsolved} | "
                  f"{dest or '-'} |")
            name = model = ""
    print()
    for fmt, rows in faithful.items():
        print(f"{fmt}: faithful on {sum(ok for _, ok in rows)} of {len(rows)}"
              + (f" (not: {', '.join(n for n, ok in rows if not ok)})" if not all(ok for _, ok in rows) else ""))


if __name__ == "__main__":
    main()
