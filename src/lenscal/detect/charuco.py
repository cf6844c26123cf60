"""ChArUco corners of one image: markers decoded by OpenCV, every corner predicted from the
markers around it, refined by lenscal's point-symmetry method and checked against the markers,
its neighbours and the colours of the board (see ``docs/detection.md``, "ChArUco boards").

A wrong corner is worse than a missing one: a corner is reported only when every check passes.
"""
from __future__ import annotations

import time
import warnings

import cv2
import numpy as np

from ..board import CharucoBoard
from ..errors import InputError
from .corners import DetectionResult
from .saddles import _as_float_gray, _as_u8
from .subpixel import _drop_outliers, _lattice_scale, _local_maps, _Refiner

__all__ = ["detect_charuco", "opencv_charuco"]

NEIGHBOUR_SQUARES = 2.3   # markers this close (board distance, squares) support a marker or a corner
MARKER_AGREE = 0.5        # a marker's centre agrees with its neighbours' prediction within this (squares)
MAX_MOVE = 0.15           # refinement may move a corner this far from its prediction (squares)
LOO_THRESHOLD = 0.25      # leave-one-out disagreement with the neighbouring corners (lattice steps)


def _detector(cboard):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cboard.cv_dictionary(), params)


def _markers(u8, cboard):
    """Decoded markers of the board: ``{id: (4, 2) image corners}`` (ids not on the board and
    ids decoded twice are dropped)."""
    det = _detector(cboard)
    corners, ids, rejected = det.detectMarkers(u8)
    if ids is not None and len(ids):
        try:
            corners, ids, _, _ = det.refineDetectedMarkers(u8, cboard.cv_board(), corners, ids, rejected)
        except cv2.error:
            pass
    out = {}
    if ids is None:
        return out
    board_ids = set(cboard.markers()[0].tolist())
    seen = {}
    for c, i in zip(corners, np.asarray(ids).ravel()):
        seen.setdefault(int(i), []).append(np.asarray(c, float).reshape(4, 2))
    for i, cs in seen.items():
        if i in board_ids and len(cs) == 1:
            out[i] = cs[0]
    return out


def _homography(src, dst):
    """Board (squares) -> image homography of point pairs (least squares, no RANSAC), or None."""
    if len(src) < 4:
        return None
    H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
    return H


def _apply(H, p):
    p = np.atleast_2d(p)
    q = p @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:3]


def _consistent_markers(found, ids_all, board_pts):
    """The markers confirmed by their neighbours (decoded markers within ``NEIGHBOUR_SQUARES``):
    a homography of the neighbours' corners (all of them, or all but one, whichever agrees best)
    predicts the marker's centre within ``MARKER_AGREE`` squares (of the marker's own size in
    the image). Markers lie >= 1.4 squares apart, so a marker decoded with a wrong id is off by
    at least that much; a marker without a decoded neighbour is not confirmed."""
    ids = sorted(found)
    if len(ids) < 2:
        return []
    row = {int(i): k for k, i in enumerate(ids_all)}
    pos = np.array([board_pts[row[i]] for i in ids])  # (M, 4, 2) squares
    img = np.array([found[i] for i in ids])
    centre = pos.mean(1)
    keep = []
    for a, i in enumerate(ids):
        d = np.hypot(*(centre - centre[a]).T)
        nb = np.nonzero((d > 0) & (d <= NEIGHBOUR_SQUARES))[0]
        if nb.size == 0:
            continue
        side = np.mean(np.hypot(*(img[a] - np.roll(img[a], 1, axis=0)).T)) / np.mean(
            np.hypot(*(pos[a] - np.roll(pos[a], 1, axis=0)).T))  # px per square
        subsets = [nb] + ([np.delete(nb, k) for k in range(nb.size)] if nb.size >= 2 else [])
        best = np.inf
        for sset in subsets:
            H = _homography(pos[sset].reshape(-1, 2), img[sset].reshape(-1, 2))
            if H is None:
                continue
            best = min(best, float(np.hypot(*(_apply(H, centre[a])[0] - img[a].mean(0)))) / side)
            if best <= MARKER_AGREE:
                break
        if best <= MARKER_AGREE:
            keep.append(i)
    return keep


