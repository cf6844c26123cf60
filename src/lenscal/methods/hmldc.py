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
from ..errors import InputError
from ..observations import Observations
from .common import finish, fit_summary, initial_model, model_template
from .fit import fit_homography_constrained, theta_uncertainty
from .validate import method_entry

__all__ = ["hmldc"]


@method_entry
def hmldc(obs: Observations, *, model="polynomial", radial=2, tangential=True, prism=False,
          fix_centre=False, centre_sigma="auto", scale="auto", refine="full", loss="linear", f_scale=1.0,
          max_iter=200) -> Calibration:
    """Homography-constrained metric lens-distortion calibration (the default method).

    Stages: closed-form start (:func:`initial_model`: per-view homographies and eq. 15, centre at
    the image centre). With ``refine="none"``: the joint ML fit of the coefficients and one
    homography per view in the distorted image, first with the centre fixed, then (unless
    ``fix_centre``) with the centre free under a Gaussian prior of ``centre_sigma`` px about the
    image centre ("auto" = 2 % of the image diagonal, 16 px at 640x480; None = no prior, pure ML),
    weighted by the noise of the fixed-centre fit; then Zhang on the undistorted corners.
    With ``refine="full"`` (default): Zhang on the closed-form undistorted corners, then the joint
    ML refinement of K, poses and distortion with its own centre (:func:`lenscal.methods.refine.refine_full`),
    the prior about the principal point, its weight following the fit's own noise (so it vanishes
    on noise-free data). A shared K and 6-DOF poses constrain the ideal image more than free
    homographies; on held-out views of the paper's simulation it is better at every level and
    noise tried (see the README), and the homography stage before it would only be a start: the
    refinement reaches the same optimum from the closed form (equal or lower cost, tested).

    Options: ``radial`` 0-6, ``tangential``, ``prism``, ``fix_centre``, ``centre_sigma``, ``scale``
    (normalisation px during the fit, "auto" = half-diagonal; the result is re-expressed on the
    focal length), ``refine`` "full" (default) or "none", robust ``loss`` ("linear", "huber", "cauchy") with
    ``f_scale`` px, ``max_iter``.
    """
    t0 = time.perf_counter()
    options = dict(model=model, radial=radial, tangential=tangential, prism=prism, fix_centre=fix_centre,
                   centre_sigma=centre_sigma, scale=scale, refine=refine, loss=loss, f_scale=f_scale,
                   max_iter=max_iter)
    if refine not in ("none", "full", None):
        raise InputError(f"option `refine` must be 'none' or 'full', got {refine!r}")
    template = model_template(obs, model, radial, tangential, prism, scale)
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
    p2 = obs.board.object_points()[:, :2]
    q_views = [v.corners for v in obs.views]
    m0, H0 = initial_model(q_views, p2, template)
    n_obs = 2 * sum(v.count for v in obs.views)
    if refine == "full":
        # the full refinement estimates everything jointly, the centre under a prior about the
        # principal point that follows the fit's own noise; a homography-constrained fit first
        # would only give it a start, and the closed form + Zhang is start enough (same optimum)
        prior = None if (fix_centre or centre_sigma is None) else (template.centre, 0.0)
        diag = {"initial": m0.params(), "stages": {},
                "distortion_fit": {"stage": "refine", "centre_sigma_px": centre_sigma,
                                   "scale_during_fit": float(template.scale[0])}}
        return finish(obs, m0, "hmldc", options, diag, t0, homographies=H0, refine="full", loss=loss,
                       f_scale=f_scale, fix_centre=fix_centre, centre_prior=prior, centre_sigma=centre_sigma)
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
    return finish(obs, m, "hmldc", options, diag, t0, homographies=fit.homographies)
