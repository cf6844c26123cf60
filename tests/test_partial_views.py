"""Partial views (boards cut by the image border, corners missing): every method uses them."""
import numpy as np
import pytest

import lenscal
from lenscal.evaluation import field_errors
from lenscal.evaluation.synthetic import simulate
from lenscal.methods.mldc import constrained_corners
from lenscal.observations import Observations, View


def cut(obs, every=2, keep=0.5):
    """Every ``every``-th view keeps only the corners left of its ``keep`` quantile of u."""
    views = []
    for j, v in enumerate(obs.views):
        c = np.array(v.corners)
        if j % every == 0:
            c[c[:, 0] > np.nanquantile(c[:, 0], keep)] = np.nan
        views.append(View(v.name, c))
    return Observations(obs.image_size, obs.board, views)


@pytest.fixture(scope="module")
def sim():
    return simulate("hard", 0.1, rng=3, n_train=10, n_test=3)


def test_hmldc_uses_partial_views(sim):
    part = cut(sim.train)
    full = lenscal.calibrate(sim.train)
    calib = lenscal.calibrate(part)
    assert sorted(calib.poses) == sorted(part.names)
    assert field_errors(calib, sim)["image"]["rms_px"] < 1.5 * field_errors(full, sim)["image"]["rms_px"] + 0.005


@pytest.mark.parametrize("method", ["fccm", "nmldc"])
def test_other_methods_run_on_partial_views(sim, method):
    calib = lenscal.calibrate(cut(sim.train), method=method)
    assert np.isfinite(field_errors(calib, sim)["image"]["rms_px"])


def test_constrained_corners():
    board = lenscal.Board(rows=4, cols=5)
    c = np.zeros((20, 2))
    c[[3, 4, 8, 9, 13, 14, 18]] = np.nan  # columns 3-4 mostly gone; column 4 keeps one corner
    m = constrained_corners(c, board)
    assert not m[19]  # column 4 has 1 corner
    assert m[[0, 1, 2, 5, 6, 7, 10, 11, 12, 15, 16, 17]].all()


def test_mldc_says_what_it_skipped(sim):
    part = cut(sim.train)
    c = np.array(part.views[1].corners)
    c[np.random.default_rng(0).random(len(c)) < 0.95] = np.nan  # scattered stragglers
    views = [View(v.name, c if j == 1 else v.corners) for j, v in enumerate(part.views)]
    part = Observations(part.image_size, part.board, views)
    calib = lenscal.calibrate(part, method="mldc")
    skipped = calib.diagnostics["skipped_corners"]
    for v in part.views:  # a cut board's diagonal edge leaves short lines too
        n = int(np.isfinite(v.corners).all(1).sum() - constrained_corners(v.corners, part.board).sum())
        assert skipped.get(v.name, 0) == n
    assert max(skipped, key=skipped.get) == part.names[1]
    assert any("mldc skipped" in w and part.names[1] in w for w in calib.diagnostics["warnings"])
    assert "skipped_corners" not in lenscal.calibrate(sim.train, method="mldc").diagnostics
