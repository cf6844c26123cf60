"""Undistortion maps and images (lenscal.remap) against the simulator's ground truth."""
import os

import cv2
import numpy as np
import pytest

from lenscal.calibration import Calibration
from lenscal.models import OpenCVModel, PolynomialModel
from lenscal.errors import InputError
from lenscal.estimation.pinhole import project
from lenscal.remap import (UndistortMaps, load_maps, new_camera_matrix, save_maps, undistort_image,
                           undistort_maps)
from lenscal.evaluation.synthetic import simulate, truth_model

W, H = 640, 480
K750 = np.array([[750.0, 0, 320], [0, 750.0, 240], [0, 0, 1]])


def _calib(model, K=K750, size=(W, H)):
    return Calibration(distortion=model, image_size=size, camera_matrix=None if K is None else K.copy())


@pytest.fixture(scope="module")
def hard():
    return _calib(truth_model("hard"))


@pytest.fixture(scope="module")
def soft():
    return _calib(truth_model("soft"))


@pytest.fixture(scope="module")
def hard_maps(hard):
    return undistort_maps(hard)


def _pixels(w, h):
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    return np.column_stack([u.ravel(), v.ravel()])


def _exact_source(calib, maps):
    """Exact source pixels (float64) of every output pixel, independently of remap.py."""
    A = np.asarray(calib.K if calib.K is not None else np.eye(3)) @ np.linalg.inv(maps.camera_matrix)
    o = _pixels(*maps.size)
    ideal = o @ A[:2, :2].T + A[:2, 2]
    return calib.distort(ideal).reshape(maps.size[1], maps.size[0], 2)


def _gaussian_dots(size, centres, sigma=1.2, radius=5):
    """Float image with unit-amplitude Gaussian dots at ``centres`` (N, 2)."""
    w, h = size
    img = np.zeros((h, w), np.float64)
    off = np.arange(-radius, radius + 1)
    for c in centres:
        xs = int(round(c[0])) + off
        ys = int(round(c[1])) + off
        xs, ys = xs[(xs >= 0) & (xs < w)], ys[(ys >= 0) & (ys < h)]
        if xs.size and ys.size:
            gx = np.exp(-(xs - c[0]) ** 2 / (2 * sigma ** 2))
            gy = np.exp(-(ys - c[1]) ** 2 / (2 * sigma ** 2))
            img[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] += np.outer(gy, gx)
    return img.astype(np.float32)


def _centroids(img, guesses, radius=4):
    out = []
    off = np.arange(-radius, radius + 1)
    for g in guesses:
        x0, y0 = int(round(g[0])), int(round(g[1]))
        win = img[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1].astype(float)
        s = win.sum()
        out.append([x0 + (win.sum(0) * off).sum() / s, y0 + (win.sum(1) * off).sum() / s])
    return np.array(out)


# --------------------------------------------------------------------------- map geometry
def test_map_of_an_ideal_pixel_is_its_distorted_position(hard, hard_maps):
    m = hard_maps
    assert m.map_x.dtype == np.float32 and m.map_x.shape == (H, W) and m.size == (W, H)
    np.testing.assert_array_equal(m.camera_matrix, K750)
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.integers(0, W, 500), rng.integers(0, H, 500)]).astype(float)
    want = hard.distort(px)  # "keep": output pixel = ideal pixel of K
    got = np.column_stack([m.map_x[px[:, 1].astype(int), px[:, 0].astype(int)],
                           m.map_y[px[:, 1].astype(int), px[:, 0].astype(int)]])
    assert np.max(np.hypot(*(got - want).T)) < 1e-3


@pytest.mark.parametrize("new_camera", [None, 0.0, 1.0])
def test_interpolated_maps_match_the_exact_solution_everywhere(hard, new_camera):
    """The coarse-grid + cubic interpolation is within 0.01 px of the exact inverse at every pixel."""
    m = undistort_maps(hard, new_camera=new_camera)
    assert m.info["method"] == "interpolated"
    exact = _exact_source(hard, m)
    assert np.all(np.isfinite(exact)) and m.solved.all()
    err = np.hypot(m.map_x - exact[..., 0], m.map_y - exact[..., 1])
    assert err.max() < 0.01
    assert m.max_error_px <= m.info["tol_px"]


