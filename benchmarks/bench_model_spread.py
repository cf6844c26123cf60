"""The model spread (``diagnostics["model_selection"]["spread"]``): how far apart the models the
data cannot tell from the chosen one put the same ray in the image, on simulated lenses against
the truth and on real corner files.

    OPENBLAS_NUM_THREADS=1 python3 benchmarks/bench_model_spread.py [--seeds 3] [--levels hard soft fisheye rational division]
        [--sigmas 0.1 0.5 1.0]
    OPENBLAS_NUM_THREADS=1 python3 benchmarks/bench_model_spread.py --real ../shared/data

Simulation: per lens, noise and seed, ``lenscal.calibrate(simulate(level, sigma, rng=seed).train)``
(the default: the model chosen from the data); per data set its chosen model, the tied members
fitted in full, the spread over the whole image (RMS / max, px of the captured image, 33 x 25
grid) and inside the boards' hull (RMS), whether it warned (RMS over the image above
``SPREAD_WARN_PX``), and against the truth, measured the same way
(``lenscal.methods.spread.ray_distances(truth, model, grid)``: a model's rays against the true
ones, px of the image, up to a homography): the chosen model's error and the farthest tied
member's; and the field uncertainty's RMS over the image (the noise part), in ideal px and in px of
the captured image (``captured_rms_px``), with whether its own warning fired (above
``EXTRAPOLATION_WARN_PX``). The spread is not an error estimate of the chosen model: it is how wrong the choice
could have been among models the data leave open; where it warns, the farthest member's true
error shows whether choosing it would indeed have been that wrong.

Real data (``--real DIR``): every ``DIR/*/corners.*.json`` (views without corners skipped), the
same columns without the truth, with the field uncertainty's RMS over the image beside (the
noise part, as above; ``bench_field_uncertainty.py`` checks it).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import lenscal
from lenscal.methods.spread import SPREAD_WARN_PX, ray_distances
from lenscal.models import model_from_dict
from lenscal.uncertainty import GRID, image_grid


def _rms_max(d):
    d = d[np.isfinite(d)] if d is not None else np.array([])
    return (float(np.sqrt(np.mean(d ** 2))), float(d.max())) if len(d) else (None, None)


def row(obs, truth=None):
    calib = lenscal.calibrate(obs)
    sel = calib.diagnostics["model_selection"]
    sp = sel.get("spread")
    out = {"chosen": sel["chosen"], "tied": 0 if sp is None else len(sp["members"]), "spread": sp,
           "warned": any("predicts held-out views as well" in w for w in calib.diagnostics.get("warnings", [])),
           "noise_warned": any("by the noise alone" in w for w in calib.diagnostics.get("warnings", [])),
           "field_uncertainty_rms": calib.diagnostics.get("field_uncertainty", {}).get("rms_px"),
           "field_uncertainty_captured_rms": calib.diagnostics.get("field_uncertainty", {}).get("captured_rms_px")}
    if truth is not None:
        grid = image_grid(obs.image_size, *GRID)
        out["chosen_error"] = _rms_max(ray_distances(truth, calib.distortion, grid))
        if sp is not None and sp["farthest"] is not None:
            far = next(m for m in sp["members"] if m["model"] == sp["farthest"])
            out["farthest_error"] = _rms_max(ray_distances(truth, model_from_dict(far["distortion"]), grid))
    return out


def _f(x, fmt=".3f"):
    return "-" if x is None else format(x, fmt)


def _fu(r):
    return (f"{_f(r['field_uncertainty_rms'])} / {_f(r['field_uncertainty_captured_rms'])}"
            + (" (yes)" if r["noise_warned"] else ""))


def simulation(levels, sigmas, seeds):
    print("| lens, σ px, seed | chosen | tied | spread RMS / max over the image | inside the hull RMS | warned | "
          "chosen's error vs truth RMS / max | farthest tied member's error vs truth RMS | "
          "field uncertainty RMS over the image: ideal px / captured px (warned) |")
    print("|---|---|---|---|---|---|---|---|---|")
    warned = wrong = 0
    for level in levels:
        for sigma in sigmas:
            for seed in range(seeds):
                sim = lenscal.simulate(level, sigma, rng=seed)
                r = row(sim.train, sim.camera.distortion)
                sp = {k: v for k, v in (r["spread"] or {}).items() if v is not None}
                ce, fe = r["chosen_error"], r.get("farthest_error", (None, None))
                if r["warned"]:
                    warned += 1
                    wrong += int(fe[0] is not None and fe[0] > SPREAD_WARN_PX)
                print(f"| {level} {sigma:g} {seed} | {r['chosen']} | {r['tied']} | {_f(sp.get('rms_px'))} / "
                      f"{_f(sp.get('max_px'))} | {_f(sp.get('board_rms_px'), '.4f')} | {'yes' if r['warned'] else ''} | "
                      f"{_f(ce[0])} / {_f(ce[1])} | {_f(fe[0])} | {_fu(r)} |")
                sys.stdout.flush()
    print(f"\nthe spread warned on {warned} data sets; on {wrong} of them the farthest tied member is more than "
          f"{SPREAD_WARN_PX:g} px RMS from the truth over the image")


def real(root):
    print("| data set | chosen | tied | farthest | spread RMS / max over the image | inside the hull RMS | "
          "pixels left out | warned | field uncertainty RMS over the image: ideal px / captured px (warned) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for f in sorted(Path(root).glob("*/corners.*.json")):
        r = row(lenscal.load_observations(f, skip_empty=True))
        sp = r["spread"] or {}
        sp = {k: v for k, v in sp.items() if v is not None}
        name = f"{f.parent.name}[{f.name.split('.')[1]}]"
        print(f"| {name} | {r['chosen']} | {r['tied']} | {sp.get('farthest', '-')} | {_f(sp.get('rms_px'))} / "
              f"{_f(sp.get('max_px'))} | {_f(sp.get('board_rms_px'), '.4f')} | {sp.get('failed', '-')} | "
              f"{'yes' if r['warned'] else ''} | {_fu(r)} |")
        sys.stdout.flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--levels", nargs="+", default=["hard", "soft", "fisheye", "rational", "division"])
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.1, 0.5, 1.0])
    ap.add_argument("--real", type=Path, metavar="DIR", help="real corner files: DIR/*/corners.*.json")
    a = ap.parse_args(argv)
    if a.real:
        return real(a.real)
    simulation(a.levels, a.sigmas, a.seeds)


if __name__ == "__main__":
    main()
