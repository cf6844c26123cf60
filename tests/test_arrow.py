"""ArrowNormal: an arrow-shaped normal matrix kept by its blocks (lenscal.estimation.arrow)."""
import numpy as np
import pytest

from lenscal.estimation.arrow import ArrowNormal
from lenscal.estimation.lm import arrow_inverse_columns, solve_arrow


def _arrow(ng=4, block=6, V=7, seed=0):
    rng = np.random.default_rng(seed)
    n = ng + block * V
    J = np.zeros((V * 15, n))
    J[:, :ng] = rng.normal(size=(V * 15, ng))
    for j in range(V):
        J[15 * j:15 * (j + 1), ng + block * j: ng + block * (j + 1)] = rng.normal(size=(15, block))
    A = J.T @ J
    return ArrowNormal.from_dense(A, ng, block), A, rng


def test_blocks_round_trip_and_products():
    arrow, A, rng = _arrow()
    np.testing.assert_array_equal(arrow.toarray(), A)
    np.testing.assert_array_equal(np.asarray(arrow), A)
    assert arrow.shape == A.shape and len(arrow) == len(A)
    np.testing.assert_array_equal(arrow.diagonal(), np.diag(A))
    x = rng.normal(size=len(A))
    np.testing.assert_allclose(arrow @ x, A @ x, rtol=1e-12, atol=1e-12)
    d = rng.uniform(0.5, 2.0, len(A))
    np.testing.assert_allclose(arrow.damped(d).toarray(), A + np.diag(d), rtol=1e-15)
    np.testing.assert_array_equal(arrow.toarray(), A)  # damping made a new matrix


def test_solve_schur_and_inverse_columns_match_dense_algebra():
    arrow, A, rng = _arrow()
    b = rng.normal(size=len(A))
    np.testing.assert_allclose(arrow.solve(b), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(solve_arrow(arrow, b, 4, 6), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    Ai = np.linalg.inv(A)
    np.testing.assert_allclose(arrow.schur(), np.linalg.inv(Ai[:4, :4]), rtol=1e-9)
    np.testing.assert_allclose(arrow.inverse_columns(), Ai[:, :4], rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(arrow_inverse_columns(arrow, 4, 6), Ai[:, :4], rtol=1e-9, atol=1e-13)


def test_singular_is_none():
    arrow, A, rng = _arrow()
    D = arrow.D.copy()
    D[2] = 0.0  # a view whose pose is not determined at all
    bad = ArrowNormal(arrow.G, arrow.C, D)
    assert bad.solve(rng.normal(size=len(A))) is None
    assert bad.inverse_columns() is None


def test_rows_on_the_global_unknowns_only():
    arrow, A, rng = _arrow()
    E = np.zeros((2, len(A)))
    E[:, :4] = rng.normal(size=(2, 4))
    r, w = rng.normal(size=2), np.array([0.5, 2.0])
    g = np.zeros(len(A))
    arrow.add_rows(E, g, r, w)
    np.testing.assert_allclose(arrow.toarray(), A + (E.T * w) @ E, rtol=1e-13)
    np.testing.assert_allclose(g, (E.T * w) @ r, rtol=1e-13)
    E[0, 10] = 1.0
    with pytest.raises(ValueError):
        arrow.add_rows(E, g, r)


def test_refinement_by_blocks_equals_the_dense_one(monkeypatch):
    """refine_full with the normal matrix kept by its blocks (forced on a small problem) gives the
    dense path's fit and uncertainty."""
    import lenscal.methods.refine as refine_module
    from lenscal.evaluation.synthetic import simulate
    from lenscal.methods import calibrate
    sim = simulate("hard", 0.3, rng=2, n_train=8)
    dense = calibrate(sim.train, method="hmldc", radial=2, outliers="keep")
    monkeypatch.setattr(refine_module, "ARROW_MIN_UNKNOWNS", 0)
    by_blocks = calibrate(sim.train, method="hmldc", radial=2, outliers="keep")
    np.testing.assert_allclose(by_blocks.distortion.theta, dense.distortion.theta, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(by_blocks.camera_matrix, dense.camera_matrix, rtol=1e-9)
    for key in ("uncertainty", "uncertainty_view_noise", "uncertainty_view_cluster"):
        np.testing.assert_allclose(by_blocks.diagnostics["refine"][key]["std"], dense.diagnostics["refine"][key]["std"],
                                   rtol=1e-6)
    np.testing.assert_allclose(by_blocks.diagnostics["field_uncertainty"]["rms_px"],
                               dense.diagnostics["field_uncertainty"]["rms_px"], rtol=1e-6)


def test_inverse_columns_of_a_dense_arrow():
    """arrow_inverse_columns of a dense arrow-shaped matrix: by the blocks from ``min_size``
    unknowns, densely below, and densely when ``ng`` does not split it into blocks."""
    _, A, _ = _arrow(ng=5, V=40)
    Ai = np.linalg.inv(A)
    for min_size in (0, 10_000):
        np.testing.assert_allclose(arrow_inverse_columns(A, 5, 6, min_size=min_size), Ai[:, :5], rtol=1e-9,
                                   atol=1e-12 * np.abs(Ai[:, :5]).max())
    np.testing.assert_allclose(arrow_inverse_columns(A, 6, 6, min_size=0), Ai[:, :6], rtol=1e-9, atol=1e-12)
