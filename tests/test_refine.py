"""The full refinement's vectorised residual and Jacobian (lenscal.methods.refine._PaddedProblem): against
an independent per-view evaluation, finite differences, and dense normal equations; and the
default (first-order) refinement against the exact-transfer one."""
import numpy as np
import pytest

from lenscal.models import PolynomialModel
from lenscal.methods.fit import _FirstOrderTransfer
from lenscal.estimation.pinhole import project
from lenscal.methods.refine import _PaddedProblem, refine_full
from lenscal.evaluation.synthetic import simulate

SIZE = (640, 480)


def _problem(missing):
    """Three views of the hard lens, board cut to 10 x 10 corners (a fifth of them missing in two
    views when ``missing``); the model and pinhole slightly off the truth (residuals of about a
    pixel: the size the first-order transfer is made for)."""
    sim = simulate("hard", 0.3, rng=4)
    rows, cols = sim.train.board.rows, sim.train.board.cols
    keep = (np.arange(rows)[:, None] % 3 == 0) & (np.arange(cols)[None, :] % 4 == 0)
    idx = np.flatnonzero(keep.ravel())
    p3 = sim.train.board.object_points()[idx]
    rng = np.random.default_rng(0)
    q_views = []
    for j in range(3):
        q = sim.train.views[j].corners[idx].copy()
        if missing and j > 0:
            q[rng.random(len(q)) < 0.2] = np.nan
        q_views.append(q)
    truth = sim.camera.distortion
    m = PolynomialModel(truth.coeffs + 2e-4, centre=truth.centre + [0.5, -0.3], scale=truth.scale,
                        radial=2, tangential=True, prism=False)
    K = sim.camera.K.copy()
    K[0, 0] += 0.5
    K[1, 2] -= 0.3
    rv = np.array([sim.views[j]["rvec"] for j in range(3)]) + 1e-4
    tv = np.array([sim.views[j]["tvec"] for j in range(3)]) + 0.05
    return q_views, p3, m, K, rv, tv


@pytest.fixture(scope="module")
def problem():
    return _problem(True)


def _residual(prob, K, m, rv, tv):
    tr = prob.transfer(m)
    st = prob.project(K, rv, tv, tr)
    return tr, st, prob.compact(st["r"])


def test_residual_matches_a_per_view_evaluation(problem):
    q_views, p3, m, K, rv, tv = problem
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    prob = _PaddedProblem(q_views, p3, masks, m.centre)
    _, _, r = _residual(prob, K, m, rv, tv)
    ref = []
    for j, (q, ok) in enumerate(zip(q_views, masks)):
        tr = _FirstOrderTransfer(m, q[ok])
        ref.append(tr.residual(project(p3[ok], K, rv[j], tv[j])))
    np.testing.assert_allclose(r, np.concatenate(ref).ravel(), rtol=1e-10, atol=1e-9)
    assert len(r) == 2 * sum(ok.sum() for ok in masks)


@pytest.mark.parametrize("missing", [False, True])
def test_jacobian_by_finite_differences(missing):
    q_views, p3, m, K, rv, tv = _problem(missing)
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    prob = _PaddedProblem(q_views, p3, masks, m.centre)
    assert prob.full == (not missing)
    P = len(m.theta)
    tr, st, r = _residual(prob, K, m, rv, tv)
    J = prob.jacobian(K, rv, m, np.eye(P), tr, st, None).toarray()
    assert J.shape == (len(r), 4 + P + 18)

    def at(x):
        Kx = np.array([[x[0], 0, x[2]], [0, x[1], x[3]], [0, 0, 1.0]])
        mx = m.with_theta(x[4:4 + P])
        pz = x[4 + P:].reshape(3, 6)
        return _residual(prob, Kx, mx, pz[:, :3], pz[:, 3:])[2]

    x0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], m.theta, np.column_stack([rv, tv]).ravel()])
    for i in range(len(x0)):
        h = 1e-6 * max(1.0, abs(x0[i]))
        e = np.zeros_like(x0)
        e[i] = h
        fd = (at(x0 + e) - at(x0 - e)) / (2 * h)
        # K and pose columns exact; the distortion columns take dU/dtheta at q_obs + r, which
        # drops a term in r^2 (2e-4 of the column's largest entry here, ~1 px residuals)
        rel = 1e-3 if 4 <= i < 4 + P else 1e-7
        np.testing.assert_allclose(J[:, i], fd, atol=rel * np.max(np.abs(fd)) + 1e-9, err_msg=f"column {i}")


