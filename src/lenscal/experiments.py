"""The paper's figures and tables (section 5), regenerated: ``lenscal experiment noise|points|table1``.

- :func:`noise_experiment` — Figs. 5-6: NCE against the corner noise sigma of the training views
  (test views noise-free, as in the paper), soft and hard distortion, mean over trials.
- :func:`points_experiment` — Figs. 7-8: NCE against the number of training points at sigma = 0.1.
  What varies (our choice; the paper does not say how it reduced the data):
  ``vary="grid"`` (default) keeps the 15 training views and subsamples every view's board to a
  regular sub-grid (every ``step``-th row and column, centred on the board, so it still spans the
  board): 3x4, 4x5, 5x7, 7x10, 10x14, 14x20 and 28x40 corners per view; ``vary="views"`` keeps the
  full 28x40 board and uses the first 3, 4, 5, 7, 10 or 15 training views. In both, every
  configuration of one trial is a subset of the same simulated data (one simulation per level and
  trial), and the test set is always the same 5 full, noise-free views.
- :func:`table1_experiment` — Table 1 on real data: for every data set (a folder with
  ``corners.*.json``), each method's parameters (centre, k1, k2, p1, p2 as the method reports
  them) and its training / testing error on a fixed, seeded 3:1 split of the views, plus k-fold
  cross-validation means.

Metrics of the simulations (per trial, method, level and x), all from :mod:`lenscal.evaluation.metrics`:
NCE (eq. 18 with Weng's z^2) on the training and on the test views in its three modes —
``paper`` (estimated K and distortion, true 3-D points: what the paper prints for simulated data),
``aligned`` (the estimated ideal image mapped onto the true one by the best homography first: the
residual distortion vs digitisation noise) and ``pnp`` (estimated K, poses by PnP: what can be
computed on real data); e_d (eq. 17, px) on both sets; the residual distortion field against the
truth (RMS over the whole image and over the training boards' hull, px); the estimated
parameters and their errors; wall and CPU seconds of the calibration; the failure, if any.

Running: trials are independent tasks. They run in parallel in worker processes (``workers``,
default all cores; each worker limits BLAS/OpenMP/OpenCV to one thread, which also avoids the
oversubscription that slows the LM solvers several-fold on a busy machine), in-process with
``workers=0``, or on a Dask cluster with ``scheduler="tcp://host:8786"`` (needs ``distributed``).
Every trial is seeded from (seed, experiment, level, trial and, for the noise sweep, sigma) by
:func:`trial_seed` (a NumPy SeedSequence, never Python's salted ``hash``), so results do not
depend on scheduling; the seed of each row is in the CSV and reproduces that trial with
``lenscal simulate --seed``. A trial whose method raises (EstimationError, a timeout, anything) is
recorded as a failed row; the sweep goes on. Completed trials are appended to
``<name>.partial.jsonl`` in the output folder as they finish, so an interrupted sweep can be
continued with ``resume=True`` (``--resume``).

Output files (:func:`write_sweep`, :func:`write_table1`): ``<name>_trials.csv`` (one row per
trial x method x x-value x level), ``<name>_summary.csv`` (mean / median / std over trials),
``<name>_summary.md``, ``<name>_nce_<mode>.png`` (the paper's axes: one panel per level, test
solid, train dashed, one colour per method; linear y, and ``_log.png`` with a log y),
``<name>_field.png`` and the JSON sidecar
``<name>.meta.json``. Every CSV starts with ``#`` comment lines holding the same metadata
(seed, versions, options, wall time; read with ``pandas.read_csv(path, comment="#")``); the PNGs
carry it as PNG text, the markdown in its first lines.

Plotting imports matplotlib lazily (optional extra ``plots``; a ``Figure`` on its own Agg canvas,
pyplot and the global backend untouched, as in :mod:`lenscal.report`); without it the PNGs are
skipped with a warning.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import signal
import sys
import threading
import time
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ._io import write_atomic
from .errors import InputError

__all__ = ["DEFAULT_METHODS", "NCE_MODES", "SweepResult", "Table1Result", "noise_experiment",
           "points_experiment", "table1_experiment", "load_sweep", "find_datasets", "run_task", "trial_seed",
           "summarise", "write_sweep",
           "write_table1", "parse_sigmas", "parse_int_list", "resolve_methods", "register_cli",
           "GRID_STEPS", "VIEW_COUNTS", "FORMAT_META"]

FORMAT_META = "lenscal.experiment/1"
DEFAULT_METHODS = ("mldc", "hmldc", "fccm", "nmldc")
NCE_MODES = ("paper", "aligned", "pnp")
LEVEL_CHOICES = ("soft", "hard")
GRID_STEPS = (13, 9, 6, 4, 3, 2, 1)      # 3x4 ... 28x40 corners per view on the paper's board
VIEW_COUNTS = (3, 4, 5, 7, 10, 15)
DEFAULT_TIMEOUT = 900.0                  # seconds per method call

# columns of the trial CSV (simulations), in order
SIM_COLUMNS = (
    "experiment", "level", "sigma", "trial", "seed", "vary", "grid_step", "n_train_views", "n_test_views",
    "points_per_view", "n_train_points", "method", "status", "error_type", "error",
    "nce_paper_train", "nce_paper_test", "nce_aligned_train", "nce_aligned_test", "nce_pnp_train", "nce_pnp_test",
    "ed_train_px", "ed_test_px", "field_rms_px", "field_max_px", "field_train_rms_px",
    "model", "centre_u", "centre_v", "k1", "k2", "p1", "p2", "scale_px", "fx", "fy", "cx", "cy",
    "centre_err_px", "k1_err", "k2_err", "p1_err", "p2_err", "fx_err", "fy_err", "converged",
    "seconds", "cpu_seconds", "eval_seconds", "metric_errors")
SUMMARY_METRICS = ("nce_paper_train", "nce_paper_test", "nce_aligned_train", "nce_aligned_test",
                   "nce_pnp_train", "nce_pnp_test", "ed_train_px", "ed_test_px", "field_rms_px",
                   "field_train_rms_px", "centre_err_px", "seconds", "cpu_seconds")
GROUP_KEYS = ("level", "sigma", "vary", "grid_step", "n_train_views", "points_per_view", "n_train_points", "method")
TABLE1_COLUMNS = (
    "dataset", "corners_file", "n_views", "n_train", "n_test", "test_views", "method", "status", "error_type",
    "error", "model", "closed_form", "centre_u", "centre_v", "k1", "k2", "p1", "p2", "scale_px", "fx", "fy",
    "cx", "cy", "nce_train", "nce_test", "ed_train_px", "ed_test_px", "straightness_train_px",
    "straightness_test_px", "seconds", "kfold", "kfold_nce_train", "kfold_nce_test", "kfold_ed_train_px",
    "kfold_ed_test_px", "kfold_error")


# =========================================================================== small parsers
def parse_sigmas(text) -> list[float]:
    """``"START:STOP:COUNT"`` (inclusive, evenly spaced: ``0:1:11`` = 0, 0.1, ..., 1) or a comma
    list ``"0,0.1,0.5"`` -> sorted unique non-negative floats."""
    s = str(text).strip()
    try:
        if ":" in s:
            parts = s.split(":")
            if len(parts) != 3:
                raise ValueError
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if n < 1 or (n == 1 and a != b):
                raise ValueError
            vals = np.linspace(a, b, n)
        else:
            vals = [float(p) for p in s.split(",") if p.strip()]
    except ValueError:
        raise InputError(f"--sigmas must be START:STOP:COUNT (e.g. 0:1:11) or a comma list of numbers, "
                         f"got {text!r}") from None
    vals = sorted({round(float(v), 10) for v in vals})
    if not vals or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise InputError(f"--sigmas must be non-negative numbers, got {text!r}")
    return vals


def parse_int_list(text, name, *, minimum=1) -> list[int]:
    """A comma list of integers >= ``minimum`` (argument ``name`` in the error)."""
    if isinstance(text, (list, tuple)):
        parts = list(text)
    else:
        parts = [p for p in str(text).split(",") if p.strip()]
    try:
        vals = [int(p) for p in parts]
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a comma list of integers, got {text!r}") from None
    if not vals or any(v < minimum for v in vals):
        raise InputError(f"{name} must hold integers >= {minimum}, got {text!r}")
    return vals


def _method_table() -> dict:
    from .methods import METHODS
    table = dict(METHODS)
    try:
        from .methods.fccm import BASELINES
    except ImportError:  # pragma: no cover - baselines are part of the package
        BASELINES = {}
    for k, f in BASELINES.items():
        table.setdefault(k, f)
    return table


def resolve_methods(names, options=None) -> list[tuple[str, dict]]:
    """Validate method names (``lenscal.methods.METHODS`` and the baselines) and their options
    (``options`` = {method: {option: value}}) -> [(name, options)]; unknown ones -> InputError."""
    import inspect
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(names)
    if not names:
        raise InputError("--methods is empty")
    if len(set(names)) != len(names):
        raise InputError(f"--methods names a method twice: {','.join(names)}")
    table = _method_table()
    options = dict(options or {})
    for m in options:
        if m not in names:
            raise InputError(f"options given for method {m!r}, which is not in --methods ({','.join(names)})")
    out = []
    for n in names:
        if n not in table:
            raise InputError(f"unknown method {n!r}; known: {', '.join(table)}")
        opts = dict(options.get(n, {}))
        params = inspect.signature(table[n]).parameters
        allowed = [p for p in params if p != "obs"]
        bad = sorted(set(opts) - set(allowed))
        if bad:
            raise InputError(f"unknown option(s) {', '.join(bad)} for method {n!r}; known: {', '.join(allowed)}")
        out.append((n, opts))
    return out


def _parse_sets(items) -> dict:
    """``METHOD:KEY=VALUE`` strings -> {method: {key: value}} (values parsed as JSON scalars)."""
    out = {}
    for item in items or []:
        head, eq, value = str(item).partition("=")
        method, colon, key = head.partition(":")
        if not (eq and colon and method.strip() and key.strip()):
            raise InputError(f"--set takes METHOD:KEY=VALUE (e.g. fccm:variant=k3), got {item!r}")
        try:
            v = json.loads(value)
        except json.JSONDecodeError:
            v = value
        out.setdefault(method.strip(), {})[key.strip().replace("-", "_")] = v
    return out


def _levels(level) -> list[str]:
    if level in (None, "both"):
        return list(LEVEL_CHOICES)
    levels = [level] if isinstance(level, str) else list(level)
    for lv in levels:
        if lv not in ("soft", "hard", "none"):
            raise InputError(f"--level must be soft, hard or both, got {lv!r}")
    return levels


def _check_count(v, name, minimum=1):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


# =========================================================================== seeding
_LEVEL_CODE = {"none": 0, "soft": 1, "hard": 2}


def trial_seed(seed: int, experiment: str, level: str, trial: int, sigma: float | None = None) -> int:
    """The simulation seed of one trial: a 32-bit integer derived by ``numpy.random.SeedSequence``
    from (``seed``, the experiment's name, ``level``, ``trial``, and ``sigma`` when given), so the
    same request gives the same data wherever and in whatever order it runs."""
    key = [int(seed) & 0xFFFFFFFF, zlib.crc32(experiment.encode()), _LEVEL_CODE.get(level, zlib.crc32(level.encode())),
           int(trial)]
    if sigma is not None:
        key.append(int(round(float(sigma) * 1e9)))
    return int(np.random.SeedSequence(key).generate_state(1, dtype=np.uint32)[0])


# =========================================================================== one trial
class TrialTimeout(Exception):
    """A method call exceeded the per-trial time limit."""


@contextmanager
def _time_limit(seconds):
    """SIGALRM-based limit; only in the main thread of a process with SIGALRM (worker processes,
    in-process runs); a no-op elsewhere (Dask worker threads)."""
    if not seconds or not hasattr(signal, "SIGALRM") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise TrialTimeout(f"no result within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, float(seconds))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _finite(v):
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return f if math.isfinite(f) else None


def _short(e) -> str:
    s = str(e).strip().replace("\n", " ")
    return s[:300]


def _subsample_grid(obs, truth, step):
    """Every ``step``-th row and column of the board, centred: the sub-grid observations and the
    truth re-expressed for the sub-board (its origin moves; the poses follow)."""
    import cv2
    from .board import Board
    from .observations import Observations, View
    B = obs.board
    nr, nc = (B.rows - 1) // step + 1, (B.cols - 1) // step + 1
    if nr < 2 or nc < 2:
        raise InputError(f"grid step {step} leaves fewer than 2 rows or columns of the {B.rows}x{B.cols} board")
    r0, c0 = ((B.rows - 1) - (nr - 1) * step) // 2, ((B.cols - 1) - (nc - 1) * step) // 2
    rows, cols = r0 + step * np.arange(nr), c0 + step * np.arange(nc)
    idx = (rows[:, None] * B.cols + cols[None, :]).ravel()
    sub = Board(rows=nr, cols=nc, spacing=B.spacing * step, unit=B.unit)
    o = np.array([B.x_values[c0], B.y_values[r0], 0.0])
    sub_obs = Observations(obs.image_size, sub, [View(v.name, v.corners[idx]) for v in obs.views])
    poses = {}
    for name, (rv, tv) in truth["poses"].items():
        R = cv2.Rodrigues(np.asarray(rv, float).reshape(3, 1))[0]
        poses[name] = (np.asarray(rv, float), np.asarray(tv, float) + R @ o)
    return sub_obs, dict(truth, board=sub, poses=poses)


def _params_row(calib, truth_model=None, truth_K=None) -> dict:
    d = calib.distortion
    row = {"model": d.name}
    p = d.params()
    row.update({"centre_u": float(d.centre[0]), "centre_v": float(d.centre[1])})
    for k in ("k1", "k2", "p1", "p2"):
        row[k] = p.get(k)
    sc = np.ravel(d.scale)
    row["scale_px"] = float(sc[0]) if sc.size == 1 or sc[0] == sc[-1] else float(np.sqrt(sc[0] * sc[-1]))
    K = calib.camera_matrix
    if K is not None:
        K = np.asarray(K, float)
        row.update({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]})
    if truth_model is not None:
        from .evaluation import parameter_errors
        pe = parameter_errors(calib, truth_model, truth_K=truth_K)
        row["centre_err_px"] = pe["centre_error_norm_px"]
        for k in ("k1", "k2", "p1", "p2"):
            row[f"{k}_err"] = pe["params"][k]["error"] if k in pe.get("params", {}) else None
        if "camera_matrix" in pe:
            row["fx_err"], row["fy_err"] = pe["camera_matrix"]["fx"], pe["camera_matrix"]["fy"]
    fit = calib.diagnostics.get("distortion_fit") if isinstance(calib.diagnostics, dict) else None
    if isinstance(fit, dict) and "success" in fit:
        row["converged"] = bool(fit["success"])
    return row


def _sim_metrics(calib, train, train_truth, test, test_truth) -> tuple[dict, list]:
    from .evaluation import check_compatible, field_errors, nce, test_error, view_geometry as _view_geometry
    m, errs = {}, []

    def geometry(cal, obs):
        """The per-view geometry (undistorted corners, PnP and refined poses) of one side, computed
        once and shared by the NCE modes and e_d (the same numbers as computing it in each); a
        failure is re-raised by each metric that needs it."""
        key = id(obs)
        if key not in cache:
            try:
                check_compatible(cal, obs)
                cache[key] = (_view_geometry(cal, obs, refine=True), None)
            except Exception as e:  # noqa: BLE001 - re-raised by the metrics below
                cache[key] = (None, e)
        geo, exc = cache[key]
        if exc is not None:
            raise exc
        return geo

    def shared(cal, obs):
        try:
            return geometry(cal, obs)
        except Exception:  # noqa: BLE001 - the metric computes what it needs itself
            return None

    cache = {}

    def attempt(key, fn):
        try:
            return fn()
        except Exception as e:  # noqa: BLE001 - every metric failure is data
            errs.append(f"{key}: {type(e).__name__}: {_short(e)}")
            return None

    # the test boards may differ from the (sub-sampled) training board: compare on pixels only
    test_calib = calib if (test is None or calib.board == test.board) else replace(calib, board=None)
    for side, cal, obs, tt in (("train", calib, train, train_truth), ("test", test_calib, test, test_truth)):
        if obs is None:
            continue
        for mode in NCE_MODES:
            r = attempt(f"nce_{mode}_{side}", lambda: nce(
                cal, obs, truth=None if mode == "pnp" else tt, mode=mode,
                _geometry=geometry(cal, obs) if mode == "pnp" else shared(cal, obs)))
            m[f"nce_{mode}_{side}"] = r["mean"] if r else None
        r = attempt(f"ed_{side}", lambda: test_error(cal, obs, _geometry=geometry(cal, obs)))
        m[f"ed_{side}_px"] = r["mean_px"] if r else None
    r = attempt("field", lambda: field_errors(test_calib, test_truth, train=train))
    if r:
        m["field_rms_px"], m["field_max_px"] = r["image"]["rms_px"], r["image"]["max_px"]
        m["field_train_rms_px"] = r["train_region"]["rms_px"] if r.get("train_region") else None
    p = attempt("parameters", lambda: _params_row(calib, test_truth["distortion"], test_truth["K"]))
    if p:
        m.update(p)
    return m, errs


def _call_method(name, fn, obs, opts, timeout):
    """-> (calib or None, status, error_type, error, wall s, cpu s)."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with _time_limit(timeout):
            calib = fn(obs, **opts)
        status, etype, err = "ok", None, None
    except TrialTimeout as e:
        calib, status, etype, err = None, "timeout", "TrialTimeout", _short(e)
    except Exception as e:  # noqa: BLE001 - a failed trial is recorded, the sweep goes on
        calib, status, etype, err = None, "failed", type(e).__name__, _short(e)
    return calib, status, etype, err, time.perf_counter() - t0, time.process_time() - c0


def _run_sim_task(task) -> list[dict]:
    from .evaluation import as_truth
    from .evaluation.synthetic import simulate
    table = _method_table()
    base = {k: task.get(k) for k in ("experiment", "level", "sigma", "trial", "seed", "vary", "grid_step")}
    try:
        sim = simulate(task["level"], task["sigma"], rng=task["seed"], n_train=task["n_train"], n_test=task["n_test"])
        truth = as_truth(sim)
        train, train_truth = sim.train, truth
        if task.get("vary") == "grid" and task.get("grid_step", 1) != 1:
            train, train_truth = _subsample_grid(sim.train, truth, int(task["grid_step"]))
        elif task.get("vary") == "views":
            train = sim.train.subset(range(int(task["n_views"])))
    except Exception as e:  # noqa: BLE001
        return [dict(base, method=m, status="failed", error_type=type(e).__name__, error=f"simulation: {_short(e)}")
                for m, _ in task["methods"]]
    base.update({"n_train_views": len(train), "n_test_views": len(sim.test) if sim.test is not None else 0,
                 "points_per_view": train.board.size, "n_train_points": int(sum(v.count for v in train.views))})
    rows = []
    for name, opts in task["methods"]:
        calib, status, etype, err, secs, cpu = _call_method(name, table[name], train, opts, task.get("timeout"))
        row = dict(base, method=name, status=status, error_type=etype, error=err, seconds=secs, cpu_seconds=cpu)
        if calib is not None:
            t1 = time.perf_counter()
            m, errs = _sim_metrics(calib, train, train_truth, sim.test, truth)
            row.update(m)
            row["eval_seconds"] = time.perf_counter() - t1
            if errs:
                row["status"], row["metric_errors"] = "metric_failed", " | ".join(errs)[:1000]
        rows.append({k: _finite(v) for k, v in row.items()})
    return rows


def _run_table1_task(task) -> list[dict]:
    from .evaluation import cross_validate, evaluate, split_views
    from .observations import load_observations
    table = _method_table()
    name, opts = task["method"], task["options"]
    base = {"dataset": task["dataset"], "corners_file": task["corners_file"], "method": name}
    try:
        obs = load_observations(task["corners_file"], skip_empty=True)
        n = len(obs)
        if n < 2:
            raise InputError(f"{n} usable view(s); a train/test split needs 2")
        n_test = min(n - 1, max(1, int(round(n * task["test_fraction"]))))
        perm = np.random.default_rng(task["seed"]).permutation(n)
        test_names = [obs.names[i] for i in sorted(perm[:n_test])]
        (train, test), = split_views(obs, test=test_names)
    except Exception as e:  # noqa: BLE001
        return [dict(base, status="failed", error_type=type(e).__name__, error=f"data: {_short(e)}")]
    row = dict(base, n_views=n, n_train=len(train), n_test=len(test), test_views=" ".join(test.names))
    calib, status, etype, err, secs, _ = _call_method(name, table[name], train, opts, task.get("timeout"))
    row.update(status=status, error_type=etype, error=err, seconds=secs)
    if calib is not None:
        try:
            row.update({k: v for k, v in _params_row(calib).items() if k != "converged"})
            row["closed_form"] = calib.distortion.closed_form
            m_tr, m_te = evaluate(calib, train), evaluate(calib, test)
            for side, m in (("train", m_tr), ("test", m_te)):
                row[f"nce_{side}"] = m["nce"]["mean"]
                row[f"ed_{side}_px"] = m["e_d"]["mean_px"]
                row[f"straightness_{side}_px"] = (m.get("straightness") or {}).get("rms_px")
        except Exception as e:  # noqa: BLE001
            row.update(status="metric_failed", error_type=type(e).__name__, error=_short(e))
    k = task.get("kfold") or 0
    if k >= 2:
        k = min(k, n)
        row["kfold"] = k
        try:
            with _time_limit((task.get("timeout") or 0) * k):
                cv = cross_validate(obs, table[name], kfold=k, seed=task["seed"], **opts)
            mean = cv["mean"]
            row.update({"kfold_nce_train": mean.get("train_nce"), "kfold_nce_test": mean.get("test_nce"),
                        "kfold_ed_train_px": mean.get("train_e_d_px"), "kfold_ed_test_px": mean.get("test_e_d_px")})
        except Exception as e:  # noqa: BLE001
            row["kfold_error"] = f"{type(e).__name__}: {_short(e)}"
    return [{k2: _finite(v) for k2, v in row.items()}]


def run_task(task: dict) -> list[dict]:
    """Run one task (a dict made by the experiment functions) and return its CSV rows; never
    raises for a failing method (the failure is in the rows). Top-level, so it pickles for
    worker processes and Dask."""
    if task.get("kind") == "table1":
        return _run_table1_task(task)
    return _run_sim_task(task)


def _task_failure_rows(task, exc) -> list[dict]:
    """Rows for a task that died as a whole (worker crash, lost Dask worker)."""
    etype, err = type(exc).__name__, f"task crashed: {_short(exc)}"
    if task.get("kind") == "table1":
        return [{"dataset": task["dataset"], "corners_file": task["corners_file"], "method": task["method"],
                 "status": "crashed", "error_type": etype, "error": err}]
    base = {k: task.get(k) for k in ("experiment", "level", "sigma", "trial", "seed", "vary", "grid_step")}
    return [dict(base, method=m, status="crashed", error_type=etype, error=err) for m, _ in task["methods"]]


# =========================================================================== execution
class _Progress:
    """Progress on stderr: tqdm when installed, else a counter (redrawn in place on a terminal,
    a line every 5 % or 60 s otherwise)."""

    def __init__(self, total, label, enabled=True, initial=0):
        self.total, self.label, self.enabled, self.n, self.failed = total, label, enabled, initial, 0
        self.t0 = time.perf_counter()
        self._last, self._last_pct, self._drawn = 0.0, -1, -1
        self._bar = None
        if not enabled:
            return
        try:
            from tqdm import tqdm
            self._bar = tqdm(total=total, initial=initial, desc=label, unit="trial", file=sys.stderr,
                             dynamic_ncols=True)
        except ImportError:
            self._tty = sys.stderr.isatty()
            self._draw(force=True)

    def update(self, failed=0):
        self.n += 1
        self.failed += failed
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
            if failed:
                self._bar.set_postfix(failed=self.failed)
        else:
            self._draw()

    def _draw(self, force=False):
        now = time.perf_counter()
        el = now - self.t0
        pct = int(100 * self.n / self.total) if self.total else 100
        if self._tty:
            if not force and now - self._last < 0.5 and self.n < self.total:
                return
        elif not force and pct // 5 == self._last_pct // 5 and now - self._last < 60 and self.n < self.total:
            return
        self._last, self._last_pct, self._drawn = now, pct, self.n
        eta = ""
        done_here = self.n
        if 0 < done_here < self.total:
            eta = f", ETA {_hms(el / done_here * (self.total - self.n))}"
        msg = (f"{self.label}: {self.n}/{self.total} trials ({pct}%), {_hms(el)} elapsed{eta}"
               + (f", {self.failed} with failures" if self.failed else ""))
        if self._tty:
            sys.stderr.write("\r" + msg + "\x1b[K")
        else:
            sys.stderr.write(msg + "\n")
        sys.stderr.flush()

    def close(self):
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
        else:
            if self._drawn != self.n:
                self._draw(force=True)
            if self._tty:
                sys.stderr.write("\n")


def _hms(s):
    s = int(round(s))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                "NUMEXPR_NUM_THREADS")


