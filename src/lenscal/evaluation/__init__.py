"""How good a calibration is: metrics on (held-out) observations (:mod:`.metrics`), the residual
field against a known truth (:mod:`.field`), where the image holds corners (:mod:`.coverage`), cross-validation (:mod:`.crossval`), and the paper's
simulation (:mod:`.synthetic`) with rendered images of it (:mod:`.render`)."""
from .coverage import coverage_advice, image_coverage
from .crossval import cross_validate, held_out_line, held_out_summary, split_views
from .field import field_error, field_errors, image_grid, training_region
from .metrics import (NCE_MODES, cross_ratio_error, evaluate, nce, parameter_errors, straightness_error, test_error,
                      view_geometry)
from .synthetic import simulate
from .truth import as_truth, check_compatible

__all__ = ["image_coverage", "coverage_advice", "cross_validate", "split_views", "field_error", "field_errors", "image_grid", "training_region",
           "NCE_MODES", "cross_ratio_error", "evaluate", "nce", "parameter_errors", "straightness_error",
           "test_error", "view_geometry", "simulate", "as_truth", "check_compatible", "held_out_summary",
           "held_out_line"]
