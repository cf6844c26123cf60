"""lenscal.methods.correction: MLDC step 1 (paper eq. 12) and its known ill-posedness."""
import numpy as np
import pytest
import scipy.sparse as sp

from lenscal.board import Board
from lenscal.methods.correction import PARAMETRISATIONS, correct_points, correction_problem
from lenscal.errors import InputError
from lenscal.evaluation import field_error
from lenscal.estimation.invariants import cross_ratio_residuals, point_line_distances, straightness
from lenscal.estimation.pinhole import apply_homography, fit_homography
from lenscal.evaluation.synthetic import simulate

SMALL = Board(rows=8, cols=10, spacing=7.5, unit="mm")


def small_view(level="hard", sigma=0.0, rng=0, board=SMALL, view=0):
    sim = simulate(level, sigma, rng=rng, board=board, n_train=view + 1, n_test=0)
    return sim.train.views[view].corners.copy()


def with_gaps(q, board):
    """Some corners missing, and one line left with a single corner (no line unknowns for it)."""
    q = q.copy()
    q[[1, board.cols + 3, board.size - 2]] = np.nan
    r = board.rows // 2
    q[r * board.cols + 1:(r + 1) * board.cols] = np.nan
    return q


# --------------------------------------------------------------------------- the least-squares problem
@pytest.mark.parametrize("parametrisation", PARAMETRISATIONS)
@pytest.mark.parametrize("shape", [(5, 6), (7, 5)])  # interleaved family = columns, then rows
def test_jacobian_matches_central_differences(parametrisation, shape):
    board = Board(rows=shape[0], cols=shape[1], spacing=10.0, unit="mm")
    q = with_gaps(small_view("hard", 0.3, rng=3, board=board), board)
    p = correction_problem(q, board, parametrisation=parametrisation)
    x = p.x0 + np.random.default_rng(0).normal(0, 1e-2, p.x0.size)  # off the start: lines != fits
    r, J = p.residual(x, True)
    assert sp.issparse(J) and J.shape == (p.n_dist + p.n_cr, x.size)
    np.testing.assert_allclose(r, p.residual(x, False), rtol=0, atol=1e-12)
    Jd = J.toarray()
    h = 1e-6
    Jn = np.empty_like(Jd)
    for j in range(x.size):
        e = np.zeros(x.size)
        e[j] = h
        Jn[:, j] = (p.residual(x + e, False) - p.residual(x - e, False)) / (2 * h)
    # central differences on pixel-sized unknowns: truncation ~h^2, rounding ~1e-13/h ~ 1e-7
    assert np.abs(Jd - Jn).max() < 1e-6 * np.abs(Jd).max()


def _damped_normal_system(p, damping=1e-3, seed=1):
    r, J = p.residual(p.x0, True)
    A = (J.T @ J).tocsc()
    A = (A + sp.diags(damping * A.diagonal())).tocsc()
    return A, np.random.default_rng(seed).normal(size=A.shape[0])


@pytest.mark.parametrize("parametrisation", PARAMETRISATIONS)
@pytest.mark.parametrize("shape", [(6, 8), (8, 6), (12, 16)])  # (12, 16): kd >= 32, blocked border solve
def test_banded_arrow_solver_matches_a_dense_solve(parametrisation, shape):
    board = Board(rows=shape[0], cols=shape[1])
    q = with_gaps(small_view("hard", 0.2, rng=4, board=board), board)
    p = correction_problem(q, board, parametrisation=parametrisation, linear_solver="banded")
    A, b = _damped_normal_system(p)
    x = p.solver(A, b)
    x_ref = np.linalg.solve(A.toarray(), b)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9 * np.abs(x_ref).max())
    assert p.solver.kd < p.solver.nb  # a real band, not a dense matrix in disguise
    assert p.solver.factorisations == 1


