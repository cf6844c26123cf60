"""`lenscal calibrate PHOTOS --output-dir OUT`: one command from a folder of photos to the model,
the undistorted photos, the report and the exports; per-image failures, bad input, all or nothing.
Small rendered images (640x480, a 9x7 board, 6 views) keep it fast; one run makes the report."""
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from lenscal.board import Board
from lenscal.calibration import load_model
from lenscal.cli import main
from lenscal.errors import InputError
from lenscal.observations import load_observations

BOARD = Board(rows=7, cols=9, spacing=20.0, unit="mm")
N_VIEWS = 6


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """A folder of rendered photos (img1.png .. img7.png), a photo without a board, a text file."""
    from lenscal.evaluation.render import render_view
    from lenscal.evaluation.synthetic import simulate
    sim = simulate("soft", 0.0, rng=4, n_train=N_VIEWS, n_test=0, board=BOARD)
    d = tmp_path_factory.mktemp("photos")
    for k, v in enumerate(sim.views[:N_VIEWS]):
        img, _ = render_view(BOARD, sim.camera.K, sim.camera.distortion, v["rvec"], v["tvec"], sim.camera.image_size,
                             supersample=1, noise_grey=1.0, rng=k)
        cv2.imwrite(str(d / f"img{k + 1}.png"), img)
    cv2.imwrite(str(d / "wall.png"), np.full((480, 640), 128, np.uint8))  # no board
    (d / "notes.txt").write_text("not an image")  # not an image extension: ignored in a folder
    return d


def _args(photos, out, *extra):
    return ["calibrate", str(photos), "--board", "9x7", "--spacing", "20", "--unit", "mm", "--output-dir", str(out),
            "--workers", "1", "--no-progress", *extra]


