"""A smooth residual field on top of the fitted parametric model (``hmldc(residual=...)``).

:func:`fit_residual_field`: the base's fit (model, K, poses) -> a :class:`lenscal.models.SplineModel`
(the base's coefficients fixed, a tensor cubic B-spline displacement over the image free): its
closed-form start is the penalised linear least squares of the field on the pairs (observed
corner, ideal corner ``K pi(R_j p + t_j)`` of the base's fit), then the same ML refinement in the
distorted image, the field's smoothness and gauge rows added to the residual.

:func:`heldout_field`: the field's leave-one-view-out held-out reprojection energy per view, to
second order about its fit (as :mod:`lenscal.methods.select` scores the parametric members; the
field is linear in its coefficients, so the shortcut is nearly exact), for several smoothness
weights at once; the base's coefficients are refitted without each view too (``free_base``), else
they would leak it. :func:`try_residual_field` keeps the field only when it predicts held-out
views better than the base by more than one standard error of the per-view differences and by
2 % of the held-out RMS, and is one-to-one over the whole image.
"""
from __future__ import annotations

import numpy as np

from ..errors import EstimationError
from ..estimation.pinhole import project_views
from ..models import SplineModel
from ..models.one_to_one import check_one_to_one
from .common import refine
from .fit import fit_closed_form
from .refine import FullRefinement
from .candidates import chunked_view_blocks, describe, prior_terms, score_family, sum_se, view_folds
from .select import K_SE, MIN_CV_VIEWS

__all__ = ["default_cells", "fit_residual_field", "heldout_field", "try_residual_field", "SMOOTH_LADDER"]

SMOOTH_LADDER = (0.3, 1.0, 3.0, 10.0)  # smoothness weights scored by cross-validation (per px of S)
DEFAULT_SMOOTH = 1.0
# the field must also lower the held-out RMS by this fraction: ~200 coefficients for less is not
# worth it (on the paper's lens, seeds 0-3 at 0.5 px, the stiffest field scores 0.02 % better
# than the polynomial, by 1.07 standard errors once in four; real lenses gain 5-10 %)
MIN_FIELD_GAIN = 0.02
MIN_FIELD_GAIN_PX = 1e-3  # and by this much (px): on noise-free data both are round-off
# the field is tried only with this many residuals (2 per corner) per coefficient: with fewer its
# second-order leave-one-out score is optimistic (opencv-stereo-left, our 702 corners, 198
# coefficients: scored 2.3 % better, the exact 5-fold refits 1.4 % worse)
MIN_RESIDUALS_PER_COEFF = 10


FOLD_ENTRIES = 3_000_000  # the held-out solves take this many matrix entries at a time (~24 MB)


def default_cells(image_size, nx=8) -> tuple[int, int]:
    """``nx`` cells along u, as many along v as keep them about square (at least 3)."""
    w, h = image_size
    return nx, max(3, int(round(nx * h / w)))


def _ideal_corners(obs, K, rvecs, tvecs):
    """Observed corners (N, 2) and their ideal pixels under the fit (K, poses), view by view."""
    p3 = obs.board.object_points()
    masks = [np.all(np.isfinite(v.corners), 1) for v in obs.views]
    q = np.concatenate([v.corners[m] for v, m in zip(obs.views, masks)])
    p = np.concatenate([p3[m] for m in masks])
    starts = np.concatenate([[0], np.cumsum([m.sum() for m in masks])])
    ideal, _, _ = project_views(p, starts, K, rvecs, tvecs, jacobian=False)
    return q, ideal


def _field_start(obs, rf, cells, smooth, pairs=None):
    """The field's closed-form start on top of the fit ``rf`` (a :class:`SplineModel`); ``pairs``:
    :func:`_ideal_corners` of ``rf`` when already computed."""
    base = rf.model
    if isinstance(base, SplineModel):
        base = base.base_model
    if base.closed_form != "undistort":
        raise EstimationError(f"a residual field needs an undistort-direction base model, not {base.name}")
    cells = default_cells(obs.image_size) if cells is None else cells
    m = SplineModel.on(base, obs.image_size, cells=cells, smooth=smooth)
    q, ideal = _ideal_corners(obs, rf.K, rf.rvecs, rf.tvecs) if pairs is None else pairs
    return fit_closed_form(q, ideal, m)


