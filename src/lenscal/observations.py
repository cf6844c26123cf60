"""Observations: the corners of one board seen in several views (format ``lenscal.observations/1``).

In memory a view's corners are a float64 ``(rows*cols, 2)`` array of pixels, row-major over the
board (entry ``r*cols + c`` images board point ``(x[c], y[r], 0)``), NaN where not detected.
Pixel (0, 0) is the centre of the top-left pixel; image size is ``(width, height)``.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace

import numpy as np

from ._checks import check_image_size
from ._io import dumps, read_json, write_atomic
from .board import Board
from .errors import InputError

__all__ = ["View", "Observations", "load_observations", "save_observations", "check_in_image", "FORMAT_OBSERVATIONS",
           "MAX_COORDINATE"]

FORMAT_OBSERVATIONS = "lenscal.observations/1"
MAX_COORDINATE = 1e7  # px: beyond this a coordinate is not a pixel of any camera


@dataclass(frozen=True, eq=False)
class View:
    """One image of the board.

    Attributes
    ----------
    name : str
        Unique within the observations (usually the image file name).
    corners : ndarray (rows*cols, 2)
        Pixels, row-major board order, NaN where the corner was not detected.
    """

    name: str
    corners: np.ndarray

    def __post_init__(self):
        try:
            c = np.array(self.corners, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"`corners` of view {self.name!r} must be an (N, 2) array of numbers") from None
        c.setflags(write=False)
        object.__setattr__(self, "corners", c)

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of detected corners."""
        return np.all(np.isfinite(self.corners), axis=1)

    @property
    def count(self) -> int:
        return int(self.valid.sum())


@dataclass(frozen=True, eq=False)
class Observations:
    """Corners of ``board`` in each of ``views``.

    Attributes
    ----------
    image_size : tuple of int
        ``(width, height)`` of the images, pixels.
    board : Board
        The board; corner ``r*cols + c`` of a view is the image of board point
        ``(c*spacing, r*spacing, 0)``.
    views : tuple of View
        One per image, names unique.
    """

    image_size: tuple[int, int]
    board: Board
    views: tuple[View, ...] = field(default_factory=tuple)

    def __post_init__(self):
        object.__setattr__(self, "views", tuple(self.views))
        validate(self)

    def __len__(self):
        return len(self.views)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def corners(self) -> np.ndarray:
        """(V, rows*cols, 2) array of all views' corners (NaN = missing)."""
        return np.stack([v.corners for v in self.views]) if self.views else np.zeros((0, self.board.size, 2))

    def subset(self, indices_or_names) -> "Observations":
        """The views selected by index or by name, in the order given."""
        out = []
        names = self.names
        for k in indices_or_names:
            if isinstance(k, str):
                if k not in names:
                    raise InputError(f"no view named {k!r}")
                k = names.index(k)
            out.append(self.views[int(k)])
        return replace(self, views=tuple(out))

    def to_dict(self) -> dict:
        views = []
        for v in self.views:
            pts = [None if not ok else [float(u), float(w)] for (u, w), ok in zip(v.corners, v.valid)]
            views.append({"name": v.name, "corners": pts})
        return {"format": FORMAT_OBSERVATIONS, "image_size": [int(self.image_size[0]), int(self.image_size[1])],
                "board": self.board.to_dict(), "views": views}

    @classmethod
    def from_dict(cls, d, *, skip_empty: bool = False, source: str = "observations") -> "Observations":
        return _parse(d, skip_empty=skip_empty, source=source)


def _build(image_size, board, views):
    obj = object.__new__(Observations)
    object.__setattr__(obj, "image_size", image_size)
    object.__setattr__(obj, "board", board)
    object.__setattr__(obj, "views", tuple(views))
    validate(obj)
    return obj


def validate(obs: Observations) -> None:
    """Check shapes, finiteness, unique names and non-empty views; raise InputError naming the problem."""
    w, h = check_image_size(obs.image_size)
    object.__setattr__(obs, "image_size", (w, h))
    if not isinstance(obs.board, Board):
        raise InputError("`board` must be a lenscal.Board")
    n = obs.board.size
    seen = set()
    for v in obs.views:
        if not isinstance(v, View):
            raise InputError("`views` must hold lenscal.View objects")
        if not isinstance(v.name, str) or not v.name:
            raise InputError("every view needs a non-empty string `name`")
        if v.name in seen:
            raise InputError(f"duplicate view name {v.name!r}")
        seen.add(v.name)
        c = v.corners
        if c.ndim != 2 or c.shape[1] != 2:
            raise InputError(f"`corners` of view {v.name!r} must have shape (N, 2), got {c.shape}")
        if c.shape[0] != n:
            raise InputError(f"`corners` of view {v.name!r} has {c.shape[0]} entries, expected {n} (rows*cols)")
        partial = np.isnan(c).any(axis=1) != np.isnan(c).all(axis=1)
        if partial.any() or np.isinf(c).any():
            i = int(np.flatnonzero(partial | np.isinf(c).any(axis=1))[0])
            raise InputError(f"corner {i} of view {v.name!r} is not a finite (u, v) pair")
        huge = (np.abs(np.nan_to_num(c)) > MAX_COORDINATE).any(axis=1)
        if huge.any():
            i = int(np.flatnonzero(huge)[0])
            raise InputError(f"corner {i} of view {v.name!r} at ({c[i, 0]:.6g}, {c[i, 1]:.6g}) is not a pixel "
                             f"position (|u|, |v| must be below {MAX_COORDINATE:.0e} px)")
        if v.count == 0:
            raise InputError(f"view {v.name!r} has no detected corners (all null); drop it, or skip empty views "
                             "(`--skip-empty-views`, `skip_empty=True`)")


