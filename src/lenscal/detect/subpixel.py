"""Sub-pixel corner refinement by point symmetry, and the consistency checks of a refined grid
(leave-one-out fits of the neighbours, a smooth global model, the X test)."""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from .saddles import _as_float_gray, _bilinear

__all__ = ["refine_corners"]


def _xness(refiner, pos, s=0.3, mask=None):
    """X test of every node of the position grid ``pos`` (n0, n1, 2): the smoothed image is
    sampled inside the four squares around the node, at +/-``s`` squares along both board axes
    (local affine frame from the neighbouring nodes; the smoothing follows the local square size
    as in the refinement); the score is min/max of the four steps between neighbouring samples,
    0 unless the diagonal samples agree in sign (1 = ideal inner corner: dark/bright/dark/bright;
    0 = a corner of a single square, e.g. against the border, or an edge). NaN where unknown
    (samples outside the image). ``mask``: test only these nodes (NaN elsewhere)."""
    X = np.full(pos.shape[:2], np.nan)
    placed = np.isfinite(pos[..., 0])
    if mask is not None:
        placed &= mask
    if not placed.any():
        return X
    nodes = np.nonzero(placed)
    A, _, _ = _local_maps(pos, nodes)
    c = pos[nodes]
    offs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)  # TL, TR, BR, BL in (x, y) steps
    vals = np.full((len(c), 4), np.nan)
    groups = refiner._sigma_groups(_lattice_scale(A))
    for sc in (s, 0.5 * s):
        todo = ~np.isfinite(vals).all(1)
        if not todo.any():
            break
        pts = c[:, None, :] + sc * np.einsum("nij,kj->nki", A, offs)
        for sg, m in groups:
            mm = m & todo
            if mm.any():
                vals[mm] = _bilinear(refiner.smoothed(sg), pts[mm])
    tl, tr, br, bl = vals.T
    d = np.stack([np.abs(tl - tr), np.abs(tr - br), np.abs(br - bl), np.abs(bl - tl)])
    with np.errstate(invalid="ignore", divide="ignore"):
        x = d.min(0) / d.max(0)
        sign_ok = ((tl - tr) * (br - bl) > 0) & ((tl - bl) * (br - tr) > 0)
    x = np.where(sign_ok, x, 0.0)
    x[~np.isfinite(vals).all(1)] = np.nan
    X[nodes] = x
    return X


_HALF = 2


_OFFX, _OFFY = (a.ravel() for a in np.meshgrid(np.arange(-_HALF, _HALF + 1), np.arange(-_HALF, _HALF + 1)))


_BASIS = np.stack([np.ones_like(_OFFX), _OFFX, _OFFY, _OFFX ** 2, _OFFX * _OFFY, _OFFY ** 2], 1).astype(float)


_WBASIS = np.exp(-(_OFFX ** 2 + _OFFY ** 2) / (2 * 1.5 ** 2))


_PINV_FULL = np.linalg.solve(_BASIS.T @ (_WBASIS[:, None] * _BASIS), _BASIS.T * _WBASIS[None])  # (6, 25)