@contextmanager
def _single_threaded_env():
    """Set the BLAS/OpenMP thread variables to 1 (unless the user set them) while worker
    processes are spawned: they inherit the environment and read it when numpy loads."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    for k in _THREAD_VARS:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker():
    try:
        import cv2
        cv2.setNumThreads(1)
    except Exception:  # noqa: BLE001 - best effort
        pass
    try:  # in case the BLAS was loaded before the environment took effect
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except Exception:  # noqa: BLE001
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _execute(tasks, *, workers, scheduler):
    """Yield ``(index, rows)`` for every task as it completes."""
    if scheduler:
        yield from _execute_dask(tasks, scheduler)
        return
    if workers == 0:
        try:  # the same single-threaded BLAS as the worker processes, when threadpoolctl is there
            from threadpoolctl import threadpool_limits
            limit = threadpool_limits(1)
        except Exception:  # noqa: BLE001 - not installed: the process's own BLAS threads
            limit = None
        try:
            for i, t in enumerate(tasks):
                try:
                    rows = run_task(t)
                except Exception as e:  # noqa: BLE001 - run_task should not raise; be safe
                    rows = _task_failure_rows(t, e)
                yield i, rows
        finally:
            if limit is not None:
                limit.restore_original_limits()
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    with _single_threaded_env():
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker)
        futs = {ex.submit(run_task, t): i for i, t in enumerate(tasks)}
    try:
        pending = set(futs)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                i = futs[f]
                try:
                    rows = f.result()
                except Exception as e:  # noqa: BLE001 - a dead worker (BrokenProcessPool ...)
                    rows = _task_failure_rows(tasks[i], e)
                yield i, rows
    except BaseException:  # Ctrl-C: stop now; finished trials are in the checkpoint
        procs = list((getattr(ex, "_processes", None) or {}).values())  # the workers this call started
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        raise
    ex.shutdown(wait=True)


def _execute_dask(tasks, address, connect_timeout="30s"):
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs the `distributed` package (pip install dask distributed)") from None
    try:
        client = Client(address, set_as_default=False, timeout=connect_timeout)
    except Exception as e:  # noqa: BLE001 - OSError, TimeoutError ...
        raise InputError(f"cannot connect to the Dask scheduler at {address!r}: {_short(e)}") from None
    try:
        with client.as_current():
            futs = client.map(run_task, tasks, pure=False)
            index = {f.key: i for i, f in enumerate(futs)}
            for f in as_completed(futs):
                i = index[f.key]
                try:
                    rows = f.result()
                except Exception as e:  # noqa: BLE001 - a lost worker, a pickling error
                    rows = _task_failure_rows(tasks[i], e)
                f.release()
                yield i, rows
    finally:
        client.close()


def _versions() -> dict:
    import cv2
    import scipy
    from . import __version__
    v = {"lenscal": __version__, "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__,
         "python": platform.python_version(), "platform": platform.platform()}
    try:
        import subprocess
        here = Path(__file__).resolve().parent
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
        if rev.returncode == 0:
            v["git"] = rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except Exception:  # noqa: BLE001 - no git: fine
        pass
    return v


def _digest(options) -> str:
    return f"{zlib.crc32(json.dumps(options, sort_keys=True, default=str).encode()):08x}"


def _task_id(t) -> str:
    if t.get("kind") == "table1":
        return f"{t['corners_file']}|{t['method']}"
    return f"{t['level']}|sigma={t['sigma']!r}|vary={t.get('vary')}|step={t.get('grid_step')}|" \
           f"views={t.get('n_views')}|trial={t['trial']}"


def _run(tasks, *, label, workers, scheduler, progress, checkpoint, resume, options):
    """Run the tasks (with checkpointing) -> (rows in task order, wall seconds, reused count)."""
    if workers is None:
        workers = default_workers()
    workers = _check_count(workers, "--workers", minimum=0)
    done = {}
    digest = _digest(options)
    ck = Path(checkpoint) if checkpoint else None
    if ck is not None and resume and ck.exists():
        with open(ck, encoding="utf-8") as f:
            lines = [json.loads(line) for line in f if line.strip()]
        if not lines or lines[0].get("digest") != digest:
            raise InputError(f"--resume: '{ck}' was written by a run with other options; remove it or drop --resume")
        ids = {_task_id(t) for t in tasks}
        done = {d["task"]: d["rows"] for d in lines[1:] if d.get("task") in ids}
    if ck is not None and not done:
        ck.write_text(json.dumps({"digest": digest, "options": options}, default=str) + "\n", encoding="utf-8")
    todo = [i for i, t in enumerate(tasks) if _task_id(t) not in done]
    results = [done.get(_task_id(t)) for t in tasks]
    bar = _Progress(len(tasks), label, enabled=progress, initial=len(tasks) - len(todo))
    t0 = time.perf_counter()
    fh = open(ck, "a", encoding="utf-8") if ck is not None else None
    try:
        sub = [tasks[i] for i in todo]
        for j, rows in _execute(sub, workers=workers, scheduler=scheduler):
            i = todo[j]
            results[i] = rows
            if fh is not None:
                fh.write(json.dumps({"task": _task_id(tasks[i]), "rows": rows}) + "\n")
                fh.flush()
            bar.update(failed=int(any(r.get("status") != "ok" for r in rows)))
    finally:
        if fh is not None:
            fh.close()
        bar.close()
    wall = time.perf_counter() - t0
    return [r for rows in results for r in rows], wall, len(tasks) - len(todo), workers


# =========================================================================== experiments
@dataclass
class SweepResult:
    """Rows of a simulation sweep (one per trial x method x x-value x level) and its metadata."""

    experiment: str
    rows: list
    meta: dict
    summary: list = field(default_factory=list)

    @property
    def failures(self) -> list:
        return [r for r in self.rows if r.get("status") != "ok"]


def _meta(experiment, options, *, wall, started, workers, scheduler, rows, reused, command=None, notes=None):
    by_type = {}
    for r in rows:
        if r.get("status") != "ok":
            key = f"{r.get('method')}: {r.get('status')} {r.get('error_type') or ''}".strip()
            by_type[key] = by_type.get(key, 0) + 1
    return {"format": FORMAT_META, "experiment": experiment, "command": command, "seed": options.get("seed"),
            "options": options, "versions": _versions(), "started": started,
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "wall_seconds": wall,
            "cpu_count": os.cpu_count(), "workers": 0 if scheduler else workers, "scheduler": scheduler,
            "tasks_reused_from_checkpoint": reused, "n_rows": len(rows),
            "n_failed_rows": sum(r.get("status") != "ok" for r in rows), "failures": by_type, "notes": notes or {}}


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
    levels = _levels(levels)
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
    levels = _levels(levels)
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


# =========================================================================== summaries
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


# =========================================================================== writers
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


_COLOURS = {"mldc": "tab:blue", "hmldc": "tab:green", "fccm": "tab:red", "nmldc": "tab:orange"}


def _plot(result: SweepResult, path, metric_base, ylabel, *, sides=("test", "train"), stat="mean",
          logy=False) -> bool:
    """One panel per level; per method, test solid and train dashed (or one line per method
    when ``sides`` is None); linear y as the paper, or ``logy`` (values below 1e-3 of the largest
    are off the chart). Returns False when matplotlib is not installed."""
    try:  # a Figure on its own Agg canvas: pyplot and the global backend are never touched
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return False
    xk, xlabel = _x_key(result.experiment)
    levels = list(dict.fromkeys(s["level"] for s in result.summary))
    methods = list(dict.fromkeys(s["method"] for s in result.summary))
    fig = Figure(figsize=(5.2 * len(levels), 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(levels), squeeze=False)
    vals_all = []
    for ax, level in zip(axes[0], levels):
        for j, m in enumerate(methods):
            colour = _COLOURS.get(m, f"C{j}")
            ss = sorted((s for s in result.summary if s["level"] == level and s["method"] == m and s[xk] is not None),
                        key=lambda s: s[xk])
            for side in (sides or (None,)):
                key = f"{metric_base}_{side}_{stat}" if side else f"{metric_base}_{stat}"
                pts = [(s[xk], s.get(key)) for s in ss if s.get(key) is not None]
                if not pts:
                    continue
                x, y = zip(*pts)
                vals_all.extend(y)
                label = f"{m} {side}" if side else m
                ax.plot(x, y, ls="--" if side == "train" else "-", marker="o" if side != "train" else "s",
                        ms=3.5, color=colour, label=label, lw=1.4)
        ax.set_title(f"{level} distortion")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if result.experiment == "points":
            ax.set_xscale("log")
        ax.grid(True, alpha=0.3)
    pos = [v for v in vals_all if v and v > 0]
    if logy and pos:
        # robust range: a diverged trial (NCE 1e16) or an exact one (1e-10) must not flatten the rest
        top = min(max(pos), 1e3 * float(np.median(pos))) * 1.5
        bottom = max(min(pos) * 0.7, top * 1e-6)
        for ax in axes[0]:
            ax.set_yscale("log")
            ax.set_ylim(bottom, top)
            ax.set_ylabel(f"{ylabel}, log")
        off = [f"below {bottom:.1g}" for _ in [0] if bottom > min(pos)] + \
              [f"above {top:.1g}" for _ in [0] if top < max(pos)]
        if off:
            fig.text(0.995, 0.005, f"values {' and '.join(off)} are off the chart", ha="right", va="bottom",
                     fontsize=7, color="0.4")
    else:
        for ax in axes[0]:
            ax.set_ylim(bottom=0)
    if axes[0][-1].get_legend_handles_labels()[0]:
        axes[0][-1].legend(fontsize=7, ncol=2)
    m = result.meta
    fig.suptitle(f"lenscal experiment {result.experiment}: {stat} over {m['options'].get('trials')} trials, "
                 f"seed {m.get('seed')}", fontsize=9)
    fig.tight_layout()
    meta_txt = json.dumps({k: m.get(k) for k in ("experiment", "seed", "options", "versions", "wall_seconds",
                                                  "command")}, default=str)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, metadata={"Software": f"lenscal {m['versions'].get('lenscal')}",
                                                      "Description": meta_txt})
    write_atomic(path, buf.getvalue())
    return True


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
            if _plot(result, p, f"nce_{mode}", f"NCE (eq. 18, {mode})", logy=logy):
                files.append(p)
            else:
                plotted = False
    p = folder / f"{name}_field.png"
    if _plot(result, p, "field_rms_px", "residual distortion field RMS (px)", sides=None, logy=True):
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


# =========================================================================== table 1
@dataclass
class Table1Result:
    rows: list
    meta: dict


def find_datasets(data_dir, pattern="corners.*.json") -> list[tuple[str, Path]]:
    """(name, corners file) for every ``pattern`` file in ``data_dir`` or its sub-folders; a
    folder with several (e.g. corners.opencv.json and corners.bouguet.json) gives one data set
    each, named ``folder[detector]``."""
    root = Path(data_dir)
    if not root.is_dir():
        raise InputError(f"--data '{root}' is not a folder")
    files = sorted(root.glob(pattern)) + sorted(root.glob(f"*/{pattern}"))
    by_folder = {}
    for f in files:
        by_folder.setdefault(f.parent, []).append(f)
    out = []
    for folder, fs in sorted(by_folder.items()):
        for f in fs:
            name = folder.name
            if len(fs) > 1:
                det = f.name[len("corners."):-len(".json")] if f.name.startswith("corners.") else f.stem
                name = f"{folder.name}[{det}]"
            out.append((name, f))
    if not out:
        raise InputError(f"--data '{root}' holds no {pattern} file (nor do its sub-folders)")
    return out


def table1_experiment(data_dir, methods=DEFAULT_METHODS, *, seed=0, test_fraction=0.25, kfold=4, options=None,
                      workers=None, scheduler=None, timeout=DEFAULT_TIMEOUT, pattern="corners.*.json",
                      progress=True, checkpoint=None, resume=False, command=None) -> Table1Result:
    """Table 1 on real data: per data set and method, the parameters and the training/testing
    NCE (mode "pnp", the real-data NCE) and e_d on a fixed split (``test_fraction`` of the views,
    at least one, chosen by ``seed``), plus ``kfold``-fold cross-validation means (0 = off)."""
    datasets = find_datasets(data_dir, pattern)
    if not (isinstance(test_fraction, (int, float)) and 0 < test_fraction < 1):
        raise InputError(f"--test-fraction must be between 0 and 1, got {test_fraction!r}")
    kfold = _check_count(kfold, "--kfold", minimum=0)
    if kfold == 1:
        raise InputError("--kfold must be 0 (off) or >= 2")
    meths = resolve_methods(methods, options)
    used = {f.parent.resolve() for _, f in datasets}
    skipped = sorted(d.name for d in Path(data_dir).iterdir() if d.is_dir() and d.resolve() not in used
                     and not d.name.startswith((".", "_")))
    opts = {"data": str(data_dir), "pattern": pattern, "datasets": [n for n, _ in datasets], "skipped": skipped,
            "methods": [m for m, _ in meths], "method_options": {m: o for m, o in meths if o}, "seed": int(seed),
            "test_fraction": float(test_fraction), "kfold": kfold, "timeout": timeout}
    tasks = [{"kind": "table1", "dataset": n, "corners_file": str(f), "method": m, "options": o, "seed": int(seed),
              "test_fraction": float(test_fraction), "kfold": kfold, "timeout": timeout}
             for n, f in datasets for m, o in meths]
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    rows, wall, reused, workers = _run(tasks, label="table1", workers=workers, scheduler=scheduler, progress=progress,
                                       checkpoint=checkpoint, resume=resume, options=opts)
    notes = {"split": f"{1 - test_fraction:g}:{test_fraction:g} of the views (at least one test view), chosen by "
                      "numpy default_rng(seed).permutation", "nce": "eq. 18 mode pnp (estimated K, poses by PnP)",
             "e_d": "eq. 17, px", "parameters": "as each method reports them: polynomial (paper, undistort "
             "direction) coefficients for mldc/hmldc/nmldc, OpenCV (distort direction, opposite sign "
             "convention) for fccm; dimensionless on scale_px (the focal length)"}
    meta = _meta("table1", opts, wall=wall, started=started, workers=workers, scheduler=scheduler, rows=rows,
                 reused=reused, command=command, notes=notes)
    return Table1Result(rows, meta)


def table1_markdown(result: Table1Result) -> str:
    rows = result.rows
    lines = _md_header(result.meta)
    lines.append("# Table 1 (real data): parameters and training / testing error")
    lines.append("")
    lines.append("NCE: eq. 18 (Weng, z^2) with the estimated K and PnP poses; e_d: eq. 17 (px). Fixed seeded split "
                 f"{1 - result.meta['options']['test_fraction']:g}:{result.meta['options']['test_fraction']:g}"
                 f"; k-fold means over {result.meta['options']['kfold']} folds. Coefficients as each method "
                 "reports them (dimensionless on `scale`, the focal length; fccm = OpenCV's distort-direction "
                 "model, opposite sign convention to the paper's undistort-direction polynomial).")
    lines.append("")
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    quantities = [("centre_u", "c_x (px)"), ("centre_v", "c_y (px)"), ("k1", "k1"), ("k2", "k2"), ("p1", "p1"),
                  ("p2", "p2"), ("scale_px", "scale (px)"), ("nce_train", "training NCE"),
                  ("nce_test", "testing NCE"), ("ed_train_px", "training e_d (px)"), ("ed_test_px", "testing e_d (px)"),
                  ("kfold_nce_train", "k-fold training NCE"), ("kfold_nce_test", "k-fold testing NCE"),
                  ("kfold_ed_train_px", "k-fold training e_d (px)"), ("kfold_ed_test_px", "k-fold testing e_d (px)"),
                  ("seconds", "seconds")]
    for ds in datasets:
        rs = [r for r in rows if r["dataset"] == ds]
        methods = [r["method"] for r in rs]
        r0 = rs[0]
        lines.append(f"## {ds}")
        lines.append("")
        if r0.get("n_views") is not None:
            lines.append(f"{r0['n_views']} views: {r0.get('n_train')} train, {r0.get('n_test')} test "
                         f"({r0.get('test_views')})")
            lines.append("")
        lines.append("| | " + " | ".join(methods) + " |")
        lines.append("|---|" + "|".join(["---"] * len(methods)) + "|")
        for key, label in quantities:
            lines.append(f"| {label} | " + " | ".join(_num(r.get(key)) for r in rs) + " |")
        notes = [f"- {r['method']}: {r.get('status')} — {r.get('error_type')}: {r.get('error')}" for r in rs
                 if r.get("status") != "ok"]
        notes += [f"- {r['method']} k-fold: {r['kfold_error']}" for r in rs if r.get("kfold_error")]
        if notes:
            lines.append("")
            lines.extend(notes)
        lines.append("")
    skipped = result.meta["options"].get("skipped")
    if skipped:
        lines.append(f"Folders without a {result.meta['options'].get('pattern')} file (skipped): {', '.join(skipped)}")
        lines.append("")
    # overview
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for key, label in (("nce_test", "testing NCE (fixed split)"), ("nce_train", "training NCE (fixed split)"),
                       ("kfold_nce_test", "testing NCE (k-fold mean)")):
        lines.append(f"## Overview: {label}")
        lines.append("")
        lines.append("| dataset | " + " | ".join(methods) + " |")
        lines.append("|---|" + "|".join(["---"] * len(methods)) + "|")
        for ds in datasets:
            cells = []
            for m in methods:
                r = next((r for r in rows if r["dataset"] == ds and r["method"] == m), {})
                cells.append(_num(r.get(key)))
            lines.append(f"| {ds} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_table1(result: Table1Result, folder) -> list[Path]:
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--output '{folder}' exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    p = folder / "table1.csv"
    write_atomic(p, _csv_text(result.rows, TABLE1_COLUMNS, result.meta,
                              "lenscal experiment table1: one row per data set x method"))
    files.append(p)
    p = folder / "table1.md"
    write_atomic(p, table1_markdown(result))
    files.append(p)
    p = folder / "table1.meta.json"
    write_atomic(p, json.dumps(dict(result.meta, files=[f.name for f in files]), indent=1, default=str) + "\n")
    files.append(p)
    return files


# =========================================================================== CLI
def _common_args(p, *, sim=True):
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma list (default {','.join(DEFAULT_METHODS)}); any of lenscal.methods.METHODS")
    p.add_argument("--set", action="append", metavar="METHOD:KEY=VALUE",
                   help="a method option, e.g. --set hmldc:refine=full (repeatable)")
    p.add_argument("--output", required=True, metavar="DIR", help="folder to write the results into (created)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help=f"worker processes (default: all cores, here {default_workers()}); 0 = in this process")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on a Dask cluster (e.g. tcp://host:8786) instead")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, metavar="S",
                   help=f"seconds per method call before it is recorded as a timeout (default {DEFAULT_TIMEOUT:g}; "
                        "0 = none; not enforced on Dask workers)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from <output>/<experiment>.partial.jsonl")
    p.add_argument("--no-progress", action="store_true", help="no progress output on stderr")
    if sim:
        p.add_argument("--level", choices=["soft", "hard", "both"], default="both", help="distortion level (both)")
        p.add_argument("--trials", type=int, default=25, help="trials per point (default 25, as the paper)")
        p.add_argument("--n-train", type=int, default=15, help="training views per simulation (15)")
        p.add_argument("--n-test", type=int, default=5, help="noise-free test views per simulation (5)")


def _command_line(args) -> str:
    """The command as parsed, defaults included (reproducible from the meta data alone)."""
    import shlex
    parts = ["lenscal", "experiment", str(args.experiment)]
    for k, v in sorted(vars(args).items()):
        if k in ("run", "command", "experiment", "debug") or v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        if v is True:
            parts.append(flag)
        elif isinstance(v, list):
            for item in v:
                parts += [flag, str(item)]
        else:
            parts += [flag, str(v)]
    return " ".join(shlex.quote(x) for x in parts)


def _finish_sweep(res: SweepResult, args) -> int:
    files = write_sweep(res, args.output)
    ck = Path(args.output) / f"{res.experiment}.partial.jsonl"
    ck.unlink(missing_ok=True)
    n_fail = len(res.failures)
    print(f"{res.experiment}: {len(res.rows)} rows in {res.meta['wall_seconds']:.1f} s"
          + (f"; {n_fail} rows with failures ({', '.join(f'{k} x{v}' for k, v in res.meta['failures'].items())})"
             if n_fail else ""), file=sys.stderr)
    print("wrote " + ", ".join(str(f) for f in files), file=sys.stderr)
    return 1 if res.rows and n_fail == len(res.rows) else 0


def _prepare_output(args, name):
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise InputError(f"--output '{out}' exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out / f"{name}.partial.jsonl"


def _cmd_noise(args) -> int:
    ck = _prepare_output(args, "noise")
    res = noise_experiment(_levels(args.level), parse_sigmas(args.sigmas), trials=args.trials, methods=args.methods,
                           seed=args.seed, options=_parse_sets(args.set), workers=args.workers,
                           scheduler=args.scheduler, timeout=args.timeout or None, paired_sigma=args.paired_sigma,
                           n_train=args.n_train, n_test=args.n_test, progress=not args.no_progress, checkpoint=ck,
                           resume=args.resume, command=_command_line(args))
    return _finish_sweep(res, args)


def _cmd_points(args) -> int:
    ck = _prepare_output(args, "points")
    res = points_experiment(_levels(args.level), sigma=args.sigma, vary=args.vary, steps=args.steps, views=args.views,
                            trials=args.trials, methods=args.methods, seed=args.seed, options=_parse_sets(args.set),
                            workers=args.workers, scheduler=args.scheduler, timeout=args.timeout or None,
                            n_train=args.n_train, n_test=args.n_test, progress=not args.no_progress, checkpoint=ck,
                            resume=args.resume, command=_command_line(args))
    return _finish_sweep(res, args)


def _cmd_table1(args) -> int:
    ck = _prepare_output(args, "table1")
    res = table1_experiment(args.data, args.methods, seed=args.seed, test_fraction=args.test_fraction,
                            kfold=args.kfold, options=_parse_sets(args.set), workers=args.workers,
                            scheduler=args.scheduler, timeout=args.timeout or None, pattern=args.pattern,
                            progress=not args.no_progress, checkpoint=ck, resume=args.resume,
                            command=_command_line(args))
    files = write_table1(res, args.output)
    ck.unlink(missing_ok=True)
    bad = [r for r in res.rows if r.get("status") != "ok"]
    print(f"table1: {len(res.rows)} rows in {res.meta['wall_seconds']:.1f} s"
          + (f"; {len(bad)} failed" if bad else ""), file=sys.stderr)
    print("wrote " + ", ".join(str(f) for f in files), file=sys.stderr)
    return 1 if res.rows and len(bad) == len(res.rows) else 0


def _cmd_no_experiment(args) -> int:
    raise InputError("give an experiment: noise, points or table1 (see `lenscal experiment --help`)")


def register_cli(subparsers) -> None:
    """Add ``lenscal experiment noise|points|table1`` to the CLI's sub-parsers."""
    e = subparsers.add_parser("experiment", help="regenerate the paper's Figs. 5-8 and Table 1",
                              description="The paper's section 5 regenerated: noise (Figs. 5-6), points "
                              "(Figs. 7-8) on the simulation, table1 on real data. Outputs: CSV per trial, "
                              "summary CSV/markdown, PNG plots, JSON sidecar with seed, versions, options, wall time.")
    e.set_defaults(run=_cmd_no_experiment)
    sub = e.add_subparsers(dest="experiment", metavar="EXPERIMENT")

    n = sub.add_parser("noise", help="Figs. 5-6: NCE vs training noise sigma",
                       description="NCE (eq. 18; train and noise-free test views) vs the corner noise sigma, "
                       "mean over trials, for each method and distortion level.")
    n.add_argument("--sigmas", default="0:1:11", help="START:STOP:COUNT or comma list, px (default 0:1:11)")
    n.add_argument("--paired-sigma", action="store_true",
                   help="same poses and noise pattern at every sigma within a trial (seed without sigma)")
    _common_args(n)
    n.set_defaults(run=_cmd_noise)

    p = sub.add_parser("points", help="Figs. 7-8: NCE vs number of training points at sigma 0.1",
                       description="NCE vs the number of training points: every step-th row/column of the board "
                       "in all training views (--vary grid, default) or the first N training views (--vary views).")
    p.add_argument("--sigma", type=float, default=0.1, help="training noise, px (default 0.1)")
    p.add_argument("--vary", choices=["grid", "views"], default="grid", help="what is reduced (default grid)")
    p.add_argument("--steps", default=",".join(map(str, GRID_STEPS)),
                   help=f"--vary grid: board subsampling steps (default {','.join(map(str, GRID_STEPS))})")
    p.add_argument("--views", default=",".join(map(str, VIEW_COUNTS)),
                   help=f"--vary views: training view counts (default {','.join(map(str, VIEW_COUNTS))})")
    _common_args(p)
    p.set_defaults(run=_cmd_points)

    t = sub.add_parser("table1", help="Table 1 on real data: parameters, training/testing error",
                       description="For each data set (a folder with corners.*.json) and method: parameters and "
                       "training/testing NCE and e_d on a fixed seeded 3:1 split of the views, plus k-fold means.")
    t.add_argument("--data", required=True, metavar="DIR", help="folder of data sets (e.g. ../shared/data)")
    t.add_argument("--pattern", default="corners.*.json", help="corner file pattern (default corners.*.json)")
    t.add_argument("--test-fraction", type=float, default=0.25, help="fraction of views for testing (0.25 = 3:1)")
    t.add_argument("--kfold", type=int, default=4, help="k-fold cross-validation folds (default 4; 0 = off)")
    _common_args(t, sim=False)
    t.set_defaults(run=_cmd_table1)
