"""The paper's simulation (section 5.2), seeded.

Camera: alpha = beta = 750 px, 640x480, principal point (320, 240), no skew. Board: 28 x 40
corners, 7.5 mm. 20 views (15 train, 5 test) at tilts spread up to 70 deg, each board wholly in the
image. Ideal pixels are distorted by the paper's polynomial model (closed form distorted ->
undistorted, so the simulator inverts it). Noise: Gaussian, sigma at a fronto-parallel board,
growing linearly to 2 sigma at 70 deg; test views are noise-free, as in the paper.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .._io import dumps, read_json, write_atomic
from ..board import Board
from ..errors import InputError
from ..estimation.pinhole import project
from ..models import DistortionModel, make_model, model_from_dict
from ..observations import Observations, View, save_observations

__all__ = ["LEVELS", "PAPER_LEVELS", "WIDE_LEVELS", "SimulatedCamera", "Simulation", "simulate", "save_simulation",
           "load_truth", "truth_model", "level_focal", "FORMAT_TRUTH"]

FORMAT_TRUTH = "lenscal.truth/1"
SCALE = 750.0
LEVELS = {
    # the paper's lenses (section 5.2): polynomial coefficients on the normalisation scale 750 px
    # (dimensionless), centre in pixels, focal 750 px
    "hard": {"model": "polynomial", "config": {"radial": 2, "tangential": True},
             "coeffs": {"k1": -0.3, "k2": -0.045, "p1": -0.005, "p2": -0.00025}, "centre": (305.0, 257.0)},
    "soft": {"model": "polynomial", "config": {"radial": 2, "tangential": True},
             "coeffs": {"k1": -0.2, "k2": 0.0, "p1": 0.0, "p2": 0.0}, "centre": (317.0, 244.0)},
    "none": {"model": "polynomial", "config": {"radial": 2, "tangential": True},
             "coeffs": {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}, "centre": (320.0, 240.0)},
    # strongly distorted lenses of ours, each in a family of its own, on the same 640x480 sensor:
    # a Kannala-Brandt fisheye (cv2.fisheye's model) of ~136 degrees over the diagonal
    "fisheye": {"model": "kannala_brandt", "config": {}, "focal": 330.0, "centre": (323.0, 236.0),
                "coeffs": {"k1": 0.02, "k2": -0.004, "k3": 0.001, "k4": -0.0002}},
    # an OpenCV rational lens (k1..k6, p1 p2) of ~133 degrees, its corners compressed to 0.41
    "rational": {"model": "opencv", "config": {"n": 8}, "focal": 430.0, "centre": (321.0, 238.0),
                 "coeffs": {"k1": 0.1, "k2": 0.007, "p1": 0.0005, "p2": -0.0003, "k3": 0.003, "k4": 0.46,
                            "k5": 0.045, "k6": 0.007}},
    # a division lens (Fitzgibbon's x_u = x_d / (1 + lambda r_d^2)) of ~114 degrees
    "division": {"model": "rational", "config": {"num": 0, "den": 1, "tangential": False, "prism": False},
                 "focal": 400.0, "centre": (318.0, 243.0), "coeffs": {"b1": -0.35}},
}
PAPER_LEVELS = ("hard", "soft", "none")
WIDE_LEVELS = ("fisheye", "rational", "division")


def truth_model(level: str) -> DistortionModel:
    """The true distortion of ``level``: the paper's "hard", "soft" or "none" (polynomial, scale
    750 px) or one of ours, "fisheye", "rational", "division" (see :data:`LEVELS`; scale = the
    lens's focal length)."""
    if level not in LEVELS:
        raise InputError(f"unknown distortion level {level!r}; expected one of {', '.join(LEVELS)}")
    L = LEVELS[level]
    probe = make_model(L["model"], centre=L["centre"], scale=L.get("focal", SCALE), **L["config"])
    return probe.with_coeffs([L["coeffs"][k] for k in probe.param_names])


def level_focal(level: str) -> float:
    """The focal length (px) of the simulated camera of ``level``."""
    if level not in LEVELS:
        raise InputError(f"unknown distortion level {level!r}; expected one of {', '.join(LEVELS)}")
    return float(LEVELS[level].get("focal", SCALE))


@dataclass(frozen=True)
class SimulatedCamera:
    K: np.ndarray
    distortion: DistortionModel
    image_size: tuple[int, int]


@dataclass(frozen=True)
class Simulation:
    """``train``/``test`` observations, the true camera, and per-view truth (poses, tilt, sigma)."""

    train: Observations
    test: Observations
    camera: SimulatedCamera
    views: list[dict]
    level: str
    sigma: float
    seed: int | None

    def truth_dict(self) -> dict:
        return {"format": FORMAT_TRUTH, "image_size": list(self.camera.image_size),
                "camera_matrix": self.camera.K.tolist(), "distortion": self.camera.distortion.to_dict(),
                "board": self.train.board.to_dict(), "level": self.level, "sigma": self.sigma,
                "seed": self.seed, "views": self.views}


def _rot(axis, angle):
    return cv2.Rodrigues(np.asarray(axis, float).reshape(3, 1) * angle)[0]


def _random_pose(rng, board, K, size, tilt, margin, dist):
    """A pose with the given tilt whose distorted image lies inside the image with ``margin`` px."""
    w, h = size
    obj = board.object_points()
    centre_b = obj.mean(axis=0)
    extent = np.ptp(obj[:, :2], axis=0)
    # the image of the board's outline bounds the image of the board (the lens map is one-to-one
    # where it is invertible): test the outline first, distort every corner only for a good pose
    idx = np.arange(board.size).reshape(board.rows, board.cols)
    outline = np.unique(np.concatenate([idx[0], idx[-1], idx[:, 0], idx[:, -1]]))

    def inside(q):
        return (np.all(np.isfinite(q)) and q[:, 0].min() >= margin and q[:, 1].min() >= margin
                and q[:, 0].max() <= w - 1 - margin and q[:, 1].max() <= h - 1 - margin)

    for _ in range(400):
        phi = rng.uniform(0, 2 * np.pi)
        axis = np.array([np.cos(phi), np.sin(phi), 0.0])
        R = _rot([0, 0, 1], rng.uniform(-0.35, 0.35)) @ _rot(axis, tilt)
        # distance so that the board spans a good part of the image
        fill = rng.uniform(0.55, 0.95)
        Z = K[0, 0] * max(extent[0] / w, extent[1] / h) / fill
        Z *= 0.5 + 0.5 * np.sqrt(np.cos(tilt))  # foreshortened boards may come closer
        aim = np.array([rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h])
        ray = np.linalg.solve(K, np.array([aim[0], aim[1], 1.0]))
        t = ray / ray[2] * Z - R @ centre_b
        pc = obj @ R.T + t
        if np.any(pc[:, 2] <= 1e-6):
            continue
        rvec = cv2.Rodrigues(R)[0].ravel()
        if not inside(dist.distort(project(obj[outline], K, rvec, t))):
            continue
        q = dist.distort(project(obj, K, rvec, t))
        if inside(q):
            return rvec, t, q
    raise InputError("could not place the board inside the image; the board is too large for this camera")


def simulate(level: str = "hard", sigma: float = 0.1, *, rng=0, n_train: int = 15, n_test: int = 5,
             board: Board | None = None, max_tilt_deg: float = 70.0, image_size=(640, 480),
             focal: float | None = None, distortion: DistortionModel | None = None, margin: float = 2.0,
             test_sigma: float = 0.0) -> Simulation:
    """Simulate the paper's experiment (or one of our wide lenses); returns train/test observations
    and the truth.

    Parameters
    ----------
    level : str
        The lens: "hard", "soft", "none" (the paper's) or "fisheye", "rational", "division" (ours,
        see :data:`LEVELS`).
    sigma : float
        Corner noise (px) of a fronto-parallel training board, growing to 2 sigma at 70 degrees.
    rng : numpy Generator or int
        Poses and noise come from independent streams, so one seed gives the same geometry at
        every noise level.
    n_train, n_test : int
        Views; tilts are spread evenly over [0, max_tilt_deg] across all of them (shuffled).
    focal : float or None
        Focal length px (default: the level's, 750 px for the paper's lenses).
    distortion : DistortionModel or None
        A true lens of your own instead of the level's.

    Every board lies wholly inside the distorted image (``margin`` px).
    """
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"`sigma` must be a non-negative number, got {sigma!r}")
    if n_train < 1 or n_test < 0:
        raise InputError("`n_train` must be >= 1 and `n_test` >= 0")
    seed = int(rng) if isinstance(rng, (int, np.integer)) else None
    # independent streams: the same seed gives the same poses whatever the noise level
    rng, noise_rng = np.random.default_rng(rng).spawn(2)
    board = board or Board(rows=28, cols=40, spacing=7.5, unit="mm")
    w, h = image_size
    focal = level_focal(level) if focal is None else float(focal)
    K = np.array([[focal, 0, (w) / 2.0], [0, focal, (h) / 2.0], [0, 0, 1.0]])
    dist = distortion if distortion is not None else truth_model(level)
    n = n_train + n_test
    tilts = np.deg2rad(np.linspace(0, max_tilt_deg, n))
    rng.shuffle(tilts)
    views_truth, train_views, test_views = [], [], []
    for j in range(n):
        rvec, tvec, q = _random_pose(rng, board, K, image_size, tilts[j], margin, dist)
        is_train = j < n_train
        s = (sigma if is_train else test_sigma) * (1 + np.rad2deg(tilts[j]) / 70.0)
        noise = noise_rng.normal(0, 1, q.shape)
        q_noisy = q + noise * s if s > 0 else q.copy()
        name = f"view{j:02d}"
        (train_views if is_train else test_views).append(View(name, q_noisy))
        views_truth.append({"name": name, "split": "train" if is_train else "test",
                            "rvec": rvec.tolist(), "tvec": tvec.tolist(),
                            "tilt_deg": float(np.rad2deg(tilts[j])), "sigma": float(s)})
    camera = SimulatedCamera(K, dist, (w, h))
    train = Observations((w, h), board, train_views)
    test = Observations((w, h), board, test_views) if test_views else None
    return Simulation(train, test, camera, views_truth, level, float(sigma), seed)


def save_simulation(sim: Simulation, folder) -> dict:
    """Write ``train.json``, ``test.json`` and ``truth.json`` into ``folder``; returns their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"train": folder / "train.json", "test": folder / "test.json", "truth": folder / "truth.json"}
    save_observations(sim.train, paths["train"])
    if sim.test is not None:
        save_observations(sim.test, paths["test"])
    write_atomic(paths["truth"], dumps(sim.truth_dict()))
    return paths


def load_truth(path) -> dict:
    """Read a ``lenscal.truth/1`` file: returns a dict with ``K`` (3x3), ``distortion`` (model),
    ``image_size``, ``board`` and the per-view truth ``views``."""
    d = read_json(path, "truth file")
    if not isinstance(d, dict) or d.get("format") != FORMAT_TRUTH:
        raise InputError(f"truth file '{path}': `format` is not {FORMAT_TRUTH!r}")
    try:
        out = dict(d)
        out["K"] = np.array(d["camera_matrix"], float).reshape(3, 3)
        out["distortion"] = model_from_dict(d["distortion"])
        out["board"] = Board.from_dict(d["board"])
        out["image_size"] = tuple(int(v) for v in d["image_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"truth file '{path}' is malformed: {e}") from None
    return out
