"""The one-to-one guarantee: is a model's undistortion a bijection of the image onto its ideal image?

Checked on a dense grid of the whole image (pixel centres, borders included, about 80 000 points):

- **domain**: points where the undistortion is undefined by the model's own rule (a fisheye model
  beyond 90 degrees from its axis, a rational model beyond the first root of its denominator: the
  ray would have to reach the plane at infinity), or maps them farther than 5 image diagonals from
  the image centre (a ray within a few degrees of 90), are *outside the field of view*: reported as
  a fraction of the image, never silently mapped. No observed corner may lie there.
- **no fold**: the Jacobian determinant of the undistortion is positive at every grid point
  inside the domain (a fold is where it changes sign: two distorted pixels mapping to one ideal
  pixel), and its trace too (the map keeps the orientation of the image);
- **exact inverse**: ``distort(undistort(q))`` returns ``q`` to ``tol`` (1e-6 px) everywhere in
  the domain, so the distort direction (the shared Newton solver) is exact where it is used.

A failure names the image region where it happens (e.g. "the top-left corner, u 0-80 px,
v 0-60 px") so that a user can see which part of the image a forced model gets wrong.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from .base import _finite_rows

__all__ = ["OneToOne", "check_one_to_one", "image_region", "field_of_view_warning"]

GRID_POINTS = 80_000
FAR = 5.0
ROUNDTRIP_POINTS = 4_000


@dataclass(frozen=True)
class OneToOne:
    """Outcome of :func:`check_one_to_one`.

    ``ok``: bijective over the image (its domain of it), inverse exact, every observed corner
    inside the domain. ``outside_fraction``: part of the image beyond the model's field of view
    (not an error by itself); ``fold_fraction``: part inside the domain where the determinant is
    not positive; ``max_roundtrip_px``: largest ``|distort(undistort(q)) - q|`` inside the domain
    (inf where the inverse did not converge); ``region``: where the failures are, or None;
    ``reason``: one line, or None when ``ok``; ``outside_region``: where the image is beyond the
    field of view (:func:`image_region`), or None.
    """

    ok: bool
    grid_step_px: float
    n_points: int
    outside_fraction: float
    fold_fraction: float
    max_roundtrip_px: float
    region: str | None
    reason: str | None
    outside_region: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@lru_cache(maxsize=16)
def _grid(image_size, n_points):
    """The grid (U, V (n,), read-only) of about ``n_points`` pixel centres over the image, borders
    included, and its step px (cached: the selection checks many models on one image)."""
    w, h = image_size
    step = max(1.0, float(np.sqrt(w * h / n_points)))
    u = np.unique(np.append(np.arange(0.0, w - 1, step), w - 1.0))
    v = np.unique(np.append(np.arange(0.0, h - 1, step), h - 1.0))
    U, V = (a.ravel() for a in np.meshgrid(u, v))
    U.setflags(write=False)
    V.setflags(write=False)
    return U, V, step


def image_region(u, v, image_size) -> str:
    """A name for the part of the image holding the pixels ``u``, ``v`` (arrays): the ninths of the
    image they fall in ("the top-left corner", "the left edge", "the centre", or a list of them)
    and their bounding box in pixels."""
    w, h = image_size
    col = np.minimum(2, (3 * np.asarray(u) / w).astype(int))
    row = np.minimum(2, (3 * np.asarray(v) / h).astype(int))
    names = {(0, 0): "top-left corner", (0, 1): "top edge", (0, 2): "top-right corner", (1, 0): "left edge",
             (1, 1): "centre", (1, 2): "right edge", (2, 0): "bottom-left corner", (2, 1): "bottom edge",
             (2, 2): "bottom-right corner"}
    cells = sorted(set(zip(row.tolist(), col.tolist())))
    if len(cells) >= 5 and (1, 1) not in cells:
        where = "the border of the image, all around"
    elif len(cells) > 4:
        where = "most of the image"
    elif len(cells) == 1:
        where = "the " + names[cells[0]]
    else:
        parts = [names[c] for c in cells]
        where = "the " + ", ".join(parts[:-1]) + " and " + parts[-1]
    return (f"{where} (u {np.min(u):.0f}-{np.max(u):.0f} px, v {np.min(v):.0f}-{np.max(v):.0f} px, "
            f"{len(u)} grid points)")


def check_one_to_one(model, image_size, *, observed=None, tol=1e-6, n_points=GRID_POINTS,
                     n_roundtrip=ROUNDTRIP_POINTS) -> OneToOne:
    """Check that ``model`` undistorts the whole image one-to-one (see the module docstring).

    ``observed``: (N, 2) corners (distorted px, NaN ignored) that must lie inside the model's
    domain. ``tol``: round-trip tolerance in pixels. ``n_points``: size of the grid of the
    determinant test (about); ``n_roundtrip``: of the round-trip test (a regular subgrid plus
    every border point of the grid, where folds begin). Overflow and invalid values on the way are
    what a model that is not one-to-one produces: they are its verdict, not warnings.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        return _check(model, image_size, observed, tol, n_points, n_roundtrip)


