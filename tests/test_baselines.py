"""Baselines: FCCM (OpenCV's full calibration) and NMLDC (straight lines), on the paper's
simulation, against OpenCV itself and against the truth."""
import inspect

import cv2
import numpy as np
import pytest

from lenscal import EstimationError, InputError, OpenCVModel, PolynomialModel
from lenscal.methods import BASELINES, fccm, nmldc
from lenscal.methods.nmldc import line_distances
from lenscal.evaluation import evaluate, field_errors, parameter_errors
from lenscal.evaluation.synthetic import simulate


@pytest.fixture(scope="module")
def sim_soft():
    return simulate("soft", 0.1, rng=0)


@pytest.fixture(scope="module")
def fccm_soft(sim_soft):
    return fccm(sim_soft.train)


@pytest.fixture(scope="module")
def nmldc_soft(sim_soft):
    return nmldc(sim_soft.train)


def _cv_data(obs):
    p3 = obs.board.object_points()
    return ([p3[v.valid].astype(np.float64) for v in obs.views], [v.corners[v.valid] for v in obs.views])


# --------------------------------------------------------------------------- FCCM
def test_fccm_is_opencv(sim_soft, fccm_soft):
    obj, img = _cv_data(sim_soft.train)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-14)
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, sim_soft.train.image_size, None, None,
                                             flags=cv2.CALIB_FIX_K3, criteria=crit)
    c = fccm_soft
    assert isinstance(c.distortion, OpenCVModel) and c.distortion.config["n"] == 4
    assert np.allclose(c.K, K, rtol=0, atol=1e-8)
    assert np.allclose(c.distortion.coeffs, np.ravel(dist)[:4], rtol=0, atol=1e-10)
    assert c.diagnostics["rms_px"] == pytest.approx(rms, rel=1e-12)
    # lenscal's OpenCV model re-projects exactly as OpenCV does (float32 inside OpenCV: ~1e-6 px)
    assert c.diagnostics["rms_px_lenscal"] == pytest.approx(rms, abs=1e-6)
    assert np.allclose(c.distortion.centre, K[:2, 2]) and np.allclose(c.distortion.scale, [K[0, 0], K[1, 1]])
    assert set(c.poses) == set(sim_soft.train.names) and c.method == "fccm"


def test_fccm_undistortion_is_the_converged_inverse(sim_soft, fccm_soft):
    c = fccm_soft
    q = sim_soft.test.views[0].corners
    qi = c.undistort(q)
    # OpenCV's iterative undistortion, told to converge (its default is 5 fixed iterations)
    ref = cv2.undistortPoints(q.reshape(-1, 1, 2), c.K, c.distortion.opencv_vector(), R=np.eye(3), P=c.K,
                              criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-15)).reshape(-1, 2)
    assert np.max(np.abs(qi - ref)) < 1e-6
    assert np.max(np.abs(c.distort(qi) - q)) < 1e-9  # and it round-trips


def test_fccm_accuracy_on_the_paper_simulation(sim_soft, fccm_soft):
    c = fccm_soft
    assert abs(c.K[0, 0] - 750) < 1.0 and abs(c.K[1, 1] - 750) < 1.0
    assert abs(c.K[0, 2] - 320) < 1.0 and abs(c.K[1, 2] - 240) < 1.0
    r = evaluate(c, sim_soft.test, truth=sim_soft, train=sim_soft.train)
    assert r["e_d"]["mean_px"] < 0.05  # noise-free test views: only model mismatch (opencv vs polynomial)
    assert r["field"]["train_region"]["rms_px"] < 0.05
    assert r["nce_truth"]["mean"] < 0.1


@pytest.mark.parametrize("variant,n", [("k3", 5), ("rational", 8), ("thin_prism", 12), ("tilted", 14)])
def test_fccm_variants(sim_soft, variant, n):
    c = fccm(sim_soft.train, variant=variant, max_iter=100)
    assert c.distortion.config["n"] == n and c.options["variant"] == variant
    assert c.diagnostics["rms_px"] < 0.3
    # lenscal's OpenCVModel reprojects exactly as OpenCV did (the tilt included)
    assert abs(c.diagnostics["rms_px_lenscal"] - c.diagnostics["rms_px"]) < 1e-6
    if variant == "thin_prism":
        assert np.all(c.distortion.coeffs[5:8] == 0)  # k4..k6 stay 0 without the rational model


# --------------------------------------------------------------------------- NMLDC
def test_nmldc_recovers_soft_k1(sim_soft, nmldc_soft):
    """Tolerance: |k1 - (-0.2)| <= 0.01 (5 %) on the truth's scale at sigma = 0.1 (observed
    -0.2010 for this seed); the residual field <= 0.1 px over the image (observed 0.02)."""
    c = nmldc_soft
    assert isinstance(c.distortion, PolynomialModel) and c.distortion.param_names == ("k1", "k2", "p1", "p2")
    pe = parameter_errors(c, sim_soft.camera.distortion)
    assert pe["comparable"] and abs(pe["params"]["k1"]["error"]) <= 0.01
    f = field_errors(c, sim_soft, train=sim_soft.train)
    assert f["image"]["rms_px"] <= 0.1 and f["train_region"]["rms_px"] <= 0.05
    d = c.diagnostics["distortion_fit"]
    assert d["success"] and d["normalise"] == "observed"
    # the straightened lines are as straight as the noise allows (sigma 0.1..0.2 px per axis)
    assert d["straightness_rms_px"] < 0.2
    # closed form (k1, p1 with the centre at the image centre) is already close
    k1_cf = c.diagnostics["closed_form"]["k1"] * (750.0 / d["scale_during_fit"]) ** 2
    assert k1_cf == pytest.approx(-0.2, rel=0.05)
    assert c.K is not None and abs(c.K[0, 0] - 750) < 20


