"""Rendering of chessboard images with exact ground truth (test images for detection).

An image is rendered by inverse mapping: every output (sub-)pixel is undistorted to its ideal
pixel, back-projected through ``K`` and the pose onto the board plane, and given the colour of the
square it lands on. Anti-aliasing is *analytic* per sub-pixel cell: the board's square index is
linearised across the cell and the cell's coverage by the nearest grid line is the exact area of a
square cut by a straight line (the CDF of the sum of two uniform variables), so that edges are not
quantised to 1/supersample steps; the cells are then averaged (box filter) into pixels. The result
is the exact pixel-area coverage up to the curvature of the edges inside a cell and, at the corner
itself, a separable (product) approximation of the two crossing edges — both symmetric about the
corner, so they do not move it.

Conventions (as everywhere in lenscal): pixel (0, 0) is the *centre* of the top-left pixel, which
covers [-0.5, 0.5] x [-0.5, 0.5]; image size is (width, height). The board's inner corners are the
board points ``(c*s, r*s, 0)``; square ``(i, j)`` spans ``[i, i+1] x [j, j+1]`` in square units,
the chessboard squares are ``i = -1..cols-1``, ``j = -1..rows-1`` and square ``(-1, -1)`` (the one
diagonally outside corner 0) is black. A white border of ``margin_squares`` squares surrounds the
chessboard; beyond it is a uniform ``background``.

Ground-truth corners are ``distortion.distort(project(board points))``, the same points the image
is rendered from.
"""
from __future__ import annotations

import numpy as np

from ..board import Board
from ..errors import InputError
from ..estimation.pinhole import project

__all__ = ["render_view", "render_simulation"]

_CHUNK = 400_000  # sub-pixel samples processed at a time (bounds memory to ~100 MB)


def _half_plane_fraction(t, nx, ny, h):
    """Signed coverage ``2*area - 1`` in [-1, 1] of a square cell of side ``h`` centred at signed
    distance ``t`` from a straight edge with unit normal ``(nx, ny)`` (positive side = covered).

    The projection of a uniform square onto the normal is the sum of two uniform variables of
    widths ``a = |nx| h`` and ``b = |ny| h``; the covered area is its CDF at ``t`` (exact)."""
    a = np.abs(nx) * h
    b = np.abs(ny) * h
    big = np.maximum(np.maximum(a, b), 1e-9 * h)
    small = np.maximum(np.minimum(a, b), 1e-9 * h)
    at = np.abs(t)
    lo = 0.5 * (big - small)
    hi = 0.5 * (big + small)
    g = np.where(at <= lo, at / big, 0.5 - (hi - np.minimum(at, hi)) ** 2 / (2 * big * small))
    return np.sign(t) * 2.0 * g


def _axis_map(values, coord):
    """Fractional square index along one board axis (piecewise linear in the board coordinate).

    ``values`` are the corner coordinates (increasing or decreasing); outside them the first/last
    spacing is extended, so the chessboard's outer squares have the width of their neighbours."""
    v = np.asarray(values, float)
    n = v.size
    idx = np.arange(n, dtype=float)
    if v[-1] < v[0]:
        v = v[::-1]
        idx = idx[::-1]
    k = np.clip(np.searchsorted(v, coord) - 1, 0, n - 2)
    slope = (idx[k + 1] - idx[k]) / (v[k + 1] - v[k])
    return idx[k] + (coord - v[k]) * slope


def _square_grey(i, j, board, margin, black, white, background):
    """Grey value of square (i, j) (integer arrays)."""
    inside = (i >= -1) & (i <= board.cols - 1) & (j >= -1) & (j <= board.rows - 1)
    border = (i >= -1 - margin) & (i <= board.cols - 1 + margin) & (j >= -1 - margin) & (j <= board.rows - 1 + margin)
    is_black = inside & ((i + j) % 2 == 0)
    return np.where(is_black, black, np.where(border, white, background))


def _board_uv(q_distorted, board, K, distortion, rvec, tvec):
    """Fractional square indices ``(U, V)`` of the board points seen at distorted pixels ``q``
    (U = c at the corner column c, V = r at the corner row r) and a mask of the rays that hit the
    board plane in front of the camera."""
    q = np.asarray(q_distorted, float)
    qi = q if distortion is None else distortion.undistort(q)
    R = _rodrigues(rvec)
    H = np.asarray(K, float) @ np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float).ravel()])
    Hinv = np.linalg.inv(H)
    w = qi @ Hinv[:, :2].T + Hinv[:, 2]
    front = np.isfinite(w[:, 2]) & (w[:, 2] > 0)  # w = (x, y, 1) / Z_cam for H = K [r1 r2 t]
    w3 = np.where(front, w[:, 2], 1.0)
    U = np.where(front, _axis_map(board.x_values, w[:, 0] / w3), 0.0)
    V = np.where(front, _axis_map(board.y_values, w[:, 1] / w3), 0.0)
    return U, V, front


