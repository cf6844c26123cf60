"""Exports (lenscal.export): OpenCV FileStorage, ROS camera_info, model JSON; the OpenCV
conversion of the paper's polynomial model and its honestly reported error."""
import dataclasses
import json
import os
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from lenscal.calibration import Calibration
from lenscal.models import OpenCVModel
from lenscal.errors import EstimationError, InputError
from lenscal.export import (OpenCVConversion, _header_comments, _num, best_conversion, convert_to_opencv, export_json,
                            export_opencv, export_ros, export_warning, write_export)
from lenscal.remap import undistort_maps
from lenscal.evaluation.synthetic import truth_model

W, H = 640, 480
K750 = np.array([[750.0, 0, 320], [0, 750.0, 240], [0, 0, 1]])
CRIT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _calib(model, K=K750, method="truth"):
    return Calibration(distortion=model, image_size=(W, H), camera_matrix=None if K is None else K.copy(),
                       method=method)


@pytest.fixture(scope="module")
def soft():
    c = _calib(truth_model("soft"))
    return c, convert_to_opencv(c)


@pytest.fixture(scope="module")
def hard():
    c = _calib(truth_model("hard"))
    return c, convert_to_opencv(c)


def _read_fs(text):
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    assert fs.isOpened()
    return fs


def _grid(step=4):
    u, v = np.meshgrid(np.r_[np.arange(0, W - 1, step), W - 1.0], np.r_[np.arange(0, H - 1, step), H - 1.0])
    return np.column_stack([u.ravel(), v.ravel()]).astype(float)


# --------------------------------------------------------------------------- conversion error
def test_soft_distortion_converts_accurately(soft):
    _, conv = soft
    assert not conv.exact and conv.n == 5 and conv.pixels == W * H and conv.unsolved == 0
    assert conv.rms_px < 0.05 and conv.max_px < 0.2
    assert conv.fit["success"]


def test_hard_distortion_reports_its_larger_error(hard, soft):
    _, conv = hard
    assert conv.rms_px > 3 * soft[1].rms_px and conv.max_px > 0.5  # honest: not hidden
    assert "conversion" in export_opencv(hard[0], conversion=conv)
    text = export_opencv(hard[0], conversion=conv)
    assert "# WARNING" in text


@pytest.mark.parametrize("level", ["soft", "hard"])
def test_reported_error_is_the_measured_one(level, soft, hard):
    """Recompute the distorted-image error independently with cv2.projectPoints."""
    calib, conv = {"soft": soft, "hard": hard}[level]
    q = np.column_stack([np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))[i].ravel()
                         for i in (0, 1)])
    ideal = calib.undistort(q)
    xn = (ideal - K750[:2, 2]) / np.diag(K750)[:2]
    pts = np.column_stack([xn, np.ones(len(xn))]).reshape(-1, 1, 3)
    proj, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K750, conv.coefficients)
    d = np.hypot(*(proj.reshape(-1, 2) - q).T)
    assert d.max() == pytest.approx(conv.max_px, rel=1e-6, abs=1e-9)
    assert np.sqrt(np.mean(d ** 2)) == pytest.approx(conv.rms_px, rel=1e-6, abs=1e-9)
    # where over the image the file can be trusted: the share of pixels within the faithful max
    assert conv.faithful_fraction == pytest.approx(np.mean(d <= 0.5), abs=1e-9)
    assert f"within 0.5 px at {100 * conv.faithful_fraction:.3g}% of the pixels" in conv.describe()
    if level == "hard":
        assert 0.5 < conv.faithful_fraction < 1  # the hard lens's 5 coefficients miss at the image's corners


@pytest.mark.parametrize("level", ["soft", "hard"])
def test_cv2_undistort_points_agrees_within_the_reported_error(level, soft, hard):
    calib, conv = {"soft": soft, "hard": hard}[level]
    fs = _read_fs(export_opencv(calib, conversion=conv))
    K = fs.getNode("camera_matrix").mat()
    dist = fs.getNode("distortion_coefficients").mat()
    q = _grid()
    cvu = cv2.undistortPoints(q.reshape(-1, 1, 2), K, dist, P=K, criteria=CRIT).reshape(-1, 2)
    d = np.hypot(*(cvu - calib.undistort(q)).T)
    assert d.max() <= conv.max_ideal_px + 1e-6
    assert d.max() > 0.5 * conv.max_ideal_px  # the bound is tight, not a blanket number


