"""ChArUco boards: the board description, rendered views with exact truth, the detector's targets
(issue 12) at test scale, and the CLI round trip ``detect --charuco`` -> observations ->
``calibrate --observations``."""
import json

import cv2
import numpy as np
import pytest

from lenscal.board import CharucoBoard
from lenscal.cli import main
from lenscal.detect.charuco import detect_charuco, opencv_charuco
from lenscal.errors import InputError
from lenscal.evaluation.render_charuco import charuco_poses, render_charuco_views
from lenscal.evaluation.synthetic import level_focal, truth_model
from lenscal.observations import load_observations

SIZE = (640, 480)
CB = CharucoBoard(12, 9, spacing=20, marker=15, dictionary="DICT_5X5_100", unit="mm")


def _camera():
    f = level_focal("hard")
    return np.array([[f, 0, 320], [0, f, 240], [0, 0, 1.0]]), truth_model("hard")


@pytest.fixture(scope="module")
def views():
    K, d = _camera()
    poses = charuco_poses(CB, K, d, SIZE, 6, rng=11)
    clean = render_charuco_views(CB, K, d, SIZE, poses, rng=1, supersample=3)
    noisy = render_charuco_views(CB, K, d, SIZE, poses, rng=2, blur_px=0.7, noise_grey=2.0, supersample=3)
    return poses, clean, noisy


def _score(detect, images, truth, visible):
    found = seen = wrong = 0
    err = []
    for img, q, vis in zip(images, truth, visible):
        c = detect(img)
        ok = np.all(np.isfinite(c), 1)
        e = np.hypot(*(c - q).T)
        wrong += int((ok & ~(e <= 1.0)).sum())
        found += int((ok & vis).sum())
        seen += int(vis.sum())
        err.append(e[ok & (e <= 1.0)])
    e = np.concatenate(err)
    return found / seen, wrong, float(np.sqrt(np.mean(e ** 2)))


def test_board_ids_and_colours():
    b = CB.board
    assert (b.cols, b.rows, b.spacing, b.unit) == (11, 8, 20.0, "mm")
    ids, pts = CB.markers()
    assert len(ids) == 54 and pts.shape == (54, 4, 2)
    # a marker's corners are those of a white square, one square wide minus the gap
    side = np.hypot(*(pts[:, 1] - pts[:, 0]).T)
    np.testing.assert_allclose(side, 0.75)
    bp = CB.black_towards_plus()
    assert bp.shape == (8, 11) and bp[0, 0] != bp[0, 1] and bp[0, 0] == bp[1, 1]


@pytest.mark.parametrize("kw, msg", [
    (dict(marker=20), "smaller than the square"),
    (dict(dictionary="DICT_9X9_7"), "unknown ArUco dictionary"),
    (dict(cols=30, rows=30, dictionary="DICT_4X4_50"), "needs 450 markers"),
    (dict(cols=2), "integer >= 3"),
])
def test_board_refuses_bad_options(kw, msg):
    args = dict(cols=12, rows=9, spacing=20, marker=15, dictionary="DICT_5X5_100") | kw
    with pytest.raises(InputError, match=msg):
        CharucoBoard(**args)


def test_half_the_views_reach_the_image_corners(views):
    poses, (_, truth, visible), _ = views
    diag = np.hypot(*SIZE)
    corners = np.array([[0, 0], [SIZE[0] - 1, 0], [SIZE[0] - 1, SIZE[1] - 1], [0, SIZE[1] - 1]], float)
    part = [j for j, p in enumerate(poses) if p["partial"]]
    assert len(part) == 3
    for k, j in enumerate(part):
        assert 0.25 <= visible[j].mean() <= 0.8
        assert np.min(np.hypot(*(truth[j][visible[j]] - corners[k % 4]).T)) < 0.06 * diag


def test_targets_clean(views):
    _, (images, truth, visible), _ = views
    found, wrong, rms = _score(lambda im: detect_charuco(im, CB).corners, images, truth, visible)
    assert wrong == 0 and found >= 0.95 and rms <= 0.03, (found, wrong, rms)


def test_targets_blur_noise(views):
    _, _, (images, truth, visible) = views
    found, wrong, rms = _score(lambda im: detect_charuco(im, CB).corners, images, truth, visible)
    assert wrong == 0 and found >= 0.90 and rms <= 0.05, (found, wrong, rms)
    # better than OpenCV's own ChArUco detector on the same images (its corners come from the
    # markers' homographies; same pixel convention: within a pixel of ours)
    f_cv, _, rms_cv = _score(lambda im: opencv_charuco(im, CB), images, truth, visible)
    assert found >= f_cv and rms < rms_cv


def test_occluders_leave_no_wrong_corner(views):
    """Bars and patches across the board (a bright line through a corner is point-symmetric
    itself): the corners they touch are dropped, never moved."""
    _, _, (images, truth, visible) = views
    rng = np.random.default_rng(0)
    occluded = []
    for img in images:
        img = img.copy()
        for _ in range(4):
            x, y = (int(v) for v in rng.integers(0, [600, 440]))
            w, h = (int(v) for v in rng.integers(10, 120, 2))
            col = int(rng.choice([0, 128, 255]))
            if rng.random() < 0.5:
                cv2.rectangle(img, (x, y), (x + w, y + h), col, -1)
            else:
                cv2.line(img, (x, y), (x + 3 * w, y + h), col, int(rng.integers(2, 8)))
        occluded.append(img)
    found, wrong, _ = _score(lambda im: detect_charuco(im, CB).corners, occluded, truth, visible)
    assert wrong == 0 and found > 0.7, (found, wrong)


