"""Metrics (e_d, NCE, straightness, cross-ratio, field and parameter errors), splits and their
input checks: hand-computed cases and simulations with known truth."""
import json

import numpy as np
import pytest

from lenscal import Board, Calibration, EstimationError, InputError, Observations, PolynomialModel, View
from lenscal.evaluation import (as_truth, cross_ratio_error, cross_validate, evaluate, field_errors, image_grid, nce,
                                parameter_errors, split_views, straightness_error, test_error, training_region)
from lenscal.estimation.pinhole import project
from lenscal.evaluation.synthetic import save_simulation, simulate


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def sim_soft_clean():
    return simulate("soft", 0.0, rng=3, n_train=6, n_test=3)


@pytest.fixture(scope="module")
def sim_soft_noisy():
    return simulate("soft", 0.2, rng=4, n_train=6, n_test=3)


def perfect(sim, poses=False):
    """The true camera as a Calibration (optionally with the true training poses)."""
    p = {}
    if poses:
        p = {v["name"]: {"rvec": v["rvec"], "tvec": v["tvec"]} for v in sim.views if v["split"] == "train"}
    return Calibration(distortion=sim.camera.distortion, image_size=sim.camera.image_size,
                       camera_matrix=sim.camera.K, board=sim.train.board, method="truth", poses=p)


def one_line(e):
    msg = str(e.value)
    assert "\n" not in msg and msg
    return msg


def identity_calib(size, K, board):
    m = PolynomialModel(None, centre=((size[0] - 1) / 2, (size[1] - 1) / 2), scale=500.0)
    return Calibration(distortion=m, image_size=size, camera_matrix=np.asarray(K, float), board=board)


# --------------------------------------------------------------------------- e_d
def test_e_d_of_perfect_calibration_is_zero(sim_soft_clean):
    r = test_error(perfect(sim_soft_clean), sim_soft_clean.test)
    assert r["mean_px"] < 1e-9 and r["rms_px"] < 1e-9 and r["max_px"] < 1e-8
    assert r["pose"] == "pnp+refined" and r["failed"] == 0
    assert set(r["views"]) == set(sim_soft_clean.test.names)
    assert r["n_points"] == sum(v.count for v in sim_soft_clean.test.views)
    r2 = test_error(perfect(sim_soft_clean), sim_soft_clean.test, refine_pose=False)
    assert r2["pose"] == "pnp" and r2["mean_px"] < 1e-8


def test_e_d_is_the_mean_distance_to_the_reported_reprojection(sim_soft_noisy):
    cal = perfect(sim_soft_noisy)
    obs = sim_soft_noisy.train
    r = test_error(cal, obs)
    p3 = obs.board.object_points()
    d = []
    for v in obs.views:
        pv = r["views"][v.name]
        q = cal.distort(project(p3, cal.K, pv["rvec"], pv["tvec"]))
        dv = np.hypot(*(q - v.corners).T)
        assert pv["mean_px"] == pytest.approx(dv.mean(), rel=1e-10)
        d.append(dv)
    d = np.concatenate(d)
    assert r["mean_px"] == pytest.approx(d.mean(), rel=1e-10)
    assert r["rms_px"] == pytest.approx(np.sqrt(np.mean(d ** 2)), rel=1e-10)
    # the noise is Gaussian with the per-view sigma: e_d ~ E|n| = sigma sqrt(pi/2) (pose absorbs ~nothing)
    for t in sim_soft_noisy.views:
        if t["split"] == "train":
            assert r["views"][t["name"]]["mean_px"] == pytest.approx(t["sigma"] * np.sqrt(np.pi / 2), rel=0.08)
    # refining the pose on the distorted error can only lower it
    assert r["mean_px"] <= test_error(cal, obs, refine_pose=False)["mean_px"] + 1e-12


# --------------------------------------------------------------------------- NCE
def _plane_views(K, board, size, poses, shift):
    p3 = board.object_points()
    views = []
    for k, (rv, tv) in enumerate(poses):
        views.append(View(f"v{k}", project(p3, K, rv, tv) + np.asarray(shift, float)))
    return Observations(size, board, views)