def _local_maps(G, nodes):
    """Local quadratic maps at grid ``nodes`` (i, j) of the position grid ``G`` (n0, n1, 2):
    ``p(x, y) ~ c + A (x, y) + Q (x^2, xy, y^2)`` in board steps (x along j, y along i), a
    weighted least-squares fit to the placed nodes of the 5x5 neighbourhood (affine when fewer
    than 7 are placed). Returns A (N, 2, 2), Q (N, 2, 3) and the number of neighbours used."""
    n0, n1 = G.shape[:2]
    Gp = np.full((n0 + 2 * _HALF, n1 + 2 * _HALF, 2), np.nan)
    Gp[_HALF:-_HALF, _HALF:-_HALF] = G
    ii, jj = nodes
    blk = Gp[ii[:, None] + _HALF + _OFFY[None], jj[:, None] + _HALF + _OFFX[None]]  # (N, 25, 2)
    ok = np.isfinite(blk[..., 0])
    n_nb = ok.sum(1)
    coef = np.empty((len(ii), 6, 2))
    full = n_nb == ok.shape[1]
    if full.any():
        coef[full] = np.matmul(_PINV_FULL, blk[full])
    part = ~full
    if part.any():
        w = np.where(ok[part], _WBASIS[None], 0.0)
        y = np.where(ok[part][..., None], blk[part], 0.0)
        WB = (w[..., None] * _BASIS[None]).transpose(0, 2, 1)  # (N, 6, 25)
        M = WB @ _BASIS + np.eye(6) * 1e-6
        rhs = WB @ y
        cp = np.zeros((int(part.sum()), 6, 2))
        quad = n_nb[part] >= 7
        if quad.any():
            cp[quad] = np.linalg.solve(M[quad], rhs[quad])
        if (~quad).any():
            cp[~quad, :3] = np.linalg.solve(M[~quad][:, :3, :3], rhs[~quad][:, :3])
        coef[part] = cp
    A = np.stack([coef[:, 1, :], coef[:, 2, :]], -1)
    Q = np.stack([coef[:, 3, :], coef[:, 4, :], coef[:, 5, :]], -1)
    return A, Q, n_nb