def _check(model, image_size, observed, tol, n_points, n_roundtrip) -> OneToOne:
    U, V, step = _grid(tuple(int(x) for x in image_size), int(n_points))
    q = np.column_stack([U, V])
    w, h = image_size
    k = max(1, int(round(np.sqrt(len(U) / max(n_roundtrip, 1)))))
    iu = np.rint(U / step).astype(int)
    iv = np.rint(V / step).astype(int)
    probe = ((iu % k == 0) & (iv % k == 0)) | (U == 0) | (V == 0) | (U == w - 1) | (V == h - 1)
    if model.closed_form == "undistort":
        (ux, uy), (a, b, c, d), _ = model.forward_xy(U, V, 1)
        # an ideal point farther than FAR x the image diagonal from the image centre is a ray within
        # a few degrees of 90: no undistorted image can hold it; it counts as outside the field of view
        far = FAR * float(np.hypot(w, h))
        inside = np.isfinite(ux) & np.isfinite(uy) & (np.hypot(ux - (w - 1) / 2, uy - (h - 1) / 2) < far)
        det, trace = a * d - b * c, a + d
        fold = inside & ~((det > 0) & (trace > 0))
        good = inside & ~fold
        ideal = np.column_stack([ux, uy])
        rt = np.zeros(len(U))
        test = good & probe
        if test.any():
            back = model.distort(ideal[test])  # from the ideal point, as a user's call
            rt[test] = np.where(_finite_rows(back), np.hypot(*(back - q[test]).T), np.inf)
    else:  # distort-direction models (OpenCV's): the undistortion is the Newton inverse itself
        res = model.undistort_info(q[probe])
        U, V, q = U[probe], V[probe], q[probe]
        inside = np.ones(len(U), bool)
        fold = ~res.converged
        rt = np.full(len(U), np.inf)
        if res.converged.any():
            back = model.forward(res.q[res.converged])
            rt[res.converged] = np.hypot(*(back - q[res.converged]).T)
    n = len(U)
    outside = ~inside
    bad_rt = inside & ~fold & ~(rt <= tol)
    max_rt = float(np.max(rt[inside & ~fold])) if np.any(inside & ~fold) else float("inf")
    reasons, where = [], None
    if fold.any():
        reasons.append(f"the undistortion folds over {fold.mean():.1%} of the image")
        where = image_region(U[fold], V[fold], image_size)
    elif bad_rt.any():
        reasons.append(f"the distort direction is not exact (up to {max_rt:.3g} px) over {bad_rt.mean():.1%} "
                       f"of the image")
        where = image_region(U[bad_rt], V[bad_rt], image_size)
    if observed is not None:
        o = np.asarray(observed, float).reshape(-1, 2)
        if len(o) and model.closed_form == "undistort":
            out = _finite_rows(o) & ~_finite_rows(model.forward(o))  # missing corners (NaN) ignored
            if out.any():
                reasons.append(f"{int(out.sum())} observed corners lie beyond the model's field of view")
                where = where or image_region(o[out, 0], o[out, 1], image_size)
    reason = None
    if reasons:
        reason = "; ".join(reasons) + (f", in {where}" if where else "")
    return OneToOne(ok=not reasons, grid_step_px=float(step), n_points=int(n), outside_fraction=float(outside.mean()),
                    fold_fraction=float(fold.mean()), max_roundtrip_px=max_rt, region=where, reason=reason,
                    outside_region=image_region(U[outside], V[outside], image_size) if outside.any() else None)


def field_of_view_warning(one: OneToOne) -> str | None:
    """The warning for a model whose field of view ends inside the image (``one`` from
    :func:`check_one_to_one`), or None when every pixel has a ray."""
    if not one.outside_fraction > 0:
        return None
    return (f"the model has no ray for {100 * one.outside_fraction:.3g}% of the image, in {one.outside_region}: "
            f"its field of view ends there (rays at 90 degrees from its axis, beyond, or within a few degrees of "
            f"it); undistorted images cannot show that part and the exports cannot carry it. On a circular fisheye "
            f"that is the dark border around the image circle; where the lens does see, views with the board there "
            f"would extend the model")