def _predict_corners(cboard, found, keep, ids_all, board_pts):
    """Per inner corner: its predicted pixel, from a homography of the corners of the confirmed
    markers within ``NEIGHBOUR_SQUARES`` of it (at least two markers, nearest first, at most 4),
    and the local map (A (2, 2), Q (2, 3)) of that homography in board squares; NaN where fewer
    than two markers support it."""
    rows, cols = cboard.rows - 1, cboard.cols - 1
    n = rows * cols
    pred = np.full((n, 2), np.nan)
    A = np.full((n, 2, 2), np.nan)
    Q = np.zeros((n, 2, 3))
    if len(keep) < 2:
        return pred, A, Q
    pos = np.array([board_pts[np.nonzero(ids_all == i)[0][0]] for i in keep])  # (M, 4, 2)
    img = np.array([found[i] for i in keep])
    centre = pos.mean(1)
    cc, rr = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    bp = np.column_stack([cc.ravel(), rr.ravel()])
    e = 1e-3
    for k in range(n):
        d = np.hypot(*(centre - bp[k]).T)
        near = np.argsort(d)
        near = near[d[near] <= NEIGHBOUR_SQUARES][:4]
        if near.size < 2:
            continue
        H = _homography(pos[near].reshape(-1, 2), img[near].reshape(-1, 2))
        if H is None:
            continue
        p = bp[k]
        pts = _apply(H, np.array([p, p + [e, 0], p - [e, 0], p + [0, e], p - [0, e], p + [e, e], p - [e, e]]))
        pred[k] = pts[0]
        A[k] = np.column_stack([(pts[1] - pts[2]) / (2 * e), (pts[3] - pts[4]) / (2 * e)])
        dxx = (pts[1] + pts[2] - 2 * pts[0]) / e ** 2
        dyy = (pts[3] + pts[4] - 2 * pts[0]) / e ** 2
        dxy = ((pts[5] + pts[6] - 2 * pts[0]) / e ** 2 - dxx - dyy) / 2
        Q[k] = np.column_stack([dxx / 2, dxy, dyy / 2])
    return pred, A, Q


def _symmetric_radius(cboard):
    """Half-width (squares) of the window around a corner inside which the board is point-symmetric:
    the white gap around the markers plus their black border bit (inner bits differ per marker)."""
    s = cboard.marker / cboard.spacing
    bits = cboard.cv_dictionary().markerSize + 2
    return 0.95 * ((1 - s) / 2 + s / bits)


def _refine(refiner, c, A, Q, rho, rounds=3, inner=4):
    """Point-symmetry Gauss-Newton of corners ``c`` (N, 2) with local maps A, Q; returns the
    refined corners and the fraction of usable (in-image) samples."""
    c = c.copy()
    spacing = np.sqrt(np.abs(np.linalg.det(A)))
    frac = np.ones(len(c))
    med = float(np.median(spacing))
    xy, qq, wk, rho_used = refiner.pattern(med, rho, len(c))
    P2 = refiner._offsets(A, Q, xy, qq)
    lim = 0.5 * rho_used * spacing
    for _ in range(rounds):
        for sg, m in refiner._sigma_groups(_lattice_scale(A)):
            cm = c[m]
            wsum = refiner._gauss_newton(refiner.smoothed(sg), cm, P2[m], wk, lim[m], inner)
            c[m] = cm
            frac[m] = wsum / wk.sum()
    return c, frac


def _colours(refiner, c, A, black_plus, t):
    """Contrast of each corner: mean of its two white-square samples minus its two black ones, at
    +/-t squares along the board's diagonals (smoothed image); and the symmetry residual there."""
    offs = np.array([[1, 1], [-1, -1], [1, -1], [-1, 1]], float) * t
    pts = c[:, None, :] + np.einsum("nij,kj->nki", A, offs)
    vals = np.full((len(c), 4), np.nan)
    for sg, m in refiner._sigma_groups(_lattice_scale(A)):
        if m.any():
            vals[m] = refiner.sample(refiner.smoothed(min(sg, 0.7)), pts[m])[0]
    plus = vals[:, :2].mean(1)   # the (+,+) and (-,-) squares: same colour
    cross = vals[:, 2:].mean(1)
    contrast = np.where(black_plus, cross - plus, plus - cross)
    spread = np.maximum(np.abs(vals[:, 0] - vals[:, 1]), np.abs(vals[:, 2] - vals[:, 3]))
    return contrast, spread


