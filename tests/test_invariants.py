"""lenscal.estimation.invariants: cross-ratio (eq. 5) and its Jacobian, Hesse line fits (eqs. 9-11),
straightness, cross-ratio residuals of a board."""
import numpy as np
import pytest

from lenscal.board import Board, cross_ratio_1d
from lenscal.errors import InputError
from lenscal.estimation.invariants import (cross_ratio, cross_ratio_residuals, fit_lines_hesse, point_line_distances,
                                straightness)


def random_homography(rng, scale=1.0):
    H = np.eye(3) + rng.normal(0, 0.2, (3, 3)) * np.array([[1, 1, 50], [1, 1, 50], [1e-3, 1e-3, 0]]) * scale
    return H / H[2, 2]


def apply_h(H, p):
    w = p @ H[:2, :2].T + H[:2, 2]
    return w / (p @ H[2, :2] + H[2, 2])[:, None]


def points_on_lines(rng, Q, t):
    """Q random lines in the image, points at line positions t (Q, 4) px."""
    base = rng.uniform(100, 500, (Q, 2))
    ang = rng.uniform(0, np.pi, Q)
    d = np.column_stack([np.cos(ang), np.sin(ang)])
    return [base + t[:, k:k + 1] * d for k in range(4)]


# --------------------------------------------------------------------------- cross-ratio
def test_cross_ratio_of_evenly_spaced_points_is_four_thirds():
    rng = np.random.default_rng(0)
    Q = 50
    step = rng.uniform(0.5, 40, Q)
    t = step[:, None] * np.arange(4) + rng.uniform(-100, 100, (Q, 1))
    cr = cross_ratio(*points_on_lines(rng, Q, t))
    np.testing.assert_allclose(cr, 4 / 3, rtol=1e-12)


def test_cross_ratio_matches_board_template_definition():
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0, 100, (30, 4)), axis=1)
    np.testing.assert_allclose(cross_ratio(*points_on_lines(rng, 30, t)), cross_ratio_1d(t), rtol=1e-11)


def test_cross_ratio_is_invariant_under_homographies():
    rng = np.random.default_rng(2)
    Q = 40
    t = np.sort(rng.uniform(-50, 50, (Q, 4)), axis=1)
    pts = points_on_lines(rng, Q, t)
    before = cross_ratio(*pts)
    for _ in range(5):
        H = random_homography(rng)
        after = cross_ratio(*[apply_h(H, p) for p in pts])
        # double-precision cancellation in near-coincident distances: 1e-9 relative is ample
        np.testing.assert_allclose(after, before, rtol=1e-9)


def test_cross_ratio_jacobian_matches_central_differences():
    rng = np.random.default_rng(3)
    Q = 25
    q = rng.uniform(0, 600, (Q, 8))  # general positions: the Jacobian holds off the line too
    q[:5] = np.column_stack(points_on_lines(rng, 5, np.sort(rng.uniform(0, 80, (5, 4)), 1)))
    cr, J = cross_ratio(*(q[:, 2 * k:2 * k + 2] for k in range(4)), jacobian=True)
    assert J.shape == (Q, 8)
    h = 1e-5
    Jn = np.empty_like(J)
    for j in range(8):
        e = np.zeros(8)
        e[j] = h
        f = lambda x: cross_ratio(*(x[:, 2 * k:2 * k + 2] for k in range(4)))
        Jn[:, j] = (f(q + e) - f(q - e)) / (2 * h)
    # central differences: truncation ~h^2 * CR''' and rounding ~eps/h: 1e-7 relative of the scale
    np.testing.assert_allclose(J, Jn, atol=1e-7 * np.abs(J).max(), rtol=1e-6)
    np.testing.assert_allclose(cr, cross_ratio(*(q[:, 2 * k:2 * k + 2] for k in range(4))))


# --------------------------------------------------------------------------- Hesse lines
def test_fit_lines_hesse_recovers_exact_lines_eq9_sign():
    rng = np.random.default_rng(4)
    L, m = 12, 9
    theta = rng.uniform(-np.pi, np.pi, L)
    a, b = np.cos(theta), np.sin(theta)
    foot = rng.uniform(50, 600, (L, 2))
    d = -(a * foot[:, 0] + b * foot[:, 1])
    tdir = np.column_stack([-b, a])
    s = rng.uniform(-200, 200, (L, m))
    q = (foot[:, None, :] + s[..., None] * tdir[:, None, :]).reshape(-1, 2)
    lines = [np.arange(l * m, (l + 1) * m) for l in range(L)]
    out = fit_lines_hesse(q, lines)
    assert out.shape == (L, 2)
    # the eq. 9/11 sign: cos*u + sin*v + d = 0, oriented so that d <= 0 (-d = eq. 7's distance)
    assert np.all(out[:, 1] <= 0)
    sign = np.where(d > 0, -1.0, 1.0)  # same line, normal flipped to make d <= 0
    np.testing.assert_allclose(np.cos(out[:, 0]), sign * a, atol=1e-12)
    np.testing.assert_allclose(np.sin(out[:, 0]), sign * b, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], sign * d, atol=1e-9)
    dist, _, _ = point_line_distances(q, lines, out)
    assert np.abs(dist).max() < 1e-9


