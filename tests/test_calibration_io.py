"""Calibration results: lenscal.model/1 dict and file round trips, and malformed model files."""
import copy
import json
import os

import numpy as np
import pytest

from lenscal import Board, Calibration, InputError, load_model, save_model
from lenscal.calibration import FORMAT_MODEL
from lenscal.models import OpenCVModel, PolynomialModel


def poly_calibration():
    m = PolynomialModel([-0.3, -0.045, -0.005, -0.00025, 0.001, 0.001], centre=(305.123456789, 257.1),
                        scale=750.0, radial=2, tangential=True, prism=True)
    K = np.array([[750.0000001, 0.1, 320.3], [0.0, 749.9, 240.7], [0.0, 0.0, 1.0]])
    return Calibration(
        distortion=m, image_size=(640, 480), camera_matrix=K, board=Board(28, 40, 7.5, "mm"), method="mldc",
        options={"loss": "huber", "f_scale": 1.0, "radial": 2, "centre": "free", "flags": [1, 2]},
        diagnostics={"cost": 0.1 + 0.2, "iterations": 17, "per_view_rms": [0.12, 0.13], "converged": True,
                     "nested": {"a": [1.5, {"b": None}]}},
        poses={"view00": {"rvec": [0.1, -0.2, 0.3], "tvec": [10.0, 20.0, 300.0]}})


def opencv_calibration():
    m = OpenCVModel([-0.28088116148372966, 0.025172448309350542, 0.0012165704206999598,
                     -0.00013548579033167719, 0.16344742989549432], centre=(342.48713656206417, 233.85621483667413),
                    scale=(532.8269254204805, 532.9457148226584), n=5)
    return Calibration(distortion=m, image_size=(640, 480), method="fccm")


@pytest.fixture(params=["polynomial", "opencv"])
def calib(request):
    return poly_calibration() if request.param == "polynomial" else opencv_calibration()


def assert_same(a: Calibration, b: Calibration):
    assert a.distortion == b.distortion
    assert a.image_size == b.image_size
    if a.camera_matrix is None:
        assert b.camera_matrix is None
    else:
        np.testing.assert_array_equal(a.camera_matrix, b.camera_matrix)
    assert a.board == b.board
    assert (a.method, a.options, a.diagnostics, a.poses) == (b.method, b.options, b.diagnostics, b.poses)


def test_dict_round_trip_exact(calib):
    d = calib.to_dict()
    assert d["format"] == FORMAT_MODEL == "lenscal.model/1"
    back = Calibration.from_dict(d)
    assert_same(back, calib)
    assert back.to_dict() == d
    via_json = Calibration.from_dict(json.loads(json.dumps(d)))
    assert via_json.to_dict() == d
    assert_same(via_json, calib)


def test_dict_contents():
    d = poly_calibration().to_dict()
    assert d["image_size"] == [640, 480]
    assert d["distortion"]["name"] == "polynomial" and d["distortion"]["closed_form"] == "undistort"
    assert d["distortion"]["scale"] == [750.0, 750.0]
    assert d["distortion"]["params"]["k1"] == -0.3
    assert d["camera_matrix"][0][0] == 750.0000001
    assert d["board"] == {"rows": 28, "cols": 40, "spacing": 7.5, "unit": "mm"}
    assert d["method"] == "mldc" and d["poses"]["view00"]["tvec"] == [10.0, 20.0, 300.0]
    d2 = opencv_calibration().to_dict()
    assert d2["camera_matrix"] is None and d2["board"] is None
    assert d2["distortion"]["closed_form"] == "distort"


def test_numpy_values_become_json():
    c = Calibration(distortion=opencv_calibration().distortion, image_size=(640, 480),
                    diagnostics={"rms": np.float64(0.25), "n": np.int64(3), "ok": np.bool_(True),
                                 "arr": np.arange(3), "nan": float("nan"), "t": (1, 2)})
    d = c.to_dict()
    json.dumps(d, allow_nan=False)  # strict JSON
    assert d["diagnostics"] == {"rms": 0.25, "n": 3, "ok": True, "arr": [0, 1, 2], "nan": None, "t": [1, 2]}
    assert type(d["diagnostics"]["n"]) is int and type(d["diagnostics"]["ok"]) is bool


def test_save_load_round_trip(calib, tmp_path):
    p = tmp_path / "model.json"
    save_model(calib, p)
    back = load_model(p)
    assert_same(back, calib)
    assert back.to_dict() == calib.to_dict()
    q = np.random.default_rng(0).uniform([0, 0], [639, 479], (50, 2))
    np.testing.assert_array_equal(back.undistort(q), calib.undistort(q))
    np.testing.assert_array_equal(back.distort(q), calib.distort(q))
    p2 = tmp_path / "model2.json"
    save_model(back, p2)
    assert p2.read_bytes() == p.read_bytes()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["model.json", "model2.json"]


