"""Calibration methods behind one signature: ``method(obs, **options) -> Calibration``.

- ``hmldc`` (default): homography-constrained metric lens-distortion calibration. Distortion
  first, from the board's metric structure and no intrinsics: per view the ideal corners are
  exactly ``H_j p``; the distortion (+ its own centre) and all ``H_j`` are fitted jointly by the
  reprojection error in the distorted image; then Zhang on the undistorted corners; then, with
  ``refine="full"``, a joint refinement of K, poses and distortion.
- ``mldc``: the paper's method exactly (eq. 12 point correction, eq. 15 closed form, eq. 16 LM,
  then Zhang). Eq. 12 is ill-posed (see :mod:`lenscal.correction`), so this leaves residual
  distortion even on noise-free data; it is kept to reproduce the paper.
"""
from __future__ import annotations

import time

import numpy as np

from .calibration import Calibration
from .models import DistortionModel, PolynomialModel, make_model
from .errors import EstimationError, InputError, InsufficientDataError
from .fit import fit_closed_form, fit_homography_constrained, fit_pairs, theta_uncertainty
from .observations import Observations
from .estimation.pinhole import apply_homography, calibrate_from_homographies, fit_homographies_dlt

__all__ = ["METHODS", "calibrate", "hmldc", "mldc", "initial_model"]


def _model_options(obs, model, radial, tangential, prism, scale):
    if model != "polynomial":
        raise InputError(f"this method fits the paper's polynomial model; got model={model!r}")
    w, h = obs.image_size
    if scale is None or scale == "auto":
        scale = float(np.hypot(w, h)) / 2  # fixed image-based scale until a focal length is known
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        raise InputError(f"option `scale` must be a number of pixels or 'auto', got {scale!r}") from None
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"option `scale` must be positive, got {scale!r}")
    centre = ((w - 1) / 2.0, (h - 1) / 2.0)
    return make_model("polynomial", centre=centre, scale=scale, radial=radial, tangential=tangential,
                      prism=prism)


def _check_views(obs: Observations, need_views=3, need_points=6):
    if not isinstance(obs, Observations):
        raise InputError("`obs` must be lenscal.Observations")
    usable = [v for v in obs.views if v.count >= need_points]
    if len(usable) < need_views:
        raise InsufficientDataError(f"need at least {need_views} views with {need_points}+ corners each, "
                                    f"got {len(usable)}")
    if len(usable) < len(obs.views):
        bad = [v.name for v in obs.views if v.count < need_points]
        raise InsufficientDataError(f"view(s) {', '.join(bad)} have fewer than {need_points} corners; drop them")


def initial_model(q_views, p2, template: DistortionModel, *, rounds=2):
    """Closed-form start: alternate per-view homographies (linear DLT) fitted to the current
    undistorted corners and eq. 15 on the pairs (observed, H_j p), centre at the image centre."""
    m = template
    q_d = np.stack(q_views)
    flat = q_d.reshape(-1, 2)
    Hs = fit_homographies_dlt(p2, q_d)
    for _ in range(rounds):
        q_p = np.concatenate([apply_homography(H, p2) for H in Hs])
        m = fit_closed_form(flat, q_p, m)
        Hs = fit_homographies_dlt(p2, m.undistort(flat).reshape(q_d.shape))
    return m, list(Hs)


