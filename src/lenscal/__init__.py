"""lenscal: metric calibration of camera lens distortion, isolated from the pinhole model.

Ricolfe-Viala & Sanchez-Salmeron, "Robust metric calibration of non-linear camera lens
distortion", Pattern Recognition 43 (2010). Pixels are float64 (N, 2), (0, 0) = centre of the
top-left pixel; image size is (width, height).
"""
from .board import Board, CharucoBoard
from .calibration import Calibration, load_model, save_model
from .models import MODELS, DistortionModel, OpenCVModel, PolynomialModel, make_model, model_from_dict
from .errors import EstimationError, InputError, InsufficientDataError, LenscalError
from .methods import METHODS, calibrate
from .observations import Observations, View, load_observations, save_observations
from .evaluation.synthetic import simulate

__version__ = "0.1.0"

__all__ = ["Board", "CharucoBoard", "Calibration", "load_model", "save_model", "MODELS", "DistortionModel", "OpenCVModel",
           "PolynomialModel", "make_model", "model_from_dict", "EstimationError", "InputError", "InsufficientDataError",
           "LenscalError", "METHODS", "calibrate", "Observations", "View", "load_observations",
           "save_observations", "simulate", "__version__"]
