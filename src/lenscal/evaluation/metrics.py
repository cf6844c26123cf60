"""Accuracy metrics (paper section 5.1) of a :class:`~lenscal.calibration.Calibration` on
observations ``obs`` (usually test views the calibration never saw). Each says what it measures,
in which unit, and on which data:

- :func:`test_error` — e_d (eq. 17), mean distance in *distorted* pixels between the observed
  corners and the board re-projected through K + distortion, each view's pose estimated from its
  own corners with the calibrated model.
- :func:`nce` — Weng's normalized calibration error (eq. 18, with the z^2 of Weng 1992):
  back-projection error at the point's depth divided by the size of a pixel's digitisation noise
  at that depth (dimensionless; 1 = "as good as digitisation").
- :func:`straightness_error`, :func:`cross_ratio_error` — residual distortion without any pinhole
  model: how straight the undistorted rows/columns are (px) and how far their cross-ratios are
  from the board's (dimensionless).
- with the truth (simulation): :func:`parameter_errors` (and the field, :mod:`.field`).
- :func:`evaluate` bundles them as JSON data.

Every function checks that the observations fit the model (same board, same image size) and
raises :class:`~lenscal.errors.InputError` naming the mismatch otherwise.
"""
from __future__ import annotations

import cv2
import numpy as np

from .._io import jsonable
from ..calibration import Calibration
from ..errors import EstimationError, InputError
from ..estimation.pinhole import apply_homography, fit_homography, project_views, solve_pnp
from ..estimation.poses import refine_poses
from ..models import DistortionModel, PolynomialModel
from ..observations import Observations
from .field import field_errors
from .truth import as_truth, check_compatible, check_truth, need_K

__all__ = ["view_geometry", "test_error", "nce", "straightness_error", "cross_ratio_error", "parameter_errors",
           "evaluate", "NCE_MODES"]

NCE_MODES = ("pnp", "paper", "aligned")


def view_geometry(calib, obs, *, refine=True):
    """Per view: observed corners, ideal (undistorted) corners, the PnP pose on the ideal corners
    and (``refine``) the pose refined on the distorted reprojection error.

    Computed for all views at once: one undistortion of every corner; PnP as
    :func:`lenscal.estimation.pinhole.solve_pnp` (IPPE, then the ideal reprojection error minimised, here by
    the vectorised :func:`lenscal.estimation.poses.refine_poses`; a view where IPPE fails goes through ``solve_pnp``
    itself); the refinement on the distorted error by :func:`lenscal.estimation.poses.refine_poses` too (a view whose
    distortion cannot be solved at the re-projections of its PnP pose keeps that pose, unrefined,
    with ``refine_success`` False, as a per-view LM would). Share the result
    between metrics (their ``_geometry=``).
    """
    K = need_K(calib, "this metric")
    p3 = obs.board.object_points()
    views = list(obs.views)
    if not views:
        return []
    V, N = len(views), len(p3)
    q = np.stack([np.asarray(v.corners, float) for v in views])
    qi = calib.undistort(q.reshape(-1, 2)).reshape(V, N, 2)
    ok = np.all(np.isfinite(qi), 2)
    r0, t0, exact = np.zeros((V, 3)), np.zeros((V, 3)), np.zeros(V, bool)
    for j, v in enumerate(views):
        n_ok = int(ok[j].sum())
        if n_ok < 4:
            raise EstimationError(f"view {v.name!r}: only {n_ok} corners could be undistorted; PnP needs 4")
        good, rv, tv = cv2.solvePnP(p3[ok[j]], qi[j][ok[j]], K, None, flags=cv2.SOLVEPNP_IPPE)
        if not good:
            try:
                rv, tv = solve_pnp(qi[j], p3, K)
            except EstimationError as e:
                raise EstimationError(f"view {v.name!r}: {e}") from None
            exact[j] = True
        r0[j], t0[j] = np.ravel(rv), np.ravel(tv)
    rp, tp, _, bad, _ = refine_poses(None, K, p3, qi, ok, r0, t0)
    for j in np.flatnonzero(bad & ~exact):  # a board point behind the camera: OpenCV's own refinement
        rp[j], tp[j] = solve_pnp(qi[j], p3, K)
    rp[exact], tp[exact] = r0[exact], t0[exact]
    if refine:
        rr, tr, success, failed, qd = refine_poses(calib.distortion, K, p3, q, ok, rp, tp)
    out = []
    for j, v in enumerate(views):
        g = {"name": v.name, "q": q[j], "q_ideal": qi[j], "ok": ok[j], "pnp": (rp[j].copy(), tp[j].copy()),
             "refined": None, "refine_success": None, "q_reproj": None}
        if refine:
            if failed[j]:  # as the per-view LM: the PnP pose, not refined
                g["refined"], g["refine_success"] = (rp[j].copy(), tp[j].copy()), False
            else:
                g["refined"], g["refine_success"], g["q_reproj"] = (rr[j].copy(), tr[j].copy()), bool(success[j]), qd[j]
        out.append(g)
    return out


