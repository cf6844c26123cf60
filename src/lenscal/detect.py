"""Chessboard corner detection — the only module that reads images.

Pipeline of :func:`detect_corners` (vectorised over corners throughout):

1. **Grid detector** (``"grid"``, ours, tried first). Corner candidates are the local maxima of
   the saddle response ``-det(Hessian)`` of the Gaussian-smoothed image (sigma 1 px). A grid is
   grown from a seed candidate, one ring of nodes per step: each empty node next to placed ones is
   predicted from them (linear extrapolation along rows and columns, parallelograms), and the
   nearest candidate is accepted if it lies within 0.3 of the shortest local lattice vector (edges
   *and* diagonals: under strong shear a diagonal is the shortest) and its saddle is
   colour-inverted with respect to its placed edge neighbours (adjacent chessboard corners are).
   The growth follows strongly distorted, tilted and sheared boards with squares of 3-4 px.
   It also reaches the corners of the outer squares against the white border; an **X test**
   (four samples at +/-0.3 squares along the local board axes must read dark/bright/dark/bright;
   a border corner reads bright three times) separates them from inner corners, and the board is
   the ``rows x cols`` window holding the most X nodes. A line of X nodes just outside that
   window means the board has more corners than asked for: not found. Nodes that disagree with a
   leave-one-out quadratic fit of their 5x5 neighbours are dropped; missing nodes in the window
   are predicted, refined and kept if they pass the X test and agree with their neighbours.
   A growth that went along the diagonals (unused candidates at its cell centres) is discarded.
   The candidates are computed at the image scale, then (if the board is not complete) on the
   image reduced 2x and 4x (large, blurred squares; skipped when the grid grown at the image scale
   has squares too small for them), then enlarged 2x at a finer scale (squares of 2-4 px; only
   the bounding box of that grid, if it holds most of the board). Where squares are small and
   over 2% of the board is missing at the image scale, the enlarged scale is tried before the
   missing corners are predicted and refined (which happens only if it fails too). A complete
   board covering under 20% of the image may be a picture of a board (a monitor in the scene):
   the coarser scales are searched too and the largest board wins.
2. **OpenCV fallbacks**: ``cv2.findChessboardCornersSB`` (NORMALIZE_IMAGE | EXHAUSTIVE | ACCURACY),
   then the classic ``cv2.findChessboardCorners`` (ADAPTIVE_THRESH | NORMALIZE_IMAGE) +
   ``cornerSubPix`` (window scaled to the squares). ``detectors=`` chooses and orders them.
3. **Order** (whatever found the board): row-major with ``cols`` along the board's x axis; the
   image of the board's (x, y) axes has positive handedness (the board seen from its front, as a
   physical board is); where the colours tell the remaining orientations apart (``rows + cols``
   odd; odd square boards up to 180 degrees) square (0, 0) — between corners 0, 1, cols and
   cols+1 — is black, as on OpenCV's pattern; otherwise (e.g. the paper's 28 x 40 board, the
   same after a half turn) corner 0 is the top-left-most (smallest u + v) of the choices.
4. **Sub-pixel refinement** (ours, :func:`refine_corners`): each corner moves to the centre of
   point symmetry of the image around it. Sample pairs ``c + Q(x) +/- A x`` cover +/-0.6 squares in
   *board* coordinates (at most +/-10 px, ~1 sample per px); ``A`` and the quadratic term ``Q``
   come from a weighted quadratic fit of the neighbouring corners, so the window follows the local
   square size, tilt and shear, and to second order the perspective and lens curvature.
   Gauss-Newton minimises the squared intensity differences of the pairs on the smoothed image
   (bilinear samples; sigma 1 px, or 0.8 / 0.5 px where the shortest local lattice vector is
   under 6 / 4 px, so that tiny squares are not blurred into each other or into the border).
   A chessboard is exactly point-symmetric about every corner under any affine map, so blur,
   pixel integration and neighbouring corners inside the window do not bias the estimate
   (unlike gradient-based ``cornerSubPix``, biased by ~0.1 px on small or sharp squares).
   Large squares (> 16 px) get a first round on a reduced image for a wider basin.
   Afterwards corners that ran away, disagree with their neighbours, fail the X test or lie off
   a smooth global model of the board (homography x polynomial; catches a patch slipped by one
   square) are dropped — and for the grid detector re-predicted and refined once more.

``found`` means every corner was found and passed these checks; a board that does not is
passed on to the next detector.

Pixel convention: (0, 0) is the centre of the top-left pixel (OpenCV's corner convention).
Grey levels: uint8 as is, uint16 / 257, float images in [0, 1] x 255 (else as is).
"""
from __future__ import annotations

