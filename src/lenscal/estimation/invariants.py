"""Projective invariants of a planar grid's image: cross-ratios and straight lines (paper section 3).

Pure, vectorised numpy functions; none needs a pinhole model.

- :func:`cross_ratio` — eq. 5, ``CR = s13*s24 / (s14*s23)`` of four collinear image points, with
  its analytic Jacobian.
- :func:`fit_lines_hesse` — Hesse normal form lines ``a*u + b*v + d = 0`` with ``a = cos(theta)``,
  ``b = sin(theta)``, from eqs. 10–11.
- :func:`straightness` — distances of points to their fitted lines (px).
- :func:`cross_ratio_residuals` — ``CR(image) - CR(template)`` for every 4 consecutive collinear
  corners of a board (the residual of eq. 6).

**Sign of d.** The paper writes the Hesse form twice: eqs. 7–8 as ``a u + b v - d = 0`` with
``d >= 0``, eqs. 9, 11 and 12 as ``a u + b v + d = 0`` with ``d = -a*mean(u) - b*mean(v)``. This
module uses the **eq. 9/11 sign, ``+d``**; the normal is oriented so that ``d <= 0`` at the fit, so
``-d`` is the (non-negative) distance of eq. 7 from the origin, pixel (0, 0), to the line.

**Eq. 10 typo.** The paper's scatter matrix M prints ``sum(v^2) - (sum u)^2/m`` as its lower-right
entry; the scatter matrix is ``sum(v^2) - (sum v)^2/m``, which is what is used here. The line's
normal is the eigenvector of M's *smallest* eigenvalue; for fixed points this total-least-squares
line is already the exact minimiser of eq. 9, so eqs. 10–11 need no refinement here (the joint
refinement with moving points is :func:`lenscal.methods.correction.correct_points`).

Lines are given as a :class:`~lenscal.board.Board` (its rows then its columns, as
:meth:`Board.lines`) or as a list of point-index arrays of any lengths. Missing points (NaN rows
of ``q``) are left out of every line; a line with fewer than 2 present points gets NaN parameters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..board import Board
from ..errors import InputError

__all__ = ["cross_ratio", "fit_lines_hesse", "straightness", "Straightness", "cross_ratio_residuals",
           "line_membership", "point_line_distances", "check_corners"]


# --------------------------------------------------------------------------- inputs
def check_corners(q, n=None, name="q") -> np.ndarray:
    """``q`` as a float64 (N, 2) array (NaN rows allowed, inf not); ``n`` = expected N if given."""
    from .._checks import check_points
    a = check_points(q, name)
    if n is not None and a.shape[0] != n:
        raise InputError(f"`{name}` has {a.shape[0]} points, expected {n} (board rows*cols)")
    return a


def line_membership(lines, n_points=None) -> tuple[np.ndarray, np.ndarray, int]:
    """Flatten ``lines`` (a Board, or a list of index arrays) into ``(point, line, n_lines)``: entry
    ``k`` says point ``point[k]`` lies on line ``line[k]``."""
    if isinstance(lines, Board):
        lines = lines.lines()
    try:
        arrs = [np.asarray(l) for l in lines]
    except TypeError:
        raise InputError("`lines` must be a Board or a list of point-index arrays") from None
    if not arrs:
        raise InputError("`lines` is empty")
    for k, a in enumerate(arrs):
        if a.ndim != 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
            raise InputError(f"`lines[{k}]` must be a 1-D array of integer point indices")
    pt = np.concatenate(arrs).astype(np.intp)
    ln = np.repeat(np.arange(len(arrs)), [a.size for a in arrs])
    if n_points is not None and pt.size and (pt.min() < 0 or pt.max() >= n_points):
        raise InputError(f"`lines` index points outside 0..{n_points - 1}")
    return pt, ln, len(arrs)


# --------------------------------------------------------------------------- cross-ratio
def cross_ratio(q1, q2, q3, q4, jacobian=False):
    """Cross-ratio of four collinear image points (each (Q, 2)), paper eq. 5:
    ``CR = s13*s24 / (s14*s23)`` with ``s_ij = |q_i - q_j|``. Evenly spaced points give 4/3.

    With ``jacobian=True`` also returns ``dCR_dq`` (Q, 8), columns
    ``(u1, v1, u2, v2, u3, v3, u4, v4)``, from ``dlog s_ij/dq_i = (q_i - q_j)/s_ij^2``.
    """
    q1, q2, q3, q4 = (np.asarray(a, dtype=float) for a in (q1, q2, q3, q4))
    d13, d24, d14, d23 = q1 - q3, q2 - q4, q1 - q4, q2 - q3
    s13, s24, s14, s23 = ((d * d).sum(-1) for d in (d13, d24, d14, d23))  # squared
    cr = np.sqrt(s13 * s24 / (s14 * s23))
    if not jacobian:
        return cr
    g13, g24, g14, g23 = (d / s[..., None] for d, s in ((d13, s13), (d24, s24), (d14, s14), (d23, s23)))
    J = np.concatenate([g13 - g14, g24 - g23, g23 - g13, g14 - g24], axis=-1)
    return cr, J * cr[..., None]


# --------------------------------------------------------------------------- lines
def _line_sums(q, pt, ln, L):
    ok = np.isfinite(q[pt]).all(1)
    p, l = pt[ok], ln[ok]
    u, v = q[p, 0], q[p, 1]
    m = np.bincount(l, minlength=L).astype(float)
    su = np.bincount(l, u, L)
    sv = np.bincount(l, v, L)
    return m, su, sv, p, l, u, v


def fit_lines_hesse(q, lines) -> np.ndarray:
    """Hesse normal form of every line, eqs. 10–11: returns (L, 2) ``[theta, d]`` with
    ``cos(theta)*u + sin(theta)*v + d = 0`` (eq. 9/11 sign), oriented so that ``d <= 0``.

    ``(cos theta, sin theta)`` is the eigenvector of the smallest eigenvalue of the scatter matrix
    M (eq. 10, with the paper's typo in M[1, 1] corrected), ``d = -a*mean(u) - b*mean(v)`` (eq. 11).
    Missing (NaN) points are skipped; a line with fewer than 2 points gets NaN.
    """
    q = check_corners(q)
    pt, ln, L = line_membership(lines, len(q))
    m, su, sv, p, l, u, v = _line_sums(q, pt, ln, L)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu, mv = su / m, sv / m
        du, dv = u - mu[l], v - mv[l]  # centred: the same M, without cancellation
    M = np.empty((L, 2, 2))
    M[:, 0, 0] = np.bincount(l, du * du, L)
    M[:, 0, 1] = M[:, 1, 0] = np.bincount(l, du * dv, L)
    M[:, 1, 1] = np.bincount(l, dv * dv, L)
    good = m >= 2
    out = np.full((L, 2), np.nan)
    if good.any():
        _, vec = np.linalg.eigh(M[good])
        a, b = vec[:, 0, 0], vec[:, 1, 0]  # eigh sorts ascending: column 0 = smallest
        d = -a * mu[good] - b * mv[good]
        flip = d > 0
        a, b, d = np.where(flip, -a, a), np.where(flip, -b, b), np.where(flip, -d, d)
        out[good, 0] = np.arctan2(b, a)
        out[good, 1] = d
    return out


def point_line_distances(q, lines, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distances ``cos(th)*u + sin(th)*v + d`` of every (point, line) membership.

    Returns ``(dist, point, line)``, memberships with a missing point or line left out."""
    q = check_corners(q)
    pt, ln, L = line_membership(lines, len(q))
    params = np.asarray(params, float)
    if params.shape != (L, 2):
        raise InputError(f"`params` must have shape ({L}, 2) = (lines, [theta, d]), got {params.shape}")
    ok = np.isfinite(q[pt]).all(1) & np.isfinite(params[ln]).all(1)
    p, l = pt[ok], ln[ok]
    th, d = params[l, 0], params[l, 1]
    return np.cos(th) * q[p, 0] + np.sin(th) * q[p, 1] + d, p, l


@dataclass(frozen=True)
class Straightness:
    """Distances of points to their own best-fit (eqs. 10–11) lines, in pixels.

    ``rms`` over all (point, line) memberships, ``max`` = largest |distance|, ``line_rms`` (L,)
    per line (NaN for lines with < 2 points), ``lines`` (L, 2) the fitted ``[theta, d]``, and
    ``distance`` / ``point`` / ``line`` the signed distance of each membership."""

    rms: float
    max: float
    line_rms: np.ndarray
    lines: np.ndarray
    distance: np.ndarray
    point: np.ndarray
    line: np.ndarray


def straightness(q, lines) -> Straightness:
    """How straight the point sets ``lines`` of ``q`` are: each line is fitted to its own points
    (eqs. 10–11) and the orthogonal distances of the points to it are reported (px). A metric of
    residual distortion that needs no pinhole model (zero for any projective image of a grid)."""
    params = fit_lines_hesse(q, lines)
    dist, p, l = point_line_distances(q, lines, params)
    L = len(params)
    cnt = np.bincount(l, minlength=L)
    with np.errstate(invalid="ignore", divide="ignore"):
        line_rms = np.sqrt(np.bincount(l, dist * dist, L) / cnt)
    line_rms[~np.isfinite(params).all(1)] = np.nan
    rms = float(np.sqrt(np.mean(dist ** 2))) if dist.size else float("nan")
    mx = float(np.abs(dist).max()) if dist.size else float("nan")
    return Straightness(rms, mx, line_rms, params, dist, p, l)


def cross_ratio_residuals(q, board: Board, *, return_mask=False):
    """``CR(image) - CR(template)`` for every 4 consecutive collinear corners of ``board``
    (:meth:`Board.quadruples`, rows first). Quadruples with a missing corner are skipped; with
    ``return_mask=True`` also returns the (Q,) mask of the quadruples kept."""
    if not isinstance(board, Board):
        raise InputError(f"`board` must be a lenscal.Board, got {type(board).__name__}")
    q = check_corners(q, board.size)
    idx, cr0 = board.quadruples()
    ok = np.isfinite(q[idx]).all(axis=(1, 2))
    i = idx[ok]
    r = cross_ratio(q[i[:, 0]], q[i[:, 1]], q[i[:, 2]], q[i[:, 3]]) - cr0[ok]
    return (r, ok) if return_mask else r