def _finish(obs, model, method, options, diagnostics, t0, *, homographies=None, refine=None, loss="linear",
            f_scale=1.0, fix_centre=False, centre_prior=None, centre_sigma=None):
    """Zhang on the undistorted corners (closed form from the fitted homographies when given, else
    from their DLT homographies; then ML on the ideal pixels), optional full refinement, then the
    Calibration."""
    p3 = obs.board.object_points()
    q_ideal = [model.undistort(v.corners) for v in obs.views]
    # before the full refinement Zhang's closed form is start enough (its own ML step would only
    # be redone there: same optimum, 8 % faster)
    pin = calibrate_from_homographies(q_ideal, p3, homographies, obs.image_size,
                                      max_iter=0 if refine == "full" else 50)
    K, rvecs, tvecs = pin.K, pin.rvecs, pin.tvecs
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and np.all(np.isfinite(model.coeffs))):
        raise EstimationError(f"{method}: the pinhole calibration on the undistorted corners failed "
                              f"(fx={K[0, 0]:.4g}, fy={K[1, 1]:.4g}); the distortion estimate is unusable")
    diagnostics["pinhole_rms_px"] = pin.rms
    if refine == "full":
        from .refine import refine_full
        q_views = [v.corners for v in obs.views]
        rf = refine_full(q_views, p3, model, K, rvecs, tvecs, image_size=obs.image_size, loss=loss, f_scale=f_scale,
                         fix_centre=fix_centre, centre_prior=centre_prior, centre_sigma=centre_sigma)
        model, K, rvecs, tvecs = rf.model, rf.K, rf.rvecs, rf.tvecs
        _record_refinement(diagnostics, rf, obs, fix_centre)
    if isinstance(model, PolynomialModel) and model.scale[0] == model.scale[1]:
        old = model
        model = model.rescaled(float(np.sqrt(K[0, 0] * K[1, 1])))  # coefficients on the focal length
        for u in (diagnostics.get("distortion_fit", {}).get("uncertainty"),
                  diagnostics.get("refine", {}).get("uncertainty")):
            if u is not None:
                _rescale_uncertainty(u, old, model)
    poses = {v.name: {"rvec": rvecs[j].tolist(), "tvec": tvecs[j].tolist()} for j, v in enumerate(obs.views)}
    diagnostics["seconds"] = time.perf_counter() - t0
    return Calibration(distortion=model, image_size=obs.image_size, camera_matrix=K, board=obs.board,
                       method=method, options=options, diagnostics=diagnostics, poses=poses)


def _record_refinement(diagnostics, rf, obs, fix_centre):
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
    barrier of :func:`lenscal.fit.centre_barrier` holds it), else None."""
    c, (w, h) = np.asarray(centre, float), image_size
    if min(c[0], c[1]) >= margin and c[0] <= w - 1 - margin and c[1] <= h - 1 - margin:
        return None
    return (f"distortion centre ({c[0]:.1f}, {c[1]:.1f}) is held at the image border: the data would move "
            f"it further out, so they barely determine it (narrow field of view, little distortion?); "
            f"fix_centre=True or a smaller centre_sigma pins it")


def _marginal(u: dict, names) -> dict:
    """The part of an uncertainty dict (:func:`lenscal.fit.theta_uncertainty`) for ``names``: the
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
    ML refinement of K, poses and distortion with its own centre (:func:`lenscal.refine.refine_full`),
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
    _check_views(obs)
    template = _model_options(obs, model, radial, tangential, prism, scale)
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
        return _finish(obs, m0, "hmldc", options, diag, t0, homographies=H0, refine="full", loss=loss,
                       f_scale=f_scale, fix_centre=fix_centre, centre_prior=prior, centre_sigma=centre_sigma)
    common = dict(image_size=obs.image_size, loss=loss, f_scale=f_scale, max_iter=max_iter)
    fit = fit_homography_constrained(q_views, p2, m0, H0, fix_centre=True, **common)
    stages = {"fixed_centre": _fit_summary(fit)}
    sigma_noise = np.sqrt(2 * fit.lm.cost / max(n_obs - fit.theta_free.size - 8 * len(obs.views), 1))
    prior = None
    if not fix_centre:
        prior = None if centre_sigma is None else (template.centre, sigma_noise / centre_sigma)
    if not fix_centre:
        fit = fit_homography_constrained(q_views, p2, fit.model, fit.homographies, fix_centre=False,
                                         centre_prior=prior, **common)
        stages["free_centre"] = _fit_summary(fit)
        # the fixed-centre residual also holds the model error of a wrong centre: re-estimate the
        # noise from the free fit, and refit if it was much smaller (noise-free or nearly so)
        sigma_free = np.sqrt(2 * fit.lm.cost / max(n_obs - fit.theta_free.size - 8 * len(obs.views), 1))
        if prior is not None and sigma_free < 0.5 * sigma_noise:
            sigma_noise = sigma_free
            prior = (template.centre, sigma_noise / centre_sigma)
            fit = fit_homography_constrained(q_views, p2, fit.model, fit.homographies, fix_centre=False,
                                             centre_prior=prior, **common)
            stages["free_centre_reweighted"] = _fit_summary(fit)
    m = fit.model
    n_par = fit.theta_free.size + 8 * len(obs.views)
    sigma2 = 2 * fit.lm.cost / max(n_obs - n_par, 1)
    names = [m.theta_names[i] for i in fit.theta_free]
    diag = {"distortion_fit": dict(_fit_summary(fit), view_rms_px=dict(zip(obs.names, fit.view_rms.tolist())),
                                   uncertainty=theta_uncertainty(fit.theta_normal, names, sigma2),
                                   scale_during_fit=float(template.scale[0]),
                                   noise_estimate_px=float(sigma_noise), centre_sigma_px=centre_sigma),
            "stages": stages, "initial": m0.params()}
    if not fit.lm.success:
        diag["warnings"] = [f"distortion fit did not converge: {fit.lm.message}"]
    return _finish(obs, m, "hmldc", options, diag, t0, homographies=fit.homographies)