def test_nce_hand_computed_and_z_squared():
    """A uniform 0.5 px error in u, alpha = 800, beta = 600: every corner has
    e_n = (0.5/800) / sqrt((800^-2 + 600^-2)/12) at any depth (Weng's z^2)."""
    size = (640, 480)
    K = np.array([[800.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    board = Board(rows=4, cols=5, spacing=10.0, unit="mm")
    poses = [(np.array([0.1, -0.05, 0.0]), np.array([-20.0, -15.0, 400.0])),
             (np.array([-0.2, 0.1, 0.05]), np.array([-20.0, -15.0, 1600.0]))]  # 4x deeper
    obs = _plane_views(K, board, size, poses, (0.5, 0.0))
    truth = {"format": "lenscal.truth/1", "image_size": list(size), "camera_matrix": K.tolist(),
             "distortion": identity_calib(size, K, board).distortion.to_dict(), "board": board.to_dict(),
             "views": [{"name": f"v{k}", "rvec": rv.tolist(), "tvec": tv.tolist()} for k, (rv, tv) in enumerate(poses)]}
    cal = identity_calib(size, K, board)
    expected = (0.5 / 800) / np.sqrt((800.0 ** -2 + 600.0 ** -2) / 12)
    assert expected == pytest.approx(1.0392304845, rel=1e-9)
    r = nce(cal, obs, truth=truth, mode="paper")
    assert r["mean"] == pytest.approx(expected, rel=1e-9)
    assert r["max"] == pytest.approx(expected, rel=1e-9)
    # the same at both depths: the z^2 of Weng (with z alone they would differ by a factor 2)
    assert r["views"]["v0"]["mean"] == pytest.approx(r["views"]["v1"]["mean"], rel=1e-9)
    # a uniform shift is a homography of the ideal image: the aligned NCE does not charge it
    ra = nce(cal, obs, truth=truth, mode="aligned")
    assert ra["mean"] < 1e-6 and ra["mode"] == "aligned"
    assert nce(cal, obs, truth=truth)["mode"] == "aligned"  # the default with a truth
    assert nce(cal, obs)["mode"] == "pnp"


def test_nce_of_perfect_calibration_is_zero(sim_soft_clean):
    cal = perfect(sim_soft_clean)
    for mode in ("pnp", "paper", "aligned"):
        r = nce(cal, sim_soft_clean.test, truth=sim_soft_clean, mode=mode)
        assert r["mean"] < 1e-8, mode


def test_nce_is_digitisation_relative(sim_soft_noisy):
    """Noisy views with the perfect model: e_n ~ sqrt(6) * E|n| for alpha = beta (noise only)."""
    r = nce(perfect(sim_soft_noisy), sim_soft_noisy.train, truth=sim_soft_noisy)
    for t in sim_soft_noisy.views:
        if t["split"] == "train":
            assert r["views"][t["name"]]["mean"] == pytest.approx(
                np.sqrt(6) * t["sigma"] * np.sqrt(np.pi / 2), rel=0.08)


def test_truth_as_path_dict_and_simulation(tmp_path, sim_soft_clean):
    paths = save_simulation(sim_soft_clean, tmp_path)
    cal = perfect(sim_soft_clean)
    for t in (sim_soft_clean, str(paths["truth"]), paths["truth"], sim_soft_clean.truth_dict()):
        tt = as_truth(t)
        assert np.allclose(tt["K"], sim_soft_clean.camera.K) and len(tt["poses"]) == 9
        assert nce(cal, sim_soft_clean.test, truth=t)["mean"] < 1e-8


# --------------------------------------------------------------------------- invariants
def test_straightness_hand_computed():
    pytest.importorskip("lenscal.estimation.invariants")
    board = Board(rows=2, cols=3, spacing=10.0)
    q = np.array([[10, 10], [20, 11], [30, 10], [10, 20], [20, 20], [30, 20]], float)
    obs = Observations((100, 100), board, [View("a", q)])
    cal = identity_calib((100, 100), np.diag([100.0, 100.0, 1.0]), board)
    r = straightness_error(cal, obs)
    # row 0 fits y = 31/3: distances 1/3, 2/3, 1/3; row 1 straight; 2-point columns are left out
    assert r["n_residuals"] == 6
    assert r["rms_px"] == pytest.approx(1 / 3, rel=1e-12)
    assert r["max_px"] == pytest.approx(2 / 3, rel=1e-12)


def test_cross_ratio_hand_computed():
    pytest.importorskip("lenscal.estimation.invariants")
    board = Board(rows=2, cols=4, spacing=10.0)
    q = np.array([[0, 0], [10, 0], [20, 0], [40, 0], [0, 10], [10, 10], [20, 10], [30, 10]], float) + 5
    obs = Observations((100, 100), board, [View("a", q)])
    cal = identity_calib((100, 100), np.diag([100.0, 100.0, 1.0]), board)
    r = cross_ratio_error(cal, obs)
    # row 0: CR = (20*30)/(40*10) = 1.5 vs 4/3; row 1 regular; columns have 2 corners only
    assert r["n_residuals"] == 2
    assert r["rms"] == pytest.approx((1.5 - 4 / 3) / np.sqrt(2), rel=1e-12)
    assert r["max"] == pytest.approx(1.5 - 4 / 3, rel=1e-12)


def test_invariant_metrics_on_simulation(sim_soft_clean):
    pytest.importorskip("lenscal.estimation.invariants")
    cal = perfect(sim_soft_clean)
    assert straightness_error(cal, sim_soft_clean.test)["rms_px"] < 1e-9
    assert cross_ratio_error(cal, sim_soft_clean.test)["rms"] < 1e-10
    none = identity_calib(cal.image_size, cal.K, cal.board)
    assert straightness_error(none, sim_soft_clean.test)["rms_px"] > 0.1  # the soft distortion itself (~0.3 px)


# --------------------------------------------------------------------------- field and parameters
def test_field_errors_truth_is_zero_and_training_region(sim_soft_clean):
    cal = perfect(sim_soft_clean, poses=True)
    f = field_errors(cal, sim_soft_clean, train=sim_soft_clean.train)
    assert f["image"]["rms_px"] < 1e-9 and f["train_region"]["rms_px"] < 1e-9
    assert f["train_region"]["source"] == "train observations"
    f2 = field_errors(cal, sim_soft_clean)  # region from the calibration's own poses
    assert f2["train_region"]["source"] == "calibration poses"
    assert f2["train_region"]["area_fraction"] == pytest.approx(f["train_region"]["area_fraction"], abs=0.02)
    # a wrong k1: the error is positive, and the region's points are inside the training hull
    m = sim_soft_clean.camera.distortion
    wrong = Calibration(distortion=m.with_coeffs(m.coeffs * [0.95, 1, 1, 1]), image_size=cal.image_size,
                        camera_matrix=cal.K, board=cal.board)
    fw = field_errors(wrong, sim_soft_clean, train=sim_soft_clean.train)
    assert fw["image"]["rms_px"] > fw["train_region"]["rms_px"] > 0.01
    hull = training_region(sim_soft_clean.train)
    grid = image_grid(cal.image_size)
    assert 3 <= len(hull) < len(grid)


def test_parameter_errors():
    t = PolynomialModel([-0.2, 0.01, 0.001, -0.002], centre=(317, 244), scale=750.0)
    e = t.rescaled(1000.0)
    r = parameter_errors(e, t)
    assert r["comparable"] and r["scale"] == 750.0
    for v in r["params"].values():
        assert abs(v["error"]) < 1e-15
    from lenscal import OpenCVModel
    o = OpenCVModel([0.1, 0, 0, 0], centre=(320, 240), scale=(750, 750), n=4)
    r2 = parameter_errors(o, t)
    assert not r2["comparable"] and r2["centre_error_px"] == [3.0, -4.0] and r2["centre_error_norm_px"] == 5.0
    cal = Calibration(distortion=e, image_size=(640, 480), camera_matrix=np.array([[751, 0, 321], [0, 749, 239], [0, 0, 1.0]]))
    r3 = parameter_errors(cal, t, truth_K=np.array([[750, 0, 320], [0, 750, 240], [0, 0, 1.0]]))
    assert r3["camera_matrix"] == {"fx": 1.0, "fy": -1.0, "cx": 1.0, "cy": -1.0}


# --------------------------------------------------------------------------- evaluate, splits
def test_evaluate_bundle_is_json(sim_soft_clean):
    r = evaluate(perfect(sim_soft_clean, poses=True), sim_soft_clean.test, truth=sim_soft_clean,
                 train=sim_soft_clean.train)
    s = json.dumps(r, allow_nan=False)
    assert json.loads(s) == r
    for key in ("e_d", "nce", "nce_truth", "nce_paper", "field", "parameters", "straightness", "cross_ratio"):
        assert key in r
    assert r["e_d"]["mean_px"] < 1e-9 and r["nce_truth"]["mean"] < 1e-8 and r["field"]["image"]["rms_px"] < 1e-9
    r0 = evaluate(perfect(sim_soft_clean), sim_soft_clean.test)
    assert "field" not in r0 and r0["nce"]["mode"] == "pnp"


def test_split_views_kfold_and_named(sim_soft_clean):
    obs = sim_soft_clean.train
    splits = split_views(obs, kfold=3, seed=1)
    assert len(splits) == 3
    tests = [n for _, te in splits for n in te.names]
    assert sorted(tests) == sorted(obs.names)  # every view tested exactly once
    for tr, te in splits:
        assert set(tr.names).isdisjoint(te.names) and len(tr) + len(te) == len(obs)
    assert [te.names for _, te in split_views(obs, kfold=3, seed=1)] == [te.names for _, te in splits]
    [(tr, te)] = split_views(obs, test=[obs.names[2], obs.names[0]])
    assert te.names == [obs.names[0], obs.names[2]] and len(tr) == len(obs) - 2


def test_cross_validate_table(sim_soft_clean):
    views = sim_soft_clean.train.views + sim_soft_clean.test.views
    obs = Observations(sim_soft_clean.train.image_size, sim_soft_clean.train.board, views)

    def oracle(o):
        return perfect(sim_soft_clean)

    cv = cross_validate(obs, oracle, kfold=3, truth=sim_soft_clean)
    assert len(cv["folds"]) == 3 and len(cv["rows"]) == 3
    for row in cv["rows"]:
        assert row["train_e_d_px"] < 1e-9 and row["test_e_d_px"] < 1e-9
        assert row["test_nce_truth"] < 1e-8 and row["test_field_rms_px"] < 1e-9
    assert cv["mean"]["n_train"] == 6
    json.dumps(cv, allow_nan=False)


# --------------------------------------------------------------------------- bad input
def test_mismatched_board_and_image_size(sim_soft_clean):
    cal = perfect(sim_soft_clean)
    other_board = simulate("soft", 0.0, rng=0, n_train=1, n_test=0, board=Board(rows=6, cols=8, spacing=20.0, unit="mm"))
    with pytest.raises(InputError) as e:
        test_error(cal, other_board.train)
    assert "board" in one_line(e)
    big = Observations((800, 600), sim_soft_clean.test.board, sim_soft_clean.test.views)
    for fn in (test_error, nce, straightness_error, cross_ratio_error, evaluate):
        with pytest.raises(InputError) as e:
            fn(cal, big)
        msg = one_line(e)
        assert "800x600" in msg and "640x480" in msg


def test_truth_that_does_not_match(sim_soft_clean, tmp_path):
    cal = perfect(sim_soft_clean)
    d = sim_soft_clean.truth_dict()
    d["image_size"] = [800, 600]
    with pytest.raises(InputError) as e:
        nce(cal, sim_soft_clean.test, truth=d)
    assert "800x600" in one_line(e)
    d = sim_soft_clean.truth_dict()
    d["board"] = {"rows": 6, "cols": 8, "spacing": 20.0, "unit": "mm"}
    with pytest.raises(InputError) as e:
        evaluate(cal, sim_soft_clean.test, truth=d)
    assert "board" in one_line(e)
    d = sim_soft_clean.truth_dict()
    d["views"] = d["views"][:2]
    with pytest.raises(InputError) as e:
        nce(cal, sim_soft_clean.test, truth=d)
    assert "not in the truth" in one_line(e)
    with pytest.raises(InputError) as e:
        field_errors(Calibration(distortion=cal.distortion, image_size=(800, 600)), sim_soft_clean)
    one_line(e)
    with pytest.raises(InputError):
        as_truth(42)
    bad = tmp_path / "truth.json"
    bad.write_text('{"format": "something/else"}')
    with pytest.raises(InputError):
        nce(cal, sim_soft_clean.test, truth=bad)


def test_bad_splits_and_options(sim_soft_clean):
    obs = sim_soft_clean.train
    with pytest.raises(InputError) as e:
        split_views(obs, kfold=len(obs) + 1)
    assert "kfold" in one_line(e)
    for kw in ({"kfold": 1}, {"kfold": 2.5}, {}, {"kfold": 2, "test": ["view00"]}, {"test": ["nope"]},
               {"test": obs.names}, {"test": []}):
        with pytest.raises(InputError) as e:
            split_views(obs, **kw)
        one_line(e)
    three = obs.subset([0, 1, 2])
    with pytest.raises(EstimationError) as e:  # 2 training views left: the method cannot estimate
        cross_validate(three, "fccm", kfold=3)
    assert "fold 1 of 3" in one_line(e) and "2 views" in str(e.value)
    with pytest.raises(InputError) as e:
        cross_validate(obs, "fccm", kfold=2, nonsense=1)
    assert "nonsense" in one_line(e)
    with pytest.raises(InputError):
        cross_validate(obs, "no-such-method")


def test_metric_options_and_missing_K(sim_soft_clean):
    cal = perfect(sim_soft_clean)
    with pytest.raises(InputError) as e:
        nce(cal, sim_soft_clean.test, mode="paper")
    assert "truth" in one_line(e)
    with pytest.raises(InputError):
        nce(cal, sim_soft_clean.test, truth=sim_soft_clean, mode="weng")
    noK = Calibration(distortion=cal.distortion, image_size=cal.image_size, board=cal.board)
    with pytest.raises(InputError) as e:
        test_error(noK, sim_soft_clean.test)
    assert "camera matrix" in one_line(e)
    with pytest.raises(InputError):
        test_error("not a calibration", sim_soft_clean.test)


# --------------------------------------------------------------------------- vectorised poses
def _opencv_calib(sim):
    from lenscal.methods import fccm
    return fccm(sim.train)


def _per_view_refine(model, q_obs, p3, K, rvec, tvec, max_iter=50):
    """Reference for the vectorised pose LM: one view's pose minimising
    sum |D(K [R|t] p) - q_obs|^2 by lenscal.estimation.lm, projections by cv2.projectPoints."""
    from lenscal.estimation.lm import levenberg_marquardt
    from lenscal.estimation.pinhole import project_jacobians
    q_obs = np.asarray(q_obs, float)
    state = {"q0": q_obs.copy()}
    n = len(q_obs)

    def residual(x, jac):
        qi, dqi, _ = project_jacobians(p3, K, x[:3], x[3:])
        if not jac:
            r = (model.distort(qi, q0=state["q0"]) - q_obs).ravel()
            return r if np.all(np.isfinite(r)) else np.full(2 * n, np.inf)
        qd, Dq, _ = model.distort(qi, jacobians=True, q0=state["q0"])
        state["q0"] = qd
        return (qd - q_obs).ravel(), np.einsum("nij,njk->nik", Dq, dqi).reshape(2 * n, 6)

    res = levenberg_marquardt(residual, np.concatenate([np.ravel(rvec), np.ravel(tvec)]), max_iter=max_iter,
                              ftol=1e-15, xtol=1e-15, gtol=1e-12)
    return res.x[:3].copy(), res.x[3:].copy(), bool(res.success)


@pytest.mark.parametrize("kind", ["polynomial", "opencv"])
def test_vectorised_poses_match_per_view_solvers(sim_soft_noisy, kind):
    """The poses of all views at once (one LM with 6x6 blocks) are those of the per-view solvers:
    PnP = lenscal.estimation.pinhole.solve_pnp (OpenCV's LM), refined = the per-view lenscal.estimation.lm refinement;
    with some corners missing (NaN) too."""
    from lenscal.evaluation.metrics import view_geometry as _view_geometry
    from lenscal.estimation.pinhole import solve_pnp
    cal = perfect(sim_soft_noisy) if kind == "polynomial" else _opencv_calib(sim_soft_noisy)
    corners = [v.corners.copy() for v in sim_soft_noisy.train.views]
    corners[1][::7] = np.nan  # a view with missing corners
    views = [View(v.name, c) for v, c in zip(sim_soft_noisy.train.views, corners)]
    obs = Observations(sim_soft_noisy.train.image_size, sim_soft_noisy.train.board, views)
    p3 = obs.board.object_points()
    geo = _view_geometry(cal, obs)
    for g, v in zip(geo, obs.views):
        qi = cal.undistort(v.corners)
        rv, tv = solve_pnp(qi, p3, cal.K)
        # OpenCV's LM stops a little earlier (~1e-8 rad); ours is at least as good a minimum
        assert np.allclose(g["pnp"][0], rv, atol=1e-7) and np.allclose(g["pnp"][1], tv, atol=1e-5)
        ok = g["ok"]
        cost = [np.sum((project(p3, cal.K, *pose) - qi)[ok] ** 2) for pose in (g["pnp"], (rv, tv))]
        assert cost[0] <= cost[1] * (1 + 1e-12)
        r2, t2, s2 = _per_view_refine(cal.distortion, v.corners[ok], p3[ok], cal.K, rv, tv)
        assert g["refine_success"] and s2
        assert np.allclose(g["refined"][0], r2, atol=1e-8) and np.allclose(g["refined"][1], t2, atol=1e-6)
        # the stored re-projections are D(K [R|t] p) at the refined pose
        qd = cal.distort(project(p3, cal.K, *g["refined"]))
        assert np.allclose(g["q_reproj"][ok], qd[ok], atol=1e-9)


def test_pose_problem_gradient_is_exact(sim_soft_noisy):
    """Analytic normal equations of the vectorised pose LM against central differences of its cost
    along the local increment (rotation applied in the camera frame)."""
    from lenscal.estimation.poses import PoseProblem as _PoseProblem
    from lenscal.estimation.pinhole import rodrigues
    cal = perfect(sim_soft_noisy)
    obs = sim_soft_noisy.train
    p3 = obs.board.object_points()
    q = np.stack([v.corners for v in obs.views])[:2]
    prob = _PoseProblem(cal.distortion, cal.K, p3, q, np.all(np.isfinite(q), 2))
    poses = [t for t in sim_soft_noisy.views if t["split"] == "train"][:2]
    R = rodrigues([p["rvec"] for p in poses])[0]
    t = np.array([p["tvec"] for p in poses], float) + [[1.0, -0.5, 2.0], [0.3, 0.2, -1.0]]
    views = np.arange(2)
    cost, A, g, *_ = prob.evaluate(views, R, t, None)
    for i in range(6):
        h = 1e-6
        c = []
        for sgn in (1, -1):
            dx = np.zeros((2, 6))
            dx[:, i] = sgn * h
            dR = rodrigues(dx[:, :3])[0]
            c.append(prob.evaluate(views, dR @ R, (dR @ t[:, :, None])[:, :, 0] + dx[:, 3:], None)[0])
        fd = (c[0] - c[1]) / (2 * h)
        assert np.allclose(fd, g[:, i], rtol=1e-5, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(A) > 0)


def test_shared_geometry_gives_the_same_metrics(sim_soft_noisy):
    """Metrics computed from one shared geometry (as the sweep does) equal the stand-alone ones."""
    from lenscal.evaluation.metrics import view_geometry as _view_geometry
    cal, obs = perfect(sim_soft_noisy), sim_soft_noisy.test
    geo = _view_geometry(cal, obs)
    assert test_error(cal, obs, _geometry=geo)["mean_px"] == pytest.approx(test_error(cal, obs)["mean_px"], rel=1e-12)
    for mode in ("pnp", "paper", "aligned"):
        truth = None if mode == "pnp" else sim_soft_noisy
        a = nce(cal, obs, truth=truth, mode=mode, _geometry=geo)["mean"]
        assert a == pytest.approx(nce(cal, obs, truth=truth, mode=mode)["mean"], rel=1e-12)
