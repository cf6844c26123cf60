"""Rendering of chessboard images with exact truth (lenscal.evaluation.render)."""
import cv2
import numpy as np
import pytest

from lenscal.board import Board
from lenscal.errors import InputError
from lenscal.estimation.pinhole import homography_from_pose, project
from lenscal.evaluation.render import render_simulation, render_view
from lenscal.evaluation.synthetic import simulate

K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])
K_SMALL = np.array([[800.0, 0, 159.5], [0, 800.0, 119.5], [0, 0, 1]])  # for 320x240 renders
BOARD = Board(rows=6, cols=9, spacing=30.0, unit="mm")


def _rot(rx, ry, rz):
    R = cv2.Rodrigues(np.array([0, 0, rz], float))[0] @ cv2.Rodrigues(np.array([rx, ry, 0], float))[0]
    return cv2.Rodrigues(R)[0].ravel()


def test_axis_aligned_edges_have_exact_area_coverage_and_pixel_centre_convention():
    # fronto-parallel, no distortion, 24 px squares: corner 0 lands at u = 63.75, v = 59.5
    t = np.array([(63.75 - 159.5) / 0.8, (59.5 - 119.5) / 0.8, 1000.0])
    img, q = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=2, black=0.0, white=1.0,
                         dtype=np.float64)
    np.testing.assert_allclose(q[0], [63.75, 59.5], atol=1e-9)
    # pixel u covers [u - 0.5, u + 0.5]: the vertical edge at u = 63.75 leaves pixel 64 a quarter
    # white (the white border is left of the first column of squares; square (-1, 0) is black)
    row = img[70, 60:68] / 255.0
    np.testing.assert_allclose(row, [1, 1, 1, 1, 0.25, 0, 0, 0], atol=1e-6)
    # the horizontal edge at v = 59.5 falls exactly between pixel rows 59 and 60
    col = img[55:65, 70] / 255.0  # square (0, -1) above is white, square (0, 0) below is black
    np.testing.assert_allclose(col, [1, 1, 1, 1, 1, 0, 0, 0, 0, 0], atol=1e-6)
    # supersampling does not change axis-aligned coverage (it is analytic per cell)
    img1, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, black=0.0, white=1.0,
                          dtype=np.float64)
    assert np.abs(img1 - img).max() < 1e-5


def _quad_area_centroid(p):
    x, y = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    a = cr.sum() / 2
    return a, np.array([((x + x1) * cr).sum(), ((y + y1) * cr).sum()]) / (6 * a)


def test_black_area_and_its_first_moment_match_the_projected_squares():
    # a tilted, rotated board without distortion: every black square is a projected quadrilateral
    board = Board(rows=3, cols=4, spacing=40.0, unit="mm")
    rvec = _rot(0.5, -0.3, 0.4)
    tvec = np.array([-70.0, -40.0, 1200.0])
    img, q = render_view(board, K_SMALL, None, rvec, tvec, (320, 240), supersample=3, black=0.0, white=1.0,
                         background=1.0, dtype=np.float64)
    blackness = 1.0 - img / 255.0
    vv, uu = np.mgrid[0:240, 0:320]
    H = homography_from_pose(K_SMALL, rvec, tvec)
    area_sum, moment = 0.0, np.zeros(2)
    s = board.spacing
    for i in range(-1, board.cols):
        for j in range(-1, board.rows):
            if (i + j) % 2:
                continue
            sq = np.array([[i, j], [i + 1, j], [i + 1, j + 1], [i, j + 1]], float) * s
            w = np.c_[sq, np.ones(4)] @ H.T
            a, c = _quad_area_centroid(w[:, :2] / w[:, 2:])
            area_sum += a
            moment += a * c
    assert blackness.sum() == pytest.approx(area_sum, rel=2e-4)
    centroid_img = np.array([(blackness * uu).sum(), (blackness * vv).sum()]) / blackness.sum()
    # a 0.5 px slip in the pixel convention would show here as 0.5 px
    np.testing.assert_allclose(centroid_img, moment / area_sum, atol=0.01)


def test_opencv_cornersubpix_agrees_with_the_truth_on_a_smooth_render():
    # cornerSubPix is biased on sharp anti-aliased edges (~0.07 px); on a blurred, large-square,
    # fronto-parallel render it is accurate, and it must agree with our truth
    t = np.array([(63.75 - 159.5) / 0.8 + 0.37, (59.5 - 119.5) / 0.8 + 0.21, 1000.0])
    img, q = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=2, blur_px=2.0,
                         dtype=np.float32)
    ok, c = cv2.findChessboardCorners(img.astype(np.uint8), (9, 6))
    assert ok
    c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-6))
    c = c.reshape(-1, 2)
    if np.abs(c - q).max() > 5:
        c = c[::-1]
    assert np.abs(c - q).max() < 0.02