def _fit_summary(fit) -> dict:
    return {"success": fit.lm.success, "status": fit.lm.status, "message": fit.lm.message,
            "iterations": fit.lm.nit, "cost": fit.lm.cost, "rms_px": fit.rms}


def mldc(obs: Observations, *, model="polynomial", radial=2, tangential=True, prism=False, fix_centre=False,
         scale="auto", max_iter=200, correction_max_iter=100, correction_max_move="auto") -> Calibration:
    """The paper's MLDC exactly: eq. 12 per view, eq. 15 (centre at the image centre), eq. 16 LM
    over coefficients and centre on all views' pairs, then Zhang on the undistorted corners.
    ``correction_max_move`` is eq. 12's stopping rule for corners that wander along its flat
    valley (see :func:`lenscal.correction.correct_points`; ours: the paper only asks for the zero
    nearest to the detected corners; None = run the LM to its end)."""
    from .correction import correct_points
    t0 = time.perf_counter()
    options = dict(model=model, radial=radial, tangential=tangential, prism=prism, fix_centre=fix_centre,
                   scale=scale, max_iter=max_iter, correction_max_iter=correction_max_iter,
                   correction_max_move=correction_max_move)
    _check_views(obs)
    template = _model_options(obs, model, radial, tangential, prism, scale)
    q_d, q_p, steps = [], [], {}
    for v in obs.views:
        c = correct_points(v.corners, obs.board, max_iter=correction_max_iter, max_move=correction_max_move)
        q_d.append(v.corners)
        q_p.append(c.q_corrected)
        steps[v.name] = {"success": c.success, "status": c.status, "iterations": c.iterations,
                         "cost": c.cost, "seconds": c.seconds, "moved_rms_px": c.moved_rms}
    q_d = np.concatenate(q_d)
    q_p = np.concatenate(q_p)
    m0 = fit_closed_form(q_d, q_p, template)
    m, res = fit_pairs(q_d, q_p, m0, fix_centre=fix_centre, image_size=obs.image_size, max_iter=max_iter)
    diag = {"correction": steps, "initial": m0.params(),
            "distortion_fit": {"success": res.success, "status": res.status, "message": res.message,
                               "iterations": res.nit, "cost": res.cost,
                               "rms_px": float(np.sqrt(2 * res.cost / max(np.isfinite(q_p).all(1).sum(), 1)))},
            "warnings": ["mldc follows the paper exactly: eq. 12 has many more exact solutions than the "
                         "board's homographies, so each view keeps its own projective warp and pixels of "
                         "residual distortion remain; use hmldc for accuracy"]}
    stopped = [n for n, s in steps.items() if s["status"] == "max_move"]
    if stopped:
        diag["warnings"].append(f"eq. 12 stopped by its corner-motion rule in {len(stopped)} of {len(steps)} views "
                                f"({', '.join(stopped)}): their corners were wandering along eq. 12's flat valley")
    return _finish(obs, m, "mldc", options, diag, t0)


METHODS = {"hmldc": hmldc, "mldc": mldc}


def _register_baselines():
    from .baselines import BASELINES
    METHODS.update(BASELINES)


_register_baselines()


def single_thread_blas():
    """Context manager limiting BLAS to one thread: our hot paths are many small products, which
    multi-threaded OpenBLAS slows down (2-3x measured on 2 cores under load)."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(1, user_api="blas")


def calibrate(obs: Observations, method: str = "hmldc", **options) -> Calibration:
    """Calibrate with ``method`` (see :data:`METHODS`); unknown method or option -> InputError.
    BLAS runs single-threaded during the calibration (see :func:`single_thread_blas`)."""
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    fn = METHODS[method]
    import inspect
    allowed = [p for p in inspect.signature(fn).parameters if p != "obs"]
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise InputError(f"unknown option(s) {', '.join(bad)} for method {method!r}; known: {', '.join(allowed)}")
    with single_thread_blas():
        return fn(obs, **options)
