"""The uncertainty of the distortion field (noise only): the fit's covariance of the distortion
parameters propagated to the ideal position of every pixel, up to a homography.

Any homography of an ideal image is equally pinhole, so, as the field error
(:func:`lenscal.evaluation.field.field_error`) does, the best homography over a *gauge* set of
pixels is removed first. Linearised: a parameter change ``d`` moves the ideal points by
``J(q) d`` (``J = dU/dtheta``); the best homography change over the gauge pixels ``G`` (8-dof,
least squares in ideal pixels, as the field error's) is ``T(q) a`` with
``a = argmin |J_G d + T_G a|``, so what is left at ``q`` is ``Jt(q) d`` with

    Jt(q) = J(q) - T(q) (T_G^T T_G)^-1 T_G^T J_G          (:func:`gauge_free_jacobian`)

``T`` the homography's tangent at the identity (evaluated at the ideal points). On ``q = G`` this
is the projection of ``J_G`` onto the orthogonal complement of the homography tangent space: a
pure homography perturbation gives zero. The per-pixel 2x2 covariance is ``Jt C Jt^T`` (``C`` the
covariance of theta: the distortion block of ``sigma^2 (J^T J)^-1`` of the final fit, the other
parameters marginalised); its scalar is ``sqrt(trace)``, the expected length of the residual
displacement, so that the RMS over a grid of :func:`field_std` predicts the RMS of the field
error (the root mean square of ``|A(U_est(q)) - U_true(q)|``) over the same grid and gauge. Pixels
of the ideal image (scaled like the distorted image, as the field error's). It covers the noise,
not the model error (a model too poor for the lens, a board that is not flat). Carried back
through the model's distortion (``captured=True``: ``(dU/dq)^-1 Jt``) it is where each pixel's ray
may land in the captured image instead: on a wide lens the ideal image's pixels grow without
bound towards 90 degrees, the captured image's do not.

Two covariances of the same final fit, the larger per pixel: each view's corners with independent
noise of that view's level, and the views as clusters (a view's corner errors may be correlated:
on real data the residuals of neighbouring corners correlate by 0.1-0.8, and the independent
prediction is then 2-8x too small; the clustered one needs many views, its rank is at most their
number, so with few it is too small in some directions: hence the larger of the two).

``J`` is analytic: every model's ``undistort(q, jacobians=True)`` gives ``dU/dtheta`` (the closed
form's derivative, or the implicit function theorem through the Newton inverse), vectorised over
the points. ``C`` comes from the final fit of the inliers (the corners set aside as outliers are
not in it): the sandwich with each view's own noise level and the robust loss's weights
(:mod:`lenscal.methods.refine`); hmldc gives it, the other methods give none (InputError).
"""
from __future__ import annotations

import numpy as np

from .errors import InputError
from .estimation.linalg import inv2x2
from .models import DistortionModel

__all__ = ["GRID", "REGION_GRID", "NOTE", "EXTRAPOLATION_WARN_PX", "MORE_VIEWS", "image_grid", "inside_polygon",
           "convex_hull", "theta_covariance", "homography_tangent", "gauge_free_jacobian", "field_covariance", "field_std",
           "hull_pixels", "field_uncertainty", "unavailable", "summary_line", "extrapolation_warning"]

GRID = (33, 25)          # the whole-image grid of the field error
REGION_GRID = (65, 49)   # the grid whose points inside the training boards' hull make the region
NOTE = "covers noise, not model error"
# px of the captured image: where a ray lands uncertain by this much in RMS over the image (by
# the noise, or among the models the data cannot tell apart) -> a warning that the distortion
# beyond the boards is not decided by the data
EXTRAPOLATION_WARN_PX = 1.0
MORE_VIEWS = "views with the board near the image's corners and edges would decide it"  # both warnings' advice