# the trial stops when the cheap training gain is below MIN_FIELD_GAIN / GATE_SAFETY (0.5 %):
# the held-out gain was below the training gain on the paper's simulation (0.1 % vs 0.0 %) and on
# every real data set (1.1-18 % vs -0.2-7.5 %), and at most 1.33x above it (a simulated lens with
# bumps: 2.6 % vs 3.5 %)
GATE_SAFETY = 4.0


def _training_gain(obs, rf, cells, pairs):
    """The field's largest training gain, cheaply: the fraction by which the least smooth field of
    :data:`SMOOTH_LADDER`, fitted in closed form to the base fit's pairs (observed corner, ideal
    corner) with the poses fixed, lowers their RMS in the ideal image (see :data:`GATE_SAFETY`)."""
    q, ideal = pairs
    m = _field_start(obs, rf, cells, min(SMOOTH_LADDER), pairs)
    base = rf.model.base_model if isinstance(rf.model, SplineModel) else rf.model
    e_base = float(np.sum((base.undistort(q) - ideal) ** 2))
    e_field = float(np.sum((m.undistort(q) - ideal) ** 2))
    if not (np.isfinite(e_base) and np.isfinite(e_field)) or e_base <= 0:
        return 0.0
    return float(1 - np.sqrt(e_field / e_base))


def fit_residual_field(obs, rf, *, cells=None, smooth=DEFAULT_SMOOTH, **refine_options):
    """The base fit ``rf`` (FullRefinement of an undistort-direction model) plus a residual field:
    the closed-form start then the full refinement (see the module docstring). Returns the
    FullRefinement of the :class:`SplineModel`."""
    cells = default_cells(obs.image_size) if cells is None else cells
    m0 = _field_start(obs, rf, cells, smooth)
    return refine(obs, m0, rf.K, rf.rvecs, rf.tvecs, **refine_options)


def _fold_energies(vb, A_pen, b_pen, fold_of, n_folds):
    """Each view's held-out energy (V,) px^2 and the training energy px^2 from the view blocks
    ``vb`` plus the dense normal equations of the penalty (and prior) ``(A_pen, b_pen)``."""
    S_v, b_v = vb.S, vb.b
    S_all, b_all = S_v.sum(0) + A_pen, b_v.sum(0) + b_pen

    def solve(S, b):
        d = np.sqrt(np.maximum(np.diagonal(S, axis1=-2, axis2=-1), 1e-300))
        A = S / (d[..., :, None] * d[..., None, :])
        return -np.linalg.solve(A, (b / d)[..., None])[..., 0] / d

    D_all = solve(S_all, b_all)
    train = float(np.sum(vb.e + 2 * b_v @ D_all + np.einsum("i,vij,j->v", D_all, S_v, D_all)))
    held = np.empty(len(S_v))
    step = max(1, FOLD_ENTRIES // S_all.size)  # folds at a time: each holds a field-sized matrix
    for k0 in range(0, n_folds, step):
        ks = range(k0, min(k0 + step, n_folds))
        S_f = np.stack([S_all - S_v[fold_of == k].sum(0) for k in ks])
        b_f = np.stack([b_all - b_v[fold_of == k].sum(0) for k in ks])
        sel = (fold_of >= k0) & (fold_of < k0 + step)
        D_k = solve(S_f, b_f)[fold_of[sel] - k0]
        held[sel] = (vb.e[sel] + 2 * np.einsum("vi,vi->v", b_v[sel], D_k)
                     + np.einsum("vi,vij,vj->v", D_k, S_v[sel], D_k))
    return np.maximum(held, 0.0), max(train, 0.0)


def heldout_field(obs, rf, smooths=SMOOTH_LADDER):
    """Leave-one-view-out held-out energies of the field fitted in ``rf`` (its model a
    :class:`SplineModel`), second order about that fit, for each smoothness weight in
    ``smooths``: {smooth: (heldout (V,) px^2, train px^2)}."""
    m = rf.model
    c = dict(m.config)
    if not c.get("free_base"):  # the base's coefficients refitted without each view too (else they leak it)
        c["free_base"] = True
        m = SplineModel(np.concatenate([c["base_coeffs"], m.coeffs]), centre=m.centre, scale=m.scale, **c)
    vb = chunked_view_blocks(obs, m, rf)  # chunked over the views, as the selection's
    names = vb.names
    K = rf.K
    x = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], m.theta])
    weight = (rf.diagnostics.get("centre_prior") or {}).get("weight") or 0.0
    Ap, bp = prior_terms(names, x, weight)
    fold_of, n_folds = view_folds(len(obs))
    out = {}
    for s in smooths:
        E = SplineModel(m.coeffs, centre=m.centre, scale=m.scale, **dict(m.config, smooth=s)).penalty_matrix()
        Ef = np.zeros((len(E), len(names)))
        Ef[:, 4:] = E
        r = Ef @ x
        out[s] = _fold_energies(vb, Ap + Ef.T @ Ef, bp + Ef.T @ r, fold_of, n_folds)
    return out


