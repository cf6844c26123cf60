"""Undistortion of whole images: maps built once, applied with ``cv2.remap``.

An output pixel ``o`` of the undistorted image is an ideal (pinhole) pixel of a camera
``K_new``. Its source in the captured image is ``calib.distort(K K_new^-1 o)``, where ``K`` is the
calibration's camera matrix of the ideal image (when the calibration has none, the ideal pixel
frame itself plays that role: ``K`` = identity, and ``K_new`` then maps ideal pixels to output
pixels).

Speed without losing accuracy. The distort direction of the paper's polynomial model is the
iterative one (damped Newton), too slow for 300k pixels (about 0.5 s for 640x480). The map is
smooth, so it is solved exactly on a coarse grid of nodes (every ``_STEP`` = 16 output pixels)
and interpolated with a separable 4-point cubic (Lagrange) — two small matrix products. The
interpolation error of a cubic peaks at a cell's centre, so the exact solution is also computed at
every cell centre: any cell whose centre error exceeds ``tol`` (default 1e-3 px), or whose stencil
touches a node where the model could not be inverted, is solved exactly pixel by pixel. Output
pixels where the inverse does not converge get map value ``-1`` (invalid) and ``solved = False``;
they are never filled with a guess. ``exact=True`` solves every pixel directly instead.
For 640x480 the maps take ~10 ms ("keep") to ~20 ms (alpha) instead of ~0.5-1.5 s exact, and
agree with the exact solution to ~1e-4 px (float32 rounding included).

Images are then resampled by ``cv2.remap`` with the float32 maps; its accuracy is OpenCV's
(bilinear is exact on float images; its cubic and Lanczos kernels use 1/32-px weight tables).
"""
from __future__ import annotations

import gzip
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view as swv

from ._io import write_atomic
from .calibration import Calibration
from .errors import EstimationError, InputError

__all__ = ["UndistortMaps", "undistort_maps", "undistort_image", "new_camera_matrix", "save_maps",
           "load_maps", "FORMAT_MAPS", "OPENCV_MAP_SUFFIXES", "opencv_map_format"]

FORMAT_MAPS = "lenscal.maps/1"
_STEP = 16          # node spacing of the interpolation grid, output pixels
_BORDER_STEP = 1.0  # spacing of the image-border samples used for the alpha rectangles, pixels

_INTERP = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC,
           "lanczos4": cv2.INTER_LANCZOS4}
_BORDER = {"constant": cv2.BORDER_CONSTANT, "replicate": cv2.BORDER_REPLICATE,
           "reflect": cv2.BORDER_REFLECT, "reflect101": cv2.BORDER_REFLECT_101, "wrap": cv2.BORDER_WRAP}
_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


@dataclass(frozen=True, eq=False)
class UndistortMaps:
    """Remap tables from the undistorted output image to the captured (distorted) image.

    ``map_x``, ``map_y``: float32 (H, W) source pixel of every output pixel (-1 where the model's
    inverse did not converge). ``camera_matrix``: K_new of the output image. ``size`` (W, H) of the
    output, ``source_size`` (W, H) of the captured image. ``solved``: bool (H, W), the model gave a
    source; ``valid``: solved and the source lies inside the captured image ([0, W-1] x [0, H-1]).
    ``max_error_px``: largest interpolation error found at the cell-centre checks (0 when every
    pixel was solved exactly). ``info``: how the maps were built (plain JSON data).
    """

    map_x: np.ndarray
    map_y: np.ndarray
    camera_matrix: np.ndarray
    size: tuple[int, int]
    source_size: tuple[int, int]
    valid: np.ndarray
    solved: np.ndarray
    max_error_px: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def valid_fraction(self) -> float:
        """Fraction of output pixels that have a source inside the captured image."""
        return float(self.valid.mean()) if self.valid.size else 0.0

    @property
    def K(self):
        return self.camera_matrix

    def __repr__(self):
        return (f"UndistortMaps(size={self.size}, source_size={self.source_size}, "
                f"valid={self.valid_fraction:.4f}, unsolved={int((~self.solved).sum())}, "
                f"max_error_px={self.max_error_px:.2g})")


