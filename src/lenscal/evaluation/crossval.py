"""Train/test splits of the views and cross-validation: calibrate on the training views of each
split, evaluate on both sets (the paper's Table 1)."""
from __future__ import annotations

import time

import numpy as np

from .._io import jsonable
from .._runtime import stage
from ..errors import EstimationError, InputError
from ..methods import check_method_options, resolve_method
from ..observations import Observations
from .metrics import evaluate
from .truth import as_truth, check_truth

__all__ = ["split_views", "cross_validate", "held_out_summary", "held_out_line"]


def split_views(obs: Observations, *, kfold=None, test=None, seed=0) -> list:
    """Train/test splits of the views of ``obs``: a list of ``(train_obs, test_obs)`` pairs.

    Exactly one of: ``kfold`` (int >= 2, at most the number of views): the views are shuffled
    with ``seed`` and dealt into ``kfold`` folds of near-equal size, each fold is the test set
    once (views keep their original order inside each set); ``test`` (list of view names): one
    split, those views for testing, the others for training. Invalid requests -> InputError.
    """
    if not isinstance(obs, Observations):
        raise InputError(f"`obs` must be lenscal.Observations, got {type(obs).__name__}")
    if (kfold is None) == (test is None):
        raise InputError("give exactly one of `kfold` (number of folds) or `test` (list of view names)")
    n = len(obs)
    if test is not None:
        if isinstance(test, str) or not hasattr(test, "__iter__"):
            raise InputError("`test` must be a list of view names")
        test = list(test)
        names = obs.names
        for name in test:
            if name not in names:
                raise InputError(f"test view {name!r} is not in `obs` (views: {', '.join(names)})")
        if len(set(test)) != len(test):
            raise InputError("`test` names a view twice")
        if not test:
            raise InputError("`test` is empty: nothing to test on")
        train = [k for k in names if k not in test]
        if not train:
            raise InputError("`test` takes every view of `obs`: nothing left to train on")
        keep = [k for k in names if k in test]
        return [(obs.subset(train), obs.subset(keep))]
    if isinstance(kfold, bool) or not isinstance(kfold, (int, np.integer)) or kfold < 2:
        raise InputError(f"`kfold` must be an integer >= 2, got {kfold!r}")
    if kfold > n:
        raise InputError(f"`kfold`={kfold} folds need at least {kfold} views, `obs` has {n}")
    perm = np.random.default_rng(seed).permutation(n)
    out = []
    for fold in np.array_split(perm, int(kfold)):
        test_idx = sorted(int(i) for i in fold)
        train_idx = [i for i in range(n) if i not in set(test_idx)]
        out.append((obs.subset(train_idx), obs.subset(test_idx)))
    return out


_ROW_KEYS = (("e_d", "mean_px", "e_d_px"), ("nce", "mean", "nce"), ("nce_truth", "mean", "nce_truth"),
             ("straightness", "rms_px", "straightness_px"))


def _flat(metrics):
    row = {}
    for key, sub, name in _ROW_KEYS:
        m = metrics.get(key)
        row[name] = m.get(sub) if isinstance(m, dict) else None
    f = metrics.get("field")
    if isinstance(f, dict):
        row["field_rms_px"] = f["image"]["rms_px"]
        row["field_train_rms_px"] = f["train_region"]["rms_px"] if f.get("train_region") else None
    return row


def _row(k, tr, te, secs, m_train, m_test):
    row = {"fold": k + 1, "n_train": len(tr), "n_test": len(te), "seconds": secs}
    for side, m in (("train", m_train), ("test", m_test)):
        for key, val in _flat(m).items():
            row[f"{side}_{key}"] = val
    return row


