"""Gross outliers among the corners: found from the residuals of a fit, set aside, named.

A corner is an outlier when its residual in the distorted image (observed minus re-projected
through K, its view's pose and the distortion) exceeds :func:`threshold` robust standard deviations
of its view. The scale is robust (the residuals' median, as a Rayleigh distribution's: a few gross
errors do not inflate it), per view (the noise grows with the board's tilt) and never below half
of the scale of all views (a view of few corners). With Gaussian noise a 2-D residual exceeds k
standard deviations with probability exp(-k^2/2): 4e-5 at 4.5, so that a fixed 4.5 would set aside
0.7 inliers of 15 views of 1120 corners and 34 of a 750-view file. The threshold grows with the
number of corners instead, so that clean data lose ``FALSE_ALARMS`` corners in expectation
whatever their size (4.5 up to ~1250 corners, 5.05 at 16 800, 5.8 at 840 000).

:func:`clean` iterates: fit, flag every corner (set aside ones included, so that a corner wrongly
flagged while the fit was pulled by the outliers comes back), refit without the flagged ones,
until the set is stable. Least squares stays the estimator (the maximum-likelihood fit of the
inliers); the outliers only leave the data.
"""
from __future__ import annotations

import numpy as np

from ..estimation.pinhole import project_views
from ..observations import Observations, View

__all__ = ["K_SIGMA", "FALSE_ALARMS", "threshold", "MAX_ROUNDS", "residuals", "flag", "without", "clean",
           "outlier_list", "outlier_mask"]

K_SIGMA = 4.5        # the least threshold, robust standard deviations
FALSE_ALARMS = 0.05  # inliers (Gaussian noise) a data set loses in expectation
MAX_ROUNDS = 4
RAYLEIGH_MEDIAN = float(np.sqrt(2 * np.log(2)))  # median of |r| / sigma for a 2-D Gaussian residual


def threshold(n_corners: int) -> float:
    """The outlier threshold (robust standard deviations) for ``n_corners`` corners: the k at which
    their expected count beyond k sigma, ``n exp(-k^2/2)``, is ``FALSE_ALARMS``, never below
    ``K_SIGMA``."""
    return max(K_SIGMA, float(np.sqrt(2 * np.log(max(n_corners, 1) / FALSE_ALARMS))))


def residuals(obs: Observations, model, K, rvecs, tvecs) -> np.ndarray:
    """Distances (V, N) px between every observed corner of ``obs`` and its re-projection
    ``distort(K [R|t] p)``; NaN where the corner is missing or the distortion cannot be solved."""
    p3 = obs.board.object_points()
    V, N = len(obs), len(p3)
    q_ideal, _, _ = project_views(np.tile(p3, (V, 1)), np.arange(V + 1) * N, np.asarray(K, float),
                                  np.asarray(rvecs, float), np.asarray(tvecs, float), jacobian=False)
    q = obs.corners().reshape(-1, 2)
    # Newton from the observed corner (a fraction of a pixel from the answer for an inlier), then
    # from the ideal point where that did not converge (a gross outlier far off, a missing corner)
    q_d = model.distort(q_ideal, q0=q)
    again = ~np.all(np.isfinite(q_d), 1) & np.all(np.isfinite(q_ideal), 1)
    if again.any():
        q_d[again] = model.distort(q_ideal[again])
    d = q_d - q
    return np.hypot(d[:, 0], d[:, 1]).reshape(V, N)


def flag(dist: np.ndarray, k_sigma: float = K_SIGMA, keep=None) -> np.ndarray:
    """Outlier mask (V, N) of the residual distances ``dist`` (V, N): above ``k_sigma`` times the
    robust per-view scale (estimated on ``keep``, the current inliers, when given)."""
    ok = np.isfinite(dist) if keep is None else (np.isfinite(dist) & keep)
    med = np.array([np.median(row[m]) if m.any() else np.nan for row, m in zip(dist, ok)])
    sigma_v = med / RAYLEIGH_MEDIAN
    sigma_all = np.median(dist[ok]) / RAYLEIGH_MEDIAN if ok.any() else np.nan
    sigma = np.fmax(np.where(np.isfinite(sigma_v), sigma_v, sigma_all), 0.5 * sigma_all)
    with np.errstate(invalid="ignore"):
        return np.isfinite(dist) & (dist > k_sigma * sigma[:, None])


def without(obs: Observations, mask: np.ndarray) -> Observations:
    """``obs`` with the corners of ``mask`` (V, N) missing (NaN)."""
    views = []
    for v, m in zip(obs.views, mask):
        c = np.array(v.corners)
        c[m] = np.nan
        views.append(View(v.name, c))
    return Observations(obs.image_size, obs.board, views)


def clean(obs: Observations, fit, refit, *, mask=None, k_sigma: float | None = None, rounds: int = MAX_ROUNDS):
    """Fit, set the outliers aside and refit until the set is stable (``k_sigma`` None: the
    :func:`threshold` of ``obs``'s corners).

    ``fit()`` -> a FullRefinement of ``obs`` without the corners of ``mask`` (V, N) (none when
    None); ``refit(obs_in, rf)`` -> the FullRefinement of the inliers ``obs_in`` started from
    ``rf``. Returns ``(rf, mask (V, N), dist (V, N))``: the final fit (of the inliers), the
    outliers and every corner's residual distance px."""
    if k_sigma is None:
        k_sigma = threshold(sum(v.count for v in obs.views))
    rf = fit()
    mask = np.zeros((len(obs), obs.board.size), bool) if mask is None else np.array(mask, bool)
    dist = residuals(obs, rf.model, rf.K, rf.rvecs, rf.tvecs)
    for _ in range(rounds):
        new = flag(dist, k_sigma, keep=~mask)
        if np.array_equal(new, mask):
            break
        mask = new
        rf = refit(without(obs, mask), rf)
        dist = residuals(obs, rf.model, rf.K, rf.rvecs, rf.tvecs)
    return rf, mask, dist


def outlier_list(obs: Observations, mask: np.ndarray, dist: np.ndarray) -> list[dict]:
    """``[{"view": name, "corner": index, "residual_px": r}, ...]``, worst first."""
    v, i = np.nonzero(mask)
    rows = [{"view": obs.views[a].name, "corner": int(b), "residual_px": float(dist[a, b])} for a, b in zip(v, i)]
    return sorted(rows, key=lambda r: -r["residual_px"])


def outlier_mask(obs: Observations, listed) -> np.ndarray:
    """The mask (V, N) of ``obs`` of the corners ``listed`` as :func:`outlier_list` names them
    (views matched by name; views or corners not in ``obs`` are ignored)."""
    mask = np.zeros((len(obs), obs.board.size), bool)
    index = {n: i for i, n in enumerate(obs.names)}
    for row in listed or []:
        i, k = index.get(row.get("view")), row.get("corner")
        if i is not None and isinstance(k, int) and 0 <= k < obs.board.size:
            mask[i, k] = True
    return mask
