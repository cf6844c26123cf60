"""Input checks shared by the metrics: a calibration and observations that fit each other, and the
ground truth of a simulation in one normalised form (:func:`as_truth`)."""
from __future__ import annotations

import os

import numpy as np

from ..board import Board
from ..calibration import Calibration
from ..errors import InputError
from ..models import DistortionModel, model_from_dict
from ..observations import Observations

__all__ = ["as_truth", "check_truth", "check_compatible", "check_calibration", "need_K", "size_label"]


def size_label(s):
    return f"{int(s[0])}x{int(s[1])} px"


def check_calibration(calib) -> Calibration:
    if not isinstance(calib, Calibration):
        raise InputError(f"`calib` must be a lenscal.Calibration, got {type(calib).__name__}")
    return calib


def check_compatible(calib: Calibration, obs: Observations, name: str = "obs") -> None:
    """InputError unless ``obs`` (argument ``name``) is a lenscal.Observations of the model's board
    and image size."""
    check_calibration(calib)
    if not isinstance(obs, Observations):
        raise InputError(f"`{name}` must be lenscal.Observations, got {type(obs).__name__}")
    if tuple(obs.image_size) != tuple(calib.image_size):
        raise InputError(f"`{name}` images are {size_label(obs.image_size)} but the model was calibrated on "
                         f"{size_label(calib.image_size)} images")
    if calib.board is not None and obs.board != calib.board:
        raise InputError(f"`{name}` board {obs.board!r} differs from the model's board {calib.board!r}")


def need_K(calib, metric):
    K = calib.camera_matrix
    if K is None:
        raise InputError(f"{metric} needs the model's camera matrix K; this calibration "
                         f"({calib.method or 'unknown method'}) has none")
    K = np.asarray(K, float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{metric}: the model's camera matrix is not a valid 3x3 K")
    return K


def as_truth(truth) -> dict:
    """Normalise a ground truth to a dict ``K`` (3x3), ``distortion`` (model), ``image_size``,
    ``board``, ``poses`` {view name: (rvec, tvec)}.

    Accepts a :class:`~lenscal.evaluation.synthetic.Simulation`, the path of a ``lenscal.truth/1`` file, the
    dict :func:`~lenscal.evaluation.synthetic.load_truth` returns, or the raw file dict
    (``Simulation.truth_dict()``). Anything else -> InputError.
    """
    if isinstance(truth, dict) and truth.get("_lenscal_truth"):
        return truth
    if hasattr(truth, "camera") and hasattr(truth, "views") and hasattr(truth, "train"):  # Simulation
        d = {"K": np.asarray(truth.camera.K, float), "distortion": truth.camera.distortion,
             "image_size": tuple(truth.camera.image_size), "board": truth.train.board, "views": truth.views}
    elif isinstance(truth, (str, os.PathLike)):
        from .synthetic import load_truth
        d = load_truth(truth)
    elif isinstance(truth, dict):
        d = dict(truth)
        try:
            if "K" not in d and "camera_matrix" in d:
                d["K"] = np.array(d["camera_matrix"], float).reshape(3, 3)
            if isinstance(d.get("distortion"), dict):
                d["distortion"] = model_from_dict(d["distortion"])
            if isinstance(d.get("board"), dict):
                d["board"] = Board.from_dict(d["board"])
        except (TypeError, ValueError) as e:  # InputError is a ValueError
            raise InputError(f"truth is malformed: {e}") from None
    else:
        raise InputError("`truth` must be a Simulation, a lenscal.truth/1 file path or its dict, "
                         f"got {type(truth).__name__}")
    for key in ("K", "distortion", "image_size", "board"):
        if d.get(key) is None:
            raise InputError(f"truth is missing `{key}`")
    if not isinstance(d["distortion"], DistortionModel):
        raise InputError("truth `distortion` must be a distortion model")
    if not isinstance(d["board"], Board):
        raise InputError("truth `board` must be a board")
    K = np.asarray(d["K"], float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError("truth `camera_matrix` must be a finite 3x3 matrix")
    try:
        size = tuple(int(v) for v in d["image_size"])
    except (TypeError, ValueError):
        raise InputError("truth `image_size` must be [width, height]") from None
    poses = {}
    for k, v in enumerate(d.get("views") or []):
        try:
            poses[str(v["name"])] = (np.asarray(v["rvec"], float).reshape(3), np.asarray(v["tvec"], float).reshape(3))
        except (KeyError, TypeError, ValueError):
            raise InputError(f"truth view {k} must have `name`, `rvec` (3) and `tvec` (3)") from None
    return {"_lenscal_truth": True, "K": K, "distortion": d["distortion"], "image_size": size,
            "board": d["board"], "poses": poses}


def check_truth(t, obs, name="obs", need_poses=True):
    if tuple(t["image_size"]) != tuple(obs.image_size):
        raise InputError(f"the truth is for {size_label(t['image_size'])} images but `{name}` images are "
                         f"{size_label(obs.image_size)}")
    if t["board"] != obs.board:
        raise InputError(f"the truth's board {t['board']!r} differs from the board of `{name}` {obs.board!r}")
    if need_poses:
        missing = [n for n in obs.names if n not in t["poses"]]
        if missing:
            raise InputError(f"view {missing[0]!r} of `{name}` is not in the truth "
                             f"({len(missing)} of {len(obs.names)} views missing)")
