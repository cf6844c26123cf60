"""Distortion models: contract tests over the registry (design.md §6.1), OpenCV parity, the Newton inverse."""
import json

import cv2
import numpy as np
import pytest

from lenscal import InputError
from lenscal.models import (MODELS, DistortionModel, InverseResult, OpenCVModel, PolynomialModel, invert,
                            make_model, model_from_dict)

# ---------------------------------------------------------------------------- configurations
# The paper's "hard" lens on scale 750 (simulation, section 5.2), 640x480 image, centre (305, 257);
# k5, k6 small higher-order terms of the same sign.
POLY_COEFFS = {"k1": -0.3, "k2": -0.045, "k3": -0.01, "k4": -0.002, "k5": -0.0004, "k6": -0.0001,
               "p1": -0.005, "p2": -0.00025, "s1": 0.001, "s2": 0.001}
# OpenCV's calibrateCamera result on opencv-stereo-left (../shared/data), 640x480.
CV_K = np.array([[532.8269254204805, 0.0, 342.48713656206417],
                 [0.0, 532.9457148226584, 233.85621483667413], [0.0, 0.0, 1.0]])
CV_DIST = {
    4: [-0.28, 0.07, 0.0012165704206999598, -0.00013548579033167719],  # a 4-term fit of the same lens
    5: [-0.28088116148372966, 0.025172448309350542, 0.0012165704206999598, -0.00013548579033167719,
        0.16344742989549432],
    8: [-0.28088116148372966, 0.025172448309350542, 0.0012165704206999598, -0.00013548579033167719,
        0.16344742989549432, 0.01, -0.002, 0.0005],
    12: [-0.28088116148372966, 0.025172448309350542, 0.0012165704206999598, -0.00013548579033167719,
         0.16344742989549432, 0.01, -0.002, 0.0005, 1e-3, -5e-4, 8e-4, -2e-4],
    14: [-0.28088116148372966, 0.025172448309350542, 0.0012165704206999598, -0.00013548579033167719,
         0.16344742989549432, 0.01, -0.002, 0.0005, 1e-3, -5e-4, 8e-4, -2e-4, 0.02, -0.035],  # tilted ~1-2 deg
}
# A strong wide-angle lens in the rational model's undistort direction on scale 400 (the
# half-diagonal of 640x480): the corner is pushed out by ~30% (division-like, b1 = -0.25).
RATIONAL_COEFFS = {"a1": 0.05, "a2": -0.01, "a3": 0.002, "b1": -0.25, "b2": 0.02, "b3": -0.003,
                   "p1": -0.002, "p2": 0.001, "s1": 0.0008, "s2": -0.0005}
# A ~125-degree (diagonal) fisheye: focal 350 px on scale 400 (m = S/f), inverse-KB angle
# polynomial Theta(t) = t (1 - 0.045 t^2 + 0.005 t^4 - 0.0006 t^6 + 5e-5 t^8), t = rho_d / f,
# i.e. k_i = c_i m^2i on the model's scale.
FISHEYE_F, FISHEYE_S = 350.0, 400.0
FISHEYE_M = FISHEYE_S / FISHEYE_F
FISHEYE_C = (-0.045, 0.005, -0.0006, 0.00005)
FISHEYE_COEFFS = dict({"m": FISHEYE_M, "p1": -0.002, "p2": 0.001},
                      **{f"k{i + 1}": c * FISHEYE_M ** (2 * i + 2) for i, c in enumerate(FISHEYE_C)})

POLY_CONFIGS = [dict(radial=r, tangential=t, prism=p) for r in (1, 2, 3, 4)
                for t, p in ((False, False), (True, False), (True, True), (False, True))] + [
    dict(radial=r, tangential=t, prism=t) for r in (5, 6) for t in (False, True)]
OPENCV_CONFIGS = [dict(n=n) for n in (4, 5, 8, 12, 14)]
RATIONAL_CONFIGS = [dict(num=0, den=1, tangential=False, prism=False), dict(num=1, den=2, tangential=True, prism=False),
                    dict(num=2, den=2, tangential=True, prism=True), dict(num=3, den=3, tangential=True, prism=True),
                    dict(num=0, den=3, tangential=False, prism=True), dict(num=2, den=0, tangential=True, prism=False)]
