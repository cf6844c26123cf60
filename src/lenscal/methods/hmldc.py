"""``hmldc`` (the default): homography-constrained metric lens-distortion calibration.

Distortion first, from the board's metric structure and no intrinsics: per view the ideal corners
are exactly ``H_j p``; the distortion (+ its own centre) and all ``H_j`` are fitted jointly by the
reprojection error in the distorted image; then Zhang on the undistorted corners; then, with
``refine="full"``, a joint refinement of K, poses and distortion. See ``docs/hmldc.md``.
"""
from __future__ import annotations

import time

import numpy as np

from ..calibration import Calibration
from ..errors import EstimationError, InputError
from ..observations import Observations
from ..uncertainty import convex_hull
from .._checks import check_int
from ..models.one_to_one import check_one_to_one, field_of_view_warning
from .common import (add_field_uncertainty, chooses_model, finish, fit_full, fit_summary, initial_model,
                     model_config, model_template, pinhole_start, record_refinement)
from .common import refine as refine_stage
from .outliers import clean, outlier_list, threshold, without
from .select import BASE_MEMBER, check_support, describe, fit_from_anchor, select_model
from .spread import model_spread, spread_warning
from .fit import fit_homography_constrained, theta_uncertainty
from .validate import method_entry
from .exportable import FORMATS as EXPORT_FORMATS, final_check, restrict_selection

__all__ = ["hmldc"]