import multiprocessing
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ._io import write_atomic
from .board import Board
from .errors import EstimationError, InputError
from .observations import Observations, View

__all__ = ["read_image", "detect_corners", "detect_images", "refine_corners", "DetectionResult",
           "draw_corners", "image_files", "view_names", "IMAGE_EXTENSIONS", "DETECTORS"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm")
DETECTORS = ("grid", "sb", "classic")

_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
_CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


# ====================================================================================== reading
def read_image(path, *, dtype: str = "uint8") -> np.ndarray:
    """Read an image file as a 2-D grey image.

    PNG, JPEG, TIFF, BMP and PNM; grey or colour (converted with the usual luma weights), 8 or 16
    bit (or float TIFF). ``dtype="uint8"`` returns uint8 (16-bit images are rounded to 8 bits);
    ``dtype="float"`` returns float32 grey levels on the 0..255 scale, keeping 16-bit precision.
    Raises :class:`InputError` for a missing, empty, or unreadable file.
    """
    if dtype not in ("uint8", "float"):
        raise InputError(f"`dtype` must be 'uint8' or 'float', got {dtype!r}")
    img = _read_raw(path)
    try:
        return _to_gray(img, dtype, f"image '{path}'")
    except cv2.error as e:
        raise InputError(f"image '{path}' cannot be converted to grey: {str(e).strip().splitlines()[-1]}") from None


def _to_gray(img, dtype, what="`image`"):
    img = np.asarray(img)
    if img.ndim == 3:
        ch = img.shape[2]
        if ch == 1:
            img = img[..., 0]
        elif ch in (3, 4):
            if img.dtype not in (np.uint8, np.uint16, np.float32):
                img = img.astype(np.float32)
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if ch == 3 else cv2.COLOR_BGRA2GRAY)
        else:
            raise InputError(f"{what} has {ch} channels; expected 1 (grey), 3 (colour) or 4 (with alpha)")
    if img.ndim != 2:
        raise InputError(f"{what} must be a 2-D grey or 3-D colour array, got shape {img.shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise InputError(f"{what} is too small ({img.shape[1]}x{img.shape[0]} px)")
    if img.dtype == np.uint8:
        g = img
        scale = 1.0
    elif img.dtype == np.uint16:
        g = img
        scale = 1.0 / 257.0
    elif img.dtype.kind in "iu":
        g = img.astype(np.float64)
        scale = 255.0 / max(float(g.max()), 1.0)
    elif img.dtype.kind == "f":
        g = img.astype(np.float64)
        if not np.all(np.isfinite(g)):
            raise InputError(f"{what} has non-finite pixel values")
        scale = 255.0 if g.max() <= 1.0 else 1.0
    else:
        raise InputError(f"{what} has unsupported pixel type {img.dtype}")
    if dtype == "uint8":
        if g.dtype == np.uint8:
            return g
        return np.clip(np.rint(g.astype(np.float64) * scale), 0, 255).astype(np.uint8)
    return (g.astype(np.float32) * np.float32(scale)) if scale != 1.0 else g.astype(np.float32)


# ====================================================================================== result
@dataclass(frozen=True, eq=False)
class DetectionResult:
    """Corners of one image: ``corners`` (rows*cols, 2) row-major, NaN where not found.

    ``found`` is True when every corner was found; ``method`` names the detector that found the
    board (``"grid"``, ``"sb"``, ``"classic"``; ``"+refine"`` when our sub-pixel refinement ran)
    or ``"none"``; ``message`` says what happened (why not found, corners left unrefined, ...)."""

    corners: np.ndarray
    found: bool
    method: str
    message: str
    cols: int
    rows: int
    image_size: tuple[int, int]
    elapsed_s: float = 0.0

    @property
    def count(self) -> int:
        """Number of corners found."""
        return int(np.all(np.isfinite(self.corners), axis=1).sum())


# ====================================================================================== helpers
def _check_pattern(cols, rows):
    for name, v in (("cols", cols), ("rows", rows)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
            raise InputError(f"`{name}` (inner corners) must be an integer >= 2, got {v!r}")
    return int(cols), int(rows)


def _as_float_gray(image):
    if isinstance(image, (str, os.PathLike)):
        return read_image(image, dtype="float")
    return _to_gray(image, "float")


def _as_u8(g):
    """8-bit copy for OpenCV's detectors; a low-contrast image (e.g. 12-bit data) is stretched."""
    lo, hi = np.percentile(g, (0.5, 99.5))
    if hi - lo < 64:
        g = (g - lo) * (255.0 / max(hi - lo, 1e-6))
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)


def _bilinear(img, p):
    """Bilinear samples of ``img`` at points ``p`` (..., 2) = (x, y); NaN outside the image."""
    H, W = img.shape
    x = p[..., 0]
    y = p[..., 1]
    with np.errstate(invalid="ignore"):
        ok = (x >= 0) & (y >= 0) & (x < W - 1) & (y < H - 1)
    x = np.where(ok, x, 0.0)
    y = np.where(ok, y, 0.0)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    i00 = y0.astype(np.intp) * W + x0.astype(np.intp)
    flat = img.ravel()
    v00 = flat[i00]
    v01 = flat[i00 + 1]
    v10 = flat[i00 + W]
    v11 = flat[i00 + W + 1]
    top = v00 + (v01 - v00) * fx
    bot = v10 + (v11 - v10) * fx
    return np.where(ok, top + (bot - top) * fy, np.nan)


# ====================================================================================== candidates
def _saddle_candidates(g, sigma, n_expected, upsample=1):
    """Local maxima of the saddle response ``-det(H)`` of the smoothed image.

    Returns positions (M, 2) in original pixels, the Hessians (M, 3) = (Ixx, Ixy, Iyy) and the
    responses (M,)."""
    if upsample > 1:
        g = cv2.resize(g, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_CUBIC)
    elif upsample < 1:
        g = cv2.resize(g, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_AREA)
    G = cv2.GaussianBlur(g, (0, 0), sigma)
    Ixx = cv2.Sobel(G, cv2.CV_32F, 2, 0, ksize=3)
    Iyy = cv2.Sobel(G, cv2.CV_32F, 0, 2, ksize=3)
    Ixy = cv2.Sobel(G, cv2.CV_32F, 1, 1, ksize=3)
    S = cv2.subtract(cv2.multiply(Ixy, Ixy), cv2.multiply(Ixx, Iyy))
    dil = cv2.dilate(S, np.ones((3, 3), np.uint8))
    m = cv2.bitwise_and(cv2.compare(S, dil, cv2.CMP_GE), cv2.compare(S, 0, cv2.CMP_GT))
    m[:1] = m[-1:] = 0
    m[:, :1] = m[:, -1:] = 0
    nz = cv2.findNonZero(m)  # row by row, as np.nonzero
    if nz is None:
        return None
    nz = nz.reshape(-1, 2)  # (x, y) pairs; (M, 1, 2) in OpenCV 4, (M, 2) in 5
    xs, ys = nz[:, 0].astype(np.intp), nz[:, 1].astype(np.intp)
    vals = S[ys, xs]
    if vals.size < 9:
        return None
    k = min(vals.size, max(n_expected, 9))
    ref = np.median(np.partition(vals, vals.size - k)[vals.size - k:])
    keep = vals > 0.04 * ref
    ys, xs, vals = ys[keep], xs[keep], vals[keep].astype(np.float64)
    c = S[ys, xs]
    le, ri = S[ys, xs - 1], S[ys, xs + 1]
    up, dn = S[ys - 1, xs], S[ys + 1, xs]
    dx = 0.5 * (ri - le)
    dy = 0.5 * (dn - up)
    dxx = ri + le - 2 * c
    dyy = up + dn - 2 * c
    dxy = 0.25 * (S[ys + 1, xs + 1] - S[ys + 1, xs - 1] - S[ys - 1, xs + 1] + S[ys - 1, xs - 1])
    det = dxx * dyy - dxy * dxy
    ok = (det > 0) & (dxx < 0)
    sdet = np.where(ok, det, 1.0)
    ox = np.clip(np.where(ok, -(dyy * dx - dxy * dy) / sdet, 0.0), -0.5, 0.5)
    oy = np.clip(np.where(ok, -(dxx * dy - dxy * dx) / sdet, 0.0), -0.5, 0.5)
    P = np.column_stack([xs + ox, ys + oy]).astype(np.float64)
    if upsample != 1:
        P = (P + 0.5) / upsample - 0.5
    H = np.column_stack([Ixx[ys, xs], Ixy[ys, xs], Iyy[ys, xs]]).astype(np.float64)
    return P, H, vals


def _polarity(Ha, Hb):
    """Frobenius product of two Hessians (N, 3): negative for colour-inverted saddles."""
    return Ha[..., 0] * Hb[..., 0] + 2 * Ha[..., 1] * Hb[..., 1] + Ha[..., 2] * Hb[..., 2]


def _unit_hessians(H):
    """Hessians scaled so that ``_polarity`` of two of them is the cosine of their angle."""
    return H / np.sqrt(_polarity(H, H) + 1e-30)[:, None]


def _edge_dirs(H):
    """The two zero directions (asymptotes) of the saddle quadratic forms (N, 3): ~ the edges."""
    a, b, c = H[:, 0], H[:, 1], H[:, 2]
    dif = np.sqrt(((a - c) / 2) ** 2 + b ** 2)
    l1 = (a + c) / 2 + dif
    l2 = (a + c) / 2 - dif
    th = 0.5 * np.arctan2(2 * b, a - c)
    e1 = np.stack([np.cos(th), np.sin(th)], 1)
    e2 = np.stack([-np.sin(th), np.cos(th)], 1)
    phi = np.arctan(np.sqrt(np.clip(l1, 1e-12, None) / np.clip(-l2, 1e-12, None)))
    return (e1 * np.cos(phi)[:, None] + e2 * np.sin(phi)[:, None],
            e1 * np.cos(phi)[:, None] - e2 * np.sin(phi)[:, None])


# ====================================================================================== growth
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


# ====================================================================================== refinement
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


# ====================================================================================== grid detector
def _grid_detect(g, cols, rows, refiner):
    """Our detector: returns (G (rows, cols, 2) with NaN for missing, message) or (None, reason)."""
    n = rows * cols
    size = 2 * max(rows, cols) + 7
    reason = "no chessboard corners (saddle points) found"
    best_G = None
    # scales: as is (squares of ~3-40 px), halved and quartered (large, blurred squares), then
    # upsampled 2x at a finer scale (squares of 2-4 px)
    h, w = g.shape
    passes = [(1, 1.0)] + [(f, 1.0) for f in (0.5, 0.25) if min(h, w) * f >= 120] + [(2, 1.4)]
    complete = None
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
            if extra and complete is None:  # a bigger board: no other scale will change that
                return None, reason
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
        return complete[0], ""
    for pos in resume:  # the fillings cut short for the finer pass, which did not complete the board
        G, extra = _fit_window(pos, refiner, rows, cols)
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
        return None, ("the chessboard in the image has more inner corners than the "
                      f"{cols}x{rows} asked for (cols x rows)")
    sub = np.where(Xm[r0:r0 + h, c0:c0 + w, None], pos[r0:r0 + h, c0:c0 + w], np.nan)
    if tr:
        sub = sub.transpose(1, 0, 2)
    return sub, int(n - nx)


# ====================================================================================== orientation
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


# ====================================================================================== OpenCV
def _opencv_find(finder, u8, cols, rows, flags):
    """OpenCV's ``finder`` (findChessboardCorners[SB]): the full grid as float32 (N, 1, 2), else None."""
    try:
        ok, c = finder(u8, (cols, rows), flags=flags)
    except cv2.error:
        return None
    return c if ok and c is not None and len(c) == rows * cols else None


def _opencv_sb(u8, cols, rows):
    c = _opencv_find(cv2.findChessboardCornersSB, u8, cols, rows, _SB_FLAGS)
    return None if c is None else c.reshape(rows, cols, 2).astype(np.float64)


def _opencv_classic(u8, cols, rows):
    """The classic detector, then cornerSubPix with a window of 0.4 of the smallest square."""
    c = _opencv_find(cv2.findChessboardCorners, u8, cols, rows, _CLASSIC_FLAGS)
    if c is None:
        return None
    G = c.reshape(rows, cols, 2).astype(np.float64)
    d = np.concatenate([np.hypot(*np.diff(G, axis=0).reshape(-1, 2).T), np.hypot(*np.diff(G, axis=1).reshape(-1, 2).T)])
    win = int(np.clip(0.4 * np.min(d), 2, 11))
    c = cv2.cornerSubPix(u8, c.astype(np.float32), (win, win), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001))
    return c.reshape(rows, cols, 2).astype(np.float64)