def image_grid(image_size, nx=33, ny=25) -> np.ndarray:
    """(nx*ny, 2) pixels spanning the whole image, corners included, row-major."""
    w, h = image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, nx), np.linspace(0, h - 1, ny))
    return np.column_stack([u.ravel(), v.ravel()])


def inside_polygon(points, polygon):
    """Points (N, 2) inside (or on) the convex, counter-clockwise ``polygon`` (M, 2)."""
    a = np.asarray(polygon, float)
    e = np.roll(a, -1, axis=0) - a  # edges
    p = np.asarray(points, float).reshape(-1, 2)
    inside = np.ones(len(p), bool)
    for (ax, ay), (ex, ey) in zip(a, e):  # edge by edge: memory O(N), not O(N M) (every pixel of an image)
        inside &= ex * (p[:, 1] - ay) - ey * (p[:, 0] - ax) >= -1e-9
    return inside


def convex_hull(points):
    """Counter-clockwise convex hull (M, 2) of the finite ``points`` (N, 2); None when they
    cover no region (fewer than 3, or collinear)."""
    from scipy.spatial import ConvexHull
    pts = np.asarray(points, float).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), 1)]
    if len(pts) < 3:
        return None
    try:
        hull = ConvexHull(pts)
    except Exception:  # qhull: all points collinear
        return None
    return pts[hull.vertices]


def theta_covariance(model: DistortionModel, uncertainty: dict) -> np.ndarray:
    """Covariance (P + 2, P + 2) of ``model.theta`` from an uncertainty dict of the fit
    (:func:`lenscal.methods.fit.theta_uncertainty`: ``names``, ``std``, ``correlation``, on the
    model's own scale); parameters it does not name (a fixed centre) have zero variance."""
    try:
        names = list(uncertainty["names"])
        std = np.asarray(uncertainty["std"], float)
        corr = np.asarray(uncertainty["correlation"], float)
    except (KeyError, TypeError, ValueError):
        raise InputError("the uncertainty needs `names`, `std` and `correlation`") from None
    if std.shape != (len(names),) or corr.shape != (len(names), len(names)):
        raise InputError(f"the uncertainty's `std` {std.shape} and `correlation` {corr.shape} do not match its "
                         f"{len(names)} names")
    theta_names = list(model.theta_names)
    unknown = [n for n in names if n not in theta_names]
    if unknown:
        raise InputError(f"the uncertainty names {', '.join(unknown)}, not parameters of the {model.name} model "
                         f"({', '.join(theta_names)})")
    idx = [theta_names.index(n) for n in names]
    C = np.zeros((len(theta_names), len(theta_names)))
    C[np.ix_(idx, idx)] = corr * np.outer(std, std)
    return C


def _normalisation(u):
    """Centre and scale of the points ``u`` (N, 2): the homography's tangent is built on
    ``(u - c) / s`` for conditioning (the tangent space itself does not depend on it)."""
    c = np.mean(u, 0)
    s = float(np.sqrt(np.mean(np.sum((u - c) ** 2, 1)))) or 1.0
    return c, s


def homography_tangent(u, norm=None) -> np.ndarray:
    """(N, 2, 8) derivative of ``H(u)`` at ``H = I`` (the 8 entries of ``H`` but the last),
    in the normalised coordinates ``norm = (c, s)``, scaled back to pixels: a basis of every
    infinitesimal homography's displacement of the points ``u`` (N, 2)."""
    c, s = _normalisation(u) if norm is None else norm
    x, y = ((u - c) / s).T
    one, zero = np.ones_like(x), np.zeros_like(x)
    du = np.stack([x, y, one, zero, zero, zero, -x * x, -x * y], 1)
    dv = np.stack([zero, zero, zero, x, y, one, -x * y, -y * y], 1)
    return s * np.stack([du, dv], 1)


