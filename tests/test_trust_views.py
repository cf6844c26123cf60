"""Issue "Trust": degenerate and duplicate views are set aside by the one validator (every method
alike, named in a warning), too few distinct views is bad input (exit 2), corners outside the
image or non-physical are refused naming the view and the corner, on the API and the file path."""
import json
import re

import numpy as np
import pytest

from lenscal import InputError, Observations, View, load_observations
from lenscal.cli import main
from lenscal.errors import InsufficientDataError
from lenscal.evaluation.synthetic import simulate
from lenscal.methods import METHODS, calibrate

pytestmark = pytest.mark.filterwarnings("error")  # no raw numpy warning on any of these inputs


@pytest.fixture(scope="module")
def sim():
    s = simulate("hard", 0.1, rng=0)
    return s.train.subset(range(8))  # 8 views keep every method quick


def _replace(obs, changes):
    views = [View(v.name, changes.get(j, v.corners)) for j, v in enumerate(obs.views)]
    return Observations(obs.image_size, obs.board, views)


def _degenerate(obs):
    """View 3 a copy of view 1, view 5 on one line, view 6 all at one point (with 1e-3 px noise)."""
    rng = np.random.default_rng(0)
    line = obs.views[5].corners.copy()
    line[:, 1] = 200.0 + 0.25 * line[:, 0]
    point = np.full_like(obs.views[6].corners, 300.0) + 1e-3 * rng.standard_normal(obs.views[6].corners.shape)
    return _replace(obs, {3: obs.views[1].corners.copy(), 5: line, 6: point})


@pytest.mark.parametrize("method", list(METHODS))
def test_degenerate_views_set_aside_and_named(sim, method):
    bad = _degenerate(sim)
    c = calibrate(bad, method=method)
    names = bad.names
    aside = c.diagnostics["set_aside_views"]
    assert set(aside) == {names[3], names[5], names[6]}
    assert names[1] in aside[names[3]] and "duplicate" in aside[names[3]]
    assert "one line" in aside[names[5]] and "coincide" in aside[names[6]]
    w = c.diagnostics["warnings"]
    for k in (3, 5, 6):
        assert sum(f"view {names[k]} set aside" in x for x in w) == 1
    # never fitted: the result is that of the remaining views, exactly
    clean = calibrate(sim.subset([0, 1, 2, 4, 7]), method=method)
    np.testing.assert_array_equal(c.distortion.theta, clean.distortion.theta)
    assert set(c.poses) == set(clean.poses)


def test_valid_views_unchanged(sim):
    c = calibrate(sim, method="fccm")
    assert "set_aside_views" not in c.diagnostics
    assert not any("set aside" in w for w in c.diagnostics.get("warnings", []))


def test_near_duplicate_is_a_duplicate_but_a_pixel_apart_is_not(sim):
    d = _replace(sim, {2: sim.views[0].corners + 1e-7})
    assert set(calibrate(d, method="fccm").diagnostics["set_aside_views"]) == {sim.names[2]}
    d = _replace(sim, {2: sim.views[0].corners + 0.5})
    assert "set_aside_views" not in calibrate(d, method="fccm").diagnostics


@pytest.mark.parametrize("method", list(METHODS))
def test_all_duplicates_is_insufficient_data(sim, method):
    dup = _replace(sim, {j: sim.views[0].corners for j in range(1, len(sim))})
    with pytest.raises(InsufficientDataError, match=rf"8 given, 1 distinct: 7 duplicates of view {sim.names[0]}"):
        calibrate(dup, method=method)
    # two distinct, the rest copies: still too few
    two = _replace(sim, {j: sim.views[j % 2].corners for j in range(2, len(sim))})
    with pytest.raises(InsufficientDataError, match="need at least 3 distinct views"):
        calibrate(two, method=method)


def _write(obs, path):
    path.write_text(json.dumps(obs.to_dict()))
    return path