@method_entry
def hmldc(obs: Observations, *, model="auto", radial=None, tangential=None, prism=None, num=None, den=None,
          fix_centre=False, centre_sigma="auto", scale="auto", refine="full", loss="linear", f_scale=1.0,
          max_iter=200, outliers="reject", residual=None, residual_cells=None, exportable=None) -> Calibration:
    """Homography-constrained metric lens-distortion calibration (the default method).

    The distortion first, from the board's metric structure: the closed-form start (per-view
    homographies alternated with the family's linear fit, eq. 15 for the paper's polynomial),
    Zhang on the undistorted corners, then (``refine="full"``) the joint ML refinement of K, the
    poses and the distortion with its own centre in the distorted image; the centre under a
    Gaussian prior about the principal point whose weight follows the fit's own noise. With
    ``refine="none"`` the distortion stays in isolation: fitted jointly with one free homography
    per view, then Zhang. See ``docs/hmldc.md``.

    Parameters
    ----------
    model : str
        ``"auto"`` (default): the model chosen from the data among the polynomial, rational and
        fisheye families by cross-validated held-out error (:mod:`lenscal.methods.select`);
        ``"polynomial"``, ``"rational"``, ``"fisheye"``: that family, forced.
    radial, tangential, prism, num, den : optional
        The family's configuration; setting any forces the model (the polynomial, or the rational
        family with ``num``/``den``), the others keep the family's defaults (polynomial: radial 2
        with tangential, as the paper). ``radial`` 0-6 (polynomial) or 0-4 (fisheye).
    fix_centre : bool
        The distortion centre fixed at the image centre.
    centre_sigma : float, "auto" or None
        Std of the centre's prior, px ("auto" = 2 % of the image diagonal; None = pure ML).
    scale : float or "auto"
        Normalisation px during the fit ("auto" = half the diagonal; a polynomial result is
        re-expressed on the focal length).
    refine : "full" or "none"
        ``"none"`` with ``model="auto"`` fits the paper's polynomial (no selection).
    loss, f_scale : str, float
        Robust loss ("linear", "huber", "cauchy") on corner residuals and its scale, px.
    max_iter : int
        Iteration limit of every LM stage.
    outliers : "reject" or "keep"
        "reject" (default): corners whose residual exceeds k robust standard deviations of their
        view (k = 4.5, more for more than ~1250 corners: :func:`lenscal.methods.outliers.threshold`)
        are set aside (iteratively, :mod:`lenscal.methods.outliers`) and named in
        ``diagnostics["outliers"]``; "keep": every corner counts.
    residual : None, "none", "spline" or "auto"
        A smooth residual field (tensor cubic B-spline over the image, :mod:`lenscal.methods.residual`)
        on top of the chosen or forced model: "spline" always, "auto" when leave-one-view-out
        held-out views are predicted better by more than one standard error and 2 % and it is
        one-to-one (listed in ``diagnostics["model_selection"]``), "none" never; None (default):
        "auto" when the model is chosen from the data, ``exportable`` is None and
        :data:`FIELD_BY_DEFAULT`, else none.
    residual_cells : (nx, ny) or None
        The field's grid (None: 8 cells along u, about square).
    exportable : None, "opencv" or "ros"
        The model chosen among those the format's file reproduces faithfully (inside the boards'
        hull to 0.1 px RMS and 0.5 px max, :mod:`lenscal.methods.exportable`; no residual field);
        with a forced model, a warning when the format does not carry it.
    """
    t0 = time.perf_counter()
    options = dict(model=model, radial=radial, tangential=tangential, prism=prism, num=num, den=den,
                   fix_centre=fix_centre, centre_sigma=centre_sigma, scale=scale, refine=refine, loss=loss,
                   f_scale=f_scale, max_iter=max_iter, outliers=outliers, residual=residual,
                   residual_cells=residual_cells, exportable=exportable)
    if exportable not in (None,) + EXPORT_FORMATS:
        raise InputError(f"option `exportable` must be None, 'opencv' or 'ros', got {exportable!r}")
    if exportable is not None and residual in ("spline", "auto"):
        raise InputError(f"option `exportable` and residual={residual!r} exclude each other: no OpenCV or ROS model "
                         f"carries the residual field")
    if refine not in ("none", "full", None):
        raise InputError(f"option `refine` must be 'none' or 'full', got {refine!r}")
    if residual not in (None, "none", "spline", "auto"):
        raise InputError(f"option `residual` must be None, 'none', 'spline' or 'auto', got {residual!r}")
    if residual in ("spline", "auto") and refine != "full":
        raise InputError("option `residual` needs refine='full'")
    if exportable is not None and refine != "full":
        raise InputError("option `exportable` needs refine='full'")
    if outliers not in ("reject", "keep"):
        raise InputError(f"option `outliers` must be 'reject' or 'keep', got {outliers!r}")
    check_int(max_iter, "option `max_iter`", 1)
    w, h = obs.image_size
    if centre_sigma == "auto":
        centre_sigma = 0.02 * float(np.hypot(w, h))
    elif centre_sigma is not None:
        try:
            centre_sigma = float(centre_sigma)
        except (TypeError, ValueError):
            raise InputError(f"option `centre_sigma` must be a number of pixels, 'auto' or None, "
                             f"got {centre_sigma!r}") from None
        if not (np.isfinite(centre_sigma) and centre_sigma > 0):
            raise InputError(f"option `centre_sigma` must be positive, got {centre_sigma!r}")
    given = dict(radial=radial, tangential=tangential, prism=prism, num=num, den=den)
    auto = chooses_model(dict(given, model=model, refine=refine))
    if not auto:
        family = model if model != "auto" else ("rational" if (num is not None or den is not None) else "polynomial")
        family, config = model_config(family, given)
        template = model_template(obs, family, config, scale)
    if refine == "none":
        return _homography_constrained(obs, template, options, t0, fix_centre=fix_centre, centre_sigma=centre_sigma,
                                       loss=loss, f_scale=f_scale, max_iter=max_iter)
    ro = dict(loss=loss, f_scale=f_scale, fix_centre=fix_centre, centre_sigma=centre_sigma, max_iter=max_iter)
    diag = {"stages": {}, "distortion_fit": {"stage": "refine", "centre_sigma_px": centre_sigma,
                                             "scale_during_fit": None}}
    observed = obs.corners().reshape(-1, 2)
    reject = outliers == "reject"

    def refit(obs_in, rf):
        return refine_stage(obs_in, rf.model, rf.K, rf.rvecs, rf.tvecs, **ro)
    mask = None
    if auto:
        base_config = dict(BASE_MEMBER["polynomial"])
        base_template = model_template(obs, "polynomial", base_config, scale)
        if reject:  # the outliers first, with the paper's model: they must not steer the choice
            rf0, mask, dist = clean(obs, lambda: fit_full(obs, base_template, **ro)[0], refit)
        else:
            rf0 = fit_full(obs, base_template, **ro)[0]
        obs_in = without(obs, mask) if mask is not None and mask.any() else obs
        sel = select_model(obs_in, scale=scale, refine_options=ro, base=(base_config, rf0))
        if exportable is not None:
            sel, record = restrict_selection(obs_in, sel, exportable, refine_options=ro, scale=scale)
        rf = sel.refinement
        if reject:  # and again with the chosen model
            rf, mask, dist = clean(obs, lambda: rf, refit, mask=mask)
        diag["model_selection"] = sel.table(sum(v.count for v in obs_in.views))
        # the selection's dense check holds unless the outliers changed the fit (its corners are obs_in's)
        one = sel.chosen.one_to_one if rf is sel.refinement else \
            check_one_to_one(rf.model, obs.image_size, observed=without(obs, mask).corners().reshape(-1, 2))
        warnings = list(sel.notes)
        if exportable is not None:
            if rf is not sel.refinement and record["found"]:  # the outliers moved the fit: the file is of this one
                record["final"], warning = final_check(without(obs, mask), rf, exportable, sel.chosen.name)
                warnings.extend(w for w in [warning] if w)
            diag["model_selection"]["exportable"] = record
    else:
        def fit_forced():
            return fit_forced_model(obs, family, config, template, scale, ro)
        if reject:
            rf, mask, dist = clean(obs, fit_forced, refit)
        else:
            rf = fit_forced()
        one = check_one_to_one(rf.model, obs.image_size, observed=observed)
        warnings = [] if one.ok else [f"the {describe(family, config)} model is not one-to-one over the image: "
                                      f"{one.reason}; undistorted images and points there are wrong"]
        support = check_support(obs if mask is None else without(obs, mask), rf, family, config)
        if support:
            warnings.append(support)
        if exportable is not None:
            _, warning = final_check(obs if mask is None else without(obs, mask), rf, exportable,
                                     f"forced {describe(family, config)}")
            if warning:
                warnings.append(warning + "; without the model options the choice is among the models it carries")
    field = residual if residual in ("spline", "auto") else ("auto" if residual is None and auto and FIELD_BY_DEFAULT
                                                             and exportable is None else None)
    obs_fit = obs if mask is None or not mask.any() else without(obs, mask)  # the inliers
    hull = convex_hull(obs_fit.corners().reshape(-1, 2))  # for the spread and the field uncertainty
    if auto:  # about the parametric choice, before a residual field: its tied members tie with it
        spread = model_spread(rf.model, {c.name: c.fitted.model for c in sel.tied}, obs.image_size, hull=hull)
        diag["model_selection"]["spread"] = dict(spread, about=sel.chosen.name)
        warnings.extend(w for w in [spread_warning(diag["model_selection"]["spread"])] if w)
    if field is not None:
        rf, one = _residual_field(obs_fit, rf, one, diag, field, residual_cells, ro)
    if reject:
        listed = outlier_list(obs, mask, dist)
        diag["outliers"] = listed
        if listed:
            n_all = sum(v.count for v in obs.views)
            w0 = listed[0]
            warnings.append(f"{len(listed)} of {n_all} corners ({len(listed) / n_all:.2%}) set aside as outliers "
                            f"(residual above {threshold(n_all):.2f} robust standard deviations of their view; the "
                            f"worst: view {w0['view']} corner {w0['corner']}, {w0['residual_px']:.2f} px); "
                            f"`outliers=\"keep\"` keeps them")
        obs = without(obs, mask) if mask.any() else obs
    diag["one_to_one"] = one.to_dict()
    warnings.extend(w for w in [field_of_view_warning(one)] if w)
    diag["distortion_fit"]["scale_during_fit"] = float(rf.model.scale[0])
    if warnings:
        diag["warnings"] = warnings
    record_refinement(diag, rf, obs, fix_centre)
    return add_field_uncertainty(finish(obs, rf.model, rf.K, rf.rvecs, rf.tvecs, "hmldc", options, diag, t0), obs,
                                 hull=hull)