# --------------------------------------------------------------------------- e_d
def _stats(d):
    d = np.asarray(d, float)
    if d.size == 0:
        return {"mean_px": None, "rms_px": None, "max_px": None, "n_points": 0}
    return {"mean_px": float(d.mean()), "rms_px": float(np.sqrt(np.mean(d ** 2))), "max_px": float(d.max()),
            "n_points": int(d.size)}


def test_error(calib: Calibration, obs: Observations, *, refine_pose=True, _geometry=None) -> dict:
    """e_d (paper eq. 17): mean distance, in distorted (observed) pixels, between the observed
    corners and the board points re-projected through the full model, ``D(K [R|t] p)``.

    The pose of each view is estimated from the view itself with the calibrated model: the
    observed corners are undistorted (the model's converged inverse when needed), PnP with K gives
    the pose that fits the ideal corners (:func:`lenscal.estimation.pinhole.solve_pnp`), and with
    ``refine_pose`` (default) that pose is refined by LM (:mod:`lenscal.estimation.lm`) on the distorted
    reprojection error itself, so e_d is the best any pose can do with this K + distortion.
    ``pose`` in the result says which ("pnp+refined" or "pnp").

    Returns ``mean_px`` (e_d), ``rms_px``, ``max_px``, ``n_points``, ``failed`` (corners whose
    undistortion or re-projection did not converge; left out), and ``views``: the same per view
    plus its pose (rvec, tvec). Needs the model's K; test views of another board or image size ->
    InputError.
    """
    check_compatible(calib, obs)
    K = need_K(calib, "e_d (test_error)")
    geo = _geometry if _geometry is not None else view_geometry(calib, obs, refine=refine_pose)
    p3 = obs.board.object_points()
    all_d, views, failed = [], {}, 0
    if not geo:
        qrs = []
    else:
        use = [(refine_pose and g["refined"] is not None) for g in geo]
        poses = [g["refined"] if u else g["pnp"] for g, u in zip(geo, use)]
        # the refinement's re-projections at its final poses are D(K [R|t] p) already (converged to
        # the solver's tolerance); every other point in one solve for all views
        shape = (len(geo), len(p3), 2)
        qrs = np.stack([g["q_reproj"] if (u and g.get("q_reproj") is not None) else np.full(shape[1:], np.nan)
                        for g, u in zip(geo, use)])
        need = ~np.all(np.isfinite(qrs), 2)
        if need.any():
            V, N = len(poses), len(p3)
            qi = project_views(np.tile(p3, (V, 1)), np.arange(V + 1) * N, np.asarray(K, float),
                               np.array([p[0] for p in poses]), np.array([p[1] for p in poses]), jacobian=False)[0]
            qrs[need] = calib.distort(qi.reshape(V, N, 2)[need])
    for g, qr, (rv, tv) in zip(geo, qrs, poses if geo else []):
        valid = np.all(np.isfinite(g["q"]), 1)
        ok = valid & np.all(np.isfinite(qr), 1) & g["ok"]
        failed += int((valid & ~ok).sum())
        d = np.hypot(*(qr[ok] - g["q"][ok]).T)
        all_d.append(d)
        views[g["name"]] = {**_stats(d), "rvec": rv.tolist(), "tvec": tv.tolist()}
    out = _stats(np.concatenate(all_d) if all_d else [])
    out.update({"failed": failed, "pose": "pnp+refined" if refine_pose else "pnp", "views": views})
    return out


