"""Pinhole projection: vectorised Rodrigues and multi-view projection against OpenCV and finite
differences."""
import cv2
import numpy as np
import pytest

from lenscal.pinhole import project_jacobians, project_views, rodrigues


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
