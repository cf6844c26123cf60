"""Which of several models extrapolates best towards the image's edge (the selection's tie-break
on wide lenses).

Held-out views cannot rank what no view shows: two wide-angle models that predict held-out views
equally well (to 1e-4 px) can part by 10x beyond the boards, where a wide lens's distortion is
largest. This test asks the data directly: each model is refitted on the *inner* corners only
(those within :data:`INNER_QUANTILE` of the radii of all corners from the image centre), every
view posed from its own inner corners, and scored on the *outer* corners it never saw: the
reprojection error in the distorted image of corners beyond the fitted radius, i.e. how well the
model continues its own fit outward. Per view, so that standard errors compare models as the
cross-validation does.
"""
from __future__ import annotations

import numpy as np

from ..errors import EstimationError
from ..estimation.pinhole import project_views
from ..observations import Observations, View
from .common import refine

__all__ = ["INNER_QUANTILE", "MIN_OUTER_VIEWS", "outer_energies", "split_inner_outer"]

INNER_QUANTILE = 0.75  # the fit sees the corners within this quantile of the radii; the rest are scored
MIN_OUTER_VIEWS = 4    # views with outer corners (and enough inner ones to be posed) the test needs
MIN_INNER_CORNERS = 8  # a view is posed from at least this many inner corners


def split_inner_outer(obs: Observations, quantile: float = INNER_QUANTILE):
    """``(inner Observations, outer (V, N) bool mask, kept view indices)``: the corners within the
    ``quantile`` of the radii from the image centre (the others NaN), over the views with at least
    :data:`MIN_INNER_CORNERS` inner corners; the outer mask over those views."""
    w, h = obs.image_size
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    Q = np.stack([v.corners for v in obs.views])  # (V, N, 2)
    ok = np.all(np.isfinite(Q), axis=2)
    r = np.where(ok, np.hypot(Q[..., 0] - c[0], Q[..., 1] - c[1]), np.nan)
    cut = float(np.nanquantile(r, quantile))
    inner = ok & (r <= cut)
    keep = np.flatnonzero(inner.sum(1) >= MIN_INNER_CORNERS)
    views = []
    for j in keep:
        q = Q[j].copy()
        q[~inner[j]] = np.nan
        views.append(View(obs.views[j].name, q))
    outer = (ok & ~inner)[keep]
    return Observations(obs.image_size, obs.board, views), outer, keep


def outer_energies(obs: Observations, refinements, refine_options, quantile: float = INNER_QUANTILE):
    """Each refinement's (FullRefinement of ``obs``) extrapolation score: refitted on the inner
    corners (started from its own fit), the outer corners' squared reprojection errors summed per
    view, px^2. Returns ``(scores, n_outer)``: a list of (V',) arrays (None for a model whose
    inner refit fails), over the same views for every model, and the number of outer corners;
    None when fewer than :data:`MIN_OUTER_VIEWS` views have outer corners."""
    inner_obs, outer, keep = split_inner_outer(obs, quantile)
    has_outer = outer.any(1)
    if has_outer.sum() < MIN_OUTER_VIEWS:
        return None
    p3 = obs.board.object_points()
    Q = np.stack([obs.views[j].corners for j in keep])
    v_idx, c_idx = np.nonzero(outer)
    starts = np.concatenate([[0], np.cumsum(outer.sum(1))])
    out = []
    for rf in refinements:
        try:
            fit = refine(inner_obs, rf.model, rf.K, np.asarray(rf.rvecs)[keep], np.asarray(rf.tvecs)[keep],
                         **refine_options)
            ideal, _, _ = project_views(p3[c_idx], starts, fit.K, fit.rvecs, fit.tvecs, jacobian=False)
            with np.errstate(over="ignore", invalid="ignore"):
                q = fit.model.distort(ideal)
            e = np.sum((q - Q[v_idx, c_idx]) ** 2, axis=1)
            e = np.where(np.isfinite(e), e, np.inf)  # beyond the model's reach: as bad as can be
            out.append(np.bincount(v_idx, weights=e, minlength=len(keep))[has_outer])
        except (EstimationError, np.linalg.LinAlgError):
            out.append(None)
    return out, int(outer.sum())
