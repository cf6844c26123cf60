"""Lens-distortion models: one registry, one contract, one module per family.

Every model maps pixels to pixels, ``q_out = c + S g((q_in - c) / S)``, closed form in one
direction (``closed_form``: "undistort" or "distort"), the other direction by the shared Newton
solver (:func:`lenscal.models.base.invert`). ``theta`` = coefficients then the centre (u0, v0).

Registered families (:data:`MODELS`):

- ``polynomial`` (:class:`PolynomialModel`): the paper's model, closed form distorted -> ideal.
- ``opencv`` (:class:`OpenCVModel`): OpenCV's model, closed form ideal -> distorted.
- ``rational`` (:class:`RationalModel`): ``x N(r^2)/D(r^2)`` (division model included) plus the
  paper's tangential/prism terms, closed form distorted -> ideal.
- ``fisheye`` (:class:`FisheyeModel`): inverse Kannala-Brandt, ``x/r tan(m theta(r))/m`` with an
  angle polynomial ``theta(r)`` and ``m = S/f``, closed form distorted -> ideal; beyond ~100 degrees.
- ``kannala_brandt`` (:class:`KannalaBrandtModel`): ``cv2.fisheye``'s model, closed form ideal -> distorted.
- ``spline`` (:class:`SplineModel`): a fitted undistort-direction model (its coefficients fixed in the
  configuration) plus a tensor cubic B-spline residual field over the image, closed form distorted -> ideal.

Adding a family (the recipe):

1. A module ``lenscal/models/<family>.py`` with a subclass of :class:`DistortionModel` that sets
   ``name`` (the registry key, also written in ``lenscal.model/1`` files) and ``closed_form``,
   validates its options in ``_check_config`` (return the normalised config dict; errors name
   the option), defines ``param_names`` from the config and implements ``_g(x, level)``: the
   closed-form map in normalised coordinates with ``dg/dx`` and ``dg/dcoeffs``. Zero coefficients
   should be the identity where the family allows it.
2. Override :meth:`DistortionModel.closed_form_coeffs` when the family's start is not a linear
   least-squares fit of its linearisation about zero (e.g. a rational model, linear after
   multiplying out its denominator).
3. For the fast first-order refinement, :meth:`DistortionModel.forward_xy` (component-major) has
   a generic implementation; override it when a vectorised one pays (or subclass
   :class:`lenscal.models._component.ComponentMajorModel` and write the map once, component-major,
   in ``_parts_xy``: ``forward``, ``forward_dq``, ``forward_xy`` and ``_g`` come from it).
4. Add the class to :data:`MODELS` below. The contract tests (``tests/test_models.py``) run over
   the registry: identity, round trips, Jacobians against finite differences, serialisation.
"""
from __future__ import annotations

from ..errors import InputError
from .base import DistortionModel, InverseResult, invert
from .fisheye import FisheyeModel
from .kannala_brandt import KannalaBrandtModel
from .opencv import OpenCVModel
from .polynomial import PolynomialModel
from .rational import RationalModel
from .spline import SplineModel

__all__ = ["DistortionModel", "PolynomialModel", "OpenCVModel", "RationalModel", "FisheyeModel", "KannalaBrandtModel", "SplineModel",
           "MODELS", "make_model", "model_from_dict", "invert", "InverseResult"]

MODELS: dict[str, type[DistortionModel]] = {m.name: m for m in (PolynomialModel, RationalModel, FisheyeModel, OpenCVModel,
                                                                 KannalaBrandtModel, SplineModel)}


def make_model(name: str, *, centre, scale, coeffs=None, **config) -> DistortionModel:
    """A model from the registry by ``name`` with its options (unknown name/option -> InputError)."""
    if not isinstance(name, str) or name not in MODELS:
        raise InputError(f"unknown distortion model {name!r}; known: {', '.join(MODELS)}")
    cls = MODELS[name]
    try:
        return cls(coeffs, centre=centre, scale=scale, **config)
    except TypeError as e:
        raise InputError(f"bad option for the {name} model: {e}") from None


def model_from_dict(d) -> DistortionModel:
    """Inverse of :meth:`DistortionModel.to_dict`."""
    if not isinstance(d, dict) or "name" not in d:
        raise InputError("distortion model must be an object with `name`, `config`, `params`, `centre`, `scale`")
    for key in ("params", "centre", "scale"):
        if key not in d:
            raise InputError(f"distortion model is missing `{key}`")
    name = d["name"]
    config = d.get("config", {})
    if not isinstance(config, dict):
        raise InputError("distortion model `config` must be an object")
    probe = make_model(name, centre=d["centre"], scale=d["scale"], **config)
    params = d["params"]
    if not isinstance(params, dict) or set(params) != set(probe.param_names):
        raise InputError(f"distortion model `params` must have exactly {', '.join(probe.param_names)}")
    coeffs = [params[k] for k in probe.param_names]
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in coeffs):
        raise InputError("distortion model `params` must be numbers")
    return probe.with_coeffs(coeffs)
