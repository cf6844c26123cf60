"""Monte Carlo check of the predicted field uncertainty (``diagnostics["field_uncertainty"]``)
against the measured field error on the paper's simulation; ``--real DIR``: the split-half
cross-check on real corner files.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=src python3 benchmarks/bench_field_uncertainty.py [--seeds 20] [--loss cauchy]
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=src python3 benchmarks/bench_field_uncertainty.py --real ../shared/data

Simulation: per lens (hard, soft), noise sigma (0.5, 0.1) and seed, simulate(lens, sigma, rng=seed),
calibrate with hmldc (the default: model chosen by cross-validation; and the lens's own model
forced: hard radial 2 + tangential, soft radial 1 without tangential), and compare

- predicted: ``field_uncertainty["rms_px"]``, the RMS over the 33 x 25 whole-image grid of
  ``Calibration.field_std`` (gauge: the same grid);
- measured: the field error against the truth over the same grid after the best homography
  (``evaluation.field_error``);

and the same inside the training boards' hull (``board_rms_px`` vs ``field_errors(...)["train_region"]``).
The prediction is a root mean square (``E[measured^2] = predicted^2``), so the table gives the
mean prediction over the RMS of the measured values (``pooled``) and the per-seed ratio in the
mean-square sense, ``1 / sqrt(mean((measured / predicted)^2))``; the plain mean of per-seed
predicted / measured is biased upwards (``E[1/x] > 1/E[x]``: one seed's field error has few
degrees of freedom) and is shown for reference. It covers noise only: a model other than the
truth adds model error.

Real data (``--real``): for each ``DIR/*/corners.*.json``, the default calibration on all views
chooses the model; the views are split into two disjoint halves (alternate views, then random
splits), each half calibrated with that model forced, and the two fields compared after the best
homography between them (``field_error(A, B)``) over the whole image and inside the hull of all
corners. Prediction for that difference: the halves are independent, so its covariance is
``C_A + C_B`` and its RMS ``sqrt(rms_A^2 + rms_B^2)`` from each half's own ``field_std``. Each half
has about half the data, so ``rms_A ~ rms_B ~ sqrt(2) rms_full`` and the difference's RMS is about
``sqrt(2) * sqrt(2) rms_full = 2 rms_full`` (not ``sqrt(2) rms_full``). A ratio well below 1
(measured above predicted) is error the noise model does not cover: model error that differs
between the halves, correlated corner errors, a board that is not flat. Control rows first: the
same procedure on simulated data (hard and soft lens, sigma 0.5), where the noise model holds.
The whole-image numbers of a circular fisheye include pixels outside the image circle, where
the model only extrapolates; the hull columns are the meaningful ones there. Last column: the
mean correlation of neighbouring corners' residuals (:func:`neighbour_correlation`), ~0 when the
noise is independent as the prediction assumes.
"""
import argparse
import time
from pathlib import Path

import numpy as np

from lenscal.estimation.pinhole import project
from lenscal.evaluation import field_error, field_errors, image_grid, training_region
from lenscal.evaluation.field import inside_polygon
from lenscal.methods import calibrate
from lenscal.evaluation.synthetic import simulate
from lenscal.observations import Observations, load_observations
from lenscal.uncertainty import GRID, REGION_GRID

SIZE = (640, 480)
TRUE_MODEL = {"hard": {"radial": 2}, "soft": {"radial": 1, "tangential": False}}  # the lenses' own configurations
FAMILY_KEYS = {"polynomial": ("radial", "tangential", "prism"), "rational": ("num", "den", "tangential", "prism"),
               "fisheye": ("radial", "tangential")}


def run(level, sigma, seeds, forced, loss):
    """Rows (predicted, measured, board predicted, board measured, true model chosen) over ``seeds``."""
    rows = []
    for seed in seeds:
        s = simulate(level, sigma, rng=seed)
        c = calibrate(s.train, method="hmldc", loss=loss, **(TRUE_MODEL[level] if forced else {}))
        fu = c.diagnostics["field_uncertainty"]
        fe = field_error(c.distortion, s.camera.distortion, SIZE)["rms"]
        region = field_errors(c, s, train=s.train)["train_region"]
        cfg = c.distortion.config
        true = c.distortion.name == "polynomial" and cfg.get("radial") == TRUE_MODEL[level].get("radial", 2) \
            and cfg.get("tangential") == TRUE_MODEL[level].get("tangential", True) and not cfg.get("prism")
        rows.append((fu["rms_px"], fe, fu["board_rms_px"], region["rms_px"] if region else np.nan, true,
                     fu["seconds"], c.diagnostics["seconds"]))
    return np.array(rows, float)