def test_nmldc_noise_free_is_exact(sim_hard_clean):
    c = nmldc(sim_hard_clean.train)
    pe = parameter_errors(c, sim_hard_clean.camera.distortion)
    for v in pe["params"].values():
        assert abs(v["error"]) < 1e-7
    assert pe["centre_error_norm_px"] < 1e-4
    r = evaluate(c, sim_hard_clean.test, truth=sim_hard_clean)
    assert r["e_d"]["mean_px"] < 1e-6 and r["field"]["image"]["rms_px"] < 1e-6


def test_line_distances_jacobian_and_scale_invariance():
    rng = np.random.default_rng(1)
    L, M, P = 4, 6, 3
    w = np.ones((L, M))
    w[1, 4:] = 0
    Q0 = rng.normal(size=(L, M, 2)) * [10, 1] + rng.normal(size=(L, 1, 2))
    G = rng.normal(size=(L, M, 2, P))
    th = rng.normal(size=P) * 0.01

    def f(t):
        return line_distances(Q0 + np.einsum("lmkp,p->lmk", G, t), w, G)

    d, e, dd, de = f(th)
    h = 1e-6
    for p in range(P):
        tp, tm = th.copy(), th.copy()
        tp[p] += h
        tm[p] -= h
        assert np.allclose((f(tp)[0] - f(tm)[0]) / (2 * h), dd[..., p], atol=1e-7)
        assert np.allclose((f(tp)[1] - f(tm)[1]) / (2 * h), de[:, p], atol=1e-7)
    d2, e2 = line_distances(3 * Q0 + 7, w)  # a scaling scales distances and extents alike
    d0, e0 = line_distances(Q0, w)
    assert np.allclose(d2 / e2[:, None], d0 / e0[:, None])
    assert np.all(d0[w == 0] == 0)


# --------------------------------------------------------------------------- signatures and bad input
def test_signatures_and_option_validation(sim_soft):
    assert set(BASELINES) == {"fccm", "nmldc"}
    for fn in BASELINES.values():
        params = inspect.signature(fn).parameters
        assert list(params)[0] == "obs"
        assert all(p.kind == p.KEYWORD_ONLY for name, p in params.items() if name != "obs")
        with pytest.raises(InputError) as e:
            fn(sim_soft.train, not_an_option=1)
        assert "not_an_option" in str(e.value) and "\n" not in str(e.value)
        with pytest.raises(InputError):
            fn(sim_soft.train, "positional")
        with pytest.raises(InputError):
            fn("not observations")
        with pytest.raises(EstimationError):
            fn(sim_soft.train.subset([0, 1]))
    with pytest.raises(InputError) as e:
        fccm(sim_soft.train, variant="k9")
    assert "variant" in str(e.value)
    for kw in ({"normalise": "length"}, {"radial": 0}, {"loss": "l1"}, {"max_iter": 0}, {"fix_centre": "yes"},
               {"scale": -1}):
        with pytest.raises(InputError):
            nmldc(sim_soft.train, **kw)


# --------------------------------------------------------------------------- NMLDC: exact Jacobian, solver
def test_jacobian_derivatives_match_finite_differences():
    from lenscal.methods.nmldc import _jacobian_derivatives
    rng = np.random.default_rng(0)
    for cfg in (dict(radial=2, tangential=True, prism=False), dict(radial=4, tangential=True, prism=True),
                dict(radial=1, tangential=False, prism=False)):
        m0 = PolynomialModel(None, centre=(320, 240), scale=(400, 380), **cfg)
        P = len(m0.param_names)
        m = m0.with_coeffs(rng.normal(0, 0.1, P))
        q = rng.uniform(0, 640, (40, 2))
        dJ = _jacobian_derivatives(m, q, np.arange(P + 2))
        th = m.theta
        for a in range(P + 2):
            h = 1e-6 * max(1, abs(th[a]))
            tp, tm = th.copy(), th.copy()
            tp[a] += h
            tm[a] -= h
            fd = (m.with_theta(tp).forward_dq(q)[1] - m.with_theta(tm).forward_dq(q)[1]) / (2 * h)
            assert np.allclose(fd, dJ[..., a], rtol=0, atol=1e-7 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("normalise", ["observed", "extent", "none"])
def test_nmldc_straightness_jacobian_is_exact(monkeypatch, normalise):
    """The LM's Jacobian (line fits eliminated; the observed-image factor differentiated in
    closed form) against central differences of its own residuals."""
    import importlib
    L = importlib.import_module("lenscal.methods.nmldc")  # the module (the package attribute is the function)
    sim = simulate("hard", 0.3, rng=1, n_train=4, n_test=1)
    seen = {}
    real = L.levenberg_marquardt

    def spy(residual, x0, **kw):
        if kw.get("secant"):  # the straightness fit (Zhang's LM comes later)
            seen["f"], seen["x"] = residual, np.array(x0, float)
        return real(residual, x0, **kw)

    monkeypatch.setattr(L, "levenberg_marquardt", spy)
    nmldc(sim.train, normalise=normalise)
    f, x = seen["f"], seen["x"] + np.array([0.01, 0.005, 0.001, -0.001, 3.0, -2.0])
    r, J = f(x, True)
    for i in range(len(x)):
        h = 1e-6 * max(1, abs(x[i]))
        xp, xm = x.copy(), x.copy()
        xp[i] += h
        xm[i] -= h
        fd = (f(xp, False) - f(xm, False)) / (2 * h)
        assert np.linalg.norm(fd - J[:, i]) <= 1e-6 * np.linalg.norm(fd)


