"""The one registry of calibration methods, used by :func:`calibrate`, the cross-validation, the
experiments and the command line.

Every method is ``fn(obs, *, options...) -> Calibration`` wrapped by
:func:`lenscal.methods.validate.method_entry` (the same input checks for all of them).
"""
from __future__ import annotations

from .._runtime import single_thread_blas
from ..calibration import Calibration
from ..errors import InputError
from ..observations import Observations
from .fccm import fccm
from .hmldc import hmldc
from .mldc import mldc
from .nmldc import nmldc
from .validate import method_options

__all__ = ["METHODS", "METHOD_SUMMARIES", "BASELINES", "calibrate", "resolve_method", "check_method_options"]

METHODS = {"hmldc": hmldc, "mldc": mldc, "fccm": fccm, "nmldc": nmldc}
METHOD_SUMMARIES = {
    "hmldc": "homography-constrained metric calibration (default; well posed)",
    "mldc": "the paper's method exactly (its step 1 is ill-posed: pixels of residual distortion)",
    "fccm": "baseline: OpenCV's full calibration (Zhang with distortion)",
    "nmldc": "baseline: non-metric straight-line distortion, then Zhang",
}
BASELINES = {"fccm": fccm, "nmldc": nmldc}


def resolve_method(method):
    """``(name, fn)`` for a registered name or a callable ``fn(obs, **options) -> Calibration``."""
    if callable(method):
        return getattr(method, "__name__", "method"), method
    if not isinstance(method, str) or method not in METHODS:
        raise InputError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    return method, METHODS[method]


def check_method_options(name, fn, options) -> None:
    """Unknown options of a registered method -> InputError naming them (before any work)."""
    allowed = method_options(fn)
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise InputError(f"unknown option(s) {', '.join(bad)} for method {name!r}; known: {', '.join(allowed)}")


def calibrate(obs: Observations, method: str = "hmldc", **options) -> Calibration:
    """Calibrate a camera: the lens distortion first, then the pinhole model.

    Parameters
    ----------
    obs : Observations
        Corners of the board in every view (pixels, NaN = not detected).
    method : str
        A name of :data:`METHODS`: ``"hmldc"`` (default), ``"mldc"``, ``"fccm"``, ``"nmldc"``.
    **options
        The method's options (see each method's docstring), e.g. ``radial=3`` for hmldc.

    Returns
    -------
    Calibration
        The distortion model, ``K``, the training poses and the fit's diagnostics.

    Raises
    ------
    InputError
        Unknown method or option, bad option value, observations of the wrong type.
    InsufficientDataError
        Too few views or corners (fewer than 3 views with 6+ corners each).
    EstimationError
        The estimation failed (degenerate geometry, no convergence where required).

    BLAS runs single-threaded during the calibration (many small products; see
    :mod:`lenscal._runtime`).
    """
    name, fn = resolve_method(method)
    if isinstance(method, str):
        check_method_options(name, fn, options)
    with single_thread_blas():
        return fn(obs, **options)
