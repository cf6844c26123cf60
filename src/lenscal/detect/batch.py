"""Detection over many images: worker processes, progress, one Observations for all the views
found, the reason for every image without a board."""
from __future__ import annotations

import dataclasses
import multiprocessing
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import cv2
import numpy as np

from .._io import write_atomic
from .._runtime import init_worker
from .._runtime import progress as progress_bar
from ..board import Board, CharucoBoard
from ..errors import EstimationError, InputError
from ..images import image_files, read_raw, to_gray, view_names
from ..observations import Observations, View
from .charuco import detect_charuco
from .corners import DETECTORS, detect_corners, draw_corners
from .subpixel import _check_pattern

__all__ = ["detect_images"]


def _detect_one(path, target, refine, detectors, overlay_dir, overlay_name):
    """Worker: (size or None, DetectionResult or None, error message or None). ``target``:
    (cols, rows) inner corners of a chessboard, or a :class:`CharucoBoard`."""
    try:
        raw = read_raw(path)
        g = to_gray(raw, "float", f"image '{path}'")
    except InputError as e:
        return None, None, str(e)
    size = (int(g.shape[1]), int(g.shape[0]))
    try:
        if isinstance(target, CharucoBoard):
            cols, rows = target.cols - 1, target.rows - 1
            res = detect_charuco(g, target, refine=refine)
        else:
            cols, rows = target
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


def _count(bar, failures, failed):
    """One image done on the progress bar (the failures so far as its postfix)."""
    failures[0] += int(failed)
    bar.update(1)
    if failed:
        bar.set_postfix(failed=failures[0])


def _run_pool(args, results, workers, tick):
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
        ctx.set_forkserver_preload(["lenscal.detect.batch"])
    try:
        with ProcessPoolExecutor(max_workers=workers, initializer=init_worker, mp_context=ctx) as ex:
            futs = {ex.submit(_detect_one, *a): k for k, a in enumerate(args)}
            for fut in as_completed(futs):
                k = futs[fut]
                try:
                    results[k] = fut.result()
                except BrokenProcessPool:
                    raise
                except Exception as e:  # this image's worker failed: report it, go on
                    results[k] = (None, None, f"worker failed: {type(e).__name__}: {e}")
                tick(results[k][1] is None or not results[k][1].found)
    except (BrokenProcessPool, OSError, RuntimeError) as e:
        warnings.warn(f"detection worker processes failed ({type(e).__name__}: {e}); "
                      "detecting the remaining images in this process", RuntimeWarning, stacklevel=3)


def _check_board_size(results, names, cols, rows) -> None:
    """A chessboard with more corners than asked for in any image: the size asked is wrong (a part
    of the board would be taken, a different part in different views) -> InputError saying the
    size seen (the most frequent, ``err.board_seen``) and where."""
    from collections import Counter
    seen = {n: r[1].board_seen for n, r in zip(names, results) if getattr(r[1], "board_seen", None)}
    if not seen:
        return
    count = Counter(seen.values())
    size = max(count, key=lambda s: (count[s], s[0] * s[1]))
    example = next(n for n, s in seen.items() if s == size)
    err = InputError(f"the board seen has {size[0]}x{size[1]} inner corners (cols x rows), not the {cols}x{rows} "
                     f"asked for (in {len(seen)} of {len(results)} images, e.g. {example})")
    err.board_seen, err.example, err.images, err.n_images = size, example, sorted(seen), len(results)
    raise err


LAYOUT_CHECK_IMAGES = 3  # images re-detected with the other ChArUco layout


def _check_charuco_layout(charuco: CharucoBoard, found):
    """Refuse images of a ChArUco board with the other layout (OpenCV's legacy one, before 4.6,
    or the current one): with an even number of rows the two place the markers one square apart,
    so every corner would be found at a real corner but with its neighbour's id (the board frame
    shifted by one square) and one column lost. The first :data:`LAYOUT_CHECK_IMAGES` images with
    a board (``found``: (path, name, result)) are detected with the other layout too; when it finds
    more corners, InputError naming the option."""
    if charuco.rows % 2:
        return  # odd rows: the two layouts are the same board
    other = dataclasses.replace(charuco, legacy=not charuco.legacy)
    mine = theirs = 0
    for path, _, res in found[:LAYOUT_CHECK_IMAGES]:
        img = to_gray(read_raw(path), "float", f"image '{path}'")
        mine += int(np.all(np.isfinite(res.corners), 1).sum())
        r = detect_charuco(img, other)
        theirs += int(np.all(np.isfinite(r.corners), 1).sum()) if r.found else 0
    if theirs > mine:
        what = "OpenCV's legacy layout (before 4.6, as calib.io's boards)" if other.legacy else \
            "OpenCV's current layout (4.6 and later)"
        fix = "give option `legacy`" if other.legacy else "leave out option `legacy`"
        raise InputError(f"the ChArUco board in the images has {what}: {theirs} corners found with it against {mine} "
                         f"without in the first {min(len(found), LAYOUT_CHECK_IMAGES)} images (e.g. {found[0][1]}); "
                         f"with the wrong layout every corner gets its neighbour's id: {fix}")


