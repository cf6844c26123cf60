"""ChArUco corners of one image: markers decoded by OpenCV, every corner predicted from the
markers around it, refined by lenscal's point-symmetry method and checked against the markers,
its neighbours and the colours of the board (see ``docs/detection.md``, "ChArUco boards").

A wrong corner is worse than a missing one: a corner is reported only when every check passes.
Pixels: (0, 0) is the centre of the top-left pixel, as OpenCV's aruco marker corners.
Board frame: squares, lenscal's inner corner (c, r) at (c, r) (:class:`lenscal.board.CharucoBoard`).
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
from .subpixel import _lattice_scale, _local_maps, _Refiner

__all__ = ["detect_charuco", "opencv_charuco", "MIN_CORNERS"]

NEIGHBOUR_SQUARES = 2.3   # markers this close (board distance, squares) support a marker or a corner
MARKER_AGREE = 0.5        # a marker's centre agrees with its neighbours' prediction within this (squares)
MAX_MOVE = 0.15           # refinement may move a corner this far from its prediction (squares)
NEIGHBOUR_AGREE = 0.2     # a corner agrees with the homography of its refined 5x5 neighbours (lattice steps)
NEIGHBOUR_AGREE_NEAR = 0.1  # ... of its 3x3 neighbours, where they fix one (true corners: < 0.08)
MAX_ASYMMETRY = 0.07      # RMS point-symmetry residual in the window, of the board's contrast (true: < 0.03)
MIN_CORNERS = 6           # a view with fewer corners is not ``found``


def _homographies(src, dst, w):
    """Batched normalised DLT: homographies H (N, 3, 3) mapping ``src`` (N, M, 2) to ``dst``
    (N, M, 2), least squares with weights ``w`` (N, M) (0 = unused point). NaN where fewer than 4
    points have weight (the caller ensures no 3 of 4 are collinear)."""
    src = np.nan_to_num(np.asarray(src, float))
    dst = np.nan_to_num(np.asarray(dst, float))
    w = np.asarray(w, float)
    sw = np.maximum(w.sum(1), 1e-300)
    out = np.full((len(w), 3, 3), np.nan)
    ok = (w > 0).sum(1) >= 4
    if not ok.any():
        return out
    src, dst, w, sw = src[ok], dst[ok], w[ok], sw[ok]

    def norm(p):
        m = np.einsum("nm,nmk->nk", w, p) / sw[:, None]
        d = p - m[:, None]
        s = np.sqrt(2.0 / np.maximum(np.einsum("nm,nmk->n", w, d * d) / sw, 1e-300))
        return d * s[:, None, None], m, s
    xs, ms, ss = norm(src)
    xd, md, sd = norm(dst)
    x, y = xs[..., 0], xs[..., 1]
    u, v = xd[..., 0], xd[..., 1]
    z, o = np.zeros_like(x), np.ones_like(x)
    r1 = np.stack([x, y, o, z, z, z, -u * x, -u * y, -u], -1)
    r2 = np.stack([z, z, z, x, y, o, -v * x, -v * y, -v], -1)
    R = np.concatenate([r1, r2], 1)  # (N, 2M, 9)
    M = np.matmul(R.transpose(0, 2, 1) * np.concatenate([w, w], 1)[:, None, :], R)
    # h33 = 1 (normalised: the points' centroids correspond, so h33 is far from 0)
    M8 = M[:, :8, :8] + np.eye(8) * (1e-12 * np.trace(M, axis1=1, axis2=2))[:, None, None]
    h = np.concatenate([np.linalg.solve(M8, -M[:, :8, 8:])[..., 0], np.ones((len(M), 1))], 1).reshape(-1, 3, 3)
    Ts = np.zeros_like(h)
    Ts[:, 0, 0] = Ts[:, 1, 1] = ss
    Ts[:, :2, 2] = -ss[:, None] * ms
    Ts[:, 2, 2] = 1
    Ti = np.zeros_like(h)
    Ti[:, 0, 0] = Ti[:, 1, 1] = 1 / sd
    Ti[:, :2, 2] = md
    Ti[:, 2, 2] = 1
    out[ok] = Ti @ h @ Ts
    return out


def _maps(H, p):
    """Image of board points ``p`` (N, 2) under homographies H (N, 3, 3), and the local maps there:
    ``x(p + d) ~ x + A d + Q (dx^2, dx dy, dy^2)``, A (N, 2, 2), Q (N, 2, 3)."""
    ph = np.concatenate([p, np.ones((len(p), 1))], 1)
    hp = np.einsum("nij,nj->ni", H, ph)
    c = hp[:, 2:3]
    x = hp[:, :2] / c
    A = (H[:, :2, :2] - x[:, :, None] * H[:, None, 2, :2]) / c[:, :, None]  # A[n, k, i] = dx_k/dp_i
    h3 = H[:, 2, :2]
    # d2x_k / dp_i dp_j = -(h3_j A_ki + h3_i A_kj) / c
    dxx = -2 * h3[:, None, 0] * A[:, :, 0] / c
    dyy = -2 * h3[:, None, 1] * A[:, :, 1] / c
    dxy = -(h3[:, None, 1] * A[:, :, 0] + h3[:, None, 0] * A[:, :, 1]) / c
    return x, A, np.stack([dxx / 2, dxy, dyy / 2], -1)


def _markers(u8, cboard, ids_all):
    """Decoded markers of the board: ``{id: (4, 2) image corners}`` (OpenCV's ArucoDetector with
    sub-pixel corners, then refineDetectedMarkers; ids not on the board and ids decoded twice are
    dropped)."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cboard.cv_dictionary(), params)
    corners, ids, rejected = det.detectMarkers(u8)
    if ids is not None and len(ids) and len(rejected):
        try:
            corners, ids, _, _ = det.refineDetectedMarkers(u8, cboard.cv_board(), corners, ids, rejected)
        except cv2.error:
            pass
    if ids is None:
        return {}
    board_ids = set(ids_all.tolist())
    seen = {}
    for c, i in zip(corners, np.asarray(ids).ravel()):
        seen.setdefault(int(i), []).append(np.asarray(c, float).reshape(4, 2))
    return {i: cs[0] for i, cs in seen.items() if i in board_ids and len(cs) == 1}