# --------------------------------------------------------------------------- helpers
def _size(v, name):
    try:
        w, h = (int(x) for x in v)
        ok = all(float(x) == int(x) for x in v)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be (width, height) in pixels, got {v!r}") from None
    if not ok or w < 1 or h < 1:
        raise InputError(f"`{name}` must be two positive integers (width, height), got {v!r}")
    return w, h


def _reference_K(calib):
    K = calib.camera_matrix
    if K is None:
        return np.eye(3)
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-300:
        raise InputError("`calib.camera_matrix` must be an invertible 3x3 matrix")
    return K


def _check_calib(calib):
    if not isinstance(calib, Calibration):
        raise InputError("`calib` must be a lenscal.Calibration")


def _border_samples(size, step=_BORDER_STEP):
    """Dense samples of the border of [0, W-1] x [0, H-1]: dict side -> (N, 2)."""
    w, h = size
    xs = np.linspace(0.0, w - 1.0, max(2, int(math.ceil((w - 1) / step)) + 1))
    ys = np.linspace(0.0, h - 1.0, max(2, int(math.ceil((h - 1) / step)) + 1))
    return {"left": np.column_stack([np.zeros_like(ys), ys]),
            "right": np.column_stack([np.full_like(ys, w - 1.0), ys]),
            "top": np.column_stack([xs, np.zeros_like(xs)]),
            "bottom": np.column_stack([xs, np.full_like(xs, h - 1.0)])}


def _to_ref(Kref, q):
    """Ideal pixels -> reference coordinates ``Kref^-1 q`` (normalised when K is known)."""
    qh = np.column_stack([q, np.ones(len(q))]) @ np.linalg.inv(Kref).T
    return qh[:, :2] / qh[:, 2:3]


def _from_ref(Kref, x):
    qh = np.column_stack([x, np.ones(len(x))]) @ Kref.T
    return qh[:, :2] / qh[:, 2:3]


def _rect_inside(calib, Kref, rect, src_size, n=400):
    """True when the whole boundary of ``rect`` (reference coordinates x0, y0, x1, y1) distorts
    into the captured image (and the inverse converges there)."""
    x0, y0, x1, y1 = rect
    t = np.linspace(0.0, 1.0, n)
    pts = np.concatenate([np.column_stack([x0 + (x1 - x0) * t, np.full(n, y0)]),
                          np.column_stack([x0 + (x1 - x0) * t, np.full(n, y1)]),
                          np.column_stack([np.full(n, x0), y0 + (y1 - y0) * t]),
                          np.column_stack([np.full(n, x1), y0 + (y1 - y0) * t])])
    q = calib.distort(_from_ref(Kref, pts))
    w, h = src_size
    eps = 1e-9
    return bool(np.all(np.isfinite(q)) and q[:, 0].min() >= -eps and q[:, 1].min() >= -eps
                and q[:, 0].max() <= w - 1 + eps and q[:, 1].max() <= h - 1 + eps)


def _source_rectangles(calib, Kref):
    """Inner and outer rectangles (x0, y0, x1, y1) of the undistorted image border in reference
    coordinates. The inner one is checked to lie wholly inside the captured image (shrunk about
    its centre until it does); the outer one contains every border sample."""
    src = calib.image_size
    sides = {}
    for name, q in _border_samples(src).items():
        u = calib.undistort(q)
        if not np.all(np.isfinite(u)):
            raise EstimationError(f"the distortion model cannot undistort {int((~np.isfinite(u).all(1)).sum())} "
                                  f"samples of the image border; use new_camera='keep' or an explicit camera matrix")
        sides[name] = _to_ref(Kref, u)
    allp = np.concatenate(list(sides.values()))
    outer = np.array([allp[:, 0].min(), allp[:, 1].min(), allp[:, 0].max(), allp[:, 1].max()])
    inner = np.array([sides["left"][:, 0].max(), sides["top"][:, 1].max(),
                      sides["right"][:, 0].min(), sides["bottom"][:, 1].min()])
    if not (inner[2] > inner[0] and inner[3] > inner[1]):
        raise EstimationError("the undistorted image border encloses no rectangle; the model is not invertible "
                              "over the image")
    # safety margins against the sampling (1e-6 of the extent) and a verified inner rectangle
    span = outer[2:] - outer[:2]
    outer = outer + np.concatenate([-span, span]) * 1e-6
    c = (inner[:2] + inner[2:]) / 2
    half = (inner[2:] - inner[:2]) / 2 * (1 - 1e-6)
    for _ in range(60):
        rect = np.concatenate([c - half, c + half])
        if _rect_inside(calib, Kref, rect, src):
            break
        half *= 0.99
    else:
        raise EstimationError("could not find a rectangle of the undistorted image that lies inside the "
                              "captured image")
    return rect, outer