def test_opencv_model_maps_match_its_closed_form(hard):
    model = OpenCVModel([-0.32, 0.12, 0.001, -0.002, 0.0], centre=(321.0, 238.0), scale=(750.0, 752.0))
    c = _calib(model, K=np.array([[750.0, 0, 321.0], [0, 752.0, 238.0], [0, 0, 1]]))
    m = undistort_maps(c, new_camera=0.5)
    exact = _exact_source(c, m)
    assert np.max(np.hypot(m.map_x - exact[..., 0], m.map_y - exact[..., 1])) < 0.01


def test_exact_option_and_fast_path_agree(soft):
    a = undistort_maps(soft)
    b = undistort_maps(soft, exact=True)
    assert b.info["method"] == "exact" and b.max_error_px == 0
    assert np.max(np.abs(a.map_x - b.map_x)) < 0.01 and np.max(np.abs(a.map_y - b.map_y)) < 0.01
    np.testing.assert_array_equal(a.valid, b.valid[...])


def test_fast_path_needs_no_per_pixel_solve(hard, hard_maps):
    # a structural proxy for the <= 50 ms budget (timing itself: benchmarks/bench_remap.py)
    assert hard_maps.info["exact_pixels"] == 0 and hard_maps.info["nodes"] < 5000


def test_calibration_without_camera_matrix_uses_the_ideal_pixel_frame():
    c = _calib(truth_model("soft"), K=None)
    m = undistort_maps(c)
    np.testing.assert_array_equal(m.camera_matrix, np.eye(3))
    px = np.array([[10.0, 20.0], [320.0, 240.0], [600.0, 470.0]])
    want = c.distort(px)
    got = np.column_stack([m.map_x[px[:, 1].astype(int), px[:, 0].astype(int)],
                           m.map_y[px[:, 1].astype(int), px[:, 0].astype(int)]])
    assert np.max(np.abs(got - want)) < 1e-3


def test_explicit_camera_and_output_size(hard, hard_maps):
    Kh = K750.copy()
    Kh[:2] /= 2
    Kh[0, 2], Kh[1, 2] = (320 - 0.5) / 2, (240 - 0.5) / 2  # pixel (0,0) = centre of the top-left pixel
    m = undistort_maps(hard, new_camera=Kh, output_size=(320, 240))
    assert m.size == (320, 240) and m.map_x.shape == (240, 320)
    # output pixel o of the half-size camera is ideal pixel 2 o + 0.5 of K
    o = np.array([[10.0, 10.0], [100.0, 50.0], [300.0, 230.0]])
    want = hard.distort(2 * o + 0.5)
    got = np.column_stack([m.map_x[o[:, 1].astype(int), o[:, 0].astype(int)],
                           m.map_y[o[:, 1].astype(int), o[:, 0].astype(int)]])
    assert np.max(np.abs(got - want)) < 2e-3


# --------------------------------------------------------------------------- alpha semantics
@pytest.mark.parametrize("level", ["hard", "soft"])
@pytest.mark.parametrize("keep_aspect", [True, False])
def test_alpha0_leaves_no_invalid_output_pixel(level, keep_aspect):
    c = _calib(truth_model(level))
    m = undistort_maps(c, new_camera=0.0, keep_aspect=keep_aspect)
    assert m.valid.all() and m.valid_fraction == 1.0
    # ... and it is tight: a slightly wider view (2% lower focal length) is not fully valid
    K2 = m.camera_matrix.copy()
    K2[:2, :2] *= 0.98
    K2[0, 2] = (W - 1) / 2 - 0.98 * (((W - 1) / 2) - m.camera_matrix[0, 2])
    K2[1, 2] = (H - 1) / 2 - 0.98 * (((H - 1) / 2) - m.camera_matrix[1, 2])
    assert not undistort_maps(c, new_camera=K2).valid.all()


@pytest.mark.parametrize("level", ["hard", "soft"])
@pytest.mark.parametrize("keep_aspect", [True, False])
def test_alpha1_keeps_every_source_pixel(level, keep_aspect):
    c = _calib(truth_model(level))
    m = undistort_maps(c, new_camera=1.0, keep_aspect=keep_aspect)
    src = _pixels(W, H)
    ideal = c.undistort(src)
    o = np.column_stack([ideal, np.ones(len(ideal))]) @ (m.camera_matrix @ np.linalg.inv(K750)).T
    assert o[:, 0].min() >= -1e-6 and o[:, 1].min() >= -1e-6
    assert o[:, 0].max() <= W - 1 + 1e-6 and o[:, 1].max() <= H - 1 + 1e-6
    assert m.valid_fraction < 1.0  # the corners of the wide view have no source
    # remapping an all-ones image sees every source pixel: the valid area equals the source area
    ones = undistort_image(np.ones((H, W), np.float32), m, interpolation="nearest")
    assert ones[m.valid].min() == 1.0


