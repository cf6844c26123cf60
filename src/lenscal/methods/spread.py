"""The model-choice part of the distortion's uncertainty: how far apart the models are that the
data cannot tell from the chosen one.

The selection (:mod:`lenscal.methods.select`) keeps one model among members that predict
held-out views equally well (neither beats the other by the margin of its criterion). Where
those *tied* members undistort differently, the data do not decide the distortion: typically
outside the region the boards covered, where every model extrapolates. The field uncertainty
(:mod:`lenscal.uncertainty`) covers the noise within one model; this covers the choice among
models, and neither covers a model error all of them share.

Measured in pixels of the captured image, where the corners are measured: for each pixel ``q``
of a set, its ray by the chosen model (its ideal point ``U(q)``), mapped into the tied member's
ideal image by the best homography over the set (any homography of an ideal image is equally
pinhole: the least-squares fit of ``U(q)`` onto ``U'(q)``, as the field error's), and sent back
through the member's distortion: ``|D'(A(U(q))) - q|`` is how far apart the two models put the
same ray in the image. (In ideal pixels, as the field error and the field uncertainty are, the
same differences grow without bound towards 90 degrees on a wide lens.) Over the whole image
(33 x 25 grid, also the homography's set) and over the pixels of the same grid inside the
convex hull of the corners (the homography fitted there), as the field uncertainty's two
numbers (its grid inside the hull is finer). Pixels where either model fails are left out. The
summary is the farthest member's. hmldc compares them with the parametric choice (``about``),
before a residual field on top: they tie with it, not with the field.
"""
from __future__ import annotations

import numpy as np

from ..errors import EstimationError
from ..estimation.pinhole import apply_homography, fit_homography
from ..uncertainty import EXTRAPOLATION_WARN_PX, GRID, MORE_VIEWS, convex_hull, hull_pixels, image_grid

__all__ = ["SPREAD_WARN_PX", "ray_distances", "model_spread", "spread_line", "spread_warning"]

SPREAD_WARN_PX = EXTRAPOLATION_WARN_PX  # px: tied models this far apart in RMS over the image -> a warning


def ray_distances(model, other, q, gauge=None):
    """(N,) px of the captured image: ``|D_other(A(U_model(q))) - q|``, ``A`` the least-squares
    homography of ``U_model`` onto ``U_other`` over the pixels ``gauge`` (M, 2; default ``q``);
    NaN where either model fails; None when fewer than 8 points are left (of ``q`` or the gauge)."""
    a, b = model.undistort(q), other.undistort(q)
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1)
    if gauge is None:
        ga, gb = a[ok], b[ok]
    else:
        ga, gb = model.undistort(gauge), other.undistort(gauge)
        g_ok = np.isfinite(ga).all(1) & np.isfinite(gb).all(1)
        ga, gb = ga[g_ok], gb[g_ok]
    if ok.sum() < 8 or len(ga) < 8:
        return None
    try:
        A = fit_homography(ga, gb)
    except EstimationError:
        return None
    d = np.full(len(q), np.nan)
    r = other.distort(apply_homography(A, a[ok]), q0=q[ok]) - q[ok]
    d[ok] = np.hypot(r[:, 0], r[:, 1])
    return d


def model_spread(model, others: dict, image_size, *, corners=None, hull=None) -> dict:
    """The spread of ``others`` (name -> DistortionModel, the members tied with ``model``) about
    ``model``, px of the captured image: per member its ``rms_px`` / ``max_px`` over the whole
    image and ``board_rms_px`` / ``board_max_px`` inside the hull of ``corners`` (distorted px;
    None without them; ``hull``: that hull when already computed), ``failed``: the image grid's
    pixels left out (a model fails there: no ray, or the ray beyond the other's reach),
    ``distortion``: its fitted model (``to_dict``); the same numbers of the farthest member (the
    largest RMS over the image) at the top, with its name in ``farthest`` (all None, and no
    members, when none is tied; all None when none could be compared)."""
    empty = {"farthest": None, "rms_px": None, "max_px": None, "board_rms_px": None, "board_max_px": None,
             "failed": 0, "members": []}
    if not others:
        return empty
    grid = image_grid(image_size, *GRID)
    if hull is None and corners is not None:
        hull = convex_hull(corners)
    region = hull_pixels(image_size, hull, GRID)  # coarser than the field uncertainty's: the spread is smooth
    rows = []
    for name, other in others.items():
        row = {"model": name, "rms_px": None, "max_px": None, "board_rms_px": None, "board_max_px": None,
               "failed": 0, "distortion": other.to_dict()}
        for key, q in (("", grid), ("board_", region)):
            d = None if q is None else ray_distances(model, other, q)
            if key == "":
                row["failed"] = len(grid) if d is None else int((~np.isfinite(d)).sum())
            if d is not None and np.isfinite(d).any():
                d = d[np.isfinite(d)]
                row[key + "rms_px"], row[key + "max_px"] = float(np.sqrt(np.mean(d ** 2))), float(d.max())
        rows.append(row)
    scored = [r for r in rows if r["max_px"] is not None]
    if not scored:
        return dict(empty, members=rows)
    far = max(scored, key=lambda r: r["rms_px"])
    return {"farthest": far["model"],
            **{k: far[k] for k in ("rms_px", "max_px", "board_rms_px", "board_max_px", "failed")},
            "members": rows}


def spread_line(spread) -> str | None:
    """One line for the CLI and the report (None: no spread computed)."""
    if not isinstance(spread, dict):
        return None
    if spread.get("rms_px") is None:
        return (f"model spread: no other model fitted in full predicts held-out views as well as "
                f"{spread.get('about') or 'the chosen model'} (members only estimated to second order are not "
                f"compared)" if not spread.get("members") else
                "model spread: the tied models could not be compared (a model fails over the image)")
    n = len(spread.get("members", []))
    board = spread.get("board_rms_px")
    board = f"; inside the boards' hull RMS {board:.4f} px" if board is not None else ""
    failed = f"; {spread['failed']} grid pixel(s) left out where a model fails" if spread.get("failed") else ""
    about = spread.get("about") or "the chosen model"
    return (f"model spread ({n} other model(s) fitted in full predict held-out views as well as {about}; their "
            f"rays land this far from its, px of the image up to a homography; the farthest, {spread['farthest']}): "
            f"RMS {spread['rms_px']:.4f} px over the image, max {spread['max_px']:.4f} px{board}{failed}")


def spread_warning(spread) -> str | None:
    """A warning when the farthest tied model parts from the chosen one by more than
    :data:`SPREAD_WARN_PX` in RMS over the image (its maximum, at the image's corners, is often
    several times the RMS: on the paper's soft lens at 1 px of noise radial 3 ties radial 1 and
    parts by 3.1 px at the corners, 0.28 px RMS)."""
    if not isinstance(spread, dict) or spread.get("rms_px") is None or spread["rms_px"] <= SPREAD_WARN_PX:
        return None
    inside = spread.get("board_max_px")
    where = ("" if inside is None else f"; inside the boards' hull up to {inside:.2f} px" +
             (": the undistortion beyond it is one model's extrapolation" if inside <= SPREAD_WARN_PX else ""))
    about = spread.get("about") or "the chosen model"
    return (f"the data do not decide the distortion everywhere: {spread['farthest']} predicts held-out views as "
            f"well as {about} but puts rays up to {spread['max_px']:.1f} px away from it in the image (RMS "
            f"{spread['rms_px']:.2f} px){where}; {MORE_VIEWS}")