def new_camera_matrix(calib: Calibration, alpha: float, *, output_size=None, keep_aspect=True) -> np.ndarray:
    """Camera matrix of the undistorted image for the free scaling ``alpha`` in [0, 1].

    Like ``cv2.getOptimalNewCameraMatrix``, computed from the undistorted image border (sampled
    every pixel): ``alpha=0`` shows only the largest inner rectangle (every output pixel has a
    source), ``alpha=1`` the bounding rectangle (every source pixel is visible); in between, focal
    lengths and principal point are interpolated linearly. With ``keep_aspect`` (default) the output
    keeps K's pixel aspect ratio (one zoom for both axes, the rectangle centred), otherwise each
    axis is fitted separately as OpenCV does.
    """
    _check_calib(calib)
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise InputError(f"`alpha` must be a number in [0, 1], got {alpha!r}") from None
    if not 0.0 <= alpha <= 1.0:
        raise InputError(f"`alpha` must be in [0, 1], got {alpha!r}")
    wo, ho = _size(calib.image_size if output_size is None else output_size, "output_size")
    Kref = _reference_K(calib)
    inner, outer = _source_rectangles(calib, Kref)
    fx, fy = Kref[0, 0], Kref[1, 1]

    def fit(rect, cover):
        x0, y0, x1, y1 = rect
        ext = np.array([max(wo - 1, 1), max(ho - 1, 1)], float)
        zx = ext[0] / ((x1 - x0) * fx)
        zy = ext[1] / ((y1 - y0) * fy)
        if keep_aspect:
            z = min(zx, zy) if cover else max(zx, zy)
            zx = zy = z
        fxn, fyn = zx * fx, zy * fy
        cx = (wo - 1) / 2 - fxn * (x0 + x1) / 2
        cy = (ho - 1) / 2 - fyn * (y0 + y1) / 2
        return np.array([fxn, fyn, cx, cy])

    p0 = fit(inner, cover=False)  # the output lies inside the inner rectangle
    p1 = fit(outer, cover=True)   # the output covers the outer rectangle
    fxn, fyn, cx, cy = (1 - alpha) * p0 + alpha * p1
    skew = Kref[0, 1] / Kref[0, 0] * fxn  # keep K's skew angle (zero for lenscal's K)
    return np.array([[fxn, skew, cx], [0.0, fyn, cy], [0.0, 0.0, 1.0]])


def _lagrange4(t):
    """Cubic Lagrange weights (N, 4) for nodes at -1, 0, 1, 2 evaluated at t."""
    return np.column_stack([-t * (t - 1) * (t - 2) / 6, (t + 1) * (t - 1) * (t - 2) / 2,
                            -(t + 1) * t * (t - 2) / 2, (t + 1) * t * (t - 1) / 6])


def _nodes(n_px, step):
    """Node positions along one axis, (j-1)*step for j = 0..n_cells+2, with n_cells*step >= n_px:
    pixel x lies in cell i = x // step, interpolated from nodes i..i+3 (positions (i-1..i+2)*step)."""
    n_cells = max(1, int(math.ceil(n_px / step)))
    return (np.arange(n_cells + 3) - 1.0) * step, n_cells


def _interp_grid(N, shape, step):
    """Separable 4-point cubic interpolation of node values N (ny_nodes, nx_nodes) at every pixel of
    ``shape`` (H, W). Every cell has the same weights, so each axis is one batched product of the
    nodes' sliding windows with a (4, step) weight table (small products, no multithreaded BLAS)."""
    w = _lagrange4(np.arange(step) / step).T  # (4, step)
    T = np.matmul(swv(N, 4, axis=0), w)  # (ncy, nx_nodes, step)
    T = np.ascontiguousarray(T.transpose(0, 2, 1)).reshape(-1, N.shape[1])[: shape[0]]
    return np.matmul(swv(T, 4, axis=1), w).reshape(shape[0], -1)[:, : shape[1]]