def test_alpha_orders_the_field_of_view(hard):
    f = [new_camera_matrix(hard, a)[0, 0] for a in (0.0, 0.5, 1.0)]
    assert f[0] > f[1] > f[2]
    K0 = new_camera_matrix(hard, 0.0)
    assert K0[0, 0] / K0[1, 1] == pytest.approx(1.0)  # keep_aspect: square pixels stay square
    K0s = new_camera_matrix(hard, 0.0, keep_aspect=False)
    assert K0s[0, 0] != pytest.approx(K0s[1, 1], rel=1e-6)


# --------------------------------------------------------------------------- images
@pytest.fixture(scope="module")
def dots_scene():
    sim = simulate("hard", 0.0, rng=1, n_train=2, n_test=0)
    view = sim.views[0]
    board = sim.train.board
    p3 = board.object_points()
    # every third row and column: dots >= ~25 px apart, so centroid windows see one dot each
    rows, cols = np.divmod(np.arange(len(p3)), board.cols)
    keep = (rows % 3 == 0) & (cols % 3 == 0)
    ideal = project(p3, sim.camera.K, view["rvec"], view["tvec"])[keep]
    distorted = sim.train.views[0].corners[keep]
    calib = Calibration(distortion=sim.camera.distortion, image_size=sim.camera.image_size,
                        camera_matrix=sim.camera.K)
    return calib, ideal, distorted


def test_undistorted_dots_land_on_the_true_ideal_positions(dots_scene):
    """Render dots at the simulator's distorted corners, undistort the image, find the dots:
    they sit where the true pinhole camera projects the board."""
    calib, ideal, distorted = dots_scene
    img = _gaussian_dots((W, H), distorted)
    maps = undistort_maps(calib)
    out = undistort_image(img, maps)
    def away(q, m):
        return (q[:, 0] > m) & (q[:, 0] < W - 1 - m) & (q[:, 1] > m) & (q[:, 1] < H - 1 - m)

    gap = np.hypot(*(ideal[:, None] - ideal[None]).T)
    np.fill_diagonal(gap, np.inf)
    # whole dots on both sides, and no neighbour inside a centroid window (tilted views crowd them)
    inside = away(ideal, 8) & away(distorted, 6) & (gap.min(0) > 16)
    found = _centroids(out, ideal[inside], radius=6)
    err = np.hypot(*(found - ideal[inside]).T)
    assert inside.sum() > 40
    # bilinear resampling of 1.2-px dots costs ~0.01 px of centroid accuracy ("pixel locking");
    # an analytic warp of the same dots is within 0.005 px, the maps themselves within 1e-4 px
    assert np.median(err) < 0.02 and err.max() < 0.05
    # the same dots in the distorted image are far from the ideal positions
    assert np.median(np.hypot(*(distorted[inside] - ideal[inside]).T)) > 1


def _line_image(size, spacing=40, sigma=2.0):
    """Ideal image of straight horizontal and vertical Gaussian lines every ``spacing`` px."""
    w, h = size
    y = np.arange(h, dtype=float)[:, None]
    x = np.arange(w, dtype=float)[None, :]
    img = np.zeros((h, w))
    for c in np.arange(spacing / 2, h, spacing):
        img = np.maximum(img, np.exp(-(y - c) ** 2 / (2 * sigma ** 2)) * np.ones_like(x))
    for c in np.arange(spacing / 2, w, spacing):
        img = np.maximum(img, np.exp(-(x - c) ** 2 / (2 * sigma ** 2)) * np.ones_like(y))
    return img.astype(np.float32)


def _row_profile_centres(img, y0, cols, radius=7):
    off = np.arange(-radius, radius + 1)
    win = img[int(round(y0)) - radius:int(round(y0)) + radius + 1][:, cols].astype(float)
    return int(round(y0)) + (win * off[:, None]).sum(0) / win.sum(0)


