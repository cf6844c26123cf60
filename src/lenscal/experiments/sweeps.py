"""The paper's Figs. 5-8 regenerated: the noise and points sweeps on its simulation, their
summaries, tables, plots and files."""
from __future__ import annotations

import csv
import io
import json
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .._io import write_atomic
from ..errors import InputError
from ..report.figures import plot_sweep
from .runner import SweepResult, _meta, _run
from .trials import (DEFAULT_METHODS, DEFAULT_TIMEOUT, GRID_STEPS, GROUP_KEYS, NCE_MODES, SIM_COLUMNS, SUMMARY_METRICS,
                     VIEW_COUNTS, _check_count, parse_levels, parse_int_list, parse_sigmas, resolve_methods, trial_seed)

__all__ = ["noise_experiment", "points_experiment", "summarise", "sweep_markdown", "write_sweep", "load_sweep"]


_SIM_NOTES = {
    "nce_modes": "paper: estimated K+distortion, true 3-D points (the paper's simulated-data NCE); aligned: "
                 "estimated ideal image mapped onto the true one by the best homography, true K (residual "
                 "distortion vs digitisation noise); pnp: estimated K, poses by PnP (the real-data NCE)",
    "test_views": "noise-free (as in the paper); train views: Gaussian sigma growing linearly to 2 sigma at 70 deg",
    "e_d": "eq. 17, distorted px, each view's pose by PnP refined on the distorted reprojection error",
    "field": "residual distortion field vs the truth after the best homography, px (whole image / training hull)",
}


def noise_experiment(levels=("soft", "hard"), sigmas=None, *, trials=25, methods=DEFAULT_METHODS, seed=0,
                     options=None, workers=None, scheduler=None, timeout=DEFAULT_TIMEOUT, paired_sigma=False,
                     n_train=15, n_test=5, progress=True, checkpoint=None, resume=False, command=None) -> SweepResult:
    """Figs. 5-6: every method on ``trials`` simulations per (level, sigma).

    ``sigmas`` default: 0, 0.1, ..., 1 px. Each trial's seed is :func:`trial_seed` of (``seed``,
    "noise", level, trial, sigma) — independent data at every sigma; with ``paired_sigma`` sigma is
    left out, so a trial has the same poses and the same standard-normal noise pattern (scaled by
    sigma) at every sigma (common random numbers: smoother curves, correlated points).
    ``options`` = {method: {option: value}}. See the module docstring for the metrics.
    """
    levels = parse_levels(levels)
    sigmas = parse_sigmas("0:1:11") if sigmas is None else (parse_sigmas(sigmas) if isinstance(sigmas, str)
                                                            else parse_sigmas(",".join(str(float(s)) for s in sigmas)))
    trials = _check_count(trials, "--trials")
    n_train, n_test = _check_count(n_train, "--n-train", 3), _check_count(n_test, "--n-test", 1)
    meths = resolve_methods(methods, options)
    opts = {"levels": levels, "sigmas": sigmas, "trials": trials, "methods": [m for m, _ in meths],
            "method_options": {m: o for m, o in meths if o}, "seed": int(seed), "timeout": timeout,
            "paired_sigma": bool(paired_sigma), "n_train": n_train, "n_test": n_test}
    tasks = []
    for level in levels:
        for sigma in sigmas:
            for k in range(trials):
                s = trial_seed(seed, "noise", level, k, None if paired_sigma else sigma)
                tasks.append({"kind": "sim", "experiment": "noise", "level": level, "sigma": sigma, "trial": k,
                              "seed": s, "vary": None, "grid_step": None, "n_train": n_train, "n_test": n_test,
                              "methods": meths, "timeout": timeout})
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    rows, wall, reused, workers = _run(tasks, label="noise", workers=workers, scheduler=scheduler, progress=progress,
                                       checkpoint=checkpoint, resume=resume, options=opts)
    notes = dict(_SIM_NOTES,
                 seeding="trial_seed(seed, 'noise', level, trial" + ("" if paired_sigma else ", sigma") + ")")
    meta = _meta("noise", opts, wall=wall, started=started, workers=workers, scheduler=scheduler, rows=rows,
                 reused=reused, command=command, notes=notes)
    return SweepResult("noise", rows, meta, summarise(rows))