# ====================================================================================== public
def detect_corners(image, cols: int, rows: int, *, refine: bool = True,
                   detectors=DETECTORS) -> DetectionResult:
    """Find the ``cols x rows`` inner corners of a chessboard in ``image``.

    image: a 2-D grey or 3-channel (BGR) array (uint8, uint16 or float grey levels), or a path.
    cols, rows: inner corners per row and per column; ``cols`` runs along the board's x axis.
    refine: run our sub-pixel refinement (:func:`refine_corners`) and the consistency checks on
        the detector's corners (with ``False`` a detector's corners are returned as it gives them,
        in the canonical order).
    detectors: the detectors to try, in order, until one gives a complete board: ``"grid"``
        (ours), ``"sb"`` (cv2.findChessboardCornersSB), ``"classic"`` (cv2.findChessboardCorners
        + cornerSubPix). A board that loses corners in the checks counts as incomplete.

    Returns a :class:`DetectionResult`; corners are row-major (entry ``r*cols + c`` = board point
    ``(c, r)``) in the canonical orientation described in the module docstring. When no detector
    gives a complete board, ``found`` is False and the corners are all NaN.
    """
    with warnings.catch_warnings():  # NaN = "not placed" throughout: empty-slice means are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        return _detect_corners(image, cols, rows, refine=refine, detectors=detectors)