def test_rational_and_prism_conversions_are_never_worse(hard):
    calib, c5 = hard
    c8 = convert_to_opencv(calib, coefficients=8)
    c12 = convert_to_opencv(calib, coefficients=12)
    assert c8.n == 8 and c12.n == 12
    assert c8.max_px <= c5.max_px + 1e-9
    assert c12.rms_px < c5.rms_px and c12.max_px < c5.max_px  # thin prism absorbs the centre offset
    assert np.all(np.abs(c8.coefficients) < 10) and np.all(np.abs(c12.coefficients) < 10)  # well conditioned
    assert c8.fit["start"] and "rational_kept" in c8.fit


def test_opencv_model_exports_exactly():
    model = OpenCVModel([-0.28, 0.09, 0.001, -0.0005, -0.01], centre=(320.0, 240.0), scale=(750.0, 750.0))
    c = _calib(model)
    conv = convert_to_opencv(c)
    assert conv.exact and conv.rms_px == 0 and conv.max_px == 0 and conv.max_ideal_px == 0
    np.testing.assert_array_equal(conv.coefficients, model.coeffs)
    fs = _read_fs(export_opencv(c))
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), model.coeffs)
    assert fs.getNode("conversion_error_px").getNode("max").real() == 0.0
    # 4 coefficients pad exactly to plumb_bob's 5
    c4 = _calib(OpenCVModel([-0.28, 0.09, 0.001, -0.0005], centre=(320.0, 240.0), scale=(750.0, 750.0), n=4))
    ros = export_ros(c4)
    assert "plumb_bob" in ros and "exact: 1" in ros
    # ... but an OpenCV model about another centre is fitted, and says so
    off = _calib(OpenCVModel([-0.28, 0.09, 0.0, 0.0, 0.0], centre=(330.0, 236.0), scale=(750.0, 750.0)))
    conv_off = convert_to_opencv(off)
    assert not conv_off.exact and conv_off.max_px > 0


def test_a_tilted_sensor_is_carried_by_the_14_coefficient_model():
    """A lens with a tilted sensor (OpenCV's tilted model, tauY = 3 deg) whose distortion lenscal
    holds about another centre: 12 coefficients cannot carry the tilt, 14 can, and the export
    picks 14 and writes it so that cv2 reads the 14 coefficients back."""
    tilted = OpenCVModel([-0.28, 0.09, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0.01, np.deg2rad(3.0)],
                         centre=(320.0, 240.0), scale=(750.0, 750.0), n=14)
    exact = _calib(tilted)
    conv = convert_to_opencv(exact)
    assert conv.exact and conv.n == 14 and "tauX tauY" in export_opencv(exact)
    # the same lens on K's focal lengths scaled by 1.002: no longer exact, so fitted
    K = K750.copy()
    K[0, 0] = K[1, 1] = 751.5
    c = _calib(tilted, K=K)
    c12, c14 = convert_to_opencv(c, coefficients=12), convert_to_opencv(c, coefficients=14)
    assert not c14.exact and c14.fit["tilt_kept"]
    assert c14.max_px < 0.05 < c12.max_px and c14.rms_px < 0.2 * c12.rms_px
    assert abs(c14.coefficients[13] - np.deg2rad(3.0)) < 2e-3
    chosen, table = best_conversion(c, "opencv")
    assert chosen.n == 14 and table[12].max_px > chosen.max_px
    # each model's two fits are compared on a subgrid, the better one is measured at every pixel
    assert all(t.pixels == W * H for t in table.values())
    assert abs(table[14].rms_px - c14.rms_px) < 1e-9 or table[14].region != c14.region
    fs = _read_fs(export_opencv(c, conversion=chosen))
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), chosen.coefficients)
    assert best_conversion(c, "ros")[0].n in (5, 8, "fisheye")  # ROS has no tilt