def test_normal_equations_match_the_dense_jacobian(problem):
    q_views, p3, m, K, rv, tv = problem
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    prob = _PaddedProblem(q_views, p3, masks, m.centre)
    P = len(m.theta)
    tr, st, r = _residual(prob, K, m, rv, tv)
    rng = np.random.default_rng(1)
    extra = rng.normal(size=(2, 4 + P + 18))
    re = rng.normal(size=2)
    Jp = prob.jacobian(K, rv, m, rng.normal(size=(P, P)), tr, st, extra)
    Jd = Jp.toarray()
    assert Jp.shape == Jd.shape
    rr = np.concatenate([r, re])
    for w in (None, rng.uniform(0.1, 1.0, len(rr))):
        A, g = Jp.normal(rr, w)
        ww = np.ones(len(rr)) if w is None else w
        np.testing.assert_allclose(A, (Jd.T * ww) @ Jd, rtol=1e-11, atol=1e-9 * np.abs(A).max())
        np.testing.assert_allclose(g, (Jd.T * ww) @ rr, rtol=1e-11, atol=1e-9 * np.abs(g).max())


def test_first_order_and_exact_refinements_agree():
    """The default first-order transfer and the exact distorted-image residual reach the same
    calibration: at sigma = 0.5 px the two fitted fields differ by 2e-4 px RMS (the field error
    against the truth is 0.13 px) and the costs by 1e-5 relative (the transfer drops terms in r^2)."""
    from lenscal.evaluation import field_error
    from lenscal.methods import hmldc
    sim = simulate("hard", 0.5, rng=2)
    c = hmldc(sim.train)
    rv = np.array([c.poses[n]["rvec"] for n in sim.train.names])
    tv = np.array([c.poses[n]["tvec"] for n in sim.train.names])
    q_views = [v.corners for v in sim.train.views]
    p3 = sim.train.board.object_points()
    kw = dict(image_size=SIZE, centre_prior=((319.5, 239.5), 0.0), centre_sigma=0.02 * np.hypot(*SIZE))
    first = refine_full(q_views, p3, c.distortion, c.camera_matrix, rv, tv, **kw)
    exact = refine_full(q_views, p3, c.distortion, c.camera_matrix, rv, tv, exact=True, **kw)
    assert first.diagnostics["success"] and exact.diagnostics["success"]
    assert first.diagnostics["cost"] == pytest.approx(exact.diagnostics["cost"], rel=3e-5)
    assert field_error(first.model, exact.model, SIZE)["rms"] < 1e-3
    np.testing.assert_allclose(first.K, exact.K, atol=0.02)
    np.testing.assert_allclose(first.model.centre, exact.model.centre, atol=0.1)


def _both_jacobians(missing, seed):
    """The padded Jacobian of :func:`_problem` with two dense extra rows, its dense form, the same
    as the exact path's BlockJacobian, the compact residual and the residual starts per view."""
    from lenscal.estimation.lm import BlockJacobian
    q_views, p3, m, K, rv, tv = _problem(missing)
    masks = [np.all(np.isfinite(q), 1) for q in q_views]
    prob = _PaddedProblem(q_views, p3, masks, m.centre)
    P = len(m.theta)
    tr, st, r = _residual(prob, K, m, rv, tv)
    rng = np.random.default_rng(seed)
    extra = rng.normal(size=(2, 4 + P + 18))
    Jp = prob.jacobian(K, rv, m, np.eye(P), tr, st, extra)
    Jd = Jp.toarray()
    starts = 2 * np.concatenate([[0], np.cumsum([int(ok.sum()) for ok in masks])])
    ng = 4 + P
    Jb = BlockJacobian(Jd[:starts[-1], :ng], np.concatenate(
        [Jd[starts[j]:starts[j + 1], ng + 6 * j: ng + 6 * j + 6] for j in range(3)]), starts, extra)
    return Jp, Jd, Jb, r, starts, rng


