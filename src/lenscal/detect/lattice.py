"""Growing a lattice of corners from saddle candidates: predictions of empty nodes from placed
ones, the seed, the growth, the board window, the canonical corner order."""
from __future__ import annotations

import cv2
import numpy as np

from .saddles import _bilinear, _edge_dirs, _polarity, _unit_hessians

_PRED_OFFS = [(1, 0), (2, 0), (-1, 0), (-2, 0), (0, 1), (0, 2), (0, -1), (0, -2), (1, 1), (1, -1), (-1, 1), (-1, -1)]


_PRED_DI = np.array([o[0] for o in _PRED_OFFS])


_PRED_DJ = np.array([o[1] for o in _PRED_OFFS])


_PRED_AT = {o: k for k, o in enumerate(_PRED_OFFS)}


def _prediction_matrices():
    """Coefficients (8, 12) of the 8 predictions of a cell from its 12 neighbours of _PRED_OFFS
    (4 linear extrapolations along rows/columns, 4 parallelograms), the neighbours each needs,
    and the coefficients (20, 12) of the lattice vectors each sees (1 per extrapolation, 4 per
    parallelogram)."""
    at = _PRED_AT
    M = np.zeros((8, 12))
    L = np.zeros((20, 12))
    for k, (di, dj) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
        M[k, at[di, dj]], M[k, at[2 * di, 2 * dj]] = 2.0, -1.0
        L[k, at[di, dj]], L[k, at[2 * di, 2 * dj]] = 1.0, -1.0
    for k, (di, dj) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        a, b, c = at[di, 0], at[0, dj], at[di, dj]
        M[4 + k, a], M[4 + k, b], M[4 + k, c] = 1.0, 1.0, -1.0
        r = 4 + k  # vector v of parallelogram k in row 4 + 4 v + k: 4 blocks of 4 columns
        L[r, a], L[r, c] = 1.0, -1.0  # a - c
        L[r + 4, b], L[r + 4, c] = 1.0, -1.0  # b - c
        L[r + 8, a], L[r + 8, b] = 1.0, -1.0  # a - b
        L[r + 12, a], L[r + 12, b], L[r + 12, c] = 1.0, 1.0, -2.0  # a + b - 2c
    return M, M != 0, L, L != 0


_PRED_M, _PRED_NEED, _PRED_L, _PRED_LNEED = _prediction_matrices()


_PRED_M_T, _PRED_L_T = _PRED_M.T.copy(), _PRED_L.T.copy()


_PRED_NEED_T, _PRED_LNEED_T = _PRED_NEED.T.astype(np.float64), _PRED_LNEED.T.astype(np.float64)


def _predict(pp, fi, fj):
    """Predicted positions of grid cells (fi, fj) of the 2-padded position grid ``pp`` from their
    placed neighbours; returns (pred (F, 2), lattice (F,), count (F,)) where ``lattice`` is the
    shortest lattice vector seen (edges and diagonals: under strong shear a diagonal is the
    shortest, and it bounds how far a prediction may be from the right node)."""
    W = pp.shape[1]
    lin = ((fi + 2) * W + (fj + 2))[:, None] + (_PRED_DI * W + _PRED_DJ)[None]
    B = np.take(pp.reshape(-1, 2), lin, axis=0)  # (F, 12, 2); take: much faster than fancy indexing
    Bx, By = B[..., 0], B[..., 1]
    miss = np.isnan(Bx)
    Bx = np.where(miss, 0.0, Bx)
    By = np.where(miss, 0.0, By)
    missf = miss.astype(np.float64)
    okp = (missf @ _PRED_NEED_T) == 0  # (F, 8): every neighbour the prediction needs is placed
    oks = (missf @ _PRED_LNEED_T) == 0  # (F, 20)
    vx, vy = Bx @ _PRED_L_T, By @ _PRED_L_T  # (F, 20) lattice vectors
    sq = np.where(oks, vx * vx + vy * vy, np.inf)
    diag = np.minimum(np.minimum(sq[:, 4:8], sq[:, 8:12]), np.minimum(sq[:, 12:16], sq[:, 16:20]))
    sps = np.where(okp, np.concatenate([sq[:, :4], diag], 1), np.inf)  # (F, 8)
    w = okp.astype(np.float64)
    cnt = okp.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        pred = np.column_stack([np.einsum("fp,fp->f", Bx @ _PRED_M_T, w),
                                np.einsum("fp,fp->f", By @ _PRED_M_T, w)]) / cnt[:, None]
        spc = np.sqrt(sps.min(1))
    return pred, spc, cnt