def gauge_free_jacobian(model: DistortionModel, q, gauge, *, captured=False) -> np.ndarray:
    """``Jt(q)`` (N, 2, P + 2): the change of the ideal point of each distorted pixel ``q`` (N, 2) per
    parameter of ``model``, after the best homography change over the ``gauge`` pixels (M, 2) is
    removed (see the module's docstring). NaN rows where the model cannot undistort ``q``;
    gauge pixels it cannot undistort are left out of the gauge. ``captured``: that change carried
    back into the captured image (``(dU/dq)^-1 Jt``, px of the image: where the same ray lands)."""
    gauge = np.asarray(gauge, float).reshape(-1, 2)
    ug, _, Jg = model.undistort(gauge, jacobians=True)
    ok = np.all(np.isfinite(ug), 1) & np.all(np.isfinite(Jg), (1, 2))
    if ok.sum() < 5:
        raise InputError(f"the gauge needs at least 5 pixels the model can undistort, got {int(ok.sum())}")
    norm = _normalisation(ug[ok])
    T_all = homography_tangent(ug, norm)
    Tg = T_all[ok].reshape(-1, 8)
    P = Jg.shape[2]
    # (8, P): the best homography change per parameter direction (8x8 normal equations, normalised)
    coef = np.linalg.solve(Tg.T @ Tg, Tg.T @ Jg[ok].reshape(-1, P))
    q = np.asarray(q, float).reshape(-1, 2)
    if q.shape == gauge.shape and np.array_equal(q, gauge) and not captured:
        return Jg - T_all @ coef
    uq, dq, Jq = model.undistort(q, jacobians=True)
    Jt = Jq - homography_tangent(uq, norm) @ coef
    return np.matmul(inv2x2(dq), Jt) if captured else Jt


def field_covariance(model: DistortionModel, cov, q, *, gauge, captured=False) -> np.ndarray:
    """(N, 2, 2) covariance px^2 of the ideal point of each pixel ``q`` (N, 2), up to the best
    homography over ``gauge``; ``cov`` (P + 2, P + 2) the covariance of ``model.theta``, or a
    stack (K, P + 2, P + 2) of alternatives: per pixel the one of the largest trace.
    ``captured``: carried back into the captured image (:func:`gauge_free_jacobian`)."""
    Jt = gauge_free_jacobian(model, q, gauge, captured=captured)
    cov = np.asarray(cov, float)
    P = Jt.shape[2]
    if cov.shape[-2:] != (P, P) or cov.ndim not in (2, 3):
        raise InputError(f"`cov` must be {P}x{P} (the model's theta) or a stack of them, got {cov.shape}")
    C = np.matmul(np.matmul(Jt[None], cov.reshape(-1, 1, P, P)), Jt.transpose(0, 2, 1)[None])  # (K, N, 2, 2), BLAS
    pick = np.argmax(np.nan_to_num(C[:, :, 0, 0] + C[:, :, 1, 1], nan=-1.0), axis=0)
    return C[pick, np.arange(len(Jt))]


def field_std(model: DistortionModel, cov, q, *, gauge, captured=False) -> np.ndarray:
    """(N,) px: ``sqrt(trace)`` of :func:`field_covariance`, the expected length of the residual
    displacement of each pixel's ideal point (its RMS over a grid predicts the field error's);
    ``captured``: of where its ray lands in the captured image instead."""
    C = field_covariance(model, cov, q, gauge=gauge, captured=captured)
    return np.sqrt(np.clip(C[:, 0, 0] + C[:, 1, 1], 0, None))


def hull_pixels(image_size, hull, grid=REGION_GRID):
    """The pixels of a ``grid`` (nx, ny) over the image inside the convex, counter-clockwise
    ``hull`` (M, 2; from :func:`convex_hull`); None without a hull or with fewer than 8 inside."""
    if hull is None:
        return None
    g = image_grid(image_size, *grid)
    pts = g[inside_polygon(g, hull)]
    return pts if len(pts) >= 8 else None


