"""The result of a calibration (format ``lenscal.model/1``) and its file I/O.

A :class:`Calibration` holds the distortion model (pixels <-> ideal pixels), the pinhole matrix
``K`` of the ideal image when known, the training poses, the method with its options, and the
fit's diagnostics. ``from_dict(to_dict(c))`` round-trips exactly (floats are written with repr).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._checks import check_image_size
from ._io import dumps, jsonable, read_json, write_atomic
from .board import Board
from .errors import InputError
from .models import DistortionModel, model_from_dict

__all__ = ["Calibration", "save_model", "load_model", "FORMAT_MODEL"]

FORMAT_MODEL = "lenscal.model/1"


@dataclass(frozen=True, eq=False)
class Calibration:
    """Distortion + pinhole calibration of one camera.

    ``distortion`` maps distorted <-> ideal pixels; ``camera_matrix`` (3x3, ideal pixels) or None;
    ``poses`` maps training-view names to ``{"rvec": [...], "tvec": [...]}`` (board unit);
    ``diagnostics`` is plain JSON data (costs, iterations, conditioning, per-view RMS ...).
    """

    distortion: DistortionModel
    image_size: tuple[int, int]
    camera_matrix: np.ndarray | None = None
    board: Board | None = None
    method: str = ""
    options: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    poses: dict = field(default_factory=dict)

    def undistort(self, q_distorted, jacobians=False):
        """Distorted pixels (N, 2) -> ideal pixels (N, 2); NaN where the inverse did not converge."""
        return self.distortion.undistort(q_distorted, jacobians)

    def distort(self, q_ideal, jacobians=False):
        """Ideal pixels (N, 2) -> distorted pixels (N, 2); NaN where the inverse did not converge."""
        return self.distortion.distort(q_ideal, jacobians)

    @property
    def K(self):
        return self.camera_matrix

    def to_dict(self) -> dict:
        d = {"format": FORMAT_MODEL, "image_size": [int(self.image_size[0]), int(self.image_size[1])],
             "method": self.method, "options": jsonable(self.options),
             "distortion": self.distortion.to_dict(),
             "camera_matrix": None if self.camera_matrix is None else np.asarray(self.camera_matrix).tolist(),
             "board": None if self.board is None else self.board.to_dict(),
             "poses": jsonable(self.poses), "diagnostics": jsonable(self.diagnostics)}
        return d

    @classmethod
    def from_dict(cls, d, *, source="model") -> "Calibration":
        if not isinstance(d, dict):
            raise InputError(f"{source}: expected a JSON object with format {FORMAT_MODEL!r}")
        if d.get("format") != FORMAT_MODEL:
            raise InputError(f"{source}: `format` is {d.get('format')!r}, expected {FORMAT_MODEL!r}")
        for key in ("image_size", "distortion"):
            if key not in d:
                raise InputError(f"{source}: missing `{key}`")
        try:
            w, h = check_image_size(d["image_size"])
        except InputError as e:
            raise InputError(f"{source}: {e}") from None
        K = d.get("camera_matrix")
        if K is not None:
            try:
                K = np.array(K).reshape(3, 3)
            except (TypeError, ValueError):
                raise InputError(f"{source}: `camera_matrix` must be 3x3 numbers") from None
            if K.dtype.kind not in "iuf" or not np.all(np.isfinite(K)):
                raise InputError(f"{source}: `camera_matrix` must be 3x3 finite numbers")
            K = K.astype(float)
        method = d.get("method", "")
        if not isinstance(method, str):
            raise InputError(f"{source}: `method` must be a string, got {method!r}")
        objects = {}
        for key in ("options", "diagnostics", "poses"):
            v = d.get(key)
            if v is not None and not isinstance(v, dict):
                raise InputError(f"{source}: `{key}` must be an object, got {type(v).__name__}")
            objects[key] = dict(v or {})
        board = Board.from_dict(d["board"]) if d.get("board") is not None else None
        return cls(distortion=model_from_dict(d["distortion"]), image_size=(w, h), camera_matrix=K,
                   board=board, method=method, **objects)

    def __repr__(self):
        K = "" if self.camera_matrix is None else (
            f", fx={self.camera_matrix[0, 0]:.2f} fy={self.camera_matrix[1, 1]:.2f} "
            f"cx={self.camera_matrix[0, 2]:.2f} cy={self.camera_matrix[1, 2]:.2f}")
        return f"Calibration(method={self.method!r}, {self.distortion!r}{K})"


def save_model(calib: Calibration, path) -> None:
    """Write ``calib`` as ``lenscal.model/1`` JSON, atomically."""
    write_atomic(path, dumps(calib.to_dict()))


def load_model(path) -> Calibration:
    """Read a ``lenscal.model/1`` file."""
    return Calibration.from_dict(read_json(path, "model file"), source=f"model file '{path}'")
