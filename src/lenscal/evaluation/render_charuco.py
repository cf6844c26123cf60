"""Rendering of ChArUco views with exact ground truth (test images and benchmarks of
:mod:`lenscal.detect.charuco`), and poses that reach the image corners.

The board texture is OpenCV's own ``CharucoBoard.generateImage`` at ``px_per_square`` pixels per
square (squares on whole texels, so that every chessboard corner is a texel corner). Each output
pixel is ``supersample x supersample`` sub-pixel samples; every sample goes the path of
:func:`lenscal.evaluation.render.render_view`: undistorted through the lens model, back-projected
through ``K`` and the pose onto the board plane, and given the (bilinearly interpolated) texture
value there; the samples are averaged (box filter). Bilinear interpolation of a texture whose
edges lie on texel boundaries is point-symmetric about each chessboard corner, so the rendered
corner is where the truth says: ``distortion.distort(project(board point))``.

Board frame (lenscal's, :class:`lenscal.board.CharucoBoard`): inner corner ``r*(cols-1) + c`` at
``(c*spacing, r*spacing, 0)`` = OpenCV's ChArUco corner id of the same number.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..board import CharucoBoard
from ..errors import InputError
from ..estimation.pinhole import project
from .render import _blur_and_noise, _board_uv, _check_render_options
from .synthetic import _random_pose

__all__ = ["render_charuco_view", "charuco_poses", "render_charuco_views", "visible_corners"]

def visible_corners(q_truth, q_ideal, distortion, image_size, margin: float = 0.0) -> np.ndarray:
    """Mask of the truth corners inside the image (``margin`` px from its border) that are truly
    seen there: the lens map taken back (undistort) returns their ideal pixel (a lens model folding
    far-off points back into the image does not count)."""
    w, h = image_size
    q = np.asarray(q_truth, float)
    ok = np.all(np.isfinite(q), 1)
    with np.errstate(invalid="ignore"):
        ok &= (q[:, 0] >= margin - 0.5) & (q[:, 1] >= margin - 0.5) & (q[:, 0] <= w - 0.5 - margin) & \
              (q[:, 1] <= h - 0.5 - margin)
    if distortion is not None and ok.any():
        back = np.full_like(q, np.nan)
        back[ok] = distortion.undistort(q[ok])
        with np.errstate(invalid="ignore"):
            ok &= np.hypot(*(back - q_ideal).T) < 1e-3 * (1 + np.hypot(*q_ideal.T) / 1e3)
    return ok


def render_charuco_view(cboard: CharucoBoard, K, distortion, rvec, tvec, image_size, *, supersample: int = 4,
                        px_per_square: int = 96, blur_px: float = 0.0, noise_grey: float = 0.0, rng=None,
                        margin_squares: float = 0.5, black: float = 0.08, white: float = 0.92,
                        background: float = 0.5):
    """Render one ChArUco view; returns ``(image uint8 (h, w), truth (N, 2), visible (N,))``.

    ``truth`` are the exact distorted images of the ``(rows-1)*(cols-1)`` inner corners (row-major
    by id), ``visible`` those inside the image (:func:`visible_corners`). ``margin_squares``: the
    white border around the squares; beyond it ``background``. Blur (sigma, px) and Gaussian noise
    (grey levels of 255) as in :func:`lenscal.evaluation.render.render_view`.
    """
    if not isinstance(cboard, CharucoBoard):
        raise InputError("`cboard` must be a lenscal.board.CharucoBoard")
    w, h, s = _check_render_options(image_size, supersample, blur_px, noise_grey)
    P = int(px_per_square)
    tex = cboard.texture(P, margin_squares).astype(np.float32) * np.float32((white - black) / 255.0) + np.float32(black)
    m = int(round(margin_squares * P))
    K = np.asarray(K, float)
    board = cboard.board
    rng = np.random.default_rng(rng)
    # board coordinates (U, V in squares) of the pixel centres, one pixel beyond the image on each
    # side; the sub-pixel samples interpolate them bilinearly (the lens and perspective maps are
    # smooth: the error is ~1e-4 px, and the same on both sides of a corner)
    uu, vv = np.meshgrid(np.arange(-1, w + 1, dtype=float), np.arange(-1, h + 1, dtype=float))
    U, V, front = _board_uv(np.column_stack([uu.ravel(), vv.ravel()]), board, K, distortion, rvec, tvec)
    U = np.where(front, U, -1e3).reshape(uu.shape)
    V = np.where(front, V, -1e3).reshape(uu.shape)
    th, tw = tex.shape
    flat = tex.ravel()
    img = np.zeros((h, w), np.float64)
    sub = (np.arange(s) + 0.5) / s - 0.5
    for dy in sub:
        for dx in sub:
            ox, oy = int(np.floor(dx)), int(np.floor(dy))
            fx, fy = dx - ox, dy - oy
            sl = [(slice(1 + oy + a, 1 + oy + a + h), slice(1 + ox + b, 1 + ox + b + w)) for a in (0, 1) for b in (0, 1)]
            wts = [(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx]
            Us = sum(wt * U[q] for wt, q in zip(wts, sl))
            Vs = sum(wt * V[q] for wt, q in zip(wts, sl))
            # texel coordinates: lenscal's corner (c, r) is OpenCV's square corner (c+1, r+1)
            tx = m - 0.5 + (Us + 1.0) * P
            ty = m - 0.5 + (Vs + 1.0) * P
            x0, y0 = np.floor(tx), np.floor(ty)
            inside = (x0 >= 0) & (y0 >= 0) & (x0 < tw - 1) & (y0 < th - 1)
            i00 = np.where(inside, y0 * tw + x0, 0).astype(np.intp)
            ax, ay = tx - x0, ty - y0
            top = flat[i00] * (1 - ax) + flat[i00 + 1] * ax
            bot = flat[i00 + tw] * (1 - ax) + flat[i00 + tw + 1] * ax
            img += np.where(inside, top * (1 - ay) + bot * ay, background)
    img /= s * s
    img = _blur_and_noise(img, blur_px, noise_grey, rng)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    qi = project(board.object_points(), K, rvec, tvec)
    truth = qi if distortion is None else distortion.distort(qi)
    truth = np.asarray(truth, float)
    return out, truth, visible_corners(truth, qi, distortion, (w, h))


def _rot(axis, angle):
    return cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) * angle)[0]


def _partial_pose(rng, cboard, K, size, tilt, dist, image_corner):
    """A pose whose board covers ``image_corner`` (0..3: TL, TR, BR, BL) of the image and is cut by
    the image border there: 25-80 % of the corners visible, one of them within 6 % of the image
    diagonal of the image corner."""
    w, h = size
    board = cboard.board
    obj = board.object_points()
    centre_b = obj.mean(axis=0)
    ext = np.ptp(obj[:, :2], axis=0) + 2 * cboard.spacing
    corner_px = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)[image_corner]
    inward = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)[image_corner]
    diag = np.hypot(w, h)
    focal = np.sqrt(K[0, 0] * K[1, 1])
    for _ in range(400):
        phi = rng.uniform(0, 2 * np.pi)
        axis = np.array([np.cos(phi), np.sin(phi), 0.0])
        R = _rot([0, 0, 1], rng.uniform(-0.5, 0.5)) @ _rot(axis, tilt)
        fill = rng.uniform(0.6, 1.1)  # the board's width against the image's
        Z = focal * max(ext[0] / w, ext[1] / h) / fill
        aim = corner_px + inward * np.array([w, h]) * rng.uniform(0.05, 0.3, 2)
        aim_i = aim if dist is None else dist.undistort(aim[None])[0]
        if not np.all(np.isfinite(aim_i)):
            continue
        ray = np.linalg.solve(K, np.array([aim_i[0], aim_i[1], 1.0]))
        t = ray / ray[2] * Z - R @ centre_b
        pc = obj @ R.T + t
        if np.any(pc[:, 2] <= 1e-6 * Z):
            continue
        rvec = cv2.Rodrigues(R)[0].ravel()
        qi = project(obj, K, rvec, t)
        q = qi if dist is None else dist.distort(qi)
        vis = visible_corners(q, qi, dist, size, margin=2.0)
        frac = vis.mean()
        if not (0.25 <= frac <= 0.8):
            continue
        if np.min(np.hypot(*(q[vis] - corner_px).T)) > 0.06 * diag:
            continue
        return rvec, t
    raise InputError("could not place the ChArUco board across an image corner")


def charuco_poses(cboard: CharucoBoard, K, distortion, image_size, n: int, *, partial: float = 0.5, rng=0,
                  max_tilt_deg: float = 50.0) -> list[dict]:
    """``n`` poses of ``cboard``: ``round(partial * n)`` of them cut by the image border across an
    image corner (the four in turn), the others with every corner inside the image (2 px margin).
    Tilts spread evenly over [0, max_tilt_deg] (shuffled). Returns dicts ``rvec``, ``tvec``,
    ``partial``, ``tilt_deg``."""
    rng = np.random.default_rng(rng)
    K = np.asarray(K, float)
    n_part = int(round(partial * n))
    tilts = np.deg2rad(np.linspace(0, max_tilt_deg, n))
    rng.shuffle(tilts)
    out = []
    for j in range(n):
        if j < n_part:
            rvec, tvec = _partial_pose(rng, cboard, K, image_size, tilts[j], distortion, j % 4)
        else:
            rvec, tvec, _ = _random_pose(rng, cboard.board, K, image_size, tilts[j], 2.0,
                                         distortion)
        out.append({"rvec": np.asarray(rvec, float).tolist(), "tvec": np.asarray(tvec, float).tolist(),
                    "partial": j < n_part, "tilt_deg": float(np.rad2deg(tilts[j]))})
    return out


def render_charuco_views(cboard: CharucoBoard, K, distortion, image_size, poses, *, rng=None, **opts):
    """Render every pose of ``poses`` (:func:`charuco_poses`); returns lists ``images``, ``truth``
    and ``visible`` (see :func:`render_charuco_view`). Each view has its own noise stream."""
    seeds = np.random.default_rng(rng).spawn(len(poses))
    images, truth, visible = [], [], []
    for p, g in zip(poses, seeds):
        img, q, vis = render_charuco_view(cboard, K, distortion, p["rvec"], p["tvec"], image_size, rng=g, **opts)
        images.append(img)
        truth.append(q)
        visible.append(vis)
    return images, truth, visible
