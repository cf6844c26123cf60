"""The selection's extrapolation test on wide lenses (lenscal.methods.extrapolation)."""
import warnings

import numpy as np
import pytest

import lenscal
from lenscal.evaluation.field import field_error
from lenscal.evaluation.synthetic import simulate
from lenscal.methods.common import refine
from lenscal.methods.extrapolation import INNER_QUANTILE, MIN_INNER_CORNERS, outer_energies, split_inner_outer


@pytest.fixture(scope="module")
def division():
    return simulate("division", 0.1, rng=1)


def test_split_keeps_the_inner_radii(division):
    obs = division.train
    inner, outer, keep = split_inner_outer(obs)
    w, h = obs.image_size
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    r_all = np.concatenate([np.hypot(*(v.corners[np.all(np.isfinite(v.corners), 1)] - c).T) for v in obs.views])
    cut = np.quantile(r_all, INNER_QUANTILE)
    for j, v in zip(keep, inner.views):
        seen = np.all(np.isfinite(v.corners), 1)
        assert seen.sum() >= MIN_INNER_CORNERS
        assert np.all(np.hypot(*(v.corners[seen] - c).T) <= cut + 1e-9)
        full = obs.views[j].corners
        np.testing.assert_array_equal(v.corners[seen], full[seen])
    assert outer.shape == (len(keep), obs.board.size)
    assert 0.15 < outer.sum() / sum(v.count for v in obs.views) < 0.35


def test_the_lens_own_model_extrapolates_better(division):
    """The division lens's own model (rational 0/1) continues its inner fit to the outer corners
    better than the paper's polynomial, which fits the same inner corners well (seed 1: 0.20 vs
    0.29 px)."""
    obs = division.train
    ro = dict(centre_sigma=0.02 * np.hypot(*obs.image_size), max_iter=100)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        own = lenscal.calibrate(obs, model="rational", num=0, den=1, outliers="keep")
        poly = lenscal.calibrate(obs, radial=2, outliers="keep")
    fits = []
    for c in (own, poly):
        names = [v.name for v in obs.views]
        rv = np.array([c.poses[n]["rvec"] for n in names])
        tv = np.array([c.poses[n]["tvec"] for n in names])
        fits.append(refine(obs, c.distortion, c.camera_matrix, rv, tv, **ro))
    (e_own, e_poly), n = outer_energies(obs, fits, ro)
    assert n == split_inner_outer(obs)[1].sum()
    rms_own, rms_poly = np.sqrt(e_own.sum() / n), np.sqrt(e_poly.sum() / n)
    assert rms_own < 0.3  # about the corners' noise (0.1 px growing to 0.2 px with the tilt)
    assert rms_poly > 1.25 * rms_own


def test_default_on_a_division_lens_is_near_its_own_model(division):
    """The default on the division lens (no warnings on the way) within 1.5x of the lens's own
    model over the whole image, and says which extrapolation test it ran when it tied."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calib = lenscal.calibrate(division.train)
        own = lenscal.calibrate(division.train, model="rational", num=0, den=1, tangential=False)
    size = division.train.image_size
    e = field_error(calib.distortion, division.camera.distortion, size)["rms"]
    e_own = field_error(own.distortion, division.camera.distortion, size)["rms"]
    assert e < 1.5 * e_own, (calib.diagnostics["model_selection"]["chosen"], e, e_own)
    rows = calib.diagnostics["model_selection"]["candidates"]
    assert any("extrapolation_rms_px" in r for r in rows)
