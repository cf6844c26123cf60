"""The CLI through main(argv), in-process, with tmp_path."""
import json

import numpy as np
import pytest

from lenscal.calibration import load_model
from lenscal.cli import main, read_points_csv
from lenscal.errors import InputError


@pytest.fixture(scope="module")
def simdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--level", "hard", "--sigma", "0.1", "--seed", "0", "--output", str(d)]) == 0
    return d


def test_simulate_calibrate_undistort(simdir, tmp_path, capsys):
    model = tmp_path / "model.json"
    assert main(["calibrate", "--observations", str(simdir / "train.json"), "--method", "hmldc",
                 "--output", str(model)]) == 0
    calib = load_model(model)
    assert calib.method == "hmldc" and calib.camera_matrix is not None
    fu = calib.diagnostics["field_uncertainty"]
    err = capsys.readouterr().err
    assert f"field uncertainty (std of each pixel's undistorted position up to a homography; covers noise, not " \
           f"model error): RMS {fu['rms_px']:.4f} px over the image" in err
    pts = tmp_path / "pts.csv"
    pts.write_text("u,v\n10,20\n320.5,240.25\n")
    out = tmp_path / "ideal.csv"
    assert main(["undistort-points", "--model", str(model), "--input", str(pts), "--output", str(out)]) == 0
    q = read_points_csv(out)
    np.testing.assert_allclose(q, calib.undistort(np.array([[10, 20], [320.5, 240.25]])), atol=1e-12)
    back = tmp_path / "back.csv"
    assert main(["undistort-points", "--model", str(model), "--input", str(out), "--output", str(back),
                 "--direction", "distort"]) == 0
    np.testing.assert_allclose(read_points_csv(back), [[10, 20], [320.5, 240.25]], atol=1e-8)
    truth = json.loads((simdir / "truth.json").read_text())
    assert truth["format"] == "lenscal.truth/1" and len(truth["views"]) == 20


def _obs(simdir):
    return json.loads((simdir / "train.json").read_text())