def test_truth_is_distort_of_project_and_image_is_distorted():
    sim = simulate("hard", 0.0, rng=0, n_train=1, n_test=0, board=Board(rows=6, cols=8, spacing=20.0))
    v = sim.views[0]
    img, q = render_view(sim.train.board, sim.camera.K, sim.camera.distortion, v["rvec"], v["tvec"],
                         (640, 480), supersample=1)
    expect = sim.camera.distortion.distort(project(sim.train.board.object_points(), sim.camera.K, v["rvec"], v["tvec"]))
    np.testing.assert_allclose(q, expect, atol=1e-12)
    np.testing.assert_allclose(q, sim.train.views[0].corners, atol=1e-9)  # noise-free simulation
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    # the image is dark on the black squares next to every corner and bright on the white ones
    gs = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    G = q.reshape(6, 8, 2)
    centres = 0.25 * (G[:-1, :-1] + G[:-1, 1:] + G[1:, :-1] + G[1:, 1:]).reshape(-1, 2)
    vals = cv2.remap(gs, centres[:, 0].astype(np.float32).reshape(1, -1), centres[:, 1].astype(np.float32).reshape(1, -1),
                     cv2.INTER_LINEAR).reshape(5, 7)
    ii, jj = np.indices((5, 7))
    assert np.all(vals[(ii + jj) % 2 == 0] < 60) and np.all(vals[(ii + jj) % 2 == 1] > 200)


def test_noise_blur_lighting_and_dtypes():
    t = np.array([-120.0, -75.0, 1000.0])
    clean, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, dtype=np.float64)
    a, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, noise_grey=3.0, rng=5, dtype=np.float64)
    b, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, noise_grey=3.0, rng=5, dtype=np.float64)
    np.testing.assert_array_equal(a, b)  # seeded
    flat = (slice(0, 40), slice(0, 40))  # background only
    assert np.std(a[flat] - clean[flat]) == pytest.approx(3.0, rel=0.1)
    blurred, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, blur_px=1.0, dtype=np.float64)
    assert blurred.sum() == pytest.approx(clean.sum(), rel=1e-3) and np.abs(np.diff(blurred, axis=1)).max() < np.abs(np.diff(clean, axis=1)).max()
    lit, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, lighting=0.4, rng=1, dtype=np.float64)
    ratio = lit[clean > 100] / clean[clean > 100]
    assert ratio.min() == pytest.approx(0.6, abs=0.02) and ratio.max() <= 1.0 + 1e-9
    u8, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1)
    u16, _ = render_view(BOARD, K_SMALL, None, [0, 0, 0], t, (320, 240), supersample=1, dtype=np.uint16)
    assert u8.dtype == np.uint8 and u16.dtype == np.uint16
    np.testing.assert_allclose(u16 / 257.0, clean, atol=0.01)
    np.testing.assert_allclose(u8, clean, atol=0.5 + 1e-9)


def test_board_behind_the_camera_gives_background():
    img, _ = render_view(BOARD, K, None, [0, 0, 0], [0, 0, -500.0], (64, 48), background=0.25, dtype=np.float64)
    np.testing.assert_allclose(img, 0.25 * 255)


def test_render_simulation_all_splits():
    sim = simulate("soft", 0.3, rng=2, n_train=2, n_test=1, board=Board(rows=5, cols=7, spacing=25.0),
                   image_size=(320, 240), focal=375.0)
    imgs, truth = render_simulation(sim, "all", supersample=1)
    assert len(imgs) == 3 and truth.names == ["view00", "view01", "view02"]
    assert imgs[0].shape == (240, 320)
    # truth is noise-free even though the simulated train corners are noisy
    v = sim.views[0]
    np.testing.assert_allclose(truth.views[0].corners, sim.camera.distortion.distort(
        project(sim.train.board.object_points(), sim.camera.K, v["rvec"], v["tvec"])), atol=1e-9)
    test_imgs, test_truth = render_simulation(sim, "test", supersample=1)
    assert test_truth.names == ["view02"]
    with pytest.raises(InputError, match="split"):
        render_simulation(sim, "val")


@pytest.mark.parametrize("kw, match", [({"supersample": 0}, "supersample"), ({"blur_px": -1}, "blur_px"),
                                       ({"noise_grey": np.nan}, "noise_grey"), ({"lighting": 1.5}, "lighting"),
                                       ({"dtype": np.int32}, "dtype")])
def test_bad_options(kw, match):
    with pytest.raises(InputError, match=match):
        render_view(BOARD, K, None, [0, 0, 0], [0, 0, 1000.0], (64, 48), **kw)
    with pytest.raises(InputError, match="image_size"):
        render_view(BOARD, K, None, [0, 0, 0], [0, 0, 1000.0], (0, 48))
