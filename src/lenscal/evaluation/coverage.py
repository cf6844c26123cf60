"""Where the image holds corners: per-region cell coverage, the reach towards the image's edges and
corners, and which regions still lack corners (where the next photo should put the board).

The image is divided into ``cells`` (16 across, square-ish) and into 3 x 3 regions named
"top-left" ... "bottom-right" ("centre" in the middle). A region lacks corners when fewer than
``MIN_REGION_FILL`` of its cells hold a detected corner: the distortion there is extrapolated.
The outer band is the ring of cells along the image border, where distortion is largest.
Pixels: (0, 0) is the centre of the top-left pixel.
"""
from __future__ import annotations

import numpy as np

from ..observations import Observations

__all__ = ["REGION_NAMES", "MIN_REGION_FILL", "coverage_cells", "image_coverage", "coverage_advice"]

REGION_NAMES = (("top-left", "top", "top-right"), ("left", "centre", "right"),
                ("bottom-left", "bottom", "bottom-right"))
MIN_REGION_FILL = 0.5


def coverage_cells(size) -> tuple[int, int]:
    """(columns, rows) of the coverage grid for an image ``size`` (w, h) px: 16 across."""
    w, h = size
    return 16, max(2, int(round(16 * h / w)))


def _corners(obs) -> np.ndarray:
    views = obs if isinstance(obs, (list, tuple)) else [obs]
    q = [v.corners[v.valid] for o in views if o is not None for v in o.views]
    return np.concatenate(q) if q else np.zeros((0, 2))


def image_coverage(obs: Observations, extra: Observations | None = None) -> dict:
    """Coverage of the image by the detected corners of ``obs`` (and ``extra``, e.g. test views).

    Returns ``{"cells": (nx, ny), "counts": (ny, nx) corners per cell, "filled_fraction": of
    all cells, "regions": {name: fraction of its cells holding corners}, "lacking": [region
    names, emptiest first], "outer_band": {"corners", "filled_fraction"}, "reach_px": {image
    corner name: distance px from that image corner to the nearest detected corner}}``.
    """
    w, h = obs.image_size
    q = _corners([obs, extra])
    nx, ny = coverage_cells((w, h))
    counts = np.histogram2d(q[:, 1], q[:, 0], bins=[ny, nx], range=[[-0.5, h - 0.5], [-0.5, w - 0.5]])[0] \
        if len(q) else np.zeros((ny, nx))
    filled = counts > 0
    xs = np.array_split(np.arange(nx), 3)
    ys = np.array_split(np.arange(ny), 3)
    regions = {REGION_NAMES[i][j]: float(filled[np.ix_(ys[i], xs[j])].mean()) for i in range(3) for j in range(3)}
    lacking = sorted((n for n, f in regions.items() if f < MIN_REGION_FILL), key=lambda n: regions[n])
    ring = np.zeros_like(filled)
    ring[[0, -1], :] = True
    ring[:, [0, -1]] = True
    image_corners = {"top-left": (0, 0), "top-right": (w - 1, 0), "bottom-left": (0, h - 1),
                     "bottom-right": (w - 1, h - 1)}
    reach = {n: (float(np.min(np.hypot(q[:, 0] - x, q[:, 1] - y))) if len(q) else None)
             for n, (x, y) in image_corners.items()}
    return {"cells": (nx, ny), "counts": counts, "filled_fraction": float(filled.mean()), "regions": regions,
            "lacking": lacking, "outer_band": {"corners": int(counts[ring].sum()),
                                               "filled_fraction": float(filled[ring].mean())},
            "reach_px": reach}


def coverage_advice(cov: dict) -> str:
    """One line: which regions lack corners (where to put the board next), or that none does."""
    if not cov["lacking"]:
        return (f"coverage: every region of the image holds corners ({100 * cov['filled_fraction']:.0f}% of "
                f"{cov['cells'][0]}x{cov['cells'][1]} cells, {100 * cov['outer_band']['filled_fraction']:.0f}% of "
                "the border cells)")
    parts = [f"{n} {100 * cov['regions'][n]:.0f}%" for n in cov["lacking"]]
    return (f"coverage: regions lacking corners (share of their cells holding one): {', '.join(parts)}; the "
            "distortion there is extrapolated: put the board there in the next photos")