def _detect_corners(image, cols, rows, *, refine, detectors):
    t0 = time.perf_counter()
    cols, rows = _check_pattern(cols, rows)
    g = _as_float_gray(image)
    h, w = g.shape
    detectors = (detectors,) if isinstance(detectors, str) else tuple(detectors)
    for d in detectors:
        if d not in DETECTORS:
            raise InputError(f"unknown detector {d!r}; expected some of {', '.join(DETECTORS)}")
    n = rows * cols
    refiner = _Refiner(g)
    reasons = []
    u8 = None
    for d in detectors:
        if d == "grid":
            G, why = _grid_detect(g, cols, rows, refiner)
            if G is None or np.isnan(G).any():
                reasons.append(f"grid: {why}")
                continue
        else:
            if u8 is None:
                u8 = _as_u8(g)
            G = _opencv_sb(u8, cols, rows) if d == "sb" else _opencv_classic(u8, cols, rows)
            if G is None:
                reasons.append(f"{d}: not found")
                continue
        G = _canonical(G, refiner.g)
        method = d
        if refine:
            G, lost = _refine_and_check(G, refiner, d)
            method += "+refine"
        else:
            lost = 0
        q = G.reshape(-1, 2)
        out = np.all(np.isfinite(q), axis=1) & ((q[:, 0] < -0.5) | (q[:, 1] < -0.5) |
                                                (q[:, 0] > w - 0.5) | (q[:, 1] > h - 0.5))
        q[out] = np.nan
        count = int(np.all(np.isfinite(q), axis=1).sum())
        if count == n:
            return DetectionResult(q, True, method, "; ".join(reasons), cols, rows, (w, h),
                                   time.perf_counter() - t0)
        reasons.append(f"{d}: found, but {n - count} of {n} corners failed the checks "
                       f"({lost} after refinement, {int(out.sum())} outside the image)")
    return DetectionResult(np.full((n, 2), np.nan), False, "none",
                           "board not found (" + "; ".join(reasons) + ")", cols, rows, (w, h),
                           time.perf_counter() - t0)


