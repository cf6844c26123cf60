"""The uncertainty of the distortion field (issue "Trust", item 2): the fit's covariance
propagated to the ideal image up to a homography (lenscal.uncertainty, Calibration.field_std,
diagnostics["field_uncertainty"]), checked for its gauge, against finite differences of the field
error itself, and by a small Monte Carlo against the measured field error."""
import numpy as np
import pytest

from lenscal import Calibration, InputError
from lenscal.evaluation import field_error
from lenscal.evaluation.synthetic import simulate
from lenscal.methods import calibrate
from lenscal.models import PolynomialModel
from lenscal.uncertainty import (GRID, field_std, gauge_free_jacobian, homography_tangent,
                                 image_grid, theta_covariance)

SIZE = (640, 480)


def hard_model():
    return PolynomialModel([-0.3, -0.045, -0.005, -0.00025], centre=(305.0, 257.0), scale=750.0, radial=2,
                           tangential=True)


@pytest.fixture(scope="module")
def fitted():
    s = simulate("hard", 0.5, rng=0)
    return s, calibrate(s.train, method="hmldc", radial=2)


def test_a_pure_homography_perturbation_gives_zero():
    m = hard_model()
    grid = image_grid(SIZE, *GRID)
    u = m.undistort(grid)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 3))
    # a Jacobian whose every column is a homography's displacement of the ideal points
    J = homography_tangent(u) @ a
    T = homography_tangent(u)
    coef = np.linalg.lstsq(T.reshape(-1, 8), J.reshape(-1, 3), rcond=None)[0]
    assert np.abs(J - T @ coef).max() < 1e-9 * np.abs(J).max()
    # the tangent space does not depend on the normalisation it is built on
    T2 = homography_tangent(u, (np.array([0.0, 0.0]), 1000.0)).reshape(-1, 8)
    P1 = T.reshape(-1, 8) @ np.linalg.pinv(T.reshape(-1, 8))
    P2 = T2 @ np.linalg.pinv(T2)
    assert np.abs(P1 - P2).max() < 1e-8
    # and the model's own gauge-free Jacobian is orthogonal to it over the gauge grid
    Jt = gauge_free_jacobian(m, grid, grid)
    assert np.abs(T.reshape(-1, 8).T @ Jt.reshape(-1, Jt.shape[2])).max() < 1e-6 * np.abs(Jt).max() * len(grid)


class _HomographyOfPolynomial:
    """A map whose parameters are a homography applied after the hard lens's undistortion:
    ``U(q; a) = H(a) U_hard(q)``, ``H(a) = I + [a, 0]`` (8 parameters): every parameter is gauge."""

    def __init__(self, a):
        self.a, self.base = np.asarray(a, float), hard_model()

    def undistort(self, q, jacobians=False):
        u0 = self.base.undistort(q)
        H = np.eye(3) + np.append(self.a, 0.0).reshape(3, 3)
        x = np.column_stack([u0, np.ones(len(u0))]) @ H.T
        u = x[:, :2] / x[:, 2:]
        if not jacobians:
            return u
        J = np.empty((len(u), 2, 8))
        for k in range(8):
            a = self.a.copy()
            a[k] += 1e-7
            J[:, :, k] = (_HomographyOfPolynomial(a).undistort(q) - u) / 1e-7
        return u, None, J


def test_a_model_perturbation_that_is_a_homography_gives_zero_field_std():
    m = _HomographyOfPolynomial(np.zeros(8))
    grid = image_grid(SIZE, *GRID)
    cov = np.diag(np.full(8, 1e-4))
    _, _, J = m.undistort(grid, jacobians=True)
    raw = np.sqrt(np.einsum("nik,kl,nil->n", J, cov, J))
    s = field_std(m, cov, image_grid(SIZE, 11, 9), gauge=grid)
    assert raw.max() > 1 and np.abs(s).max() < 1e-5 * raw.max()


def test_a_covariance_along_a_homography_gives_zero_field_std():
    """The centre of a zero-coefficient model moves no pixel: an uncertain centre alone gives zero."""
    m = hard_model().identity_like()
    cov = np.zeros((6, 6))
    cov[4:, 4:] = np.eye(2) * 25.0  # 5 px on the centre of the identity map: nothing moves
    s = field_std(m, cov, image_grid(SIZE, 9, 7), gauge=image_grid(SIZE, *GRID))
    assert np.abs(s).max() < 1e-9


