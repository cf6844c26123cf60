"""One trial of an experiment: the options and seeds, a method called with a time limit, the
metrics of its result (simulations) or of its splits (real data), as rows."""
from __future__ import annotations

import json
import math
import signal
import threading
import time
import zlib
from contextlib import contextmanager
from dataclasses import replace

import numpy as np

from ..errors import InputError
from ..methods import METHODS, check_method_options, resolve_method

__all__ = ["DEFAULT_METHODS", "NCE_MODES", "run_task", "trial_seed", "parse_sigmas", "parse_int_list",
           "parse_levels", "parse_method_options", "resolve_methods", "GRID_STEPS", "VIEW_COUNTS", "FORMAT_META",
           "DEFAULT_TIMEOUT"]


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
    """The methods an experiment can run: the one registry, :data:`lenscal.methods.METHODS`."""
    return dict(METHODS)


# the experiments compare the methods on the paper's model (radial 2 + tangential): hmldc's own
# default chooses its model from the data (``--set hmldc:model=auto`` asks for that here too)
PAPER_MODEL = {"hmldc": {"radial": 2}}


def resolve_methods(names, options=None) -> list[tuple[str, dict]]:
    """Validate method names (:data:`lenscal.methods.METHODS`) and their options (``options`` =
    {method: {option: value}}, over :data:`PAPER_MODEL`) -> [(name, options)]; unknown ones ->
    InputError."""
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    names = list(names)
    if not names:
        raise InputError("--methods is empty")
    if len(set(names)) != len(names):
        raise InputError(f"--methods names a method twice: {','.join(names)}")
    options = dict(options or {})
    for m in options:
        if m not in names:
            raise InputError(f"options given for method {m!r}, which is not in --methods ({','.join(names)})")
    out = []
    for n in names:
        _, fn = resolve_method(n)
        opts = dict(PAPER_MODEL.get(n, {}), **options.get(n, {}))
        check_method_options(n, fn, opts)
        out.append((n, opts))
    return out


def parse_method_options(items) -> dict:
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


def parse_levels(level) -> list[str]:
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

    from ..board import Board
    from ..observations import Observations, View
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
        from ..evaluation import parameter_errors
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
    from ..evaluation import check_compatible, field_errors, nce, test_error
    from ..evaluation import view_geometry as _view_geometry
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
    from ..evaluation import as_truth
    from ..evaluation.synthetic import simulate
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
    from ..evaluation import cross_validate, evaluate, split_views
    from ..observations import load_observations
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