# --------------------------------------------------------------------------- NCE
def _nce_terms(x_est, pc, alpha, beta):
    """Per-point Weng NCE: ``x_est`` (N, 2) normalised back-projected coordinates, ``pc`` (N, 3)
    true camera-frame points; the back-projected point at depth z is ``z * x_est``."""
    z = pc[:, 2]
    dx = z * x_est[:, 0] - pc[:, 0]
    dy = z * x_est[:, 1] - pc[:, 1]
    return np.sqrt((dx * dx + dy * dy) / (z * z * (alpha ** -2 + beta ** -2) / 12.0))


def _normalised(K, q):
    """K^-1 [u v 1]^T for pixels q (N, 2): normalised image coordinates (N, 2)."""
    h = np.column_stack([q, np.ones(len(q))])
    x = np.linalg.solve(K, h.T).T
    return x[:, :2] / x[:, 2:3]


def _camera_points(p3, rvec, tvec):
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    return p3 @ R.T + np.asarray(tvec, float).reshape(1, 3)


def nce(calib: Calibration, obs: Observations, *, truth=None, mode=None, _geometry=None) -> dict:
    """Weng's normalized calibration error (paper eq. 18, with Weng 1992's z^2), dimensionless:

        e_n = 1/n sum_i sqrt( ((x*_i - x_i)^2 + (y*_i - y_i)^2) / (z_i^2 (alpha^-2 + beta^-2) / 12) )

    For each corner, ``p_i = (x_i, y_i, z_i)`` is the board point in camera coordinates and
    ``p*_i = (x*_i, y*_i, z_i)`` the back-projection of its undistorted pixel ``K^-1 U(q_i)`` to
    the same depth. The denominator is the variance of a uniform digitisation error of one pixel
    (1/12 per axis) seen at depth z_i, so NCE ~ 1 means the calibration error is as large as the
    digitisation noise, << 1 smaller. The paper's typesetting prints ``z_i`` without the square;
    with it (Weng) the ratio does not depend on depth: e_n = |x* - x|_normalised / sqrt((a^-2+b^-2)/12),
    i.e. for alpha = beta, ~sqrt(6) x the ideal-pixel error.

    ``mode`` (default "aligned" with a ``truth``, "pnp" without):

    - ``"pnp"``: estimated K and distortion; the pose of each view is PnP on its undistorted corners
      with the estimated K (the pose that minimises this very back-projection error; the paper's
      real-data procedure, no truth needed).
    - ``"paper"``: estimated K and distortion, true 3-D points (true poses of ``truth``); as printed
      in the paper for simulated data. It also charges the calibration for any homography between
      its ideal image and the true one (a rotated camera frame, a shifted principal point), which
      no test data can see.
    - ``"aligned"``: the estimated ideal corners ``U_est(q_i)`` are first mapped by the single
      homography A (8 dof, least squares over all corners of all views of ``obs``) onto the true
      ideal projections ``K_true [R|t]_true p_i``, then back-projected with the TRUE K (alpha, beta
      of K_true) at the true depth. Any homography of an ideal image is equally pinhole (the ideal
      image is only defined up to one), so this charges the calibration only for what a homography
      cannot absorb: the residual distortion field at the test corners plus the corners' noise, the
      quantity "residual distortion vs digitisation noise" of the paper's reading of NCE.

    ``truth`` is a Simulation, a ``lenscal.truth/1`` path or dict (see :func:`as_truth`); its
    image size and board must match ``obs`` and it must hold every view of ``obs``.
    Returns ``mean`` (e_n), ``rms``, ``max``, ``n_points``, ``mode`` and per view ``views``
    {name: {"mean", "n_points"}} (and ``homography`` for "aligned").
    """
    check_compatible(calib, obs)
    if mode is None:
        mode = "aligned" if truth is not None else "pnp"
    if mode not in NCE_MODES:
        raise InputError(f"NCE `mode` must be one of {', '.join(NCE_MODES)}, got {mode!r}")
    K = need_K(calib, "NCE")
    p3 = obs.board.object_points()
    t = None
    if mode != "pnp":
        if truth is None:
            raise InputError(f"NCE mode {mode!r} needs the truth (`truth=`)")
        t = as_truth(truth)
        check_truth(t, obs)
    elif truth is not None:
        check_truth(as_truth(truth), obs, need_poses=False)

    per_view = []  # (name, ideal px (N,2), camera points (N,3))
    if mode == "pnp":
        geo = _geometry if _geometry is not None else view_geometry(calib, obs, refine=False)
        for g in geo:
            rv, tv = g["pnp"]
            per_view.append((g["name"], g["q_ideal"], _camera_points(p3, rv, tv)))
    else:
        if _geometry is not None:  # the same undistorted corners, already computed
            ideal = [g["q_ideal"] for g in _geometry]
        else:
            q = [np.asarray(v.corners, float) for v in obs.views]
            ideal = np.split(calib.undistort(np.concatenate(q)), np.cumsum([len(x) for x in q])[:-1]) if q else []
        for v, qi in zip(obs.views, ideal):
            rv, tv = t["poses"][v.name]
            per_view.append((v.name, qi, _camera_points(p3, rv, tv)))

    A = None
    if mode == "aligned":
        Kt = t["K"]
        src = np.concatenate([qi for _, qi, _ in per_view])
        dst = np.concatenate([pc[:, :2] / pc[:, 2:3] @ Kt[:2, :2].T + Kt[:2, 2] for _, _, pc in per_view])
        ok = np.all(np.isfinite(src), 1) & np.all(np.isfinite(dst), 1)
        try:
            A = fit_homography(src[ok], dst[ok])
        except EstimationError as e:
            raise EstimationError(f"NCE (aligned): {e}") from None
        Kb = Kt
    else:
        Kb = K
    alpha, beta = float(Kb[0, 0]), float(Kb[1, 1])

    views, allv = {}, []
    for name, qi, pc in per_view:
        ok = np.all(np.isfinite(qi), 1) & (pc[:, 2] > 0)
        q = qi[ok] if A is None else apply_homography(A, qi[ok])
        e = _nce_terms(_normalised(Kb, q), pc[ok], alpha, beta)
        allv.append(e)
        views[name] = {"mean": float(e.mean()) if e.size else None, "n_points": int(e.size)}
    e = np.concatenate(allv) if allv else np.zeros(0)
    out = {"mean": float(e.mean()) if e.size else None, "rms": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
           "max": float(e.max()) if e.size else None, "n_points": int(e.size), "mode": mode, "views": views}
    if A is not None:
        out["homography"] = (A / A[2, 2]).tolist()
    return out