def test_the_rational_fit_keeps_its_coefficients_in_bounds(monkeypatch):
    """A distortion centre 50 px off the principal point with thin prism terms: the rational LM
    (kept: it lowers the maximum error by > 10 %) ran to coefficients of 5e4 for its last
    0.01 px; penalised (export.RIDGE_PX) they stay within 1e3 at the same conversion error."""
    import lenscal.export as ex
    from lenscal.models import PolynomialModel
    lens = PolynomialModel([-0.3, 0.1, -0.05, 0.004, -0.003, 0.01, -0.008], centre=(360.0, 215.0), scale=750.0,
                           radial=3, tangential=True, prism=True)
    c = _calib(lens)
    ridged = {n: convert_to_opencv(c, coefficients=n, region="image") for n in (12, 14)}
    monkeypatch.setattr(ex, "RIDGE_PX", 0.0)
    free = {n: convert_to_opencv(c, coefficients=n, region="image") for n in (12, 14)}
    for n in (12, 14):
        assert ridged[n].fit["rational_kept"] and free[n].fit["rational_kept"]
        assert np.abs(free[n].coefficients).max() > 1e4 > 1e3 > np.abs(ridged[n].coefficients).max()
        assert ridged[n].rms_px < 1.01 * free[n].rms_px and ridged[n].max_px < 1.05 * free[n].max_px


# --------------------------------------------------------------------------- formats
def test_opencv_yaml_is_readable_by_cv2_filestorage(soft):
    calib, conv = soft
    text = export_opencv(calib, conversion=conv)
    assert text.startswith("%YAML:1.0\n---\n")
    fs = _read_fs(text)
    np.testing.assert_array_equal(fs.getNode("camera_matrix").mat(), K750)
    np.testing.assert_array_equal(fs.getNode("distortion_coefficients").mat().ravel(), conv.coefficients)
    assert fs.getNode("distortion_coefficients").mat().shape == (1, 5)
    assert int(fs.getNode("image_width").real()) == W and int(fs.getNode("image_height").real()) == H
    err = fs.getNode("conversion_error_px")
    assert err.getNode("rms").real() == conv.rms_px and err.getNode("max").real() == conv.max_px
    assert err.getNode("max_ideal").real() == conv.max_ideal_px
    assert fs.getNode("lenscal_method").string() == "truth"
    assert fs.getNode("distortion_names").string() == "k1 k2 p1 p2 k3"


def test_opencv_maps_from_the_export_match_ours(soft):
    """cv2.initUndistortRectifyMap on the exported model vs our maps: within the conversion error."""
    calib, conv = soft
    fs = _read_fs(export_opencv(calib, conversion=conv))
    K = fs.getNode("camera_matrix").mat()
    dist = fs.getNode("distortion_coefficients").mat()
    ours = undistort_maps(calib)
    mx, my = cv2.initUndistortRectifyMap(K, dist, None, K, (W, H), cv2.CV_32FC1)
    d = np.hypot(mx - ours.map_x, my - ours.map_y)[ours.valid]
    assert d.max() <= conv.max_px + 1e-3



@pytest.mark.parametrize("n, name", [(5, "plumb_bob"), (8, "rational_polynomial")])
def test_ros_camera_info_yaml(soft, n, name):
    yaml = pytest.importorskip("yaml")
    calib, conv5 = soft
    conv = conv5 if n == 5 else convert_to_opencv(calib, coefficients=8)
    d = yaml.safe_load(export_ros(calib, conversion=conv, camera_name="front_cam"))
    assert d["image_width"] == W and d["image_height"] == H and d["camera_name"] == "front_cam"
    assert d["distortion_model"] == name
    assert d["camera_matrix"]["rows"] == 3 and d["camera_matrix"]["cols"] == 3
    np.testing.assert_array_equal(np.reshape(d["camera_matrix"]["data"], (3, 3)), K750)
    assert d["distortion_coefficients"]["cols"] == n
    np.testing.assert_array_equal(d["distortion_coefficients"]["data"], conv.coefficients)
    np.testing.assert_array_equal(np.reshape(d["rectification_matrix"]["data"], (3, 3)), np.eye(3))
    np.testing.assert_array_equal(np.reshape(d["projection_matrix"]["data"], (3, 4)),
                                  np.hstack([K750, np.zeros((3, 1))]))
    assert d["conversion_error_px"]["rms"] == conv.rms_px and d["conversion_error_px"]["max"] == conv.max_px
    assert all(isinstance(v, float) for v in d["distortion_coefficients"]["data"])


def test_ros_projection_from_undistort_maps(soft):
    yaml = pytest.importorskip("yaml")
    calib, conv = soft
    Knew = undistort_maps(calib, new_camera=0.0).camera_matrix
    d = yaml.safe_load(export_ros(calib, conversion=conv, projection=Knew))
    np.testing.assert_array_equal(np.reshape(d["projection_matrix"]["data"], (3, 4))[:, :3], Knew)


