"""hmldc / mldc end to end on the paper's simulation, against the truth."""
import cv2
import numpy as np
import pytest

from lenscal import Calibration, calibrate
from lenscal.models import OpenCVModel
from lenscal.errors import InputError, InsufficientDataError
from lenscal.evaluation import field_error
from lenscal.methods import hmldc
from lenscal.observations import Observations, View
from lenscal.evaluation.synthetic import simulate

SIZE = (640, 480)


def opencv_field_error(sim, flags=cv2.CALIB_FIX_K3):
    """OpenCV's calibrateCamera (k1 k2 p1 p2) on the same training corners, as a field error."""
    obj = [sim.train.board.object_points().astype(np.float32)] * len(sim.train)
    img = [v.corners.astype(np.float32) for v in sim.train.views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, K, d, _, _ = cv2.calibrateCamera(obj, img, SIZE, None, None, flags=flags, criteria=crit)
    m = OpenCVModel(d.ravel()[:4], centre=K[:2, 2], scale=(K[0, 0], K[1, 1]), n=4)
    return field_error(m, sim.camera.distortion, SIZE)["rms"]


@pytest.fixture(scope="module")
def clean_fit(sim_hard_clean):
    return hmldc(sim_hard_clean.train)


def test_noise_free_recovers_truth(sim_hard_clean, clean_fit):
    truth = sim_hard_clean.camera.distortion
    est = clean_fit.distortion.rescaled(truth.scale[0])
    # noise-free data: every parameter to 1e-6 (coefficients dimensionless, centre in px)
    np.testing.assert_allclose(est.coeffs, truth.coeffs, atol=1e-6)
    np.testing.assert_allclose(est.centre, truth.centre, atol=1e-6)
    np.testing.assert_allclose(clean_fit.K, sim_hard_clean.camera.K, rtol=1e-8, atol=1e-6)
    assert field_error(clean_fit.distortion, truth, SIZE)["rms"] < 1e-6
    assert clean_fit.diagnostics["distortion_fit"]["success"]


def test_hard_noise_accuracy_beats_opencv(sim_hard):
    calib = hmldc(sim_hard.train)
    ours = field_error(calib.distortion, sim_hard.camera.distortion, SIZE)["rms"]
    theirs = opencv_field_error(sim_hard)
    # issue 2 target: <= 0.03 px and at most half of OpenCV's (k1 k2 p1 p2) field error
    assert ours <= 0.03, ours
    assert ours <= 0.5 * theirs, (ours, theirs)


def test_soft_high_noise_no_worse_than_opencv():
    # issue 2 target: soft distortion, sigma = 0.5 px, no worse than OpenCV. Single trials scatter
    # (field RMS ~0.03-0.1 px for both), so compare the mean over seeds.
    ours, theirs = [], []
    for seed in range(6):
        sim = simulate("soft", 0.5, rng=seed)
        ours.append(field_error(hmldc(sim.train).distortion, sim.camera.distortion, SIZE)["rms"])
        theirs.append(opencv_field_error(sim))
    assert np.mean(ours) <= np.mean(theirs), (ours, theirs)


def test_coefficients_on_focal_length(clean_fit):
    d = clean_fit.distortion
    assert d.scale[0] == pytest.approx(np.sqrt(clean_fit.K[0, 0] * clean_fit.K[1, 1]))


def test_fix_centre_and_options(sim_hard):
    c = hmldc(sim_hard.train, fix_centre=True, radial=3)
    assert tuple(c.distortion.centre) == (319.5, 239.5)  # noqa: fixed
    assert c.distortion.param_names == ("k1", "k2", "k3", "p1", "p2")
    c = hmldc(sim_hard.train, tangential=False, prism=True)
    assert c.distortion.param_names == ("k1", "k2", "s1", "s2")


def test_uncertainty_reported(sim_hard):
    c = hmldc(sim_hard.train)
    u = c.diagnostics["refine"]["uncertainty"]
    assert u["names"] == ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "u0", "v0"]
    assert np.all(np.isfinite(u["std"])) and u["condition_number"] > 1
    assert u["scale_px"] == pytest.approx(c.distortion.scale[0])
    # pure ML (no centre prior): the flat valley, the centre trades against the tangential terms
    c = hmldc(sim_hard.train, refine="none", centre_sigma=None)
    u = c.diagnostics["distortion_fit"]["uncertainty"]
    assert u["names"] == ["k1", "k2", "p1", "p2", "u0", "v0"]
    corr = np.array(u["correlation"])
    assert abs(corr[2, 4]) > 0.9 and abs(corr[3, 5]) > 0.9


def test_centre_stays_in_image_without_prior():
    sim = simulate("soft", 2.0, rng=3, n_train=6)
    c = hmldc(sim.train, centre_sigma=None)
    u0, v0 = c.distortion.centre
    tol = 1e-4  # the barrier is linear: a centre pressed against the border sits ~1e-7 px outside
    assert -tol <= u0 <= 639 + tol and -tol <= v0 <= 479 + tol
    if min(u0, v0, 639 - u0, 479 - v0) < 1:
        assert any("image border" in w for w in c.diagnostics["warnings"])