def test_undistorted_image_of_a_distorted_grid_is_straight(hard):
    """Distort an image of straight lines with cv2.remap (source of each distorted pixel = its
    ideal position, closed form), undistort it with our maps: the lines are straight again."""
    ideal_img = _line_image((W, H))
    q = _pixels(W, H)
    u = hard.undistort(q).astype(np.float32)
    distorted = cv2.remap(ideal_img, u[:, 0].reshape(H, W), u[:, 1].reshape(H, W), cv2.INTER_LINEAR)
    out = undistort_image(distorted, undistort_maps(hard))
    # horizontal lines away from the vertical ones, over columns whose source is inside the image
    cols = np.array([c for c in range(30, W - 30) if (c - 20) % 40 > 10 and (c - 20) % 40 < 30])
    worst_in, worst_out = 0.0, 0.0
    for y0 in (60.0, 140.0, 220.0, 300.0, 420.0):
        centres = _row_profile_centres(out, y0, cols)
        worst_out = max(worst_out, np.max(np.abs(centres - y0)))
        bent = _row_profile_centres(distorted, y0, cols, radius=4)
        worst_in = max(worst_in, np.ptp(bent))
    assert worst_out < 0.05
    assert worst_in > 3  # sanity: the distorted lines are visibly bent
    # and the whole image comes back (two bilinear resamplings blur the 1-px lines a little)
    valid = undistort_maps(hard).valid
    assert np.abs(out - ideal_img)[valid].mean() < 0.02


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32, np.float64])
@pytest.mark.parametrize("channels", [None, 1, 3, 4])
def test_undistort_image_dtypes_and_channels(hard_maps, dtype, channels):
    rng = np.random.default_rng(3)
    shape = (H, W) if channels is None else (H, W, channels)
    img = (rng.random(shape) * 200).astype(dtype)
    out = undistort_image(img, hard_maps)
    assert out.dtype == img.dtype and out.shape == shape
    ref = cv2.remap(img, hard_maps.map_x, hard_maps.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    np.testing.assert_array_equal(out.reshape(ref.shape), ref)


def test_undistort_image_many_channels_and_border_values(hard):
    m = undistort_maps(hard, new_camera=1.0)
    img = np.ones((H, W, 6), np.float32)
    out = undistort_image(img, m, border_value=[1, 2, 3, 4, 5, 6])
    outside = ~m.valid & (m.map_x < -1)
    assert outside.any()
    np.testing.assert_array_equal(out[outside][0], [1, 2, 3, 4, 5, 6])
    assert np.all(out[m.valid] == 1)
    for interp in ("nearest", "cubic", "lanczos4"):
        assert undistort_image(img[..., :3], m, interpolation=interp).shape == (H, W, 3)


def test_undistort_image_rejects_bad_input(hard_maps):
    with pytest.raises(InputError, match="maps were built for 640x480"):
        undistort_image(np.zeros((100, 100), np.uint8), hard_maps)
    with pytest.raises(InputError, match="dtype"):
        undistort_image(np.zeros((H, W), np.int32), hard_maps)
    with pytest.raises(InputError, match="interpolation"):
        undistort_image(np.zeros((H, W), np.uint8), hard_maps, interpolation="area")
    with pytest.raises(InputError, match="border"):
        undistort_image(np.zeros((H, W), np.uint8), hard_maps, border="mirror")
    with pytest.raises(InputError, match="shape"):
        undistort_image(np.zeros((H, W, 3, 1), np.uint8), hard_maps)
    with pytest.raises(InputError, match="border_value"):
        undistort_image(np.zeros((H, W, 3), np.uint8), hard_maps, border_value=[1, 2])
    with pytest.raises(InputError, match="UndistortMaps"):
        undistort_image(np.zeros((H, W), np.uint8), {"map_x": 0})


# --------------------------------------------------------------------------- non-convergence
FW, FH = 320, 240


@pytest.fixture(scope="module")
def folded():
    """k1 > 0 in the paper's (distorted -> ideal) direction folds the map: r_ideal = r (1 - k1 r^2)
    peaks at r_ideal = 0.5443 * scale; ideal points beyond that have no distorted preimage.
    With scale 300 on a 320x240 image the unreachable region is the corners (radius > 163.3 px).
    (Small image: proving non-convergence costs the shared Newton solver its whole budget.)"""
    model = PolynomialModel([0.5, 0.0], centre=(160.0, 120.0), scale=300.0, radial=2, tangential=False)
    c = _calib(model, K=np.array([[375.0, 0, 160], [0, 375.0, 120], [0, 0, 1]]), size=(FW, FH))
    return c, undistort_maps(c)


def test_unconverged_pixels_map_to_minus_one(folded):
    c, m = folded
    r = np.hypot(*(_pixels(FW, FH) - [160, 120]).T).reshape(FH, FW)
    r_fold = 300 * 2 / 3 * np.sqrt(1 / 1.5)
    assert (~m.solved).any() and m.solved.any()
    assert np.all(r[~m.solved] > r_fold - 0.5) and m.solved[r < r_fold - 0.5].all()
    assert np.all(m.map_x[~m.solved] == -1) and np.all(m.map_y[~m.solved] == -1)
    assert not m.valid[~m.solved].any()
    exact = _exact_source(c, m)
    ok = np.isfinite(exact).all(-1)
    np.testing.assert_array_equal(ok, m.solved)  # the unsolved pixels are exactly those the solver rejects
    err = np.hypot(m.map_x - exact[..., 0], m.map_y - exact[..., 1])[ok]
    assert err.max() < 0.01
    assert m.info["cells_solved_exactly"] > 0


def test_unconverged_pixels_get_the_border_value_with_any_border_mode(folded):
    _, m = folded
    img = np.full((FH, FW), 100, np.uint8)
    for border in ("constant", "replicate", "reflect", "wrap"):
        out = undistort_image(img, m, border=border, border_value=7)
        assert np.all(out[~m.solved] == 7)
        assert np.all(out[m.valid & (m.map_x > 1) & (m.map_y > 1) & (m.map_x < FW - 2) & (m.map_y < FH - 2)] == 100)


# --------------------------------------------------------------------------- options and files
def test_undistort_maps_rejects_bad_options(hard):
    for bad in ("wide", 1.5, -0.1, True, np.eye(2), [[1, 0, 0], [0, 1, 0], [0, 0, 0]]):
        with pytest.raises(InputError):
            undistort_maps(hard, new_camera=bad)
    with pytest.raises(InputError, match="output_size"):
        undistort_maps(hard, output_size=(0, 10))
    with pytest.raises(InputError, match="tol"):
        undistort_maps(hard, tol=0)
    with pytest.raises(InputError, match="Calibration"):
        undistort_maps(truth_model("hard"))


def test_save_load_round_trip(tmp_path, hard_maps):
    p = tmp_path / "maps.npz"
    save_maps(hard_maps, p)
    m = load_maps(p)
    assert isinstance(m, UndistortMaps)
    for k in ("map_x", "map_y", "valid", "solved", "camera_matrix"):
        np.testing.assert_array_equal(getattr(m, k), getattr(hard_maps, k))
    assert m.size == hard_maps.size and m.source_size == hard_maps.source_size
    assert m.max_error_px == hard_maps.max_error_px and m.info == hard_maps.info
    assert [f.name for f in tmp_path.iterdir()] == ["maps.npz"]


def test_save_maps_is_atomic(tmp_path, hard_maps, monkeypatch):
    p = tmp_path / "maps.npz"
    p.write_bytes(b"old")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        save_maps(hard_maps, p)
    assert p.read_bytes() == b"old"
    assert [f.name for f in tmp_path.iterdir()] == ["maps.npz"]
    monkeypatch.undo()
    with pytest.raises(InputError, match="does not exist"):
        save_maps(hard_maps, tmp_path / "nope" / "maps.npz")
    assert not (tmp_path / "nope").exists()


@pytest.fixture(scope="module")
def wide_maps(hard):
    """Maps with output pixels that have no source (alpha 1: map value -1 there)."""
    m = undistort_maps(hard, new_camera=1.0)
    assert not m.valid.all()
    return m


@pytest.mark.parametrize("name", ["maps.yml", "maps.yaml", "maps.xml", "maps.json", "maps.yml.gz", "MAPS.XML", "maps.JSON.gz"])
def test_opencv_maps_round_trip(tmp_path, wide_maps, name):
    p = tmp_path / name
    save_maps(wide_maps, p)
    m = load_maps(p)
    for k in ("map_x", "map_y", "valid", "solved", "camera_matrix"):
        np.testing.assert_array_equal(getattr(m, k), getattr(wide_maps, k))
        assert getattr(m, k).dtype == getattr(wide_maps, k).dtype
    assert m.size == wide_maps.size and m.source_size == wide_maps.source_size
    assert m.max_error_px == wide_maps.max_error_px and m.info == wide_maps.info
    assert [f.name for f in tmp_path.iterdir()] == [name]
    assert (p.read_bytes()[:2] == b"\x1f\x8b") == name.endswith(".gz")
    with pytest.raises(InputError, match="lowercase"):  # OpenCV could not read it back
        save_maps(wide_maps, tmp_path / "maps.yml.GZ")
    assert [f.name for f in tmp_path.iterdir()] == [name]


def test_opencv_maps_are_what_cv_remap_applies(tmp_path, hard, wide_maps):
    """Read back by OpenCV alone (FileStorage + remap), the file undistorts as lenscal does."""
    p = tmp_path / "maps.yml.gz"
    save_maps(wide_maps, p)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    mx, my, K = fs.getNode("map_x").mat(), fs.getNode("map_y").mat(), fs.getNode("camera_matrix").mat()
    assert fs.getNode("format").string() == "lenscal.maps/1"
    assert (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())) == wide_maps.size
    fs.release()
    np.testing.assert_array_equal(K, wide_maps.camera_matrix)
    rng = np.random.default_rng(3)
    img = rng.uniform(0, 1, (H, W)).astype(np.float32)
    theirs = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    np.testing.assert_array_equal(theirs, undistort_image(img, wide_maps))
    # and the map is lenscal's model: the source of every solved output pixel, to the maps' tolerance
    exact = _exact_source(hard, wide_maps)
    ok = wide_maps.solved & wide_maps.valid
    err = np.hypot(mx - exact[..., 0], my - exact[..., 1])[ok]
    assert err.max() < 2e-3