def test_numbers_round_trip_through_yaml_and_opencv():
    vals = [1e-05, -2.5e-17, 3.0, 0.0, 123456789.125, 1e22, -0.1]
    for v in vals:
        s = _num(v)
        assert "." in s and float(s) == v
    yaml = pytest.importorskip("yaml")
    assert yaml.safe_load("[" + ", ".join(_num(v) for v in vals) + "]") == vals


def test_json_export_round_trips(soft):
    calib, _ = soft
    d = json.loads(export_json(calib))
    assert d["format"] == "lenscal.model/1"
    assert Calibration.from_dict(d).to_dict() == calib.to_dict()


# --------------------------------------------------------------------------- files and errors
@pytest.mark.parametrize("fmt", ["opencv", "ros", "json"])
def test_write_export(tmp_path, soft, fmt):
    calib, conv = soft
    p = tmp_path / f"out.{fmt}"
    opts = {} if fmt == "json" else {"conversion": conv}
    got = write_export(calib, fmt, p, **opts)
    assert (got is None) == (fmt == "json")
    text = p.read_text()
    want = {"opencv": lambda: export_opencv(calib, conversion=conv),
            "ros": lambda: export_ros(calib, conversion=conv), "json": lambda: export_json(calib)}[fmt]()
    assert text == want
    assert [f.name for f in tmp_path.iterdir()] == [p.name]


def test_write_export_computes_the_conversion_when_not_given(tmp_path, soft):
    calib, conv = soft
    got = write_export(calib, "ros", tmp_path / "cam.yaml", camera_name="cam")
    assert isinstance(got, OpenCVConversion) and got.max_px == conv.max_px


def test_write_export_is_atomic(tmp_path, soft, monkeypatch):
    calib, conv = soft
    p = tmp_path / "cam.yaml"
    p.write_text("old")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        write_export(calib, "opencv", p, conversion=conv)
    assert p.read_text() == "old" and [f.name for f in tmp_path.iterdir()] == ["cam.yaml"]
    monkeypatch.undo()
    q = tmp_path / "new.yaml"
    with pytest.raises(InputError):  # failure while building the text: no file at all
        write_export(calib, "ros", q, conversion=conv, camera_name="bad name")
    with pytest.raises(InputError, match="unknown export format"):
        write_export(calib, "matlab", q)
    with pytest.raises(InputError, match="unknown option"):
        write_export(calib, "opencv", q, colour="red")
    with pytest.raises(InputError, match="does not exist"):
        write_export(calib, "json", tmp_path / "nope" / "m.json")
    assert sorted(f.name for f in tmp_path.iterdir()) == ["cam.yaml"]


def test_export_errors(soft, hard):
    calib, conv = soft
    no_k = _calib(truth_model("soft"), K=None)
    with pytest.raises(InputError, match="no camera matrix"):
        export_opencv(no_k)
    with pytest.raises(InputError, match="no camera matrix"):
        export_ros(no_k)
    assert json.loads(export_json(no_k))["camera_matrix"] is None
    with pytest.raises(InputError, match="coefficients"):
        convert_to_opencv(calib, coefficients=6)
    with pytest.raises(InputError, match="coefficients"):
        export_ros(calib, coefficients=12)
    with pytest.raises(InputError, match="camera_name"):
        export_ros(calib, conversion=conv, camera_name="my camera")
    with pytest.raises(InputError, match="coefficients"):
        export_opencv(calib, conversion=conv, coefficients=8)
    c12 = convert_to_opencv(calib, coefficients=12)
    with pytest.raises(InputError, match="takes"):
        export_ros(calib, conversion=c12)
    with pytest.raises(EstimationError, match="max_error_px"):
        export_opencv(hard[0], conversion=hard[1], max_error_px=0.1)
    with pytest.raises(InputError, match="Calibration"):
        export_opencv(truth_model("soft"))