# --------------------------------------------------------------------------- invariants
def _board_lines(board, q, min_points=3):
    """Rows and columns of the board with at least ``min_points`` finite points in ``q``."""
    ok = np.all(np.isfinite(q), 1)
    return [l for l in board.lines() if ok[l].sum() >= min_points]


def straightness_error(calib: Calibration, obs: Observations) -> dict:
    """Residual distortion as line straightness, no pinhole model needed: every row and column of
    every view (with >= 3 detected corners; 2 points are always collinear) is undistorted, fitted
    with its total-least-squares line (:func:`lenscal.estimation.invariants.straightness`), and the signed
    orthogonal distances of its points to that line are collected.

    Returns ``rms_px`` (RMS over all point-line memberships, ideal pixels), ``max_px``,
    ``n_residuals``, ``failed`` (corners whose undistortion did not converge), per view ``views``
    {name: rms_px}. Zero for a perfect model on noise-free views; with noise about sigma*sqrt(1-2/m).
    """
    from ..estimation.invariants import straightness
    check_compatible(calib, obs)
    allv, views, failed = [], {}, 0
    for v in obs.views:
        qu = calib.undistort(v.corners)
        failed += int((v.valid & ~np.all(np.isfinite(qu), 1)).sum())
        lines = _board_lines(obs.board, qu)
        if not lines:
            views[v.name] = None
            continue
        s = straightness(qu, lines)
        d = np.asarray(s.distance, float)
        d = d[np.isfinite(d)]
        allv.append(d)
        views[v.name] = float(np.sqrt(np.mean(d ** 2))) if d.size else None
    d = np.concatenate(allv) if allv else np.zeros(0)
    return {"rms_px": float(np.sqrt(np.mean(d ** 2))) if d.size else None,
            "max_px": float(np.abs(d).max()) if d.size else None, "n_residuals": int(d.size),
            "failed": failed, "views": views}


