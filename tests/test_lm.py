"""The shared Levenberg-Marquardt solver: convergence, dense = sparse, stop reasons, robust losses, options."""
import numpy as np
import pytest
import scipy.optimize
import scipy.sparse as sp

from lenscal import InputError
from lenscal.estimation.lm import LMResult, levenberg_marquardt, solve_normal


def rosenbrock(x, jac):
    r = np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    if not jac:
        return r
    return r, np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])


def extended_rosenbrock(n=20, sparse=False):
    """Moré-Garbow-Hillstrom problem 21: n/2 uncoupled Rosenbrock pairs, minimum 0 at all ones."""
    def res(x, jac):
        a, b = x[0::2], x[1::2]
        r = np.empty(n)
        r[0::2] = 10.0 * (b - a ** 2)
        r[1::2] = 1.0 - a
        if not jac:
            return r
        J = np.zeros((n, n))
        i = np.arange(0, n, 2)
        J[i, i] = -20.0 * a
        J[i, i + 1] = 10.0
        J[i + 1, i] = -1.0
        return r, (sp.csr_matrix(J) if sparse else J)
    x0 = np.tile([-1.2, 1.0], n // 2)
    return res, x0


T = np.linspace(0, 2, 25)
A_TRUE, B_TRUE, C_TRUE = 2.5, -1.3, 0.4


def exp_fit(x, jac):
    """y = a exp(b t) + c with exact data: a zero-residual problem."""
    a, b, c = x
    e = np.exp(b * T)
    y = A_TRUE * np.exp(B_TRUE * T) + C_TRUE
    r = a * e + c - y
    if not jac:
        return r
    return r, np.column_stack([e, a * T * e, np.ones_like(T)])


def test_rosenbrock():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], max_iter=200)
    assert isinstance(res, LMResult)
    assert res.success, res.message
    np.testing.assert_allclose(res.x, [1.0, 1.0], rtol=0, atol=1e-10)
    assert res.cost < 1e-20
    assert res.status in ("gtol", "ftol", "xtol") and res.message
    assert res.nit > 5 and res.nfev >= res.nit
    assert res.residual.shape == (2,) and res.normal_matrix.shape == (2, 2)


def test_extended_rosenbrock_dense_and_sparse_agree():
    res_d = levenberg_marquardt(*extended_rosenbrock(20, sparse=False), max_iter=200)
    res_s = levenberg_marquardt(*extended_rosenbrock(20, sparse=True), max_iter=200)
    assert res_d.success and res_s.success
    np.testing.assert_allclose(res_d.x, 1.0, atol=1e-10)
    np.testing.assert_allclose(res_s.x, res_d.x, rtol=0, atol=1e-12)
    assert res_s.nit == res_d.nit
    assert sp.issparse(res_s.normal_matrix) and not sp.issparse(res_d.normal_matrix)
    np.testing.assert_allclose(res_s.normal_matrix.toarray(), res_d.normal_matrix, atol=1e-9)


def test_exponential_zero_residual():
    res = levenberg_marquardt(exp_fit, [1.0, 0.0, 0.0], max_iter=200)
    assert res.success, res.message
    np.testing.assert_allclose(res.x, [A_TRUE, B_TRUE, C_TRUE], rtol=0, atol=1e-10)
    assert res.cost < 1e-20
    assert np.max(np.abs(res.residual)) < 1e-10


def test_exponential_sparse_jacobian():
    def res_sparse(x, jac):
        if not jac:
            return exp_fit(x, False)
        r, J = exp_fit(x, True)
        return r, sp.csc_matrix(J)

    dense = levenberg_marquardt(exp_fit, [1.0, 0.0, 0.0])
    sparse = levenberg_marquardt(res_sparse, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-12)
    assert sparse.status == dense.status


def test_nonzero_residual_matches_scipy():
    rng = np.random.default_rng(5)
    y = A_TRUE * np.exp(B_TRUE * T) + C_TRUE + rng.normal(0, 0.05, T.size)

    def res(x, jac):
        a, b, c = x
        e = np.exp(b * T)
        r = a * e + c - y
        return (r, np.column_stack([e, a * T * e, np.ones_like(T)])) if jac else r

    ours = levenberg_marquardt(res, [1.0, 0.0, 0.0])
    ref = scipy.optimize.least_squares(lambda x: res(x, False), [1.0, 0.0, 0.0], method="lm", xtol=1e-15, ftol=1e-15)
    assert ours.success
    np.testing.assert_allclose(ours.x, ref.x, rtol=1e-8)
    assert ours.cost == pytest.approx(ref.cost, rel=1e-10)
    assert ours.gradient_norm < 1e-6