def _refine_and_check(G, refiner, detector):
    """Our refinement of a detected board (rows, cols, 2), then the checks: corners that ran
    away, disagree with their neighbours (leave-one-out fit), lie off the smooth global model or
    fail the X test are dropped. The grid detector's dropped corners are predicted, refined and
    tested again; an OpenCV detector's are restored to its own estimate where that passes the
    neighbour test. Returns (G, number of corners lost)."""
    rows, cols = G.shape[:2]
    n = rows * cols
    ok = np.isfinite(G[..., 0])
    nodes = np.nonzero(ok)
    G = G.copy()
    G0 = G.copy()
    # a second round (local maps re-fitted from refined neighbours) gains ~3% in accuracy;
    # it is skipped on boards with many corners to stay fast
    refiner.refine(G, nodes, outer=2 if n <= 300 else 1, inner=3 if n <= 300 else 5)
    _reject_runaways(G, G0, nodes)
    # 0.3 of the lattice step (x 1.5 on the edges): lens curvature at the border of a strongly
    # distorted image stays below; a wrong assignment is a whole step off
    _drop_outliers(G, thr=0.3)
    G[_global_outliers(G)] = np.nan
    G[np.isfinite(G[..., 0]) & ~(np.nan_to_num(_xness(refiner, G)) > 0.35)] = np.nan
    lost = ok & ~np.isfinite(G[..., 0])
    if lost.any():
        if detector == "grid":
            for _ in range(3):
                todo = ok & ~np.isfinite(G[..., 0])
                if not todo.any() or not _fill_step(G, refiner, todo, 0.35).any():
                    break
        else:
            G[lost] = G0[lost]
            trial = G.copy()
            _drop_outliers(trial, thr=0.3, rounds=1)
            G[lost & ~np.isfinite(trial[..., 0])] = np.nan
    return G, int((ok & ~np.isfinite(G[..., 0])).sum())