def cross_ratio_error(calib: Calibration, obs: Observations) -> dict:
    """Residual distortion as cross-ratio error, no pinhole model needed: for every 4 consecutive
    collinear corners along the rows and columns (:meth:`Board.quadruples`) of the undistorted
    views, ``CR(image) - CR(board)`` (paper eqs. 5-6, :func:`lenscal.estimation.invariants.cross_ratio_residuals`).

    Returns ``rms`` and ``max`` (dimensionless; a regular board's cross-ratio is 4/3),
    ``n_residuals`` and per view ``views`` {name: rms}.
    """
    from ..estimation.invariants import cross_ratio_residuals
    check_compatible(calib, obs)
    allv, views = [], {}
    for v in obs.views:
        r = np.asarray(cross_ratio_residuals(calib.undistort(v.corners), obs.board), float).ravel()
        r = r[np.isfinite(r)]
        allv.append(r)
        views[v.name] = float(np.sqrt(np.mean(r ** 2))) if r.size else None
    r = np.concatenate(allv) if allv else np.zeros(0)
    return {"rms": float(np.sqrt(np.mean(r ** 2))) if r.size else None,
            "max": float(np.abs(r).max()) if r.size else None, "n_residuals": int(r.size), "views": views}


# --------------------------------------------------------------------------- parameters
def parameter_errors(calib, truth_model: DistortionModel, *, truth_K=None) -> dict:
    """Estimated distortion parameters against the true ones.

    ``calib`` is a Calibration or a distortion model. When both are PolynomialModel of the same
    configuration, the estimate is first re-expressed exactly on the truth's (isotropic)
    normalisation scale (:meth:`PolynomialModel.rescaled`), so coefficients are comparable
    (dimensionless); OpenCV models of the same ``n`` are compared as they are (their scales are
    each one's own focal lengths). Other pairs (e.g. an OpenCV estimate of a polynomial truth) are
    not comparable coefficient by coefficient (``comparable`` False; use the field error); the
    centre is compared in every case.

    Returns ``comparable``, ``scale`` used, ``params`` {name: {"estimated", "true", "error"}},
    ``centre_error_px`` [du, dv], ``centre_error_norm_px``; with ``truth_K`` (and a Calibration
    with K) also ``camera_matrix`` errors of fx, fy, cx, cy (px).
    """
    if isinstance(calib, Calibration):
        est = calib.distortion
        K = calib.camera_matrix
    elif isinstance(calib, DistortionModel):
        est, K = calib, None
    else:
        raise InputError(f"`calib` must be a Calibration or a distortion model, got {type(calib).__name__}")
    if not isinstance(truth_model, DistortionModel):
        raise InputError(f"`truth_model` must be a distortion model, got {type(truth_model).__name__}")
    out = {"comparable": False, "scale": None, "params": {}}
    if isinstance(est, PolynomialModel) and isinstance(truth_model, PolynomialModel) \
            and est.config == truth_model.config:
        if truth_model.scale[0] != truth_model.scale[1] or est.scale[0] != est.scale[1]:
            raise InputError("parameter_errors: polynomial models with anisotropic scales cannot be "
                             "compared exactly")
        e2 = est.rescaled(float(truth_model.scale[0])) if est.scale[0] != truth_model.scale[0] else est
        out["comparable"], out["scale"] = True, float(truth_model.scale[0])
    elif type(est) is type(truth_model) and est.config == truth_model.config:
        e2 = est
        out["comparable"], out["scale"] = True, [float(s) for s in truth_model.scale]
    else:
        e2 = None
        out["note"] = (f"{est.name} estimate vs {truth_model.name} truth (or another configuration): "
                       f"coefficients are not comparable; compare the field error")
    if e2 is not None:
        for n, a, b in zip(e2.param_names, e2.coeffs, truth_model.coeffs):
            out["params"][n] = {"estimated": float(a), "true": float(b), "error": float(a - b)}
    dc = est.centre - truth_model.centre
    out["centre_error_px"] = [float(dc[0]), float(dc[1])]
    out["centre_error_norm_px"] = float(np.hypot(*dc))
    if truth_K is not None and K is not None:
        Kt = np.asarray(truth_K, float)
        K = np.asarray(K, float)
        out["camera_matrix"] = {"fx": float(K[0, 0] - Kt[0, 0]), "fy": float(K[1, 1] - Kt[1, 1]),
                                "cx": float(K[0, 2] - Kt[0, 2]), "cy": float(K[1, 2] - Kt[1, 2])}
    return out


