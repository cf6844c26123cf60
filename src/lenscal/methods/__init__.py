"""Calibration methods behind one signature, ``method(obs, *, options...) -> Calibration``, in one
registry (:data:`METHODS`, :func:`calibrate`):

- ``hmldc`` (default): homography-constrained metric lens-distortion calibration (:mod:`.hmldc`);
- ``mldc``: the paper's method exactly (:mod:`.mldc`; eq. 12's correction in :mod:`.correction`);
- ``fccm``, ``nmldc``: the paper's baselines (:mod:`.fccm`, :mod:`.nmldc`).

Shared stages: :mod:`.fit` (eq. 15, eq. 16, the homography-constrained fit), :mod:`.refine` (the
full ML refinement), :mod:`.common` (start and finish), :mod:`.validate` (the one input check).
"""
from .fccm import FCCM_VARIANTS, fccm
from .hmldc import hmldc
from .mldc import mldc
from .nmldc import nmldc
from .registry import BASELINES, METHOD_SUMMARIES, METHODS, calibrate, check_method_options, resolve_method

__all__ = ["METHODS", "METHOD_SUMMARIES", "BASELINES", "FCCM_VARIANTS", "calibrate", "resolve_method",
           "check_method_options", "hmldc", "mldc", "fccm", "nmldc"]