def _confirmed_markers(found, pos_of):
    """The ids of the markers confirmed by their neighbours (decoded markers within
    ``NEIGHBOUR_SQUARES``): the homography of the neighbours' corners (all of them, or all but
    one, whichever agrees best) predicts the marker's centre within ``MARKER_AGREE`` squares (of
    the marker's own size in the image). Markers lie >= 1.4 squares apart, so a marker decoded
    with a wrong id is off by at least that much; a marker without a decoded neighbour is not
    confirmed."""
    ids = np.array(sorted(found))
    m = len(ids)
    if m < 2:
        return []
    pos = np.array([pos_of[i] for i in ids])  # (M, 4, 2) squares
    img = np.array([found[i] for i in ids])   # (M, 4, 2) px
    centre = pos.mean(1)
    D = np.hypot(*(centre[:, None] - centre[None]).transpose(2, 0, 1))
    NB = (D > 0) & (D <= NEIGHBOUR_SQUARES)
    owner, sets = [], []
    for a in range(m):  # the neighbour sets of every marker: all, then each left out
        nb = np.nonzero(NB[a])[0]
        if nb.size == 0:
            continue
        owner.append(a)
        sets.append(nb)
        if nb.size >= 2:
            for k in range(nb.size):
                owner.append(a)
                sets.append(np.delete(nb, k))
    if not owner:
        return []
    owner = np.array(owner)
    width = max(len(s) for s in sets)
    idx = np.zeros((len(sets), width), int)
    use = np.zeros((len(sets), width), bool)
    for r, s in enumerate(sets):
        idx[r, :len(s)] = s
        use[r, :len(s)] = True
    S = len(owner)
    H = _homographies(pos[idx].reshape(S, 4 * width, 2), img[idx].reshape(S, 4 * width, 2),
                      np.repeat(use, 4, axis=1))
    pred, _, _ = _maps(H, centre[owner])
    side = np.mean(np.hypot(*(img - np.roll(img, 1, axis=1)).transpose(2, 0, 1)), axis=1) / np.mean(
        np.hypot(*(pos - np.roll(pos, 1, axis=1)).transpose(2, 0, 1)), axis=1)  # px per square
    err = np.hypot(*(pred - img.mean(1)[owner]).T) / side[owner]
    best = np.full(m, np.inf)
    np.fmin.at(best, owner, np.where(np.isfinite(err), err, np.inf))
    return [int(i) for i in ids[best <= MARKER_AGREE]]


