"""The one input check of every calibration method: the options by keyword and known to the
method, the observations of the right type with enough views and corners.

:func:`method_entry` wraps a method function ``fn(obs, *, options...) -> Calibration`` so that
called directly or through :func:`lenscal.methods.calibrate` it refuses the same inputs with the
same errors: an unknown option or a positional one -> :class:`~lenscal.errors.InputError`
naming it; too few usable views -> :class:`~lenscal.errors.InsufficientDataError` (bad input,
exit 2 on the command line, and an estimation limit) for every method alike; a corner outside
the image -> InputError naming the view and the corner.

Views that carry no homography (corners all coincident or on one line) and duplicates of an
earlier view (the same corners) are set aside by :func:`screen_views`: never fitted, each named
in a warning of the result (``diagnostics["warnings"]``, ``diagnostics["set_aside_views"]``).
Too few distinct views left -> InsufficientDataError saying why.
"""
from __future__ import annotations

import functools
import inspect

import numpy as np

from ..errors import InputError, InsufficientDataError
from ..observations import Observations, check_in_image

__all__ = ["method_entry", "check_views", "screen_views", "set_aside_warnings", "method_options", "MIN_VIEWS", "MIN_CORNERS",
           "SPREAD_TOLERANCE", "DUPLICATE_TOLERANCE"]

MIN_VIEWS = 3      # Zhang's closed form with a free principal point needs 3 views
MIN_CORNERS = 6    # a homography needs 4 points; 6 leave it over-determined
SPREAD_TOLERANCE = 1e-3     # the corners' rms spread across their best line, relative to the image diagonal
DUPLICATE_TOLERANCE = 1e-6  # two views alike within this (relative to the image diagonal) are duplicates


def method_options(fn) -> list[str]:
    """The option names of method ``fn`` (its keyword-only parameters)."""
    fn = getattr(fn, "__wrapped__", fn)
    return [name for name, p in inspect.signature(fn).parameters.items() if p.kind == p.KEYWORD_ONLY]


def _spread(obs) -> np.ndarray:
    """(V, 2) rms spread of each view's corners along and across their principal axes, px (the
    singular values of the centred corner coordinates over sqrt(count))."""
    C = obs.corners()
    ok = np.all(np.isfinite(C), axis=2)
    n = np.maximum(ok.sum(1), 1)
    X = np.where(ok[..., None], C, 0.0)
    mean = X.sum(1) / n[:, None]
    D = np.where(ok[..., None], X - mean[:, None], 0.0)
    cov = np.einsum("vni,vnj->vij", D, D) / n[:, None, None]
    ev = np.linalg.eigvalsh(cov)[:, ::-1]
    return np.sqrt(np.clip(ev, 0.0, None))


def screen_views(obs) -> tuple[Observations, dict]:
    """The views of ``obs`` that can be fitted, and ``{name: reason}`` of those set aside: corners
    (nearly) coincident or collinear (rms spread across their line below ``SPREAD_TOLERANCE`` of
    the image diagonal: no homography), or a duplicate of an earlier view (the same corners
    detected, within ``DUPLICATE_TOLERANCE`` of the diagonal). ``obs`` itself when none is."""
    kept, dropped, _ = _screen(obs)
    return kept, dropped