def draw_corners(image, corners, cols: int, rows: int) -> np.ndarray:
    """A BGR uint8 copy of ``image`` with the corners drawn (OpenCV's drawChessboardCorners when
    all are present, else a circle per found corner)."""
    cols, rows = _check_pattern(cols, rows)
    img = np.asarray(image)
    if img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 1):
        vis = cv2.cvtColor(_as_u8(_to_gray(img, "float")), cv2.COLOR_GRAY2BGR)
    else:
        vis = img[..., :3] if img.dtype == np.uint8 else cv2.cvtColor(_as_u8(_to_gray(img, "float")), cv2.COLOR_GRAY2BGR)
        vis = np.ascontiguousarray(vis)
    q = np.asarray(corners.corners if isinstance(corners, DetectionResult) else corners, float)
    ok = np.all(np.isfinite(q), axis=1)
    if ok.all() and len(q) == rows * cols:
        cv2.drawChessboardCorners(vis, (cols, rows), q.astype(np.float32).reshape(-1, 1, 2), True)
    else:
        r = max(2, int(round(min(vis.shape[:2]) / 200)))
        for u, v in q[ok]:
            cv2.circle(vis, (int(round(u)), int(round(v))), r, (0, 0, 255), 1, cv2.LINE_AA)
    return vis


