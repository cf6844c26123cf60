"""Issue "Trust" 3 / issue 12.5: a --board that does not match the photographed board is refused
(exit 2) saying which size was seen, never calibrated from a part of the board (a different part
in different views). Rendered 9x6 views, and OpenCV's stereo sample when ../shared/data is there."""
import cv2
import pytest

from lenscal.board import Board
from lenscal.cli import main
from lenscal.detect import detect_corners, detect_images
from lenscal.errors import InputError

BOARD = Board(rows=6, cols=9, spacing=20.0, unit="mm")


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Four rendered photos of a 9x6-inner-corner board through a soft lens."""
    from lenscal.evaluation.render import render_view
    from lenscal.evaluation.synthetic import simulate
    sim = simulate("soft", 0.0, rng=3, n_train=4, n_test=0, board=BOARD, max_tilt_deg=45.0)
    d = tmp_path_factory.mktemp("photos9x6")
    for k, v in enumerate(sim.views[:4]):
        img, _ = render_view(BOARD, sim.camera.K, sim.camera.distortion, v["rvec"], v["tvec"], sim.camera.image_size,
                             supersample=1, noise_grey=1.0, rng=k)
        cv2.imwrite(str(d / f"img{k + 1}.png"), img)
    return d


def test_the_right_size_is_found(photos):
    r = detect_corners(cv2.imread(str(photos / "img1.png"), cv2.IMREAD_GRAYSCALE), 9, 6)
    assert r.found and r.complete and r.board_seen is None


@pytest.mark.parametrize("cols, rows, detectors", [(8, 6, "grid"), (9, 5, "grid"), (7, 5, "grid"),
                                                   (8, 6, ("grid", "sb", "classic"))])
def test_a_smaller_size_is_not_found_and_the_board_seen_is_named(photos, cols, rows, detectors):
    r = detect_corners(cv2.imread(str(photos / "img2.png"), cv2.IMREAD_GRAYSCALE), cols, rows, detectors=detectors)
    assert not r.found and r.count == 0
    assert r.board_seen == (9, 6)
    assert r.message.startswith(f"the chessboard in the image has 9x6 inner corners (cols x rows), more than the "
                                f"{cols}x{rows} asked for")


@pytest.mark.parametrize("window", [(slice(0, 6), slice(1, 9)), (slice(1, 5), slice(2, 7))])
def test_the_board_around_a_part_found_by_another_detector(photos, window):
    """OpenCV's detectors can return a part of a larger board: the lines of corners around it are
    predicted, refined and X-tested until the board ends."""
    from lenscal.detect.grid import _board_seen
    from lenscal.detect.saddles import _as_float_gray
    from lenscal.detect.subpixel import _Refiner
    img = cv2.imread(str(photos / "img3.png"), cv2.IMREAD_GRAYSCALE)
    full = detect_corners(img, 9, 6).corners.reshape(6, 9, 2)
    refiner = _Refiner(_as_float_gray(img))
    assert _board_seen(full[window].copy(), refiner) == (9, 6)
    assert _board_seen(full.copy(), refiner) == (9, 6)  # the whole board: nothing around it


@pytest.mark.parametrize("command", ["calibrate", "detect"])
def test_cli_wrong_board_exit_2_one_line_nothing_written(photos, tmp_path, capsys, command):
    out = tmp_path / "out.json"
    capsys.readouterr()
    assert main([command, str(photos), "--board", "8x6", "--output", str(out), "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lenscal: error: the board seen has 9x6 inner corners, --board says 8x6 (in 4 of 4 images, "
                   "e.g. img1.png): give --board 9x6"]
    assert list(tmp_path.iterdir()) == []


def test_cli_wrong_board_output_dir(photos, tmp_path, capsys):
    out = tmp_path / "OUT"
    assert main(["calibrate", str(photos), "--board", "9x5", "--output-dir", str(out), "--workers", "1",
                 "--no-progress"]) == 2
    assert "the board seen has 9x6 inner corners, --board says 9x5" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_real_photos_of_a_9x6_board(shared_data):
    folder = shared_data / "opencv-stereo-left"
    files = sorted(folder.glob("left0[1-4].jpg"))
    if len(files) < 4:
        pytest.skip("opencv-stereo-left is incomplete")
    with pytest.raises(InputError, match=r"the board seen has 9x6 inner corners \(cols x rows\), not the 8x6 asked "
                                         r"for \(in 4 of 4 images, e.g. left01.jpg\)") as e:
        detect_images(files, 8, 6, workers=1, progress=False)
    assert e.value.board_seen == (9, 6) and e.value.images == [f.name for f in files]
    # left11/left13 also show a small picture of the board on a monitor: the board, the largest, wins
    for name in ("left11.jpg", "left13.jpg"):
        r = detect_corners(str(folder / name), 8, 6)
        assert r.board_seen == (9, 6) and not r.found, (name, r.message)
    # OpenCV's classic detector takes an 8x6 part of the 9x6 board: seen around it
    r = detect_corners(str(folder / "left02.jpg"), 8, 6, detectors=("classic",))
    assert r.board_seen == (9, 6) and not r.found and "classic found 8x6 of them" in r.message