def test_missing_corners():
    sim = simulate("hard", 0.05, rng=2)
    rng = np.random.default_rng(0)
    views = []
    for v in sim.train.views:
        q = v.corners.copy()
        q[rng.random(len(q)) < 0.3] = np.nan
        views.append(View(v.name, q))
    obs = Observations(sim.train.image_size, sim.train.board, views)
    c = hmldc(obs)
    assert field_error(c.distortion, sim.camera.distortion, SIZE)["rms"] < 0.05


def test_refine_full_runs(sim_hard):
    c = hmldc(sim_hard.train, refine="full")
    assert c.diagnostics["refine"]["success"]
    assert field_error(c.distortion, sim_hard.camera.distortion, SIZE)["rms"] < 0.03


def test_round_trip_of_result(sim_hard_clean, clean_fit):
    d = clean_fit.to_dict()
    again = Calibration.from_dict(d)
    assert again.to_dict() == d
    q = sim_hard_clean.train.views[0].corners
    np.testing.assert_array_equal(again.undistort(q), clean_fit.undistort(q))


def test_bad_options(sim_hard):
    with pytest.raises(InputError, match="unknown method"):
        calibrate(sim_hard.train, method="zhang")
    with pytest.raises(InputError, match="unknown option"):
        calibrate(sim_hard.train, method="hmldc", frobnicate=1)
    with pytest.raises(InputError, match="radial"):
        calibrate(sim_hard.train, radial=9)
    with pytest.raises(InputError, match="refine"):
        calibrate(sim_hard.train, refine="partial")


def test_too_few_views(sim_hard):
    with pytest.raises(InsufficientDataError, match="at least 3 views"):
        hmldc(sim_hard.train.subset([0, 1]))


def test_centre_prior_weight_follows_the_fits_noise(sim_hard):
    """The default full refinement weights the centre prior by its own noise estimate: at the
    solution the weight is sigma_hat / centre_sigma (the fixed point, MAP with unknown noise)."""
    c = hmldc(sim_hard.train)
    r = c.diagnostics["refine"]
    sigma_c = 0.02 * np.hypot(*SIZE)
    assert r["centre_prior"]["sigma_px"] == pytest.approx(sigma_c)
    assert r["centre_prior"]["weight"] == pytest.approx(r["noise_px"] / sigma_c, rel=1e-9)
    assert r["noise_px"] == pytest.approx(0.155, rel=0.05)  # the simulator's rms noise per coordinate
    fit = c.diagnostics["distortion_fit"]
    assert fit["stage"] == "refine" and fit["success"] and set(fit["view_rms_px"]) == set(sim_hard.train.names)
    assert fit["uncertainty"]["names"] == list(c.distortion.theta_names)


def test_full_refinement_reaches_the_homography_fit_optimum():
    """Starting the full refinement from the closed form (default) or from the homography-
    constrained fit (the longer route) ends at the same optimum: equal cost and field error."""
    from lenscal.methods.refine import refine_full
    sim = simulate("soft", 0.5, rng=3)
    direct = hmldc(sim.train, radial=2)  # the same (paper's) model on both routes
    staged = hmldc(sim.train, refine="none")
    rv = np.array([staged.poses[n]["rvec"] for n in sim.train.names])
    tv = np.array([staged.poses[n]["tvec"] for n in sim.train.names])
    sigma_c = 0.02 * np.hypot(*SIZE)
    rf = refine_full([v.corners for v in sim.train.views], sim.train.board.object_points(), staged.distortion,
                     staged.camera_matrix, rv, tv, image_size=SIZE, centre_prior=((319.5, 239.5), 0.0),
                     centre_sigma=sigma_c)
    assert direct.diagnostics["refine"]["cost"] <= rf.diagnostics["cost"] * (1 + 1e-7)
    f_direct = field_error(direct.distortion, sim.camera.distortion, SIZE)["rms"]
    f_staged = field_error(rf.model, sim.camera.distortion, SIZE)["rms"]
    assert f_direct == pytest.approx(f_staged, rel=0.05, abs=2e-3)


def test_centre_held_at_the_border_is_a_warning():
    """A centre the barrier holds at the image border is reported (the data would move it out)."""
    from lenscal.methods.common import centre_border_warning
    assert centre_border_warning((319.5, 239.5), SIZE) is None
    assert centre_border_warning((1.0, 1.0), SIZE) is None and centre_border_warning((638.0, 478.0), SIZE) is None
    for c in ((0.0, 240.0), (639.0, 100.0), (300.0, 0.2), (300.0, 478.5)):
        assert "image border" in centre_border_warning(c, SIZE)


def test_a_view_fitting_far_worse_is_a_warning(sim_hard):
    """A view whose corners are off (here: one view's lower half shifted by 3 px) is named in a
    warning; the clean data raise none."""
    c = hmldc(sim_hard.train)
    assert not any("far worse" in w for w in c.diagnostics.get("warnings", []))
    views = []
    for j, v in enumerate(sim_hard.train.views):
        q = v.corners.copy()
        if j == 4:
            q[len(q) // 2:] += 3.0
        views.append(View(v.name, q))
    bad = hmldc(Observations(sim_hard.train.image_size, sim_hard.train.board, views))
    w = [w for w in bad.diagnostics.get("warnings", []) if "far worse" in w]
    assert len(w) == 1 and sim_hard.train.names[4] in w[0]
    assert all(n not in w[0] for k, n in enumerate(sim_hard.train.names) if k != 4)