def _checks(refiner, c, p0, A, frac, black_plus, rho, ref_contrast):
    """The checks of refined corners ``c`` predicted at ``p0``: moved at most ``MAX_MOVE``
    squares, window in the image, and (with ``ref_contrast``, the board's median contrast) the
    colours of the corner's id: its white squares brighter than its black ones by 40 % of the
    board's contrast, the two squares of each colour alike."""
    spacing = np.sqrt(np.abs(np.linalg.det(A)))
    with np.errstate(invalid="ignore"):
        moved = np.hypot(*(c - p0).T) / spacing
        good = (moved <= MAX_MOVE) & (frac >= 0.9) & np.all(np.isfinite(c), 1)
    if ref_contrast is not None:
        contrast, spread = _colours(refiner, c, A, black_plus, 0.5 * rho)
        with np.errstate(invalid="ignore"):
            good &= (contrast > 0.4 * ref_contrast) & (spread < 0.35 * abs(ref_contrast))
    return good


def _predict_from_fit(G, nodes):
    """Prediction of grid nodes from the weighted quadratic fit of their placed 5x5 neighbours
    (the constant term of :func:`lenscal.detect.subpixel._local_maps`'s fit)."""
    from .subpixel import _BASIS, _HALF, _OFFX, _OFFY, _WBASIS
    n0, n1 = G.shape[:2]
    Gp = np.full((n0 + 2 * _HALF, n1 + 2 * _HALF, 2), np.nan)
    Gp[_HALF:-_HALF, _HALF:-_HALF] = G
    ii, jj = nodes
    blk = Gp[ii[:, None] + _HALF + _OFFY[None], jj[:, None] + _HALF + _OFFX[None]]
    ok = np.isfinite(blk[..., 0])
    n_nb = ok.sum(1)
    w = np.where(ok, _WBASIS[None], 0.0)
    y = np.where(ok[..., None], blk, 0.0)
    WB = (w[..., None] * _BASIS[None]).transpose(0, 2, 1)
    M = WB @ _BASIS + np.eye(6) * 1e-6
    rhs = WB @ y
    out = np.full((ii.size, 2), np.nan)
    quad = n_nb >= 8
    if quad.any():
        out[quad] = np.linalg.solve(M[quad], rhs[quad])[:, 0]
    lin = (~quad) & (n_nb >= 3)
    if lin.any():
        out[lin] = np.linalg.solve(M[lin][:, :3, :3], rhs[lin][:, :3])[:, 0]
    return out