def _coverage(U, V, gU, gV, cell, board, margin, black, white, background):
    """Mean grey over cells of side ``cell`` px where the square indices are U, V with pixel
    gradients gU, gV ((N, 2) each): analytic coverage by the nearest grid line in each direction,
    combined separably over the four squares around the nearest grid node."""
    fracs = []
    for F, g in ((U, gU), (V, gV)):
        k = np.floor(F + 0.5)
        norm = np.hypot(g[:, 0], g[:, 1])
        norm = np.where(norm > 0, norm, 1e-300)
        t = (F - k) / norm  # signed distance (px) from the grid line F = k, positive towards F > k
        S = _half_plane_fraction(t, g[:, 0] / norm, g[:, 1] / norm, cell)
        fracs.append((k.astype(np.int64), 0.5 * (1 + S)))
    (ku, fu), (kv, fv) = fracs
    out = np.zeros(len(U))
    for di, wu in ((0, fu), (-1, 1 - fu)):
        for dj, wv in ((0, fv), (-1, 1 - fv)):
            out += wu * wv * _square_grey(ku + di, kv + dj, board, margin, black, white, background)
    return out


def _rodrigues(rvec):
    import cv2
    return cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]


def _check_size(image_size):
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise InputError(f"`image_size` must be (width, height), got {image_size!r}") from None
    if w <= 0 or h <= 0:
        raise InputError(f"`image_size` must be positive, got {image_size!r}")
    return w, h


def _blur_and_noise(img, blur_px, noise_grey, rng):
    """A rendered image (grey in [0, 1]) blurred (Gaussian, sigma ``blur_px`` px), in grey levels of
    255, with Gaussian noise (sigma ``noise_grey`` levels) added; not yet rounded or clipped."""
    import cv2
    if blur_px > 0:
        k = 2 * int(np.ceil(4 * blur_px)) + 1
        img = cv2.GaussianBlur(img, (k, k), blur_px, borderType=cv2.BORDER_REFLECT)
    img = img * 255.0
    if noise_grey > 0:
        img = img + rng.normal(0.0, noise_grey, img.shape)
    return img


def _check_render_options(image_size, supersample, blur_px, noise_grey):
    """The image size, supersampling factor and image degradations of a render, checked:
    returns ``(w, h, supersample)``."""
    w, h = _check_size(image_size)
    s = int(supersample)
    if s < 1:
        raise InputError(f"`supersample` must be >= 1, got {supersample!r}")
    if not (np.isfinite(blur_px) and blur_px >= 0):
        raise InputError(f"`blur_px` must be >= 0, got {blur_px!r}")
    if not (np.isfinite(noise_grey) and noise_grey >= 0):
        raise InputError(f"`noise_grey` must be >= 0, got {noise_grey!r}")
    return w, h, s


