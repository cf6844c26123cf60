"""Corners of one chessboard image: lenscal's grid detector, OpenCV's as fallbacks, the canonical
order, the sub-pixel refinement and its checks (see ``docs/detection.md``)."""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from ..images import to_gray
from .grid import LargerBoard, _board_seen, _fill_step, _grid_detect
from .lattice import _canonical
from .saddles import _as_float_gray, _as_u8
from .subpixel import _check_pattern, _drop_outliers, _global_outliers, _Refiner, _reject_runaways, _xness

__all__ = ["DetectionResult", "detect_corners", "draw_corners", "DETECTORS", "PARTIAL_MIN_FRACTION"]


DETECTORS = ("grid", "sb", "classic")


_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


_CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """Corners of one image: ``corners`` (rows*cols, 2) row-major, NaN where not found.

    ``found`` is True when every corner was found, or (``partial``) the board was identified with
    a few corners missing (``complete`` tells them apart); ``method`` names the detector that found the
    board (``"grid"``, ``"sb"``, ``"classic"``; ``"+refine"`` when our sub-pixel refinement ran)
    or ``"none"``; ``message`` says what happened (why not found, corners left unrefined, ...);
    ``board_seen`` (cols, rows) when the chessboard in the image has more corners than asked for
    (then ``found`` is False: a part of a larger board would put other corners at the same index)."""

    corners: np.ndarray
    found: bool
    method: str
    message: str
    cols: int
    rows: int
    image_size: tuple[int, int]
    elapsed_s: float = 0.0
    board_seen: tuple[int, int] | None = None  # (cols, rows) of a larger board seen: the size asked is wrong

    @property
    def count(self) -> int:
        """Number of corners found."""
        return int(np.all(np.isfinite(self.corners), axis=1).sum())

    @property
    def complete(self) -> bool:
        """Every corner of the board found (``found`` may also be a partial board, see
        :func:`detect_corners`'s ``partial``)."""
        return self.count == self.rows * self.cols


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


PARTIAL_MIN_FRACTION = 0.9   # a partial board keeps at least this share of its corners
PARTIAL_SKIP_FALLBACKS = 0.98  # the grid detector's partial board this complete: OpenCV's are not tried


def _outline_seen(G) -> bool:
    """Each of the four border lines of the board grid (rows, cols, 2) at least half present: the
    board's extent is seen, so no corner index can be off by a row or a column."""
    ok = np.isfinite(G[..., 0])
    return min(ok[0].mean(), ok[-1].mean(), ok[:, 0].mean(), ok[:, -1].mean()) >= 0.5


def detect_corners(image, cols: int, rows: int, *, refine: bool = True,
                   detectors=DETECTORS, partial: bool = True) -> DetectionResult:
    """Find the ``cols x rows`` inner corners of a chessboard in ``image``.

    image: a 2-D grey or 3-channel (BGR) array (uint8, uint16 or float grey levels), or a path.
    cols, rows: inner corners per row and per column; ``cols`` runs along the board's x axis.
    refine: run our sub-pixel refinement (:func:`refine_corners`) and the consistency checks on
        the detector's corners (with ``False`` a detector's corners are returned as it gives them,
        in the canonical order).
    detectors: the detectors to try, in order, until one gives a complete board: ``"grid"``
        (ours), ``"sb"`` (cv2.findChessboardCornersSB), ``"classic"`` (cv2.findChessboardCorners
        + cornerSubPix). A board that loses corners in the checks counts as incomplete.
    partial: when no detector completes the board, return the grid detector's board with the
        corners it could not place or verify as NaN, if it holds at least ``PARTIAL_MIN_FRACTION``
        of them and its outline is seen (every border line half present); ``found`` is then True
        and ``complete`` False (strongly foreshortened views with squares of 3-4 px). With a
        partial board of ``PARTIAL_SKIP_FALLBACKS`` of the corners, OpenCV's detectors (seconds
        on such views, rarely better) are not tried.

    Returns a :class:`DetectionResult`; corners are row-major (entry ``r*cols + c`` = board point
    ``(c, r)``) in the canonical orientation described in the module docstring. When no detector
    gives a complete board, ``found`` is False and the corners are all NaN.
    """
    with warnings.catch_warnings():  # NaN = "not placed" throughout: empty-slice means are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        return _detect_corners(image, cols, rows, refine=refine, detectors=detectors, partial=partial)