def test_load_opencv_maps_errors(tmp_path, hard_maps):
    with pytest.raises(InputError, match="does not exist"):
        load_maps(tmp_path / "missing.yml")
    bad = tmp_path / "bad.yml"
    bad.write_text("this: [is, not\n  a: storage")
    with pytest.raises(InputError, match="not an OpenCV FileStorage"):
        load_maps(bad)
    fs = cv2.FileStorage(str(tmp_path / "calib.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.eye(3))
    fs.release()
    with pytest.raises(InputError, match="missing format, map_x"):
        load_maps(tmp_path / "calib.yml")
    save_maps(hard_maps, tmp_path / "m.xml")
    text = (tmp_path / "m.xml").read_text().replace("lenscal.maps/1", "other/2")
    (tmp_path / "m2.xml").write_text(text)
    with pytest.raises(InputError, match="other/2"):
        load_maps(tmp_path / "m2.xml")
    # a matrix whose data do not match its header, a map of the wrong size, an info that is not JSON
    text = (tmp_path / "m.xml").read_text()
    (tmp_path / "m3.xml").write_text(text.replace("<rows>480</rows>", "<rows>470</rows>", 1))
    with pytest.raises(InputError, match="m3.xml"):
        load_maps(tmp_path / "m3.xml")
    fs = cv2.FileStorage(str(tmp_path / "m4.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("format", "lenscal.maps/1"), ("map_x", np.zeros((4, 5), np.float32)),
                 ("map_y", np.zeros((4, 5), np.float32)), ("camera_matrix", np.eye(3)), ("image_width", 6),
                 ("image_height", 4), ("source_width", 6), ("source_height", 4), ("valid", np.ones((4, 5), np.uint8)),
                 ("solved", np.ones((4, 5), np.uint8)), ("info", "{not json")):
        fs.write(k, v)
    fs.release()
    with pytest.raises(InputError, match="m4.yml.*not a valid lenscal maps file"):
        load_maps(tmp_path / "m4.yml")
    (tmp_path / "m5.yml").write_text((tmp_path / "m4.yml").read_text().replace('"{not json"', '"{}"'))
    with pytest.raises(InputError, match="`map_x` must be float32 \\(4, 6\\), got float32 \\(4, 5\\)"):
        load_maps(tmp_path / "m5.yml")


def test_load_maps_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_maps(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a lenscal maps"):
        load_maps(bad)
    other = tmp_path / "other.npz"
    np.savez(other, format=np.array("something/1"), map_x=np.zeros((2, 2), np.float32))
    with pytest.raises(InputError, match="missing"):
        load_maps(other)