def test_result_carries_the_jacobian_at_its_solution():
    """The Jacobian the residual function returned at ``x`` (reused for covariances instead of a
    second evaluation), the residual with it."""
    res = levenberg_marquardt(rosenbrock, np.array([-1.2, 1.0]), max_iter=200)
    r, J = rosenbrock(res.x, True)
    np.testing.assert_array_equal(res.jacobian, J)
    np.testing.assert_array_equal(res.residual, r)
    still = levenberg_marquardt(rosenbrock, np.array([-1.2, 1.0]), max_iter=0)
    np.testing.assert_array_equal(still.jacobian, rosenbrock(np.array([-1.2, 1.0]), True)[1])


def test_max_iter_is_reported_as_failure():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], max_iter=3)
    assert not res.success
    assert res.status == "max_iter"
    assert "max_iter=3" in res.message
    assert res.nit == 3
    assert res.cost > 1e-6  # really not there yet
    assert np.all(np.isfinite(res.x))


def test_max_iter_zero_evaluates_the_start():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], max_iter=0)
    assert not res.success and res.status == "max_iter" and res.nit == 0
    np.testing.assert_array_equal(res.x, [-1.2, 1.0])
    assert res.cost == pytest.approx(0.5 * (4.4 ** 2 + 2.2 ** 2))


def test_start_at_the_solution():
    res = levenberg_marquardt(rosenbrock, [1.0, 1.0])
    assert res.success and res.status == "gtol" and res.nit == 0
    np.testing.assert_array_equal(res.x, [1.0, 1.0])


def test_callback_sees_decreasing_costs():
    seen = []
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], callback=lambda x, cost, nit: seen.append((cost, nit)))
    costs = [c for c, _ in seen]
    assert len(seen) >= 5
    assert all(b < a for a, b in zip(costs, costs[1:]))
    assert costs[-1] == pytest.approx(res.cost)


def test_singular_problem_reported():
    """A linear solver that never finds a step: reported as failure, not looped on forever."""
    out = levenberg_marquardt(rosenbrock, [-1.2, 1.0], linear_solver=lambda A, b: None)
    assert not out.success and out.status == "singular"
    assert "singular" in out.message
    np.testing.assert_array_equal(out.x, [-1.2, 1.0])


def test_zero_jacobian_is_a_stationary_point():
    def res(x, jac):
        r = np.array([1.0, 2.0])
        return (r, np.zeros((2, 2))) if jac else r

    out = levenberg_marquardt(res, [0.0, 0.0])
    assert out.status == "gtol" and out.nit == 0 and out.gradient_norm == 0.0


def test_custom_linear_solver_is_used():
    calls = []

    def solver(A, b):
        calls.append(A.shape)
        return np.linalg.solve(A, b)

    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], linear_solver=solver)
    assert calls and res.success
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-10)


def test_solve_normal_dense_sparse_and_singular():
    A = np.array([[4.0, 1.0], [1.0, 3.0]])
    b = np.array([1.0, 2.0])
    np.testing.assert_allclose(solve_normal(A, b), np.linalg.solve(A, b))
    np.testing.assert_allclose(solve_normal(sp.csc_matrix(A), b), np.linalg.solve(A, b))
    assert solve_normal(np.zeros((2, 2)), b) is None
    assert solve_normal(sp.csc_matrix((2, 2)), b) is None


# ---------------------------------------------------------------------------- robust losses
def line_data(seed=0, n=100, frac=0.1):
    rng = np.random.default_rng(seed)
    t = np.linspace(-5, 5, n)
    y = 2.0 * t + 1.0 + rng.normal(0, 0.1, n)
    bad = rng.choice(n, int(frac * n), replace=False)
    y[bad] += rng.uniform(20, 50, bad.size)  # one-sided: they bias a least-squares fit
    return t, y, bad