@pytest.mark.parametrize("k", range(6))
def test_the_propagated_jacobian_matches_finite_differences_of_the_field_error(k):
    """The column k of ``Jt`` over the grid is the field error's residual (field.py's own
    definition: best homography removed) of a small step along theta_k, divided by the step."""
    m = hard_model()
    grid = image_grid(SIZE, *GRID)
    Jt = gauge_free_jacobian(m, grid, grid)
    # steps large enough for cv2.findHomography's precision (~1e-8 px), small enough to stay linear
    h = [1e-3, 1e-3, 1e-3, 1e-3, 0.1, 0.1][k]
    theta = m.theta.copy()
    theta[k] += h
    res = field_error(m.with_theta(theta), m, SIZE)["residual"] / h
    assert np.abs(res - Jt[:, :, k]).max() < 5e-3 * np.abs(Jt[:, :, k]).max()


def test_shapes_units_and_the_summary(fitted):
    s, c = fitted
    fu = c.diagnostics["field_uncertainty"]
    assert set(fu) >= {"rms_px", "max_px", "board_rms_px", "note", "seconds"}
    assert fu["note"] == "covers noise, not model error"
    grid = image_grid(SIZE, *GRID)
    std = c.field_std(grid)
    assert std.shape == (len(grid),) and np.all(np.isfinite(std)) and np.all(std > 0)
    assert fu["rms_px"] == pytest.approx(float(np.sqrt(np.mean(std ** 2))), rel=1e-9)
    assert fu["max_px"] == pytest.approx(float(std.max()), rel=1e-9)
    assert 0 < fu["board_rms_px"] < fu["rms_px"] < fu["max_px"]  # best known where the boards were
    # px and linear in the noise: a covariance four times larger doubles every std
    cov = c.theta_covariances()
    assert cov.shape == (2, 6, 6)  # independent per-view noise, views as clusters
    assert np.allclose(field_std(c.distortion, 4 * cov, grid, gauge=grid), 2 * std)
    one = [field_std(c.distortion, C, grid, gauge=grid) for C in cov]
    assert np.array_equal(std, np.fmax(*one))  # the larger of the two, per pixel
    # the JSON round trip keeps it exactly
    c2 = Calibration.from_dict(c.to_dict())
    assert np.array_equal(c2.field_std(grid), std)
    # any points, any gauge
    assert c.field_std(grid[:5], gauge=grid[::3]).shape == (5,)
    with pytest.raises(InputError, match=r"\(N, 2\)"):
        c.field_std(np.zeros(4))
    # cheap: well under 10 % of the calibration
    assert fu["seconds"] < 0.1 * c.diagnostics["seconds"] + 0.01


def test_the_covariance_is_on_the_final_model_scale(fitted):
    """The polynomial is re-expressed on the focal length after the fit: its covariance (and so
    the field std) must follow, a field independent of the parameterisation."""
    _, c = fitted
    m = c.distortion
    fit_scale = c.diagnostics["distortion_fit"]["scale_during_fit"]
    other = m.rescaled(fit_scale)
    f = fit_scale / m.scale[0]
    grid = image_grid(SIZE, *GRID)
    for k, cov in zip(("uncertainty_view_noise", "uncertainty_view_cluster"), c.theta_covariances()):
        u = dict(c.diagnostics["distortion_fit"][k])
        u["std"] = [sd * (f ** (2 * int(n[1:])) if n[0] == "k" else f if n[0] == "p" else 1.0)
                    for sd, n in zip(u["std"], u["names"])]
        a = field_std(m, cov, grid, gauge=grid)
        b = field_std(other, theta_covariance(other, u), grid, gauge=grid)
        assert np.allclose(a, b, rtol=1e-6), k


def test_without_a_covariance_there_is_no_field_uncertainty():
    s = simulate("hard", 0.1, rng=0, n_train=6)
    c = calibrate(s.train, method="fccm")
    assert "field_uncertainty" not in c.diagnostics
    with pytest.raises(InputError, match="no covariance"):
        c.field_std(image_grid(SIZE, 3, 3))