def _detect_corners(image, cols, rows, *, refine, detectors, partial=True):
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
    best_partial = None  # (q, count, method) of the grid detector's incomplete board
    for d in detectors:
        if d == "grid":
            G, why = _grid_detect(g, cols, rows, refiner)
            if isinstance(why, LargerBoard):  # OpenCV's detectors could only find a part of it
                return _larger(why.seen, "", cols, rows, (w, h), t0)
            if G is None or np.isnan(G).any():
                reasons.append(f"grid: {why}")
                if partial and G is not None and refine:
                    best_partial = _partial_board(G, refiner, (w, h))
                    if best_partial is not None and best_partial[1] >= PARTIAL_SKIP_FALLBACKS * n:
                        break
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
        if count == n and d != "grid" and refine:  # the grid detector checks this itself
            seen = _board_seen(q.reshape(rows, cols, 2), refiner)
            if seen != (cols, rows):
                return _larger(seen, f"{d} found {cols}x{rows} of them", cols, rows, (w, h), t0)
        if count == n:
            return DetectionResult(q, True, method, "; ".join(reasons), cols, rows, (w, h),
                                   time.perf_counter() - t0)
        reasons.append(f"{d}: found, but {n - count} of {n} corners failed the checks "
                       f"({lost} after refinement, {int(out.sum())} outside the image)")
        if partial and d == "grid" and refine and count >= PARTIAL_MIN_FRACTION * n and _outline_seen(
                q.reshape(rows, cols, 2)) and (best_partial is None or count > best_partial[1]):
            best_partial = (q, count)
    if best_partial is not None:
        q, count = best_partial
        return DetectionResult(q, True, "grid+refine", f"partial board: {n - count} of {n} corners not found ("
                               + "; ".join(reasons) + ")", cols, rows, (w, h), time.perf_counter() - t0)
    return DetectionResult(np.full((n, 2), np.nan), False, "none",
                           "board not found (" + "; ".join(reasons) + ")", cols, rows, (w, h),
                           time.perf_counter() - t0)


def _larger(seen, how, cols, rows, size, t0):
    """Not found: the chessboard in the image has ``seen`` (cols, rows) corners, more than asked."""
    return DetectionResult(np.full((rows * cols, 2), np.nan), False, "none",
                           f"the chessboard in the image has {seen[0]}x{seen[1]} inner corners (cols x rows), more "
                           f"than the {cols}x{rows} asked for" + (f" ({how})" if how else ""), cols, rows, size,
                           time.perf_counter() - t0, board_seen=tuple(seen))


def _partial_board(G, refiner, size):
    """The grid detector's incomplete board (rows, cols, 2) canonically ordered, refined and
    checked: ``(q (N, 2), count)`` if it keeps ``PARTIAL_MIN_FRACTION`` of the corners inside the
    image and its outline is seen, else None."""
    w, h = size
    rows, cols = G.shape[:2]
    G, _ = _refine_and_check(_canonical(G, refiner.g), refiner, "grid")
    q = G.reshape(-1, 2)
    out = np.all(np.isfinite(q), axis=1) & ((q[:, 0] < -0.5) | (q[:, 1] < -0.5) |
                                            (q[:, 0] > w - 0.5) | (q[:, 1] > h - 0.5))
    q[out] = np.nan
    count = int(np.all(np.isfinite(q), axis=1).sum())
    if count < PARTIAL_MIN_FRACTION * rows * cols or not _outline_seen(q.reshape(rows, cols, 2)):
        return None
    return q, count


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
        vis = cv2.cvtColor(_as_u8(to_gray(img, "float")), cv2.COLOR_GRAY2BGR)
    else:
        vis = img[..., :3] if img.dtype == np.uint8 else cv2.cvtColor(_as_u8(to_gray(img, "float")), cv2.COLOR_GRAY2BGR)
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