def _leftovers(folder):
    return [p.name for p in Path(folder).iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def run(photos, tmp_path_factory):
    """One successful run; returns (OUT, stderr, exit code)."""
    base = tmp_path_factory.mktemp("run")
    out = base / "OUT"
    import contextlib
    import io
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(_args(photos, out, "--output", str(base / "copy-model.json")))
    return out, err.getvalue(), rc


def test_one_command_writes_everything(run, photos):
    out, err, rc = run
    assert rc == 0, err
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["observations.json", "model.json", "undistorted", "report.html", "opencv.yaml", "ros.yaml",
                            ".lenscal-manifest.json"])
    obs = load_observations(out / "observations.json")
    assert len(obs) == N_VIEWS and obs.board.cols == 9 and obs.board.rows == 7
    calib = load_model(out / "model.json")
    assert calib.camera_matrix is not None and calib.image_size == (640, 480)
    # every readable photo undistorted, the one without a board too; same size and format
    und = sorted(p.name for p in (out / "undistorted").iterdir())
    assert und == sorted([f"img{k + 1}.png" for k in range(N_VIEWS)] + ["wall.png"])
    assert cv2.imread(str(out / "undistorted" / "img1.png")).shape[:2] == (480, 640)
    page = (out / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "data:image/png;base64," in page
    yml = (out / "opencv.yaml").read_text()
    assert "camera_matrix" in yml and "distortion_coefficients" in yml
    assert "camera_matrix" in (out / "ros.yaml").read_text()
    # the model is also where --output said
    assert json.loads((out.parent / "copy-model.json").read_text()) == json.loads((out / "model.json").read_text())
    assert not _leftovers(out.parent)


def test_summary_names_failures_and_gives_held_out_error(run):
    _, err, _ = run
    assert "wall.png" in err  # the photo without a board, by name
    assert f"views: {N_VIEWS} of {N_VIEWS + 1} images used" in err
    assert "reprojection error" in err and "RMS" in err
    assert "held-out (5-fold cross-validation" in err
    assert "conversion error" in err  # the OpenCV/ROS export is an approximation: say by how much
    assert "notes.txt" not in err  # a folder's non-images are not photos


def test_report_and_model_carry_the_held_out_error_printed(run):
    """Issue 11.6: the report shows the held-out error the CLI prints (one computation, in model.json)."""
    import html
    out, err, _ = run
    line = next(x for x in err.splitlines() if x.startswith("held-out ("))
    h = load_model(out / "model.json").diagnostics["held_out"]
    assert h["kfold"] == 5 and len(h["folds"]) == 5 and f"{h['mean_error_px']:.4f} px" in line
    assert line in html.unescape((out / "report.html").read_text())


def test_rerun_removes_only_what_lenscal_wrote(photos, tmp_path, capsys):
    """Issue "Trust" 4: a re-run removes only the files the earlier run listed in its manifest."""
    import shutil
    from lenscal.cli.photos import MANIFEST, read_manifest
    out = tmp_path / "OUT"
    # the user's own files, there before lenscal and put in afterwards, at the top and in sub-folders
    (out / "undistorted").mkdir(parents=True)
    (out / "undistorted" / "before.png").write_bytes(b"mine")
    (out / "report.html").write_text("not lenscal's")  # a lenscal name, but no manifest lists it
    assert main(_args(photos, out, "--kfold", "0", "--no-report")) == 0
    first = read_manifest(out)
    assert "model.json" in first and "undistorted/img6.png" in first and "undistorted/wall.png" in first
    assert "undistorted/before.png" not in first and "report.html" not in first
    (out / "mine.txt").write_text("keep me")
    (out / "undistorted" / "mine.png").write_bytes(b"mine")
    (out / "undistorted" / "sub").mkdir()
    (out / "undistorted" / "sub" / "deep.txt").write_text("mine")
    (out / "undistorted" / "img5.png").write_bytes(b"edited by the user")  # lenscal's, changed since
    # the second run: fewer photos (img5, img6 and wall.png no longer given)
    fewer = tmp_path / "fewer"
    fewer.mkdir()
    for k in range(1, 5):
        shutil.copy(photos / f"img{k}.png", fewer)
    capsys.readouterr()
    assert main(_args(fewer, out, "--kfold", "0", "--no-report")) == 0
    und = sorted(p.relative_to(out / "undistorted").as_posix() for p in (out / "undistorted").rglob("*"))
    assert und == ["before.png", "img1.png", "img2.png", "img3.png", "img4.png", "img5.png", "mine.png", "sub",
                   "sub/deep.txt"]
    assert (out / "undistorted" / "img5.png").read_bytes() == b"edited by the user"
    assert (out / "mine.txt").read_text() == "keep me" and (out / "report.html").read_text() == "not lenscal's"
    second = read_manifest(out)
    assert sorted(second) == sorted(["observations.json", "model.json", "opencv.yaml", "ros.yaml"]
                                    + [f"undistorted/img{k}.png" for k in range(1, 5)])
    assert load_model(out / "model.json").camera_matrix is not None
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == [MANIFEST]
    assert not _leftovers(tmp_path) and not _leftovers(out)


def test_commit_dir_manifest(tmp_path):
    """The move itself: results replaced, stale results of an earlier run (listed, unchanged)
    removed, a folder where a file goes refused before anything moves."""
    from lenscal.cli.photos import commit_dir, read_manifest

    def made(files):
        tmp = tmp_path / ".OUT.x.tmp"
        for rel, text in files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_text(text)
        return tmp
    out = tmp_path / "OUT"
    commit_dir(made({"model.json": "1", "report.html": "r1", "undistorted/a.png": "a1"}), out)
    assert sorted(read_manifest(out)) == ["model.json", "report.html", "undistorted/a.png"]
    (out / "notes.txt").write_text("mine")
    commit_dir(made({"model.json": "2", "undistorted/b.png": "b2"}), out)
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if not p.name.startswith(".")) == [
        "model.json", "notes.txt", "undistorted", "undistorted/b.png"]
    assert (out / "model.json").read_text() == "2" and sorted(read_manifest(out)) == ["model.json",
                                                                                      "undistorted/b.png"]
    (out / "undistorted" / "c.png").mkdir()
    tmp = made({"model.json": "3", "undistorted/c.png": "c3"})
    with pytest.raises(InputError, match=r"c.png' exists and is a folder"):
        commit_dir(tmp, out)
    assert (out / "model.json").read_text() == "2"  # nothing moved
    # a manifest naming paths outside OUT is not followed
    (tmp_path / "precious.txt").write_text("mine")
    (out / ".lenscal-manifest.json").write_text(json.dumps(
        {"format": "lenscal.manifest/1", "files": {"../precious.txt": "x", "/etc/passwd": "x"}}))
    assert read_manifest(out) == {}