def render_view(board: Board, K, distortion, rvec, tvec, image_size, *, supersample: int = 4,
                blur_px: float = 0.0, noise_grey: float = 0.0, lighting: float | None = None,
                rng=None, margin_squares: int = 1, black: float = 0.08, white: float = 0.92,
                background: float = 0.5, dtype=np.uint8):
    """Render one view of a chessboard; returns ``(image (h, w), corners_truth (rows*cols, 2))``.

    board, K, distortion, rvec, tvec: the scene — a :class:`Board`, the 3x3 pinhole matrix, a
        distortion model (``None`` = no distortion; anything with ``undistort(q, jacobians=True)``
        and ``distort(q)``) and the pose ``R_cam_board`` (Rodrigues) / ``t_cam_board``.
    image_size: (width, height).
    supersample: sub-pixel cells per pixel side (>= 1); cells at ``u + (i + 0.5)/s - 0.5``.
    blur_px: sigma (px) of a Gaussian blur (optics) applied to the anti-aliased image.
    noise_grey: sigma of additive Gaussian noise, in 8-bit grey levels (any ``dtype``).
    lighting: ``None`` or a strength in [0, 1): a linear illumination gradient in a random
        direction, the gain going from 1 - strength to 1 across the image.
    rng: numpy Generator or seed for noise and lighting.
    margin_squares: width of the white border around the chessboard, in squares.
    black, white, background: grey levels in [0, 1].
    dtype: ``np.uint8`` (0..255), ``np.uint16`` (0..65535) or a float type (grey levels 0..255,
        not quantised).

    ``corners_truth`` are the exact distorted images of the board points (row-major).
    """
    if not isinstance(board, Board):
        raise InputError("`board` must be a lenscal.Board")
    w, h, s = _check_render_options(image_size, supersample, blur_px, noise_grey)
    if lighting is not None and not (0 <= lighting < 1):
        raise InputError(f"`lighting` must be None or a strength in [0, 1), got {lighting!r}")
    dtype = np.dtype(dtype)
    if dtype not in (np.uint8, np.uint16) and dtype.kind != "f":
        raise InputError(f"`dtype` must be uint8, uint16 or a float type, got {dtype}")
    K = np.asarray(K, float)
    rng = np.random.default_rng(rng)

    # The board's square indices (U, V) are evaluated on the lattice of sub-pixel cell corners;
    # each cell's centre value and gradient come from its four corners (error O(cell^2) in U, V,
    # ~1e-5 px for these boards). Chunks of output rows bound the memory.
    h_cell = 1.0 / s
    lat_x = np.arange(w * s + 1) * h_cell - 0.5  # cell corners: pixel u covers [u-0.5, u+0.5]
    rows_per_chunk = max(1, _CHUNK // (w * s * s))
    img = np.empty((h, w))
    for r0 in range(0, h, rows_per_chunk):
        r1 = min(h, r0 + rows_per_chunk)
        lat_y = r0 - 0.5 + np.arange((r1 - r0) * s + 1) * h_cell
        X, Y = np.meshgrid(lat_x, lat_y)
        U, V, front = _board_uv(np.column_stack([X.ravel(), Y.ravel()]), board, K, distortion, rvec, tvec)
        shape = X.shape
        U, V, front = U.reshape(shape), V.reshape(shape), front.reshape(shape)
        vals = []
        for F in (U, V):
            a, b, c, d = F[:-1, :-1], F[:-1, 1:], F[1:, :-1], F[1:, 1:]
            vals.append(((a + b + c + d) / 4).ravel())
            vals.append(np.column_stack([((b - a) + (d - c)).ravel(), ((c - a) + (d - b)).ravel()]) / (2 * h_cell))
        ok = (front[:-1, :-1] & front[:-1, 1:] & front[1:, :-1] & front[1:, 1:]).ravel()
        cov = _coverage(vals[0], vals[2], vals[1], vals[3], h_cell, board, margin_squares, black, white,
                        background)
        cov[~ok] = background
        img[r0:r1] = cov.reshape(r1 - r0, s, w, s).mean(axis=(1, 3))

    if lighting:
        phi = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:h, 0:w]
        ramp = (xx - (w - 1) / 2) * np.cos(phi) + (yy - (h - 1) / 2) * np.sin(phi)
        ramp = (ramp - ramp.min()) / max(np.ptp(ramp), 1e-12)
        img *= 1.0 - lighting * ramp
    img = _blur_and_noise(img, blur_px, noise_grey, rng)
    if dtype == np.uint8:
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    elif dtype == np.uint16:
        out = np.clip(np.rint(img * 257.0), 0, 65535).astype(np.uint16)
    else:
        out = np.clip(img, 0, 255).astype(dtype)

    obj = board.object_points()
    q = project(obj, K, rvec, tvec)
    truth = q if distortion is None else distortion.distort(q)
    return out, np.asarray(truth, float)


def render_simulation(sim, split: str = "train", *, rng=None, **opts):
    """Render every view of a :class:`~lenscal.evaluation.synthetic.Simulation`.

    split: "train", "test" or "all" (the views in ``sim.views`` order).
    rng: seed/Generator; each view gets its own child stream (noise, lighting).
    opts: passed to :func:`render_view` (supersample, blur_px, noise_grey, lighting, ...).

    Returns ``(images, truth)``: a list of images and an :class:`~lenscal.Observations` holding
    the exact (noise-free) corners of the same views, named as in the simulation.
    """
    from ..observations import Observations, View

    if split not in ("train", "test", "all"):
        raise InputError(f"`split` must be 'train', 'test' or 'all', got {split!r}")
    views = [v for v in sim.views if split == "all" or v["split"] == split]
    if not views:
        raise InputError(f"simulation has no {split!r} views")
    board = sim.train.board
    cam = sim.camera
    seeds = np.random.default_rng(rng).spawn(len(views))
    images, truth = [], []
    for v, g in zip(views, seeds):
        img, q = render_view(board, cam.K, cam.distortion, v["rvec"], v["tvec"], cam.image_size, rng=g, **opts)
        images.append(img)
        truth.append(View(v["name"], q))
    return images, Observations(tuple(cam.image_size), board, truth)
