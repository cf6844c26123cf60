"""The default's choice and field errors on many data sets, to compare two versions of the code.

Run (from the repo root; ``PYTHONPATH`` picks the lenscal to measure, e.g. a worktree's ``src``)::

    python benchmarks/bench_default_sweep.py --json new.json [--seeds 5] [--data ../shared/data]
    PYTHONPATH=/tmp/old/src python benchmarks/bench_default_sweep.py --json old.json
    python benchmarks/bench_default_sweep.py --compare old.json new.json

Data: ``lenscal.simulate`` (15 training views) for the paper's lenses ("hard", "soft"), the
simulator's wide lenses ("fisheye", "rational", "division") and the lenses no threshold was tuned
on (``bench_wide_lenses.UNSEEN``: "mustache", "tilted", "decentred", "equisolid", "telephoto"),
sigma 0.1 and 0.5 px, seeds ``0..seeds-1``; and every real corner file ``DATA/*/corners.*.json``
(loaded with ``skip_empty=True``; skipped when DATA is absent). Recorded per data set: the model
``lenscal.calibrate(obs)`` chooses, the seconds it takes, and (simulated) its field error against
the truth after the best homography (``lenscal.evaluation.field.field_error``, px RMS) over a
33 x 25 grid of the whole image and over the points of a 65 x 49 grid inside the training boards'
hull; (real) its undistortion of a 33 x 25 grid of the image. ``--compare`` prints every data set
whose choice, field errors (to 1e-6 relative) or undistortion (to 1e-6 px) differ, and the total
times.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import lenscal
from lenscal.evaluation.field import field_error, image_grid, inside_polygon, training_region

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_wide_lenses import simulate_lens  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LEVELS = ("hard", "soft", "fisheye", "rational", "division", "mustache", "tilted", "decentred", "equisolid",
          "telephoto")
SIGMAS = (0.1, 0.5)


def chosen(calib):
    return calib.diagnostics.get("model_selection", {}).get("chosen")


def timed_calibration(obs):
    """(``lenscal.calibrate(obs)`` or None, the record so far: its seconds, or the error)."""
    t0 = time.perf_counter()
    try:
        calib = lenscal.calibrate(obs)
    except lenscal.LenscalError as e:
        return None, {"error": str(e), "seconds": time.perf_counter() - t0}
    return calib, {"chosen": chosen(calib), "seconds": time.perf_counter() - t0}


def run_simulated(level, sigma, seed):
    sim = simulate_lens(level, sigma, seed)
    size, truth = sim.train.image_size, sim.camera.distortion
    g = image_grid(size, 65, 49)
    region = g[inside_polygon(g, training_region(sim.train))]
    calib, rec = timed_calibration(sim.train)
    if calib is not None:
        rec.update(image=field_error(calib.distortion, truth, size, points=image_grid(size))["rms"],
                   boards=field_error(calib.distortion, truth, size, points=region)["rms"])
    return rec


def run_real(path):
    obs = lenscal.load_observations(path, skip_empty=True)
    calib, rec = timed_calibration(obs)
    if calib is not None:
        u = calib.distortion.undistort(image_grid(obs.image_size))
        rec["undistorted"] = np.where(np.isfinite(u), u, None).tolist()
    return rec


def sweep(seeds, data):
    out = {}
    for level in LEVELS:
        for sigma in SIGMAS:
            for seed in range(seeds):
                key = f"{level} sigma {sigma} seed {seed}"
                out[key] = run_simulated(level, sigma, seed)
                print(key, {k: v for k, v in out[key].items()}, flush=True)
    for path in sorted(data.glob("*/corners.*.json")):
        key = f"{path.parent.name}[{path.name[8:-5]}]"
        out[key] = run_real(path)
        print(key, out[key].get("chosen"), out[key].get("error", ""), f"{out[key]['seconds']:.2f} s", flush=True)
    return out


def _grid(rec):
    u = rec.get("undistorted")
    return None if u is None else np.array(u, dtype=float)


def differences(a, b):
    """Lines naming every data set of both sweeps whose result differs."""
    lines = []
    for key in [k for k in a if k in b]:
        ra, rb = a[key], b[key]
        same = ra.get("chosen") == rb.get("chosen") and ra.get("error") == rb.get("error")
        for where in ("image", "boards"):
            if where in ra and where in rb and not np.isclose(ra[where], rb[where], rtol=1e-6, atol=1e-12):
                same = False
        ga, gb = _grid(ra), _grid(rb)
        if ga is not None and gb is not None:
            both = np.isfinite(ga) & np.isfinite(gb)
            if not np.array_equal(np.isfinite(ga), np.isfinite(gb)) or (both.any() and
                                                                        np.max(np.abs(ga[both] - gb[both])) > 1e-6):
                same = False
        if not same:
            show = ("chosen", "image", "boards", "error")
            before = {k: ra.get(k) for k in show if k in ra}
            after = {k: rb.get(k) for k in show if k in rb}
            lines.append(f"{key}: {before} -> {after}")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the sweep to this file")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"), help="compare two sweeps' files")
    a = ap.parse_args(argv)
    if a.compare:
        old, new = (json.loads(p.read_text()) for p in a.compare)
        lines = differences(old, new)
        print("\n".join(lines))
        common = [k for k in old if k in new]
        t_old, t_new = (sum(r[k]["seconds"] for k in common) for r in (old, new))
        print(f"differ: {len(lines)} of {len(common)} data sets; default's time {t_old:.1f} s -> {t_new:.1f} s")
        return
    print(f"lenscal from {Path(lenscal.__file__).parent}", flush=True)
    out = sweep(a.seeds, a.data)
    if a.json:
        a.json.write_text(json.dumps(out))


if __name__ == "__main__":
    main()