def simulation(a):
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    t0 = time.process_time()
    print(f"loss: {a.loss}")
    print("| lens | sigma px | model | seeds | own model exactly chosen | predicted RMS px (mean) | measured RMS px "
          "(RMS over seeds) | ratio, pooled | ratio, per seed (mean square) | mean of per-seed ratios (biased) | "
          "board: predicted | board: measured | board ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    cost = []
    for level in a.levels:
        for sigma in a.sigmas:
            for forced in (False, True):
                r = run(level, sigma, seeds, forced, a.loss)
                pred, meas = np.mean(r[:, 0]), np.sqrt(np.mean(r[:, 1] ** 2))
                per_seed = 1 / np.sqrt(np.mean((r[:, 1] / r[:, 0]) ** 2))
                bp, bm = np.mean(r[:, 2]), np.sqrt(np.nanmean(r[:, 3] ** 2))
                cost.append(r[:, 5] / r[:, 6])
                name = "own (forced)" if forced else "default (chosen)"
                print(f"| {level} | {sigma} | {name} | {a.first_seed}-{seeds[-1]} | {int(r[:, 4].sum())}/{len(r)} | "
                      f"{pred:.4f} | {meas:.4f} | {pred / meas:.2f} | {per_seed:.2f} | {np.mean(r[:, 0] / r[:, 1]):.2f} | "
                      f"{bp:.4f} | {bm:.4f} | {bp / bm:.2f} |", flush=True)
    cost = np.concatenate(cost)
    print()
    print(f"field uncertainty: {np.median(cost):.1%} of the calibration time (median; max {np.max(cost):.1%}); "
          f"CPU {time.process_time() - t0:.0f} s in all")


def forced_options(calib):
    """The options forcing the model ``calib`` chose (family and configuration)."""
    m = calib.distortion
    if m.name == "spline":  # the residual field forced on its base, the base's configuration forced
        base = m.config["base"]
        return dict(model=base, residual="spline", residual_cells=tuple(m.config["cells"]),
                    **{k: v for k, v in m.config["base_config"].items() if k in FAMILY_KEYS[base]})
    return dict(model=m.name, **{k: m.config[k] for k in FAMILY_KEYS[m.name] if k in m.config})


def subset(obs, idx):
    return Observations(obs.image_size, obs.board, [obs.views[i] for i in idx])


def split_half(obs, full, opts, idx_a, idx_b, pts):
    """(predicted RMS, measured RMS) of the difference of the two halves' fields, whole image and
    inside the hull (``pts``)."""
    a = calibrate(subset(obs, idx_a), **opts)
    b = calibrate(subset(obs, idx_b), **opts)
    grid = image_grid(obs.image_size, *GRID)
    v = a.field_std(grid) ** 2 + b.field_std(grid) ** 2
    fe = field_error(a.distortion, b.distortion, obs.image_size)
    ok = np.isfinite(v) & np.all(np.isfinite(fe["residual"]), 1)  # the pixels both halves undistort
    pred = np.sqrt(np.mean(v[ok]))
    meas = np.sqrt(np.mean(np.sum(fe["residual"][ok] ** 2, 1)))
    pred_b = np.sqrt(np.mean(a.field_std(pts, gauge=pts) ** 2 + b.field_std(pts, gauge=pts) ** 2))
    meas_b = field_error(a.distortion, b.distortion, obs.image_size, points=pts)["rms"]
    return pred, meas, pred_b, meas_b


def neighbour_correlation(calib, obs):
    """Mean correlation of the residuals (observed minus re-projected, u and v apart) of
    neighbouring corners along the board's rows: 0 for independent noise (the model the
    prediction assumes); a systematic error per view (model error, a board that is not flat)
    makes it positive, and the prediction then too small."""
    p3, R, C = obs.board.object_points(), obs.board.rows, obs.board.cols
    out = []
    for v in obs.views:
        pose = calib.poses[v.name]
        d = (calib.distort(project(p3, calib.camera_matrix, np.array(pose["rvec"]), np.array(pose["tvec"])))
             - v.corners).reshape(R, C, 2)
        a, b = d[:, :-1].reshape(-1, 2), d[:, 1:].reshape(-1, 2)
        ok = np.all(np.isfinite(a), 1) & np.all(np.isfinite(b), 1)
        if ok.sum() > 3:
            out += [np.corrcoef(a[ok, k], b[ok, k])[0, 1] for k in range(2)]
    return float(np.nanmean(out)) if out else float("nan")


def real(data: Path, splits: int, sim_seeds: int):
    """The ``--real`` table, after ``sim_seeds`` control rows of each simulated lens (the same
    procedure where the noise model holds: the ratio should be near 1)."""
    print(f"splits per data set: alternate views + {splits - 1} random; predicted = sqrt(rms_A^2 + rms_B^2) "
          "(each half's own field_std), measured = RMS over the splits of the halves' field difference after "
          "the best homography")
    print("| data set | views | model (all views) | full fit: predicted RMS px | difference: predicted RMS px | "
          "difference: measured RMS px | ratio | inside hull: predicted | inside hull: measured | hull ratio | "
          "neighbour residual correlation |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    sets = [(f"control: simulate('{lv}', 0.5, rng={k})", lambda lv=lv, k=k: simulate(lv, 0.5, rng=k).train)
            for lv in ("hard", "soft") for k in range(sim_seeds)]
    sets += [(f"{f.parent.name}[{f.name[8:-5]}]", lambda f=f: load_observations(f, skip_empty=True))
             for f in sorted(data.glob("*/corners.*.json"))]
    for name, load in sets:
        obs = load()
        try:
            full = calibrate(obs)
            opts = forced_options(full)
            fu = full.diagnostics["field_uncertainty"]
            region = image_grid(obs.image_size, *REGION_GRID)
            pts = region[inside_polygon(region, training_region(obs))]
            V = len(obs)
            rng = np.random.default_rng(0)
            orders = [np.arange(V)] + [rng.permutation(V) for _ in range(splits - 1)]
            rows = []
            for o in orders:
                idx_a, idx_b = (np.sort(o[0::2]), np.sort(o[1::2])) if o is orders[0] else \
                    (np.sort(o[:V // 2]), np.sort(o[V // 2:]))
                rows.append(split_half(obs, full, opts, idx_a, idx_b, pts))
        except Exception as e:  # a half too small to calibrate, a model the halves cannot fit
            print(f"| {name} | {len(obs)} | - | - | - | - | - | - | - | - | {type(e).__name__}: {e} |", flush=True)
            continue
        r = np.array(rows)
        p, m = np.mean(r[:, 0]), np.sqrt(np.mean(r[:, 1] ** 2))
        pb, mb = np.mean(r[:, 2]), np.sqrt(np.mean(r[:, 3] ** 2))
        label = full.diagnostics.get("model_selection", {}).get("chosen", full.distortion.name)
        print(f"| {name} | {V} | {label} | {fu['rms_px']:.4f} | {p:.4f} | {m:.4f} | {p / m:.2f} | {pb:.4f} | "
              f"{mb:.4f} | {pb / mb:.2f} | {neighbour_correlation(full, obs):.2f} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--levels", nargs="+", default=["hard", "soft"])
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.5, 0.1])
    ap.add_argument("--loss", default="linear", choices=["linear", "huber", "cauchy"])
    ap.add_argument("--real", type=Path, metavar="DIR", help="the split-half cross-check on real corner files "
                    "(../shared/data) instead")
    ap.add_argument("--splits", type=int, default=5, help="with --real: splits per data set")
    ap.add_argument("--control-seeds", type=int, default=3, help="with --real: simulated control data sets per lens")
    a = ap.parse_args()
    if a.real:
        return real(a.real, a.splits, a.control_seeds)
    simulation(a)


if __name__ == "__main__":
    main()
