"""Chessboard detection: boards found, corner accuracy against exact truth, speed; and real data.

1. Simulation: the 20 views of ``simulate("hard", 0, rng=0)`` (train + test; 28 x 40 corners,
   7.5 mm, 640 x 480, strong distortion, tilts 0-70 deg) rendered with exact truth
   (:func:`lenscal.evaluation.render.render_view`), clean and with blur 0.7 px + noise sigma 2 grey levels.
   Per condition: boards found by ours (:func:`lenscal.detect.detect_corners`, default) and by
   OpenCV alone (findChessboardCornersSB with NORMALIZE|EXHAUSTIVE|ACCURACY, then the classic
   detector + cornerSubPix; no refinement of ours), corner RMS error vs the truth (over the boards
   each found, and over the boards both found), and milliseconds per image (wall and CPU).
2. Square-size sweep: the same board and distortion, fronto-parallel and tilted 60 deg, moved
   away until detection fails; the smallest square (shortest board edge between neighbouring
   corners, px) still detected.
3. Real data (``../shared/data`` or ``--data``): per dataset, boards found vs OpenCV's
   ``corners.opencv.json``, distance to OpenCV's corners, corner order vs OpenCV's, and
   ``cv2.calibrateCamera`` (flags=0, as in the datasets' calibration.opencv.json) RMS with our
   corners vs OpenCV's on the same views.

Run: ``python benchmarks/bench_detect.py [--quick] [--no-sweep] [--no-real] [--data DIR] [--repeat N]``.
Timings are single-process, single-thread; ours are the best of ``--repeat`` runs (3) per image; on a
shared machine they vary (the CPU columns less). The held-out comparison of the calibrations from
our detections and OpenCV's on the real data is ``benchmarks/bench_real.py``.
"""
from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

from lenscal.board import Board
from lenscal.detect import detect_corners, read_image
from lenscal.evaluation.render import render_view
from lenscal.evaluation.synthetic import simulate, truth_model

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CONDITIONS = {"clean": {}, "blur 0.7 + noise 2": {"blur_px": 0.7, "noise_grey": 2.0}}
METHODS = {
    "ours": dict(),
    "OpenCV alone": dict(detectors=("sb", "classic"), refine=False),
}


def _timed(fn, repeat=1):
    """(result, wall ms, CPU ms): the best of ``repeat`` runs (the machine may be shared)."""
    wall = cpu = np.inf
    for _ in range(max(repeat, 1)):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, (time.perf_counter() - t0) * 1e3)
        cpu = min(cpu, (time.process_time() - c0) * 1e3)
    return out, wall, cpu


def _min_square(q, rows, cols):
    G = q.reshape(rows, cols, 2)
    return float(min(np.hypot(*np.diff(G, axis=0).reshape(-1, 2).T).min(),
                     np.hypot(*np.diff(G, axis=1).reshape(-1, 2).T).min()))


def _match_order(q, ref, rows, cols):
    """q re-ordered by the board symmetry closest to ref; returns (q, name of the symmetry)."""
    G = q.reshape(rows, cols, 2)
    cands = {"same": G, "180": G[::-1, ::-1], "mirror-x": G[:, ::-1], "mirror-y": G[::-1, :]}
    best = min(cands, key=lambda k: np.nanmean(np.hypot(*(cands[k].reshape(-1, 2) - ref).T)))
    return cands[best].reshape(-1, 2), best


