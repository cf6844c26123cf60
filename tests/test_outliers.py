"""Gross outliers: found, set aside, named; clean data untouched; 'keep' fits everything."""
import json

import numpy as np
import pytest

import lenscal
from lenscal.evaluation import field_errors
from lenscal.evaluation.synthetic import simulate
from lenscal.methods.outliers import K_SIGMA, flag, outlier_list, outlier_mask, threshold, without
from lenscal.observations import Observations, View


def corrupt(obs, frac, mag, seed):
    """``obs`` with a fraction ``frac`` of its corners moved by ``mag`` px in random directions."""
    rng = np.random.default_rng(seed)
    views, moved = [], set()
    for v in obs.views:
        c = np.array(v.corners)
        idx = np.flatnonzero(rng.random(len(c)) < frac)
        ang = rng.uniform(0, 2 * np.pi, len(idx))
        c[idx] += mag * np.column_stack([np.cos(ang), np.sin(ang)])
        moved |= {(v.name, int(i)) for i in idx}
        views.append(View(v.name, c))
    return Observations(obs.image_size, obs.board, views), moved


@pytest.fixture(scope="module")
def sim():
    return simulate("hard", 0.3, rng=4, n_train=10, n_test=3)


def test_flag_scale_is_robust():
    rng = np.random.default_rng(0)
    d = np.hypot(*rng.normal(0, 0.2, (2, 3, 400)))
    d[0, :5] = 50.0  # gross errors do not inflate the scale of their view
    m = flag(d)
    assert m[0, :5].all()
    assert m.sum() - 5 <= 2  # Gaussian tail above 4.5 sigma: 4e-5 per corner


def test_threshold_grows_with_the_corners_so_clean_data_lose_almost_none():
    """Gaussian residuals of 15 views x 1120 corners: the fixed 4.5 sigma sets aside ~0.7 inliers per
    data set (probability exp(-4.5^2/2) each), the size-aware threshold ~0.05."""
    assert threshold(240) == K_SIGMA and threshold(1000) == K_SIGMA
    assert threshold(16800) == pytest.approx(5.05, abs=0.01)
    assert threshold(840000) > threshold(16800)
    rng = np.random.default_rng(1)
    fixed = sized = 0
    n_sets = 60
    for _ in range(n_sets):
        d = np.hypot(*rng.normal(0, 0.3, (2, 15, 1120)))
        fixed += flag(d, K_SIGMA).sum()
        sized += flag(d, threshold(d.size)).sum()
    assert fixed / n_sets > 0.3
    assert sized / n_sets < 0.15


def test_outliers_found_and_named(sim):
    bad, moved = corrupt(sim.train, 0.01, 20.0, 7)
    calib = lenscal.calibrate(bad)
    flagged = {(o["view"], o["corner"]) for o in calib.diagnostics["outliers"]}
    assert len(flagged & moved) >= 0.9 * len(moved)
    assert len(flagged - moved) <= 2
    assert any("outliers" in w for w in calib.diagnostics["warnings"])
    clean = lenscal.calibrate(sim.train)
    e_bad, e_clean = field_errors(calib, sim)["image"]["rms_px"], field_errors(clean, sim)["image"]["rms_px"]
    assert e_bad < 1.3 * e_clean
    kept = lenscal.calibrate(bad, outliers="keep")
    assert kept.diagnostics.get("outliers", []) == []
    assert field_errors(kept, sim)["image"]["rms_px"] > 1.5 * e_bad


def test_far_outliers_found_whatever_their_distance(sim):
    """Residuals are solved from the observed corner first (Newton's start): a corner moved
    hundreds of pixels (to the image border) is still found."""
    bad, moved = corrupt(sim.train, 0.005, 300.0, 8)
    w, h = bad.image_size
    bad = Observations(bad.image_size, bad.board,
                       [View(v.name, np.clip(v.corners, 0, [w - 1, h - 1])) for v in bad.views])
    calib = lenscal.calibrate(bad)
    flagged = {(o["view"], o["corner"]): o["residual_px"] for o in calib.diagnostics["outliers"]}
    assert moved and moved <= set(flagged)
    assert min(flagged[k] for k in moved) > 50


def test_clean_data_loses_next_to_nothing(sim):
    calib = lenscal.calibrate(sim.train)
    n = sum(v.count for v in sim.train.views)
    assert len(calib.diagnostics["outliers"]) <= max(1, n // 2000)


def test_mask_round_trip(sim):
    mask = np.zeros((len(sim.train), sim.train.board.size), bool)
    mask[1, 3] = mask[2, 40] = True
    dist = np.where(mask, 9.0, 0.1)
    listed = outlier_list(sim.train, mask, dist)
    assert [r["corner"] for r in listed] == [3, 40] or [r["corner"] for r in listed] == [40, 3]
    assert np.array_equal(outlier_mask(sim.train, json.loads(json.dumps(listed))), mask)
    assert np.isnan(without(sim.train, mask).views[1].corners[3]).all()


def test_option_checked(sim):
    with pytest.raises(lenscal.InputError, match="outliers"):
        lenscal.calibrate(sim.train, outliers="drop")


def test_report_lists_and_excludes_outliers(sim):
    pytest.importorskip("matplotlib")
    from lenscal.report import make_report
    bad, moved = corrupt(sim.train, 0.01, 20.0, 7)
    calib = lenscal.calibrate(bad)
    html = make_report(calib, bad)
    assert "set aside as outliers" in html
    assert "Red crosses" in html


def test_cli_outliers_option(sim, tmp_path, capsys):
    from lenscal.cli.main import main
    from lenscal.observations import save_observations
    bad, _ = corrupt(sim.train, 0.01, 20.0, 7)
    save_observations(bad, tmp_path / "bad.json")
    out = tmp_path / "m.json"
    assert main(["calibrate", "--observations", str(tmp_path / "bad.json"), "--output", str(out)]) == 0
    assert "set aside as outliers" in capsys.readouterr().err
    assert len(json.loads(out.read_text())["diagnostics"]["outliers"]) > 0
    assert main(["calibrate", "--observations", str(tmp_path / "bad.json"), "--output", str(out),
                 "--outliers", "keep"]) == 0
    assert "set aside as outliers" not in capsys.readouterr().err
    assert main(["calibrate", "--observations", str(tmp_path / "bad.json"), "--output", str(out),
                 "--outliers", "drop"]) == 2