def _bad_cases(simdir):
    d = _obs(simdir)
    text = (simdir / "train.json").read_text()
    cases = {
        "truncated": (text[: len(text) // 2], "not valid JSON"),
        "not json": ("hello, world", "not valid JSON"),
        "empty": ("", "is empty"),
    }
    def variant(name, fn, msg):
        dd = json.loads(json.dumps(d))
        fn(dd)
        cases[name] = (json.dumps(dd), msg)
    variant("format", lambda x: x.update(format="lenscal.observations/9"), "`format`")
    variant("length", lambda x: x["views"][3]["corners"].pop(), "has 1119 entries, expected 1120")
    variant("non-numeric", lambda x: x["views"][0]["corners"].__setitem__(5, ["a", 1]), "corner 5 of view")
    variant("all-null", lambda x: x["views"][2].update(corners=[None] * 1120), "no detected corners")
    variant("duplicate", lambda x: x["views"][1].update(name=x["views"][0]["name"]), "duplicate view")
    variant("few views", lambda x: x.update(views=x["views"][:2]), "at least 3 views")
    variant("few points", lambda x: x["views"][0].update(corners=[None] * 1115 + x["views"][0]["corners"][-5:]),
            "fewer than 6 corners")
    cases["infinite"] = (text.replace(str(d["views"][0]["corners"][0][0]), "Infinity", 1),
                         "corner 0 of view 'view00' is not finite: [inf, ")
    return cases


@pytest.mark.parametrize("case", ["truncated", "not json", "empty", "format", "length", "non-numeric",
                                  "all-null", "duplicate", "few views", "few points", "infinite"])
def test_bad_observations(simdir, tmp_path, capsys, case):
    content, msg = _bad_cases(simdir)[case]
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    out = tmp_path / "model.json"
    out.write_text("previous")
    capsys.readouterr()
    assert main(["calibrate", "--observations", str(bad), "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lenscal: error:") and msg in err[0], err
    assert "Traceback" not in err[0]
    assert out.read_text() == "previous"  # an existing output is left untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "model.json"]  # no temp files


@pytest.mark.parametrize("argv, msg", [
    (["--method", "zhang"], "unknown method"),
    (["--radial", "9"], "radial"),
    (["--set", "wobble=1"], "unknown option"),
    (["--refine", "most"], "invalid choice"),
])
def test_bad_options(simdir, tmp_path, capsys, argv, msg):
    out = tmp_path / "model.json"
    rc = main(["calibrate", "--observations", str(simdir / "train.json"), "--output", str(out)] + argv)
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0]
    assert not out.exists()


def test_missing_files_and_bad_csv(simdir, tmp_path, capsys):
    assert main(["calibrate", "--observations", str(tmp_path / "nope.json"), "--output", str(tmp_path / "m.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    model = tmp_path / "m.json"
    assert main(["calibrate", "--observations", str(simdir / "train.json"), "--output", str(model)]) == 0
    for content, msg in [("x,y\n1,2\n", "header must be `u,v`"), ("u,v\n1,abc\n", "not numbers"),
                         ("u,v\n1,2,3\n", "expected 2 values"), ("u,v\n1,inf\n", "finite"), ("", "empty")]:
        pts = tmp_path / "p.csv"
        pts.write_text(content)
        capsys.readouterr()
        assert main(["undistort-points", "--model", str(model), "--input", str(pts),
                     "--output", str(tmp_path / "o.csv")]) == 2
        assert msg in capsys.readouterr().err
        assert not (tmp_path / "o.csv").exists()
    (tmp_path / "notmodel.json").write_text('{"format": "other"}')
    assert main(["undistort-points", "--model", str(tmp_path / "notmodel.json"), "--input", str(pts),
                 "--output", str(tmp_path / "o.csv")]) == 2


def test_help_and_no_command(capsys):
    assert main(["--help"]) == 0
    assert "calibrate" in capsys.readouterr().out
    assert main(["calibrate", "--help"]) == 0
    assert "--centre-sigma" in capsys.readouterr().out
    assert main([]) == 2
    assert main(["frobnicate"]) == 2


def test_debug_shows_traceback(tmp_path, capsys):
    assert main(["--debug", "calibrate", "--observations", str(tmp_path / "no.json"), "--output", str(tmp_path / "m")]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_read_points_csv_errors(tmp_path):
    with pytest.raises(InputError):
        read_points_csv(tmp_path / "missing.csv")


def test_evaluate_export_undistort(simdir, tmp_path, capsys):
    model = tmp_path / "model.json"
    assert main(["calibrate", "--observations", str(simdir / "train.json"), "--output", str(model)]) == 0
    capsys.readouterr()
    out = tmp_path / "metrics.json"
    assert main(["evaluate", "--model", str(model), "--observations", str(simdir / "test.json"),
                 "--truth", str(simdir / "truth.json"), "--output", str(out)]) == 0
    text = capsys.readouterr().out
    assert "NCE" in text and "field error vs truth" in text
    m = json.loads(out.read_text())
    assert m["field"]["image"]["rms_px"] < 0.05 and m["e_d"]["mean_px"] < 0.05
    assert main(["evaluate", "--observations", str(simdir / "train.json"), "--method", "fccm", "--split", "3"]) == 0
    assert "test_e_d_px" in capsys.readouterr().out
    for fmt in ("opencv", "ros", "json"):
        dst = tmp_path / f"export.{fmt}"
        assert main(["export", "--model", str(model), "--format", fmt, "--output", str(dst)]) == 0
        assert dst.stat().st_size > 100
    assert "conversion" in capsys.readouterr().err
    # a model from another board size is refused by evaluate
    bad = json.loads((simdir / "test.json").read_text())
    bad["board"]["cols"] = 20
    bad["views"] = [dict(v, corners=v["corners"][:560]) for v in bad["views"]]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert main(["evaluate", "--model", str(model), "--observations", str(tmp_path / "bad.json")]) == 2
    assert "board" in capsys.readouterr().err


def test_undistort_images(tmp_path, capsys):
    cv2 = pytest.importorskip("cv2")
    from lenscal.calibration import Calibration, save_model
    from lenscal.evaluation.synthetic import truth_model
    K = np.array([[750.0, 0, 320], [0, 750, 240], [0, 0, 1]])
    save_model(Calibration(truth_model("hard"), (640, 480), K), tmp_path / "m.json")
    img = np.zeros((480, 640, 3), np.uint8)
    img[::20] = 255
    cv2.imwrite(str(tmp_path / "a.png"), img)
    (tmp_path / "empty.png").write_bytes(b"")
    cv2.imwrite(str(tmp_path / "small.png"), img[:100, :100])
    out = tmp_path / "out"
    rc = main(["undistort", "--model", str(tmp_path / "m.json"), str(tmp_path / "a.png"), str(tmp_path / "small.png"),
               "--output", str(out), "--alpha", "0"])
    assert rc == 0 and (out / "a.png").exists() and not (out / "small.png").exists()
    assert "small.png" in capsys.readouterr().err
    assert cv2.imread(str(out / "a.png")).shape == (480, 640, 3)
    assert main(["undistort", "--model", str(tmp_path / "m.json"), str(tmp_path / "empty.png"),
                 "--output", str(out)]) == 2
    # the remap tables for OpenCV: the same source pixels as the maps lenscal applies
    from lenscal.remap import load_maps, undistort_maps
    assert main(["undistort", "--model", str(tmp_path / "m.json"), str(tmp_path / "a.png"), "--output", str(out),
                 "--save-maps", str(tmp_path / "maps.xml.gz")]) == 0
    fs = cv2.FileStorage(str(tmp_path / "maps.xml.gz"), cv2.FILE_STORAGE_READ)
    ref = undistort_maps(load_model(tmp_path / "m.json"))
    np.testing.assert_array_equal(fs.getNode("map_x").mat(), ref.map_x)
    fs.release()
    assert load_maps(tmp_path / "maps.xml.gz").size == (640, 480)


def test_detect_and_calibrate_from_images(shared_data, tmp_path, capsys):
    folder = shared_data / "opencv-stereo-left"
    images = sorted(str(p) for p in folder.glob("*.jpg"))[:6]
    obs_file = tmp_path / "obs.json"
    assert main(["detect", *images, "--board", "9x6", "--spacing", "30", "--unit", "mm",
                 "--output", str(obs_file), "--no-progress", "--workers", "1"]) == 0
    from lenscal.observations import load_observations
    obs = load_observations(obs_file)
    ref = load_observations(folder / "corners.opencv.json")
    assert len(obs) == 6 and obs.board.cols == 9
    for v in obs.views:  # same corners as OpenCV's detections, same order
        r = ref.subset([v.name]).views[0].corners
        assert np.nanmax(np.abs(v.corners - r)) < 1.0
    model = tmp_path / "m.json"
    assert main(["calibrate", *images, "--board", "9x6", "--spacing", "30", "--unit", "mm",
                 "--output", str(model), "--no-progress", "--workers", "1"]) == 0
    assert load_model(model).camera_matrix is not None
    capsys.readouterr()
    assert main(["calibrate", *images, "--output", str(tmp_path / "x.json")]) == 2
    assert "--board" in capsys.readouterr().err
    assert main(["detect", images[0], "--board", "7x5", "--output", str(tmp_path / "y.json"),
                 "--no-progress", "--workers", "1"]) == 2
    assert not (tmp_path / "y.json").exists()


def test_a_corners_file_given_as_an_image_points_to_observations(simdir, tmp_path, capsys):
    out = tmp_path / "model.json"
    capsys.readouterr()
    assert main(["calibrate", str(simdir / "train.json"), "--output", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train.json is not an image" in err[0] and "--observations" in err[0], err
    assert not out.exists()


def test_selection_table_shows_every_member_the_outer_corner_test_scored_and_no_note_twice():
    from lenscal.cli.common import selection_lines

    def row(name, heldout, chosen=False, outer=None):
        r = {"model": name, "coefficients": 3, "heldout_rms_px": heldout, "one_to_one": True, "chosen": chosen}
        if outer is not None:
            r["extrapolation_rms_px"] = outer
        return r
    rows = [row(f"cheap {i}", 0.30 + 0.001 * i) for i in range(8)]
    rows += [row("scored late", 0.40, outer=0.7), row("picked", 0.35, chosen=True, outer=0.5)]
    note = "2 wide-angle models ...: picked; cross-validation alone: scored late"
    lines = selection_lines({"criterion": "c", "candidates": rows, "notes": [note, "other note"]}, limit=3,
                            printed=[note])
    shown = [ln.split()[0:2] for ln in lines[2:] if not ln.strip().startswith(("note", "("))]
    assert ["scored", "late"] in shown  # beyond the limit, but the outer-corner test scored it
    assert [w[0] for w in shown].count("picked") == 1  # the chosen member once
    assert sum("cheap" in ln for ln in lines) == 2  # limit 3 besides the chosen: the scored one and the best two
    assert any("<- chosen" in ln and "picked" in ln for ln in lines)
    assert not any(note in ln for ln in lines) and any("note: other note" in ln for ln in lines)
