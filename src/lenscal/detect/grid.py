"""lenscal's grid detector: candidates at several scales, the lattice grown from them, the
``rows x cols`` window with the most X corners, missing corners predicted and refined."""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .lattice import _best_window, _extrapolate, _grow, _is_sublattice
from .saddles import _saddle_candidates, _unit_hessians
from .subpixel import _drop_outliers, _local_steps, _loo_residual, _reject_runaways, _xness


class LargerBoard(str):
    """The reason "the chessboard in the image has more inner corners than asked for", with the
    board seen: ``seen`` (cols, rows) in the order asked for, ``area`` (px^2) of its corners' hull."""

    def __new__(cls, seen, asked, area):
        if (seen[0] >= seen[1]) != (asked[0] >= asked[1]):  # the long side where the user put it
            seen = seen[::-1]
        self = super().__new__(cls, f"the chessboard in the image has {seen[0]}x{seen[1]} inner corners (cols x rows), "
                                    f"more than the {asked[0]}x{asked[1]} asked for")
        self.seen, self.area = tuple(int(v) for v in seen), float(area)
        return self


def _grid_detect(g, cols, rows, refiner):
    """Our detector: returns (G (rows, cols, 2) with NaN for missing, message) or (None, reason);
    the reason is a :class:`LargerBoard` when the board in the image has more corners than asked
    for (the largest board seen, unless a complete board of the size asked for is larger)."""
    n = rows * cols
    size = 2 * max(rows, cols) + 7
    reason = "no chessboard corners (saddle points) found"
    best_G = None
    # scales: as is (squares of ~3-40 px), halved and quartered (large, blurred squares), then
    # upsampled 2x at a finer scale (squares of 2-4 px)
    h, w = g.shape
    passes = [(1, 1.0)] + [(f, 1.0) for f in (0.5, 0.25) if min(h, w) * f >= 120] + [(2, 1.4)]
    complete = None
    larger = None  # the largest board with more corners than asked for (LargerBoard)
    resume = []  # grids whose filling was cut short (see _fit_window's quick)
    box = None  # (x0, y0, x1, y1) around a grid grown at the image scale
    step90 = None  # 90th percentile of the square size (px) of a large grid grown at the image scale
    for upsample, sigma in passes:
        if upsample > 1 and complete is not None:
            break
        if upsample < 1 and complete is None and step90 is not None and step90 * upsample < 6.0:
            continue  # the squares are small: reducing the image cannot help, enlarging it may
        x0 = y0 = 0
        gp = g
        if upsample > 1 and box is not None:  # enlarge only where the board is
            x0, y0, x1, y1 = box
            gp = g[y0:y1, x0:x1]
        cand = _saddle_candidates(gp, sigma, n, upsample)
        if cand is None:
            continue
        P, H, resp = cand
        if x0 or y0:
            P = P + np.array([x0, y0], float)
        if len(P) < n:
            reason = f"only {len(P)} corner candidates, the board has {n}"
            continue
        tree = cKDTree(P)
        Hn = _unit_hessians(H)
        strong = np.flatnonzero(resp >= np.percentile(resp, 60))
        med = np.median(P[strong], axis=0)
        order = list(strong[np.argsort(np.hypot(*(P[strong] - med).T))][:6]) + list(np.argsort(-resp))
        best = None
        covered = np.zeros(len(P), bool)
        tries = 0
        for s in order:
            if covered[s]:
                continue
            tries += 1
            if tries > 12:
                break
            idx = _grow(P, H, tree, s, size, Hn=Hn)
            if idx is None:
                continue
            if _is_sublattice(idx, P, tree):
                continue  # grown along the diagonals: every other corner left out
            cnt = int((idx >= 0).sum())
            covered[idx[idx >= 0]] = True
            if best is None or cnt > best[0]:
                best = (cnt, idx)
            if cnt >= n:
                break
        if best is None:
            reason = "no grid could be started from the corner candidates"
            continue
        idx = best[1]
        pos = np.where((idx >= 0)[..., None], P[np.maximum(idx, 0)], np.nan)
        if upsample == 1 and best[0] >= n // 2:
            steps = _local_steps(pos)[idx >= 0]
            step90 = float(np.percentile(steps, 90))
            if best[0] >= 0.9 * n:  # most of the board: its bounding box + 3 squares
                q = pos[idx >= 0]
                m = 3 * step90 + 8
                box = (max(int(q[:, 0].min() - m), 0), max(int(q[:, 1].min() - m), 0),
                       min(int(q[:, 0].max() + m) + 1, w), min(int(q[:, 1].max() + m) + 1, h))
        quick = {} if upsample < passes[-1][0] else None  # a finer pass follows
        if quick is not None and upsample == 1 and step90 is not None and step90 < 12.0:
            # small squares: the next pass is the enlarged one, which finds many corners missing
            # here more reliably (and faster) than predicting and refining them (a few are filled)
            quick["no_fill"] = 0.02
        G, extra = _fit_window(pos, refiner, rows, cols, quick=quick)
        if quick and quick.get("stopped"):
            resume.append(pos)
        if G is None:
            reason = extra or f"the grid found has {best[0]} nodes, too few for a {cols}x{rows} board"
            if isinstance(extra, LargerBoard):
                if complete is None:  # a bigger board: no other scale will change that
                    return None, extra
                if larger is None or extra.area > larger.area:
                    larger = extra
            continue
        nmiss = extra
        if nmiss == 0:
            area = _board_area(G)
            if complete is None or area > complete[1]:
                complete = (G, area)
            # a board this small may be a picture of a board (on a monitor, a poster) in front
            # of or behind the real one: look at the coarser scales for a larger one
            if area >= 0.2 * h * w or upsample > 1:
                break
            continue
        if best_G is None or nmiss < best_G[1]:
            best_G = (G, nmiss)
        reason = f"{nmiss} of {n} corners not found"
    if complete is not None:
        if larger is not None and larger.area > complete[1]:  # the complete one is a picture of a board
            return None, larger
        return complete[0], ""
    for pos in resume:  # the fillings cut short for the finer pass, which did not complete the board
        G, extra = _fit_window(pos, refiner, rows, cols)
        if isinstance(extra, LargerBoard):
            return None, extra
        if G is not None and extra == 0:
            return G, ""
        if G is not None and (best_G is None or extra < best_G[1]):
            best_G = (G, extra)
    if best_G is not None:
        return best_G[0], f"{best_G[1]} of {n} corners not found"
    return None, reason


