"""The one input check of every calibration method: the options by keyword and known to the
method, the observations of the right type with enough views and corners.

:func:`method_entry` wraps a method function ``fn(obs, *, options...) -> Calibration`` so that
called directly or through :func:`lenscal.methods.calibrate` it refuses the same inputs with the
same errors: an unknown option or a positional one -> :class:`~lenscal.errors.InputError`
naming it; too few usable views -> :class:`~lenscal.errors.InsufficientDataError` (bad input,
exit 2 on the command line, and an estimation limit) for every method alike.
"""
from __future__ import annotations

import functools
import inspect

from ..errors import InputError, InsufficientDataError
from ..observations import Observations

__all__ = ["method_entry", "check_views", "method_options", "MIN_VIEWS", "MIN_CORNERS"]

MIN_VIEWS = 3      # Zhang's closed form with a free principal point needs 3 views
MIN_CORNERS = 6    # a homography needs 4 points; 6 leave it over-determined


def method_options(fn) -> list[str]:
    """The option names of method ``fn`` (its keyword-only parameters)."""
    fn = getattr(fn, "__wrapped__", fn)
    return [name for name, p in inspect.signature(fn).parameters.items() if p.kind == p.KEYWORD_ONLY]


def check_views(obs, need_views: int = MIN_VIEWS, need_points: int = MIN_CORNERS) -> None:
    """``obs`` must be :class:`~lenscal.observations.Observations` with at least ``need_views``
    views, each with ``need_points`` corners or more."""
    if not isinstance(obs, Observations):
        raise InputError(f"`obs` must be lenscal.Observations, got {type(obs).__name__}")
    usable = [v for v in obs.views if v.count >= need_points]
    if len(usable) < need_views:
        raise InsufficientDataError(f"need at least {need_views} views with {need_points}+ corners each, "
                                    f"got {len(usable)}")
    if len(usable) < len(obs.views):
        bad = [v.name for v in obs.views if v.count < need_points]
        raise InsufficientDataError(f"view(s) {', '.join(bad)} have fewer than {need_points} corners; drop them")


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
        check_views(obs)
        return fn(obs, **options)

    return wrapper