def _base_heldout(obs, rf):
    """The base model's held-out energies per view, as the selection scores it."""
    fold_of, n_folds = view_folds(len(obs))
    m = rf.model
    scores = score_family(obs, rf, m.name, fold_of, n_folds, True)
    key = (m.name, tuple(sorted(m.config.items())))
    return scores[key].heldout_sse


def _compare(held, base_held, k_se, min_gain, n_corners):
    """Is ``held`` (per-view held-out energies) better than ``base_held`` by ``k_se`` standard
    errors of the per-view differences, ``min_gain`` of the held-out RMS and ``min_gain /
    MIN_FIELD_GAIN * MIN_FIELD_GAIN_PX`` px? -> (bool, gain px^2, SE px^2)."""
    d = held - base_held
    se = sum_se(d)
    r_field, r_base = np.sqrt(held.sum() / n_corners), np.sqrt(base_held.sum() / n_corners)
    ok = (d.sum() < -k_se * se and r_field <= (1 - min_gain) * r_base
          and r_base - r_field >= min_gain / MIN_FIELD_GAIN * MIN_FIELD_GAIN_PX)
    return bool(ok), float(-d.sum()), se


def try_residual_field(obs, rf, *, cells=None, force=False, **refine_options):
    """Fit a residual field on top of the base fit ``rf`` and decide whether to keep it.

    Kept (or always, with ``force``) when its held-out reprojection energy (leave-one-view-out,
    the best of :data:`SMOOTH_LADDER`, refitted at that weight) is lower than the base's by more
    than ``K_SE`` standard errors of the per-view differences and its held-out RMS by
    :data:`MIN_FIELD_GAIN` (and :data:`MIN_FIELD_GAIN_PX`), and it is one-to-one over the image. Not forced, the field is first
    scored at its closed-form start (the same second-order scores: the field is linear in its
    coefficients) and fitted in full only when that start looks better by half the margin, so a
    lens the parametric model fits costs one linear solve. Fewer than ``MIN_CV_VIEWS`` views or
    fewer than :data:`MIN_RESIDUALS_PER_COEFF` residuals per coefficient: not tried. Returns ``(refinement, row)``: the kept refinement (``rf`` when not kept) and the
    selection table's row for the field (a dict)."""
    V = len(obs)
    n_corners = sum(v.count for v in obs.views)
    cells = default_cells(obs.image_size) if cells is None else tuple(cells)
    base = rf.model
    row = {"model": f"spline {cells[0]}x{cells[1]} on {describe(base.name, base.config)}", "family": "spline",
           "config": {"cells": list(cells), "base": base.name, "smooth": DEFAULT_SMOOTH}, "heldout_rms_px": None,
           "train_rms_px": None, "coefficients": 2 * (cells[0] + 3) * (cells[1] + 3), "one_to_one": None,
           "fitted": False, "chosen": False, "kept_by_auto": False}
    with_cv = V >= MIN_CV_VIEWS
    if not with_cv and not force:
        row["note"] = f"not tried: {V} views are too few for cross-validation (it needs {MIN_CV_VIEWS})"
        return rf, row
    if 2 * n_corners < MIN_RESIDUALS_PER_COEFF * row["coefficients"] and not force:
        row["note"] = (f"not tried: {n_corners} corners are too few for its {row['coefficients']} coefficients "
                       f"(it needs {MIN_RESIDUALS_PER_COEFF} residuals per coefficient)")
        return rf, row

    def rms(e):
        return float(np.sqrt(e.sum() / n_corners))
    smooth = DEFAULT_SMOOTH
    base_held = None
    pre_ok = False
    pairs = _ideal_corners(obs, rf.K, rf.rvecs, rf.tvecs)  # the closed forms' (observed, ideal) corners
    if not force:
        try:
            gain = _training_gain(obs, rf, cells, pairs)
        except (EstimationError, np.linalg.LinAlgError) as e:
            row["note"] = f"its fit failed: {e}"
            return rf, row
        row["training_gain"] = gain
        if gain < MIN_FIELD_GAIN / GATE_SAFETY:
            row["note"] = (f"not tried further: fitted to the base fit's ideal corners (poses fixed, the least smooth "
                           f"field) it lowers their RMS by {gain:.2%}, too little for the {MIN_FIELD_GAIN:.0%} held-out "
                           f"gain it needs")
            return rf, row
    try:
        start = FullRefinement(_field_start(obs, rf, cells, smooth, pairs), rf.K, rf.rvecs, rf.tvecs,
                               rf.diagnostics)
        if with_cv:
            scores = heldout_field(obs, start)
            smooth = min(scores, key=lambda s: scores[s][0].sum())
            base_held = _base_heldout(obs, rf)
            row["base_heldout_rms_px"] = rms(base_held)
            pre_ok, gain, se = _compare(scores[smooth][0], base_held, 0.0, MIN_FIELD_GAIN / 2, n_corners)
            if not force and not pre_ok:
                row["config"]["smooth"] = smooth
                row.update(heldout_rms_px=rms(scores[smooth][0]), train_rms_px=float(np.sqrt(
                    scores[smooth][1] / n_corners)), heldout_gain_px2=gain, heldout_gain_se_px2=se,
                    note="scored to second order at its closed-form start: held-out views not predicted better "
                         "than by the parametric model")
                return rf, row
        rf_s = fit_residual_field(obs, rf, cells=cells, smooth=smooth, **refine_options)
    except (EstimationError, np.linalg.LinAlgError) as e:
        row["note"] = f"its fit failed: {e}"
        return rf, row
    row["coefficients"] = len(rf_s.model.param_names)
    row["config"]["smooth"] = smooth
    row["fitted"] = True
    row["train_rms_px"] = float(rf_s.diagnostics["rms_px"])
    better = False
    if with_cv:
        try:
            held = heldout_field(obs, rf_s, (smooth,))[smooth][0]
            row["heldout_rms_px"] = rms(held)
            better, gain, se = _compare(held, base_held, K_SE, MIN_FIELD_GAIN, n_corners)
            row.update(heldout_gain_px2=gain, heldout_gain_se_px2=se)
        except (EstimationError, np.linalg.LinAlgError) as e:
            row["note"] = f"its cross-validation failed: {e}"
    one = check_one_to_one(rf_s.model, obs.image_size, observed=obs.corners().reshape(-1, 2))
    row["one_to_one"] = bool(one.ok)
    if not one.ok:
        row["rejected"] = one.reason
    row["kept_by_auto"] = bool(pre_ok and better and one.ok)  # what residual="auto" decides (also when forced)
    keep = force or row["kept_by_auto"]
    if force:
        row["note"] = "forced (residual=\"spline\")"
    elif not better and row["heldout_rms_px"] is not None:
        row["note"] = (f"held-out views are not predicted better than by the parametric model by {K_SE:g} standard "
                       f"error and {MIN_FIELD_GAIN:.0%}")
    row["chosen"] = keep
    return (rf_s if keep else rf), row
