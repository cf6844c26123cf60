"""The rational and fisheye families (and the polynomial's radial 5-6): formulas written out
independently, the closed-form starts' exactness, the fisheye's m-parameterisation (any fixed
scale reproduces a true inverse Kannala-Brandt lens), its validity domain and its smooth limits.
The registry-wide contract (identity, round trips, Jacobians, serialisation) is in test_models.py."""
import json
import re

import numpy as np
import pytest

from lenscal import InputError
from lenscal.methods.fit import fit_closed_form, fit_pairs
from lenscal.models import MODELS, FisheyeModel, PolynomialModel, RationalModel, make_model, model_from_dict
from lenscal.models.base import invert
from lenscal.models.fisheye import tan_ratio

from test_models import (CONFIGS, FISHEYE_C, FISHEYE_F, assert_jac_close, image_grid,
                         numdiff_points, numdiff_theta, random_points, realistic)

SIZE = (640, 480)
FAMILY_CASES = [(n, c) for n in ("rational", "fisheye") for c in CONFIGS[n]]
FAMILY_IDS = [f"{n}-" + "-".join(f"{k}{v}" for k, v in c.items()) for n, c in FAMILY_CASES]
ALL_CASES = [(n, c) for n in MODELS for c in CONFIGS[n]]
ALL_IDS = [f"{n}-" + "-".join(f"{k}{v}" for k, v in c.items()) for n, c in ALL_CASES]


def corners(size=SIZE):
    w, h = size
    return np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])


def field_angles(model, q):
    """Angle (degrees) of the ray of each distorted pixel from the fisheye's axis."""
    xp = (model.undistort(q) - model.centre) / model.scale
    return np.degrees(np.arctan(abs(model.coeffs[0]) * np.hypot(xp[:, 0], xp[:, 1])))


def inverse_kb_truth(q_d, centre, f, c):
    """Ideal pixels of a true inverse-KB lens: angle Theta(t) = t (1 + c1 t^2 + ...) of the distorted
    radius t = rho_d / f (focal-normalised), ideal radius f tan(Theta). Written independently."""
    d = q_d - centre
    rho = np.hypot(d[:, 0], d[:, 1])
    t = rho / f
    theta = t * (1 + sum(ci * t ** (2 * i + 2) for i, ci in enumerate(c)))
    return centre + d / rho[:, None] * (f * np.tan(theta))[:, None]


# ---------------------------------------------------------------------------- options
@pytest.mark.parametrize("name, config, match", [
    ("rational", dict(num=4), "model option `num` must be an integer 0..3, got 4"),
    ("rational", dict(num=-1), "`num` must be an integer 0..3"),
    ("rational", dict(den=1.0), "model option `den` must be an integer 0..3, got 1.0"),
    ("rational", dict(den=True), "`den` must be an integer 0..3"),
    ("rational", dict(tangential=1), "model option `tangential` must be true or false, got 1"),
    ("rational", dict(prism="no"), "model option `prism` must be true or false"),
    ("fisheye", dict(radial=5), "model option `radial` must be an integer 0..4, got 5"),
    ("fisheye", dict(radial=False), "`radial` must be an integer 0..4"),
    ("fisheye", dict(tangential=0), "model option `tangential` must be true or false, got 0"),
    ("fisheye", dict(prism=True), "bad option for the fisheye model.*'prism'"),
    ("rational", dict(radial=2), "bad option for the rational model.*'radial'"),
    ("polynomial", dict(radial=7), "model option `radial` must be an integer 0..6, got 7"),
])
def test_bad_options_name_the_option(name, config, match):
    with pytest.raises(InputError, match=match):
        make_model(name, centre=(0, 0), scale=1, **config)