def check_in_image(obs: Observations, source: str = "") -> None:
    """Every detected corner of ``obs`` must lie inside its image, give or take a margin of 0.5 % of
    the diagonal (at least 3 px) beyond the border ``[-0.5, w - 0.5] x [-0.5, h - 0.5]``; else
    InputError naming the view, the first such corner and the image size (prefixed by ``source``)."""
    w, h = obs.image_size
    m = max(3.0, 0.005 * float(np.hypot(w, h)))
    lo = np.array([-0.5 - m, -0.5 - m])
    hi = np.array([w - 0.5 + m, h - 0.5 + m])
    for v in obs.views:
        c = v.corners
        out = np.flatnonzero(v.valid & ((c < lo) | (c > hi)).any(axis=1))
        if out.size:
            i = int(out[0])
            more = f" (and {out.size - 1} more)" if out.size > 1 else ""
            raise InputError(f"{source + ': ' if source else ''}view {v.name}: corner {i} at ({c[i, 0]:.1f}, "
                             f"{c[i, 1]:.1f}) is outside the {w}x{h} image{more}")


def _parse_corners(raw, name, n):
    if not isinstance(raw, list):
        raise InputError(f"`corners` of view {name!r} must be a list, got {type(raw).__name__}")
    if len(raw) != n:
        raise InputError(f"`corners` of view {name!r} has {len(raw)} entries, expected {n} (rows*cols)")
    out = _corners_array(raw, n)
    return out if out is not None else _parse_corners_one_by_one(raw, name, n)


def _corners_array(raw, n):
    """The (n, 2) array of ``raw`` (JSON ``[u, v]`` pairs of finite numbers, or null) in a few
    array operations; None when anything is off (the corner-by-corner parse then names it)."""
    missing = np.fromiter((p is None for p in raw), bool, count=n)
    pairs = [p for p in raw if p is not None] if missing.any() else raw
    try:
        if not all(type(p) is list for p in pairs) or not set(map(type, itertools.chain.from_iterable(pairs))) <= {
                int, float}:
            return None
        uv = np.array(pairs, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    if uv.shape != (len(pairs), 2) or not np.isfinite(uv).all():
        return None
    out = np.full((n, 2), np.nan)
    out[~missing] = uv
    return out


def _parse_corners_one_by_one(raw, name, n):
    out = np.full((n, 2), np.nan)
    for i, p in enumerate(raw):
        if p is None:
            continue
        if (not isinstance(p, list) or len(p) != 2
                or any(isinstance(a, bool) or not isinstance(a, (int, float)) for a in p)):
            raise InputError(f"corner {i} of view {name!r} must be [u, v] numbers or null, got {p!r}")
        try:
            uv = [float(a) for a in p]  # a huge JSON integer overflows float
        except OverflowError:
            uv = [np.inf, np.inf]
        if not all(np.isfinite(uv)):
            raise InputError(f"corner {i} of view {name!r} is not finite: {p!r}")
        out[i] = uv
    return out


def _parse(d, *, skip_empty=False, source="observations"):
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object with format {FORMAT_OBSERVATIONS!r}")
    fmt = d.get("format")
    if fmt != FORMAT_OBSERVATIONS:
        raise InputError(f"{source}: `format` is {fmt!r}, expected {FORMAT_OBSERVATIONS!r}")
    for key in ("image_size", "board", "views"):
        if key not in d:
            raise InputError(f"{source}: missing `{key}`")
    try:
        size = check_image_size(d["image_size"])
        board = Board.from_dict(d["board"])
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
    if not isinstance(d["views"], list):
        raise InputError(f"{source}: `views` must be a list")
    views = []
    for k, v in enumerate(d["views"]):
        if not isinstance(v, dict) or "corners" not in v:
            raise InputError(f"{source}: view {k} must be an object with `name` and `corners`")
        name = v.get("name", f"view{k:02d}")
        if not isinstance(name, str) or not name:
            raise InputError(f"{source}: view {k} has no valid `name`")
        try:
            corners = _parse_corners(v["corners"], name, board.size)
        except InputError as e:
            raise InputError(f"{source}: {e}") from None
        if skip_empty and not np.isfinite(corners).any():
            continue
        views.append(View(name, corners))
    if not views:
        raise InputError(f"{source}: no view with detected corners")
    try:
        obs = _build(size, board, views)
    except InputError as e:
        raise InputError(f"{source}: {e}") from None
    check_in_image(obs, source)
    return obs


def load_observations(path, *, skip_empty: bool = False) -> Observations:
    """Read a ``lenscal.observations/1`` file (``docs/formats.md``).

    Parameters
    ----------
    path : str or Path
        The JSON file.
    skip_empty : bool
        Drop views with no detected corner (else such a view is an error).

    Returns
    -------
    Observations

    Raises
    ------
    InputError
        Missing, unreadable or malformed file; the message names the file, the view and the corner.
    """
    return _parse(read_json(path, "observations file", nonfinite=True), skip_empty=skip_empty,
                  source=f"observations file '{path}'")


def save_observations(obs: Observations, path) -> None:
    """Write ``obs`` to ``path`` as ``lenscal.observations/1`` JSON, atomically (a failure leaves
    any existing file untouched)."""
    write_atomic(path, dumps(obs.to_dict()))