def _residual_field(obs, rf, one, diag, residual, cells, ro):
    """The residual field on top of ``rf`` (:func:`lenscal.methods.residual.try_residual_field`),
    its row added to the selection table; returns the refinement and its one-to-one check."""
    from .residual import try_residual_field
    rf2, row = try_residual_field(obs, rf, cells=cells, force=residual == "spline", **ro)
    if "model_selection" not in diag:  # a forced model: the table holds it and the field
        name = describe(rf.model.name, rf.model.config)
        base = {"model": name, "family": rf.model.name, "config": dict(rf.model.config),
                "coefficients": len(rf.model.param_names), "heldout_rms_px": row.get("base_heldout_rms_px"),
                "train_rms_px": float(rf.diagnostics["rms_px"]), "one_to_one": bool(one.ok), "fitted": True,
                "chosen": True}
        diag["model_selection"] = {"criterion": "forced model, then the residual field by leave-one-view-out "
                                                "cross-validation", "chosen": name, "family": rf.model.name,
                                   "config": dict(rf.model.config), "candidates": [base], "notes": []}
    sel = diag["model_selection"]
    for r in sel["candidates"]:
        r["chosen"] = r["chosen"] and rf2 is rf
    sel["candidates"].append(row)
    if rf2 is rf:
        return rf, one
    sel.update(chosen=row["model"], family="spline", config=dict(row["config"]))
    return rf2, check_one_to_one(rf2.model, obs.image_size, observed=obs.corners().reshape(-1, 2))


