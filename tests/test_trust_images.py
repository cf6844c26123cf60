"""Issue "Trust" 6: `lenscal undistort` takes folders like the other commands, and images are
written under their own names (`.JPG` stays `.JPG`); two images that would share a name are
refused before anything is written."""
import cv2
import numpy as np
import pytest

from lenscal.calibration import Calibration, save_model
from lenscal.cli import main
from lenscal.errors import InputError
from lenscal.evaluation.synthetic import truth_model
from lenscal.images import output_image_name, output_image_names


@pytest.fixture()
def model(tmp_path):
    K = np.array([[750.0, 0, 320], [0, 750, 240], [0, 0, 1]])
    save_model(Calibration(truth_model("hard"), (640, 480), K), tmp_path / "m.json")
    return tmp_path / "m.json"


def _img():
    img = np.zeros((480, 640), np.uint8)
    img[::20] = 255
    return img


def test_output_names_keep_the_input_names():
    assert output_image_name("a/IMG_0001.JPG") == "IMG_0001.JPG"
    assert output_image_name("x.Tiff") == "x.Tiff" and output_image_name("p.jpeg") == "p.jpeg"
    assert output_image_name("scan.pgm") == "scan.png"  # a format OpenCV reads but lenscal does not write
    with pytest.raises(InputError, match=r"'a/x.png' and 'b/x.png' would both be written as x.png"):
        output_image_names(["a/x.png", "b/x.png"])
    with pytest.raises(InputError, match="would both be written as s.png"):
        output_image_names(["s.pgm", "s.png"])


def test_undistort_a_folder(model, tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("a.png", "B.JPG", "c.Tiff", "d.pgm"):
        assert cv2.imwrite(str(photos / name), _img())
    (photos / "notes.txt").write_text("not an image")
    extra = tmp_path / "e.png"
    cv2.imwrite(str(extra), _img())
    out = tmp_path / "out"
    assert main(["undistort", str(photos), str(extra), "--model", str(model), "--output", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(["a.png", "B.JPG", "c.Tiff", "d.png", "e.png"])
    assert "undistorted 5 of 5 images" in capsys.readouterr().err
    assert cv2.imread(str(out / "B.JPG"), cv2.IMREAD_GRAYSCALE).shape == (480, 640)
    # an empty folder: one line, exit 2
    (tmp_path / "empty").mkdir()
    assert main(["undistort", str(tmp_path / "empty"), "--model", str(model), "--output", str(out)]) == 2
    assert "no image files given" in capsys.readouterr().err


def test_two_images_one_name_refused_before_writing(model, tmp_path, capsys):
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        cv2.imwrite(str(tmp_path / d / "x.png"), _img())
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["undistort", str(tmp_path / "a"), str(tmp_path / "b"), "--model", str(model),
                 "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "would both be written as x.png" in err[0], err
    assert not out.exists()
    # calibrate --output-dir: refused before the detection
    assert main(["calibrate", str(tmp_path / "a"), str(tmp_path / "b"), "--board", "9x6", "--output-dir",
                 str(tmp_path / "OUT"), "--workers", "1", "--no-progress"]) == 2
    assert "would both be written as x.png" in capsys.readouterr().err
    assert not (tmp_path / "OUT").exists()