def cross_validate(obs: Observations, method, *, kfold=4, seed=0, test=None, truth=None, **options) -> dict:
    """Calibrate on the training views of each split of ``obs`` and evaluate on both sets, as the
    paper's Table 1 (training error vs testing error).

    ``method`` is a name (lenscal.methods.METHODS or the baselines) or a callable
    ``fn(obs, **options) -> Calibration``; ``options`` go to it. Splits as :func:`split_views`
    (``kfold`` folds with ``seed``, or one split with ``test`` = list of view names; ``test``
    takes precedence). ``truth`` adds the truth metrics (see :func:`evaluate`).

    Returns ``method``, ``options``, ``folds`` (per fold: ``train_views``, ``test_views``,
    ``seconds``, full ``train`` and ``test`` metrics), ``rows`` (flat per-fold numbers: e_d px,
    NCE, NCE vs truth, straightness px, field RMS px, train and test side by side) and ``mean``
    (the rows averaged). Bad splits or options -> InputError; a fold that leaves the method too
    few training views -> EstimationError naming the fold (raised by the method, re-raised with
    the fold's view count).
    """
    name, fn = resolve_method(method)
    if isinstance(method, str):
        check_method_options(name, fn, options)
    splits = split_views(obs, test=test) if test is not None else split_views(obs, kfold=kfold, seed=seed)
    t = as_truth(truth) if truth is not None else None
    if t is not None:
        check_truth(t, obs)
    folds, rows = [], []
    with stage(f"cross-validation ({len(splits)} folds)", total=len(splits), unit="fold") as bar:
        for k, (tr, te) in enumerate(splits):
            t0 = time.perf_counter()
            try:
                calib = fn(tr, **options)
            except EstimationError as e:
                raise EstimationError(f"fold {k + 1} of {len(splits)} trains {name} on {len(tr)} views: {e}") from None
            secs = time.perf_counter() - t0
            m_train = evaluate(calib, tr, truth=t, train=tr)
            m_test = evaluate(calib, te, truth=t, train=tr)
            bar.update(1)
            folds.append({"fold": k + 1, "train_views": tr.names, "test_views": te.names, "seconds": secs,
                          "train": m_train, "test": m_test})
            rows.append(_row(k, tr, te, secs, m_train, m_test))
    mean = {}
    for key in rows[0]:
        if key == "fold":
            continue
        vals = [r[key] for r in rows if r.get(key) is not None]
        mean[key] = float(np.mean(vals)) if vals else None
    return jsonable({"method": name, "options": options, "folds": folds, "rows": rows, "mean": mean})


HELD_OUT_ABOUT = ("k-fold cross-validation over the views: each fold calibrated without its test views, which are "
                  "then posed by PnP and re-projected; error = mean distance observed <-> re-projected corner "
                  "(e_d, px) of the views never used to fit, averaged over the folds")


def held_out_summary(cv: dict | None, *, kfold=None, seed=0, skipped: str | None = None) -> dict:
    """The held-out error of a calibration as model.json's ``diagnostics.held_out`` (one place for
    the CLI summary and the report to read): from :func:`cross_validate`'s result ``cv``, the
    mean held-out e_d (``mean_error_px``), NCE, the same folds' training e_d and per fold the test
    views and their numbers; or ``{"skipped": reason}`` when none was computed."""
    if cv is None:
        return {"skipped": skipped or "not computed"}
    m = cv["mean"]
    return jsonable({
        "kfold": len(cv["folds"]) if kfold is None else int(kfold), "seed": seed, "method": cv["method"],
        "views": sum(len(f["test_views"]) for f in cv["folds"]),
        "mean_error_px": m.get("test_e_d_px"), "nce": m.get("test_nce"), "train_error_px": m.get("train_e_d_px"),
        "folds": [{"fold": r["fold"], "test_views": f["test_views"], "mean_error_px": r.get("test_e_d_px"),
                   "nce": r.get("test_nce"), "train_error_px": r.get("train_e_d_px")}
                  for f, r in zip(cv["folds"], cv["rows"])],
        "about": HELD_OUT_ABOUT})


def held_out_line(held_out: dict | None) -> str:
    """One line of :func:`held_out_summary`'s numbers, as the CLI prints it and the report quotes it."""
    h = held_out if isinstance(held_out, dict) else {}
    err = h.get("mean_error_px")
    if not isinstance(err, (int, float)):
        return f"held-out error: {h.get('skipped', 'not computed')}"
    nce = f", NCE {h['nce']:.3f}" if isinstance(h.get("nce"), (int, float)) else ""
    train = f" (training {h['train_error_px']:.4f} px)" if isinstance(h.get("train_error_px"), (int, float)) else ""
    return (f"held-out ({h.get('kfold', len(h.get('folds', [])))}-fold cross-validation, views never used to fit): "
            f"mean error {err:.4f} px{nce}{train}")