# --------------------------------------------------------------------------- bundle
def evaluate(calib: Calibration, obs: Observations, *, truth=None, train=None, refine_pose=True) -> dict:
    """Every metric of ``calib`` on ``obs``, as JSON-serialisable data.

    Always: ``e_d`` (:func:`test_error`, distorted px), ``nce`` (:func:`nce` mode "pnp"),
    ``straightness`` (px) and ``cross_ratio`` (dimensionless) — the last two are None when
    :mod:`lenscal.estimation.invariants` is not available. With ``truth`` also ``nce_truth`` (mode "aligned"),
    ``nce_paper`` (mode "paper"), ``field`` (:func:`field_errors`; training region from ``train``
    or else the calibration's poses) and ``parameters`` (:func:`parameter_errors`).
    Bad input (board / image size / truth mismatch) -> InputError.
    """
    check_compatible(calib, obs)
    if train is not None:
        check_compatible(calib, train, "train")
    t = None
    if truth is not None:
        t = as_truth(truth)
        check_truth(t, obs)
    geo = view_geometry(calib, obs, refine=refine_pose)
    out = {"method": calib.method, "n_views": len(obs), "n_points": int(sum(v.count for v in obs.views)),
           "views": obs.names}
    ed = test_error(calib, obs, refine_pose=refine_pose, _geometry=geo)
    out["e_d"] = ed
    out["nce"] = nce(calib, obs, mode="pnp", _geometry=geo)
    try:
        out["straightness"] = straightness_error(calib, obs)
        out["cross_ratio"] = cross_ratio_error(calib, obs)
    except ImportError:
        out["straightness"] = out["cross_ratio"] = None
    if t is not None:
        out["nce_truth"] = nce(calib, obs, truth=t, mode="aligned", _geometry=geo)
        out["nce_paper"] = nce(calib, obs, truth=t, mode="paper", _geometry=geo)
        out["field"] = field_errors(calib, t, train=train)
        out["parameters"] = parameter_errors(calib, t["distortion"], truth_K=t["K"])
    return jsonable(out)


test_error.__test__ = False  # not a pytest test when imported into a test module