def test_fit_lines_hesse_is_the_orthogonal_least_squares_line():
    """Eqs. 10-11 give the exact minimiser of eq. 9 for fixed points (total least squares)."""
    rng = np.random.default_rng(5)
    q = np.column_stack([np.linspace(0, 300, 20), 0.3 * np.linspace(0, 300, 20) + 40]) + rng.normal(0, 2, (20, 2))
    th, d = fit_lines_hesse(q, [np.arange(20)])[0]
    cost = lambda th, d: np.sum((np.cos(th) * q[:, 0] + np.sin(th) * q[:, 1] + d) ** 2)
    c0 = cost(th, d)
    for dth, dd in [(1e-3, 0), (-1e-3, 0), (0, 0.1), (0, -0.1), (1e-3, -0.2)]:
        assert cost(th + dth, d + dd) > c0
    # and it agrees with the SVD of the centred points
    _, _, vt = np.linalg.svd(q - q.mean(0))
    n = vt[1]
    assert abs(abs(n @ [np.cos(th), np.sin(th)]) - 1) < 1e-12


def test_fit_lines_hesse_skips_missing_points_and_short_lines():
    board = Board(rows=5, cols=7)
    H = np.array([[30, 2, 100], [-1, 28, 80], [1e-4, 2e-4, 1.0]])
    q = apply_h(H, board.object_points()[:, :2])
    ref = fit_lines_hesse(q, board)
    q_miss = q.copy()
    q_miss[[0, 8, 20]] = np.nan
    # row 3: keep one point only -> too short for a line
    q_miss[3 * 7 + 1: 3 * 7 + 7] = np.nan
    out = fit_lines_hesse(q_miss, board)
    assert np.all(np.isnan(out[3]))
    ok = np.ones(len(out), bool)
    ok[3] = False
    np.testing.assert_allclose(out[ok], ref[ok], atol=1e-9)


def test_fit_lines_hesse_board_and_index_lists_agree():
    board = Board(rows=4, cols=6)
    q = board.object_points()[:, :2] * 20 + 5
    np.testing.assert_allclose(fit_lines_hesse(q, board), fit_lines_hesse(q, board.lines()))


# --------------------------------------------------------------------------- straightness
def test_straightness_is_zero_for_a_projective_grid_and_positive_when_distorted():
    rng = np.random.default_rng(6)
    board = Board(rows=6, cols=8)
    H = np.array([[25, 3, 120], [-2, 24, 90], [2e-4, -1e-4, 1.0]])
    q = apply_h(H, board.object_points()[:, :2])
    s = straightness(q, board)
    assert s.rms < 1e-10 and s.max < 1e-10
    assert s.line_rms.shape == (board.rows + board.cols,)
    c = np.array([200.0, 160.0])
    r2 = np.sum((q - c) ** 2, 1, keepdims=True)
    qd = c + (q - c) * (1 - 2e-6 * r2)  # barrel distortion bends the lines
    sd = straightness(qd, board)
    assert sd.rms > 0.05 and sd.max >= sd.rms
    assert np.all(sd.line_rms >= 0)
    # missing points: still defined, NaN only for lines with < 2 points
    qm = qd.copy()
    qm[rng.choice(board.size, 5, replace=False)] = np.nan
    sm = straightness(qm, board)
    assert np.isfinite(sm.rms) and np.all(np.isfinite(sm.line_rms))
    assert sm.distance.size == 2 * int(np.isfinite(qm).all(1).sum())


# --------------------------------------------------------------------------- cross-ratio residuals
@pytest.mark.parametrize("board", [Board(rows=5, cols=7, spacing=7.5, unit="mm"),
                                   Board(rows=5, cols=6, unit="mm", x=[0, 1, 2.5, 3, 5, 5.5],
                                         y=[0, 2, 3, 3.5, 6])])
def test_cross_ratio_residuals_vanish_for_homography_images(board):
    rng = np.random.default_rng(7)
    p = board.object_points()[:, :2]
    p = (p - p.mean(0)) / np.ptp(p, 0).max() * 300
    for _ in range(3):
        q = apply_h(random_homography(rng, 0.5) @ np.array([[1, 0, 320], [0, 1, 240], [0, 0, 1.0]]), p)
        r = cross_ratio_residuals(q, board)
        assert r.shape == (len(board.quadruples()[0]),)
        assert np.abs(r).max() < 1e-10


def test_cross_ratio_residuals_skip_quadruples_with_a_missing_corner():
    board = Board(rows=5, cols=7)
    q = board.object_points()[:, :2] * 10 + 3
    q[2 * 7 + 3] = np.nan  # an inner corner: in 4 row and 2 column quadruples
    r, mask = cross_ratio_residuals(q, board, return_mask=True)
    idx, _ = board.quadruples()
    assert mask.shape == (len(idx),)
    assert (~mask).sum() == np.any(idx == 2 * 7 + 3, axis=1).sum() == 6
    assert r.shape == (mask.sum(),)
    assert np.abs(r).max() < 1e-12


def test_bad_inputs_raise_input_error():
    board = Board(rows=4, cols=5)
    with pytest.raises(InputError, match="shape"):
        cross_ratio_residuals(np.zeros((20, 3)), board)
    with pytest.raises(InputError, match="expected 20"):
        cross_ratio_residuals(np.zeros((19, 2)), board)
    with pytest.raises(InputError, match="Board"):
        cross_ratio_residuals(np.zeros((20, 2)), "4x5")
    with pytest.raises(InputError, match="infinite"):
        fit_lines_hesse(np.full((20, 2), np.inf), board)
    with pytest.raises(InputError, match="outside"):
        fit_lines_hesse(np.zeros((5, 2)), [np.arange(6)])
    with pytest.raises(InputError, match="params"):
        point_line_distances(np.zeros((20, 2)), board, np.zeros((3, 2)))