def _board_area(G):
    """Area (px^2) inside the outer corners of a board grid (rows, cols, 2)."""
    ring = np.concatenate([G[0, :], G[1:, -1], G[-1, -2::-1], G[-2:0:-1, 0]])
    x, y = ring[:, 0], ring[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def _fill_step(pos, refiner, missing, x_thr):
    """Predict the ``missing`` nodes that touch placed ones, refine them, keep those that pass the
    X test and agree with their neighbours. In place; returns the mask of nodes tried."""
    E2 = _extrapolate(pos, 1)
    new = missing & np.isfinite(E2[..., 0]) & ~np.isfinite(pos[..., 0])
    if not new.any():
        return new
    ni, nj = np.nonzero(new)
    pos[ni, nj] = E2[ni, nj]
    start = pos.copy()
    refiner.refine(pos, (ni, nj), outer=2, inner=3)
    _reject_runaways(pos, start, (ni, nj), frac=0.35)
    X = _xness(refiner, pos, mask=new)
    fail = new & ~(np.nan_to_num(X) > x_thr)
    pos[fail] = np.nan
    # a new node must agree with its neighbours (leave-one-out fit)
    ni, nj = np.nonzero(new & np.isfinite(pos[..., 0]))
    if ni.size:
        res = _loo_residual(pos, (ni, nj))
        bad = res > 0.25
        pos[ni[bad], nj[bad]] = np.nan
    return new


def _fit_window(pos, refiner, rows, cols, rounds=12, x_thr=0.35, quick=None):
    """Choose the board window in the grown grid and fill its holes. Returns ``(G, n_missing)``,
    or ``(None, reason)`` / ``(None, None)`` when no window fits.
    ``quick``: a dict; if given, the filling stops after a round that kept under half of the
    nodes it tried — or, when more than a fraction ``quick["no_fill"]`` of the board is missing,
    before filling anything — and ``quick["stopped"]`` is set: a finer pass of the detector may
    do better and faster, and if it does not, this is called again without ``quick``."""
    n = rows * cols
    pos = pos.copy()
    _drop_outliers(pos)
    tried = np.zeros(pos.shape[:2], bool)
    refined = False
    X = _xness(refiner, pos)
    ker5 = np.ones((5, 5), np.uint8)

    def update_x(changed):  # an X score depends on the 5x5 neighbourhood only
        m = cv2.dilate(changed.astype(np.uint8), ker5) > 0
        if m.any():
            X[m] = _xness(refiner, pos, mask=m)[m]

    def window():  # placed nodes, X-test mask and the best rows x cols window (None: too few)
        placed = np.isfinite(pos[..., 0])
        Xm = np.nan_to_num(X) > x_thr
        win = _best_window(Xm, placed, rows, cols)
        return placed, Xm, (None if win is None or win[6] < 0.5 * n else win)

    for _ in range(rounds):
        placed, Xm, win = window()
        if win is None:
            return None, None
        _, r0, c0, h, w, tr, nx = win
        inwin = np.zeros(placed.shape, bool)
        inwin[r0:r0 + h, c0:c0 + w] = True
        # window nodes that fail the X test are dropped (and re-predicted)
        drop = inwin & placed & ~Xm
        pos[drop] = np.nan
        missing = inwin & ~Xm & ~tried
        if not missing.any():
            update_x(drop)
            break
        if quick is not None and quick.get("no_fill") and missing.sum() > quick["no_fill"] * n:
            quick["stopped"] = True
            update_x(drop)
            break
        if not refined:
            # holes to fill: predict them from refined neighbours (raw candidates can be ~1 px off
            # where squares are small, too far for a prediction across a 3 px square). Only the
            # nodes near the holes matter (predictions, local maps and tests reach 2 nodes away)
            near = cv2.dilate(missing.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            nodes = np.nonzero(np.isfinite(pos[..., 0]) & near)
            start = pos.copy()
            refiner.refine(pos, nodes, outer=1, inner=3)
            _reject_runaways(pos, start, nodes, frac=0.35)
            refined = True
            changed = drop.copy()
            changed[nodes] = True
            update_x(changed)
            continue
        # predictions come from X nodes only
        base = np.where(Xm[..., None], pos, np.nan)
        new = _fill_step(base, refiner, missing, x_thr)
        if not new.any():
            update_x(drop)
            break
        tried |= new
        ok = new & np.isfinite(base[..., 0])
        pos[ok] = base[ok]
        update_x(drop | ok)
        if quick is not None and 2 * int(ok.sum()) < int(new.sum()):
            quick["stopped"] = True
            break
    placed, Xm, win = window()
    if win is None:
        return None, None
    _, r0, c0, h, w, tr, nx = win
    # the chessboard must end at the window: a line of X nodes just outside it means the board
    # in the image has more corners than asked for (a wrong rows/cols would else give a subset)
    Xp = np.pad(Xm, 1)
    sides = (Xp[r0, c0 + 1:c0 + w + 1], Xp[r0 + h + 1, c0 + 1:c0 + w + 1],
             Xp[r0 + 1:r0 + h + 1, c0], Xp[r0 + 1:r0 + h + 1, c0 + w + 1])
    if max(float(sd.mean()) for sd in sides) >= 0.5:
        r0, c0, h, w = _extent(Xm, r0, c0, h, w)
        ext = np.where(Xm[r0:r0 + h, c0:c0 + w, None], pos[r0:r0 + h, c0:c0 + w], np.nan)
        w, h = _board_seen(ext, refiner)  # the lines the raw candidates missed
        q = ext[np.isfinite(ext[..., 0])].astype(np.float32)
        area = cv2.contourArea(cv2.convexHull(q)) if len(q) >= 3 else 0.0
        return None, LargerBoard((h, w) if tr else (w, h), (cols, rows), area)
    sub = np.where(Xm[r0:r0 + h, c0:c0 + w, None], pos[r0:r0 + h, c0:c0 + w], np.nan)
    if tr:
        sub = sub.transpose(1, 0, 2)
    return sub, int(n - nx)


def _board_seen(G, refiner, frac=2 / 3, max_lines=40):
    """(cols, rows) of the chessboard around a board found, G (rows, cols, 2) (NaN: not placed): a
    line of corners just outside a side (predicted, refined, a fraction ``frac`` passing the X test
    and agreeing with their neighbours; half can pass beside a dark frame) extends it, side after
    side until none does."""
    nan = np.nan
    pads = (((1, 0), (0, 0), (0, 0)), ((0, 1), (0, 0), (0, 0)), ((0, 0), (1, 0), (0, 0)), ((0, 0), (0, 1), (0, 0)))
    for _ in range(max_lines):
        grown = False
        for k, pad in enumerate(pads):
            P = np.pad(G, pad, constant_values=nan)
            new = np.zeros(P.shape[:2], bool)
            if k == 0:
                new[0] = True
            elif k == 1:
                new[-1] = True
            elif k == 2:
                new[:, 0] = True
            else:
                new[:, -1] = True
            _fill_step(P, refiner, new, 0.35)
            if np.isfinite(P[new][:, 0]).mean() >= frac:
                G, grown = P, True
        if not grown:
            break
    return G.shape[1], G.shape[0]


def _extent(Xm, r0, c0, h, w):
    """The window (r0, c0, h, w) grown by every adjacent line at least half X nodes, side after
    side until none is: the board seen around it."""
    n0, n1 = Xm.shape
    grown = True
    while grown:
        grown = False
        if r0 > 0 and Xm[r0 - 1, c0:c0 + w].mean() >= 0.5:
            r0, h, grown = r0 - 1, h + 1, True
        if r0 + h < n0 and Xm[r0 + h, c0:c0 + w].mean() >= 0.5:
            h, grown = h + 1, True
        if c0 > 0 and Xm[r0:r0 + h, c0 - 1].mean() >= 0.5:
            c0, w, grown = c0 - 1, w + 1, True
        if c0 + w < n1 and Xm[r0:r0 + h, c0 + w].mean() >= 0.5:
            w, grown = w + 1, True
    return r0, c0, h, w
