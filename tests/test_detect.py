"""Chessboard detection and sub-pixel refinement (lenscal.detect), against rendered truth and real data."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from lenscal.board import Board
from lenscal.detect import (DetectionResult, detect_corners, detect_images, draw_corners, read_image,
                            refine_corners)
from lenscal.errors import EstimationError, InputError
from lenscal.evaluation.render import render_view
from lenscal.evaluation.synthetic import simulate

SMALL_K = np.array([[400.0, 0, 159.5], [0, 400.0, 119.5], [0, 0, 1]])
SMALL_BOARD = Board(rows=6, cols=9, spacing=30.0, unit="mm")


def _rms(a, b):
    return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, axis=1))))


@pytest.fixture(scope="module")
def hard():
    """Three renders of the paper's hard simulation (28 x 40 corners, 640 x 480, strong
    distortion): a near fronto-parallel view, and a strongly tilted one (~60 deg, squares down to
    ~4 px) clean and blurred + noisy."""
    sim = simulate("hard", 0.0, rng=0)
    cam = sim.camera
    out = {}
    for key, j, opts in (("flat", 10, {}), ("tilted", 5, {}), ("tilted_noisy", 5, {"blur_px": 0.7, "noise_grey": 2.0})):
        v = sim.views[j]
        img, q = render_view(sim.train.board, cam.K, cam.distortion, v["rvec"], v["tvec"], cam.image_size,
                             supersample=2, rng=7, **opts)
        out[key] = (img, q)
    return out


def _small_render(tvec=(-120.0, -75.0, 800.0), rvec=(0.3, -0.2, 0.1), size=(320, 240), **kw):
    return render_view(SMALL_BOARD, SMALL_K, None, rvec, tvec, size, supersample=2, **kw)


# ---------------------------------------------------------------------------- accuracy vs truth
def test_hard_views_found_with_truth_order_and_accuracy(hard):
    # tolerances: benchmarks/bench_detect.py measures 0.017 px RMS over the 20 views, clean and
    # with blur + noise; the tilted view has the smallest squares of these, hence the margins
    for key, rms_tol, max_tol in (("flat", 0.03, 0.1), ("tilted", 0.04, 0.2), ("tilted_noisy", 0.08, 0.5)):
        img, q = hard[key]
        r = detect_corners(img, 40, 28)
        assert isinstance(r, DetectionResult)
        assert r.found and r.count == 1120 and r.method == "grid+refine", (key, r.message)
        assert r.corners.shape == (1120, 2) and r.image_size == (640, 480)
        # row-major in board order, same orientation as the truth (no flip)
        assert _rms(r.corners, q) < rms_tol, key
        assert np.abs(r.corners - q).max() < max_tol, key


def test_our_refinement_beats_opencv_alone(hard):
    img, q = hard["flat"]
    cv = detect_corners(img, 40, 28, detectors=("sb", "classic"), refine=False)
    ours = detect_corners(img, 40, 28, detectors=("sb", "classic"))
    assert cv.found and cv.method in ("sb", "classic") and ours.method == cv.method + "+refine"
    assert _rms(ours.corners, q) < 0.03 < _rms(cv.corners, q)


def test_refine_corners_from_perturbed_start(hard):
    img, q = hard["tilted"]
    start = q + np.random.default_rng(1).normal(0, 0.3, q.shape)
    out = refine_corners(img, start, 40, 28)
    assert _rms(out, q) < 0.04
    part = start.copy()
    part[:10] = np.nan
    out = refine_corners(img, part, 40, 28)
    assert np.isnan(out[:10]).all() and np.isfinite(out[10:]).all()
    with pytest.raises(InputError, match="shape"):
        refine_corners(img, q[:-1], 40, 28)


def test_small_board_all_detectors_agree_with_truth():
    img, q = _small_render(blur_px=0.5)
    for det in ("grid", "sb", "classic"):
        r = detect_corners(img, 9, 6, detectors=(det,))
        assert r.found, (det, r.message)
        assert _rms(r.corners, q) < 0.03, det  # the same canonical order for every detector


def test_colour_fixes_the_order_of_an_asymmetric_board():
    # 9 x 6 corners (10 x 7 squares): turned by 180 deg the board looks different, so corner 0 is
    # the physical board point (0, 0) even when it is the bottom-right-most corner in the image
    img, q = _small_render(rvec=(0.2, 0.1, np.pi - 0.2), tvec=(120.0, 75.0, 800.0))
    assert q[0, 0] > q[-1, 0] and q[0, 1] > q[-1, 1]
    r = detect_corners(img, 9, 6, detectors=("grid",))
    assert r.found and _rms(r.corners, q) < 0.03


def test_square_board_is_ordered_by_a_rotation_of_the_truth():
    board = Board(rows=6, cols=6, spacing=30.0)
    img, q = render_view(board, SMALL_K, None, (0.2, -0.3, 2.0), (-75.0, -75.0, 700.0), (320, 240), supersample=2)
    r = detect_corners(img, 6, 6, detectors=("grid",))
    assert r.found
    T = q.reshape(6, 6, 2)
    rots = [np.rot90(T, k, axes=(0, 1)).reshape(-1, 2) for k in range(4)]
    assert min(_rms(r.corners, x) for x in rots) < 0.03  # a rotation, never a mirror image
    G = r.corners.reshape(6, 6, 2)
    assert G[0, 0].sum() == min(G[0, 0].sum(), G[0, -1].sum(), G[-1, 0].sum(), G[-1, -1].sum())


def test_wrong_board_size_is_not_found():
    img, _ = _small_render()
    for cols, rows in ((8, 6), (9, 5), (10, 6)):
        r = detect_corners(img, cols, rows, detectors=("grid",))
        assert not r.found and r.method == "none" and np.isnan(r.corners).all()
        assert r.corners.shape == (cols * rows, 2)
    r = detect_corners(img, 8, 6, detectors=("grid",))
    assert "has 9x6 inner corners (cols x rows), more than the 8x6 asked for" in r.message and r.board_seen == (9, 6)
    # the transposed pattern size is the same board
    assert detect_corners(img, 6, 9, detectors=("grid",)).found


def test_blank_image_and_bad_arguments():
    r = detect_corners(np.full((120, 160), 128, np.uint8), 9, 6)
    assert not r.found and "board not found" in r.message
    img, _ = _small_render()
    with pytest.raises(InputError, match="cols"):
        detect_corners(img, 1, 6)
    with pytest.raises(InputError, match="rows"):
        detect_corners(img, 9, 2.5)
    with pytest.raises(InputError, match="detector"):
        detect_corners(img, 9, 6, detectors=("harris",))
    with pytest.raises(InputError, match="channels"):
        detect_corners(np.zeros((50, 50, 2), np.uint8), 9, 6)
    with pytest.raises(InputError, match="too small"):
        detect_corners(np.zeros((4, 50), np.uint8), 9, 6)


def test_colour_16bit_and_float_inputs():
    img, q = _small_render(dtype=np.uint16)
    colour = np.dstack([img, img, img])
    for x in (img, colour, img.astype(np.float32) / 65535.0):
        r = detect_corners(x, 9, 6, detectors=("grid",))
        assert r.found and _rms(r.corners, q) < 0.03


# ---------------------------------------------------------------------------- reading images
def test_read_image_formats_and_errors(tmp_path):
    img, _ = _small_render()
    cv2.imwrite(str(tmp_path / "g.png"), img)
    cv2.imwrite(str(tmp_path / "c.jpg"), np.dstack([img, img, img]), [cv2.IMWRITE_JPEG_QUALITY, 98])
    img16 = (img.astype(np.uint16) * 257 + 100)
    cv2.imwrite(str(tmp_path / "w.tif"), img16)
    cv2.imwrite(str(tmp_path / "w.png"), img16)
    g = read_image(tmp_path / "g.png")
    assert g.dtype == np.uint8 and g.shape == (240, 320) and np.array_equal(g, img)
    c = read_image(tmp_path / "c.jpg")
    assert c.ndim == 2 and np.abs(c.astype(int) - img).mean() < 2
    for name in ("w.tif", "w.png"):
        f = read_image(tmp_path / name, dtype="float")
        assert f.dtype == np.float32
        np.testing.assert_allclose(f, img16 / 257.0, atol=1e-3)  # 16-bit precision kept
        assert read_image(tmp_path / name).dtype == np.uint8
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "dir.png").mkdir()
    for name, match in (("text.png", "not a readable image"), ("empty.png", "empty"),
                        ("missing.png", "does not exist"), ("dir.png", "folder")):
        with pytest.raises(InputError, match=match):
            read_image(tmp_path / name)
    with pytest.raises(InputError, match="dtype"):
        read_image(tmp_path / "g.png", dtype="int")
    # a path works wherever an image does
    assert detect_corners(tmp_path / "g.png", 9, 6, detectors=("grid",)).found


# ---------------------------------------------------------------------------- many images
def _write_views(folder, n=3):
    truths = []
    for k in range(n):
        img, q = _small_render(rvec=(0.3 - 0.2 * k, -0.2 + 0.15 * k, 0.1 * k), tvec=(-120.0 + 5 * k, -75.0, 800.0 + 40 * k))
        cv2.imwrite(str(folder / f"v{k}.png"), img)
        truths.append(q)
    return truths


def test_detect_images_reports_failures_and_writes_overlays(tmp_path, capfd):
    truths = _write_views(tmp_path)
    (tmp_path / "junk.png").write_text("hello")
    (tmp_path / "zero.png").write_bytes(b"")
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((240, 320), 200, np.uint8))
    out = tmp_path / "overlays"
    out.mkdir()
    obs, failures = detect_images([tmp_path], 9, 6, spacing=30.0, unit="mm", workers=2, progress=True,
                                  overlay_dir=out, detectors=("grid",))
    assert obs.names == ["v0.png", "v1.png", "v2.png"] and obs.image_size == (320, 240)
    assert obs.board == Board(rows=6, cols=9, spacing=30.0, unit="mm")
    for v, q in zip(obs.views, truths):
        assert _rms(v.corners, q) < 0.03
    assert set(failures) == {"junk.png", "zero.png", "blank.png"}
    assert "not a readable image" in failures["junk.png"] and "empty" in failures["zero.png"]
    assert "not found" in failures["blank.png"]
    assert sorted(p.name for p in out.iterdir()) == ["v0_corners.png", "v1_corners.png", "v2_corners.png"]
    assert cv2.imread(str(out / "v0_corners.png")).shape == (240, 320, 3)
    assert "6/6" in capfd.readouterr().err  # the progress bar
    # in-process gives the same result
    obs1, failures1 = detect_images(sorted(tmp_path.glob("v*.png")), 9, 6, workers=1, progress=False,
                                    detectors=("grid",))
    assert failures1 == {} and np.allclose(obs1.corners(), obs.corners())


def test_detect_images_size_mismatch_and_nothing_found(tmp_path):
    _write_views(tmp_path, 2)
    big, _ = _small_render(size=(400, 300))
    cv2.imwrite(str(tmp_path / "big.png"), big)
    with pytest.raises(InputError, match="differ in size.*320x240.*400x300"):
        detect_images(tmp_path, 9, 6, workers=1, progress=False, detectors=("grid",))
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(2):
        cv2.imwrite(str(blank / f"b{k}.png"), np.full((60, 80), 50, np.uint8))
    with pytest.raises(EstimationError, match="found in none of the 2 images") as exc:
        detect_images(blank, 9, 6, workers=1, progress=False)
    assert sorted(exc.value.failures) == ["b0.png", "b1.png"]  # every image's reason, for the CLI
    with pytest.raises(InputError, match="no image files"):
        detect_images([], 9, 6)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no image files"):
        detect_images(empty, 9, 6)
    with pytest.raises(InputError, match="workers"):
        detect_images(tmp_path, 9, 6, workers=0)
    with pytest.raises(InputError, match="overlay folder"):
        detect_images(tmp_path, 9, 6, overlay_dir=tmp_path / "nope")


def test_image_files_and_view_names(tmp_path):
    from lenscal.detect import image_files, view_names
    for name in ("img10.png", "img2.png", "IMG1.JPG", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    files = image_files(tmp_path)  # natural order, images only, not recursive
    assert [f.name for f in files] == ["IMG1.JPG", "img2.png", "img10.png"]
    assert [f.name for f in image_files([tmp_path / "img2.png", str(tmp_path)])][:2] == ["img2.png", "IMG1.JPG"]
    assert view_names([tmp_path / "a.png", tmp_path / "b.png"]) == ["a.png", "b.png"]
    assert view_names([tmp_path / "x" / "a.png", tmp_path / "y" / "a.png"])[0].endswith(str(Path("x") / "a.png"))
    with pytest.raises(InputError, match="no image files"):
        image_files(tmp_path / "sub")


def test_prediction_matrices_match_explicit_predictions():
    """The vectorised predictor of the grid growth against the explicit formulas."""
    from lenscal.detect.lattice import _predict
    rng = np.random.default_rng(0)
    pp = rng.normal(size=(12, 12, 2))
    pp[rng.random((12, 12)) < 0.3] = np.nan
    pp[:2] = pp[-2:] = np.nan
    pp[:, :2] = pp[:, -2:] = np.nan
    fi, fj = np.nonzero(np.ones((8, 8), bool))
    pred, spc, cnt = _predict(pp, fi, fj)
    for f in range(len(fi)):
        i, j = fi[f] + 2, fj[f] + 2
        P = lambda di, dj: pp[i + di, j + dj]  # noqa: E731
        cands, lat = [], []
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            p1, p2 = P(di, dj), P(2 * di, 2 * dj)
            if np.isfinite(p1).all() and np.isfinite(p2).all():
                cands.append(2 * p1 - p2)
                lat.append(np.hypot(*(p1 - p2)))
        for di, dj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            a, b, c = P(di, 0), P(0, dj), P(di, dj)
            if np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(c).all():
                cands.append(a + b - c)
                lat.append(min(np.hypot(*v) for v in (a - c, b - c, a - b, a + b - 2 * c)))
        assert cnt[f] == len(cands)
        if cands:
            assert np.allclose(pred[f], np.mean(cands, axis=0)) and np.isclose(spc[f], min(lat))
        else:
            assert not np.isfinite(spc[f])


def test_draw_corners():
    img, q = _small_render()
    vis = draw_corners(img, q, 9, 6)
    assert vis.shape == (240, 320, 3) and vis.dtype == np.uint8 and not np.array_equal(vis[..., 0], img)
    part = q.copy()
    part[5] = np.nan
    assert draw_corners(img, part, 9, 6).shape == (240, 320, 3)


# ---------------------------------------------------------------------------- real data
def test_real_opencv_stereo_left_agrees_with_opencv(shared_data):
    folder = shared_data / "opencv-stereo-left"
    ref = json.loads((folder / "corners.opencv.json").read_text())
    refs = {v["name"]: np.array(v["corners"], float) for v in ref["views"]}
    # left05 also shows a small 9x6 board on a monitor: the real (larger) board must win
    names = ["left01.jpg", "left02.jpg", "left05.jpg"]
    obs, failures = detect_images([folder / n for n in names], 9, 6, spacing=30.0, unit="mm", workers=1,
                                  progress=False)
    assert failures == {} and obs.names == names and obs.image_size == (640, 480)
    for v in obs.views:
        d = np.hypot(*(v.corners - refs[v.name]).T)  # same order as OpenCV's: no flip, in every view
        assert d.mean() < 0.3 and d.max() < 1.0, v.name


def _occlude(img, q, mask):
    """``img`` with a grey patch over the corners ``mask`` (and half a square around them)."""
    out = img.copy()
    pts = q[mask]
    step = np.median(np.hypot(*np.diff(q.reshape(28, 40, 2), axis=1).reshape(-1, 2).T))
    yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
    cover = np.zeros(img.shape[:2], bool)
    for u, v in pts:
        cover |= np.hypot(xx - u, yy - v) < 0.8 * step
    out[cover] = 128
    return out


def test_partial_board_when_corners_are_occluded(hard):
    img, q = hard["flat"]
    G = np.arange(1120).reshape(28, 40)
    hole = np.isin(np.arange(1120), G[10:14, 15:20].ravel())
    occluded = _occlude(img, q, hole)
    r = detect_corners(occluded, 40, 28)
    assert r.found and not r.complete, r.message
    assert "partial board" in r.message
    present = np.isfinite(r.corners).all(1)
    assert not present[hole].any()          # nothing reported on the patch
    assert present.sum() >= 1120 - 2 * hole.sum()
    assert np.abs(r.corners[present] - q[present]).max() < 0.2  # no corner at a wrong place
    assert not detect_corners(occluded, 40, 28, partial=False).found


def test_partial_board_needs_its_outline(hard):
    img, q = hard["flat"]
    G = np.arange(1120).reshape(28, 40)
    for hidden in (G[:, 0], G[:, :2]):  # the board's extent along a row is not seen: no partial board
        r = detect_corners(_occlude(img, q, np.isin(np.arange(1120), hidden)), 40, 28, detectors=("grid",))
        assert not r.found and r.count == 0
    # the first row hidden under grey patches: whatever is reported is the right corner (within 1 px;
    # corners at the patches' rims are biased, as with any occluder)
    r = detect_corners(_occlude(img, q, np.isin(np.arange(1120), G[0])), 40, 28, detectors=("grid",))
    ok = np.isfinite(r.corners).all(1)
    assert np.abs(r.corners[ok] - q[ok]).max() < 1.0
