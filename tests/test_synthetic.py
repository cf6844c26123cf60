"""The paper's simulation (section 5.2)."""
import numpy as np
import pytest

from lenscal.errors import InputError
from lenscal.estimation.pinhole import project
from lenscal.evaluation.synthetic import LEVELS, load_truth, save_simulation, simulate, truth_model


def test_paper_setup(sim_hard):
    s = sim_hard
    assert s.train.image_size == (640, 480) and len(s.train) == 15 and len(s.test) == 5
    assert (s.train.board.rows, s.train.board.cols, s.train.board.spacing) == (28, 40, 7.5)
    np.testing.assert_array_equal(s.camera.K, [[750, 0, 320], [0, 750, 240], [0, 0, 1]])
    d = s.camera.distortion
    assert d.params() == {"k1": -0.3, "k2": -0.045, "p1": -0.005, "p2": -0.00025}
    assert tuple(d.centre) == (305, 257) and tuple(d.scale) == (750, 750)
    assert truth_model("soft").params()["k1"] == -0.2 and tuple(truth_model("soft").centre) == (317, 244)
    tilts = [v["tilt_deg"] for v in s.views]
    assert min(tilts) == 0 and max(tilts) == pytest.approx(70)
    for v in s.train.views + s.test.views:  # every corner inside the image
        assert np.all(v.corners >= 0) and np.all(v.corners[:, 0] <= 639) and np.all(v.corners[:, 1] <= 479)


def test_noise_model_and_truth_consistency():
    s = simulate("hard", 0.5, rng=3)
    clean = simulate("hard", 0.0, rng=3)
    obj = s.train.board.object_points()
    for v, vt, vc in zip(s.train.views, s.views, clean.train.views):
        ideal = project(obj, s.camera.K, vt["rvec"], vt["tvec"])
        np.testing.assert_allclose(s.camera.distortion.undistort(vc.corners), ideal, atol=1e-8)
        sigma = 0.5 * (1 + vt["tilt_deg"] / 70)  # sigma at 0 deg growing to 2 sigma at 70 deg
        assert vt["sigma"] == pytest.approx(sigma)
        err = (v.corners - vc.corners).ravel()
        assert np.std(err) == pytest.approx(sigma, rel=0.1)
    for v, vc in zip(s.test.views, clean.test.views):  # test views are noise-free
        np.testing.assert_array_equal(v.corners, vc.corners)


def test_seeded_and_saved(tmp_path):
    a, b = simulate("soft", 0.1, rng=7), simulate("soft", 0.1, rng=7)
    np.testing.assert_array_equal(a.train.corners(), b.train.corners())
    assert not np.array_equal(a.train.corners(), simulate("soft", 0.1, rng=8).train.corners())
    paths = save_simulation(a, tmp_path)
    t = load_truth(paths["truth"])
    assert t["distortion"] == a.camera.distortion and t["seed"] == 7
    np.testing.assert_array_equal(t["K"], a.camera.K)


def test_bad_arguments():
    with pytest.raises(InputError, match="level"):
        simulate("medium")
    with pytest.raises(InputError, match="sigma"):
        simulate("hard", -1)
    assert set(LEVELS) >= {"hard", "soft"}