def _interp_centres(N):
    """The same interpolation at the centres of the cells (t = 0.5 on both axes)."""
    wc = _lagrange4(np.array([0.5]))[0]
    return swv(swv(N, 4, axis=0) @ wc, 4, axis=1) @ wc


def _solve(calib, A, u, v):
    """Exact source pixels of output pixels (u, v) (flat arrays): NaN where not converged."""
    ideal = np.column_stack([A[0, 0] * u + A[0, 1] * v + A[0, 2], A[1, 0] * u + A[1, 1] * v + A[1, 2]])
    return calib.distort(ideal)


def _output_to_ideal(Kref, K_new):
    A = Kref @ np.linalg.inv(K_new)
    if not np.allclose(A[2], [0, 0, 1], atol=1e-12):
        raise InputError("`new_camera` must be a pinhole camera matrix with last row [0, 0, 1]")
    return A


def undistort_maps(calib: Calibration, *, new_camera=None, output_size=None, keep_aspect=True,
                   exact=False, tol=1e-3) -> UndistortMaps:
    """Build the remap tables that undistort images taken with ``calib``'s camera.

    ``new_camera``: None or ``"keep"`` (the output is the ideal image of ``calib.camera_matrix``),
    a number ``alpha`` in [0, 1] (see :func:`new_camera_matrix`: 0 = no invalid output pixel,
    1 = every source pixel visible), or an explicit 3x3 camera matrix. ``output_size`` (W, H),
    default the calibration's image size. ``keep_aspect``: for alpha, one zoom for both axes.
    ``exact``: solve the model at every pixel instead of interpolating verified coarse-grid
    solutions (``tol`` px, checked at every cell centre; see the module notes).
    """
    t0 = time.perf_counter()
    _check_calib(calib)
    wo, ho = _size(calib.image_size if output_size is None else output_size, "output_size")
    ws, hs = _size(calib.image_size, "calib.image_size")
    Kref = _reference_K(calib)
    if new_camera is None or (isinstance(new_camera, str) and new_camera == "keep"):
        K_new, spec = Kref.copy(), "keep"
    elif isinstance(new_camera, str):
        raise InputError(f"`new_camera` must be None, 'keep', a number alpha in [0, 1] or a 3x3 matrix, "
                         f"got {new_camera!r}")
    elif np.ndim(new_camera) == 0:
        if isinstance(new_camera, bool):
            raise InputError(f"`new_camera` alpha must be a number in [0, 1], got {new_camera!r}")
        K_new = new_camera_matrix(calib, new_camera, output_size=(wo, ho), keep_aspect=keep_aspect)
        spec = float(new_camera)
    else:
        try:
            K_new = np.array(new_camera, dtype=float)
        except (TypeError, ValueError):
            raise InputError("`new_camera` matrix must be 3x3 numbers") from None
        if K_new.shape != (3, 3) or not np.all(np.isfinite(K_new)) or abs(np.linalg.det(K_new)) < 1e-300:
            raise InputError(f"`new_camera` matrix must be a finite invertible 3x3 matrix, got shape {K_new.shape}")
        spec = "matrix"
    if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and tol > 0 and math.isfinite(tol)):
        raise InputError(f"`tol` must be a positive number of pixels, got {tol!r}")
    A = _output_to_ideal(Kref, K_new)

    info = {"new_camera": spec, "keep_aspect": bool(keep_aspect)}
    max_err = 0.0
    if exact or min(wo, ho) < 4 * _STEP:
        uu, vv = np.meshgrid(np.arange(wo, dtype=float), np.arange(ho, dtype=float))
        q = _solve(calib, A, uu.ravel(), vv.ravel())
        mx = q[:, 0].reshape(ho, wo).copy()
        my = q[:, 1].reshape(ho, wo).copy()
        info.update(method="exact", exact_pixels=wo * ho)
    else:
        nx, ncx = _nodes(wo, _STEP)
        ny, ncy = _nodes(ho, _STEP)
        nu, nv = np.meshgrid(nx, ny)
        qn = _solve(calib, A, nu.ravel(), nv.ravel())
        node_bad = ~np.isfinite(qn).all(1).reshape(len(ny), len(nx))
        Nx = np.where(node_bad, 0.0, qn[:, 0].reshape(node_bad.shape))
        Ny = np.where(node_bad, 0.0, qn[:, 1].reshape(node_bad.shape))
        # exact and interpolated values at the cell centres (where the cubic's error peaks)
        cu, cv = np.meshgrid((np.arange(ncx) + 0.5) * _STEP, (np.arange(ncy) + 0.5) * _STEP)
        qc = _solve(calib, A, cu.ravel(), cv.ravel())
        err = np.hypot(_interp_centres(Nx) - qc[:, 0].reshape(ncy, ncx),
                       _interp_centres(Ny) - qc[:, 1].reshape(ncy, ncx))
        stencil_bad = swv(node_bad, (4, 4)).any(axis=(2, 3))
        taint = stencil_bad | ~np.isfinite(err) | (err > tol)
        good_err = err[~taint]
        max_err = float(good_err.max()) if good_err.size else 0.0
        mx = _interp_grid(Nx, (ho, wo), _STEP)
        my = _interp_grid(Ny, (ho, wo), _STEP)
        n_exact = 0
        if taint.any():
            px = np.repeat(np.repeat(taint, _STEP, axis=0), _STEP, axis=1)[:ho, :wo]
            rr, cc = np.nonzero(px)
            q = _solve(calib, A, cc.astype(float), rr.astype(float))
            mx[rr, cc] = q[:, 0]
            my[rr, cc] = q[:, 1]
            n_exact = int(rr.size)
        info.update(method="interpolated", grid_step=_STEP, nodes=int(node_bad.size), cells=int(err.size),
                    cells_solved_exactly=int(taint.sum()), exact_pixels=n_exact, tol_px=float(tol))
    solved = np.isfinite(mx) & np.isfinite(my)
    if not solved.all():
        mx[~solved] = -1.0
        my[~solved] = -1.0
    valid = solved & (mx >= 0) & (my >= 0) & (mx <= ws - 1) & (my <= hs - 1)
    info["seconds"] = time.perf_counter() - t0
    return UndistortMaps(mx.astype(np.float32), my.astype(np.float32), K_new, (wo, ho), (ws, hs), valid,
                         solved, max_err, info)


