"""Pinhole projection: vectorised Rodrigues and multi-view projection against OpenCV and finite
differences."""
import cv2
import numpy as np
import pytest

from lenscal.estimation.pinhole import project_jacobians, project_views, rodrigues


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(3)
    V = 6
    rv = rng.normal(size=(V, 3))
    rv[0] = 0.0  # identity
    rv[1] = [1e-14, 0, 0]  # below the small-angle switch
    rv[2] *= np.pi / np.linalg.norm(rv[2])  # half turn
    tv = rng.normal(size=(V, 3)) * 20 + [0, 0, 400]
    counts = [50, 1, 30, 7, 50, 12]
    p3 = np.concatenate([np.column_stack([rng.uniform(-100, 100, (n, 2)), rng.uniform(-5, 5, n)]) for n in counts])
    starts = np.concatenate([[0], np.cumsum(counts)])
    K = np.array([[750.0, 0, 321.5], [0, 742.0, 238.0], [0, 0, 1]])
    return p3, starts, K, rv, tv


def test_rodrigues_matches_opencv(views):
    _, _, _, rv, _ = views
    R, dR = rodrigues(rv, jacobian=True)
    for j in range(len(rv)):
        Rc, Jc = cv2.Rodrigues(rv[j])
        np.testing.assert_allclose(R[j], Rc, atol=1e-12)
        np.testing.assert_allclose(dR[j].reshape(3, 9), Jc, atol=1e-9)  # OpenCV: (3, 9) dR/dv_i, row-major R
    assert rodrigues(rv)[1] is None


def test_project_views_matches_opencv_per_view(views):
    p3, starts, K, rv, tv = views
    q, dpose, dK = project_views(p3, starts, K, rv, tv)
    for j in range(len(rv)):
        sl = slice(starts[j], starts[j + 1])
        qc, dpc, dKc = project_jacobians(p3[sl], K, rv[j], tv[j])
        np.testing.assert_allclose(q[sl], qc, atol=1e-9)
        np.testing.assert_allclose(dpose[sl], dpc, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(dK[sl], dKc, atol=1e-9)
    q0, a, b = project_views(p3, starts, K, rv, tv, jacobian=False)
    np.testing.assert_array_equal(q0, q)
    assert a is None and b is None


def test_project_views_jacobian_by_finite_differences(views):
    p3, starts, K, rv, tv = views
    _, dpose, dK = project_views(p3, starts, K, rv, tv)
    h = 1e-6
    j = 3
    sl = slice(starts[j], starts[j + 1])
    for i in range(6):
        rp, tp, rm, tm = rv.copy(), tv.copy(), rv.copy(), tv.copy()
        (rp if i < 3 else tp)[j, i % 3] += h
        (rm if i < 3 else tm)[j, i % 3] -= h
        fd = (project_views(p3, starts, K, rp, tp, False)[0] - project_views(p3, starts, K, rm, tm, False)[0]) / (2 * h)
        np.testing.assert_allclose(dpose[sl, :, i], fd[sl], rtol=1e-5, atol=1e-5)
        others = np.r_[0:starts[j], starts[j + 1]:len(p3)]
        assert np.all(fd[others] == 0)  # a pose moves its own view only
    for i, (r, c) in enumerate(((0, 0), (1, 1), (0, 2), (1, 2))):
        Kp, Km = K.copy(), K.copy()
        Kp[r, c] += h
        Km[r, c] -= h
        fd = (project_views(p3, starts, Kp, rv, tv, False)[0] - project_views(p3, starts, Km, rv, tv, False)[0]) / (2 * h)
        np.testing.assert_allclose(dK[:, :, i], fd, rtol=1e-6, atol=1e-6)


def test_rotation_left_jacobian(views):
    """d(R p)/d rvec = -[R p]x J_l: against the Rodrigues derivative, including the small-angle
    series (|v| < 1e-3) and a half turn."""
    from lenscal.estimation.pinhole import _skew, rotation_left_jacobian
    _, _, _, rv, _ = views
    rv = np.vstack([rv, [[2e-4, -1e-4, 3e-4]], [[0.9e-3, 0, 0]], [[1.1e-3, 0, 0]]])
    R, dR = rodrigues(rv, jacobian=True)
    Jl = rotation_left_jacobian(rv)
    p = np.array([0.3, -1.2, 0.7])
    for j in range(len(rv)):
        D = np.stack([dR[j, i] @ p for i in range(3)], axis=1)  # column i: dR/dv_i p
        np.testing.assert_allclose(-_skew(R[j] @ p) @ Jl[j], D, atol=1e-12)


def _dlt_reference(p, q, ok):
    """Normalised DLT of one view by the SVD of its 2N x 9 design matrix over the observed
    corners ``ok``; the board is normalised over all its points (one template for every view)."""
    def norm(x):
        m = x.mean(0)
        s = np.sqrt(2) / np.sqrt(np.mean(np.sum((x - m) ** 2, 1)))
        return np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1]])
    Tp, Tq = norm(p), norm(q[ok])
    p, q = p[ok], q[ok]
    a = p @ Tp[:2, :2].T + Tp[:2, 2]
    b = q @ Tq[:2, :2].T + Tq[:2, 2]
    rows = []
    for (x, y), (u, v) in zip(a, b):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y, -u])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y, -v])
    H = np.linalg.svd(np.array(rows))[2][-1].reshape(3, 3)
    H = np.linalg.inv(Tq) @ H @ Tp
    return H / H[2, 2]


def test_batched_dlt_matches_a_per_view_reference():
    from lenscal.estimation.pinhole import fit_homographies_dlt
    rng = np.random.default_rng(5)
    p = np.array([[c * 7.5, r * 7.5] for r in range(6) for c in range(8)])
    q = []
    for _ in range(4):
        H = np.eye(3) + rng.normal(scale=[[0.1, 0.1, 5], [0.1, 0.1, 5], [1e-4, 1e-4, 0]])
        H[:2, :2] *= 9.0
        w = np.column_stack([p, np.ones(len(p))]) @ H.T
        q.append(w[:, :2] / w[:, 2:] + rng.normal(scale=0.3, size=(len(p), 2)) + [300, 200])
    q = np.stack(q)
    q[1, :10] = np.nan  # missing corners weigh nothing
    Hs = fit_homographies_dlt(p, q)
    for j in range(len(q)):
        ok = np.isfinite(q[j, :, 0])
        np.testing.assert_allclose(Hs[j], _dlt_reference(p, q[j], ok), rtol=1e-9, atol=1e-9)