def field_uncertainty(model: DistortionModel, cov, image_size, *, corners=None, hull=None) -> dict:
    """The summary stored as ``diagnostics["field_uncertainty"]``: ``rms_px`` and ``max_px`` of
    :func:`field_std` over the whole-image grid (:data:`GRID`, gauge the same grid, as the field
    error's ``image``), ``captured_rms_px`` / ``captured_max_px`` the same of where each pixel's ray
    lands in the captured image (``field_std(captured=True)``), ``board_rms_px`` / ``board_max_px``
    over the pixels of :data:`REGION_GRID`
    inside the convex hull of ``corners`` (the training corners, distorted px; gauge those
    pixels, as the field error's ``train_region``; None without them; ``hull``: their
    :func:`convex_hull` when already computed), and the ``note``."""
    grid = image_grid(image_size, *GRID)
    s = field_std(model, cov, grid, gauge=grid)
    ok = np.isfinite(s)
    sc = field_std(model, cov, grid, gauge=grid, captured=True)
    sc = sc[np.isfinite(sc)]
    out = {"rms_px": float(np.sqrt(np.mean(s[ok] ** 2))), "max_px": float(np.max(s[ok])),
           "captured_rms_px": float(np.sqrt(np.mean(sc ** 2))) if len(sc) else None,
           "captured_max_px": float(np.max(sc)) if len(sc) else None,
           "board_rms_px": None, "board_max_px": None, "grid": list(GRID), "failed": int((~ok).sum()),
           "note": NOTE}
    if hull is None and corners is not None:
        hull = convex_hull(corners)
    pts = hull_pixels(image_size, hull)
    if pts is not None:
        sb = field_std(model, cov, pts, gauge=pts)
        sb = sb[np.isfinite(sb)]
        out.update(board_rms_px=float(np.sqrt(np.mean(sb ** 2))), board_max_px=float(np.max(sb)),
                   board_points=int(len(sb)))
    return out


def unavailable(reason: str) -> dict:
    """The ``diagnostics["field_uncertainty"]`` of a fit that gives no prediction: every number
    None and the ``reason``."""
    return {"rms_px": None, "max_px": None, "board_rms_px": None, "board_max_px": None, "note": NOTE,
            "unavailable": str(reason)}


def summary_line(fu) -> str:
    """One line for the CLI summary of ``diagnostics["field_uncertainty"]`` (None: the method
    gives no covariance)."""
    if not isinstance(fu, dict):
        return "field uncertainty: not available (the method gives no covariance of its distortion; hmldc does)"
    if not isinstance(fu.get("rms_px"), (int, float)):
        return f"field uncertainty: not available ({fu.get('unavailable', 'no prediction stored')})"
    board = fu.get("board_rms_px")
    board = f", RMS {board:.4f} px inside the training boards' hull" if isinstance(board, (int, float)) else ""
    cap = fu.get("captured_rms_px")
    cap = (f"; where its ray lands in the captured image: RMS {cap:.4f} px over the image, max "
           f"{fu['captured_max_px']:.4f} px" if isinstance(cap, (int, float)) else "")
    return (f"field uncertainty (std of each pixel's undistorted position up to a homography; {NOTE}): "
            f"RMS {fu['rms_px']:.4f} px over the image, max {fu['max_px']:.4f} px{board}{cap}")


def extrapolation_warning(fu) -> str | None:
    """A warning when the noise alone leaves where a ray lands uncertain by more than
    :data:`EXTRAPOLATION_WARN_PX` (RMS over the image, px of the captured image)."""
    cap = fu.get("captured_rms_px") if isinstance(fu, dict) else None
    if not isinstance(cap, (int, float)) or cap <= EXTRAPOLATION_WARN_PX:
        return None
    board = fu.get("board_rms_px")
    board = f"; inside the boards' hull {board:.3f} px, ideal px" if isinstance(board, (int, float)) else ""
    return (f"the data do not decide the distortion beyond the boards: by the noise alone, where a ray lands in "
            f"the image is uncertain by {cap:.1f} px RMS over the image (max {fu['captured_max_px']:.0f} px{board}); "
            f"{MORE_VIEWS}")
