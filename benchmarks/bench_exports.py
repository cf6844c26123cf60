"""How faithfully the OpenCV / ROS exports carry lenscal's model, on the real corner files.

    python benchmarks/bench_exports.py [--data ../shared/data] [--only NAME ...]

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
file agrees with the model to <= 0.1 px RMS and <= 0.5 px max.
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
    a = ap.parse_args()
    print("| data set | model | OpenCV model | fitted over | hull RMS / max px | whole image RMS / max px | "
          "within 0.5 px (of the pixels with a ray) | pixels left out | written to |")
    print("|---|---|---|---|---|---|---|---|---|")
    for f in sorted(a.data.glob("*/corners.*.json")):
        name = f"{f.parent.name}[{f.name[8:-5]}]"
        if a.only and not any(o in name for o in a.only):
            continue
        calib = calibrate(load_observations(f, skip_empty=True), method="hmldc")
        chosen_cv, table = best_conversion(calib, "opencv")
        chosen_ros, _ = best_conversion(calib, "ros", conversions=table)
        model = calib.diagnostics.get("model_selection", {}).get("chosen", "?")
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


if __name__ == "__main__":
    main()
