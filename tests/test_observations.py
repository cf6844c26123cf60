"""Observations: the lenscal.observations/1 format (design.md §3), validation and atomic saving."""
import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest

from lenscal import Board, InputError, Observations, View, load_observations, save_observations
from lenscal.observations import FORMAT_OBSERVATIONS

BOARD = Board(rows=6, cols=9, spacing=30.0, unit="mm")


def corners(rng, n=BOARD.size, missing=()):
    c = rng.uniform([0, 0], [640, 480], size=(n, 2))
    c[list(missing)] = np.nan
    return c


@pytest.fixture
def obs():
    rng = np.random.default_rng(0)
    return Observations((640, 480), BOARD, [View("left01.jpg", corners(rng, missing=(0, 17, 53))),
                                           View("left02.jpg", corners(rng)),
                                           View("img03", corners(rng, missing=range(1, 54)))])


def good_dict():
    return {"format": FORMAT_OBSERVATIONS, "image_size": [640, 480],
            "board": {"rows": 2, "cols": 3, "spacing": 1.0, "unit": "square"},
            "views": [{"name": "img01", "corners": [[1.5, 2.0], None, [3, 4], [5, 6], [7, 8], [9, 10]]},
                      {"name": "img03", "corners": [[1, 2]] * 6}]}


def write(path: Path, obj_or_text):
    # an infinite float is written the way JSON can carry it: a literal that overflows (1e400)
    path.write_text(obj_or_text if isinstance(obj_or_text, str) else
                    json.dumps(obj_or_text).replace("Infinity", "1e400"))
    return path


# ---------------------------------------------------------------------------- round trips
def test_save_load_round_trip_exact(obs, tmp_path):
    p = tmp_path / "obs.json"
    save_observations(obs, p)
    back = load_observations(p)
    assert back.image_size == (640, 480)
    assert back.board == BOARD
    assert back.names == obs.names
    for a, b in zip(obs.views, back.views):
        np.testing.assert_array_equal(a.corners, b.corners)  # bit-exact, NaN in the same places
    assert back.to_dict() == obs.to_dict()
    # saving what was loaded gives the same bytes
    p2 = tmp_path / "again.json"
    save_observations(back, p2)
    assert p2.read_bytes() == p.read_bytes()


def test_file_layout_follows_the_format(obs, tmp_path):
    p = tmp_path / "obs.json"
    save_observations(obs, p)
    d = json.loads(p.read_text())
    assert d["format"] == "lenscal.observations/1"
    assert d["image_size"] == [640, 480]
    assert d["board"] == {"rows": 6, "cols": 9, "spacing": 30.0, "unit": "mm"}
    v0 = d["views"][0]
    assert v0["name"] == "left01.jpg" and len(v0["corners"]) == 54
    assert v0["corners"][0] is None and v0["corners"][17] is None and v0["corners"][53] is None
    assert v0["corners"][1] == obs.views[0].corners[1].tolist()


def test_null_is_nan(tmp_path):
    o = load_observations(write(tmp_path / "o.json", good_dict()))
    c = o.views[0].corners
    assert c.dtype == np.float64 and c.shape == (6, 2)
    assert np.isnan(c[1]).all()
    assert c[2].tolist() == [3.0, 4.0]
    assert o.views[0].valid.tolist() == [True, False, True, True, True, True]
    assert o.views[0].count == 5
    assert o.corners().shape == (2, 6, 2)


def test_values_are_read_exactly(tmp_path):
    d = good_dict()
    d["views"][0]["corners"][0] = [0.1 + 0.2, 1e-300]
    o = load_observations(write(tmp_path / "o.json", d))
    assert o.views[0].corners[0].tolist() == [0.1 + 0.2, 1e-300]


def test_from_dict_to_dict(tmp_path):
    d = good_dict()
    o = Observations.from_dict(d)
    out = o.to_dict()
    assert out["views"][0]["corners"][1] is None
    assert Observations.from_dict(out).to_dict() == out
    assert out["views"][0]["corners"][2] == [3.0, 4.0]