def undistort_image(image, maps: UndistortMaps, *, interpolation="linear", border="constant",
                    border_value=0) -> np.ndarray:
    """Undistort ``image`` (H, W) or (H, W, C), dtype uint8, uint16, int16, float32 or float64, with
    prepared ``maps`` (see :func:`undistort_maps`); returns the output image, same dtype.

    ``interpolation``: "nearest", "linear", "cubic" or "lanczos4"; ``border``: "constant" (with
    ``border_value``), "replicate", "reflect", "reflect101" or "wrap". Pixels whose
    source could not be computed (``maps.solved`` False) are always set to ``border_value``.
    """
    if not isinstance(maps, UndistortMaps):
        raise InputError("`maps` must be lenscal.remap.UndistortMaps (from undistort_maps or load_maps)")
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise InputError(f"`image` must be (H, W) or (H, W, C), got shape {img.shape}")
    ws, hs = maps.source_size
    if img.shape[:2] != (hs, ws):
        raise InputError(f"`image` is {img.shape[1]}x{img.shape[0]} but the maps were built for "
                         f"{ws}x{hs} images")
    if img.dtype not in _DTYPES:
        raise InputError(f"`image` dtype {img.dtype} is not supported; use uint8, uint16, int16, float32 or float64")
    if interpolation not in _INTERP:
        raise InputError(f"`interpolation` must be one of {', '.join(_INTERP)}, got {interpolation!r}")
    if border not in _BORDER:
        raise InputError(f"`border` must be one of {', '.join(_BORDER)}, got {border!r}")
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels < 1:
        raise InputError("`image` has no channels")
    try:
        bv = np.broadcast_to(np.asarray(border_value, dtype=float), (channels,)).copy()
    except ValueError:
        raise InputError(f"`border_value` must be one number or {channels} (one per channel), "
                         f"got {border_value!r}") from None
    src = np.ascontiguousarray(img)
    flag, mode = _INTERP[interpolation], _BORDER[border]
    if channels <= 4 or np.all(bv == bv[0]):
        scalar = tuple(bv[:4].tolist()) + (0.0,) * (4 - min(channels, 4))
        out = cv2.remap(src, maps.map_x, maps.map_y, flag, borderMode=mode, borderValue=scalar)
        if img.ndim == 3 and out.ndim == 2:
            out = out[:, :, None]
    else:  # cv2 takes at most 4 border values: one channel at a time
        out = np.stack([cv2.remap(np.ascontiguousarray(img[:, :, c]), maps.map_x, maps.map_y, flag,
                                  borderMode=mode, borderValue=float(bv[c])) for c in range(channels)], axis=2)
    if not maps.solved.all():
        out[~maps.solved] = (bv if img.ndim == 3 else bv[0]).astype(out.dtype)
    return out