@pytest.mark.parametrize("method", list(METHODS))
def test_cli_too_few_views_exit_2_for_every_method(sim, tmp_path, capsys, method):
    dup = _write(_replace(sim, {j: sim.views[0].corners for j in range(1, len(sim))}), tmp_path / "dup.json")
    two = _write(sim.subset([0, 1]), tmp_path / "two.json")
    out = tmp_path / "m.json"
    for f, msg in ((dup, "7 duplicates of view"), (two, "need at least 3 views")):
        capsys.readouterr()
        assert main(["calibrate", "--observations", str(f), "--output", str(out), "--method", method]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("lenscal: error:") and msg in err[0], err
        assert not out.exists()


def test_cli_prints_the_set_aside_views(sim, tmp_path, capsys):
    f = _write(_degenerate(sim), tmp_path / "deg.json")
    capsys.readouterr()
    assert main(["calibrate", "--observations", str(f), "--output", str(tmp_path / "m.json"),
                 "--method", "fccm"]) == 0
    err = capsys.readouterr().err
    for k in (3, 5, 6):
        assert f"warning: view {sim.names[k]} set aside" in err
    assert "fccm: 5 views" in err


# ----------------------------------------------------------------- corners outside the image
def test_corner_outside_the_image_api(sim):
    c = sim.views[2].corners.copy()
    c[17] = [612.0, 700.2]
    bad = _replace(sim, {2: c})
    for method in METHODS:
        with pytest.raises(InputError, match=rf"view {sim.names[2]}: corner 17 at \(612.0, 700.2\) is outside "
                                             r"the 640x480 image"):
            calibrate(bad, method=method)


def test_corner_just_outside_within_the_margin_is_accepted(sim):
    c = sim.views[2].corners.copy()
    c[0] = [-2.0, 481.0]  # within 0.5 % of the diagonal (4 px) of the border
    assert calibrate(_replace(sim, {2: c}), method="fccm").camera_matrix is not None
    c[0] = [-6.0, 100.0]
    with pytest.raises(InputError, match="outside the 640x480 image"):
        calibrate(_replace(sim, {2: c}), method="fccm")


def test_corner_outside_the_image_file(sim, tmp_path, capsys):
    d = sim.to_dict()
    d["views"][4]["corners"][9] = [-50.0, 20.0]
    f = tmp_path / "out.json"
    f.write_text(json.dumps(d))
    with pytest.raises(InputError, match=rf"out.json': view {sim.names[4]}: corner 9 at \(-50.0, 20.0\) is outside"):
        load_observations(f)
    capsys.readouterr()
    assert main(["calibrate", "--observations", str(f), "--output", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "corner 9 at (-50.0, 20.0) is outside the 640x480 image" in err[0], err


def test_non_physical_coordinates(sim, tmp_path, capsys):
    c = sim.views[1].corners.copy()
    c[3] = [1e8, 5.0]
    with pytest.raises(InputError, match=rf"corner 3 of view '{sim.names[1]}' at \(1e\+08, 5\) is not a pixel"):
        _replace(sim, {1: c})
    d = sim.to_dict()
    d["views"][1]["corners"][3] = [5.0, -3e300]
    d["views"][1]["corners"][4] = [5.0, 1e300]
    f = tmp_path / "huge.json"
    f.write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"huge.json'.*corner 3 of view .* is not a pixel position"):
        load_observations(f)
    capsys.readouterr()
    assert main(["calibrate", "--observations", str(f), "--output", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "huge.json" in err[0] and "corner 3 of view" in err[0], err


def _scaled(d, k):
    for v in d["views"]:
        v["corners"] = [None if p is None else [p[0] * k, p[1] * k] for p in v["corners"]]
    return d


def _corner(d, view, i, uv):
    d["views"][view]["corners"][i] = uv
    return d


# the whole file's text after each corruption, and what the one error line must say
CORRUPT = {
    "x1e12": (lambda d: json.dumps(_scaled(d, 1e12)), r"corner 0 of view 'view00' at \(.*\) is not a pixel position"),
    "64x48": (lambda d: json.dumps(dict(d, image_size=[64, 48])),
              r"view view00: corner 0 at \(.*\) is outside the 64x48 image \(and \d+ more\)"),
    "NaN": (lambda d: json.dumps(_corner(d, 2, 7, [float("nan"), 3.0])),
            r"corner 7 of view 'view02' is not finite: \[nan, 3.0\]"),
    "NaN-pair": (lambda d: json.dumps(_corner(d, 2, 7, [float("nan"), float("nan")])),
                 r"corner 7 of view 'view02' is not finite"),
    "-Infinity": (lambda d: json.dumps(_corner(d, 1, 0, [4.0, float("-inf")])),
                  r"corner 0 of view 'view01' is not finite: \[4.0, -inf\]"),
    "1e999": (lambda d: json.dumps(_corner(d, 1, 2, [4.0, 123.25])).replace("123.25", "1e999"),
              r"corner 2 of view 'view01' is not finite"),
    "spacing-NaN": (lambda d: json.dumps(dict(d, board=dict(d["board"], spacing=float("nan")))),
                    r"board `spacing` must be a positive number, got nan"),
}


@pytest.mark.parametrize("case", list(CORRUPT))
def test_cli_non_physical_input_one_line_exit_2_nothing_written(sim, tmp_path, capsys, case):
    make, msg = CORRUPT[case]
    f = tmp_path / "obs.json"
    f.write_text(make(sim.to_dict()))
    capsys.readouterr()
    assert main(["calibrate", "--observations", str(f), "--output", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"lenscal: error: observations file '{f}': "), err
    assert re.search(msg, err[0]), err
    assert [p.name for p in tmp_path.iterdir()] == ["obs.json"]  # nothing written