FISHEYE_CONFIGS = [dict(radial=r, tangential=t) for r, t in ((0, False), (2, False), (3, False), (4, False),
                                                             (2, True), (4, True))]
# a residual field on the paper's hard lens (polynomial base) and on the wide rational lens
SPLINE_CONFIGS = [dict(base="polynomial", base_config=dict(radial=2, tangential=True, prism=False),
                       base_coeffs=[POLY_COEFFS[k] for k in ("k1", "k2", "p1", "p2")], cells=[4, 3],
                       domain=[0.0, 0.0, 639.0, 479.0], smooth=1.0),
                  dict(base="rational", base_config=dict(num=1, den=2, tangential=True, prism=False),
                       base_coeffs=[RATIONAL_COEFFS[k] for k in ("a1", "b1", "b2", "p1", "p2")], cells=[8, 6],
                       domain=[0.0, 0.0, 639.0, 479.0], smooth=3.0)]
CONFIGS = {"polynomial": POLY_CONFIGS, "opencv": OPENCV_CONFIGS, "rational": RATIONAL_CONFIGS,
           "fisheye": FISHEYE_CONFIGS, "kannala_brandt": [{}], "spline": SPLINE_CONFIGS}
IMAGE = {"polynomial": (640, 480), "opencv": (640, 480), "rational": (640, 480), "fisheye": (640, 480),
         "kannala_brandt": (640, 480), "spline": (640, 480)}
# cv2.fisheye's model of a ~136 degree (diagonal) fisheye on 640x480
KB_COEFFS = {"k1": 0.02, "k2": -0.004, "k3": 0.001, "k4": -0.0002}
REALISTIC = {"polynomial": ((305.0, 257.0), 750.0, POLY_COEFFS), "rational": ((318.5, 241.7), 400.0, RATIONAL_COEFFS),
             "fisheye": ((322.4, 236.9), FISHEYE_S, FISHEYE_COEFFS), "kannala_brandt": ((323.0, 236.0), 330.0, KB_COEFFS)}


def realistic(name, config) -> DistortionModel:
    """A model of the registry with realistic coefficients for ``config``."""
    if name in REALISTIC:
        centre, scale, coeffs = REALISTIC[name]
        probe = make_model(name, centre=centre, scale=scale, **config)
        return probe.with_coeffs([coeffs[k] for k in probe.param_names])
    if name == "opencv":
        return make_model(name, centre=CV_K[:2, 2], scale=(CV_K[0, 0], CV_K[1, 1]),
                          coeffs=CV_DIST[config["n"]], **config)
    if name == "spline":  # a smooth field of about 1 px on top of its base
        centre, scale = ((305.0, 257.0), 750.0) if config["base"] == "polynomial" else ((318.5, 241.7), 400.0)
        probe = make_model(name, centre=centre, scale=scale, **config)
        nu, nv = probe.shape
        gu, gv = np.meshgrid(np.linspace(-1, 1, nu), np.linspace(-1, 1, nv))
        f = np.exp(-2 * ((gu - 0.3) ** 2 + (gv + 0.2) ** 2)) / scale
        return probe.with_coeffs(np.concatenate([f.ravel(), -0.7 * (gu * gv).ravel() / scale]))
    raise AssertionError(f"no realistic coefficients for model {name!r}: add them to the tests")


CASES = [(name, cfg) for name in MODELS for cfg in CONFIGS.get(name, [None])]
IDS = [f"{n}-" + ("-".join(f"{k}{v}" for k, v in c.items()) if c is not None else "missing") for n, c in CASES]


@pytest.fixture(params=CASES, ids=IDS)
def model(request):
    name, cfg = request.param
    if cfg is None:
        pytest.fail(f"registered model {name!r} has no configurations in test_distortion.CONFIGS")
    return realistic(name, cfg)


def image_grid(size, step=5.0):
    w, h = size
    u, v = np.meshgrid(np.linspace(0, w - 1, int((w - 1) / step) + 1), np.linspace(0, h - 1, int((h - 1) / step) + 1))
    return np.column_stack([u.ravel(), v.ravel()])


def random_points(size, n=200, seed=0):
    w, h = size
    return np.random.default_rng(seed).uniform([0, 0], [w - 1, h - 1], size=(n, 2))


