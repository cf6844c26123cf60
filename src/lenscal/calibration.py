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
from .uncertainty import GRID, field_std, image_grid, theta_covariance

__all__ = ["Calibration", "save_model", "load_model", "FORMAT_MODEL"]

FORMAT_MODEL = "lenscal.model/1"


@dataclass(frozen=True, eq=False)
class Calibration:
    """Distortion + pinhole calibration of one camera (the ``lenscal.model/1`` format).

    Attributes
    ----------
    distortion : DistortionModel
        Maps distorted <-> ideal pixels (:meth:`undistort`, :meth:`distort`).
    image_size : tuple of int
        ``(width, height)`` in pixels.
    camera_matrix : ndarray (3, 3) or None
        ``K`` of the ideal image, pixels (zero skew); None when the method gives none.
    board : Board or None
        The board the calibration was made with.
    method, options : str, dict
        The method's name and its options.
    diagnostics : dict
        Plain JSON data: costs, iterations, residuals per view, uncertainty, warnings.
    poses : dict
        Training-view name -> ``{"rvec": [3], "tvec": [3]}``, board -> camera (board unit).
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
        """Distorted pixels -> ideal (pinhole) pixels.

        Parameters
        ----------
        q_distorted : array_like (N, 2)
            Pixels of the image as taken, (0, 0) = centre of the top-left pixel.
        jacobians : bool
            Also return ``d q_ideal / d q`` (N, 2, 2) and ``d q_ideal / d theta`` (N, 2, P + 2).

        Returns
        -------
        ndarray (N, 2)
            Ideal pixels; NaN where the model's iterative direction did not converge.
        """
        return self.distortion.undistort(q_distorted, jacobians)

    def distort(self, q_ideal, jacobians=False):
        """Ideal (pinhole) pixels -> distorted pixels, the inverse of :meth:`undistort`.

        Parameters
        ----------
        q_ideal : array_like (N, 2)
            Ideal pixels.
        jacobians : bool
            Also return the Jacobians, as :meth:`undistort`.

        Returns
        -------
        ndarray (N, 2)
            Distorted pixels; NaN where the model's iterative direction did not converge.
        """
        return self.distortion.distort(q_ideal, jacobians)

    def theta_covariance(self) -> np.ndarray:
        """Covariance (P + 2, P + 2) of ``distortion.theta`` from the final fit, the other
        parameters (K and poses, or the homographies) marginalised, the noise from the residuals:
        ``diagnostics["distortion_fit"]["uncertainty_view_noise"]`` (hmldc's full refinement of the
        inliers: each view's own noise level, the robust loss's weights) or else ``["uncertainty"]``
        (one pooled noise level). InputError when the diagnostics hold neither (the method gives none)."""
        fit = self.diagnostics.get("distortion_fit")
        fit = fit if isinstance(fit, dict) else {}
        u = fit.get("uncertainty_view_noise", fit.get("uncertainty"))
        if not isinstance(u, dict):
            raise InputError(f"the calibration ({self.method or 'unknown method'}) holds no covariance of its "
                             f"distortion (diagnostics.distortion_fit.uncertainty); hmldc gives one")
        return theta_covariance(self.distortion, u)

    def theta_covariances(self) -> np.ndarray:
        """(K, P + 2, P + 2): :meth:`theta_covariance` and, when the fit gives it, the covariance with
        the views as clusters (``distortion_fit["uncertainty_view_cluster"]``: a view's corner errors
        may be correlated); :meth:`field_std` takes the larger per pixel."""
        out = [self.theta_covariance()]
        u = self.diagnostics.get("distortion_fit", {}).get("uncertainty_view_cluster")
        if isinstance(u, dict):
            out.append(theta_covariance(self.distortion, u))
        return np.stack(out)

    def field_std(self, q, *, gauge=None, captured=False):
        """Standard deviation (N,) px of the ideal position of each distorted pixel ``q`` (N, 2),
        up to the best homography over ``gauge`` (distorted px (M, 2); default the 33 x 25 grid of
        the whole image, as the field error's): ``sqrt(trace)`` of its 2x2 covariance, the larger
        of :meth:`theta_covariances`', so that the RMS over the grid predicts the field error's RMS
        (:mod:`lenscal.uncertainty`). It covers the noise, not the model error (on real data a lower
        bound: split halves of the views differ by up to 2x the prediction inside the boards' hull).
        NaN where the model cannot undistort; InputError when the fit holds no covariance (methods
        other than hmldc). ``captured``: of where each pixel's ray lands in the captured image instead
        (px of the image)."""
        q = np.asarray(q, float)
        if q.ndim != 2 or q.shape[1] != 2:
            raise InputError(f"`q` must be (N, 2) pixels, got shape {q.shape}")
        g = image_grid(self.image_size, *GRID) if gauge is None else gauge
        return field_std(self.distortion, self.theta_covariances(), q, gauge=g, captured=captured)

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
    """Write ``calib`` to ``path`` as ``lenscal.model/1`` JSON, atomically (a failure leaves any
    existing file untouched). ``load_model(path)`` gives it back exactly."""
    write_atomic(path, dumps(calib.to_dict()))


def load_model(path) -> Calibration:
    """Read a ``lenscal.model/1`` file.

    Raises
    ------
    InputError
        Missing, unreadable or malformed file (the message names the file and the field).
    """
    return Calibration.from_dict(read_json(path, "model file"), source=f"model file '{path}'")