@pytest.mark.parametrize("parametrisation", PARAMETRISATIONS)
@pytest.mark.parametrize("shape", [(6, 8), (8, 6), (12, 16)])
@pytest.mark.parametrize("damping", [1e-1, 1e-3, 1e-7])
def test_pcg_solver_matches_a_dense_solve_without_factorising(parametrisation, shape, damping):
    board = Board(rows=shape[0], cols=shape[1])
    q = with_gaps(small_view("hard", 0.2, rng=4, board=board), board)
    p = correction_problem(q, board, parametrisation=parametrisation, linear_solver="pcg")
    A, b = _damped_normal_system(p, damping)
    p.solver.maxit = 2000  # at the start with little damping CG needs more than in the LM (50)
    x = p.solver(A, b)
    x_ref = np.linalg.solve(A.toarray(), b)
    # rtol 1e-10 in the preconditioner's norm; the error is largest along the weak directions
    assert np.linalg.norm(x - x_ref) <= 1e-6 * np.linalg.norm(x_ref)
    assert p.solver.cg_iterations > 0 and p.solver.fallbacks == 0 and p.solver.factorisations == 0
    assert not p.solver(A, np.zeros_like(b)).any() and p.solver.fallbacks == 0


def test_pcg_solver_falls_back_to_the_direct_solver_and_retries_later():
    board = Board(rows=12, cols=16)
    p = correction_problem(small_view("hard", 0.2, rng=4, board=board), board, linear_solver="pcg")
    A, b = _damped_normal_system(p, 1e-6)
    x_ref = np.linalg.solve(A.toarray(), b)
    s = p.solver
    s.maxit = 3  # CG cannot converge in 3 iterations: the direct solver answers
    for k in range(3):  # fallback, then one skipped CG attempt (direct), then CG tried again
        np.testing.assert_allclose(s(A, b), x_ref, rtol=0, atol=1e-9 * np.abs(x_ref).max())
    assert s.fallbacks == 3 and s.factorisations == 3 and s.cg_iterations > 3


@pytest.mark.parametrize("weighted", [False, True])
def test_cg_on_the_jacobian_matches_a_dense_solve(weighted):
    """The matrix-free path (the LM hands the Jacobian, CG runs on J^T (w (J p)) + damping p,
    the preconditioner's blocks from J) solves the same damped system as the assembled one."""
    from lenscal.methods.correction import _EqJacobian
    board = Board(rows=12, cols=16)
    q = with_gaps(small_view("hard", 0.2, rng=4, board=board), board)
    p = correction_problem(q, board, linear_solver="pcg")
    r, J = p.residual(p.x0, True)
    rng = np.random.default_rng(3)
    w = rng.uniform(0.2, 1.0, r.size) if weighted else None
    jac = _EqJacobian(J, p.solver)
    g, d = jac.gradient(r, w)
    Jd = J.toarray()
    Jw = Jd if w is None else Jd * w[:, None]
    A = Jw.T @ Jd
    np.testing.assert_allclose(g, Jw.T @ r, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d, np.diag(A), rtol=1e-12)
    np.testing.assert_allclose(jac.normal_matrix().toarray(), A, rtol=1e-12, atol=1e-12)
    damping = 1e-3 * np.maximum(d, 1e-12)
    b = rng.normal(size=A.shape[0])
    x_ref = np.linalg.solve(A + np.diag(damping), b)
    p.solver.maxit_jacobian = 2000
    x = jac.damped_solve(damping, b)
    assert np.linalg.norm(x - x_ref) <= 1e-6 * np.linalg.norm(x_ref)
    assert p.solver.cg_iterations > 0 and p.solver.fallbacks == 0
    p.solver.maxit_jacobian = 3  # CG gives up: the direct solver answers, on the assembled matrix
    np.testing.assert_allclose(jac.damped_solve(damping, b), x_ref, rtol=0, atol=1e-8 * np.abs(x_ref).max())
    assert p.solver.fallbacks == 1 and p.solver.factorisations == 1


