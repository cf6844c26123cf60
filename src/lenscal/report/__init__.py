"""One self-contained HTML page that shows a calibration: what data it saw, how well it fits, what
distortion it found, how sure it is, and what its exports lose.

:func:`make_report` returns the page as a string; :func:`write_report` writes it atomically;
``lenscal report`` does the same from files. The page needs nothing but a
browser: every figure is a PNG embedded as a ``data:`` URI, the style sheet is inline, there is
no script and no external resource. Only :mod:`.figures` imports matplotlib, and only
when a report is made (``matplotlib.figure.Figure`` on the Agg canvas; pyplot and the global
backend are never touched).

Sections (ids, in order; ``images`` only when images are given): ``summary``, ``coverage``,
``residuals``, ``distortion``, ``views``, ``metrics``, ``parameters``, ``exports``, ``images``.

Where the numbers come from:

- residuals (distorted px) = observed corner - ``D(K [R|t] p)``, the pose of each view estimated
  from the view itself by :func:`lenscal.evaluation.metrics.test_error` (PnP on the undistorted corners,
  then refined on the distorted reprojection error), so they are the residuals behind e_d. A model
  without K is re-projected through a per-view homography fitted to its undistorted corners.
- metrics: :func:`lenscal.evaluation.metrics.evaluate` on the training and (if given) test observations;
  with a truth also the residual field against the true distortion.
- distortion field: ``U(q) - q`` (ideal minus distorted pixel) over the whole image.
- uncertainty: ``diagnostics["distortion_fit"]["uncertainty"]`` (hmldc) re-expressed on the
  model's own normalisation scale, or ``diagnostics["std"]`` (fccm).
- exports: :func:`lenscal.export.convert_to_opencv` with 5 (OpenCV / ROS plumb_bob) and 8
  (rational) coefficients.

Modules: :mod:`.analysis` (the numbers), :mod:`.figures` (the plots), :mod:`.page` (the HTML).
"""
from .page import SECTIONS, make_report, write_report

__all__ = ["make_report", "write_report", "SECTIONS"]