FIELD_BY_DEFAULT = True  # the automatic choice also tries the residual field (residual=None)
ANCHOR_MEMBER = {"radial": 4, "tangential": True, "prism": False}  # the polynomial start of a forced wide family


def fit_forced_model(obs, family, config, template, scale, refine_options):
    """A forced model's full refinement: the polynomial from its closed form; a wide family
    (rational, fisheye) from a polynomial anchor (radial 4, :func:`fit_from_anchor`, as the
    selection starts it), from its own closed form only if that fails. From the closed form alone a
    fisheye of radial order 3-4 ends in a far worse minimum on a division lens (field error 37 px
    vs 0.25 from the anchor, ``simulate("division", 0.3, rng=0)``)."""
    if family != "polynomial":
        try:
            anchor = fit_full(obs, model_template(obs, "polynomial", ANCHOR_MEMBER, scale), **refine_options)[0]
            return fit_from_anchor(obs, family, config, anchor, scale=scale, **refine_options)
        except EstimationError:
            pass
    return fit_full(obs, template, **refine_options)[0]


def _homography_constrained(obs, template, options, t0, *, fix_centre, centre_sigma, loss, f_scale, max_iter):
    """``refine="none"``: the distortion in isolation, fitted jointly with one free homography per
    view in the distorted image, first with the centre fixed, then (unless ``fix_centre``) free
    under the prior of ``centre_sigma`` px about the image centre, weighted by the fixed-centre
    fit's noise; then Zhang on the undistorted corners."""
    p2 = obs.board.object_points()[:, :2]
    q_views = [v.corners for v in obs.views]
    m0, H0 = initial_model(q_views, p2, template)
    n_obs = 2 * sum(v.count for v in obs.views)
    common = dict(image_size=obs.image_size, loss=loss, f_scale=f_scale, max_iter=max_iter)
    fit = fit_homography_constrained(q_views, p2, m0, H0, fix_centre=True, **common)
    stages = {"fixed_centre": fit_summary(fit)}
    sigma_noise = np.sqrt(2 * fit.lm.cost / max(n_obs - fit.theta_free.size - 8 * len(obs.views), 1))
    prior = None
    if not fix_centre:
        prior = None if centre_sigma is None else (template.centre, sigma_noise / centre_sigma)
    if not fix_centre:
        fit = fit_homography_constrained(q_views, p2, fit.model, fit.homographies, fix_centre=False,
                                         centre_prior=prior, **common)
        stages["free_centre"] = fit_summary(fit)
        # the fixed-centre residual also holds the model error of a wrong centre: re-estimate the
        # noise from the free fit, and refit if it was much smaller (noise-free or nearly so)
        sigma_free = np.sqrt(2 * fit.lm.cost / max(n_obs - fit.theta_free.size - 8 * len(obs.views), 1))
        if prior is not None and sigma_free < 0.5 * sigma_noise:
            sigma_noise = sigma_free
            prior = (template.centre, sigma_noise / centre_sigma)
            fit = fit_homography_constrained(q_views, p2, fit.model, fit.homographies, fix_centre=False,
                                             centre_prior=prior, **common)
            stages["free_centre_reweighted"] = fit_summary(fit)
    m = fit.model
    n_par = fit.theta_free.size + 8 * len(obs.views)
    sigma2 = 2 * fit.lm.cost / max(n_obs - n_par, 1)
    names = [m.theta_names[i] for i in fit.theta_free]
    diag = {"distortion_fit": dict(fit_summary(fit), view_rms_px=dict(zip(obs.names, fit.view_rms.tolist())),
                                   uncertainty=theta_uncertainty(fit.theta_normal, names, sigma2),
                                   scale_during_fit=float(template.scale[0]),
                                   noise_estimate_px=float(sigma_noise), centre_sigma_px=centre_sigma),
            "stages": stages, "initial": m0.params()}
    if not fit.lm.success:
        diag["warnings"] = [f"distortion fit did not converge: {fit.lm.message}"]
    pin = pinhole_start(obs, m, fit.homographies, ml_iterations=50)
    diag["pinhole_rms_px"] = pin.rms
    return add_field_uncertainty(finish(obs, m, pin.K, pin.rvecs, pin.tvecs, "hmldc", options, diag, t0), obs)
