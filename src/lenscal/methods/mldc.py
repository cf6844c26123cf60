"""``mldc``: the paper's method exactly (eq. 12 point correction, eq. 15 closed form, eq. 16 LM,
then Zhang). Eq. 12 is ill-posed (see ``docs/mldc.md``), so this leaves residual distortion even
on noise-free data; it is kept to reproduce the paper.
"""
from __future__ import annotations

import time

import numpy as np

from ..calibration import Calibration
from ..observations import Observations
from ..errors import InputError, InsufficientDataError
from .common import finish, model_config, model_template, pinhole_start
from .fit import fit_closed_form, fit_pairs
from .validate import method_entry

__all__ = ["mldc", "MIN_LINE_CORNERS", "constrained_corners"]

MIN_LINE_CORNERS = 3  # a line through fewer detected corners holds no collinearity constraint


def constrained_corners(corners, board) -> np.ndarray:
    """Mask (N,) of the detected corners that eq. 12 constrains in both directions: on a board
    row and a board column of ``MIN_LINE_CORNERS``+ detected corners each. The others (a
    partial view's stragglers) keep no corrected position worth fitting and are skipped."""
    valid = np.isfinite(np.asarray(corners, float)).all(1).reshape(board.rows, board.cols)
    ok = valid & (valid.sum(1, keepdims=True) >= MIN_LINE_CORNERS) & (valid.sum(0, keepdims=True) >= MIN_LINE_CORNERS)
    return ok.ravel()


@method_entry
def mldc(obs: Observations, *, model="polynomial", radial=2, tangential=True, prism=False, fix_centre=False,
         scale="auto", max_iter=200, correction_max_iter=100, correction_max_move="auto") -> Calibration:
    """The paper's MLDC exactly: eq. 12 per view, eq. 15 (centre at the image centre), eq. 16 LM
    over coefficients and centre on all views' pairs, then Zhang on the undistorted corners.
    ``correction_max_move`` is eq. 12's stopping rule for corners that wander along its flat
    valley (see :func:`lenscal.methods.correction.correct_points`; ours: the paper only asks for the zero
    nearest to the detected corners; None = run the LM to its end). Partial views: eq. 12 runs on
    the lines and cross-ratios the detected corners form; corners not on a row and a column of 3+
    detected corners are left out of eq. 15-16, counted in ``diagnostics["skipped_corners"]`` and
    a warning."""
    from .correction import correct_points
    t0 = time.perf_counter()
    options = dict(model=model, radial=radial, tangential=tangential, prism=prism, fix_centre=fix_centre,
                   scale=scale, max_iter=max_iter, correction_max_iter=correction_max_iter,
                   correction_max_move=correction_max_move)
    if model != "polynomial":
        raise InputError(f"mldc fits the paper's polynomial model; got model={model!r}")
    template = model_template(obs, *model_config("polynomial", dict(radial=radial, tangential=tangential, prism=prism)),
                              scale)
    q_d, q_p, steps, skipped = [], [], {}, {}
    for v in obs.views:
        c = correct_points(v.corners, obs.board, max_iter=correction_max_iter, max_move=correction_max_move)
        reached = constrained_corners(v.corners, obs.board)
        q_d.append(v.corners)
        q_p.append(np.where(reached[:, None], c.q_corrected, np.nan))
        steps[v.name] = {"success": c.success, "status": c.status, "iterations": c.iterations,
                         "cost": c.cost, "seconds": c.seconds, "moved_rms_px": c.moved_rms,
                         "corners_used": int(reached.sum())}
        n_skip = int(np.isfinite(v.corners).all(1).sum() - reached.sum())
        if n_skip:
            skipped[v.name] = n_skip
    q_d = np.concatenate(q_d)
    q_p = np.concatenate(q_p)
    m0 = fit_closed_form(q_d, q_p, template)
    m, res = fit_pairs(q_d, q_p, m0, fix_centre=fix_centre, image_size=obs.image_size, max_iter=max_iter)
    diag = {"correction": steps, "initial": m0.params(),
            "distortion_fit": {"success": res.success, "status": res.status, "message": res.message,
                               "iterations": res.nit, "cost": res.cost,
                               "rms_px": float(np.sqrt(2 * res.cost / max(np.isfinite(q_p).all(1).sum(), 1)))},
            "warnings": ["mldc follows the paper exactly: eq. 12 has many more exact solutions than the "
                         "board's homographies, so each view keeps its own projective warp and pixels of "
                         "residual distortion remain; use hmldc for accuracy"]}
    if skipped:
        diag["skipped_corners"] = skipped
        diag["warnings"].append(
            f"mldc skipped {sum(skipped.values())} detected corners in {len(skipped)} of {len(steps)} views "
            f"(most in {max(skipped, key=skipped.get)}): eq. 12 constrains only corners on a row and a column "
            f"of {MIN_LINE_CORNERS}+ detected corners each")
    if np.isfinite(q_p).all(1).sum() < 6:
        raise InsufficientDataError("mldc: too few corners lie on rows and columns of "
                                    f"{MIN_LINE_CORNERS}+ detected corners for eq. 12; use hmldc")
    stopped = [n for n, s in steps.items() if s["status"] == "max_move"]
    if stopped:
        diag["warnings"].append(f"eq. 12 stopped by its corner-motion rule in {len(stopped)} of {len(steps)} views "
                                f"({', '.join(stopped)}): their corners were wandering along eq. 12's flat valley")
    pin = pinhole_start(obs, m, ml_iterations=50)
    diag["pinhole_rms_px"] = pin.rms
    return finish(obs, m, pin.K, pin.rvecs, pin.tvecs, "mldc", options, diag, t0)
