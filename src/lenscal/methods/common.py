"""Stages shared by the metric methods: the model to fit, the closed-form start, Zhang on the
undistorted corners, the full refinement, and the finish (the Calibration with its diagnostics
and warnings).
"""
from __future__ import annotations

import time

import numpy as np

from ..calibration import Calibration
from ..errors import EstimationError, InputError
from ..estimation.pinhole import apply_homography, calibrate_from_homographies, fit_homographies_dlt
from ..models import DistortionModel, PolynomialModel, make_model
from ..uncertainty import extrapolation_warning, field_uncertainty, unavailable
from .fit import fit_closed_form

__all__ = ["FAMILY_DEFAULTS", "model_config", "model_template", "initial_model", "pinhole_start", "refine",
           "fit_full", "finish", "record_refinement", "centre_border_warning", "fit_summary", "add_field_uncertainty",
           "chooses_model"]


FAMILY_DEFAULTS = {
    # the configuration of each family's model when only the family is named
    "polynomial": {"radial": 2, "tangential": True, "prism": False},   # the paper's model
    "rational": {"num": 1, "den": 2, "tangential": True, "prism": False},
    "fisheye": {"radial": 3, "tangential": False},
}


def model_config(model, given) -> tuple[str, dict]:
    """The family and configuration of a forced model: ``model`` a family name of
    :data:`FAMILY_DEFAULTS`, ``given`` the options the user set (None = not set); an option the
    family does not take -> InputError naming it."""
    if model not in FAMILY_DEFAULTS:
        raise InputError(f"option `model` must be 'auto' or one of {', '.join(FAMILY_DEFAULTS)}, got {model!r}")
    config = dict(FAMILY_DEFAULTS[model])
    for k, v in given.items():
        if v is None:
            continue
        if k not in config:
            takes = ", ".join(f"`{c}`" for c in config)
            raise InputError(f"option `{k}` does not apply to the {model} model (it takes {takes})")
        config[k] = v
    return model, config


def model_template(obs, family, config, scale):
    """The model to fit: ``family`` with ``config``, centre at the image centre, normalisation
    ``scale`` px ("auto" = half the image diagonal, a fixed image-based scale until a focal length
    is known), zero coefficients."""
    w, h = obs.image_size
    if scale is None or scale == "auto":
        scale = float(np.hypot(w, h)) / 2
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        raise InputError(f"option `scale` must be a number of pixels or 'auto', got {scale!r}") from None
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"option `scale` must be positive, got {scale!r}")
    centre = ((w - 1) / 2.0, (h - 1) / 2.0)
    return make_model(family, centre=centre, scale=scale, **config)


def initial_model(q_views, p2, template: DistortionModel, *, rounds=2):
    """Closed-form start: alternate per-view homographies (linear DLT) fitted to the current
    undistorted corners and the family's linear fit (eq. 15 for the paper's polynomial) on the
    pairs (observed, H_j p), centre at the template's. A family whose linear fit leaves an observed
    corner outside its domain (a rational model's pole, a fisheye's 90 degrees) starts instead
    from the ideal corners of a polynomial start (radial 3). Returns the model and the homographies."""
    q_d = np.stack(q_views)
    flat = q_d.reshape(-1, 2)
    seen = np.all(np.isfinite(flat), 1)
    m = template
    Hs = fit_homographies_dlt(p2, q_d)
    for _ in range(rounds):
        q_p = np.concatenate([apply_homography(H, p2) for H in Hs])
        m = fit_closed_form(flat, q_p, m)
        u = m.undistort(flat)
        if not np.all(np.isfinite(u[seen])):
            if isinstance(template, PolynomialModel):
                raise EstimationError("the closed-form start cannot undistort every corner")
            anchor, Hs = initial_model(q_views, p2, make_model("polynomial", centre=template.centre,
                                                               scale=template.scale, radial=3, tangential=True))
            m = fit_closed_form(flat[seen], anchor.undistort(flat[seen]), template)
            u = m.undistort(flat)
            if not np.all(np.isfinite(u[seen])):
                raise EstimationError(f"the {template.name} model cannot undistort every corner from its start "
                                      f"(a corner beyond its field of view)")
        Hs = fit_homographies_dlt(p2, u.reshape(q_d.shape))
    return m, list(Hs)


