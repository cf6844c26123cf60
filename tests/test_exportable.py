"""The model chosen among those a file format carries (hmldc's ``exportable``)."""
import json

import numpy as np
import pytest

import lenscal
from lenscal.cli.main import main
from lenscal.errors import InputError
from lenscal.evaluation.synthetic import simulate
from lenscal.export import best_conversion
from lenscal.methods import exportable as ex
from lenscal.methods.candidates import Candidate
from lenscal.methods.select import Selection, choose_among
from lenscal.models.one_to_one import OneToOne


@pytest.fixture(scope="module")
def soft_obs():
    return simulate("soft", 0.5, rng=0).train


_OK = OneToOne(ok=True, grid_step_px=4.0, n_points=1000, outside_fraction=0.0, fold_fraction=0.0,
               max_roundtrip_px=1e-9, region=None, reason=None)


@pytest.fixture
def selection():
    """A cross-validated selection over six fitted polynomial members (made-up held-out energies over
    20 views: radial 2-3 level, radial 1 worse, richer members a little better, noisily), radial 2
    + tangential chosen; each member's ``fitted`` a stand-in the fake conversion recognises."""
    rng = np.random.default_rng(5)
    base = rng.uniform(90, 110, 20)
    cands = []
    for radial, gain in ((1, -30.0), (2, 0.0), (3, 0.3), (4, 1.5), (5, 1.6), (6, 1.7)):
        c = Candidate("polynomial", {"radial": radial, "tangential": True, "prism": False}, radial + 2,
                      heldout_sse=base - gain / 20 + rng.normal(0, 0.05, 20), train_sse=float(base.sum()))
        c.fitted, c.one_to_one, c.checked_dense = object(), _OK, True
        cands.append(c)
    chosen = choose_among(cands, 1000, True, False)
    return Selection(refinement=chosen.fitted, chosen=chosen, candidates=cands, criterion="cv", n_obs=1000,
                     with_cv=True, wide_lens=False)


class _Conv:
    """A stand-in conversion: faithful or not."""

    def __init__(self, ok):
        self.faithful = ok
        self.region_errors = (0.05, 0.2) if ok else (0.3, 1.0)
        self.label = "OpenCV 8-coefficient"
        self.region = "boards"


def _faithful_only(monkeypatch, sel, names):
    """Make ``conversion_of`` call the members named in ``names`` faithful, the others not; returns
    the names it was asked about, in order."""
    by_fit = {id(c.fitted): c.name for c in sel.candidates}
    calls = []

    def fake(obs, rf, fmt):
        calls.append(by_fit[id(rf)])
        return _Conv(by_fit[id(rf)] in names)
    monkeypatch.setattr(ex, "conversion_of", fake)
    return calls


def test_a_faithfully_carried_choice_stays(monkeypatch, soft_obs, selection):
    calls = _faithful_only(monkeypatch, selection, {selection.chosen.name})
    sel, record = ex.restrict_selection(soft_obs, selection, "ros")
    assert sel.chosen is selection.chosen and sel.notes == selection.notes
    assert calls == [selection.chosen.name] and record["found"] and len(record["tried"]) == 1


def test_an_unfaithful_choice_gives_way_to_the_rules_choice_among_the_rest(monkeypatch, soft_obs, selection):
    others = [c for c in selection.candidates if c is not selection.chosen]
    # the member the rule takes second is not carried either: the third try is the rule's choice without both
    second = choose_among(others, selection.n_obs, True, False)
    rest = [c for c in others if c is not second]
    third = choose_among(rest, selection.n_obs, True, False)
    assert len({selection.chosen.name, second.name, third.name}) == 3
    calls = _faithful_only(monkeypatch, selection, {c.name for c in rest})
    sel, record = ex.restrict_selection(soft_obs, selection, "ros")
    assert calls == [selection.chosen.name, second.name, third.name]
    assert sel.chosen is third and sel.refinement is third.fitted and record["found"]
    assert [r["faithful"] for r in record["tried"]] == [False, False, True]
    assert sel.notes[-1].startswith(f"the ros format does not carry {selection.chosen.name} faithfully: "
                                    f"{third.name} chosen instead")
    assert selection.chosen is not third  # the selection given is not changed
    assert all(c is not third for c in sel.tied)