@pytest.mark.parametrize("missing", [False, True])
def test_block_gradients_are_each_views_score(missing):
    """Row j of ``block_gradients`` is J^T W r over view j's residuals alone (the clustered
    covariance's scores), for the padded Jacobian and the exact path's BlockJacobian."""
    Jp, Jd, Jb, r, starts, rng = _both_jacobians(missing, 2)
    rr = np.concatenate([r, rng.normal(size=2)])
    for w in (None, rng.uniform(0.1, 1.0, len(rr))):
        ww = np.ones(len(rr)) if w is None else w
        ref = np.stack([(Jd[starts[j]:starts[j + 1]].T * ww[starts[j]:starts[j + 1]]) @ rr[starts[j]:starts[j + 1]]
                        for j in range(3)])
        for jac in (Jp, Jb):
            np.testing.assert_allclose(jac.block_gradients(rr, w), ref, rtol=1e-10, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("missing", [False, True])
def test_sandwich_is_x_normal_x(missing):
    """``sandwich(X, w)`` = X^T J^T W J X without the N x N matrix, both Jacobian types, and in
    chunks of views (a chunk of one view here)."""
    import lenscal.methods.refine as refine_module
    Jp, Jd, Jb, r, starts, rng = _both_jacobians(missing, 3)
    X = rng.normal(size=(Jd.shape[1], 5))
    for w in (None, rng.uniform(0.1, 1.0, len(Jd))):
        ww = np.ones(len(Jd)) if w is None else w
        ref = X.T @ (Jd.T * ww) @ Jd @ X
        for jac in (Jp, Jb):
            np.testing.assert_allclose(jac.sandwich(X, w), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
        chunked = refine_module.PRODUCT_ELEMENTS
        try:
            refine_module.PRODUCT_ELEMENTS = 1  # one view per chunk
            np.testing.assert_allclose(Jp.sandwich(X, w), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
            A, _ = Jp.normal(np.concatenate([r, np.zeros(2)]), w)
            np.testing.assert_allclose(A, (Jd.T * ww) @ Jd, rtol=1e-11, atol=1e-9 * np.abs(A).max())
        finally:
            refine_module.PRODUCT_ELEMENTS = chunked


def test_refinement_stops_when_chi2_no_longer_moves():
    """From a converged fit with one corner removed (what the outlier screening does), the soft
    lens's flat centre valley made the LM crawl 29-43 steps, each lowering chi^2 by 1e-4-1e-2;
    with ``chi2_tol`` (default 0.01) it stops within a few, at a chi^2 within 0.2 of the crawl's."""
    from lenscal.methods import hmldc
    sim = simulate("soft", 1.0, rng=1)
    c = hmldc(sim.train, radial=2, outliers="keep")  # the paper's model, as the screening
    rv = np.array([c.poses[n]["rvec"] for n in sim.train.names])
    tv = np.array([c.poses[n]["tvec"] for n in sim.train.names])
    q_views = [v.corners.copy() for v in sim.train.views]
    q_views[14][922] = np.nan
    p3 = sim.train.board.object_points()
    kw = dict(image_size=SIZE, centre_prior=(c.distortion.centre, 0.0), centre_sigma=0.02 * np.hypot(*SIZE),
              max_iter=200)
    quick = refine_full(q_views, p3, c.distortion, c.camera_matrix, rv, tv, **kw)
    crawl = refine_full(q_views, p3, c.distortion, c.camera_matrix, rv, tv, chi2_tol=0.0, **kw)
    assert quick.diagnostics["success"] and crawl.diagnostics["success"]
    assert quick.diagnostics["iterations"] <= 5 < crawl.diagnostics["iterations"]
    sigma2 = quick.diagnostics["noise_px"] ** 2
    assert 0 <= 2 * (quick.diagnostics["cost"] - crawl.diagnostics["cost"]) / sigma2 < 0.2


def test_a_distort_direction_model_refines_with_its_own_jacobians():
    """A model closed form in the distort direction (cv2.fisheye's Kannala-Brandt) takes its
    residual's Jacobians from its closed form at the projected points (the Newton inverse's
    implicit-function Jacobians are the undistort direction's): from a start 5 px off the true
    centre with zero coefficients the refinement reaches the noise in a few steps (with the wrong
    Jacobians it stopped at 1.0 px RMS, the noise being 0.25)."""
    from lenscal.models import make_model
    sim = simulate("fisheye", 0.1, rng=0, n_train=6)
    truth = sim.camera.distortion
    n = len(sim.train)
    rv = np.array([v["rvec"] for v in sim.views[:n]])
    tv = np.array([v["tvec"] for v in sim.views[:n]])
    start = make_model("kannala_brandt", centre=np.asarray(truth.centre) + [-3.0, 4.0], scale=truth.scale)
    q_views = [v.corners for v in sim.train.views]
    rf = refine_full(q_views, sim.train.board.object_points(), start, sim.camera.K, rv, tv,
                     image_size=sim.train.image_size)
    at_truth = refine_full(q_views, sim.train.board.object_points(), truth, sim.camera.K, rv, tv,
                           image_size=sim.train.image_size)
    d = rf.diagnostics
    assert d["success"] and d["iterations"] <= 8
    assert d["rms_px"] < 1.001 * at_truth.diagnostics["rms_px"]
    np.testing.assert_allclose(rf.model.centre, truth.centre, atol=0.3)
