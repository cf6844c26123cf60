"""Speed (and accuracy) of image undistortion: lenscal.remap against OpenCV.

For each camera (the paper's soft and hard truth, a hard calibration by hmldc, an OpenCV-model
camera), 640x480:

1. map construction, ``undistort_maps`` (ms, min and median of ``--repeats``), for
   ``new_camera`` = "keep", alpha 0 and alpha 1; the exact per-pixel solve once, for scale; the
   largest difference between the fast maps and the exact solve (px);
2. ``undistort_image`` with prepared maps vs ``cv2.remap`` alone on the same maps (ms, ratio), for
   a grey uint8, a colour uint8 and a grey float32 image;
3. ``cv2.initUndistortRectifyMap`` on the exported OpenCV model (``export.convert_to_opencv``):
   its time vs ours (ratio), and how far its map is from ours on valid pixels (px; bounded by the
   conversion error, which is printed too).

Timings on a shared machine are noisy: the minimum is the figure to compare; the load average is
printed. Run: ``python benchmarks/bench_remap.py [--repeats 20]``.
"""
from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from lenscal.calibration import Calibration
from lenscal.models import OpenCVModel
from lenscal.export import convert_to_opencv
from lenscal.methods import hmldc
from lenscal.remap import undistort_image, undistort_maps
from lenscal.evaluation.synthetic import simulate, truth_model

W, H = 640, 480
K750 = np.array([[750.0, 0, 320], [0, 750.0, 240], [0, 0, 1]])


def _times(f, repeats):
    f()  # warm up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    ts = np.array(ts) * 1e3
    return float(ts.min()), float(np.median(ts))


def _cameras():
    sim = simulate("hard", 0.1, rng=0)
    return {
        "soft truth": Calibration(distortion=truth_model("soft"), image_size=(W, H), camera_matrix=K750),
        "hard truth": Calibration(distortion=truth_model("hard"), image_size=(W, H), camera_matrix=K750),
        "hard hmldc": hmldc(sim.train),
        "opencv k1..k3": Calibration(distortion=OpenCVModel([-0.3, 0.1, 0.001, -0.001, -0.02], centre=(320, 240),
                                                            scale=(750, 750)), image_size=(W, H),
                                     camera_matrix=K750),
    }


def _exact_error(calib, maps):
    A = np.asarray(calib.K) @ np.linalg.inv(maps.camera_matrix)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    o = np.column_stack([u.ravel(), v.ravel()])
    q = calib.distort(o @ A[:2, :2].T + A[:2, 2]).reshape(H, W, 2)
    ok = np.isfinite(q).all(-1) & maps.solved
    return float(np.hypot(maps.map_x - q[..., 0], maps.map_y - q[..., 1])[ok].max())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args(argv)
    r = a.repeats
    print(f"# {W}x{H}, {r} repeats, load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs, "
          f"OpenCV {cv2.__version__}")
    cams = _cameras()

    print("\n## 1. map construction (ms: min / median) and accuracy vs the exact solve")
    print(f"{'camera':15s} {'keep':>15s} {'alpha=0':>15s} {'alpha=1':>15s} {'exact (1 run)':>14s} "
          f"{'max |fast-exact| px':>20s}")
    for name, c in cams.items():
        cols = []
        for nc in (None, 0.0, 1.0):
            mn, md = _times(lambda: undistort_maps(c, new_camera=nc), r)
            cols.append(f"{mn:6.1f} / {md:6.1f}")
        t = time.perf_counter()
        undistort_maps(c, exact=True)
        t_exact = (time.perf_counter() - t) * 1e3
        err = max(_exact_error(c, undistort_maps(c, new_camera=nc)) for nc in (None, 0.0, 1.0))
        print(f"{name:15s} {cols[0]:>15s} {cols[1]:>15s} {cols[2]:>15s} {t_exact:12.0f}   {err:18.2e}")

    print("\n## 2. undistort_image with prepared maps vs cv2.remap alone (ms: min; ratio)")
    c = cams["hard truth"]
    maps = undistort_maps(c)
    rng = np.random.default_rng(0)
    images = {"grey uint8": (rng.random((H, W)) * 255).astype(np.uint8),
              "colour uint8": (rng.random((H, W, 3)) * 255).astype(np.uint8),
              "grey float32": rng.random((H, W)).astype(np.float32)}
    print(f"{'image':15s} {'undistort_image':>16s} {'cv2.remap':>10s} {'ratio':>6s}")
    for name, img in images.items():
        ours, _ = _times(lambda: undistort_image(img, maps), r)
        raw, _ = _times(lambda: cv2.remap(img, maps.map_x, maps.map_y, cv2.INTER_LINEAR), r)
        print(f"{name:15s} {ours:16.2f} {raw:10.2f} {ours / raw:6.2f}")

    print("\n## 3. map construction vs cv2.initUndistortRectifyMap on the exported OpenCV model")
    print(f"{'camera':15s} {'ours ms':>8s} {'cv2 32F ms':>10s} {'ratio':>6s} {'cv2 16SC2 ms':>12s} "
          f"{'max |ours-cv2| px':>18s} {'conversion max px':>18s}")
    for name, c in cams.items():
        conv = convert_to_opencv(c)
        K, d = conv.camera_matrix, conv.coefficients
        ours, _ = _times(lambda: undistort_maps(c), r)
        cv32, _ = _times(lambda: cv2.initUndistortRectifyMap(K, d, None, K, (W, H), cv2.CV_32FC1), r)
        cv16, _ = _times(lambda: cv2.initUndistortRectifyMap(K, d, None, K, (W, H), cv2.CV_16SC2), r)
        m = undistort_maps(c)
        mx, my = cv2.initUndistortRectifyMap(K, d, None, K, (W, H), cv2.CV_32FC1)
        diff = float(np.hypot(mx - m.map_x, my - m.map_y)[m.valid].max())
        print(f"{name:15s} {ours:8.1f} {cv32:10.1f} {ours / cv32:6.1f} {cv16:12.1f} {diff:18.3g} "
              f"{conv.max_px:18.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