def _seed(P, H, tree, s, max_angle_deg=22.0):
    """The 4 edge neighbours of candidate ``s`` (+a, -a, +b, -b) or None."""
    d1, d2 = _edge_dirs(H[s:s + 1])
    k = min(17, len(P))
    _, nb = tree.query(P[s], k=k)
    nb = nb[1:]
    vec = P[nb] - P[s]
    nrm = np.hypot(vec[:, 0], vec[:, 1])
    opp = _polarity(H[nb], H[s][None]) < 0
    out = []
    cmax = np.cos(np.deg2rad(max_angle_deg))
    for d in (d1[0], -d1[0], d2[0], -d2[0]):
        cosang = vec @ d / np.maximum(nrm, 1e-9)
        ok = (cosang > cmax) & opp
        if not ok.any():
            return None
        out.append(nb[np.argmin(np.where(ok, nrm, np.inf))])
    pa, ma, pb, mb = (P[o] - P[s] for o in out)
    ra = np.hypot(*pa) / max(np.hypot(*ma), 1e-9)
    rb = np.hypot(*pb) / max(np.hypot(*mb), 1e-9)
    if not (0.5 < ra < 2.0 and 0.5 < rb < 2.0):
        return None
    return out


def _grow(P, H, tree, s, size, tol=0.3, Hn=None):
    """Grow a grid from seed candidate ``s``; returns the (size, size) array of candidate indices.
    ``Hn``: the Hessians normalised for the polarity test (computed if not given)."""
    nb = _seed(P, H, tree, s)
    if nb is None:
        return None
    if Hn is None:
        Hn = _unit_hessians(H)
    o = size // 2
    idx = -np.ones((size, size), np.intp)
    pp = np.full((size + 4, size + 4, 2), np.nan)
    used = np.zeros(len(P), bool)
    for (i, j), k in zip(((o, o), (o, o + 1), (o, o - 1), (o + 1, o), (o - 1, o)), [s] + list(nb)):
        idx[i, j] = k
        pp[i + 2, j + 2] = P[k]
        used[k] = True
    idxp = -np.ones((size + 2, size + 2), np.intp)
    idxp[1:-1, 1:-1] = idx
    ker5 = np.ones((5, 5), np.uint8)
    filled = (idx >= 0).astype(np.uint8)
    recent = filled.copy()
    inner = np.zeros((size, size), bool)
    inner[2:-2, 2:-2] = True
    n4i = np.array([1, -1, 0, 0])
    n4j = np.array([0, 0, 1, -1])
    for _ in range(4 * size):
        # empty cells whose predictors (up to 2 nodes away) changed: the others would be refused
        # again (cells with no placed neighbour get no prediction)
        front = (cv2.dilate(recent, ker5) > 0) & (filled == 0) & inner
        fi, fj = np.nonzero(front)
        if fi.size == 0:
            break
        pred, spc, cnt = _predict(pp, fi, fj)
        has = cnt > 0
        if not has.any():
            break
        fi, fj, pred, spc = fi[has], fj[has], pred[has], spc[has]
        dd, kk = tree.query(pred, k=1)
        # polarity: opposite to every placed 4-neighbour
        kn = idxp[(fi + 1)[:, None] + n4i[None], (fj + 1)[:, None] + n4j[None]]  # (F, 4)
        bad = (kn >= 0) & (_polarity(Hn[kk][:, None, :], Hn[np.maximum(kn, 0)]) > 0.3)
        ok = (dd < tol * spc) & ~used[kk] & ~bad.any(1)
        if not ok.any():
            break
        fi, fj, kk, dd = fi[ok], fj[ok], kk[ok], dd[ok]
        order = np.argsort(dd)
        _, first = np.unique(kk[order], return_index=True)
        sel = order[first]
        fi, fj, kk = fi[sel], fj[sel], kk[sel]
        idx[fi, fj] = kk
        idxp[fi + 1, fj + 1] = kk
        pp[fi + 2, fj + 2] = P[kk]
        used[kk] = True
        filled[fi, fj] = 1
        recent[:] = 0
        recent[fi, fj] = 1
    return idx