def detect_images(paths, cols: int = None, rows: int = None, *, spacing: float = 1.0, unit: str = "square",
                  workers: int = 2, progress: bool = True, overlay_dir=None, refine: bool = True,
                  detectors=DETECTORS, charuco: CharucoBoard | None = None):
    """Detect the board in every image; returns ``(Observations, failures)``.

    paths: image files, or folders (their images, in natural name order: img2 before img10).
    cols, rows: inner corners per row / per column; spacing, unit: the square size.
    charuco: a :class:`lenscal.board.CharucoBoard` instead of cols/rows/spacing/unit: its
    ``(cols-1) x (rows-1)`` inner corners by ChArUco id (:func:`lenscal.detect.charuco.detect_charuco`);
    every view with at least ``MIN_CORNERS`` corners becomes a view, NaN where not seen.
    workers: processes (1 = in this process). progress: a progress bar on stderr (tqdm). overlay_dir: if given (an existing folder), ``<image stem>_corners.png`` with the
    detected corners drawn is written there for every image with a detection (atomically).

    Views are named by file name (by path when names repeat) and kept in input order; only found
    boards become views (complete, or partial as :func:`detect_corners` allows). ``failures`` maps each other image's name to the reason
    (unreadable, board not found, ...); the run never stops for one image.
    Raises InputError for bad arguments, when the readable images differ in size or when any
    image shows a chessboard with more corners than ``cols x rows`` (a wrong board size: a part of
    the board would be taken, maybe a different part in each view), and EstimationError when the
    board was found in none of them.
    """
    if charuco is not None:
        if not isinstance(charuco, CharucoBoard):
            raise InputError("`charuco` must be a lenscal.board.CharucoBoard")
        board = charuco.board
        cols, rows = board.cols, board.rows
        target = charuco
    else:
        cols, rows = _check_pattern(cols, rows)
        board = Board(rows=rows, cols=cols, spacing=spacing, unit=unit)
        target = (cols, rows)
    files = image_files(paths)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise InputError(f"`workers` must be a positive integer, got {workers!r}")
    if overlay_dir is not None and not Path(overlay_dir).is_dir():
        raise InputError(f"overlay folder '{overlay_dir}' does not exist")
    detectors = (detectors,) if isinstance(detectors, str) else tuple(detectors)
    for d in detectors:
        if d not in DETECTORS:
            raise InputError(f"unknown detector {d!r}; expected some of {', '.join(DETECTORS)}")
    names = view_names(files)
    overlay_names = [f"{Path(n).stem if len(set(names)) == len(names) else f'{k:04d}_' + f.stem}_corners.png"
                     for k, (n, f) in enumerate(zip(names, files))]
    args = [(str(f), target, refine, detectors, overlay_dir, on) for f, on in zip(files, overlay_names)]
    results = [None] * len(files)
    bar = progress_bar(len(files), "detect", unit="img", enabled=progress)
    failed_so_far = [0]

    def tick(failed):
        _count(bar, failed_so_far, failed)
    try:
        if workers > 1 and len(files) > 1:
            _run_pool(args, results, int(workers), tick)
        for k, a in enumerate(args):  # in this process (also whatever a broken pool left undone)
            if results[k] is None:
                results[k] = _detect_one(*a)
                tick(results[k][1] is None or not results[k][1].found)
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
    if charuco is None:  # a ChArUco corner is known by its id: no other part of the board to take
        _check_board_size(results, names, cols, rows)
    elif views:
        _check_charuco_layout(charuco, [(f, n, r[1]) for f, n, r in zip(files, names, results)
                                        if r[1] is not None and r[1].found])
    if len(sizes) > 1:
        desc = "; ".join(f"{w}x{h} ({len(v)} image{'s' if len(v) > 1 else ''}, e.g. {v[0]})"
                         for (w, h), v in sorted(sizes.items(), key=lambda kv: -len(kv[1])))
        raise InputError(f"images differ in size: {desc}; calibrate each camera/resolution separately")
    if not views:
        first = next(iter(failures.items()), ("", ""))
        what = repr(charuco) if charuco is not None else f"the {cols}x{rows} board"
        err = EstimationError(f"{what} was found in none of the {len(files)} images "
                              f"(e.g. {first[0]}: {first[1]})")
        err.failures = failures  # {name: reason} of every image, for callers that list them
        raise err
    (w, h), = sizes.keys()
    return Observations((w, h), board, views), failures