def test_nothing_carried_keeps_the_choice_and_says_so(monkeypatch, soft_obs, selection):
    calls = _faithful_only(monkeypatch, selection, set())
    sel, record = ex.restrict_selection(soft_obs, selection, "opencv")
    assert sel.chosen is selection.chosen and not record["found"]
    assert len(calls) == ex.MAX_TRIES < len(selection.candidates)
    assert sel.notes[-1].startswith(f"none of the {ex.MAX_TRIES} models tried is carried faithfully by the opencv "
                                    f"format") and "WARNING" in sel.notes[-1]
    alone = Selection(refinement=selection.refinement, chosen=selection.chosen, candidates=[selection.chosen],
                      criterion="cv", n_obs=1000)
    sel, record = ex.restrict_selection(soft_obs, alone, "ros")
    assert sel.chosen is selection.chosen and len(record["tried"]) == 1
    assert sel.notes[-1].startswith("the only fitted model is not carried faithfully by the ros format")


def test_on_a_wide_lens_the_extrapolation_scores_at_hand_decide_among_tied_members(monkeypatch, soft_obs):
    """Tied wide members (held-out energies equal to noise): after the unfaithful choice, the one that
    predicted the outer corners best by the margin is tried, not merely the simplest."""
    rng = np.random.default_rng(2)
    base = rng.uniform(90, 110, 20)
    cands = []
    for radial, outer in ((0, 50.0), (1, 80.0), (2, 20.0), (3, 21.0)):
        c = Candidate("fisheye", {"radial": radial, "tangential": True}, radial + 3,
                      heldout_sse=base + rng.normal(0, 0.01, 20), train_sse=float(base.sum()))
        c.fitted, c.one_to_one, c.checked_dense = object(), _OK, True
        c.outer_sse = np.full(8, outer) + rng.normal(0, 0.1, 8)
        cands.append(c)
    sel = Selection(refinement=cands[0].fitted, chosen=cands[0], candidates=cands, criterion="cv", n_obs=1000,
                    with_cv=True, wide_lens=True)
    assert choose_among(cands[1:], 1000, True, True) is cands[1]  # parsimony alone: radial 1, extrapolating worst
    calls = _faithful_only(monkeypatch, sel, {c.name for c in cands[1:]})
    new, _ = ex.restrict_selection(soft_obs, sel, "ros")
    assert calls == [cands[0].name, cands[2].name] and new.chosen is cands[2]


def test_the_calibration_is_what_the_format_carries(soft_obs):
    """End to end, real conversions: the written ROS file reproduces the calibration, no residual field."""
    c = lenscal.calibrate(soft_obs, exportable="ros")
    record = c.diagnostics["model_selection"]["exportable"]
    assert record["format"] == "ros" and record["found"]
    conv, _ = best_conversion(c, "ros")
    assert conv.faithful and record["tried"][0]["faithful"]
    assert conv.region_errors[0] == pytest.approx(record["tried"][0]["rms_px"], rel=1e-9)
    default = lenscal.calibrate(soft_obs)
    assert default.diagnostics["model_selection"]["chosen"] == c.diagnostics["model_selection"]["chosen"]
    # the default tries the residual field (a row in its table); the choice for a format does not
    def field_rows(calib):
        return [r for r in calib.diagnostics["model_selection"]["candidates"] if r["family"] == "spline"]
    assert field_rows(default) and not field_rows(c)


def test_when_no_member_is_carried_the_fallback_is_tried_and_the_choice_stays(sim_hard):
    """The paper's hard lens (its distortion centre 23 px from the principal point): neither the
    selection's radial 2 + tangential (+ prism) nor the fallback converts to ROS's models to 0.1 px."""
    c = lenscal.calibrate(sim_hard.train, exportable="ros")
    ms = c.diagnostics["model_selection"]
    record = ms["exportable"]
    assert not record["found"] and not any(r["faithful"] for r in record["tried"])
    assert record["tried"][-1]["model"] == "fisheye radial=3" and ms["chosen"] == record["tried"][0]["model"]
    assert any(w.startswith(f"none of the {len(record['tried'])} models tried is carried faithfully by the ros")
               for w in c.diagnostics["warnings"])
    assert not best_conversion(c, "ros")[0].faithful