# ====================================================================================== many images
def _detect_one(path, cols, rows, refine, detectors, overlay_dir, overlay_name):
    """Worker: (size or None, DetectionResult or None, error message or None)."""
    try:
        raw = _read_raw(path)
        g = _to_gray(raw, "float", f"image '{path}'")
    except InputError as e:
        return None, None, str(e)
    size = (int(g.shape[1]), int(g.shape[0]))
    try:
        res = detect_corners(g, cols, rows, refine=refine, detectors=detectors)
    except Exception as e:  # a detector crash on one image must not stop the run
        return size, None, f"detection failed: {type(e).__name__}: {e}"
    if overlay_dir is not None and res.count:
        try:
            ok, buf = cv2.imencode(".png", draw_corners(raw, res, cols, rows))
            if ok:
                write_atomic(Path(overlay_dir) / overlay_name, buf.tobytes())
        except (OSError, cv2.error, InputError) as e:
            return size, res, f"overlay not written: {e}"
    return size, res, None


def _read_raw(path):
    """The decoded image as stored (for overlays in colour); same checks as :func:`read_image`."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"image '{p}' does not exist")
    if p.is_dir():
        raise InputError(f"image '{p}' is a folder, expected an image file")
    try:
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as e:
        raise InputError(f"image '{p}' cannot be read: {e}") from None
    if data.size == 0:
        raise InputError(f"image '{p}' is empty (0 bytes)")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"image '{p}' is not a readable image (expected PNG, JPEG, TIFF, BMP or PNM)")
    return img


def _worker_init():
    cv2.setNumThreads(1)  # one image per process: no nested thread pools


class _Progress:
    """tqdm when installed, else a one-line text bar on stderr."""

    def __init__(self, total, enabled, desc="detect"):
        self.total, self.enabled, self.desc = total, enabled, desc
        self.n = 0
        self.failed = 0
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, desc=desc, unit="img", file=sys.stderr)
            except ImportError:
                self.bar = None
                self._draw()

    def update(self, failed=False):
        self.n += 1
        self.failed += int(failed)
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(1)
            if self.failed:
                self.bar.set_postfix(failed=self.failed)
        else:
            self._draw()

    def _draw(self):
        width = 30
        done = int(width * self.n / max(self.total, 1))
        extra = f", {self.failed} failed" if self.failed else ""
        sys.stderr.write(f"\r{self.desc}: [{'#' * done}{'.' * (width - done)}] {self.n}/{self.total}{extra}")
        if self.n == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _run_pool(args, results, workers, bar):
    """Run ``_detect_one`` over ``args`` in worker processes, filling ``results`` in place.

    The processes come from a fork server (spawn where there is none): forking this process
    itself, with OpenCV's, BLAS's and the executor's own threads running, can deadlock the
    children. As with any multiprocessing code, a script calling this must guard its top level
    with ``if __name__ == "__main__":``; if the pool cannot run, the images it left are detected
    in this process (with a warning)."""
    from concurrent.futures.process import BrokenProcessPool

    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(["lenscal.detect"])
    try:
        with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, mp_context=ctx) as ex:
            futs = {ex.submit(_detect_one, *a): k for k, a in enumerate(args)}
            for fut in as_completed(futs):
                k = futs[fut]
                try:
                    results[k] = fut.result()
                except BrokenProcessPool:
                    raise
                except Exception as e:  # this image's worker failed: report it, go on
                    results[k] = (None, None, f"worker failed: {type(e).__name__}: {e}")
                bar.update(failed=results[k][1] is None or not results[k][1].found)
    except (BrokenProcessPool, OSError, RuntimeError) as e:
        warnings.warn(f"detection worker processes failed ({type(e).__name__}: {e}); "
                      "detecting the remaining images in this process", RuntimeWarning, stacklevel=3)


def _natural_key(path):
    """Sort key: 'img2' before 'img10'."""
    import re
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _view_names(paths):
    names = [p.name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(p) for p in paths]


def image_files(paths) -> list:
    """The image files of ``paths`` (files, or folders: their PNG/JPEG/TIFF/BMP/PNM files in natural
    name order, img2 before img10), as Paths in input order; none -> InputError."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files += sorted((f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTENSIONS and f.is_file()),
                            key=_natural_key)
        else:
            files.append(p)
    if not files:
        raise InputError("no image files given (or the folders hold no PNG/JPEG/TIFF/BMP/PNM images)")
    return files