def test_defaults_and_parameter_names():
    r = make_model("rational", centre=(0, 0), scale=1)
    assert r.config == dict(num=1, den=2, tangential=True, prism=False)
    assert r.param_names == ("a1", "b1", "b2", "p1", "p2")
    assert RationalModel(centre=(0, 0), scale=1, num=3, den=3, prism=True).param_names == (
        "a1", "a2", "a3", "b1", "b2", "b3", "p1", "p2", "s1", "s2")
    f = make_model("fisheye", centre=(0, 0), scale=1)
    assert f.config == dict(radial=3, tangential=False)
    assert f.param_names == ("m", "k1", "k2", "k3")
    assert FisheyeModel(centre=(0, 0), scale=1, radial=1, tangential=True).theta_names == (
        "m", "k1", "p1", "p2", "u0", "v0")
    assert PolynomialModel(centre=(0, 0), scale=1, radial=6, tangential=False).param_names == tuple(
        f"k{i}" for i in range(1, 7))


# ---------------------------------------------------------------------------- formulas
def test_rational_formula_one_point():
    a1, a2, b1, b2, b3, p1, p2, s1, s2 = 0.05, -0.01, -0.25, 0.02, -0.003, -0.002, 0.001, 0.0008, -0.0005
    c, S = np.array([318.5, 241.7]), 400.0
    m = RationalModel([a1, a2, b1, b2, b3, p1, p2, s1, s2], centre=c, scale=S, num=2, den=3, tangential=True,
                      prism=True)
    qd = np.array([[600.0, 40.0]])
    x, y = (qd[0] - c) / S
    r2 = x * x + y * y
    R = (1 + a1 * r2 + a2 * r2 ** 2) / (1 + b1 * r2 + b2 * r2 ** 2 + b3 * r2 ** 3)
    gx = x * R - p1 * (3 * x * x + y * y) - 2 * p2 * x * y - s1 * r2
    gy = y * R - 2 * p1 * x * y - p2 * (x * x + 3 * y * y) - s2 * r2
    np.testing.assert_allclose(m.undistort(qd)[0], c + S * np.array([gx, gy]), rtol=0, atol=1e-10)


def test_rational_special_cases_division_and_polynomial():
    c, S = (318.5, 241.7), 400.0
    q = random_points(SIZE, 300)
    lam = -0.3
    div = RationalModel([lam], centre=c, scale=S, num=0, den=1, tangential=False)
    x = (q - c) / S
    np.testing.assert_allclose(div.undistort(q), c + S * x / (1 + lam * np.sum(x * x, axis=1))[:, None],
                               rtol=0, atol=1e-10)
    # num = n, den = 0 is the polynomial model with k_i = -a_i (its delta is subtracted), same T and P
    poly = realistic("polynomial", dict(radial=3, tangential=True, prism=True))
    k = poly.coeffs
    rat = RationalModel(np.r_[-k[:3], k[3:]], centre=poly.centre, scale=poly.scale, num=3, den=0,
                        tangential=True, prism=True)
    np.testing.assert_allclose(rat.undistort(q), poly.undistort(q), rtol=0, atol=1e-10)
    _, dq1, dt1 = rat.forward(q, jacobians=True)
    _, dq2, dt2 = poly.forward(q, jacobians=True)
    np.testing.assert_allclose(dq1, dq2, atol=1e-12)
    np.testing.assert_allclose(dt1 * np.r_[-1, -1, -1, 1, 1, 1, 1, 1, 1], dt2, atol=1e-9)


def test_fisheye_formula_one_point():
    m, k1, k2, p1, p2 = 1.2, -0.05, 0.01, -0.002, 0.001
    c, S = np.array([322.4, 236.9]), 400.0
    fe = FisheyeModel([m, k1, k2, p1, p2], centre=c, scale=S, radial=2, tangential=True)
    qd = np.array([[600.0, 40.0]])
    x, y = (qd[0] - c) / S
    # tangential in the distorted image (Kannala-Brandt's asymmetric terms), then the radial map
    xt = x - p1 * (3 * x * x + y * y) - 2 * p2 * x * y
    yt = y - 2 * p1 * x * y - p2 * (x * x + 3 * y * y)
    r = np.hypot(xt, yt)
    theta = r * (1 + k1 * r ** 2 + k2 * r ** 4)
    expected = c + S * np.array([xt, yt]) / r * np.tan(m * theta) / m
    np.testing.assert_allclose(fe.undistort(qd)[0], expected, rtol=0, atol=1e-10)
    assert np.degrees(m * theta) > 45  # a wide ray, where tan is far from linear