def test_the_fallback_fitted_for_the_format_is_scored_and_said(shared_data):
    """bouguet's OpenCV corners: the selection fits radial 2 + tangential only (ROS plumb_bob 0.111 px
    RMS); fisheye radial 3, fitted for it, converts to 0.013 px and is chosen, its held-out error
    beside the selection's."""
    obs = lenscal.load_observations(shared_data / "bouguet-calib-example" / "corners.opencv.json", skip_empty=True)
    c = lenscal.calibrate(obs, exportable="ros")
    ms = c.diagnostics["model_selection"]
    record = ms["exportable"]
    assert record["found"] and record["fitted_for_the_format"] == "fisheye radial=3" == ms["chosen"]
    assert not any(r["faithful"] for r in record["tried"][:-1]) and record["tried"][-1]["faithful"]
    row = next(r for r in ms["candidates"] if r["chosen"])
    assert row["model"] == "fisheye radial=3" and row["fitted"]
    assert row["heldout_rms_px"] == pytest.approx(record["heldout_rms_px"])
    assert record["heldout_rms_px"] > record["choice_heldout_rms_px"]  # it costs held out: said, not hidden
    assert any("fisheye radial=3, fitted for it, is carried and chosen (held-out RMS" in w
               for w in c.diagnostics["warnings"])
    assert best_conversion(c, "ros")[0].faithful


def test_a_forced_model_the_format_does_not_carry_is_warned_about(sim_hard):
    c = lenscal.calibrate(sim_hard.train, radial=2, prism=True, exportable="ros")
    conv, _ = best_conversion(c, "ros")
    warned = [w for w in c.diagnostics.get("warnings", []) if "ros format does not carry the forced" in w]
    assert bool(warned) == (not conv.faithful)
    assert not conv.faithful  # ROS has no thin prism: this fit's terms are not carried to 0.1 px


def test_bad_options_are_refused(soft_obs, tmp_path, capsys):
    with pytest.raises(InputError, match="exportable"):
        lenscal.calibrate(soft_obs, exportable="matlab")
    with pytest.raises(InputError, match="residual"):
        lenscal.calibrate(soft_obs, exportable="ros", residual="spline")
    with pytest.raises(InputError, match="refine"):
        lenscal.calibrate(soft_obs, exportable="opencv", refine="none")
    obs_file = tmp_path / "obs.json"
    lenscal.save_observations(soft_obs, obs_file)
    assert main(["calibrate", "--observations", str(obs_file), "--exportable", "ros", "--residual", "auto",
                 "--output", str(tmp_path / "m.json")]) == 2
    assert "residual" in capsys.readouterr().err and not (tmp_path / "m.json").exists()


@pytest.mark.slow
def test_a_fisheye_gets_a_ros_file_that_carries_it(shared_data, tmp_path):
    """fisheye-stereo-left: the default's fisheye radial 0 + tangential is not carried by ROS (8
    coefficients: 0.14 px RMS inside the hull); the restricted choice is (about 15 s: each try fits
    ROS's three models to a 960 x 600 image)."""
    obs = shared_data / "fisheye-stereo-left" / "corners.opencv.json"
    model = tmp_path / "m.json"
    assert main(["calibrate", "--observations", str(obs), "--exportable", "ros", "--output", str(model)]) == 0
    m = json.loads(model.read_text())
    record = m["diagnostics"]["model_selection"]["exportable"]
    assert record["found"] and not record["tried"][0]["faithful"] and record["tried"][-1]["faithful"]
    assert record["tried"][-1]["model"] == m["diagnostics"]["model_selection"]["chosen"]
    assert record["tried"][-1]["rms_px"] <= 0.1 and record["tried"][-1]["max_px"] <= 0.5