def view_names(files) -> list:
    """The view names :func:`detect_images` gives ``files``: file names, full paths when names repeat."""
    return _view_names([Path(f) for f in files])


def detect_images(paths, cols: int, rows: int, *, spacing: float = 1.0, unit: str = "square",
                  workers: int = 2, progress: bool = True, overlay_dir=None, refine: bool = True,
                  detectors=DETECTORS):
    """Detect the board in every image; returns ``(Observations, failures)``.

    paths: image files, or folders (their images, in natural name order: img2 before img10).
    cols, rows: inner corners per row / per column; spacing, unit: the square size.
    workers: processes (1 = in this process). progress: a progress bar on stderr (tqdm if
    installed). overlay_dir: if given (an existing folder), ``<image stem>_corners.png`` with the
    detected corners drawn is written there for every image with a detection (atomically).

    Views are named by file name (by path when names repeat) and kept in input order; only boards
    found completely become views. ``failures`` maps each other image's name to the reason
    (unreadable, board not found, ...); the run never stops for one image.
    Raises InputError for bad arguments or when the readable images differ in size, and
    EstimationError when the board was found in none of them.
    """
    cols, rows = _check_pattern(cols, rows)
    board = Board(rows=rows, cols=cols, spacing=spacing, unit=unit)
    files = image_files(paths)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise InputError(f"`workers` must be a positive integer, got {workers!r}")
    if overlay_dir is not None and not Path(overlay_dir).is_dir():
        raise InputError(f"overlay folder '{overlay_dir}' does not exist")
    detectors = (detectors,) if isinstance(detectors, str) else tuple(detectors)
    for d in detectors:
        if d not in DETECTORS:
            raise InputError(f"unknown detector {d!r}; expected some of {', '.join(DETECTORS)}")
    names = _view_names(files)
    overlay_names = [f"{Path(n).stem if len(set(names)) == len(names) else f'{k:04d}_' + f.stem}_corners.png"
                     for k, (n, f) in enumerate(zip(names, files))]
    args = [(str(f), cols, rows, refine, detectors, overlay_dir, on) for f, on in zip(files, overlay_names)]
    results = [None] * len(files)
    bar = _Progress(len(files), progress)
    try:
        if workers > 1 and len(files) > 1:
            _run_pool(args, results, int(workers), bar)
        for k, a in enumerate(args):  # in this process (also whatever a broken pool left undone)
            if results[k] is None:
                results[k] = _detect_one(*a)
                bar.update(failed=results[k][1] is None or not results[k][1].found)
    finally:
        bar.close()
    failures = {}
    sizes = {}
    views = []
    for name, (size, res, err) in zip(names, results):
        if size is not None:
            sizes.setdefault(size, []).append(name)
        if res is None:
            failures[name] = err
            continue
        if not res.found:
            failures[name] = res.message or "board not found"
            continue
        if err:  # the view is fine, only its overlay image could not be written
            failures[name] = err
        views.append(View(name, res.corners))
    if len(sizes) > 1:
        desc = "; ".join(f"{w}x{h} ({len(v)} image{'s' if len(v) > 1 else ''}, e.g. {v[0]})"
                         for (w, h), v in sorted(sizes.items(), key=lambda kv: -len(kv[1])))
        raise InputError(f"images differ in size: {desc}; calibrate each camera/resolution separately")
    if not views:
        first = next(iter(failures.items()), ("", ""))
        err = EstimationError(f"the {cols}x{rows} board was found in none of the {len(files)} images "
                              f"(e.g. {first[0]}: {first[1]})")
        err.failures = failures  # {name: reason} of every image, for callers that list them
        raise err
    (w, h), = sizes.keys()
    return Observations((w, h), board, views), failures