def test_corners_are_read_only(obs):
    with pytest.raises(ValueError):
        obs.views[0].corners[0, 0] = 1.0


def test_subset(obs):
    s = obs.subset(["img03", 0])
    assert s.names == ["img03", "left01.jpg"]
    with pytest.raises(InputError, match="no view named 'nope'"):
        obs.subset(["nope"])


# ---------------------------------------------------------------------------- real data
REAL = ["bouguet-calib-example", "fisheye-stereo-left", "fisheye-stereo-right", "opencsp-checkerboard",
        "opencv-stereo-left", "opencv-stereo-right", "yakir12-monitor-board"]


@pytest.mark.parametrize("name", REAL)
def test_real_corner_files_load(shared_data, name, tmp_path):
    path = shared_data / name / "corners.opencv.json"
    if not path.exists():
        pytest.skip(f"{path} absent")
    raw = json.loads(path.read_text())
    o = load_observations(path)
    assert len(o) == len(raw["views"]) > 0
    assert o.image_size == tuple(raw["image_size"])
    assert o.board == Board.from_dict(raw["board"])
    w, h = o.image_size
    for v in o.views:
        assert v.corners.shape == (o.board.size, 2)
        ok = v.valid
        assert ok.any()
        # detections lie in the image (OpenCV convention, a half-pixel margin)
        assert np.all((v.corners[ok] >= -0.5) & (v.corners[ok] <= [w - 0.5, h - 0.5]))
    # loading then saving reproduces the data exactly
    assert o.to_dict() == raw
    save_observations(o, tmp_path / "copy.json")
    assert load_observations(tmp_path / "copy.json").to_dict() == raw


def test_real_opencv_stereo_left_known_values(shared_data):
    path = shared_data / "opencv-stereo-left" / "corners.opencv.json"
    if not path.exists():
        pytest.skip(f"{path} absent")
    o = load_observations(path)
    assert (len(o), o.image_size, o.board) == (13, (640, 480), Board(6, 9, 30.0, "mm"))
    assert o.names[0] == "left01.jpg"


def test_real_gopro_empty_views(shared_data):
    path = shared_data / "gopro-hero3-wide" / "corners.opencv.json"
    if not path.exists():
        pytest.skip(f"{path} absent")
    raw = json.loads(path.read_text())
    empty = [v["name"] for v in raw["views"] if all(c is None for c in v["corners"])]
    assert empty, "the GoPro set has views whose board was not detected"
    with pytest.raises(InputError, match=rf"view '{empty[0]}' has no detected corners \(all null\)"):
        load_observations(path)
    o = load_observations(path, skip_empty=True)
    assert len(o) == len(raw["views"]) - len(empty)
    assert not set(empty) & set(o.names)
    assert o.board == Board(9, 15, 26.0, "mm") and o.image_size == (1000, 750)


# ---------------------------------------------------------------------------- bad files
@pytest.mark.parametrize("text, match", [
    ("", "is empty"),
    ("   \n\t", "is empty"),
    ("hello", "is not valid JSON"),
    (json.dumps(good_dict())[:-7], "is not valid JSON"),  # truncated
    (json.dumps(good_dict())[:40], "is not valid JSON"),
    # NaN/Infinity are not JSON: refused naming the corner
    (json.dumps(good_dict()).replace("[1.5, 2.0]", "[NaN, 2.0]"),
     r"corner 0 of view 'img01' is not finite: \[nan, 2.0\]"),
    (json.dumps(good_dict()).replace("[1.5, 2.0]", "[Infinity, 2.0]"),
     r"corner 0 of view 'img01' is not finite: \[inf, 2.0\]"),
    ("[1, 2, 3]", "expected a JSON object"),
    ('"lenscal.observations/1"', "expected a JSON object"),
])
def test_bad_json_text(tmp_path, text, match):
    p = write(tmp_path / "bad.json", text)
    with pytest.raises(InputError, match=match) as e:
        load_observations(p)
    assert "bad.json" in str(e.value)  # the message names the file


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_observations(tmp_path / "nope.json")
    with pytest.raises(InputError, match="is a folder"):
        load_observations(tmp_path)