def test_matrix_free_lm_takes_the_assembled_path():
    board = Board(rows=12, cols=16)
    q = with_gaps(small_view("hard", 0.5, rng=4, board=board), board)
    a = correct_points(q, board)
    b = correct_points(q, board, matrix_free=False)
    assert a.success and (a.status, a.iterations) == (b.status, b.iterations)
    assert a.cg_iterations > 0 and a.factorisations <= b.factorisations  # CG may run longer on J (cheaper)
    assert np.nanmax(np.abs(a.q_corrected - b.q_corrected)) < 1e-6


def test_max_move_keeps_the_corners_near_the_detected_ones():
    q = small_view("hard", 0.2, rng=7)
    free = correct_points(q, SMALL, max_move=None)
    assert free.success and free.moved_rms > 0.05
    assert correct_points(q, SMALL).q_corrected == pytest.approx(free.q_corrected)  # default: far inside
    res = correct_points(q, SMALL, max_move=0.05)
    assert res.status == "max_move" and not res.success and "max_move=0.05" in res.message
    assert res.moved_rms <= 0.05 and res.iterations < free.iterations
    for bad in (0.0, -1.0, np.inf, "5", True):
        with pytest.raises(InputError, match="max_move"):
            correct_points(q, SMALL, max_move=bad)


def test_blocked_band_solve_matches_lapack():
    from scipy.linalg import lapack

    from lenscal.methods.correction_solvers import _band_upper_solve_t
    rng = np.random.default_rng(2)
    for n, kd, m in ((250, 40, 9), (240, 40, 12), (100, 5, 3), (300, 33, 40)):
        ab = np.asfortranarray(0.1 * rng.normal(size=(kd + 1, n)))
        ab[kd] = 1.0 + kd  # diagonally dominant: positive definite
        U, info = lapack.dpbtrf(ab)
        assert info == 0
        C = rng.normal(size=(n, m))
        W_ref, _ = lapack.dtbtrs(U, C, uplo="U", trans="T")
        W = _band_upper_solve_t(U, np.asfortranarray(C.copy()))
        np.testing.assert_allclose(W, W_ref, rtol=0, atol=1e-12 * np.abs(W_ref).max())


def test_solver_reports_an_indefinite_matrix_as_none():
    p = correction_problem(small_view(), SMALL)
    A = -sp.identity(p.x0.size, format="csc")
    assert p.solver(A, np.ones(p.x0.size)) is None


# --------------------------------------------------------------------------- behaviour
@pytest.mark.parametrize("parametrisation", PARAMETRISATIONS)
def test_undistorted_noise_free_view_is_left_in_place(parametrisation):
    q = small_view("none", 0.0, rng=5)
    res = correct_points(q, SMALL, parametrisation=parametrisation)
    assert res.success and res.status == "atol" and res.iterations == 0
    assert res.moved_rms < 1e-9
    # with atol=0 the LM itself runs: the start is a zero, so it stops on the gradient at once
    res0 = correct_points(q, SMALL, atol=0.0, parametrisation=parametrisation)
    assert res0.success and res0.moved_rms < 1e-8


def test_undistorted_full_board_view_is_left_in_place():
    sim = simulate("none", 0.0, rng=6, n_train=1, n_test=0)
    res = correct_points(sim.train.views[0].corners, sim.train.board)
    assert res.success and res.moved_rms < 1e-9


@pytest.mark.parametrize("parametrisation", PARAMETRISATIONS)
@pytest.mark.parametrize("sigma", [0.0, 0.2])
def test_distorted_view_becomes_straight_with_template_cross_ratios(parametrisation, sigma):
    q = small_view("hard", sigma, rng=7)
    before = straightness(q, SMALL)
    assert before.max > 0.05  # the hard distortion visibly bends 8x10 grid lines
    res = correct_points(q, SMALL, parametrisation=parametrisation)
    assert res.success and res.status == "atol", res.message
    after = straightness(res.q_corrected, SMALL)
    assert after.max < 1e-6
    assert np.abs(cross_ratio_residuals(res.q_corrected, SMALL)).max() < 1e-6
    assert res.line_max <= 1e-7 and res.cross_ratio_max <= 1e-7  # the atol stop
    assert 0.01 < res.moved_rms < 10  # it moved the corners, but stayed near them
    # the reported lines pass through the corrected corners (eq. 9 sign: cos*u + sin*v + d = 0)
    d, _, _ = point_line_distances(res.q_corrected, SMALL, res.lines)
    assert np.abs(d).max() < 1e-6
    assert np.all(np.abs(res.lines[:, 0]) <= np.pi)