def pinhole_start(obs, model, homographies=None, *, ml_iterations=0):
    """Zhang on the corners undistorted by ``model``: the closed form from ``homographies`` (board ->
    ideal px per view) when given, else from the DLT homographies of the undistorted corners;
    then ``ml_iterations`` of ML on the ideal pixels (0: the closed form only, as the start of the
    full refinement). A failed or non-positive K -> EstimationError."""
    p3 = obs.board.object_points()
    q_ideal = [model.undistort(v.corners) for v in obs.views]
    pin = calibrate_from_homographies(q_ideal, p3, homographies, obs.image_size, max_iter=ml_iterations)
    K = pin.K
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and np.all(np.isfinite(model.coeffs))):
        raise EstimationError(f"the pinhole calibration on the undistorted corners failed (fx={K[0, 0]:.4g}, "
                              f"fy={K[1, 1]:.4g}); the distortion estimate is unusable")
    return pin


def refine(obs, model, K, rvecs, tvecs, *, loss="linear", f_scale=1.0, fix_centre=False, centre_sigma=None,
           max_iter=100):
    """The full ML refinement (:func:`lenscal.methods.refine.refine_full`) of ``model``, K and the
    poses on ``obs``, the distortion centre under the prior of ``centre_sigma`` px about the
    principal point (None: no prior), its weight following the fit's own noise."""
    from .refine import refine_full
    prior = None if (fix_centre or centre_sigma is None) else (model.centre, 0.0)
    return refine_full([v.corners for v in obs.views], obs.board.object_points(), model, K, rvecs, tvecs,
                       image_size=obs.image_size, loss=loss, f_scale=f_scale, fix_centre=fix_centre,
                       centre_prior=prior, centre_sigma=centre_sigma, max_iter=max_iter)


def fit_full(obs, template, **refine_options):
    """``template`` fitted on ``obs`` from scratch: the closed-form start (:func:`initial_model`),
    Zhang's closed form, then :func:`refine`. Returns ``(FullRefinement, closed-form model)``."""
    p2 = obs.board.object_points()[:, :2]
    m0, H0 = initial_model([v.corners for v in obs.views], p2, template)
    pin = pinhole_start(obs, m0, H0)
    return refine(obs, m0, pin.K, pin.rvecs, pin.tvecs, **refine_options), m0


def finish(obs, model, K, rvecs, tvecs, method, options, diagnostics, t0) -> Calibration:
    """The Calibration: the polynomial's coefficients re-expressed on the focal length (its
    uncertainty with them), the poses by view name, the seconds spent."""
    if isinstance(model, PolynomialModel) and model.scale[0] == model.scale[1]:
        old = model
        model = model.rescaled(float(np.sqrt(K[0, 0] * K[1, 1])))
        for u in (diagnostics.get("distortion_fit", {}).get("uncertainty"),
                  diagnostics.get("refine", {}).get("uncertainty"),
                  diagnostics.get("distortion_fit", {}).get("uncertainty_view_noise"),
                  diagnostics.get("refine", {}).get("uncertainty_view_noise"),
                  diagnostics.get("distortion_fit", {}).get("uncertainty_view_cluster"),
                  diagnostics.get("refine", {}).get("uncertainty_view_cluster")):
            if u is not None:
                _rescale_uncertainty(u, old, model)
    poses = {v.name: {"rvec": rvecs[j].tolist(), "tvec": tvecs[j].tolist()} for j, v in enumerate(obs.views)}
    diagnostics["seconds"] = time.perf_counter() - t0
    return Calibration(distortion=model, image_size=obs.image_size, camera_matrix=K, board=obs.board,
                       method=method, options=options, diagnostics=diagnostics, poses=poses)


def add_field_uncertainty(calib: Calibration, obs, *, hull=None) -> Calibration:
    """``calib`` with ``diagnostics["field_uncertainty"]`` (:func:`lenscal.uncertainty.field_uncertainty`):
    the fit's covariance of the distortion propagated to the ideal image up to a homography, over
    the whole image and inside the hull of the corners of ``obs`` (the inliers fitted; ``hull``:
    that hull when already computed); its seconds in ``seconds``; a warning when the noise leaves
    the distortion beyond the boards undecided (:func:`lenscal.uncertainty.extrapolation_warning`).
    When it cannot be computed: every number None and the reason in ``unavailable``."""
    t = time.perf_counter()
    try:
        cov = calib.theta_covariances()
        if not np.all(np.isfinite(cov)):
            raise ValueError("the fit's covariance of the distortion is not finite (a degenerate fit)")
        fu = field_uncertainty(calib.distortion, cov, calib.image_size, corners=obs.corners().reshape(-1, 2),
                               hull=hull)
    except (InputError, np.linalg.LinAlgError, ValueError) as e:
        calib.diagnostics["field_uncertainty"] = unavailable(e)
        return calib
    fu["seconds"] = time.perf_counter() - t
    calib.diagnostics["field_uncertainty"] = fu
    warning = extrapolation_warning(fu)
    if warning:
        calib.diagnostics.setdefault("warnings", []).append(warning)
    return calib