def line_residual(t, y):
    J = np.column_stack([t, np.ones_like(t)])

    def res(x, jac):
        r = x[0] * t + x[1] - y
        return (r, J) if jac else r
    return res


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_resists_outliers(loss):
    t, y, bad = line_data()
    res_fn = line_residual(t, y)
    linear = levenberg_marquardt(res_fn, [0.0, 0.0])
    robust = levenberg_marquardt(res_fn, [0.0, 0.0], loss=loss, f_scale=0.3, max_iter=200)
    assert robust.success, robust.message
    err_lin = np.abs(linear.x - [2.0, 1.0]).max()
    err_rob = np.abs(robust.x - [2.0, 1.0]).max()
    assert err_lin > 0.5  # the outliers drag the plain least-squares line
    assert err_rob < 0.06
    # same answer as scipy's robust least_squares with the same loss and scale
    ref = scipy.optimize.least_squares(lambda x: res_fn(x, False), [0.0, 0.0], loss=loss, f_scale=0.3,
                                       xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(robust.x, ref.x, atol=1e-6)
    assert robust.cost == pytest.approx(ref.cost, rel=1e-8)


def test_robust_cost_definition():
    t, y, _ = line_data(1)
    res_fn = line_residual(t, y)
    out = levenberg_marquardt(res_fn, [0.0, 0.0], loss="huber", f_scale=0.5)
    z = (res_fn(out.x, False) / 0.5) ** 2
    rho = np.where(z <= 1, z, 2 * np.sqrt(z) - 1)
    assert out.cost == pytest.approx(0.5 * 0.25 * rho.sum(), rel=1e-12)
    out_c = levenberg_marquardt(res_fn, [0.0, 0.0], loss="cauchy", f_scale=0.5)
    z = (res_fn(out_c.x, False) / 0.5) ** 2
    assert out_c.cost == pytest.approx(0.5 * 0.25 * np.log1p(z).sum(), rel=1e-12)


def test_loss_group_two_treats_points_as_units():
    """Fit a 2-D translation to points with gross outliers; with loss_group=2 the loss acts on
    each point's squared distance |r_i|^2 (not each coordinate): compare with a direct minimisation."""
    rng = np.random.default_rng(2)
    n = 60
    p = rng.uniform(-10, 10, (n, 2))
    shift = np.array([3.0, -2.0])
    q = p + shift + rng.normal(0, 0.05, (n, 2))
    bad = rng.choice(n, 8, replace=False)
    q[bad, 0] += rng.uniform(10, 30, 8)  # outliers in one coordinate only
    J = np.tile(np.eye(2), (n, 1))

    def res(x, jac):
        r = (p + x - q).ravel()
        return (r, J) if jac else r

    f = 0.2
    g2 = levenberg_marquardt(res, [0.0, 0.0], loss="cauchy", f_scale=f, loss_group=2, max_iter=200)
    g1 = levenberg_marquardt(res, [0.0, 0.0], loss="cauchy", f_scale=f, loss_group=1, max_iter=200)
    assert g2.success and g1.success
    assert np.abs(g2.x - shift).max() < 0.05

    def group_cost(x):
        d2 = ((p + x - q) ** 2).sum(axis=1) / f ** 2
        return 0.5 * f ** 2 * np.log1p(d2).sum()

    ref = scipy.optimize.minimize(group_cost, g2.x, method="Nelder-Mead",
                                  options=dict(xatol=1e-12, fatol=1e-14, maxiter=5000))
    np.testing.assert_allclose(g2.x, ref.x, atol=1e-6)
    assert g2.cost == pytest.approx(group_cost(g2.x), rel=1e-12)
    # the per-coordinate loss is a different objective with a different minimiser
    assert g1.cost != pytest.approx(g2.cost, rel=1e-3)
    assert np.abs(g1.x - g2.x).max() > 1e-6


def test_linear_loss_ignores_f_scale_and_group():
    t, y, _ = line_data(3)
    res_fn = line_residual(t, y)
    a = levenberg_marquardt(res_fn, [0.0, 0.0])
    b = levenberg_marquardt(res_fn, [0.0, 0.0], f_scale=7.0, loss_group=2)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_allclose(a.x, np.polyfit(t, y, 1), atol=1e-10)


# ---------------------------------------------------------------------------- options
@pytest.mark.parametrize("kwargs, match", [
    (dict(loss="l1"), "unknown loss 'l1'; expected one of linear, huber, cauchy"),
    (dict(loss=None), "unknown loss None"),
    (dict(f_scale=0.0), "`f_scale` must be a finite number > 0"),
    (dict(f_scale=-1.0), "`f_scale` must be a finite number > 0"),
    (dict(f_scale=np.inf), "`f_scale` must be a finite number > 0"),
    (dict(f_scale="1"), "`f_scale` must be a finite number > 0"),
    (dict(f_scale=None), "`f_scale` must be a finite number > 0"),
    (dict(max_iter=-1), "`max_iter` must be an integer >= 0, got -1"),
    (dict(max_iter=2.5), "`max_iter` must be an integer >= 0, got 2.5"),
    (dict(max_iter="10"), "`max_iter` must be an integer >= 0"),
    (dict(loss_group=0), "`loss_group` must be an integer >= 1, got 0"),
    (dict(loss_group=1.5), "`loss_group` must be an integer >= 1"),
    (dict(loss_group=True), "`loss_group` must be an integer >= 1"),
    (dict(loss_group=3, loss="huber"), "`loss_group`=3 does not divide the number of residuals 2"),
    (dict(ftol=-1e-3), "`ftol` must be a finite number >= 0"),
    (dict(xtol=np.nan), "`xtol` must be a finite number >= 0"),
    (dict(gtol="small"), "`gtol` must be a finite number >= 0"),
    (dict(lambda0=0.0), "`lambda0` must be a finite number > 0"),
    (dict(lambda0=-1.0), "`lambda0` must be a finite number > 0"),
])
def test_bad_options_raise(kwargs, match):
    with pytest.raises(InputError, match=match):
        levenberg_marquardt(rosenbrock, [-1.2, 1.0], **kwargs)


def test_bad_start_and_residuals():
    with pytest.raises(InputError, match="`x0` must be a 1-D array of finite numbers"):
        levenberg_marquardt(rosenbrock, [[-1.2, 1.0]])
    with pytest.raises(InputError, match="`x0` must be a 1-D array"):
        levenberg_marquardt(rosenbrock, ["a", "b"])
    with pytest.raises(InputError, match="`x0` must be a 1-D array of finite numbers"):
        levenberg_marquardt(rosenbrock, [np.nan, 1.0])
    with pytest.raises(InputError, match="residuals are not finite at the starting point"):
        levenberg_marquardt(lambda x, jac: (np.array([np.inf, 0.0]), np.eye(2)) if jac else np.array([np.inf, 0]),
                            [0.0, 0.0])
    with pytest.raises(InputError, match=r"`residual` must return r \(M,\) and J \(M, 3\)"):
        levenberg_marquardt(rosenbrock, [-1.2, 1.0, 0.0])


def test_nonfinite_trial_step_is_rejected_not_accepted():
    """Residuals that blow up away from the start: the solver backs off and still converges."""
    def res(x, jac):
        if abs(x[0]) > 3:
            r = np.array([np.nan])
        else:
            r = np.array([np.expm1(x[0]) - 1.0])
        return (r, np.array([[np.exp(x[0])]])) if jac else r

    out = levenberg_marquardt(res, [-2.9], lambda0=1e-12)
    assert out.success, out.message
    np.testing.assert_allclose(out.x, [np.log(2.0)], atol=1e-10)


def test_rejected_steps_at_the_rounding_level_stop_as_ftol():
    """Near the minimum the model's predicted decrease and the trial's actual one are both below
    ftol: stop there (MINPACK's ftol test) instead of raising the damping through dozens of
    rejected trials. Here every trial residual is 1e-14 larger in magnitude than the smooth one (what
    rounding in a large sum does), so no step below that is ever accepted."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(200, 5))
    b = A @ np.arange(1.0, 6.0) + rng.normal(size=200)

    def res(x, jac):
        r = A @ x - b
        return (r, A) if jac else r + 1e-14 * np.sign(r)  # |r| + 1e-14: always worse

    out = levenberg_marquardt(res, np.zeros(5), ftol=1e-12, gtol=0, xtol=0)
    assert out.status == "ftol" and out.success
    assert out.nfev < 10, out.nfev  # without the test: 17 evaluations, damping raised to 1e16
    np.testing.assert_allclose(out.x, np.linalg.lstsq(A, b, rcond=None)[0], atol=1e-6)


def test_atol_stops_an_exact_fit():
    """A zero-residual problem: with atol the LM stops once every residual is below it."""
    x_true = np.array([1.0, -2.0])

    def res(x, jac):
        r = np.array([x[0] - x_true[0], 10 * (x[1] - x_true[1]), (x[0] - 1) * (x[1] + 2)])
        J = np.array([[1.0, 0], [0, 10.0], [x[1] + 2, x[0] - 1]])
        return (r, J) if jac else r

    out = levenberg_marquardt(res, np.zeros(2), atol=1e-6, gtol=0, ftol=0, xtol=0)
    assert out.status == "atol" and out.success
    assert np.max(np.abs(out.residual)) <= 1e-6
    full = levenberg_marquardt(res, np.zeros(2), gtol=0, ftol=0, xtol=0, max_iter=50)
    assert full.nit > out.nit
    with pytest.raises(InputError, match="atol"):
        levenberg_marquardt(res, np.zeros(2), atol=-1.0)


# --------------------------------------------------------------------------- matrix-free Jacobians
class DenseMatrixFree:
    """A matrix-free Jacobian (the LM's protocol) that solves with the dense J; counts its calls."""

    calls = {"gradient": 0, "solve": 0, "normal": 0}

    def __init__(self, J, fail=False):
        self.J, self.shape, self.w, self.fail = np.asarray(J, float), np.shape(J), None, fail

    def gradient(self, r, w):
        DenseMatrixFree.calls["gradient"] += 1
        self.w = np.ones(self.shape[0]) if w is None else w
        return self.J.T @ (self.w * r), np.einsum("ij,ij,i->j", self.J, self.J, self.w)

    def damped_solve(self, damping, b):
        DenseMatrixFree.calls["solve"] += 1
        if self.fail:
            return None
        return np.linalg.solve((self.J.T * self.w) @ self.J + np.diag(damping), b)

    def normal_matrix(self):
        DenseMatrixFree.calls["normal"] += 1
        return (self.J.T * self.w) @ self.J


def matrix_free(res, **kw):
    def wrapped(x, jac):
        if not jac:
            return res(x, False)
        r, J = res(x, True)
        return r, DenseMatrixFree(J.toarray() if sp.issparse(J) else J, **kw)
    return wrapped


def _noisy_exp():
    y = A_TRUE * np.exp(B_TRUE * T) + C_TRUE + np.random.default_rng(5).normal(0, 0.05, T.size)
    y[[3, 17]] += 2.0  # outliers, so that robust weights matter

    def res(x, jac):
        a, b, c = x
        e = np.exp(b * T)
        r = a * e + c - y
        return (r, np.column_stack([e, a * T * e, np.ones_like(T)])) if jac else r
    return res


@pytest.mark.parametrize("problem, x0, kw", [
    (rosenbrock, [-1.2, 1.0], dict(max_iter=200)),
    (rosenbrock, [-1.2, 1.0], dict(max_iter=3)),                       # max_iter
    (rosenbrock, [1.0, 1.0], {}),                                       # gtol at the start
    (exp_fit, [1.0, 0.0, 0.0], dict(max_iter=200)),
    (exp_fit, [1.0, 0.0, 0.0], dict(atol=1e-6, gtol=0, ftol=0, xtol=0)),  # atol
    (extended_rosenbrock(20, sparse=True)[0], extended_rosenbrock(20)[1], dict(max_iter=200)),
    (_noisy_exp(), [1.0, 0.0, 0.0], dict(loss="huber", f_scale=0.1)),   # weights
    (_noisy_exp(), [1.0, 0.0, 0.0], dict(loss="cauchy", f_scale=0.1, lambda0=1e-2)),
])
def test_matrix_free_jacobian_takes_the_assembled_path(problem, x0, kw):
    """The same LM path (iterates, stops, statuses, counts) whether the LM assembles J^T W J or
    the Jacobian object solves the damped system itself."""
    ref = levenberg_marquardt(problem, x0, **kw)
    out = levenberg_marquardt(matrix_free(problem), x0, **kw)
    assert (out.status, out.success, out.nit, out.nfev) == (ref.status, ref.success, ref.nit, ref.nfev)
    np.testing.assert_allclose(out.x, ref.x, rtol=1e-12, atol=1e-12)
    assert out.cost == pytest.approx(ref.cost, rel=1e-9, abs=1e-24)
    assert out.gradient_norm == pytest.approx(ref.gradient_norm, rel=1e-6, abs=1e-12)
    A_ref = ref.normal_matrix.toarray() if sp.issparse(ref.normal_matrix) else ref.normal_matrix
    np.testing.assert_allclose(out.normal_matrix, A_ref, rtol=1e-12, atol=1e-12)


def test_matrix_free_jacobian_is_never_assembled_by_the_lm():
    DenseMatrixFree.calls.update(gradient=0, solve=0, normal=0)
    used = []
    out = levenberg_marquardt(matrix_free(rosenbrock), [-1.2, 1.0], return_normal=False,
                              linear_solver=lambda A, b: used.append(1))
    assert out.success and out.normal_matrix is None
    assert not used  # linear_solver is for assembled systems only
    assert DenseMatrixFree.calls["normal"] == 0
    # one gradient per accepted point (the start and every accepted step), one solve per trial
    assert DenseMatrixFree.calls["solve"] == out.nit and 1 < DenseMatrixFree.calls["gradient"] <= out.nit + 1
    # default: the normal matrix is assembled once, at the end
    out = levenberg_marquardt(matrix_free(rosenbrock), [-1.2, 1.0])
    assert DenseMatrixFree.calls["normal"] == 1 and out.normal_matrix.shape == (2, 2)


def test_matrix_free_solver_failure_is_reported_as_singular():
    ref = levenberg_marquardt(rosenbrock, [-1.2, 1.0], linear_solver=lambda A, b: None)
    out = levenberg_marquardt(matrix_free(rosenbrock, fail=True), [-1.2, 1.0])
    assert (out.status, out.nit, out.nfev) == (ref.status, ref.nit, ref.nfev) == ("singular", ref.nit, 1)
    np.testing.assert_array_equal(out.x, [-1.2, 1.0])


def test_secant_model_solves_a_large_residual_problem():
    """The structured-secant LM reaches the minimum of a small nonlinear problem with large
    residuals (where Gauss-Newton converges slowly), as scipy's least_squares does."""
    from scipy.optimize import least_squares
    t = np.linspace(0, 4, 60)
    y = 3.0 * np.exp(-0.7 * t) + np.random.default_rng(2).normal(0, 0.5, t.size)

    def res(x, jac):
        e = np.exp(-x[1] * t)
        r = x[0] * e - y
        return (r, np.column_stack([e, -x[0] * t * e])) if jac else r

    out = levenberg_marquardt(res, np.array([1.0, 0.1]), max_iter=100, secant=True)
    gn = levenberg_marquardt(res, np.array([1.0, 0.1]), max_iter=100)
    ref = least_squares(lambda x: res(x, False), [1.0, 0.1], xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert out.success and np.allclose(out.x, ref.x, rtol=1e-6)
    assert out.cost == pytest.approx(ref.cost, rel=1e-10)
    assert gn.success and np.allclose(gn.x, out.x, rtol=1e-6)
    with pytest.raises(InputError, match="secant"):
        levenberg_marquardt(res, np.array([1.0, 0.1]), secant=True, loss="huber")


def test_shrink_on_reject_spends_fewer_evaluations():
    """With a tiny starting damping the first Gauss-Newton steps on Rosenbrock are rejected;
    ``shrink_on_reject`` raises the damping by solves alone until the step halves, so it reaches
    the same minimum with fewer residual evaluations (and never more trial steps)."""
    runs = {}
    for shrink in (False, True):
        trace = []
        runs[shrink] = (levenberg_marquardt(rosenbrock, [-1.2, 1.0], max_iter=500, lambda0=1e-9, trace=trace,
                                            shrink_on_reject=shrink), trace)
    for res, _ in runs.values():
        assert res.success
        np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-9)
    plain, shrunk = runs[False][0], runs[True][0]
    assert shrunk.nfev < plain.nfev
    # fewer rejected trials: no near-repeats of a step that failed
    rejected = [t for t in runs[True][1] if not t[2] < t[1]]
    assert rejected and len(rejected) < len([t for t in runs[False][1] if not t[2] < t[1]])


def test_damped_solve_leaves_the_normal_matrix_as_it_was():
    from lenscal.estimation.lm import _damped_solve, solve_normal
    rng = np.random.default_rng(1)
    J = rng.normal(size=(30, 6))
    A = J.T @ J
    A0 = A.copy()
    b = rng.normal(size=6)
    d = rng.uniform(0.1, 1.0, 6)
    x = _damped_solve(solve_normal, A, d, b)
    np.testing.assert_allclose((A0 + np.diag(d)) @ x, b, atol=1e-12)
    assert np.array_equal(A, A0)