def test_full_size_view_is_corrected(sim_hard):
    v = sim_hard.train.views[0]
    res = correct_points(v.corners, sim_hard.train.board)
    assert res.success and res.n_points == 1120 and res.n_lines == 68 and res.n_quadruples == 2036
    assert straightness(res.q_corrected, sim_hard.train.board).max < 1e-6
    assert res.iterations <= 30
    assert res.factorisations == 0 and res.cg_iterations > 0  # CG did every step
    # the direct solver takes the same LM path: the same zero of eq. 12, to far below a pixel
    ref = correct_points(v.corners, sim_hard.train.board, linear_solver="banded")
    assert ref.iterations == res.iterations and ref.factorisations == ref.iterations
    assert np.abs(ref.q_corrected - res.q_corrected).max() < 1e-4


@pytest.mark.parametrize("parametrisation", PARAMETRISATIONS)
def test_missing_corners_are_skipped_and_stay_missing(parametrisation):
    q = with_gaps(small_view("hard", 0.0, rng=8), SMALL)
    missing = np.isnan(q).any(1)
    # this view converges to a zero ~10.7 px RMS from its corners, overshooting to 12.8 px on the
    # way: more than max_move="auto" allows (3 x the first step's 4.0 px), which stops it early
    stopped = correct_points(q, SMALL, parametrisation=parametrisation)
    assert stopped.status in ("atol", "max_move")
    res = correct_points(q, SMALL, parametrisation=parametrisation, max_move=None)
    assert res.success
    assert np.array_equal(np.isnan(res.q_corrected).any(1), missing)
    assert not np.isnan(res.q_corrected[~missing]).any()
    assert straightness(res.q_corrected, SMALL).max < 1e-6
    r_mid = SMALL.rows // 2  # the row left with one corner has no line
    assert np.isnan(res.lines[r_mid]).all() and np.isfinite(np.delete(res.lines, r_mid, 0)).all()
    n_quads = len(SMALL.quadruples()[0])
    assert res.n_quadruples == cross_ratio_residuals(q, SMALL).size < n_quads
    assert res.n_points == (~missing).sum()


def test_bad_input_raises_input_error_with_a_clear_message():
    q = small_view()
    with pytest.raises(InputError, match=r"`q_distorted` must have shape \(N, 2\)"):
        correct_points(q[:, :1], SMALL)
    with pytest.raises(InputError, match="expected 80"):
        correct_points(q[:-1], SMALL)
    with pytest.raises(InputError, match="no detected corners"):
        correct_points(np.full_like(q, np.nan), SMALL)
    bad = q.copy()
    bad[3] = np.inf
    with pytest.raises(InputError, match="infinite"):
        correct_points(bad, SMALL)
    with pytest.raises(InputError, match="Board"):
        correct_points(q, (8, 10))
    with pytest.raises(InputError, match="max_iter"):
        correct_points(q, SMALL, max_iter=-1)
    with pytest.raises(InputError, match="atol"):
        correct_points(q, SMALL, atol=-1.0)
    with pytest.raises(InputError, match="parametrisation"):
        correct_points(q, SMALL, parametrisation="lines")
    with pytest.raises(InputError, match="linear_solver"):
        correct_points(q, SMALL, linear_solver="lu")