# --------------------------------------------------------------------------- files
# OpenCV FileStorage suffixes (each also gzipped): maps any OpenCV (C++, Python) reads and remaps with
OPENCV_MAP_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
_MAX_INFO = 4000  # characters: OpenCV's FileStorage writes strings up to 4096 (the maps' info is ~200)


def opencv_map_format(path) -> str | None:
    """The FileStorage suffix of ``path`` (``.yml``, ``.yaml``, ``.xml``, ``.json``, any case, each
    optionally ``.gz``, lowercase as OpenCV needs it) or None (a ``.npz`` file)."""
    name = Path(path).name
    gz = name.lower().endswith(".gz")
    base = (name[:-3] if gz else name).lower()
    suffix = next((s for s in OPENCV_MAP_SUFFIXES if base.endswith(s)), None)
    if suffix is not None and gz and not name.endswith(".gz"):
        raise InputError(f"maps file '{path}': OpenCV reads a gzipped FileStorage file only under a lowercase "
                         f"'.gz' suffix")
    return suffix


def save_maps(maps: UndistortMaps, path) -> None:
    """Write ``maps`` atomically (temporary file, then rename): an OpenCV FileStorage file when
    ``path`` ends in .yml, .yaml, .xml or .json (each optionally .gz: gzipped), else a
    ``lenscal.maps/1`` .npz file.

    The FileStorage file holds ``map_x``, ``map_y`` (float32, source pixel per output pixel, -1
    where there is none: ``cv::remap`` then gives the border value), ``camera_matrix`` (K of the
    output image), ``solved``, ``valid`` (uint8 0/1), the output and source sizes, ``max_error_px``
    and ``format``, the matrices base64-encoded (OpenCV 3.2+ reads them): ``cv::FileStorage fs(path,
    cv::FileStorage::READ); fs["map_x"] >> mx; fs["map_y"] >> my; cv::remap(img, out, mx, my,
    cv::INTER_LINEAR);`` reproduces lenscal's undistortion, residual field included."""
    if not isinstance(maps, UndistortMaps):
        raise InputError("`maps` must be lenscal.remap.UndistortMaps")
    suffix = opencv_map_format(path)
    if suffix is not None:
        write_atomic(path, _filestorage_bytes(maps, suffix, str(path).endswith(".gz")))
        return
    buf = io.BytesIO()
    np.savez_compressed(buf, format=np.array(FORMAT_MAPS), map_x=maps.map_x, map_y=maps.map_y,
                        camera_matrix=np.asarray(maps.camera_matrix, float),
                        size=np.array(maps.size, np.int64), source_size=np.array(maps.source_size, np.int64),
                        valid=maps.valid, solved=maps.solved, max_error_px=np.array(float(maps.max_error_px)),
                        info=np.array(json.dumps(maps.info)))
    write_atomic(path, buf.getvalue())


def _filestorage_bytes(maps, suffix, gz) -> bytes:
    fs = cv2.FileStorage(suffix, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | cv2.FILE_STORAGE_BASE64)
    fs.write("format", FORMAT_MAPS)
    fs.write("map_x", np.ascontiguousarray(maps.map_x, np.float32))
    fs.write("map_y", np.ascontiguousarray(maps.map_y, np.float32))
    fs.write("camera_matrix", np.asarray(maps.camera_matrix, np.float64))
    for k, (w, h) in (("image", maps.size), ("source", maps.source_size)):
        fs.write(f"{k}_width", int(w))
        fs.write(f"{k}_height", int(h))
    fs.write("valid", maps.valid.astype(np.uint8))
    fs.write("solved", maps.solved.astype(np.uint8))
    fs.write("max_error_px", float(maps.max_error_px))
    info = json.dumps(maps.info)
    fs.write("info", info if len(info) <= _MAX_INFO else json.dumps({"truncated": True}))
    data = fs.releaseAndGetString().encode("utf-8")
    return gzip.compress(data, compresslevel=6, mtime=0) if gz else data