_WLOO = _WBASIS.copy()
_WLOO[len(_WLOO) // 2] = 0.0


_PINV_LOO = np.linalg.solve(_BASIS.T @ (_WLOO[:, None] * _BASIS), _BASIS.T * _WLOO[None])


def _lattice_scale(A):
    """Shortest lattice vector (px) of local affine frames A (N, 2, 2): edges and diagonals."""
    a, b = A[:, :, 0], A[:, :, 1]
    return np.min(np.stack([np.hypot(*a.T), np.hypot(*b.T), np.hypot(*(a + b).T), np.hypot(*(a - b).T)]), axis=0)


def _loo_residual(G, nodes):
    """Distance of each node (i, j) from the leave-one-out quadratic fit of its 5x5 neighbours,
    in units of the shortest local lattice vector, divided by 1.5 on an edge of the grid; NaN at
    a corner of the grid and with fewer than 7 neighbours."""
    n0, n1 = G.shape[:2]
    Gp = np.full((n0 + 2 * _HALF, n1 + 2 * _HALF, 2), np.nan)
    Gp[_HALF:-_HALF, _HALF:-_HALF] = G
    ii, jj = nodes
    blk = Gp[ii[:, None] + _HALF + _OFFY[None], jj[:, None] + _HALF + _OFFX[None]]
    ok = np.isfinite(blk[..., 0])
    ok[:, len(_WLOO) // 2] = False
    n_nb = ok.sum(1)
    full = n_nb == ok.shape[1] - 1
    pred = np.full((ii.size, 2), np.nan)
    scale = np.full(ii.size, np.nan)
    if full.any():
        coef = np.matmul(_PINV_LOO, np.where(ok[full][..., None], blk[full], 0.0))
        pred[full] = coef[:, 0]
        scale[full] = _lattice_scale(np.stack([coef[:, 1], coef[:, 2]], -1))
    part = (~full) & (n_nb >= 7)
    if part.any():
        w = np.where(ok[part], _WLOO[None], 0.0)
        y = np.where(ok[part][..., None], blk[part], 0.0)
        WB = (w[..., None] * _BASIS[None]).transpose(0, 2, 1)
        M = WB @ _BASIS + np.eye(6) * 1e-6
        coef = np.linalg.solve(M, WB @ y)
        pred[part] = coef[:, 0]
        scale[part] = _lattice_scale(np.stack([coef[:, 1], coef[:, 2]], -1))
    # on an edge the fit extrapolates (x 1.5); at a corner of the grid (<= 8 neighbours) it is
    # too unreliable to judge by (NaN: the X test and the global check remain)
    extrap = np.where(n_nb >= 20, 1.0, np.where(n_nb >= 12, 1.5, np.nan))
    return np.hypot(*(G[ii, jj] - pred).T) / (scale * extrap)


def _drop_outliers(G, thr=0.25, rounds=4):
    """Remove nodes that disagree with a leave-one-out quadratic fit of their 5x5 neighbours by
    more than ``thr`` of the shortest local lattice vector (wrong assignments: a neighbouring
    corner's candidate, clutter). The worst node of each neighbourhood goes first. In place;
    returns the number removed."""
    n0, n1 = G.shape[:2]
    removed = 0
    R = np.zeros((n0, n1))
    todo = np.ones((n0, n1), bool)  # nodes whose residual is to be (re)computed
    ker5 = np.ones((5, 5), np.uint8)
    for _ in range(rounds):
        placed = np.isfinite(G[..., 0])
        nodes = np.nonzero(placed & todo)
        R[~placed] = 0.0
        if nodes[0].size:
            R[nodes] = np.nan_to_num(_loo_residual(G, nodes))
        bad = R > thr
        if not bad.any():
            break
        Rmax = cv2.dilate(R.astype(np.float32), np.ones((3, 3), np.uint8))
        worst = bad & (R >= Rmax)
        G[worst] = np.nan
        removed += int(worst.sum())
        # a residual depends on the 5x5 neighbourhood only
        todo = cv2.dilate(worst.astype(np.uint8), ker5) > 0
    return removed


def _global_outliers(G, thr=0.3):
    """Nodes of a board grid (rows, cols, 2) off a smooth global model by more than ``thr`` of
    the local lattice step: a homography times a bivariate polynomial correction (degree up to
    5, fewer for small boards), fitted robustly (iteratively reweighted, Tukey). Catches whole
    patches slipped by one lattice step, which local checks cannot see. Returns a bool mask."""
    rows, cols = G.shape[:2]
    ok = np.isfinite(G[..., 0])
    bad = np.zeros((rows, cols), bool)
    n_ok = int(ok.sum())
    deg = 5
    while deg > 1 and ((deg + 1) * (deg + 2) // 2 > n_ok / 6 or deg > min(rows, cols) - 2):
        deg -= 1
    if n_ok < 12:
        return bad
    cc, rr = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    b = np.column_stack([cc[ok], rr[ok]])
    q = G[ok]
    Hm, _ = cv2.findHomography(b, q, cv2.RANSAC, 0.3 * _median_step(G) + 0.5)
    if Hm is None:
        return bad
    ph = cv2.perspectiveTransform(b.reshape(-1, 1, 2), Hm).reshape(-1, 2)
    u = (b - [(cols - 1) / 2, (rows - 1) / 2]) / (max(rows, cols) / 2)
    D = np.column_stack([u[:, 0] ** i * u[:, 1] ** j for i in range(deg + 1) for j in range(deg + 1 - i)])
    w = np.ones(len(q))
    step = _local_steps(G)[ok]
    y = q - ph
    for _ in range(4):
        # weighted normal equations with einsum (no multi-threaded BLAS for these small fits)
        Dw = D * w[:, None]
        M = np.einsum("ni,nj->ij", Dw, D) + np.eye(D.shape[1]) * 1e-9
        coef = np.linalg.solve(M, np.einsum("ni,nd->id", Dw, y))
        res = np.hypot(*(y - np.einsum("ni,id->nd", D, coef)).T) / step
        w = np.clip(1 - (res / (2 * thr)) ** 2, 0, None) ** 2 + 1e-9
    bad[ok] = res > thr
    return bad


def _local_steps(G):
    """Per node, the shorter of the mean row and column steps to its neighbours (px)."""
    with np.errstate(invalid="ignore"):
        dc = np.hypot(*np.moveaxis(np.diff(G, axis=1), -1, 0))
        dr = np.hypot(*np.moveaxis(np.diff(G, axis=0), -1, 0))
        sc = np.nanmean(np.stack([np.pad(dc, ((0, 0), (1, 0)), constant_values=np.nan),
                                  np.pad(dc, ((0, 0), (0, 1)), constant_values=np.nan)]), axis=0)
        sr = np.nanmean(np.stack([np.pad(dr, ((1, 0), (0, 0)), constant_values=np.nan),
                                  np.pad(dr, ((0, 1), (0, 0)), constant_values=np.nan)]), axis=0)
    st = np.fmin(sc, sr)
    return np.where(np.isfinite(st), st, np.nanmedian(st))


def _median_step(G):
    return float(np.nanmedian(_local_steps(G)))


class _Refiner:
    """Point-symmetry refinement on one image (smoothed once, shared by every call)."""

    n_max = 24  # samples per side of the window
    step_px = 1.0  # wanted sample spacing
    rho_px_max = 10.0  # the fine window's half-width is at most this many pixels
    budget = 40_000  # sample pairs per refinement step over all corners
    tol_px = 0.002  # a corner stops iterating when its step is below this
    coarse_above_px = 16.0  # squares larger than this get a coarse round first

    # smoothing by local square size: the shortest lattice vector (px) below 4 -> sigma 0.5,
    # below 6 -> 0.8, else the base sigma (1.0). Less smoothing keeps tiny squares apart (at 3 px
    # squares sigma 1 costs ~0.1 px inside the board and ~0.8 px at its edge, where the border
    # is one square away); more smoothing makes bilinear sampling accurate on sharp large squares.
    small_sigmas = ((4.0, 0.5), (6.0, 0.8))

    def __init__(self, g, sigma=1.0):
        self.raw = np.asarray(g, np.float32)
        self.sigma = float(sigma)
        self.g = cv2.GaussianBlur(self.raw, (0, 0), sigma)
        self._smoothed = {self.sigma: self.g}
        self._coarse = {}
        self._quads = {}

    def smoothed(self, sigma):
        if sigma not in self._smoothed:
            self._smoothed[sigma] = cv2.GaussianBlur(self.raw, (0, 0), sigma)
        return self._smoothed[sigma]

    def _sigma_groups(self, lattice):
        """(sigma, mask) groups of corners by their shortest lattice vector (px)."""
        level = np.full(lattice.shape, self.sigma)
        for lim, sg in reversed(self.small_sigmas):
            level = np.where(lattice < lim, min(sg, self.sigma), level)
        return [(sg, level == sg) for sg in np.unique(level)]

    def _quad(self, img):
        """(H*W, 4) float32: each pixel with its right, lower and lower-right neighbours, so that
        a bilinear sample is one gather."""
        key = id(img)
        if key not in self._quads:
            P = cv2.copyMakeBorder(np.asarray(img, np.float32), 0, 1, 0, 1, cv2.BORDER_CONSTANT, value=0)
            q = cv2.merge([P[:-1, :-1], P[:-1, 1:], P[1:, :-1], P[1:, 1:]])  # interleaved (H, W, 4)
            self._quads[key] = (img, q.reshape(-1, 4))
        return self._quads[key][1]

    def sample(self, img, p):
        """Bilinear value and gradient of ``img`` at ``p`` (..., 2); NaN outside the image."""
        Hh, Ww = img.shape
        quad = self._quad(img)
        # float32 positions: ~1e-4 px at the image's far end, far below the corner accuracy
        x = p[..., 0].astype(np.float32)
        y = p[..., 1].astype(np.float32)
        x0 = np.floor(x)
        y0 = np.floor(y)
        with np.errstate(invalid="ignore"):
            ok = (x0 >= 0) & (y0 >= 0) & (x0 < Ww - 1) & (y0 < Hh - 1)  # False for NaN
        fx = np.where(ok, x - x0, np.float32(0))
        fy = np.where(ok, y - y0, np.float32(0))
        if Hh * Ww < 1 << 24:  # float32 holds the pixel index exactly
            lin = np.where(ok, y0 * np.float32(Ww) + x0, np.float32(0)).astype(np.intp)
        else:
            lin = np.where(ok, y0, 0).astype(np.intp) * Ww + np.where(ok, x0, 0).astype(np.intp)
        v = quad[lin]  # (..., 4)
        v00, v01, v10, v11 = v[..., 0], v[..., 1], v[..., 2], v[..., 3]
        dtop = v01 - v00
        dbot = v11 - v10
        top = v00 + dtop * fx
        bot = v10 + dbot * fx
        gy = bot - top
        val = top + gy * fy
        gx = dtop + (dbot - dtop) * fy
        bad = ~ok
        if bad.any():
            val[bad] = np.nan
        return val, gx, gy

    def coarse_image(self, f):
        """The smoothed image reduced by ``f`` (area average, then a 1-px blur)."""
        if f not in self._coarse:
            small = cv2.resize(self.g, None, fx=1.0 / f, fy=1.0 / f, interpolation=cv2.INTER_AREA)
            self._coarse[f] = cv2.GaussianBlur(small, (0, 0), 1.0)
        return self._coarse[f]

    def pattern(self, spacing_px, rho=0.6, n_corners=1, rho_px_max=None):
        """Sample offsets (K, 2) in board steps (one of each +/- pair), their squares and weights:
        an n x n grid over +/-rho squares (at most rho_px_max px), ~step_px apart. Also returns
        the rho used."""
        cap = self.rho_px_max if rho_px_max is None else rho_px_max
        rho = min(rho, cap / max(spacing_px, 1e-9))
        n_cap = int(np.clip(np.sqrt(2 * self.budget / max(n_corners, 1)), 6, self.n_max))
        n = int(np.clip(np.ceil(2 * rho * spacing_px / self.step_px), 6, n_cap))
        t = (np.arange(n) + 0.5) / n * 2 - 1
        X, Y = np.meshgrid(t * rho, t * rho)
        X, Y = X.ravel(), Y.ravel()
        half = (X > 0) | ((X == 0) & (Y > 0))
        X, Y = X[half], Y[half]
        wk = np.cos(np.pi / 2 * np.abs(X) / rho) * np.cos(np.pi / 2 * np.abs(Y) / rho)
        return np.stack([X, Y], 1), np.stack([X * X, X * Y, Y * Y], 1), wk, rho

    def _gauss_newton(self, img, c, P2, wk, lim, inner):
        """Gauss-Newton on the point-symmetry residuals I(c + P+) - I(c + P-) per corner; ``P2``
        (N, 2K, 2) are the sample offsets (+ half then - half). Updates ``c`` in place and returns
        the weight of the usable samples per corner."""
        K = len(wk)
        act = np.arange(len(c))  # corners still moving
        wsum = np.zeros(len(c))
        for _ in range(inner):
            v, gx, gy = self.sample(img, c[act, None, :] + P2[act])
            r = v[:, :K] - v[:, K:]
            ok = np.isfinite(r)
            w = np.where(ok, wk[None], 0.0)
            r = np.where(ok, r, 0.0)
            Jx = gx[:, :K] - gx[:, K:]  # finite everywhere; w = 0 where a sample is outside
            Jy = gy[:, :K] - gy[:, K:]
            wJx, wJy = w * Jx, w * Jy
            a = (wJx * Jx).sum(1)
            b = (wJx * Jy).sum(1)
            e = (wJy * Jy).sum(1)
            gxr = (wJx * r).sum(1)
            gyr = (wJy * r).sum(1)
            reg = 1e-9 * (a + e) + 1e-20
            a, e = a + reg, e + reg
            det = a * e - b * b
            with np.errstate(invalid="ignore", divide="ignore"):
                d = -np.stack([(e * gxr - b * gyr) / det, (a * gyr - b * gxr) / det], 1)
            d = np.where(np.isfinite(d), d, 0.0)
            nd = np.hypot(d[:, 0], d[:, 1])
            d *= np.minimum(1.0, lim[act] / np.maximum(nd, 1e-12))[:, None]
            c[act] += d
            wsum[act] = w.sum(1)
            act = act[nd > self.tol_px]
            if act.size == 0:
                break
        return wsum

    @staticmethod
    def _offsets(A, Q, xy, qq):
        """Offsets (N, 2K, 2) of the sample pairs: c + A x + Q(x) then c - A x + Q(x)."""
        L = A[:, None, :, 0] * xy[None, :, 0, None] + A[:, None, :, 1] * xy[None, :, 1, None]
        Qt = (Q[:, None, :, 0] * qq[None, :, 0, None] + Q[:, None, :, 1] * qq[None, :, 1, None]
              + Q[:, None, :, 2] * qq[None, :, 2, None])
        return np.concatenate([Qt + L, Qt - L], 1)

    def refine(self, G, nodes, *, rho=0.6, outer=2, inner=3, coarse=True):
        """Refine the nodes (i, j) of the position grid G in place. With large squares a first
        round runs on a reduced image with a window of +/-rho squares (a wide basin: pulls in
        corners that start several pixels off); then ``outer`` rounds at full resolution with the
        window capped at ``rho_px_max`` px, the local maps re-fitted each round. Returns the
        fraction of usable samples per node."""
        ii, jj = nodes
        if ii.size == 0:
            return np.zeros(0)
        c = G[ii, jj].copy()
        frac = np.ones(ii.size)
        A, Q, _ = _local_maps(G, (ii, jj))
        spacing = np.sqrt(np.abs(np.linalg.det(A)))
        med = float(np.median(spacing))
        if coarse and med > self.coarse_above_px:
            f = int(np.clip(2 ** np.round(np.log2(med / 10.0)), 2, 8))
            xy, qq, wk, rho_c = self.pattern(med / f, rho, ii.size, rho_px_max=np.inf)
            cf = (c + 0.5) / f - 0.5
            self._gauss_newton(self.coarse_image(f), cf, self._offsets(A, Q, xy, qq) / f, wk,
                               0.25 * spacing / f, max(inner, 4))
            c = (cf + 0.5) * f - 0.5
            G[ii, jj] = c
        for k in range(outer):
            if k:
                A, Q, _ = _local_maps(G, (ii, jj))
                spacing = np.sqrt(np.abs(np.linalg.det(A)))
                med = float(np.median(spacing))
            xy, qq, wk, rho_used = self.pattern(med, rho, ii.size)
            lim = np.minimum(0.25, 0.5 * rho_used) * spacing  # never step out of the window
            P2 = self._offsets(A, Q, xy, qq)
            for sg, m in self._sigma_groups(_lattice_scale(A)):
                cm = c[m]
                wsum = self._gauss_newton(self.smoothed(sg), cm, P2[m], wk, lim[m], inner)
                c[m] = cm
                frac[m] = np.minimum(frac[m], wsum / wk.sum())
            G[ii, jj] = c
        return frac


def _check_pattern(cols, rows):
    for name, v in (("cols", cols), ("rows", rows)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
            raise InputError(f"`{name}` (inner corners) must be an integer >= 2, got {v!r}")
    return int(cols), int(rows)


def refine_corners(image, corners, cols, rows, *, rho: float = 0.6, sigma: float = 1.0,
                   iterations: int = 3) -> np.ndarray:
    """Sub-pixel refinement of approximate chessboard corners (rows*cols, 2), row-major.

    Each corner moves to the centre of point symmetry of the (sigma-smoothed) image, with the
    sample window of +/-``rho`` squares shaped by a quadratic fit of the neighbouring corners
    (see the module docstring). Corners given as NaN stay NaN; corners whose refinement runs off
    (moves more than half a square) are returned as NaN. ``iterations`` is the number of outer
    rounds (local maps re-fitted from the updated neighbours)."""
    cols, rows = _check_pattern(cols, rows)
    g = _as_float_gray(image)
    q = np.array(corners, dtype=float)
    if q.shape != (rows * cols, 2):
        raise InputError(f"`corners` must have shape ({rows * cols}, 2) for a {cols}x{rows} board, got {q.shape}")
    G = q.reshape(rows, cols, 2)
    ok = np.isfinite(G[..., 0])
    if not ok.any():
        return q
    G0 = G.copy()
    ref = _Refiner(g, sigma)
    nodes = np.nonzero(ok)
    ref.refine(G, nodes, rho=rho, outer=iterations, inner=3)
    _reject_runaways(G, G0, nodes)
    return G.reshape(-1, 2)


def _reject_runaways(G, G0, nodes, frac=0.5):
    ii, jj = nodes
    A, _, _ = _local_maps(G0, nodes)
    spacing = np.sqrt(np.abs(np.linalg.det(A)))
    moved = np.hypot(*(G[ii, jj] - G0[ii, jj]).T)
    bad = ~(moved <= frac * spacing)
    G[ii[bad], jj[bad]] = np.nan
    return int(bad.sum())
