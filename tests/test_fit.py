"""Closed forms of lenscal.methods.fit (eq. 15) against a direct least-squares solve."""
import numpy as np
import pytest

from lenscal.models import OpenCVModel, PolynomialModel
from lenscal.methods.fit import fit_closed_form


def _pairs(model, rng, n=400):
    """Distorted points over the image and their exact images under ``model``'s closed form."""
    src = np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)])
    return src, model.forward(src)


@pytest.mark.parametrize("config", [dict(radial=2, tangential=True, prism=False),
                                    dict(radial=4, tangential=True, prism=True),
                                    dict(radial=1, tangential=False, prism=False)])
def test_polynomial_closed_form_is_the_least_squares_solution(config):
    rng = np.random.default_rng(2)
    P = config["radial"] + 2 * config["tangential"] + 2 * config["prism"]
    truth = PolynomialModel(rng.normal(scale=0.01, size=P), centre=(310.0, 250.0), scale=(400.0, 400.0), **config)
    src, dst = _pairs(truth, rng)
    template = truth.with_coeffs(np.zeros(P))
    # exact pairs: the coefficients themselves
    np.testing.assert_allclose(fit_closed_form(src, dst, template).coeffs, truth.coeffs, rtol=1e-9, atol=1e-12)
    # noisy pairs, some missing: the least-squares solution of the design matrix
    noisy = dst + rng.normal(scale=0.5, size=dst.shape)
    noisy[:7] = np.nan
    ok = np.isfinite(noisy[:, 0])
    x = (src[ok] - template.centre) / template.scale
    _, _, B = template.delta(x)  # (n, 2, P): dst = c + S (x - B k)
    k_ref = np.linalg.lstsq(-B.reshape(-1, P), ((noisy[ok] - template.centre) / template.scale - x).ravel(),
                            rcond=None)[0]
    np.testing.assert_allclose(fit_closed_form(src, noisy, template).coeffs, k_ref, rtol=1e-9, atol=1e-13)


def test_opencv_closed_form_is_exact_on_its_own_pairs():
    rng = np.random.default_rng(3)
    truth = OpenCVModel([-0.2, 0.05, 1e-3, -2e-3, 0.01], centre=(320.0, 240.0), scale=(500.0, 500.0), n=5)
    ideal = np.column_stack([rng.uniform(50, 590, 300), rng.uniform(50, 430, 300)])
    distorted = truth.forward(ideal)
    fit = fit_closed_form(distorted, ideal, truth.with_coeffs(np.zeros(5)))
    np.testing.assert_allclose(fit.coeffs, truth.coeffs, rtol=1e-8, atol=1e-12)


def test_ill_conditioned_closed_form_falls_back_to_svd():
    """Points on a thin annulus make k1 and k2 nearly collinear (cond 1.5e8): the solve must still
    be the least-squares minimiser (the SVD fallback); Cholesky with one refinement step would
    leave the residual 4e-7 relative above it here."""
    rng = np.random.default_rng(4)
    a = rng.uniform(0, 2 * np.pi, 300)
    rad = 200.0 + rng.uniform(0, 1e-5, 300)
    src = np.column_stack([320 + rad * np.cos(a), 240 + rad * np.sin(a)])
    template = PolynomialModel(np.zeros(2), centre=(320.0, 240.0), scale=(400.0, 400.0), radial=2,
                               tangential=False, prism=False)
    dst = src + rng.normal(scale=0.3, size=src.shape)
    x = (src - template.centre) / template.scale
    _, _, B = template.delta(x)
    A = -B.reshape(-1, 2)
    b = ((dst - template.centre) / template.scale - x).ravel()
    k_ref = np.linalg.lstsq(A, b, rcond=None)[0]
    k = fit_closed_form(src, dst, template).coeffs
    cost = lambda k: float(np.sum((A @ k - b) ** 2))
    assert np.linalg.cond(A) > 1e8
    assert cost(k) <= cost(k_ref) * (1 + 1e-9)


def test_fit_pairs_holds_named_coefficients_and_penalises_their_size():
    """``hold`` keeps the named coefficients at the start's values; ``ridge_px`` trades a
    coefficient of magnitude k for ridge_px * k px RMS: the rational terms that only cancel each
    other (pairs from a 5-coefficient lens, fitted with 8) stay small, the fit stays exact."""
    from lenscal.errors import InputError
    from lenscal.methods.fit import fit_pairs
    rng = np.random.default_rng(3)
    truth = OpenCVModel([-0.2, 0.05, 0.001, -0.0005, 0.01], centre=(320.0, 240.0), scale=(500.0, 500.0))
    q_p = np.column_stack([rng.uniform(0, 640, 600), rng.uniform(0, 480, 600)])
    q_d = truth.forward(q_p)
    start = OpenCVModel([0, 0, 0, 0, 0, 0.3, 0, 0], centre=(320.0, 240.0), scale=(500.0, 500.0), n=8)
    held, _ = fit_pairs(q_d, q_p, start, fix_centre=True, hold=("k4", "k5", "k6"))
    np.testing.assert_array_equal(held.coeffs[5:], [0.3, 0, 0])
    free, _ = fit_pairs(q_d, q_p, start, fix_centre=True, max_iter=300)
    ridged, _ = fit_pairs(q_d, q_p, start, fix_centre=True, max_iter=300, ridge_px=1e-5)
    for m in (free, ridged):
        assert np.abs(m.forward(q_p) - q_d).max() < 1e-3
    # the cancelling numerator/denominator pair is shrunk (free: |k4| 0.24, penalised: 0.10)
    assert np.abs(ridged.coeffs).max() < 0.5 * np.abs(free.coeffs).max()
    with pytest.raises(InputError, match="cannot hold tauX"):
        fit_pairs(q_d, q_p, start, hold=("tauX",))
    with pytest.raises(InputError, match="ridge_px"):
        fit_pairs(q_d, q_p, start, ridge_px=-1.0)