def test_tan_ratio_series_and_closed_form_agree():
    w = np.r_[np.linspace(0, 2.4, 20001), 0.25 - 1e-13, 0.25, 0.25 + 1e-13]
    F, dF = tan_ratio(w)
    u = np.sqrt(w[1:])
    np.testing.assert_allclose(F[1:], np.tan(u) / u, rtol=2e-15)
    assert F[0] == 1.0 and dF[0] == 1 / 3
    h = 1e-6
    Fp, _ = tan_ratio(w[1:-3] + h)
    Fm, _ = tan_ratio(np.abs(w[1:-3] - h))
    np.testing.assert_allclose(dF[1:-3], (Fp - Fm) / (2 * h), rtol=1e-7)
    # continuity across the switch from the series (w < 0.25) to the closed form
    # (the series value below against the closed form sec^2 = 1 + w F^2 there)
    wl = w[-3]
    closed = (1 + wl * F[-3] ** 2 - F[-3]) / (2 * wl)
    assert abs(dF[-3] - closed) < 5e-15 and abs(dF[-1] - dF[-3]) < 1e-13
    # the pole: NaN at and beyond (pi/2)^2, never a wrapped tan
    F2, dF2 = tan_ratio(np.array([(np.pi / 2) ** 2 * (1 - 1e-9), (np.pi / 2) ** 2, 3.0, 9.0, 20.0]))
    assert np.isfinite(F2[0]) and F2[0] > 1e8 and np.isnan(F2[1:]).all() and np.isnan(dF2[1:]).all()


# ---------------------------------------------------------------------------- identity, limits
@pytest.mark.parametrize("name, config", FAMILY_CASES, ids=FAMILY_IDS)
def test_zero_coefficients_identity_with_jacobians(name, config):
    m0 = realistic(name, config).identity_like()
    q = np.r_[image_grid(SIZE, 16.0), [m0.centre]]
    out, dq, dth = m0.forward(q, jacobians=True)
    np.testing.assert_allclose(out, q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dq, np.broadcast_to(np.eye(2), dq.shape), atol=1e-15)
    np.testing.assert_allclose(dth[:, :, -2:], 0, atol=1e-12)
    assert_jac_close(dth, numdiff_theta(m0, "forward", q), 1e-7, 1e-7)


def test_fisheye_small_m_and_small_r_are_smooth():
    base = realistic("fisheye", dict(radial=3, tangential=True))
    q = np.r_[random_points(SIZE, 100, seed=5), [base.centre], base.centre + [[1e-9, 0.0], [0.0, -1e-7]]]
    ref = base.with_coeffs(np.r_[0.0, base.coeffs[1:]])
    _, dq0, dt0 = ref.forward(q, jacobians=True)
    assert np.all(dt0[:, :, 0] == 0)  # the map is even in m: stationary at m = 0
    for m in (1e-9, 1e-6, -1e-6):
        mod = base.with_coeffs(np.r_[m, base.coeffs[1:]])
        out, dq, dt = mod.forward(q, jacobians=True)
        np.testing.assert_allclose(out, ref.forward(q), rtol=0, atol=1e-9)
        np.testing.assert_allclose(dq, dq0, rtol=0, atol=1e-10)
        np.testing.assert_allclose(dt[:, :, 1:], dt0[:, :, 1:], rtol=0, atol=1e-7)
        # d/dm = x' 2 m s P^3 F'(w) -> 2 m (1/3) s P^3 x' S: linear in m near 0, from the series
        np.testing.assert_allclose(dt[:, :, 0] / m, _dm_over_m_at_zero(ref, q), rtol=1e-5, atol=1e-9)
    # the centre pixel itself maps to itself, with finite Jacobians (no 0/0)
    out, dq, dt = base.forward(base.centre[None], jacobians=True)
    np.testing.assert_allclose(out[0], base.centre, atol=1e-12)
    assert np.isfinite(dq).all() and np.isfinite(dt).all()
    assert_jac_close(dq, numdiff_points(base.forward, base.centre[None], h=1e-3), 1e-8, 1e-8)