def _predict_corners(shape, found, keep, pos_of):
    """Per inner corner (row-major over ``shape`` = (rows, cols)): its predicted pixel from the
    homography of the corners of the (at most 4) nearest confirmed markers within
    ``NEIGHBOUR_SQUARES``, at least two, and the local maps (A, Q) of that homography; NaN where
    fewer than two markers support it."""
    rows, cols = shape
    n = rows * cols
    cc, rr = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    bp = np.column_stack([cc.ravel(), rr.ravel()])
    if len(keep) < 2:
        return np.full((n, 2), np.nan), np.full((n, 2, 2), np.nan), np.zeros((n, 2, 3))
    pos = np.array([pos_of[i] for i in keep])  # (M, 4, 2)
    img = np.array([found[i] for i in keep])
    d = np.hypot(*(pos.mean(1)[None] - bp[:, None]).transpose(2, 0, 1))  # (n, M)
    k = min(4, len(keep))
    near = np.argsort(d, axis=1)[:, :k]
    use = np.take_along_axis(d, near, 1) <= NEIGHBOUR_SQUARES
    use &= (use.sum(1) >= 2)[:, None]
    H = _homographies(pos[near].reshape(n, 4 * k, 2), img[near].reshape(n, 4 * k, 2), np.repeat(use, 4, axis=1))
    return _maps(H, bp)