def test_same_pixel_convention_as_opencv(views):
    _, (images, _, _), _ = views
    ours = detect_charuco(images[0], CB).corners
    theirs = opencv_charuco(images[0], CB)
    both = np.all(np.isfinite(ours), 1) & np.all(np.isfinite(theirs), 1)
    assert both.sum() >= 20
    assert np.linalg.norm(np.median(ours[both] - theirs[both], axis=0)) < 0.1


def test_no_board_and_other_boards():
    blank = np.full((240, 320), 128, np.uint8)
    r = detect_charuco(blank, CB)
    assert not r.found and r.count == 0 and "no marker" in r.message
    K, d = _camera()
    other = CharucoBoard(12, 9, 20, 15, "DICT_4X4_100")
    poses = charuco_poses(other, K, d, SIZE, 1, partial=0.0, rng=3)
    (img,), _, _ = render_charuco_views(other, K, d, SIZE, poses, rng=0)
    assert detect_charuco(img, CB).count == 0  # another dictionary: nothing, never wrong corners
    with pytest.raises(InputError):
        detect_charuco(img, CB.board)


def test_cli_round_trip(views, tmp_path, capsys):
    _, _, (images, truth, visible) = views
    d = tmp_path / "imgs"
    d.mkdir()
    for j, img in enumerate(images):
        cv2.imwrite(str(d / f"view{j}.png"), img)
    obs_file = tmp_path / "obs.json"
    board = ["--charuco", "--board", "12x9", "--spacing", "20", "--marker", "15", "--dictionary", "DICT_5X5_100",
             "--unit", "mm"]
    assert main(["detect", str(d), *board, "--output", str(obs_file), "--no-progress", "--workers", "1"]) == 0
    raw = json.loads(obs_file.read_text())
    assert raw["format"] == "lenscal.observations/1" and raw["board"]["cols"] == 11 and raw["board"]["rows"] == 8
    assert any(c is None for v in raw["views"] for c in v["corners"])  # partial views: null where not seen
    obs = load_observations(obs_file)
    assert len(obs) == len(images)
    for v, q in zip(obs.views, truth):
        ok = v.valid
        assert np.max(np.hypot(*(v.corners[ok] - q[ok]).T)) < 0.3
    model = tmp_path / "model.json"
    assert main(["calibrate", "--observations", str(obs_file), "--model", "polynomial", "--radial", "2",
                 "--output", str(model)]) == 0
    assert json.loads(model.read_text())["format"].startswith("lenscal.model")


@pytest.mark.parametrize("extra, msg", [
    (["--charuco", "--board", "12x9", "--spacing", "20", "--marker", "20", "--dictionary", "DICT_5X5_100"],
     "smaller than the square"),
    (["--charuco", "--board", "12x9", "--spacing", "20", "--marker", "15", "--dictionary", "DICT_NOPE"],
     "unknown ArUco dictionary"),
    (["--charuco", "--board", "12x9", "--spacing", "20"], "needs --marker"),
    (["--charuco", "--board", "12", "--marker", "0.5", "--dictionary", "DICT_5X5_100"], "squares with --charuco"),
    (["--board", "11x8", "--marker", "15"], "go with --charuco"),
    (["--board", "11x8", "--legacy"], "go with --charuco"),
])
def test_cli_bad_options(tmp_path, capsys, extra, msg):
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((48, 64), np.uint8))
    for cmd in (["detect", str(img), "--output", str(tmp_path / "o.json")],
                ["calibrate", str(img), "--output", str(tmp_path / "m.json")]):
        assert main(cmd + extra + ["--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err


@pytest.mark.parametrize("rendered_legacy", [False, True])
def test_the_other_layout_is_refused_and_legacy_accepted(tmp_path, capsys, rendered_legacy):
    """A board with an even number of rows in OpenCV's legacy layout (or the current one) read
    with the other layout would give every corner its neighbour's id: refused naming --legacy
    (exit 2); with the right layout every corner within 0.3 px of the truth of its id."""
    K, d = _camera()
    board = CharucoBoard(11, 8, spacing=20, marker=15, dictionary="DICT_5X5_100", unit="mm", legacy=rendered_legacy)
    poses = charuco_poses(board, K, d, SIZE, 3, partial=0.0, rng=5)
    images, truth, _ = render_charuco_views(board, K, d, SIZE, poses, rng=6)
    folder = tmp_path / "imgs"
    folder.mkdir()
    for j, img in enumerate(images):
        cv2.imwrite(str(folder / f"view{j}.png"), img)
    opts = ["--charuco", "--board", "11x8", "--spacing", "20", "--marker", "15", "--dictionary", "DICT_5X5_100",
            "--no-progress", "--workers", "1"]
    wrong = [] if rendered_legacy else ["--legacy"]
    right = ["--legacy"] if rendered_legacy else []
    out = tmp_path / "obs.json"
    assert main(["detect", str(folder), *opts, *wrong, "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "layout" in err and ("give --legacy" if rendered_legacy else "leave out --legacy") in err, err
    assert not out.exists()
    assert main(["detect", str(folder), *opts, *right, "--output", str(out)]) == 0
    obs = load_observations(out)
    for v, q in zip(obs.views, truth):
        assert np.max(np.hypot(*(v.corners[v.valid] - q[v.valid]).T)) < 0.3