def test_theta_covariance_rejects_a_foreign_parameter():
    m = hard_model()
    with pytest.raises(InputError, match="b1"):
        theta_covariance(m, {"names": ["b1"], "std": [1.0], "correlation": [[1.0]]})
    C = theta_covariance(m, {"names": ["k1", "u0"], "std": [0.1, 2.0], "correlation": [[1, 0.5], [0.5, 1]]})
    assert C[0, 0] == pytest.approx(0.01) and C[0, 4] == pytest.approx(0.1) and C[5, 5] == 0


TRUE_MODEL = {"hard": {"radial": 2}, "soft": {"radial": 1, "tangential": False}}  # each lens's own model


@pytest.mark.parametrize("level", ["hard", "soft"])
def test_monte_carlo_predicted_matches_measured_field_error(level):
    """The issue's target: ``simulate(level, 0.5, rng=seed)`` (8 training views to stay fast; the
    benchmark runs the full 15 and the default model choice), the lens's own model forced (noise
    only: the prediction covers no model error), 16 seeds. Predicted RMS over the 33 x 25 grid vs
    the measured field error against the truth (same grid, same homography gauge): the mean-square
    per-seed ratio ``1 / sqrt(mean((measured / predicted)^2))`` and the ratio of the mean prediction
    to the RMS measurement must both lie in [0.75, 1.33]. (The plain mean of per-seed
    predicted / measured is biased upwards, E[1/x] > 1/E[x]: a seed's field error has few degrees
    of freedom.) Without the gauge removed, the raw propagation is far outside the band."""
    grid = image_grid(SIZE, *GRID)
    pred, meas, raw = [], [], []
    for seed in range(16):
        s = simulate(level, 0.5, rng=seed, n_train=8, n_test=0)
        c = calibrate(s.train, method="hmldc", **TRUE_MODEL[level])
        pred.append(c.diagnostics["field_uncertainty"]["rms_px"])
        meas.append(field_error(c.distortion, s.camera.distortion, SIZE)["rms"])
        _, _, J = c.distortion.undistort(grid, jacobians=True)
        C = J @ c.theta_covariance() @ J.transpose(0, 2, 1)
        raw.append(float(np.sqrt(np.mean(C[:, 0, 0] + C[:, 1, 1]))))
    pred, meas = np.array(pred), np.array(meas)
    per_seed = 1 / np.sqrt(np.mean((meas / pred) ** 2))
    pooled = np.mean(pred) / np.sqrt(np.mean(meas ** 2))
    assert 0.75 <= per_seed <= 1.33 and 0.75 <= pooled <= 1.33, (per_seed, pooled, pred, meas)
    assert np.mean(raw) / np.sqrt(np.mean(meas ** 2)) > 3


def test_a_degenerate_covariance_is_reported_not_a_number(fitted, monkeypatch):
    """When the covariance cannot be propagated, diagnostics.field_uncertainty holds None and the
    reason; the CLI line says so."""
    from lenscal.methods.common import add_field_uncertainty
    from lenscal.uncertainty import summary_line
    s, c = fitted
    bad = Calibration.from_dict(c.to_dict())
    for k in ("uncertainty_view_noise", "uncertainty_view_cluster"):
        u = bad.diagnostics["distortion_fit"][k]
        u["std"] = [float("nan")] * len(u["std"])
    add_field_uncertainty(bad, s.train)
    fu = bad.diagnostics["field_uncertainty"]
    assert fu["rms_px"] is None and "not finite" in fu["unavailable"]
    assert summary_line(fu).startswith("field uncertainty: not available (the fit's covariance")
    assert "not available (the method gives no covariance" in summary_line(None)