def _window(G, nodes, exclude_self, half=2):
    """The placed nodes of the (2 half + 1)^2 neighbourhood of grid ``nodes`` (i, j) of ``G``
    (rows, cols, 2): board offsets (S, 2), their pixels (N, S, 2), weights (N, S) (Gaussian,
    sigma 1.5 steps; 0 = not placed) and whether they fix a homography (two rows or two columns
    of the window with two nodes each: no three of some four are collinear)."""
    rows, cols = G.shape[:2]
    n = 2 * half + 1
    off = np.stack(np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1)), -1).reshape(-1, 2)  # (dx, dy)
    Gp = np.full((rows + 2 * half, cols + 2 * half, 2), np.nan)
    Gp[half:rows + half, half:cols + half] = G
    ii, jj = nodes
    blk = Gp[ii[:, None] + half + off[None, :, 1], jj[:, None] + half + off[None, :, 0]]  # (N, S, 2)
    ok = np.isfinite(blk[..., 0])
    if exclude_self:
        ok[:, n * n // 2] = False
    w = np.where(ok, np.exp(-(off ** 2).sum(1) / (2 * 1.5 ** 2))[None], 0.0)
    g = ok.reshape(-1, n, n)
    fixed = ((g.sum(2) >= 2).sum(1) >= 2) | ((g.sum(1) >= 2).sum(1) >= 2)
    return off.astype(float), blk, w, fixed


def _neighbour_prediction(G, nodes, exclude_self=True, half=2):
    """Prediction of grid nodes by the homography of their placed (2 half + 1)^2 neighbours:
    pixel (N, 2), local maps A (N, 2, 2), Q (N, 2, 3); NaN where the neighbours do not fix one."""
    off, blk, w, fixed = _window(G, nodes, exclude_self, half)
    n = len(nodes[0])
    H = _homographies(np.broadcast_to(off, (n,) + off.shape), blk, np.where(fixed[:, None], w, 0.0))
    return _maps(H, np.zeros((n, 2)))


def _disagreement(G, nodes):
    """Distance of grid nodes from the homography of their neighbours (themselves left out), in
    units of its threshold: ``NEIGHBOUR_AGREE_NEAR`` shortest lattice steps from the 3x3
    neighbours where they fix a homography (less lens curvature over the window), else
    ``NEIGHBOUR_AGREE`` from the 5x5 ones; each lowered to 4 times the 90th percentile of the
    view's residuals (at most 4-fold: weakly distorted views are held tighter); NaN where
    neither fixes a homography."""
    out = np.full(len(nodes[0]), np.nan)
    for half, thr in ((2, NEIGHBOUR_AGREE), (1, NEIGHBOUR_AGREE_NEAR)):
        p, A, _ = _neighbour_prediction(G, nodes, half=half)
        with np.errstate(invalid="ignore"):
            r = np.hypot(*(G[nodes] - p).T) / _lattice_scale(A)
        fin = np.isfinite(r)
        if fin.sum() >= 10:  # the view's own lens curvature: 4 x its 90th percentile, if less
            thr = float(np.clip(4 * np.percentile(r[fin], 90), thr / 4, thr))
        out = np.where(fin, r / thr, out)
    return out


def _drop_disagreeing(G, rounds=6):
    """Remove, worst first, the nodes of ``G`` (rows, cols, 2) that disagree with their
    neighbours (:func:`_disagreement` > 1); nodes whose neighbours do not fix a homography are
    not judged here (their markers vouch for them). In place; returns the number removed."""
    removed = 0
    for _ in range(rounds):
        placed = np.isfinite(G[..., 0])
        nodes = np.nonzero(placed)
        if not nodes[0].size:
            break
        R = np.zeros(G.shape[:2], np.float32)
        R[nodes] = np.nan_to_num(_disagreement(G, nodes))
        bad = R > 1.0
        if not bad.any():
            break
        worst = bad & (R >= cv2.dilate(R, np.ones((5, 5), np.uint8)))
        G[worst] = np.nan
        removed += int(worst.sum())
    return removed


def _symmetric_radius(cboard):
    """Half-width (squares) of the window around a corner inside which the board is point-symmetric:
    the white gap around the markers plus their black border bit (inner bits differ per marker)."""
    s = cboard.marker / cboard.spacing
    bits = cboard.cv_dictionary().markerSize + 2
    return 0.95 * ((1 - s) / 2 + s / bits)


def _refine(refiner, c, A, Q, rho, rounds=3, inner=4):
    """Point-symmetry Gauss-Newton of corners ``c`` (N, 2) with local maps A, Q (window +/-rho
    squares, at most the refiner's cap in px); returns the refined corners and the fraction of
    usable (in-image) samples."""
    c = c.copy()
    frac = np.ones(len(c))
    if not len(c):
        return c, frac
    spacing = np.sqrt(np.abs(np.linalg.det(A)))
    xy, qq, wk, rho_used = refiner.pattern(float(np.median(spacing)), rho, len(c))
    P2 = refiner._offsets(A, Q, xy, qq)
    lim = 0.5 * rho_used * spacing
    for _ in range(rounds):
        for sg, m in refiner._sigma_groups(_lattice_scale(A)):
            cm = c[m]
            wsum = refiner._gauss_newton(refiner.smoothed(sg), cm, P2[m], wk, lim[m], inner)
            c[m] = cm
            frac[m] = wsum / wk.sum()
    return c, frac


def _asymmetry(refiner, c, A, Q, rho):
    """Weighted RMS of the point-symmetry residuals r = I(c + P+) - I(c + P-) of corners ``c``
    (N, 2) over their refinement windows, less their best linear function of the offset (a smooth
    illumination gradient: r = 2 g.(P+ - c)), grey levels, NaN without usable samples. An
    occluder, a shadow edge or clutter in the window breaks the symmetry of a true corner."""
    out = np.full(len(c), np.nan)
    if not len(c):
        return out
    spacing = np.sqrt(np.abs(np.linalg.det(A)))
    xy, qq, wk, _ = refiner.pattern(float(np.median(spacing)), rho, len(c))
    P2 = refiner._offsets(A, Q, xy, qq)
    K = len(wk)
    for sg, m in refiner._sigma_groups(_lattice_scale(A)):
        v, _, _ = refiner.sample(refiner.smoothed(sg), c[m, None, :] + P2[m])
        r = v[:, :K] - v[:, K:]
        ok = np.isfinite(r)
        w = np.where(ok, wk[None], 0.0)
        r = np.where(ok, r, 0.0)
        L = (P2[m, :K] - P2[m, K:]) / 2  # (n, K, 2) half the pair's separation, px
        WL = w[..., None] * L
        M = np.einsum("nki,nkj->nij", WL, L) + np.eye(2) * 1e-9
        g = np.linalg.solve(M, np.einsum("nki,nk->ni", WL, r)[..., None])[..., 0]
        res = r - np.einsum("nki,ni->nk", L, g)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[m] = np.sqrt((w * res ** 2).sum(1) / w.sum(1))
    return out


def _colours(refiner, c, A, black_plus, t):
    """Contrast of each corner: mean of its two white-square samples minus its two black ones, at
    +/-t squares along the board's diagonals (smoothed image); and the larger difference within
    a colour."""
    offs = np.array([[1, 1], [-1, -1], [1, -1], [-1, 1]], float) * t
    pts = c[:, None, :] + np.einsum("nij,kj->nki", A, offs)
    vals = np.full((len(c), 4), np.nan)
    for sg, m in refiner._sigma_groups(_lattice_scale(A)):
        if m.any():
            vals[m] = refiner.sample(refiner.smoothed(sg), pts[m])[0]
    plus = vals[:, :2].mean(1)   # the (+,+) and (-,-) squares: same colour
    cross = vals[:, 2:].mean(1)
    contrast = np.where(black_plus, cross - plus, plus - cross)
    spread = np.maximum(np.abs(vals[:, 0] - vals[:, 1]), np.abs(vals[:, 2] - vals[:, 3]))
    return contrast, spread


def _checks(refiner, c, p0, A, Q, frac, black_plus, rho, ref_contrast):
    """The checks of refined corners ``c`` predicted at ``p0`` (local maps A, Q): moved at most
    ``MAX_MOVE`` squares, window in the image (90 % of its weight), and (with ``ref_contrast``,
    the board's median contrast) the colours of the corner's id (its white squares brighter than
    its black ones by 40 % of the board's contrast, the two squares of each colour alike) and its
    point symmetry (:func:`_asymmetry` at most ``MAX_ASYMMETRY`` of the contrast)."""
    spacing = np.sqrt(np.abs(np.linalg.det(A)))
    with np.errstate(invalid="ignore"):
        moved = np.hypot(*(c - p0).T) / spacing
        good = (moved <= MAX_MOVE) & (frac >= 0.9) & np.all(np.isfinite(c), 1)
    if ref_contrast is not None:
        contrast, spread = _colours(refiner, c, A, black_plus, 0.5 * rho)
        with np.errstate(invalid="ignore"):
            good &= (contrast > 0.4 * ref_contrast) & (spread < 0.35 * abs(ref_contrast))
        if good.any():
            asym = np.full(len(c), np.inf)
            asym[good] = _asymmetry(refiner, c[good], A[good], Q[good], rho)
            with np.errstate(invalid="ignore"):
                good &= asym <= MAX_ASYMMETRY * ref_contrast
    return good


def _in_image(p, w, h, margin=0.0):
    with np.errstate(invalid="ignore"):
        return (p[:, 0] >= margin - 0.5) & (p[:, 1] >= margin - 0.5) & (p[:, 0] <= w - 0.5 - margin) & \
            (p[:, 1] <= h - 0.5 - margin)


def detect_charuco(image, cboard: CharucoBoard, *, refine: bool = True) -> DetectionResult:
    """Find the inner corners of the ChArUco board ``cboard`` in ``image`` (grey/BGR array or path).

    Markers are decoded by OpenCV (``ArucoDetector`` + ``refineDetectedMarkers``) and kept when
    their neighbours confirm them; each inner corner with at least two confirmed markers within
    2.3 squares is predicted by their homography and refined by point symmetry over the part of
    the pattern that is the same around every corner (the white gap and the markers' black
    border; lenscal's sub-pixel method, :mod:`lenscal.detect.subpixel`), a second time with the
    local maps of its refined neighbours. A corner is kept only if it moved less than 0.15
    squares, its window lies in the image, the colours around it are those of its id, and it
    lies within 0.2 lattice steps of the homography of its refined 5x5 neighbours (left out).
    Corners next to kept ones (no marker prediction, e.g. markers cut by the image border) are
    then predicted by that homography, refined and checked the same way. ``refine=False``: the
    markers' predictions only (OpenCV's method, checked by markers only).

    Returns a :class:`DetectionResult` over the ``(rows-1)*(cols-1)`` corners (row-major by id,
    NaN where not found); ``found`` when at least ``MIN_CORNERS`` are.
    """
    if not isinstance(cboard, CharucoBoard):
        raise InputError("`cboard` must be a lenscal.board.CharucoBoard")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _detect(image, cboard, refine)


def _gray_u8(image):
    """(float grey, uint8 grey) of an image array or path; a uint8 grey array is used as is."""
    if isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 2:
        return image.astype(np.float32), image
    g = _as_float_gray(image)
    return g, _as_u8(g)


def _detect(image, cboard, refine):
    t0 = time.perf_counter()
    g, u8 = _gray_u8(image)
    h, w = g.shape
    rows, cols = cboard.rows - 1, cboard.cols - 1
    n = rows * cols
    stats = {}

    def result(q, msg):
        q[~_in_image(q, w, h)] = np.nan
        cnt = int(np.all(np.isfinite(q), 1).sum())
        found = cnt >= MIN_CORNERS
        if not found and not msg:
            msg = f"only {cnt} corners found (at least {MIN_CORNERS} needed)"
        return DetectionResult(q, found, ("charuco+refine" if refine else "charuco") if found else "none",
                               msg, cols, rows, (w, h), time.perf_counter() - t0)
    ids_all, pts = cboard.markers()
    pos_of = dict(zip(ids_all.tolist(), pts))
    found = _markers(u8, cboard, ids_all)
    q = np.full((n, 2), np.nan)
    if not found:
        return result(q, "no marker of the board found")
    keep = _confirmed_markers(found, pos_of)
    pred, A, Q = _predict_corners((rows, cols), found, keep, pos_of)
    idx = np.nonzero(np.isfinite(pred[:, 0]) & _in_image(pred, w, h))[0]
    stats = f"{len(found)} markers ({len(keep)} confirmed), {idx.size} corners predicted"
    if idx.size == 0:
        return result(q, stats + ": none in the image")
    if not refine:
        q[idx] = pred[idx]
        return result(q, "" if idx.size >= MIN_CORNERS else stats)
    refiner = _Refiner(g)
    rho = _symmetric_radius(cboard)
    black_plus = cboard.black_towards_plus().ravel()
    c, frac = _refine(refiner, pred[idx], A[idx], Q[idx], rho)
    # second pass: local maps from the refined neighbours where there are enough of them
    G = np.full((rows, cols, 2), np.nan)
    G.reshape(-1, 2)[idx] = c
    A2, Q2, nb = _local_maps(G, np.unravel_index(idx, (rows, cols)))
    use = (nb >= 9)[:, None, None]
    Ai, Qi = np.where(use, A2, A[idx]), np.where(use, Q2, Q[idx])
    c2, frac2 = _refine(refiner, c, Ai, Qi, rho, rounds=2)
    frac = np.minimum(frac, frac2)
    good = _checks(refiner, c2, pred[idx], Ai, Qi, frac, black_plus[idx], rho, None)
    ref_contrast = float(np.nanmedian(_colours(refiner, c2[good], Ai[good], black_plus[idx][good], 0.5 * rho)[0])) \
        if good.any() else np.nan
    if not np.isfinite(ref_contrast) or ref_contrast <= 0:
        return result(q, stats + ": no corner passed the checks")
    good &= _checks(refiner, c2, pred[idx], Ai, Qi, frac, black_plus[idx], rho, ref_contrast)
    q[idx[good]] = c2[good]
    G = q.reshape(rows, cols, 2)  # a view of q
    _drop_disagreeing(G)
    # growth: corners next to kept ones predicted by the homography of their kept neighbours,
    # refined and checked the same way (markers cut by the image border leave such corners)
    tried = np.zeros((rows, cols), bool)
    grown = 0
    for _ in range(6):
        placed = np.isfinite(G[..., 0])
        nb3 = cv2.filter2D(placed.astype(np.float32), -1, np.ones((3, 3), np.float32),
                           borderType=cv2.BORDER_CONSTANT)
        todo = ~placed & ~tried & (nb3 >= 2.5)
        if not todo.any():
            break
        tried |= todo
        nodes = np.nonzero(todo)
        p3, A3, Q3 = _neighbour_prediction(G, nodes, exclude_self=False)
        sel = np.isfinite(p3[:, 0]) & _in_image(p3, w, h)
        if not sel.any():
            continue
        ii, jj = nodes[0][sel], nodes[1][sel]
        c3, f3 = _refine(refiner, p3[sel], A3[sel], Q3[sel], rho)
        k3 = ii * cols + jj
        ok3 = _checks(refiner, c3, p3[sel], A3[sel], Q3[sel], f3, black_plus[k3], rho, ref_contrast)
        if not ok3.any():
            continue
        G[ii[ok3], jj[ok3]] = c3[ok3]
        grown += int(ok3.sum())
        _drop_disagreeing(G)
    cnt = int(np.all(np.isfinite(q), 1).sum())
    return result(q, "" if cnt >= MIN_CORNERS else f"{stats}, {cnt} kept ({grown} grown from neighbours)")


def opencv_charuco(image, cboard: CharucoBoard) -> np.ndarray:
    """OpenCV's own ``cv2.aruco.CharucoDetector`` alone (for comparison): corners (N, 2) by id,
    NaN where it reports none."""
    _, u8 = _gray_u8(image)
    det = cv2.aruco.CharucoDetector(cboard.cv_board())
    cc, ci, _, _ = det.detectBoard(u8)
    q = np.full(((cboard.rows - 1) * (cboard.cols - 1), 2), np.nan)
    if ci is not None and len(ci):
        q[np.asarray(ci).ravel()] = np.asarray(cc, float).reshape(-1, 2)
    return q