def _fake_conversion(n, hull_rms, hull_max, rms, unsolved=0, pixels=10000):
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    m = OpenCVModel(None, centre=(320, 240), scale=(500, 500), n=n)
    return OpenCVConversion(m, K, (640, 480), rms, 10 * rms, rms, False, pixels, unsolved,
                            board_rms_px=hull_rms, board_max_px=hull_max, board_pixels=pixels // 2)


def test_best_conversion_prefers_the_faithful_model_that_strays_least_outside_the_boards(soft):
    soft = soft[0]
    # 12 coefficients fit the boards best but explode outside them: the faithful 5 is written
    table = {5: _fake_conversion(5, 0.05, 0.24, 4.8), 8: _fake_conversion(8, 0.05, 0.24, 4.8),
             12: _fake_conversion(12, 0.03, 0.11, 250.0, unsolved=2000),
             14: _fake_conversion(14, 0.03, 0.11, 260.0, unsolved=2100), "fisheye": "no fit"}
    chosen, _ = best_conversion(soft, "opencv", conversions=table)
    assert chosen is table[5]
    # fewest unsolved pixels first, then the lowest whole-image RMS
    table[8] = _fake_conversion(8, 0.06, 0.3, 0.5)
    assert best_conversion(soft, "opencv", conversions=table)[0] is table[8]
    # no faithful candidate: the best inside the hull
    table = {5: _fake_conversion(5, 2.3, 7.6, 4.6), 8: _fake_conversion(8, 2.3, 7.6, 4.6),
             12: _fake_conversion(12, 0.38, 1.1, 1.9), 14: _fake_conversion(14, 0.37, 1.0, 1.9),
             "fisheye": _fake_conversion(5, 2.4, 6.9, 4.5)}
    assert best_conversion(soft, "opencv", conversions=table)[0] is table[12]  # the tilt within 5 %: the simpler
    table[14] = _fake_conversion(14, 0.2, 0.7, 1.9)
    assert best_conversion(soft, "opencv", conversions=table)[0] is table[14]


def test_the_warning_is_for_an_unfaithful_export_only_and_names_the_residual_field(soft):
    calib = soft[0]
    faithful = _fake_conversion(12, 0.06, 0.45, 0.2)  # off by more than 0.1 px at worst, faithful still
    assert faithful.faithful and export_warning(calib, faithful) is None
    assert "WARNING" not in "\n".join(_header_comments(calib, faithful))
    for conv in (_fake_conversion(12, 0.13, 0.29, 0.2), _fake_conversion(12, 0.05, 0.6, 0.2)):
        assert not conv.faithful
        w = export_warning(calib, conv)
        assert f"off by {conv.board_rms_px:.3g} px RMS, up to {conv.board_max_px:.3g} px, inside the boards' hull" in w
        assert "residual field" not in w and "--exportable" not in w  # not a model chosen by hmldc
        assert f"# WARNING: {w}" in _header_comments(calib, conv)
    # hmldc's choice from the data: the warning names `--exportable`, or what it found when used
    bad = _fake_conversion(12, 0.13, 0.29, 0.2)
    auto = dataclasses.replace(calib, method="hmldc", options={"model": "auto"})
    assert "--exportable opencv` (or `ros`)" in export_warning(auto, bad)
    forced = dataclasses.replace(auto, options={"model": "auto", "radial": 3})
    assert "--exportable" not in export_warning(forced, bad)
    for_cv = dataclasses.replace(auto, options={"exportable": "opencv"},
                                 diagnostics={"model_selection": {"exportable": {"found": True}}})
    assert "chosen for the opencv format: `lenscal calibrate --exportable ros`" in export_warning(for_cv, bad)
    for found in ({"found": False}, {"found": True, "final": {"faithful": False}}):
        none = dataclasses.replace(auto, options={"exportable": "ros"},
                                   diagnostics={"model_selection": {"exportable": found}})
        assert "chosen with `--exportable ros` and no model the selection fitted" in export_warning(none, bad)
    # lenscal's residual field is what no OpenCV model carries: the warning says so, and how to do without
    spline = SimpleNamespace(distortion=SimpleNamespace(name="spline"), method="hmldc", options={})
    w = export_warning(spline, _fake_conversion(14, 0.115, 0.287, 0.13))
    assert "residual field" in w and "--exportable" in w and "--save-maps" in w
    # without poses the whole image is what counts
    no_hull = OpenCVConversion(faithful.model, faithful.camera_matrix, (640, 480), 0.3, 0.9, 0.5, False, 100)
    assert not no_hull.faithful and "over the image" in export_warning(calib, no_hull)