def bench_simulation(supersample, quick, repeat=3):
    sim = simulate("hard", 0.0, rng=0)
    cam, board = sim.camera, sim.train.board
    views = sim.views[:6] if quick else sim.views
    print(f"## Simulation: simulate('hard', 0, rng=0), {len(views)} views, {board.cols}x{board.rows} corners, "
          f"{cam.image_size[0]}x{cam.image_size[1]}, rendered with supersample={supersample}\n")
    rows_out = []
    per_view = []
    for cname, opts in CONDITIONS.items():
        res = {m: [] for m in METHODS}
        for k, v in enumerate(views):
            img, q = render_view(board, cam.K, cam.distortion, v["rvec"], v["tvec"], cam.image_size,
                                 supersample=supersample, rng=1000 + k, **opts)
            for m, kw in METHODS.items():
                r, ms, cpu = _timed(lambda: detect_corners(img, board.cols, board.rows, **kw),
                                    repeat if m == "ours" else 1)
                err = np.hypot(*(r.corners - q).T) if r.found else None
                res[m].append((r.found, err, ms, cpu, r.method))
            per_view.append((cname, v["name"], v["tilt_deg"], _min_square(q, board.rows, board.cols),
                             res["ours"][-1], res["OpenCV alone"][-1]))
        both = [i for i in range(len(views)) if all(res[m][i][0] for m in METHODS)]
        for m in METHODS:
            found = [x for x in res[m] if x[0]]
            allerr = np.concatenate([x[1] for x in found]) if found else np.array([np.nan])
            common = np.concatenate([res[m][i][1] for i in both]) if both else np.array([np.nan])
            rows_out.append((cname, m, len(found), len(views), np.sqrt(np.mean(allerr ** 2)),
                             np.max(allerr), np.sqrt(np.mean(common ** 2)), len(both),
                             np.median([x[2] for x in res[m]]), np.mean([x[2] for x in res[m]]),
                             np.median([x[3] for x in res[m]]),
                             np.median([x[2] for x in found]) if found else np.nan,
                             np.max([x[2] for x in res[m]]), np.max([x[3] for x in res[m]])))
    print(f"Timings of ours: best of {repeat} runs per image (OpenCV alone: one run); CPU = process time, "
          "one thread.\n")
    print("| condition | detector | boards found | RMS err (px, boards it found) | max err (px) | "
          "RMS err (px, boards both found) | ms/img median | ms/img mean | ms/img max | CPU ms/img median "
          "| CPU ms/img max | ms/img median (found) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows_out:
        print(f"| {r[0]} | {r[1]} | {r[2]}/{r[3]} | {r[4]:.4f} | {r[5]:.3f} | {r[6]:.4f} ({r[7]} boards) | "
              f"{r[8]:.0f} | {r[9]:.0f} | {r[12]:.0f} | {r[10]:.0f} | {r[13]:.0f} | {r[11]:.0f} |")
    print("\nPer view (ours / OpenCV alone): found, RMS error px, ms (wall / CPU)\n")
    print("| condition | view | tilt deg | min square px | ours | OpenCV alone |")
    print("|---|---|---|---|---|---|")
    for cname, name, tilt, msq, o, c in per_view:
        def cell(x):
            return (f"yes {np.sqrt(np.mean(x[1] ** 2)):.4f} ({x[2]:.0f} / {x[3]:.0f} ms, {x[4]})" if x[0]
                    else f"no ({x[2]:.0f} / {x[3]:.0f} ms)")
        print(f"| {cname} | {name} | {tilt:.1f} | {msq:.2f} | {cell(o)} | {cell(c)} |")
    print()
    return rows_out


def bench_sweep(supersample):
    """Move the board away (fronto-parallel and tilted) until detection fails."""
    board = Board(rows=28, cols=40, spacing=7.5, unit="mm")
    dist = truth_model("hard")
    K = np.array([[750.0, 0, 320], [0, 750.0, 240], [0, 0, 1]])
    centre = board.object_points().mean(axis=0)
    print("## Smallest squares detected (board moved away; hard distortion; 640x480)\n")
    print("| pose | condition | smallest square found: ours (px) | OpenCV alone (px) | "
          "sweep: min square px: ours / OpenCV (Y + RMS error px = found, max error < 1 px) |")
    print("|---|---|---|---|---|")
    for pose, tilt in (("fronto-parallel", 0.0), ("tilted 60 deg", 60.0)):
        axis = np.array([np.cos(0.6), np.sin(0.6), 0.0])
        R = cv2.Rodrigues(axis * np.deg2rad(tilt))[0]
        rvec = cv2.Rodrigues(R)[0].ravel()
        for cname, opts in CONDITIONS.items():
            smallest = {m: np.inf for m in METHODS}
            cells = []
            for Z in (450, 550, 650, 750, 850, 950, 1100, 1250, 1400, 1600, 1800, 2100, 2400):
                t = np.array([0.0, 0.0, Z]) - R @ centre
                img, q = render_view(board, K, dist, rvec, t, (640, 480), supersample=supersample, rng=5, **opts)
                if not np.all(np.isfinite(q)) or q.min() < 2 or q[:, 0].max() > 637 or q[:, 1].max() > 477:
                    continue
                msq = _min_square(q, board.rows, board.cols)
                flags = []
                for m, kw in METHODS.items():
                    r = detect_corners(img, board.cols, board.rows, **kw)
                    err = np.hypot(*(r.corners - q).T)
                    ok = r.found and np.max(err) < 1.0
                    flags.append(f"Y {np.sqrt(np.mean(err ** 2)):.3f}" if ok else "n")
                    if ok:
                        smallest[m] = min(smallest[m], msq)
                cells.append(f"{msq:.2f}: {' / '.join(flags)}")
            print(f"| {pose} | {cname} | {smallest['ours']:.2f} | {smallest['OpenCV alone']:.2f} | {'; '.join(cells)} |")
    print()


def _calib_rms(views, rows, cols, size):
    obj = np.zeros((rows * cols, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    rms, *_ = cv2.calibrateCamera([obj] * len(views), [q.astype(np.float32).reshape(-1, 1, 2) for q in views],
                                  size, None, None, flags=0)
    return rms


def bench_real(data):
    sets = sorted(p for p in data.iterdir() if (p / "corners.opencv.json").exists())
    print(f"## Real data ({data})\n")
    print("| dataset | images | board | found: ours | found: OpenCV (json) | both | mean / median / p95 / max dist to OpenCV (px) "
          "| order vs OpenCV | calib RMS px: ours / OpenCV (same views) | ms/img median |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for ds in sets:
        ref = json.loads((ds / "corners.opencv.json").read_text())
        rows, cols = ref["board"]["rows"], ref["board"]["cols"]
        w, h = ref["image_size"]
        n_ours = n_ref = 0
        dists, orders, ours_views, ref_views, ms = [], {}, [], [], []
        for v in ref["views"]:
            refq = np.array([[np.nan, np.nan] if c is None else c for c in v["corners"]], float)
            has_ref = bool(np.isfinite(refq).all())
            n_ref += has_ref
            img = read_image(ds / v["name"], dtype="float")
            r, t, _ = _timed(lambda: detect_corners(img, cols, rows))
            ms.append(t)
            n_ours += r.found
            if r.found and has_ref:
                q, order = _match_order(r.corners, refq, rows, cols)
                orders[order] = orders.get(order, 0) + 1
                dists.append(np.hypot(*(q - refq).T))
                ours_views.append(r.corners)
                ref_views.append(refq)
        d = np.concatenate(dists) if dists else np.array([np.nan])
        rms_o = _calib_rms(ours_views, rows, cols, (w, h)) if len(ours_views) >= 3 else np.nan
        rms_r = _calib_rms(ref_views, rows, cols, (w, h)) if len(ref_views) >= 3 else np.nan
        order = ", ".join(f"{k} {n}" for k, n in sorted(orders.items()))
        print(f"| {ds.name} | {len(ref['views'])} | {cols}x{rows} | {n_ours} | {n_ref} | {len(dists)} | "
              f"{np.mean(d):.3f} / {np.median(d):.3f} / {np.percentile(d, 95):.3f} / {np.max(d):.2f} | {order} | "
              f"{rms_o:.4f} / {rms_r:.4f} | {np.median(ms):.0f} |")
    print()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 simulated views only")
    ap.add_argument("--supersample", type=int, default=4)
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--no-sim", action="store_true")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--repeat", type=int, default=3, help="timing of ours: best of this many runs per image")
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    cv2.setNumThreads(1)  # single-threaded, like one worker of detect_images
    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}\n")
    if not a.no_sim:
        bench_simulation(a.supersample, a.quick, a.repeat)
    if not a.no_sweep:
        bench_sweep(min(a.supersample, 3))
    if not a.no_real:
        if a.data.is_dir():
            bench_real(a.data)
        else:
            print(f"(real data skipped: {a.data} not found)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