def _bent(sim0, amp, white, seed):
    """The simulation's corners plus, per view, a random quadratic bend over the board (``amp`` px:
    errors correlated within the view, which no pose absorbs) and white noise (``white`` px)."""
    from lenscal.observations import Observations, View
    b = sim0.train.board
    s, t = (g.ravel() for g in np.meshgrid(np.linspace(-1, 1, b.cols), np.linspace(-1, 1, b.rows)))
    rng = np.random.default_rng(seed)
    views = []
    for v in sim0.train.views:
        a = rng.normal(0, amp, (2, 3))
        d = np.column_stack([a[k, 0] * s * s + a[k, 1] * t * t + a[k, 2] * s * t for k in range(2)])
        views.append(View(v.name, v.corners + d + rng.normal(0, white, v.corners.shape)))
    return Observations(sim0.train.image_size, b, views)


def test_errors_correlated_within_a_view_are_counted():
    """Real residuals of neighbouring corners correlate (0.1-0.8): the covariance with the views as
    clusters must see it, the independent-noise one cannot. White noise: the two agree; a bend per
    view (0.5 px): the clustered prediction is many times larger and near the measured field error,
    and field_std takes it."""
    sim0 = simulate("hard", 0.0, rng=3, n_train=10, n_test=0)
    grid = image_grid(SIZE, *GRID)
    for amp, white in ((0.0, 0.3), (0.5, 0.1)):
        c = calibrate(_bent(sim0, amp, white, 0), method="hmldc", radial=2)
        indep, clustered = [np.sqrt(np.mean(field_std(c.distortion, C, grid, gauge=grid) ** 2))
                            for C in c.theta_covariances()]
        measured = field_error(c.distortion, sim0.camera.distortion, SIZE)["rms"]
        if amp == 0:
            assert 0.7 < clustered / indep < 1.4
        else:
            assert clustered > 4 * indep
            assert 0.5 < c.diagnostics["field_uncertainty"]["rms_px"] / measured < 2, (indep, clustered, measured)


@pytest.mark.parametrize("k", [0, 1, 4])
def test_captured_jacobian_is_where_the_perturbed_model_puts_the_ray(k):
    """``captured=True``: the ideal-point change carried back through the model's distortion. By
    finite differences: the perturbed model's ideal points mapped onto the model's by the best
    homography, then distorted by the model: their distance from the pixels over the step."""
    from lenscal.estimation.pinhole import apply_homography, fit_homography
    m = hard_model()
    grid = image_grid(SIZE, *GRID)
    Jc = gauge_free_jacobian(m, grid, grid, captured=True)
    h = [1e-3, 1e-3, 1e-3, 1e-3, 0.1, 0.1][k]
    theta = m.theta.copy()
    theta[k] += h
    mp = m.with_theta(theta)
    A = fit_homography(mp.undistort(grid), m.undistort(grid))
    res = (m.distort(apply_homography(A, mp.undistort(grid)), q0=grid) - grid) / h
    assert np.abs(res - Jc[:, :, k]).max() < 5e-3 * np.abs(Jc[:, :, k]).max()
    # on this barrel lens the image is compressed towards its corners: the same ideal change is
    # fewer captured pixels there
    J = gauge_free_jacobian(m, grid, grid)
    corner = np.argmax(np.hypot(*(grid - m.centre).T))
    assert np.linalg.norm(Jc[corner, :, k]) < np.linalg.norm(J[corner, :, k])


def test_the_summary_warns_when_the_noise_leaves_the_image_corners_undecided(fitted):
    from lenscal.uncertainty import EXTRAPOLATION_WARN_PX, extrapolation_warning, summary_line
    _, c = fitted
    fu = c.diagnostics["field_uncertainty"]
    grid = image_grid(SIZE, *GRID)
    sc = c.field_std(grid, captured=True)
    assert fu["captured_rms_px"] == pytest.approx(float(np.sqrt(np.mean(sc ** 2))), rel=1e-9)
    assert fu["captured_max_px"] == pytest.approx(float(sc.max()), rel=1e-9)
    assert "captured image" in summary_line(fu)
    assert fu["captured_rms_px"] < EXTRAPOLATION_WARN_PX and extrapolation_warning(fu) is None
    assert not any("do not decide" in w for w in c.diagnostics.get("warnings", []))
    w = extrapolation_warning(dict(fu, captured_rms_px=27.5, captured_max_px=37.1))
    assert "27.5 px RMS" in w and "37 px" in w and "corners and edges" in w
