"""Planar calibration boards: regular or rectilinear grids of corners.

Board points are row-major: index ``r*cols + c`` is the board point ``(x[c], y[r], 0)``; for a
regular board ``x[c] = c*spacing`` and ``y[r] = r*spacing``. Units are the board's ``unit``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

__all__ = ["Board", "CharucoBoard", "cross_ratio_1d"]


def cross_ratio_1d(t):
    """Cross-ratio CR(A,B,C,D) = (AC*BD)/(AD*BC) of collinear positions ``t[..., 0:4]`` (paper eq. 4).

    With A, B, C, D = t0..t3 the paper's definition (AC/CB)/(AD/DB) equals d13*d24/(d14*d23)
    with unsigned distances. Equal spacing gives 4/3.
    """
    t = np.asarray(t, dtype=float)
    d13 = np.abs(t[..., 2] - t[..., 0])
    d24 = np.abs(t[..., 3] - t[..., 1])
    d14 = np.abs(t[..., 3] - t[..., 0])
    d23 = np.abs(t[..., 2] - t[..., 1])
    return d13 * d24 / (d14 * d23)


def _check_axis(values, name):
    try:
        v = np.asarray(values)
    except (TypeError, ValueError):
        v = np.asarray(None)
    if v.dtype.kind not in "iuf":
        raise InputError(f"board `{name}` must be a list of numbers, got {values!r}")
    v = v.astype(float)
    if v.ndim != 1 or v.size < 2:
        raise InputError(f"board `{name}` must be a list of at least 2 numbers, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"board `{name}` has non-finite values")
    d = np.diff(v)
    if not (np.all(d > 0) or np.all(d < 0)):
        raise InputError(f"board `{name}` must be strictly monotonic")
    return v


@dataclass(frozen=True, eq=False)
class Board:
    """A planar grid of ``rows x cols`` corners.

    Either regular (``spacing``) or rectilinear (explicit ``x`` of length cols and ``y`` of length
    rows, e.g. Zhang's 8x8-squares target); ``spacing`` is then unused.
    """

    rows: int
    cols: int
    spacing: float = 1.0
    unit: str = "square"
    x: np.ndarray | None = field(default=None)
    y: np.ndarray | None = field(default=None)

    def __post_init__(self):
        for name in ("rows", "cols"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
                raise InputError(f"board `{name}` must be an integer >= 2, got {v!r}")
            object.__setattr__(self, name, int(v))
        if isinstance(self.spacing, (bool, np.bool_)) or not isinstance(self.spacing, (int, float, np.integer, np.floating)):
            raise InputError(f"board `spacing` must be a positive number, got {self.spacing!r}")
        s = float(self.spacing)
        if not np.isfinite(s) or s <= 0:
            raise InputError(f"board `spacing` must be a positive number, got {self.spacing!r}")
        object.__setattr__(self, "spacing", s)
        if not isinstance(self.unit, str) or not self.unit:
            raise InputError(f"board `unit` must be a non-empty string, got {self.unit!r}")
        if (self.x is None) != (self.y is None):
            raise InputError("board needs both `x` and `y` for a rectilinear grid, or neither")
        if self.x is not None:
            x = _check_axis(self.x, "x")
            y = _check_axis(self.y, "y")
            if x.size != self.cols:
                raise InputError(f"board `x` has {x.size} values, expected cols={self.cols}")
            if y.size != self.rows:
                raise InputError(f"board `y` has {y.size} values, expected rows={self.rows}")
            x.setflags(write=False)
            y.setflags(write=False)
            object.__setattr__(self, "x", x)
            object.__setattr__(self, "y", y)

    # ------------------------------------------------------------------ geometry
    @property
    def size(self) -> int:
        """Number of corners, rows*cols."""
        return self.rows * self.cols

    @property
    def is_regular(self) -> bool:
        return self.x is None

    @property
    def x_values(self) -> np.ndarray:
        """Board x coordinate of each column (length cols)."""
        return np.arange(self.cols) * self.spacing if self.x is None else np.array(self.x)

    @property
    def y_values(self) -> np.ndarray:
        """Board y coordinate of each row (length rows)."""
        return np.arange(self.rows) * self.spacing if self.y is None else np.array(self.y)

    def object_points(self) -> np.ndarray:
        """(rows*cols, 3) board points, row-major, z = 0, in the board's unit."""
        xx, yy = np.meshgrid(self.x_values, self.y_values)
        return np.column_stack([xx.ravel(), yy.ravel(), np.zeros(self.size)])

    def lines(self) -> list[np.ndarray]:
        """Point indices of every grid line: the rows (each ``cols`` long) then the columns."""
        idx = np.arange(self.size).reshape(self.rows, self.cols)
        return [idx[r] for r in range(self.rows)] + [idx[:, c] for c in range(self.cols)]

    def line_index_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(row_lines (rows, cols), col_lines (cols, rows)) index arrays of the grid lines."""
        idx = np.arange(self.size).reshape(self.rows, self.cols)
        return idx, idx.T.copy()

    def quadruples(self) -> tuple[np.ndarray, np.ndarray]:
        """Every 4 consecutive collinear corners along rows and columns.

        Returns ``(idx (Q, 4) point indices, cr (Q,) template cross-ratio)``, rows first.
        """
        rows_idx, cols_idx = self.line_index_arrays()
        quads, crs = [], []
        for lines, t in ((rows_idx, self.x_values), (cols_idx, self.y_values)):
            m = lines.shape[1]
            if m < 4:
                continue
            k = np.arange(m - 3)
            win = k[:, None] + np.arange(4)  # (m-3, 4)
            quads.append(lines[:, win].reshape(-1, 4))
            crs.append(np.tile(cross_ratio_1d(t[win]), lines.shape[0]))
        if not quads:
            return np.zeros((0, 4), int), np.zeros(0)
        return np.concatenate(quads), np.concatenate(crs)

    # ------------------------------------------------------------------ I/O
    def to_dict(self) -> dict:
        d = {"rows": self.rows, "cols": self.cols, "spacing": self.spacing, "unit": self.unit}
        if self.x is not None:
            d["x"] = [float(v) for v in self.x]
            d["y"] = [float(v) for v in self.y]
        return d

    @classmethod
    def from_dict(cls, d) -> "Board":
        if not isinstance(d, dict):
            raise InputError(f"`board` must be an object with rows, cols, spacing, unit; got {type(d).__name__}")
        missing = [k for k in ("rows", "cols") if k not in d]
        if missing:
            raise InputError(f"`board` is missing {', '.join(missing)}")
        unknown = set(d) - {"rows", "cols", "spacing", "unit", "x", "y"}
        if unknown:
            raise InputError(f"`board` has unknown keys: {', '.join(sorted(unknown))}")
        try:
            return cls(rows=d["rows"], cols=d["cols"], spacing=d.get("spacing", 1.0),
                       unit=d.get("unit", "square"), x=d.get("x"), y=d.get("y"))
        except (TypeError, ValueError) as e:
            if isinstance(e, InputError):
                raise
            raise InputError(f"`board` is malformed: {e}") from None

    def __eq__(self, other):
        if not isinstance(other, Board):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash((self.rows, self.cols, self.spacing, self.unit))

    def __repr__(self):
        kind = f"spacing={self.spacing:g} {self.unit}" if self.x is None else f"rectilinear, {self.unit}"
        return f"Board({self.cols}x{self.rows} corners, {kind})"


# ---------------------------------------------------------------------------------------- ChArUco
def _aruco_dictionary_names() -> list[str]:
    import cv2
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int))


@dataclass(frozen=True, eq=False)
class CharucoBoard:
    """A ChArUco board: a chessboard of ``cols x rows`` *squares* (as OpenCV's CharucoBoard takes
    it) of side ``spacing``, with an ArUco marker of side ``marker`` from ``dictionary`` (e.g.
    ``"DICT_5X5_100"``) in every white square. ``legacy``: the layout of OpenCV < 4.6 (and calib.io)
    for boards with an even number of rows.

    Its corners are the ``(cols-1) x (rows-1)`` inner corners, as a lenscal :class:`Board`
    (:attr:`board`): board point ``r*(cols-1) + c`` at ``(c*spacing, r*spacing, 0)`` is OpenCV's
    ChArUco corner id ``r*(cols-1) + c`` (OpenCV's origin is the board's outer corner, one square up
    and to the left: its corner ``k`` is at ``((c+1)*spacing, (r+1)*spacing)``)."""

    cols: int
    rows: int
    spacing: float = 1.0
    marker: float = 0.75
    dictionary: str = "DICT_5X5_100"
    unit: str = "square"
    legacy: bool = False

    def __post_init__(self):
        for name in ("cols", "rows"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 3:
                raise InputError(f"ChArUco board `{name}` (squares) must be an integer >= 3, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("spacing", "marker"):
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not np.isfinite(v) or v <= 0:
                raise InputError(f"ChArUco board `{name}` must be a positive number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.marker >= self.spacing:
            raise InputError(f"ChArUco marker size ({self.marker:g}) must be smaller than the square size "
                             f"(spacing {self.spacing:g})")
        names = _aruco_dictionary_names()
        if not isinstance(self.dictionary, str) or self.dictionary.upper() not in names:
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r}; expected one of "
                             f"{', '.join(names)}")
        object.__setattr__(self, "dictionary", self.dictionary.upper())
        n_markers = (self.cols * self.rows) // 2
        have = self.cv_dictionary().bytesList.shape[0]
        if have < n_markers:
            raise InputError(f"a {self.cols}x{self.rows} ChArUco board needs {n_markers} markers; "
                             f"{self.dictionary} has {have}")
        if not isinstance(self.unit, str) or not self.unit:
            raise InputError(f"board `unit` must be a non-empty string, got {self.unit!r}")
        object.__setattr__(self, "legacy", bool(self.legacy))

    @property
    def board(self) -> Board:
        """The inner corners as a lenscal board: ``(rows-1) x (cols-1)`` corners."""
        return Board(rows=self.rows - 1, cols=self.cols - 1, spacing=self.spacing, unit=self.unit)

    def cv_dictionary(self):
        import cv2
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        """OpenCV's ``cv2.aruco.CharucoBoard`` of this board."""
        import cv2
        b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.spacing, self.marker, self.cv_dictionary())
        if self.legacy:
            b.setLegacyPattern(True)
        return b

    def markers(self) -> tuple[np.ndarray, np.ndarray]:
        """``(ids (M,), corners (M, 4, 2))``: each marker's id and its four corners (OpenCV's order,
        clockwise from its top-left) in lenscal's board frame, in squares (corner (c, r) of the
        board is at (c, r))."""
        b = self.cv_board()
        ids = np.asarray(b.getIds(), int).ravel()
        pts = np.asarray(b.getObjPoints(), float)[..., :2] / self.spacing - 1.0
        return ids, pts

    def black_towards_plus(self) -> np.ndarray:
        """(rows-1, cols-1) bool: the square on the (+x, +y) side of each inner corner is black
        (without a marker); the squares of a corner alternate around it."""
        _, pts = self.markers()
        white = np.zeros((self.rows, self.cols), bool)
        centre = pts.mean(axis=1) + 1.0  # squares in OpenCV's indices
        white[np.floor(centre[:, 1]).astype(int), np.floor(centre[:, 0]).astype(int)] = True
        return ~white[1:, 1:]

    def texture(self, px_per_square: int = 64, margin_squares: float = 1.0) -> np.ndarray:
        """The board image (uint8, white margin of ``margin_squares`` squares) from OpenCV's
        ``generateImage``: square ``(i, j)`` (OpenCV's indices) covers pixels
        ``[m + i*P, m + (i+1)*P)``, ``m = round(margin_squares * P)``."""
        P = int(px_per_square)
        m = int(round(margin_squares * P))
        return self.cv_board().generateImage((self.cols * P + 2 * m, self.rows * P + 2 * m), marginSize=m,
                                             borderBits=1)

    def to_dict(self) -> dict:
        return {"type": "charuco", "cols": self.cols, "rows": self.rows, "spacing": self.spacing,
                "marker": self.marker, "dictionary": self.dictionary, "unit": self.unit, "legacy": self.legacy}

    def __repr__(self):
        return (f"CharucoBoard({self.cols}x{self.rows} squares, spacing={self.spacing:g}, marker={self.marker:g} "
                f"{self.unit}, {self.dictionary}{', legacy' if self.legacy else ''})")