def _dm_over_m_at_zero(model, q):
    """lim_{m->0} (d out/dm) / m = S x' (2/3) s P^3 with x' = x - T(x), s = |x'|^2 (P = theta/r)."""
    S = model.scale
    x = (q - model.centre) / S
    nk = model.config["radial"]
    k = model.coeffs[1:1 + nk]
    if model.config["tangential"]:
        p1, p2 = model.coeffs[-2:]
        X, Y = x[:, 0], x[:, 1]
        x = np.column_stack([X - p1 * (3 * X * X + Y * Y) - 2 * p2 * X * Y,
                             Y - 2 * p1 * X * Y - p2 * (X * X + 3 * Y * Y)])
    s = np.sum(x * x, axis=1)
    P = 1 + sum(ki * s ** (i + 1) for i, ki in enumerate(k))
    return S * x * (2.0 / 3.0 * s * P ** 3)[:, None]


def test_fisheye_map_is_even_in_m():
    fe = realistic("fisheye", dict(radial=2, tangential=True))
    neg = fe.with_coeffs(np.r_[-fe.coeffs[0], fe.coeffs[1:]])
    q = random_points(SIZE, 100)
    np.testing.assert_allclose(neg.undistort(q), fe.undistort(q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(neg.distort(q), fe.distort(q), rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------- the realistic lenses
def test_fisheye_realistic_lens_is_wide_and_inside_the_domain():
    for config in CONFIGS["fisheye"]:
        fe = realistic("fisheye", config)
        q = image_grid(SIZE, 2.0)
        assert fe.valid(q).all()
        a = field_angles(fe, corners())
        diag = a[0] + a[3]
        assert 115 < diag < 135, (config, diag)  # ~125 degrees over the diagonal
        assert field_angles(fe, q).max() < 70


@pytest.mark.parametrize("name, config", FAMILY_CASES, ids=FAMILY_IDS)
def test_round_trip_whole_image(name, config):
    m = realistic(name, config)
    q = image_grid(SIZE, 4.0)
    qu = m.undistort(q)
    assert np.isfinite(qu).all()
    np.testing.assert_allclose(m.distort(qu), q, rtol=0, atol=1e-9)
    qd = m.distort(q)
    assert np.isfinite(qd).all()
    np.testing.assert_allclose(m.undistort(qd), q, rtol=0, atol=1e-9)
    # the realistic lenses distort strongly (the polynomial-like rational num=2, den=0 least)
    assert np.max(np.abs(qu - q)) > 10


@pytest.mark.parametrize("name, config", ALL_CASES, ids=ALL_IDS)
def test_forward_xy_matches_forward(name, config):
    m = realistic(name, config)
    q = random_points(SIZE, 60, seed=11)
    out, dq, dth = m.forward(q, jacobians=True)
    qx, qy = q[:, 0].reshape(6, 10), q[:, 1].reshape(6, 10)  # any shape, as the refinement's (V, n)
    (ux, uy), (a, b, c, d), dt = m.forward_xy(qx, qy, 2)
    np.testing.assert_allclose(np.column_stack([ux.ravel(), uy.ravel()]), out, rtol=0, atol=1e-12)
    for e, (i, j) in zip((a, b, c, d), ((0, 0), (0, 1), (1, 0), (1, 1))):
        assert e.shape == (6, 10)
        np.testing.assert_allclose(e.ravel(), dq[:, i, j], rtol=0, atol=1e-12)
    assert dt.shape == (2, len(m.theta), 6, 10)
    np.testing.assert_allclose(dt.reshape(2, len(m.theta), -1).transpose(2, 0, 1), dth, rtol=1e-12, atol=1e-12)
    (vx, vy), dq1, none = m.forward_xy(qx, qy, 1)
    assert none is None and np.array_equal(vx, ux) and np.array_equal(vy, uy)
    for e1, e in zip(dq1, (a, b, c, d)):
        np.testing.assert_allclose(e1, e, rtol=0, atol=1e-15)
    no_values, _, dt2 = m.forward_xy(qx, qy, 2, values=False)
    if name != "opencv":  # the generic forward_xy always computes values
        assert no_values is None
    np.testing.assert_allclose(dt2, dt, rtol=0, atol=1e-15)
    (wx, wy), n1, n2 = m.forward_xy(qx, qy, 0)
    assert n1 is None and n2 is None and np.array_equal(wx, ux)
    _, dq2 = m.forward_dq(q)
    np.testing.assert_allclose(dq2, dq, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name, config", FAMILY_CASES, ids=FAMILY_IDS)
def test_jacobians_at_awkward_points(name, config):
    """The centre pixel, the image corners and (fisheye) the widest rays, against central differences."""
    m = realistic(name, config)
    q = np.r_[[m.centre], corners(), m.centre + [[0.3, -0.2], [-1e-3, 2e-3]], random_points(SIZE, 20, seed=4)]
    out, dq, dth = m.forward(q, jacobians=True)
    assert np.isfinite(out).all()
    assert_jac_close(dq, numdiff_points(m.forward, q, h=1e-3), 1e-7, 1e-7)
    assert_jac_close(dth, numdiff_theta(m, "forward", q, h_coeff=1e-7, h_centre=1e-3), 1e-6, 1e-6)


def test_json_round_trip_new_families():
    for name in ("rational", "fisheye"):
        for config in CONFIGS[name]:
            m = realistic(name, config)
            m2 = model_from_dict(json.loads(json.dumps(m.to_dict())))
            assert m2 == m and type(m2) is type(m)
            q = random_points(SIZE, 30)
            np.testing.assert_array_equal(m2.undistort(q), m.undistort(q))


# ---------------------------------------------------------------------------- validity domain
def test_fisheye_nan_beyond_ninety_degrees():
    c, S, m = np.array([320.0, 240.0]), 400.0, 2.0
    fe = FisheyeModel([m, -0.02, 0.0], centre=c, scale=S, radial=2)
    q = image_grid(SIZE, 4.0)
    x = (q - c) / S
    r = np.hypot(x[:, 0], x[:, 1])
    angle = m * r * (1 - 0.02 * r * r)
    inside = angle < np.pi / 2
    assert inside.any() and (~inside).sum() > 100  # the corners are beyond 90 degrees
    out, dq, dth = fe.forward(q, jacobians=True)
    assert np.isfinite(out[inside]).all() and np.isfinite(dq[inside]).all() and np.isfinite(dth[inside]).all()
    assert np.isnan(out[~inside]).all() and np.isnan(dq[~inside]).all() and np.isnan(dth[~inside]).all()
    np.testing.assert_array_equal(fe.valid(q), inside)
    (ux, uy), dqs, dts = fe.forward_xy(q[:, 0], q[:, 1], 2)
    assert np.isnan(ux[~inside]).all() and np.isnan(dqs[0][~inside]).all() and np.isnan(dts[:, :, ~inside]).all()
    # just inside, the ideal radius is huge but finite and on the ray's side (no wrapped tan)
    r_edge = (np.pi / 2 - 1e-6) / m
    q_edge = c + S * np.array([[r_edge, 0.0]])
    fe0 = fe.with_coeffs([m, 0.0, 0.0])
    assert fe0.forward(q_edge)[0, 0] - c[0] > 1e5
    assert np.isnan(fe0.forward(c + S * np.array([[np.pi / 2 / m, 0.0]]))).all()
    # every ideal point has a preimage inside the domain: the distort direction is finite everywhere
    qd = fe.distort(q)
    assert np.isfinite(qd).all() and fe.valid(qd).all()
    np.testing.assert_allclose(fe.undistort(qd), q, rtol=0, atol=1e-9)


def test_fisheye_distort_starts_inside_the_domain():
    """Ideal points whose own position is beyond 90 degrees (the default start of the shared Newton
    solver) still converge: the fisheye starts from its radial inverse."""
    fe = FisheyeModel([2.5, 0.03, -0.01, 0.002], centre=(320.0, 240.0), scale=400.0, radial=3)
    qi = np.array([[320.0 + 900.0, 240.0], [320.0, 240.0 - 2000.0], [320.0 + 40.0, 240.0 + 30.0]])
    assert np.isnan(fe.forward(qi)[:2]).all()
    info = fe.distort_info(qi)
    assert info.success
    np.testing.assert_allclose(fe.undistort(info.q), qi, rtol=0, atol=1e-9)


def _edge_points(fe, fraction, n=360):
    """Distorted points at ``fraction`` of the validity domain's edge, in ``n`` directions about
    the centre (the edge by bisection per direction)."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    u = np.column_stack([np.cos(a), np.sin(a)])
    lo, hi = np.zeros(n), np.full(n, 4.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        ok = fe.valid(fe.centre + fe.scale * mid[:, None] * u)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return fe.centre + fe.scale * (fraction * lo)[:, None] * u


# a fisheye whose tangential terms move the rays near 90 degrees: the radial start (which ignores
# them) lands beyond the domain for about half the directions
TANGENTIAL_WIDE = FisheyeModel([2.0, -0.02, 0.01, -0.008], centre=(320.0, 240.0), scale=400.0, radial=1,
                               tangential=True)


@pytest.mark.parametrize("fraction", [0.99, 0.999, 0.9999])
def test_fisheye_distort_converges_where_the_radial_start_is_beyond_the_domain(fraction):
    fe = TANGENTIAL_WIDE
    q = _edge_points(fe, fraction)
    t = fe.undistort(q)
    assert np.isfinite(t).all()
    assert (~fe.valid(fe._radial_start(t))).sum() > 100
    info = fe.distort_info(t)
    assert info.converged.all()
    np.testing.assert_allclose(info.q, q, rtol=0, atol=1e-8)


def test_fisheye_distort_start_is_checked_before_it_is_moved_inside():
    fe = TANGENTIAL_WIDE
    t = np.array([[400.0, 300.0]])
    for q0, words in ((np.zeros(2), "`q0` must have shape (N, 2)"), ("abc", "`q0` must be an (N, 2) array"),
                      (np.zeros((3, 2)), "`q0` has shape (3, 2), expected (1, 2)"),
                      (np.full((1, 2), np.inf), "`q0` has infinite coordinates")):
        with pytest.raises(InputError, match=re.escape(words)):
            fe.inverse_info(t, q0)


def test_newton_next_to_a_pole_is_not_taken_for_a_root():
    """Started at the domain's edge (the stretch of the map ~1e20 there), a point far from its root
    must not pass the stretch-relaxed convergence test: it converges to the root or is reported."""
    fe = TANGENTIAL_WIDE
    q = _edge_points(fe, 0.99)
    t = fe.undistort(q)
    start = _edge_points(fe, 1.0)
    assert fe.valid(start).all()
    info = invert(fe.forward_dq, t, start)
    ok = info.converged
    assert ok.sum() > len(q) // 2
    np.testing.assert_allclose(fe.forward(info.q[ok]), t[ok], rtol=1e-6, atol=0)
    np.testing.assert_allclose(info.q[ok], q[ok], rtol=0, atol=1e-8)


# ---------------------------------------------------------------------------- closed-form starts
def _pairs(model, step=4.0):
    q = image_grid(SIZE, step)
    return (q - model.centre) / model.scale, (model.undistort(q) - model.centre) / model.scale


@pytest.mark.parametrize("config", CONFIGS["rational"] + [dict(num=1, den=1, tangential=True, prism=False)],
                         ids=lambda c: "-".join(f"{k}{v}" for k, v in c.items()))
def test_rational_closed_form_recovers_coefficients(config):
    m = realistic("rational", config)
    x, y = _pairs(m)
    k = m.closed_form_coeffs(x, y)
    np.testing.assert_allclose(k, m.coeffs, rtol=0, atol=1e-9)
    if not (config["tangential"] or config["prism"]) or config["den"] == 0:
        # the plain linear form (denominator multiplied out, one solve) is already exact (no cross
        # term without tangential/prism terms, nor without a denominator)
        np.testing.assert_allclose(m.closed_form_coeffs(x, y, rounds=0, polish=0), m.coeffs, rtol=0, atol=1e-10)
    else:  # it is first order in the dropped cross term (T + P)(D - 1), not exact
        assert np.max(np.abs(m.closed_form_coeffs(x, y, rounds=0, polish=0) - m.coeffs)) > 1e-6
    q = image_grid(SIZE, 4.0)
    fitted = fit_closed_form(q, m.undistort(q), m.identity_like())
    np.testing.assert_allclose(fitted.undistort(q), m.undistort(q), rtol=0, atol=1e-8)


@pytest.mark.parametrize("config", CONFIGS["fisheye"] + [dict(radial=1, tangential=False)],
                         ids=lambda c: "-".join(f"{k}{v}" for k, v in c.items()))
def test_fisheye_closed_form_recovers_coefficients_including_m(config):
    m = realistic("fisheye", config)
    x, y = _pairs(m)
    k = m.closed_form_coeffs(x, y)
    np.testing.assert_allclose(k, m.coeffs, rtol=0, atol=1e-9)
    q = image_grid(SIZE, 4.0)
    fitted = fit_closed_form(q, m.undistort(q), m.identity_like())
    np.testing.assert_allclose(fitted.undistort(q), m.undistort(q), rtol=0, atol=1e-8)


def test_fisheye_closed_form_narrow_lens_gives_m_zero():
    """Pairs from the polynomial radial family (m = 0) are fitted with m = 0 exactly."""
    fe = FisheyeModel([0.0, 0.02, -0.004], centre=(320.0, 240.0), scale=400.0, radial=2)
    x, y = _pairs(fe)
    np.testing.assert_allclose(fe.closed_form_coeffs(x, y), fe.coeffs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("S", [200.0, 350.0, 400.0, 1000.0])
def test_fisheye_any_fixed_scale_reproduces_true_inverse_kb_lens(S):
    """A true inverse-KB lens of focal 350 px: with m = S/f and k_i = c_i m^2i the model is the same
    map for any fixed scale S (derivation in the module docstring); the closed form finds exactly
    that, and the fitted ideal image is the true one (no similarity or scale left over)."""
    c = np.array([322.4, 236.9])
    q = image_grid(SIZE, 4.0)
    q = q[np.hypot(*(q - c).T) > 0]
    truth = inverse_kb_truth(q, c, FISHEYE_F, FISHEYE_C)
    template = FisheyeModel(centre=c, scale=S, radial=4)
    fitted = fit_closed_form(q, truth, template)
    mm = S / FISHEYE_F
    expected = np.r_[mm, [ci * mm ** (2 * i + 2) for i, ci in enumerate(FISHEYE_C)]]
    np.testing.assert_allclose(fitted.coeffs, expected, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(fitted.undistort(q), truth, rtol=0, atol=1e-8)
    # truncated: a 3-term angle polynomial is not exact, m absorbs some of the missing term (its
    # focal S/m is 0.8% off), but the fit is the same for every S: the focal does not depend on it
    fit3 = fit_closed_form(q, truth, FisheyeModel(centre=c, scale=S, radial=3))
    assert np.max(np.abs(fit3.undistort(q) - truth)) < 0.05
    ref = fit_closed_form(q, truth, FisheyeModel(centre=c, scale=400.0, radial=3))
    assert abs(S / fit3.coeffs[0] / FISHEYE_F - 1) < 1e-2
    assert abs((S / fit3.coeffs[0]) / (400.0 / ref.coeffs[0]) - 1) < 1e-7


def test_fisheye_scale_does_not_change_the_fitted_map():
    """Fits with different fixed scales give one pixel map (the ideal image does not depend on S)."""
    c = np.array([322.4, 236.9])
    q = random_points(SIZE, 3000, seed=9)
    truth = inverse_kb_truth(q, c, FISHEYE_F, FISHEYE_C)
    maps = [fit_closed_form(q, truth, FisheyeModel(centre=c, scale=S, radial=2)).undistort(q)
            for S in (250.0, 400.0, 800.0)]
    np.testing.assert_allclose(maps[0], maps[1], rtol=0, atol=1e-7)
    np.testing.assert_allclose(maps[2], maps[1], rtol=0, atol=1e-7)


# ---------------------------------------------------------------------------- with the LM over the centre
@pytest.mark.parametrize("name, config", [("rational", dict(num=1, den=2, tangential=True, prism=False)),
                                          ("fisheye", dict(radial=3, tangential=True))])
def test_fit_pairs_recovers_the_centre(name, config):
    truth = realistic(name, config)
    q = image_grid(SIZE, 8.0)
    qp = truth.undistort(q)
    start = truth.identity_like().with_theta(np.r_[truth.identity_like().coeffs, truth.centre + [6.0, -4.0]])
    start = fit_closed_form(q, qp, start)
    fitted, res = fit_pairs(q, qp, start, image_size=SIZE)
    np.testing.assert_allclose(fitted.centre, truth.centre, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fitted.undistort(q), qp, rtol=0, atol=1e-6)


def test_fisheye_closed_form_start_is_inside_the_domain_on_noisy_pairs():
    """Noisy pairs reaching 89.8 degrees: the unconstrained best m would put 3 pairs beyond 90
    degrees; the start is finite at every pair (LM refuses a start with non-finite residuals)."""
    m = np.radians(89.8) / 0.982  # theta(1) = 0.982 at the corners
    fe = FisheyeModel([m, -0.02, 0.002], centre=(320.0, 240.0), scale=400.0, radial=2)
    q = image_grid(SIZE, 4.0)
    assert field_angles(fe, q).max() > 89.5
    qp = fe.undistort(q)
    q_noisy = q + np.random.default_rng(3).normal(0, 1.0, q.shape)
    start = fit_closed_form(q_noisy, qp, fe.identity_like())
    assert np.isfinite(start.undistort(q_noisy)).all()
    assert abs(start.coeffs[0] / m - 1) < 0.15  # noise in the regressor r' biases m up (~12% here)
    fitted, _ = fit_pairs(q_noisy, qp, start, image_size=SIZE)
    assert np.isfinite(fitted.undistort(q_noisy)).all()


# (truth's m, truth's radial order, template radial, tangential, minima the subsample's scan follows
# on all pairs; None: one ends beyond the domain, so the scan runs on all pairs)
SCAN_CASES = [(1.6, 3, 0, False, 1), (1.6, 3, 2, False, 1), (1.6, 3, 3, True, 1), (1.6, 3, 4, False, None),
              (2.2, 1, 3, False, 2)]


@pytest.mark.parametrize("m, truth_radial, radial, tangential, minima", SCAN_CASES)
def test_fisheye_closed_form_scan_on_a_subsample_finds_the_full_scans_solution(monkeypatch, m, truth_radial, radial,
                                                                               tangential, minima):
    """Many noisy pairs: the scan over m on every k-th pair, then down the grid on all pairs from
    each of its minima (one or two here), ends where the scan on all pairs does; when a minimum
    ends beyond the domain it falls back to the scan on all pairs (the start is the same, only
    cheaper)."""
    import lenscal.models.fisheye as fisheye_module
    coeffs = [m, -0.05, 0.01, -0.002] if truth_radial == 3 else [m, -0.03]
    truth = FisheyeModel(coeffs, centre=(321.0, 238.0), scale=400.0, radial=truth_radial)
    q = random_points(SIZE, 16000, seed=4)
    rng = np.random.default_rng(5)
    qp = truth.undistort(q) + rng.normal(0, 0.5, q.shape)
    template = FisheyeModel(centre=(324.0, 236.0), scale=380.0, radial=radial, tangential=tangential)
    assert len(q) > 4 * fisheye_module.SCAN_PAIRS
    taken = []
    scan = fisheye_module._scan_subsampled

    def spy(*args):
        out = scan(*args)
        taken.append(None if out[0] is None else len(out[1]))
        return out
    monkeypatch.setattr(fisheye_module, "_scan_subsampled", spy)
    fast = fit_closed_form(q, qp, template)
    assert taken == [minima]  # the path this case is meant to exercise
    monkeypatch.setattr(fisheye_module, "SCAN_PAIRS", 10 ** 9)
    full = fit_closed_form(q, qp, template)
    assert taken[1:] == [None]  # no subsample: the full scan
    np.testing.assert_allclose(fast.coeffs, full.coeffs, rtol=1e-12, atol=1e-12)