def _is_sublattice(idx, P, tree, frac=0.3):
    """True when the grid grew on a sublattice (e.g. the diagonals, where polarity is unreliable on
    tiny squares): unused candidates then sit at the centres of its cells."""
    pos = np.where((idx >= 0)[..., None], P[np.maximum(idx, 0)], np.nan)
    cells = 0.25 * (pos[:-1, :-1] + pos[:-1, 1:] + pos[1:, :-1] + pos[1:, 1:])
    ok = np.isfinite(cells[..., 0])
    if ok.sum() < 4:
        return False
    d1 = np.hypot(*np.moveaxis(pos[:-1, 1:] - pos[1:, :-1], -1, 0))[ok]
    d2 = np.hypot(*np.moveaxis(pos[1:, 1:] - pos[:-1, :-1], -1, 0))[ok]
    dist, k = tree.query(cells[ok])
    used = np.zeros(len(P), bool)
    used[idx[idx >= 0]] = True
    hit = (dist < 0.15 * np.minimum(d1, d2)) & ~used[k]
    return bool(hit.mean() > frac)


def _extrapolate(pos, rings=1):
    """Fill NaN nodes next to placed ones by the growth predictor (``rings`` times)."""
    E = pos.copy()
    n0, n1 = E.shape[:2]
    for _ in range(rings):
        pp = np.full((n0 + 4, n1 + 4, 2), np.nan)
        pp[2:-2, 2:-2] = E
        filled = np.isfinite(E[..., 0]).astype(np.uint8)
        front = (cv2.dilate(filled, np.ones((3, 3), np.uint8)) > 0) & (filled == 0)
        fi, fj = np.nonzero(front)
        if fi.size == 0:
            break
        pred, _, cnt = _predict(pp, fi, fj)
        ok = cnt > 0
        E[fi[ok], fj[ok]] = pred[ok]
    return E


def _best_window(X, F, rows, cols):
    """The rows x cols window (either orientation) with most X nodes, fewest other placed nodes.
    Returns (score, r0, c0, h, w, transposed)."""
    n0, n1 = X.shape
    best = None
    ix = np.pad(X.astype(float).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    jf = np.pad((F & ~X).astype(float).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    for h, w, tr in ((rows, cols, False), (cols, rows, True)):
        if h > n0 or w > n1:
            continue
        sx = ix[h:, w:] - ix[:-h, w:] - ix[h:, :-w] + ix[:-h, :-w]
        so = jf[h:, w:] - jf[:-h, w:] - jf[h:, :-w] + jf[:-h, :-w]
        score = sx - 0.5 * so
        r0, c0 = np.unravel_index(np.argmax(score), score.shape)
        cand = (float(score[r0, c0]), int(r0), int(c0), h, w, tr, int(sx[r0, c0]))
        if best is None or cand[0] > best[0]:
            best = cand
        if rows == cols:
            break
    return best


def _canonical(G, gs):
    """Row-major (rows, cols, 2) grid in the canonical orientation (see the module docstring)."""
    rows, cols = G.shape[:2]
    E = _extrapolate(G, 1) if np.isnan(G).any() else G
    dc = np.nanmean((E[:, 1:] - E[:, :-1]).reshape(-1, 2), axis=0)
    dr = np.nanmean((E[1:] - E[:-1]).reshape(-1, 2), axis=0)
    if dc[0] * dr[1] - dc[1] * dr[0] < 0:
        G = G[:, ::-1] if rows != cols else G.transpose(1, 0, 2)
    cands = [G, G[::-1, ::-1]]
    if rows == cols:
        r90 = np.rot90(G, 1, axes=(0, 1))
        cands += [r90, r90[::-1, ::-1]]
    if (rows + cols) % 2 == 1 or rows == cols:
        # colour: the even squares (square (0,0) between corners 0, 1, cols, cols+1) are black
        good = []
        for C in cands:
            k = _checker_sign(C, gs)
            if k is not None and k < 0:
                good.append(C)
        if good and len(good) < len(cands):
            cands = good
    # geometry: corner 0 top-left-most
    def key(C):
        p = C[0, 0]
        if np.isnan(p).any():
            p = _extrapolate(C, 2)[0, 0]
        return p[0] + p[1]
    return min(cands, key=key)


def _checker_sign(G, gs):
    E = _extrapolate(G, 1) if np.isnan(G).any() else G
    centres = 0.25 * (E[:-1, :-1] + E[:-1, 1:] + E[1:, :-1] + E[1:, 1:])
    C = _bilinear(gs, centres)
    if not np.isfinite(C).any():
        return None
    i, j = np.indices(C.shape)
    sgn = np.where((i + j) % 2 == 0, 1.0, -1.0)
    m = np.nanmean(C)
    return float(np.nanmean(sgn * (C - m)))