def test_failure_leaves_no_partial_output(photos, tmp_path, capsys, monkeypatch):
    import lenscal.report as report

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(report, "write_report", boom)
    out = tmp_path / "OUT"
    assert main(_args(photos, out, "--kfold", "0")) == 2
    assert "disk full" in capsys.readouterr().err
    assert not out.exists() and not _leftovers(tmp_path)
    # an existing OUT stays as it was
    out.mkdir()
    (out / "model.json").write_text("{}")
    assert main(_args(photos, out, "--kfold", "0")) == 2
    assert sorted(p.name for p in out.iterdir()) == ["model.json"] and (out / "model.json").read_text() == "{}"
    assert not _leftovers(tmp_path)


def test_nothing_usable_exit_2(tmp_path, capsys):
    d = tmp_path / "photos"
    d.mkdir()
    cv2.imwrite(str(d / "a.png"), np.full((120, 160), 200, np.uint8))
    (d / "b.png").write_bytes(b"")  # zero bytes
    (d / "c.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "OUT"
    assert main(["calibrate", str(d), "--board", "9x7", "--output-dir", str(out), "--workers", "1",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "b.png" in err and "c.jpg" in err and "empty" in err
    assert "found in none" in err
    assert not out.exists() and not _leftovers(tmp_path)


@pytest.mark.parametrize("case, msg", [
    ("out-is-file", "not a folder"),
    ("no-output", "--output-dir"),
    ("observations", "--output-dir needs the images"),
    ("kfold-1", "--kfold"),
    ("alpha-alone", "go with --output-dir"),
    ("bad-alpha", "--alpha must be in [0, 1]"),
    ("no-parent", "does not exist"),
])
def test_bad_input(case, msg, photos, tmp_path, capsys):
    out = tmp_path / "OUT"
    if case == "out-is-file":
        out.write_text("x")
        argv = _args(photos, out)
    elif case == "no-output":
        argv = ["calibrate", str(photos), "--board", "9x7", "--workers", "1", "--no-progress"]
    elif case == "observations":
        (tmp_path / "obs.json").write_text("{}")
        argv = ["calibrate", "--observations", str(tmp_path / "obs.json"), "--output-dir", str(out)]
    elif case == "kfold-1":
        argv = _args(photos, out, "--kfold", "1")
    elif case == "alpha-alone":
        argv = ["calibrate", str(photos), "--board", "9x7", "--output", str(tmp_path / "m.json"), "--alpha", "0"]
    elif case == "bad-alpha":
        argv = _args(photos, out, "--alpha", "2", "--kfold", "0")
    else:
        argv = _args(photos, tmp_path / "missing" / "OUT")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert msg in err[-1] and err[-1].startswith("lenscal: error:")
    assert case == "out-is-file" or not out.exists()
    assert not _leftovers(tmp_path)


def test_output_model_only_still_works(photos, tmp_path, capsys):
    model = tmp_path / "m.json"
    files = sorted(str(p) for p in photos.glob("img*.png"))[:4]
    assert main(["calibrate", *files, "--board", "9x7", "--output", str(model), "--workers", "1",
                 "--no-progress"]) == 0
    assert load_model(model).camera_matrix is not None
    assert sorted(os.listdir(tmp_path)) == ["m.json"]