def test_not_utf8(tmp_path):
    p = tmp_path / "bin.json"
    p.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InputError, match="bin.json"):
        load_observations(p)


def _set(path, value):
    def f(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return f


def _pop(*path):
    def f(d):
        *head, last = path
        for k in head:
            d = d[k]
        del d[last]
    return f


BAD = [
    ("wrong-format", _set(["format"], "lenscal.observations/2"),
     "`format` is 'lenscal.observations/2', expected 'lenscal.observations/1'"),
    ("no-format", _pop("format"), "`format` is None, expected 'lenscal.observations/1'"),
    ("other-format", _set(["format"], "lenscal.model/1"), "`format` is 'lenscal.model/1'"),
    ("short", _set(["views", 1, "corners"], [[1, 2]] * 5),
     r"`corners` of view 'img03' has 5 entries, expected 6 \(rows\*cols\)"),
    ("long", _set(["views", 1, "corners"], [[1, 2]] * 7),
     r"`corners` of view 'img03' has 7 entries, expected 6 \(rows\*cols\)"),
    ("corners-not-list", _set(["views", 0, "corners"], {"a": 1}), "`corners` of view 'img01' must be a list"),
    ("string-coord", _set(["views", 0, "corners", 2], ["3", 4]), r"corner 2 of view 'img01' must be \[u, v\] numbers"),
    ("bool-coord", _set(["views", 0, "corners", 2], [True, 4]), r"corner 2 of view 'img01' must be \[u, v\] numbers"),
    ("three-coords", _set(["views", 0, "corners", 3], [1, 2, 3]), "corner 3 of view 'img01' must be"),
    ("one-coord", _set(["views", 0, "corners", 3], [1]), "corner 3 of view 'img01' must be"),
    ("null-coord", _set(["views", 0, "corners", 3], [None, 1]), "corner 3 of view 'img01' must be"),
    ("scalar-corner", _set(["views", 0, "corners", 3], 7), "corner 3 of view 'img01' must be"),
    ("inf-coord", _set(["views", 0, "corners", 4], [float("inf"), 2]), "corner 4 of view 'img01' is not finite"),
    ("huge-int-coord", _set(["views", 0, "corners", 4], [10 ** 400, 2]), "corner 4 of view 'img01' is not finite"),
    ("all-null", _set(["views", 1, "corners"], [None] * 6), r"view 'img03' has no detected corners \(all null\)"),
    ("duplicate-name", _set(["views", 1, "name"], "img01"), "duplicate view name 'img01'"),
    ("no-views-key", _pop("views"), "missing `views`"),
    ("no-board", _pop("board"), "missing `board`"),
    ("no-image-size", _pop("image_size"), "missing `image_size`"),
    ("views-not-list", _set(["views"], {"img01": []}), "`views` must be a list"),
    ("no-views", _set(["views"], []), "no view with detected corners"),
    ("view-not-object", _set(["views", 0], [[1, 2]] * 6), "view 0 must be an object with `name` and `corners`"),
    ("view-no-corners", _pop("views", 1, "corners"), "view 1 must be an object with `name` and `corners`"),
    ("bad-name", _set(["views", 1, "name"], 3), "view 1 has no valid `name`"),
    ("empty-name", _set(["views", 1, "name"], ""), "view 1 has no valid `name`"),
    ("size-one", _set(["image_size"], [640]), r"`image_size` must be \[width, height\]"),
    ("size-three", _set(["image_size"], [640, 480, 3]), r"`image_size` must be \[width, height\]"),
    ("size-scalar", _set(["image_size"], 640), r"`image_size` must be \[width, height\]"),
    ("size-zero", _set(["image_size"], [0, 480]), "`image_size` width must be a positive integer, got 0"),
    ("size-negative", _set(["image_size"], [640, -480]), "`image_size` height must be a positive integer, got -480"),
    ("size-fraction", _set(["image_size"], [640.5, 480]), "`image_size` width must be a positive integer, got 640.5"),
    ("size-string", _set(["image_size"], ["640", 480]), "`image_size` width must be a positive integer"),
    ("size-bool", _set(["image_size"], [True, 480]), "`image_size` width must be a positive integer"),
    ("board-not-object", _set(["board"], [2, 3]), "`board` must be an object"),
    ("board-no-cols", _pop("board", "cols"), "`board` is missing cols"),
    ("board-rows", _set(["board", "rows"], 1), "board `rows` must be an integer >= 2"),
    ("board-spacing", _set(["board", "spacing"], 0), "board `spacing` must be a positive number"),
    ("board-spacing-str", _set(["board", "spacing"], "1.0"), "board `spacing` must be a positive number"),
    ("board-unknown-key", _set(["board", "square"], 30), "`board` has unknown keys: square"),
    ("board-size-mismatch", _set(["board", "cols"], 4),
     r"`corners` of view 'img01' has 6 entries, expected 8 \(rows\*cols\)"),
]


@pytest.mark.parametrize("label, mutate, match", BAD, ids=[b[0] for b in BAD])
def test_bad_content(tmp_path, label, mutate, match):
    d = good_dict()
    mutate(d)
    p = write(tmp_path / f"{label}.json", d)
    with pytest.raises(InputError, match=match):
        load_observations(p)
    with pytest.raises(InputError, match=match):
        Observations.from_dict(copy.deepcopy(d))


def test_good_dict_is_good(tmp_path):
    # the base of BAD really is valid, so every failure above is due to its one mutation
    o = load_observations(write(tmp_path / "ok.json", good_dict()))
    assert o.names == ["img01", "img03"] and o.image_size == (640, 480)


def test_missing_view_name_gets_a_default(tmp_path):
    d = good_dict()
    del d["views"][1]["name"]
    assert load_observations(write(tmp_path / "o.json", d)).names == ["img01", "view01"]


def test_integral_float_image_size_accepted(tmp_path):
    d = good_dict()
    d["image_size"] = [640.0, 480.0]
    o = load_observations(write(tmp_path / "o.json", d))
    assert o.image_size == (640, 480) and all(type(v) is int for v in o.image_size)


def test_skip_empty(tmp_path):
    d = good_dict()
    d["views"].insert(1, {"name": "blank", "corners": [None] * 6})
    p = write(tmp_path / "o.json", d)
    with pytest.raises(InputError, match="view 'blank' has no detected corners"):
        load_observations(p)
    assert load_observations(p, skip_empty=True).names == ["img01", "img03"]
    d["views"] = [{"name": "blank", "corners": [None] * 6}]
    with pytest.raises(InputError, match="no view with detected corners"):
        load_observations(write(tmp_path / "o2.json", d), skip_empty=True)


# ---------------------------------------------------------------------------- in-memory validation
def test_constructor_validation():
    ok = np.arange(12.0).reshape(6, 2)
    b = Board(2, 3)
    cases = [
        (dict(views=[View("a", ok[:5])]), r"`corners` of view 'a' has 5 entries, expected 6 \(rows\*cols\)"),
        (dict(views=[View("a", np.zeros((6, 3)))]), r"`corners` of view 'a' must have shape \(N, 2\), got \(6, 3\)"),
        (dict(views=[View("a", ok.ravel())]), r"must have shape \(N, 2\)"),
        (dict(views=[View("a", ok), View("a", ok)]), "duplicate view name 'a'"),
        (dict(views=[View("", ok)]), "non-empty string `name`"),
        (dict(views=[View("a", np.full((6, 2), np.nan))]), "view 'a' has no detected corners"),
        (dict(views=[View("a", np.r_[ok[:5], [[np.nan, 1.0]]])]), "corner 5 of view 'a' is not a finite"),
        (dict(views=[View("a", np.r_[ok[:2], [[np.inf, 1.0]], ok[3:]])]), "corner 2 of view 'a' is not a finite"),
        (dict(views=[ok]), "`views` must hold lenscal.View objects"),
        (dict(board={"rows": 2, "cols": 3}, views=[View("a", ok)]), "`board` must be a lenscal.Board"),
        (dict(image_size=(640, 0), views=[View("a", ok)]), "`image_size` height must be a positive integer"),
        (dict(image_size=640, views=[View("a", ok)]), r"`image_size` must be \[width, height\]"),
    ]
    for kw, match in cases:
        args = dict(image_size=(640, 480), board=b)
        args.update(kw)
        with pytest.raises(InputError, match=match):
            Observations(**args)


def test_view_with_non_numeric_corners():
    with pytest.raises(InputError, match="`corners` of view 'a' must be an \\(N, 2\\) array of numbers"):
        View("a", [[1, "x"]] * 6)
    with pytest.raises(InputError, match="`corners` of view 'a'"):
        View("a", [[1, 2]] * 5 + [None])


def test_image_size_normalised_to_ints():
    o = Observations((np.int64(640), 480.0), Board(2, 3), [View("a", np.zeros((6, 2)))])
    assert o.image_size == (640, 480) and all(type(v) is int for v in o.image_size)


# ---------------------------------------------------------------------------- atomic saving
def test_save_is_atomic_on_failure(obs, tmp_path, monkeypatch):
    p = tmp_path / "obs.json"
    p.write_text("previous content\n")

    def boom(src, dst):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        save_observations(obs, p)
    monkeypatch.undo()
    assert p.read_text() == "previous content\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["obs.json"]  # no temporary file left


def test_save_writes_through_a_temporary_file(obs, tmp_path, monkeypatch):
    p = tmp_path / "obs.json"
    calls = []
    real = os.replace

    def spy(src, dst):
        calls.append((Path(src), Path(dst)))
        assert Path(src).parent == tmp_path and Path(src) != p  # same folder, another name
        assert json.loads(Path(src).read_text())["format"] == FORMAT_OBSERVATIONS  # complete
        assert not p.exists()
        return real(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    save_observations(obs, p)
    assert len(calls) == 1 and calls[0][1] == p
    assert sorted(x.name for x in tmp_path.iterdir()) == ["obs.json"]


def test_save_failure_while_writing_leaves_no_file(obs, tmp_path, monkeypatch):
    import lenscal._io as io_mod

    p = tmp_path / "new.json"
    monkeypatch.setattr(io_mod.os, "fdopen", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("interrupted")))
    with pytest.raises(RuntimeError, match="interrupted"):
        save_observations(obs, p)
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []


def test_saved_file_mode_is_that_of_a_normal_file(obs, tmp_path):
    """mkstemp creates 0600 files: a saved file must get the usual umask-based mode instead."""
    p = tmp_path / "obs.json"
    save_observations(obs, p)
    ref = tmp_path / "ref"
    ref.write_text("x")
    assert (p.stat().st_mode & 0o777) == (ref.stat().st_mode & 0o777)
    p.chmod(0o640)  # an existing file keeps its mode when replaced
    save_observations(obs, p)
    assert p.stat().st_mode & 0o777 == 0o640


def test_save_into_missing_folder(obs, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        save_observations(obs, tmp_path / "nope" / "obs.json")


def test_corners_read_in_bulk_as_one_by_one():
    """Issue 11.6: the corners of a view are read as whole arrays (a 50 MB file in seconds); the
    result is the corner-by-corner parse's, nulls, integers and exact floats included."""
    from lenscal.observations import _corners_array, _parse_corners_one_by_one
    rng = np.random.default_rng(0)
    raw = [[float(u), float(v)] for u, v in rng.uniform(-1, 700, (300, 2))]
    raw[3], raw[10], raw[299] = None, [5, 7], None
    raw[11] = [0.1 + 0.2, 1e-300]
    fast = _corners_array(raw, len(raw))
    assert fast is not None
    np.testing.assert_array_equal(fast, _parse_corners_one_by_one(raw, "v", len(raw)))
    for bad in ([True, 1.0], ["3", 4], [None, 1], [1, 2, 3], 7, [float("nan"), 1], [10 ** 400, 1], {"u": 1}):
        assert _corners_array(raw[:5] + [bad], 6) is None  # the one-by-one parse names it