def record_refinement(diagnostics, rf, obs, fix_centre):
    """Store the full refinement's diagnostics; when the distortion was fitted there (hmldc's
    default path, ``distortion_fit["stage"] == "refine"``) also as ``distortion_fit``, with the
    distortion's marginal uncertainty; warnings for a centre held at the border, no convergence,
    or views that fit far worse than the rest."""
    d = rf.diagnostics
    diagnostics["refine"] = d
    warnings = [] if fix_centre else [centre_border_warning(rf.model.centre, obs.image_size)]
    fit = diagnostics.get("distortion_fit")
    if isinstance(fit, dict) and fit.get("stage") == "refine":
        fit.update({k: d[k] for k in ("success", "status", "message", "iterations", "cost", "rms_px")},
                   view_rms_px=dict(zip(obs.names, d["view_rms_px"])), noise_estimate_px=d["noise_px"],
                   uncertainty=_marginal(d["uncertainty"], rf.model.theta_names))
        if "uncertainty_view_noise" in d:
            fit["uncertainty_view_noise"] = _marginal(d["uncertainty_view_noise"], rf.model.theta_names)
        if "uncertainty_view_cluster" in d:
            fit["uncertainty_view_cluster"] = _marginal(d["uncertainty_view_cluster"], rf.model.theta_names)
        if not d["success"]:
            warnings.append(f"distortion fit did not converge: {d['message']}")
    # a view fitting far worse than the rest (RMS over 4x the median view's and over 0.5 px; the
    # real data sets here stay below 2.7x): a degenerate or misdetected view
    typical = float(np.median(d["view_rms_px"]))
    bad = [f"{name} ({rms:.2f} px)" for name, rms in zip(obs.names, d["view_rms_px"])
           if rms > max(4 * typical, 0.5)]
    if bad:
        warnings.append(f"views fitting far worse than the rest (median view {typical:.2f} px): "
                        f"{', '.join(bad)}; check their corners or drop them")
    diagnostics.setdefault("warnings", []).extend(w for w in warnings if w)
    if not diagnostics["warnings"]:
        del diagnostics["warnings"]


def centre_border_warning(centre, image_size, margin=1.0):
    """The warning for a distortion centre within ``margin`` px of the image border (where the
    barrier of :func:`lenscal.methods.fit.centre_barrier` holds it), else None."""
    c, (w, h) = np.asarray(centre, float), image_size
    if min(c[0], c[1]) >= margin and c[0] <= w - 1 - margin and c[1] <= h - 1 - margin:
        return None
    return (f"distortion centre ({c[0]:.1f}, {c[1]:.1f}) is held at the image border: the data would move "
            f"it further out, so they barely determine it (narrow field of view, little distortion?); "
            f"fix_centre=True or a smaller centre_sigma pins it")


def _marginal(u: dict, names) -> dict:
    """The part of an uncertainty dict (:func:`lenscal.methods.fit.theta_uncertainty`) for ``names``: the
    marginal standard deviations and correlations (K and poses integrated out, not fixed); the
    condition number stays that of the whole problem."""
    idx = [u["names"].index(n) for n in names if n in u["names"]]
    corr = np.asarray(u["correlation"])[np.ix_(idx, idx)]
    return dict(u, names=[u["names"][i] for i in idx], std=[u["std"][i] for i in idx], correlation=corr.tolist(),
                marginal_of="refine")


def _rescale_uncertainty(u: dict, old: PolynomialModel, new: PolynomialModel) -> None:
    """Express the standard deviations of ``u`` on ``new``'s scale (correlations are unchanged)."""
    f = new.scale[0] / old.scale[0]
    std = list(u["std"])
    for i, name in enumerate(u["names"]):
        if name.startswith("k") and name[1:].isdigit():
            std[i] = float(std[i] * f ** (2 * int(name[1:])))
        elif name[0] in "ps" and name[1:].isdigit():
            std[i] = float(std[i] * f)
    u["std"] = std
    u["scale_px"] = float(new.scale[0])


def fit_summary(fit) -> dict:
    return {"success": fit.lm.success, "status": fit.lm.status, "message": fit.lm.message,
            "iterations": fit.lm.nit, "cost": fit.lm.cost, "rms_px": fit.rms}


def chooses_model(options) -> bool:
    """Does hmldc with ``options`` (its keyword arguments, e.g. a Calibration's ``options``) choose
    the model from the data: ``model="auto"``, no model option set, the full refinement?"""
    return (options.get("model", "auto") == "auto" and options.get("refine", "full") == "full"
            and all(options.get(k) is None for k in ("radial", "tangential", "prism", "num", "den")))