def load_maps(path) -> UndistortMaps:
    """Read a maps file written by :func:`save_maps` (.npz or OpenCV FileStorage)."""
    if opencv_map_format(path) is not None:
        return _load_filestorage(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(f"maps file '{path}' does not exist") from None
    except (OSError, ValueError) as e:
        raise InputError(f"maps file '{path}' is not a lenscal maps .npz file ({e})") from None
    _check_entries(path, d, ("format", "map_x", "map_y", "camera_matrix", "size", "source_size", "valid", "solved"))
    return _maps_from(path, str(d["format"]), d["map_x"], d["map_y"], d["camera_matrix"], d["valid"], d["solved"],
                      tuple(int(v) for v in d["size"]), tuple(int(v) for v in d["source_size"]),
                      float(d["max_error_px"]) if "max_error_px" in d else 0.0,
                      str(d["info"]) if "info" in d else None, np.bool_)


def _check_entries(path, present, need) -> None:
    missing = [k for k in need if k not in present]
    if missing:
        raise InputError(f"maps file '{path}' is missing {', '.join(missing)}")


def _maps_from(path, fmt, map_x, map_y, K, valid, solved, size, source_size, max_error, info, flag_dtype):
    """The :class:`UndistortMaps` of a file's entries, checked (errors name ``path``); ``valid``
    and ``solved`` stored as ``flag_dtype``, ``info`` as JSON text or None."""
    if fmt != FORMAT_MAPS:
        raise InputError(f"maps file '{path}': `format` is {fmt!r}, expected {FORMAT_MAPS!r}")
    w, h = size
    for k, a, dt in (("map_x", map_x, np.float32), ("map_y", map_y, np.float32), ("valid", valid, flag_dtype),
                     ("solved", solved, flag_dtype)):
        if a is None or a.shape != (h, w) or a.dtype != dt:
            got = "nothing" if a is None else f"{a.dtype} {a.shape}"
            raise InputError(f"maps file '{path}': `{k}` must be {np.dtype(dt).name} {(h, w)}, got {got}")
    K = None if K is None else np.asarray(K, float)
    if K is None or K.shape != (3, 3):
        raise InputError(f"maps file '{path}': `camera_matrix` must be 3x3")
    return UndistortMaps(map_x, map_y, K, (w, h), source_size, valid.astype(bool), solved.astype(bool), max_error,
                         {} if info is None else json.loads(info))


def _load_filestorage(path) -> UndistortMaps:
    if not Path(path).is_file():
        raise InputError(f"maps file '{path}' does not exist")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except (cv2.error, SystemError):  # OpenCV's parse error reaches Python as either
        raise InputError(f"maps file '{path}' is not an OpenCV FileStorage file (OpenCV cannot parse it)") from None
    if not ok:
        raise InputError(f"maps file '{path}' is not an OpenCV FileStorage file")
    try:
        return _read_filestorage(fs, path)
    except (cv2.error, SystemError, ValueError) as e:  # a matrix or the info text that does not parse
        reason = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise InputError(f"maps file '{path}' is not a valid lenscal maps file ({reason})") from None
    finally:
        fs.release()


def _read_filestorage(fs, path) -> UndistortMaps:
    """The maps in the open FileStorage ``fs`` (errors name ``path``)."""
    need = ("format", "map_x", "map_y", "camera_matrix", "image_width", "image_height", "source_width",
            "source_height", "valid", "solved")
    _check_entries(path, [k for k in need if not fs.getNode(k).empty()], need)

    def size(k):
        return int(fs.getNode(f"{k}_width").real()), int(fs.getNode(f"{k}_height").real())
    d = {k: fs.getNode(k).mat() for k in ("map_x", "map_y", "camera_matrix", "valid", "solved")}
    err = 0.0 if fs.getNode("max_error_px").empty() else float(fs.getNode("max_error_px").real())
    info = None if fs.getNode("info").empty() else fs.getNode("info").string()
    return _maps_from(path, fs.getNode("format").string(), d["map_x"], d["map_y"], d["camera_matrix"], d["valid"],
                      d["solved"], size("image"), size("source"), err, info, np.uint8)