def detect_charuco(image, cboard: CharucoBoard, *, refine: bool = True) -> DetectionResult:
    """Find the inner corners of the ChArUco board ``cboard`` in ``image`` (grey/BGR array or path).

    Markers are decoded by OpenCV (``ArucoDetector`` + ``refineDetectedMarkers``) and kept when
    their neighbours confirm them; each inner corner with at least two confirmed markers within
    2.3 squares is predicted by their homography, refined by point symmetry over the part of the
    square pattern that is the same around every corner (the white gap and the markers' black
    border; lenscal's sub-pixel method, :mod:`lenscal.detect.subpixel`), then kept only if it moved
    less than 0.15 squares, its window lies in the image, the colours around it are those of its
    id (black squares where the board has them), and it agrees with a leave-one-out fit of its
    neighbouring corners. ``refine=False``: the predictions only (checked the same way).

    Returns a :class:`DetectionResult` over ``(rows-1)*(cols-1)`` corners (row-major by id, NaN
    where not found); ``found`` when at least 6 corners are.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _detect(image, cboard, refine)


def _detect(image, cboard, refine):
    t0 = time.perf_counter()
    if not isinstance(cboard, CharucoBoard):
        raise InputError("`cboard` must be a lenscal.board.CharucoBoard")
    g = _as_float_gray(image)
    h, w = g.shape
    rows, cols = cboard.rows - 1, cboard.cols - 1
    n = rows * cols

    def result(q, msg):
        cnt = int(np.all(np.isfinite(q), 1).sum())
        return DetectionResult(q, cnt >= 6, "charuco" + ("+refine" if refine else "") if cnt >= 6 else "none",
                               msg, cols, rows, (w, h), time.perf_counter() - t0)
    u8 = _as_u8(g)
    found = _markers(u8, cboard)
    ids_all, board_pts = cboard.markers()
    if not found:
        return result(np.full((n, 2), np.nan), "no marker of the board found")
    keep = _consistent_markers(found, ids_all, board_pts)
    pred, A, Q = _predict_corners(cboard, found, keep, ids_all, board_pts)
    ok = np.isfinite(pred[:, 0])
    with np.errstate(invalid="ignore"):
        ok &= (pred[:, 0] >= 0) & (pred[:, 1] >= 0) & (pred[:, 0] <= w - 1) & (pred[:, 1] <= h - 1)
    idx = np.nonzero(ok)[0]
    q = np.full((n, 2), np.nan)
    if idx.size == 0:
        return result(q, f"{len(found)} markers, {len(keep)} confirmed: no corner predicted")
    refiner = _Refiner(g)
    rho = _symmetric_radius(cboard)
    c = pred[idx]
    Ai, Qi = A[idx], Q[idx]
    frac = np.ones(len(idx))
    if refine:
        c, frac = _refine(refiner, c, Ai, Qi, rho)
        # second pass: local maps from the refined neighbours where there are enough of them
        G = np.full((rows, cols, 2), np.nan)
        G.reshape(-1, 2)[idx] = c
        A2, Q2, nb = _local_maps(G, np.unravel_index(idx, (rows, cols)))
        use = nb >= 9
        Ai = np.where(use[:, None, None], A2, Ai)
        Qi = np.where(use[:, None, None], Q2, Qi)
        c2, frac2 = _refine(refiner, c, Ai, Qi, rho, rounds=2)
        c, frac = c2, np.minimum(frac, frac2)
    black_plus = cboard.black_towards_plus().ravel()
    good = _checks(refiner, c, pred[idx], Ai, frac, black_plus[idx], rho, None)
    ref_contrast = float(np.nanmedian(_colours(refiner, c[good], Ai[good], black_plus[idx][good], 0.5 * rho)[0])) \
        if good.any() else np.nan
    good = _checks(refiner, c, pred[idx], Ai, frac, black_plus[idx], rho, ref_contrast)
    q[idx[good]] = c[good]
    G = q.reshape(rows, cols, 2)
    _drop_outliers(G, thr=LOO_THRESHOLD)
    # growth: corners next to accepted ones (no marker prediction, or one that failed) predicted
    # from the accepted neighbours' local quadratic map, refined and checked the same way
    if refine and np.isfinite(ref_contrast):
        tried = np.zeros((rows, cols), bool)
        for _ in range(4):
            placed = np.isfinite(G[..., 0])
            nb = cv2.filter2D(placed.astype(np.float32), -1, np.ones((3, 3), np.float32),
                              borderType=cv2.BORDER_CONSTANT)
            todo = ~placed & ~tried & (nb >= 3)
            if not todo.any():
                break
            tried |= todo
            nodes = np.nonzero(todo)
            A3, Q3, n3 = _local_maps(G, nodes)
            p3 = _predict_from_fit(G, nodes)
            sel = (n3 >= 4) & np.all(np.isfinite(p3), 1)
            with np.errstate(invalid="ignore"):
                sel &= (p3[:, 0] >= 0) & (p3[:, 1] >= 0) & (p3[:, 0] <= w - 1) & (p3[:, 1] <= h - 1)
            if not sel.any():
                break
            ii, jj = nodes[0][sel], nodes[1][sel]
            c3, f3 = _refine(refiner, p3[sel], A3[sel], Q3[sel], rho)
            k3 = ii * cols + jj
            ok3 = _checks(refiner, c3, p3[sel], A3[sel], f3, black_plus[k3], rho, ref_contrast)
            if not ok3.any():
                break
            trial = G.copy()
            trial[ii[ok3], jj[ok3]] = c3[ok3]
            _drop_outliers(trial, thr=LOO_THRESHOLD)
            G[:] = trial
    # neighbours: leave-one-out quadratic fit of the 5x5 neighbourhood (where there are 7+)
    with np.errstate(invalid="ignore"):
        out = (q[:, 0] < -0.5) | (q[:, 1] < -0.5) | (q[:, 0] > w - 0.5) | (q[:, 1] > h - 0.5)
    q[out] = np.nan
    cnt = int(np.all(np.isfinite(q), 1).sum())
    msg = (f"{len(found)} markers ({len(keep)} confirmed), {idx.size} corners predicted, {cnt} kept"
           )
    return result(q, msg)


def opencv_charuco(image, cboard: CharucoBoard) -> np.ndarray:
    """OpenCV's own ``cv2.aruco.CharucoDetector`` alone (for comparison): corners (N, 2) by id,
    NaN where it reports none."""
    g = _as_float_gray(image)
    det = cv2.aruco.CharucoDetector(cboard.cv_board())
    cc, ci, _, _ = det.detectBoard(_as_u8(g))
    q = np.full(((cboard.rows - 1) * (cboard.cols - 1), 2), np.nan)
    if ci is not None and len(ci):
        q[np.asarray(ci).ravel()] = np.asarray(cc, float).reshape(-1, 2)
    return q