def numdiff_points(f, q, h=1e-2):
    """Central differences of f: (N,2) -> (N,2) wrt each point's own coordinates: (N,2,2)."""
    J = np.empty((len(q), 2, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        J[:, :, j] = (f(q + e) - f(q - e)) / (2 * h)
    return J


def numdiff_theta(model, direction, q, h_coeff=1e-6, h_centre=1e-2):
    theta = model.theta
    P = len(theta)
    J = np.empty((len(q), 2, P))
    for k in range(P):
        h = h_coeff if k < P - 2 else h_centre
        tp, tm = theta.copy(), theta.copy()
        tp[k] += h
        tm[k] -= h
        J[:, :, k] = (getattr(model.with_theta(tp), direction)(q) - getattr(model.with_theta(tm), direction)(q)) / (2 * h)
    return J


def assert_jac_close(J, Jn, rtol, atol):
    """Per-column comparison, scaled by the column's magnitude."""
    scale = np.maximum(np.abs(Jn).max(axis=(0, 1)), 1.0)
    np.testing.assert_allclose(J / scale, Jn / scale, rtol=0, atol=max(rtol, atol))


# ---------------------------------------------------------------------------- registry
def test_registry_contents():
    assert set(MODELS) >= {"polynomial", "opencv", "rational", "fisheye"}
    for name, cls in MODELS.items():
        assert cls.name == name
        assert issubclass(cls, DistortionModel)
        assert cls.closed_form in ("undistort", "distort")
        assert name in CONFIGS, f"add configurations of {name!r} to the contract tests"
    assert PolynomialModel.closed_form == "undistort" and OpenCVModel.closed_form == "distort"


def test_make_model_unknown_name_or_option():
    with pytest.raises(InputError, match="unknown distortion model 'brown'; known: polynomial, rational, fisheye, "
                                         "opencv, kannala_brandt, spline"):
        make_model("brown", centre=(0, 0), scale=1)
    with pytest.raises(InputError, match="unknown distortion model"):
        make_model(["polynomial"], centre=(0, 0), scale=1)
    with pytest.raises(InputError, match="bad option for the polynomial model.*'order'"):
        make_model("polynomial", centre=(0, 0), scale=1, order=3)
    with pytest.raises(InputError, match="bad option for the opencv model.*'radial'"):
        make_model("opencv", centre=(0, 0), scale=1, radial=2)


@pytest.mark.parametrize("name, config, match", [
    ("polynomial", dict(radial=7), "`radial` must be an integer 0..6, got 7"),
    ("polynomial", dict(radial=-1), "`radial` must be an integer 0..6"),
    ("polynomial", dict(radial=2.0), "`radial` must be an integer 0..6"),
    ("polynomial", dict(radial=True), "`radial` must be an integer 0..6"),
    ("polynomial", dict(tangential=1), "`tangential` must be true or false, got 1"),
    ("polynomial", dict(prism="yes"), "`prism` must be true or false"),
    ("opencv", dict(n=6), "`n` of the opencv model must be 4, 5, 8, 12 or 14, got 6"),
    ("opencv", dict(n=13), "must be 4, 5, 8, 12 or 14"),
    ("opencv", dict(n=True), "must be 4, 5, 8, 12 or 14"),
])
def test_bad_option_values(name, config, match):
    with pytest.raises(InputError, match=match):
        make_model(name, centre=(0, 0), scale=1, **config)


def test_param_names():
    assert realistic("polynomial", dict(radial=3, tangential=True, prism=True)).param_names == (
        "k1", "k2", "k3", "p1", "p2", "s1", "s2")
    assert realistic("polynomial", dict(radial=1, tangential=False, prism=True)).param_names == ("k1", "s1", "s2")
    assert realistic("opencv", dict(n=8)).param_names == ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    m = realistic("opencv", dict(n=12))
    assert m.param_names[-4:] == ("s1", "s2", "s3", "s4")
    assert m.theta_names == m.param_names + ("u0", "v0")
    assert m.params()["k3"] == CV_DIST[12][4]


# ---------------------------------------------------------------------------- contract
def test_zero_coefficients_are_identity(model):
    m0 = model.identity_like()
    assert np.all(m0.coeffs == 0) and np.array_equal(m0.centre, model.centre)
    assert m0 == make_model(model.name, centre=model.centre, scale=model.scale, **model.config)
    q = image_grid(IMAGE[model.name], 20.0)
    if model.name == "spline":  # zero coefficients are the base model
        np.testing.assert_allclose(m0.undistort(q), m0.base_model.undistort(q), rtol=0, atol=1e-12)
        assert np.max(np.abs(model.undistort(q) - m0.undistort(q))) > 0.1
        return
    if not model.zero_is_identity:  # cv2.fisheye's model: zero coefficients are the equidistant lens
        x = (q - m0.centre) / m0.scale
        r = np.hypot(x[:, 0], x[:, 1])
        f = np.where(r > 0, np.arctan(r) / np.where(r > 0, r, 1), 1.0)
        np.testing.assert_allclose(m0.distort(q), m0.centre + m0.scale * x * f[:, None], rtol=0, atol=1e-9)
        return
    np.testing.assert_allclose(m0.undistort(q), q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m0.distort(q), q, rtol=0, atol=1e-12)
    _, dq, dth = m0.undistort(q, jacobians=True)
    np.testing.assert_allclose(dq, np.broadcast_to(np.eye(2), dq.shape), atol=1e-12)
    np.testing.assert_allclose(dth[:, :, -2:], 0, atol=1e-12)  # the centre does not matter
    # while the realistic model really distorts
    assert np.max(np.abs(model.undistort(q) - q)) > 0.1


def test_round_trip_over_the_whole_image(model):
    q = image_grid(IMAGE[model.name])
    assert len(q) > 10000
    qu = model.undistort(q)
    qd = model.distort(q)
    assert not np.isnan(qu).any() and not np.isnan(qd).any()
    np.testing.assert_allclose(model.distort(qu), q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(model.undistort(qd), q, rtol=0, atol=1e-9)


def test_inverse_info_reports_success(model):
    q = image_grid(IMAGE[model.name], 20.0)
    info = model.undistort_info(q) if model.closed_form == "distort" else model.distort_info(q)
    assert isinstance(info, InverseResult)
    assert info.success and info.converged.all()
    assert 0 <= info.iterations <= 60  # 0: a family's own start can be exact (fisheye, radial 0)
    assert info.max_error < 1e-10
    closed = model.distort_info(q) if model.closed_form == "distort" else model.undistort_info(q)
    assert closed.success and closed.iterations == 0


def test_forward_jacobians_match_central_differences(model):
    q = random_points(IMAGE[model.name], 50, seed=1)
    out, dq, dth = model.forward(q, jacobians=True)
    assert out.shape == (50, 2) and dq.shape == (50, 2, 2) and dth.shape == (50, 2, len(model.theta))
    np.testing.assert_array_equal(out, model.forward(q))
    assert_jac_close(dq, numdiff_points(model.forward, q), 1e-7, 1e-7)
    assert_jac_close(dth, numdiff_theta(model, "forward", q), 1e-6, 1e-6)


def test_inverse_jacobians_match_central_differences(model):
    q = random_points(IMAGE[model.name], 50, seed=2)
    inv, dq, dth = model.inverse(q, jacobians=True)
    assert inv.shape == (50, 2) and dq.shape == (50, 2, 2) and dth.shape == (50, 2, len(model.theta))
    np.testing.assert_allclose(model.forward(inv), q, atol=1e-9)
    assert_jac_close(dq, numdiff_points(model.inverse, q), 1e-6, 1e-6)
    assert_jac_close(dth, numdiff_theta(model, "inverse", q, h_coeff=1e-5), 1e-5, 1e-5)


@pytest.mark.parametrize("direction", ["undistort", "distort"])
def test_direction_jacobians_match_central_differences(model, direction):
    q = random_points(IMAGE[model.name], 40, seed=3)
    f = getattr(model, direction)
    val, dq, dth = f(q, jacobians=True)
    np.testing.assert_array_equal(val, f(q))
    assert_jac_close(dq, numdiff_points(f, q), 1e-6, 1e-6)
    assert_jac_close(dth, numdiff_theta(model, direction, q, h_coeff=1e-5), 1e-5, 1e-5)


def test_dict_round_trip_exact(model):
    d = model.to_dict()
    assert d["name"] == model.name and d["closed_form"] == model.closed_form
    assert list(d["params"]) == list(model.param_names)
    for dd in (d, json.loads(json.dumps(d))):
        m2 = model_from_dict(dd)
        assert m2 == model
        assert type(m2) is type(model)
        assert m2.to_dict() == d
        np.testing.assert_array_equal(m2.undistort(random_points(IMAGE[model.name], 20)),
                                      model.undistort(random_points(IMAGE[model.name], 20)))


def test_equality_sees_every_field(model):
    base = model_from_dict(model.to_dict())
    c = np.array(model.coeffs)
    c[-1] += 1e-12
    assert model.with_coeffs(c) != base
    assert model.with_theta(model.theta + np.r_[np.zeros(len(c)), 0.5, 0]) != base
    assert type(model)(model.coeffs, centre=model.centre, scale=model.scale * 1.01, **model.config) != base


@pytest.mark.parametrize("bad, match", [
    (np.zeros(2), r"`q` must have shape \(N, 2\), got \(2,\)"),
    (np.zeros((5, 3)), r"`q` must have shape \(N, 2\), got \(5, 3\)"),
    (np.zeros((5, 2, 1)), r"`q` must have shape \(N, 2\)"),
    (np.zeros((2, 5)), r"`q` must have shape \(N, 2\), got \(2, 5\)"),
    (3.0, r"`q` must have shape \(N, 2\)"),
    ("ab", r"`q` must be an \(N, 2\) array"),
    ([[1.0, np.inf]], "`q` has infinite coordinates"),
])
def test_bad_points_raise(model, bad, match):
    closed = model.undistort if model.closed_form == "undistort" else model.distort
    iterative = model.distort if model.closed_form == "undistort" else model.undistort
    with pytest.raises(InputError, match=match):
        closed(bad)
    with pytest.raises(InputError, match=match.replace("`q`", "`target`")):
        iterative(bad)
    with pytest.raises(InputError):
        closed(bad, jacobians=True)


def test_bad_start_guess_raises():
    m = realistic("polynomial", dict(radial=2, tangential=True, prism=False))
    q = random_points((640, 480), 5)
    with pytest.raises(InputError, match=r"`q0` has shape \(3, 2\), expected \(5, 2\)"):
        m.distort(q, q0=q[:3])
    with pytest.raises(InputError, match="`q0`"):
        m.distort(q, q0="guess")


def test_nan_points_pass_through(model):
    q = random_points(IMAGE[model.name], 6)
    q[2] = np.nan
    for f in (model.undistort, model.distort):
        out = f(q)
        assert np.isnan(out[2]).all()
        assert np.isfinite(np.delete(out, 2, axis=0)).all()
        np.testing.assert_array_equal(np.delete(out, 2, axis=0), f(np.delete(q, 2, axis=0)))


def test_empty_input(model):
    e = np.zeros((0, 2))
    assert model.undistort(e).shape == (0, 2) and model.distort(e).shape == (0, 2)
    _, dq, dth = model.distort(e, jacobians=True)
    assert dq.shape == (0, 2, 2) and dth.shape == (0, 2, len(model.theta))


def test_bad_coefficients_raise(model):
    P = len(model.param_names)
    kw = dict(centre=model.centre, scale=model.scale, **model.config)
    with pytest.raises(InputError, match=rf"takes {P} coefficients"):
        type(model)(np.zeros(P + 1), **kw)
    with pytest.raises(InputError, match="coefficients must be finite"):
        type(model)(np.r_[np.nan, np.zeros(P - 1)], **kw)
    with pytest.raises(InputError, match="coefficients must be numbers"):
        type(model)(["x"] * P, **kw)
    kw2 = dict(kw, scale=0.0)
    with pytest.raises(InputError, match="`scale` must be positive"):
        type(model)(None, **kw2)
    kw3 = dict(kw, centre=(1.0, 2.0, 3.0))
    with pytest.raises(InputError, match="`centre` must be two finite numbers"):
        type(model)(None, **kw3)
    kw4 = dict(kw, centre=(1.0, np.nan))
    with pytest.raises(InputError, match="`centre` must be two finite numbers"):
        type(model)(None, **kw4)


def test_model_from_dict_bad_input(model):
    good = model.to_dict()

    def bad(**changes):
        d = json.loads(json.dumps(good))
        for k, v in changes.items():
            if v is KeyError:
                del d[k]
            else:
                d[k] = v
        return d

    first = model.param_names[0]
    cases = [
        ([1, 2], "distortion model must be an object"),
        (bad(name=KeyError), "distortion model must be an object with `name`"),
        (bad(params=KeyError), "distortion model is missing `params`"),
        (bad(centre=KeyError), "distortion model is missing `centre`"),
        (bad(scale=KeyError), "distortion model is missing `scale`"),
        (bad(name="brown"), "unknown distortion model 'brown'"),
        (bad(config=[1]), "`config` must be an object"),
        (bad(config={"bogus": 1}), "bad option"),
        (bad(params={}), "`params` must have exactly"),
        (bad(params=dict(good["params"], extra=0.0)), "`params` must have exactly"),
        (bad(params=dict(good["params"], **{first: "0.1"})), "`params` must be numbers"),
        (bad(params=dict(good["params"], **{first: True})), "`params` must be numbers"),
        (bad(centre=[1.0]), None),  # a single number is accepted for both coordinates
        (bad(scale=[-1.0, 1.0]), "`scale` must be positive"),
    ]
    for d, match in cases:
        if match is None:
            assert np.array_equal(model_from_dict(d).centre, [1.0, 1.0])
            continue
        with pytest.raises(InputError, match=match):
            model_from_dict(d)


def test_repr_names_parameters(model):
    r = repr(model)
    assert type(model).__name__ in r and f"{model.param_names[0]}=" in r


# ---------------------------------------------------------------------------- OpenCV parity
def _cv_project(model, q_ideal):
    K = np.array([[model.scale[0], 0, model.centre[0]], [0, model.scale[1], model.centre[1]], [0, 0, 1.0]])
    xn = (q_ideal - model.centre) / model.scale
    pts = np.column_stack([xn, np.ones(len(xn))])
    out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, model.opencv_vector())
    return out[:, 0, :], K


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_opencv_matches_project_points(n):
    m = realistic("opencv", dict(n=n))
    assert m.opencv_vector().tolist() == CV_DIST[n]
    q = np.r_[random_points((640, 480), 300, seed=n), image_grid((640, 480), 64.0)]
    cv_q, _ = _cv_project(m, q)
    np.testing.assert_allclose(m.distort(q), cv_q, rtol=0, atol=1e-9)


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_opencv_each_coefficient_matches_project_points(n):
    """One coefficient at a time, with a visible effect, so a swapped or misplaced term is caught."""
    base = OpenCVModel(centre=(330.0, 250.0), scale=(520.0, 515.0), n=n)
    q = random_points((640, 480), 100, seed=7)
    for k, name in enumerate(base.param_names):
        c = np.zeros(n)
        c[k] = 0.05 if name[0] in "kst" else 0.01
        m = base.with_coeffs(c)
        cv_q, _ = _cv_project(m, q)
        assert np.max(np.abs(m.distort(q) - q)) > 0.05, name
        np.testing.assert_allclose(m.distort(q), cv_q, rtol=0, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_opencv_matches_undistort_points_iterated(n):
    m = realistic("opencv", dict(n=n))
    q = np.r_[random_points((640, 480), 300, seed=10 + n), image_grid((640, 480), 64.0)]
    _, K = _cv_project(m, q)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-15)
    cv_u = cv2.undistortPoints(q.reshape(-1, 1, 2), K, m.opencv_vector(), P=K, criteria=crit)[:, 0, :]
    np.testing.assert_allclose(m.undistort(q), cv_u, rtol=0, atol=1e-8)


# ---------------------------------------------------------------------------- polynomial specifics
def test_polynomial_undistort_formula():
    """The closed form of the paper's model, written out independently for one point."""
    k1, k2, p1, p2, s1, s2 = -0.3, -0.045, -0.005, -0.00025, 0.001, 0.002
    m = PolynomialModel([k1, k2, p1, p2, s1, s2], centre=(305.0, 257.0), scale=750.0,
                        radial=2, tangential=True, prism=True)
    qd = np.array([[600.0, 40.0]])
    x, y = (qd[0] - [305.0, 257.0]) / 750.0
    r2 = x * x + y * y
    dx = x * (k1 * r2 + k2 * r2 ** 2) + p1 * (3 * x * x + y * y) + 2 * p2 * x * y + s1 * r2
    dy = y * (k1 * r2 + k2 * r2 ** 2) + 2 * p1 * x * y + p2 * (x * x + 3 * y * y) + s2 * r2
    expected = qd[0] - 750.0 * np.array([dx, dy])
    np.testing.assert_allclose(m.undistort(qd)[0], expected, rtol=0, atol=1e-10)
    # barrel: the distorted corner is pulled towards the centre, so undistorting pushes it out
    assert np.linalg.norm(expected - [305, 257]) > np.linalg.norm(qd[0] - [305, 257])


def test_polynomial_anisotropic_scale():
    m = PolynomialModel([-0.3, -0.045, -0.005, -0.00025], centre=(305.0, 257.0), scale=(750.0, 700.0))
    q = random_points((640, 480), 30)
    _, dq, dth = m.forward(q, jacobians=True)
    assert_jac_close(dq, numdiff_points(m.forward, q), 1e-7, 1e-7)
    assert_jac_close(dth, numdiff_theta(m, "forward", q), 1e-6, 1e-6)
    np.testing.assert_allclose(m.undistort(m.distort(q)), q, atol=1e-9)


@pytest.mark.parametrize("config", POLY_CONFIGS, ids=lambda c: "-".join(f"{k}{v}" for k, v in c.items()))
@pytest.mark.parametrize("new_scale", [320.0, 1000.0, 1.0])
def test_rescaled_is_the_same_pixel_map(config, new_scale):
    m = realistic("polynomial", config)
    m2 = m.rescaled(new_scale)
    assert np.array_equal(m2.scale, [new_scale, new_scale]) and m2.config == m.config
    q = image_grid((640, 480), 16.0)
    np.testing.assert_allclose(m2.undistort(q), m.undistort(q), rtol=0, atol=1e-9)
    np.testing.assert_allclose(m2.distort(q), m.distort(q), rtol=0, atol=1e-9)
    if new_scale != 750.0:
        assert not np.allclose(m2.coeffs, m.coeffs)
    np.testing.assert_allclose(m2.rescaled(750.0).coeffs, m.coeffs, rtol=1e-12)


def test_rescaled_coefficient_powers():
    m = PolynomialModel([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0], centre=(0, 0), scale=100.0,
                        radial=6, tangential=True, prism=True)
    f = 2.0
    np.testing.assert_allclose(m.rescaled(200.0).coeffs,
                               [0.1 * f ** 2, 0.2 * f ** 4, 0.3 * f ** 6, 0.4 * f ** 8, 0.5 * f ** 10, 0.6 * f ** 12,
                                0.7 * f, 0.8 * f, 0.9 * f, 1.0 * f])


def test_rescaled_needs_isotropic_scale():
    m = PolynomialModel([-0.3, 0, 0, 0], centre=(0, 0), scale=(750.0, 700.0))
    with pytest.raises(InputError, match="isotropic"):
        m.rescaled(500.0)


# ---------------------------------------------------------------------------- the Newton inverse
def _ring(centre, scale, radii, n=36):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = [np.column_stack([np.cos(a), np.sin(a)]) * r for r in radii]
    return np.asarray(centre) + np.asarray(scale) * np.concatenate(pts)


def test_inverse_reports_points_beyond_the_fold_opencv():
    """k1 = -0.5: x(1 + k1 r^2) peaks at r = 0.816 with radius 0.544; farther distorted radii have no
    preimage on the lens, though spurious roots exist beyond the fold (where the radial factor is
    negative). They must come back as not converged, NaN."""
    c, s = np.array([320.0, 240.0]), 400.0
    m = OpenCVModel([-0.5, 0.0, 0.0, 0.0], centre=c, scale=s, n=4)
    outside = _ring(c, s, [0.56, 0.6, 0.7, 0.728, 0.85, 1.0, 1.5, 2.0])
    inside = _ring(c, s, [0.1, 0.3, 0.5])
    target = np.r_[inside, outside]
    info = m.undistort_info(target)
    n_in = len(inside)
    assert info.converged[:n_in].all()
    assert not info.converged[n_in:].any()
    assert not info.success
    assert np.isnan(info.q[n_in:]).all()
    np.testing.assert_allclose(m.distort(info.q[:n_in]), inside, atol=1e-9)
    assert np.all(np.linalg.norm((info.q[:n_in] - c) / s, axis=1) < np.sqrt(1 / 1.5))  # on the lens side
    und = m.undistort(target)
    assert np.isnan(und[n_in:]).all() and np.isfinite(und[:n_in]).all()
    q, dq, dth = m.undistort(target, jacobians=True)
    assert np.isnan(dq[n_in:]).all() and np.isnan(dth[n_in:]).all() and np.isfinite(dq[:n_in]).all()


def test_inverse_does_not_return_a_spurious_root():
    """The spurious root is a real solution of forward(q) = target beyond the fold; it must be refused."""
    c, s = np.array([320.0, 240.0]), 400.0
    m = OpenCVModel([-0.5, 0.0, 0.0, 0.0], centre=c, scale=s, n=4)
    xt = np.array([[0.7, 0.2], [0.8, 0.6], [0.0, -0.9]])  # normalised, radius beyond 0.544
    rho = np.linalg.norm(xt, axis=1)
    # the spurious root lies opposite the target, at radius s > sqrt(2) with s (s^2/2 - 1) = rho
    srad = np.array([max(z.real for z in np.roots([0.5, 0, -1, -r]) if abs(z.imag) < 1e-12) for r in rho])
    spurious = c - s * xt / rho[:, None] * srad[:, None]
    target = c + s * xt
    np.testing.assert_allclose(m.distort(spurious), target, atol=1e-9)  # genuine roots of forward = target
    info = m.undistort_info(target)
    assert not info.converged.any() and np.isnan(info.q).all()


def test_inverse_reports_points_beyond_the_fold_polynomial():
    """A polynomial with k1 = +0.3 folds in the distort direction: x(1 - 0.3 r^2) peaks at 0.703."""
    c, s = np.array([320.0, 240.0]), 400.0
    m = PolynomialModel([0.3, 0.0], centre=c, scale=s, radial=2, tangential=False)
    inside, outside = _ring(c, s, [0.2, 0.5, 0.65]), _ring(c, s, [0.72, 0.8, 1.0, 2.0])
    info = m.distort_info(np.r_[inside, outside])
    assert info.converged[:len(inside)].all() and not info.converged[len(inside):].any()
    assert np.isnan(m.distort(outside)).all()
    np.testing.assert_allclose(m.undistort(info.q[:len(inside)]), inside, atol=1e-9)


def test_invert_generic_function():
    """invert() on a plain function: the cube map, start far from the solution."""
    def f(q):
        J = np.zeros((len(q), 2, 2))
        J[:, 0, 0] = 3 * q[:, 0] ** 2 + 1
        J[:, 1, 1] = 1.0
        J[:, 1, 0] = 1.0
        return np.column_stack([q[:, 0] ** 3 + q[:, 0], q[:, 1] + q[:, 0]]), J

    truth = np.array([[1.0, 2.0], [-2.0, 0.5], [10.0, -3.0], [0.0, 0.0]])
    target, _ = f(truth)
    res = invert(f, target)
    assert res.success
    np.testing.assert_allclose(res.q, truth, atol=1e-10)
    # with too few iterations the far points are reported, not returned half-way
    short = invert(f, target, max_iter=2)
    assert not short.success
    assert np.isnan(short.q[~short.converged]).all()
    assert short.converged[3]  # the start already solves the last point
    np.testing.assert_allclose(short.q[short.converged], truth[short.converged], atol=1e-10)


def test_invert_nan_target_and_start():
    m = realistic("polynomial", dict(radial=2, tangential=True, prism=False))
    q = random_points((640, 480), 4)
    t = m.undistort(q)
    t[1] = np.nan
    info = m.distort_info(t)
    assert info.converged.tolist() == [True, False, True, True]
    assert np.isnan(info.q[1]).all()
    q0 = q.copy()
    q0[2] = np.nan  # a missing start guess falls back to the target
    np.testing.assert_allclose(m.distort(t, q0=q0)[[0, 2, 3]], q[[0, 2, 3]], atol=1e-9)


def test_warm_start_gives_the_same_answer_faster():
    m = realistic("polynomial", dict(radial=2, tangential=True, prism=False))
    q = image_grid((640, 480), 20.0)
    t = m.undistort(q)
    cold = m.inverse_info(t)
    warm = m.inverse_info(t, q + 1e-3)
    np.testing.assert_allclose(warm.q, cold.q, atol=1e-9)
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(m.distort(t, q0=q + 1e-3), q, atol=1e-9)