def points_experiment(levels=("soft", "hard"), *, sigma=0.1, vary="grid", steps=GRID_STEPS, views=VIEW_COUNTS,
                      trials=25, methods=DEFAULT_METHODS, seed=0, options=None, workers=None, scheduler=None,
                      timeout=DEFAULT_TIMEOUT, n_train=15, n_test=5, progress=True, checkpoint=None, resume=False,
                      command=None) -> SweepResult:
    """Figs. 7-8: NCE against the number of training points at ``sigma`` (0.1 px).

    ``vary="grid"``: all ``n_train`` views, each board subsampled to every ``step``-th row and
    column (``steps``, default 13, 9, 6, 4, 3, 2, 1 -> 12 ... 1120 corners per view);
    ``vary="views"``: the full board in the first ``views`` training views (3 ... 15). One
    simulation per (level, trial), seeded by :func:`trial_seed` (seed, "points", level, trial):
    the configurations of a trial are nested subsets of the same data. The 5 noise-free test views
    are always complete.
    """
    levels = parse_levels(levels)
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0):
        raise InputError(f"--sigma must be a non-negative number, got {sigma!r}")
    if vary not in ("grid", "views"):
        raise InputError(f"--vary must be 'grid' or 'views', got {vary!r}")
    trials = _check_count(trials, "--trials")
    n_train, n_test = _check_count(n_train, "--n-train", 3), _check_count(n_test, "--n-test", 1)
    meths = resolve_methods(methods, options)
    if vary == "grid":
        configs = sorted(set(parse_int_list(steps, "--steps")), reverse=True)
    else:
        configs = sorted(set(parse_int_list(views, "--views", minimum=3)))
        if max(configs) > n_train:
            raise InputError(f"--views asks for {max(configs)} training views; the simulation has --n-train {n_train}")
    opts = {"levels": levels, "sigma": float(sigma), "vary": vary, "configs": configs, "trials": trials,
            "methods": [m for m, _ in meths], "method_options": {m: o for m, o in meths if o}, "seed": int(seed),
            "timeout": timeout, "n_train": n_train, "n_test": n_test}
    tasks = []
    for level in levels:
        for c in configs:
            for k in range(trials):
                tasks.append({"kind": "sim", "experiment": "points", "level": level, "sigma": float(sigma),
                              "trial": k, "seed": trial_seed(seed, "points", level, k), "vary": vary,
                              "grid_step": c if vary == "grid" else 1, "n_views": c if vary == "views" else n_train,
                              "n_train": n_train, "n_test": n_test, "methods": meths, "timeout": timeout})
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    rows, wall, reused, workers = _run(tasks, label="points", workers=workers, scheduler=scheduler, progress=progress,
                                       checkpoint=checkpoint, resume=resume, options=opts)
    notes = dict(_SIM_NOTES, seeding="trial_seed(seed, 'points', level, trial): configurations are nested subsets "
                 "of one simulation", vary="grid: every step-th row/column of each training board (centred); "
                 "views: the first n training views; test views always full")
    meta = _meta("points", opts, wall=wall, started=started, workers=workers, scheduler=scheduler, rows=rows,
                 reused=reused, command=command, notes=notes)
    return SweepResult("points", rows, meta, summarise(rows))