def test_save_is_atomic(tmp_path, monkeypatch):
    p = tmp_path / "model.json"
    save_model(opencv_calibration(), p)
    before = p.read_bytes()

    def boom(src, dst):
        raise OSError("simulated")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        save_model(poly_calibration(), p)
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert [x.name for x in tmp_path.iterdir()] == ["model.json"]


def test_undistort_distort_delegate(calib):
    q = np.array([[10.0, 20.0], [600.0, 400.0]])
    np.testing.assert_array_equal(calib.undistort(q), calib.distortion.undistort(q))
    np.testing.assert_array_equal(calib.distort(q), calib.distortion.distort(q))
    assert "Calibration(method=" in repr(calib)


# ---------------------------------------------------------------------------- malformed
def _mut(**changes):
    def f(d):
        for k, v in changes.items():
            if v is KeyError:
                del d[k]
            else:
                d[k] = v
    return f


BAD = [
    ("wrong-format", _mut(format="lenscal.observations/1"),
     "`format` is 'lenscal.observations/1', expected 'lenscal.model/1'"),
    ("no-format", _mut(format=KeyError), "`format` is None, expected 'lenscal.model/1'"),
    ("old-format", _mut(format="lenscal.model/0"), "`format` is 'lenscal.model/0'"),
    ("no-distortion", _mut(distortion=KeyError), "missing `distortion`"),
    ("no-image-size", _mut(image_size=KeyError), "missing `image_size`"),
    ("size-short", _mut(image_size=[640]), r"`image_size` must be \[width, height\]"),
    ("size-negative", _mut(image_size=[-640, 480]), "`image_size` width must be a positive integer, got -640"),
    ("size-fraction", _mut(image_size=[640, 480.5]), "`image_size` height must be a positive integer, got 480.5"),
    ("size-string", _mut(image_size=["640", "480"]), "`image_size` width must be a positive integer"),
    ("K-shape", _mut(camera_matrix=[[1, 2], [3, 4]]), "`camera_matrix` must be 3x3 numbers"),
    ("K-text", _mut(camera_matrix=[["750", "0", "320"]] * 3), "`camera_matrix` must be 3x3 finite numbers"),
    ("K-null-entry", _mut(camera_matrix=[[750, 0, None], [0, 750, 240], [0, 0, 1]]),
     "`camera_matrix` must be 3x3 finite numbers"),
    ("distortion-unknown", None, "unknown distortion model 'brown'"),
    ("distortion-not-object", _mut(distortion="polynomial"), "distortion model must be an object"),
    ("board-bad", _mut(board={"rows": 1, "cols": 5}), "board `rows` must be an integer >= 2"),
    ("method-not-string", _mut(method=3), "`method` must be a string, got 3"),
    ("options-list", _mut(options=[["loss", "huber"]]), "`options` must be an object, got list"),
    ("diagnostics-number", _mut(diagnostics=3), "`diagnostics` must be an object, got int"),
    ("poses-list", _mut(poses=[[1, 2]]), "`poses` must be an object, got list"),
]


@pytest.mark.parametrize("label, mutate, match", BAD, ids=[b[0] for b in BAD])
def test_malformed_model(tmp_path, label, mutate, match):
    d = poly_calibration().to_dict()
    if mutate is None:
        d["distortion"]["name"] = "brown"
    else:
        mutate(d)
    with pytest.raises(InputError, match=match):
        Calibration.from_dict(copy.deepcopy(d))
    p = tmp_path / f"{label}.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=match):
        load_model(p)


def test_malformed_message_names_the_file(tmp_path):
    d = poly_calibration().to_dict()
    d["format"] = "other"
    p = tmp_path / "broken-model.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match="model file '.*broken-model.json': `format` is 'other'"):
        load_model(p)


@pytest.mark.parametrize("text, match", [
    ("", "is empty"),
    ("{", "is not valid JSON"),
    ('{"format": "lenscal.model/1", "image_size": [640, NaN]}', "non-standard JSON number NaN"),
    ("[]", "expected a JSON object with format 'lenscal.model/1'"),
])
def test_bad_model_files(tmp_path, text, match):
    p = tmp_path / "m.json"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        load_model(p)


def test_missing_model_file(tmp_path):
    with pytest.raises(InputError, match="model file .* does not exist"):
        load_model(tmp_path / "none.json")


def test_optional_fields_may_be_absent_or_null():
    d = opencv_calibration().to_dict()
    for k in ("camera_matrix", "board", "method", "options", "diagnostics", "poses"):
        del d[k]
    c = Calibration.from_dict(d)
    assert c.camera_matrix is None and c.board is None and c.method == ""
    assert c.options == {} and c.diagnostics == {} and c.poses == {}
    d2 = opencv_calibration().to_dict()
    d2.update(options=None, diagnostics=None, poses=None)
    assert Calibration.from_dict(d2).options == {}