def _screen(obs):
    """:func:`screen_views`, and ``{twin name: [names of its duplicates]}``."""
    diag = float(np.hypot(*obs.image_size))
    spread = _spread(obs)
    C = obs.corners()
    ok = np.all(np.isfinite(C), axis=2)
    # a duplicate's corners are within the tolerance of its twin's, so are their means: only views
    # with as many corners and means that close are compared corner by corner (750 views: 0.1 s, not 8)
    count = ok.sum(1)
    mean = np.where(ok[..., None], C, 0.0).sum(1) / np.maximum(count, 1)[:, None]
    dropped, kept, twins = {}, [], {}
    for j, v in enumerate(obs.views):
        s_along, s_across = spread[j]
        if s_along < SPREAD_TOLERANCE * diag:
            dropped[v.name] = (f"its {v.count} corners coincide (spread {s_along:.3g} px): no homography")
            continue
        if s_across < SPREAD_TOLERANCE * diag:
            dropped[v.name] = (f"its {v.count} corners lie on one line (spread across it {s_across:.3g} px): "
                               f"no homography")
            continue
        k = np.array(kept, dtype=int)
        k = k[(count[k] == count[j]) & np.all(np.abs(mean[k] - mean[j]) <= 1.001 * DUPLICATE_TOLERANCE * diag,
                                                      axis=1)]
        if k.size:
            same = np.all(ok[k] == ok[j], axis=1)
            d = np.where(ok[j][None, :, None], np.abs(C[k] - C[j]), 0.0).max(axis=(1, 2))
            twin = np.flatnonzero(same & (d <= DUPLICATE_TOLERANCE * diag))
            if twin.size:
                first = obs.views[k[twin[0]]].name
                dropped[v.name] = f"a duplicate of view {first} (the same corners)"
                twins.setdefault(first, []).append(v.name)
                continue
        kept.append(j)
    if not dropped:
        return obs, {}, {}
    return obs.subset(kept), dropped, twins


def _why_too_few(dropped, twins) -> str:
    """'12 duplicates of view a; 1 with coincident or collinear corners (b)' for the refusal."""
    parts = [f"{len(n)} duplicate{'s' if len(n) > 1 else ''} of view {t}" for t, n in twins.items()]
    duplicates = {n for names in twins.values() for n in names}
    other = [name for name in dropped if name not in duplicates]
    if other:
        parts.append(f"{len(other)} with coincident or collinear corners ({', '.join(other)})")
    return "; ".join(parts)


def check_views(obs, need_views: int = MIN_VIEWS, need_points: int = MIN_CORNERS) -> tuple[Observations, dict]:
    """``obs`` must be :class:`~lenscal.observations.Observations` with at least ``need_views``
    views, each with ``need_points`` corners or more, every corner inside the image, and
    ``need_views`` of them distinct and not degenerate. Returns :func:`screen_views` ``(obs)``."""
    if not isinstance(obs, Observations):
        raise InputError(f"`obs` must be lenscal.Observations, got {type(obs).__name__}")
    check_in_image(obs)
    usable = [v for v in obs.views if v.count >= need_points]
    if len(usable) < need_views:
        raise InsufficientDataError(f"need at least {need_views} views with {need_points}+ corners each, "
                                    f"got {len(usable)}")
    if len(usable) < len(obs.views):
        bad = [v.name for v in obs.views if v.count < need_points]
        raise InsufficientDataError(f"view(s) {', '.join(bad)} have fewer than {need_points} corners; drop them")
    kept, dropped, twins = _screen(obs)
    if len(kept) < need_views:
        raise InsufficientDataError(f"need at least {need_views} distinct views with {need_points}+ corners "
                                    f"each, not on one line; {len(obs)} given, {len(kept)} distinct: "
                                    f"{_why_too_few(dropped, twins)}")
    return kept, dropped


def set_aside_warnings(dropped: dict) -> list[str]:
    """One warning per view set aside by :func:`screen_views`, naming it."""
    return [f"view {name} set aside (not fitted): {why}" for name, why in dropped.items()]


def method_entry(fn):
    """Decorator: options by keyword only and known to ``fn``, then :func:`check_views`."""
    allowed = method_options(fn)

    @functools.wraps(fn)
    def wrapper(obs, *args, **options):
        if args:
            raise InputError(f"{fn.__name__} takes its options by keyword only")
        bad = sorted(set(options) - set(allowed))
        if bad:
            raise InputError(f"unknown option(s) {', '.join(bad)} for method {fn.__name__!r}; "
                             f"known: {', '.join(allowed)}")
        kept, dropped = check_views(obs)
        calib = fn(kept, **options)
        if dropped:
            diag = calib.diagnostics
            diag["warnings"] = set_aside_warnings(dropped) + list(diag.get("warnings", []))
            diag["set_aside_views"] = dict(dropped)
        return calib

    return wrapper