def summarise(rows, metrics=SUMMARY_METRICS, keys=GROUP_KEYS) -> list[dict]:
    """Group ``rows`` by ``keys`` and give, per metric, the mean, median and std over the trials
    where it is finite, with the trial counts (``n_trials``, ``n_ok``, ``n_failed``)."""
    groups = {}
    for r in rows:
        groups.setdefault(tuple(r.get(k) for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        s = dict(zip(keys, key))
        s["n_trials"] = len(rs)
        s["n_ok"] = sum(r.get("status") == "ok" for r in rs)
        s["n_failed"] = sum(r.get("status") in ("failed", "timeout", "crashed") for r in rs)
        for m in metrics:
            v = np.array([r[m] for r in rs if isinstance(r.get(m), (int, float)) and math.isfinite(r[m])], float)
            s[f"{m}_mean"] = float(v.mean()) if v.size else None
            s[f"{m}_median"] = float(np.median(v)) if v.size else None
            s[f"{m}_std"] = float(v.std(ddof=1)) if v.size > 1 else None
        out.append(s)

    def sort_key(s):
        return tuple((0, "") if s.get(k) is None else (1, s[k]) for k in keys)
    out.sort(key=sort_key)
    return out


def _fmt_csv(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def _comment_lines(meta, title) -> list[str]:
    small = {k: meta.get(k) for k in ("experiment", "seed", "versions", "wall_seconds", "started", "finished",
                                        "workers", "scheduler", "command")}
    return [f"# {title}", "# meta: " + json.dumps(small, default=str),
            "# options: " + json.dumps(meta.get("options"), default=str)]


def _csv_text(rows, columns, meta, title) -> str:
    buf = io.StringIO()
    for line in _comment_lines(meta, title):
        buf.write(line + "\n")
    extra = sorted({k for r in rows for k in r} - set(columns))
    cols = list(columns) + extra
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_fmt_csv(r.get(c)) for c in cols])
    return buf.getvalue()


def _num(v, digits=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(v)
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1e4 or a < 1e-3:
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def _x_key(experiment):
    return ("sigma", "sigma (px)") if experiment == "noise" else ("n_train_points", "training points")


def _md_header(meta) -> list[str]:
    v = meta.get("versions", {})
    keys = ("experiment", "seed", "options", "versions", "wall_seconds", "command")
    return [f"<!-- {json.dumps({k: meta.get(k) for k in keys}, default=str)} -->",
            f"_lenscal {v.get('lenscal')} ({v.get('git', 'no git')}), numpy {v.get('numpy')}, "
            f"opencv {v.get('opencv')}; "
            f"seed {meta.get('seed')}; wall time {meta.get('wall_seconds', 0):.0f} s; "
            f"command: `{meta.get('command') or meta.get('experiment')}`_", ""]


def sweep_markdown(result: SweepResult, *, modes=NCE_MODES, stat="mean") -> str:
    """Markdown tables of the summary: per NCE mode, test (and train) NCE per method against x."""
    xk, xlabel = _x_key(result.experiment)
    methods = list(dict.fromkeys(s["method"] for s in result.summary))
    lines = _md_header(result.meta)
    lines.append(f"# lenscal experiment {result.experiment}: {stat} over trials")
    lines.append("")
    levels = list(dict.fromkeys(s["level"] for s in result.summary))
    metrics = [(f"nce_{m}_test", f"test NCE ({m})") for m in modes] + \
              [(f"nce_{m}_train", f"train NCE ({m})") for m in modes] + \
              [("field_rms_px", "field RMS, whole image (px)"), ("ed_test_px", "test e_d (px)"),
               ("seconds", "calibration wall time (s)")]
    for metric, title in metrics:
        lines.append(f"## {title}")
        lines.append("")
        head = ["level", xlabel] + methods
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "|".join(["---"] * len(head)) + "|")
        for level in levels:
            xs = sorted({s[xk] for s in result.summary if s["level"] == level and s[xk] is not None})
            for x in xs:
                cells = []
                for m in methods:
                    s = next((s for s in result.summary
                              if s["level"] == level and s[xk] == x and s["method"] == m), None)
                    if s is None:
                        cells.append("")
                        continue
                    c = _num(s.get(f"{metric}_{stat}"))
                    if s["n_ok"] < s["n_trials"]:
                        c += f" ({s['n_trials'] - s['n_ok']} fail)"
                    cells.append(c)
                lines.append(f"| {level} | {_num(x)} | " + " | ".join(cells) + " |")
        lines.append("")
    fails = result.meta.get("failures") or {}
    if fails:
        lines.append("## Failures (rows)")
        lines.append("")
        for k, n in sorted(fails.items()):
            lines.append(f"- {k}: {n}")
        lines.append("")
    return "\n".join(lines)


def write_sweep(result: SweepResult, folder) -> list[Path]:
    """Write the trial CSV, summary CSV/markdown, PNGs and the JSON sidecar into ``folder``."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--output '{folder}' exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    name = result.experiment
    files = []
    p = folder / f"{name}_trials.csv"
    write_atomic(p, _csv_text(result.rows, SIM_COLUMNS, result.meta,
                              f"lenscal experiment {name}: one row per trial x method x x-value x level"))
    files.append(p)
    p = folder / f"{name}_summary.csv"
    write_atomic(p, _csv_text(result.summary, (), result.meta,
                              f"lenscal experiment {name}: mean/median/std over trials (finite values)"))
    files.append(p)
    p = folder / f"{name}_summary.md"
    write_atomic(p, sweep_markdown(result))
    files.append(p)
    plotted = True
    for mode in NCE_MODES:
        for suffix, logy in (("", False), ("_log", True)):
            p = folder / f"{name}_nce_{mode}{suffix}.png"
            if plot_sweep(result, p, f"nce_{mode}", f"NCE (eq. 18, {mode})", *_x_key(result.experiment), logy=logy):
                files.append(p)
            else:
                plotted = False
    p = folder / f"{name}_field.png"
    if plot_sweep(result, p, "field_rms_px", "residual distortion field RMS (px)", *_x_key(result.experiment),
                  sides=None, logy=True):
        files.append(p)
    if not plotted:
        print("warning: matplotlib is not installed; no PNG plots written (pip install matplotlib)", file=sys.stderr)
    meta = dict(result.meta, files=[f.name for f in files])
    p = folder / f"{name}.meta.json"
    write_atomic(p, json.dumps(meta, indent=1, default=str) + "\n")
    files.append(p)
    return files


def _parse_cell(v):
    if v == "":
        return None
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return {"True": True, "False": False}.get(v, v)


def load_sweep(folder, experiment="noise") -> SweepResult:
    """Read back ``<experiment>_trials.csv`` and ``<experiment>.meta.json`` written by
    :func:`write_sweep` (e.g. to re-plot or re-summarise without re-running)."""
    folder = Path(folder)
    path, mpath = folder / f"{experiment}_trials.csv", folder / f"{experiment}.meta.json"
    if not path.exists() or not mpath.exists():
        raise InputError(f"'{folder}' holds no {experiment}_trials.csv and {experiment}.meta.json")
    with open(path, encoding="utf-8") as f:
        lines = [line for line in f if not line.startswith("#")]
    rows = [{k: _parse_cell(v) for k, v in r.items()} for r in csv.DictReader(lines)]
    meta = json.loads(mpath.read_text(encoding="utf-8"))
    meta.pop("files", None)
    return SweepResult(experiment, rows, meta, summarise(rows))