def test_non_convergence_is_reported_not_raised():
    res = correct_points(small_view("hard", 0.2, rng=9), SMALL, max_iter=1)
    assert not res.success and res.status == "max_iter" and res.iterations == 1


# --------------------------------------------------------------------------- the known problem
def two_pencil_grid(board, rng):
    """Rows through V_r and columns through V_c, each pencil spaced by its own 1-D projective map:
    straight lines with the template cross-ratios everywhere, yet (generically) no homography
    image of the board, which would also need both pencils to send the line at infinity to the
    line V_r V_c."""
    mob = lambda k, a, b, c: (a * k + b) / (c * k + 1.0)  # a 1-D projective map of the line index
    Vc = np.array([330.0, 9000.0])   # columns: near vertical, through a far point below
    Vr = np.array([-7000.0, 250.0])  # rows: near horizontal, through a far point to the left
    c = np.arange(board.cols, dtype=float)
    r = np.arange(board.rows, dtype=float)
    tc = mob(c - 4.5, -0.0035, 0.001, rng.uniform(0.02, 0.03))  # column directions (t, 1)
    sr = mob(r - 3.5, 0.004, -0.0005, rng.uniform(-0.03, -0.02))  # row directions (1, s)
    q = np.empty((board.rows, board.cols, 2))
    for i in range(board.rows):  # a handful of lines; a loop is clearer than broadcasting here
        for j in range(board.cols):
            M = np.array([[tc[j], -1.0], [1.0, -sr[i]]])  # Vc + l (t, 1) = Vr + m (1, s)
            l, m = np.linalg.solve(M, Vr - Vc)
            q[i, j] = Vc + l * np.array([tc[j], 1.0])
    return q.reshape(-1, 2)


def test_eq12_has_zeros_that_are_not_homography_images_of_the_board():
    board = SMALL
    q = two_pencil_grid(board, np.random.default_rng(10))
    assert straightness(q, board).max < 1e-9
    assert np.abs(cross_ratio_residuals(q, board)).max() < 1e-10
    res = correct_points(q, board)
    assert res.iterations == 0 and res.moved_rms == 0.0  # a zero of J_CP: nothing to correct
    p = board.object_points()[:, :2]
    H = fit_homography(p, q)
    misfit = np.sqrt(np.mean(np.sum((apply_homography(H, p) - q) ** 2, 1)))
    # measured: ~6 px RMS (17 px max) on a 290 x 210 px grid; a homography image would fit to
    # ~1e-12 px, so 0.5 px separates the two cases with a wide margin on both sides.
    assert misfit > 0.5


def test_mldc_keeps_pixels_of_distortion_on_noise_free_data(sim_hard_clean):
    """Eq. 12's non-unique zeros, measured: on the paper's simulation with no noise at all, every
    view's step-1 residual is at the atol stop (J_CP ~ 1e-12), yet the distortion that MLDC fits
    is ~2.8 px RMS off, while hmldc on the same views is exact (~1e-11 px)."""
    from lenscal import methods
    sim = sim_hard_clean
    size = sim.camera.image_size
    c = methods.mldc(sim.train)
    steps = c.diagnostics["correction"]
    assert all(s["success"] and s["status"] == "atol" for s in steps.values())
    n_res = 2 * 1120 + 2036
    # every residual <= atol=1e-7, so J_CP = 2*cost <= n_res * 1e-14 ~ 4e-11: a genuine zero
    assert max(s["cost"] for s in steps.values()) <= 0.5 * n_res * 1e-14
    err_mldc = field_error(c.distortion, sim.camera.distortion, size)["rms"]
    h = methods.hmldc(sim.train)
    err_hmldc = field_error(h.distortion, sim.camera.distortion, size)["rms"]
    # measured: mldc ~2.8 px, hmldc ~1e-11 px. 0.5 px is far below the first (robust to which
    # zero the LM picks) and ~1e10 above the second; 1e-6 px leaves hmldc ample numerical room.
    assert err_mldc > 0.5
    assert err_hmldc < 1e-6
