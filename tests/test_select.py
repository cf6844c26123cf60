"""Model selection (hmldc's model="auto"): the criterion, its second-order held-out scores
against exact refits, parsimony, wide lenses, few views, forced models."""
import numpy as np
import pytest

import lenscal
from lenscal.estimation.poses import refine_poses
from lenscal.evaluation import field_errors
from lenscal.evaluation.synthetic import simulate
from lenscal.methods import select as S
from lenscal.methods.common import refine


@pytest.fixture(scope="module")
def hard():
    return simulate("hard", 0.2, rng=11, n_train=8, n_test=4)


@pytest.fixture(scope="module")
def hard_sel(hard):
    return S.select_model(hard.train, families=("polynomial",))


def test_heldout_scores_match_exact_leave_one_view_out_refits(hard, hard_sel):
    """The second-order held-out energy of a fitted member against refitting it without each view
    and re-posing that view with the refit's K and distortion."""
    obs = hard.train
    c = hard_sel.chosen
    rf = c.fitted
    p3 = obs.board.object_points()
    exact = []
    for v in range(len(obs)):
        keep = [i for i in range(len(obs)) if i != v]
        sub = obs.subset([obs.names[i] for i in keep])
        r = refine(sub, rf.model, rf.K, rf.rvecs[keep], rf.tvecs[keep])
        q = obs.views[v].corners
        mask = np.isfinite(q).all(1)
        rv, tv, ok, failed, qp = refine_poses(r.model, r.K, p3, q[None], mask[None], rf.rvecs[v:v + 1],
                                              rf.tvecs[v:v + 1])
        d = qp[0][mask] - q[mask]
        exact.append(float(np.sum(d ** 2)))
    exact = np.array(exact)
    assert c.heldout_sse.sum() == pytest.approx(exact.sum(), rel=0.05)
    assert np.allclose(c.heldout_sse, exact, rtol=0.15)
    assert c.heldout_sse.sum() > c.train_sse  # held out is harder than training


def test_paper_lens_stays_low_order_and_near_the_paper_model(hard, hard_sel):
    assert hard_sel.chosen.family == "polynomial" and hard_sel.chosen.config["radial"] <= 3
    auto = lenscal.calibrate(hard.train)
    paper = lenscal.calibrate(hard.train, radial=2)
    e_auto, e_paper = field_errors(auto, hard)["image"]["rms_px"], field_errors(paper, hard)["image"]["rms_px"]
    assert e_auto < 1.25 * e_paper
    sel = auto.diagnostics["model_selection"]
    assert sum(r["chosen"] for r in sel["candidates"]) == 1
    assert "leave-one-view-out" in sel["criterion"]
    assert "model_selection" not in paper.diagnostics


def test_wide_lens_gets_a_wide_model(tmp_path):
    sim = simulate("fisheye", 0.2, rng=5, n_train=10, n_test=4)
    auto = lenscal.calibrate(sim.train)
    chosen = auto.diagnostics["model_selection"]
    assert chosen["family"] in ("rational", "fisheye") or chosen["config"].get("radial", 0) >= 4
    paper = lenscal.calibrate(sim.train, radial=2)
    assert field_errors(auto, sim)["train_region"]["rms_px"] < 0.5 * field_errors(paper, sim)["train_region"]["rms_px"]


def test_richer_only_when_better_by_a_standard_error():
    simple = S.Candidate("polynomial", {"radial": 1}, 3, heldout_sse=np.full(10, 1.0))
    noisy = S.Candidate("polynomial", {"radial": 2}, 4, heldout_sse=np.array([0.5, 1.4] * 5))  # sum 9.5
    clear = S.Candidate("polynomial", {"radial": 2}, 4, heldout_sse=np.full(10, 0.9))
    assert not S._better(noisy, simple, 1000, True)
    assert S._better(noisy, simple, 1000, True, k_se=0.0)
    assert S._better(clear, simple, 1000, True)
    assert S._choose([noisy, simple], 1000, True) is simple
    assert S._choose([clear, simple], 1000, True) is clear


def test_family_choice_is_the_simplest_member_within_the_margin_of_the_best():
    """The one-standard-error rule: the simplest member that the best (lowest held-out error) does
    not beat by the margin. ``b`` beats ``a`` by the margin (a small consistent gain) and ``c`` is
    the best but noisy against ``a``: the chain of pairwise replacements (``_choose``) climbs to
    ``b``; the rule keeps ``a``, as the best does not beat it by the margin."""
    n = 20
    wobble = 0.2 * np.r_[1.0, -1.0].repeat(n // 2)
    a = S.Candidate("rational", {"num": 0}, 3, heldout_sse=np.full(n, 1.0))
    b = S.Candidate("rational", {"num": 1}, 5, heldout_sse=np.full(n, 0.98))
    c = S.Candidate("rational", {"num": 2}, 8, heldout_sse=np.full(n, 0.97) + wobble)
    assert S._better(b, a, 1000, True) and not S._better(c, a, 1000, True)
    assert S._choose([a, b, c], 1000, True) is b
    assert S._within_margin_of_best([a, b, c], 1000, True) is a
    assert S._within_margin_of_best([b, c], 1000, True) is b
    assert S._within_margin_of_best([a, b], 1000, True) is b  # the best beats a by the margin


def test_richer_members_fitted_only_when_their_estimate_could_win():
    """A richer polynomial member is fitted only when its estimate beats the choice by LOOK_SE:
    on the soft lens (k1 only; seed 2, where radial 3-5 look better "at all" and none wins) the
    search fits radial 2, 1 and 3 (it fitted six members before), and the choice is radial 1."""
    sim = simulate("soft", 0.5, rng=2)
    sel = lenscal.calibrate(sim.train).diagnostics["model_selection"]
    fitted = [r for r in sel["candidates"] if r["fitted"] and r["family"] == "polynomial"]
    assert sel["config"]["radial"] == 1
    assert len(fitted) <= 3
    assert S.LOOK_SE < S.K_SE


def test_few_views_fall_back_to_bic(hard):
    three = hard.train.subset(hard.train.names[:3])
    calib = lenscal.calibrate(three)
    sel = calib.diagnostics["model_selection"]
    assert "information criterion" in sel["criterion"]
    assert any("too few for cross-validation" in n for n in sel["notes"])


def test_forced_overfit_model_is_questioned():
    sim = simulate("soft", 0.5, rng=3, n_train=5, n_test=1, board=lenscal.Board(rows=6, cols=8, spacing=30))
    calib = lenscal.calibrate(sim.train, radial=6, prism=True)
    assert any("do not support" in w for w in calib.diagnostics.get("warnings", []))


def test_ladder_and_neighbours_are_consistent():
    for family in ("polynomial", "rational", "fisheye"):
        members = S.ladder(family)
        keys = {tuple(sorted(m.items())) for m in members}
        for m in members:
            for n in S.neighbours(family, m):
                assert tuple(sorted(n.items())) in keys, (family, m, n)
        assert S.BASE_MEMBER[family] in members


def test_no_valid_candidate_is_an_estimation_failure(hard, monkeypatch, tmp_path, capsys):
    from lenscal.cli import main
    from lenscal.models.one_to_one import OneToOne
    from lenscal.observations import save_observations

    def folds(model, size, **kw):
        return OneToOne(ok=False, grid_step_px=1.0, n_points=1, outside_fraction=0.0, fold_fraction=0.5,
                        max_roundtrip_px=0.0, region="the top-left corner", reason="folds over 50% of the image")
    monkeypatch.setattr(S, "check_one_to_one", folds)
    obs = hard.train.subset(hard.train.names[:5])
    with pytest.raises(lenscal.EstimationError, match="no candidate model is valid: polynomial: .*folds"):
        lenscal.calibrate(obs)
    save_observations(obs, tmp_path / "obs.json")
    assert main(["calibrate", "--observations", str(tmp_path / "obs.json"), "--output", str(tmp_path / "m.json")]) == 1
    err = capsys.readouterr().err
    assert "no candidate model is valid" in err and "Traceback" not in err
    assert not (tmp_path / "m.json").exists()


def test_outer_corner_comparison_with_a_corner_beyond_a_models_reach():
    """The extrapolation tie-break's comparison: inf energy (an outer corner the model cannot reach)
    loses to finite energies, two such models do not replace each other, and no numpy warning
    (inf - inf) leaks out."""
    import warnings
    from lenscal.methods.select import _outer_better
    finite = np.array([1.0, 2.0, 1.5, 1.2])
    beyond = np.array([1.0, np.inf, 1.5, 1.2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _outer_better(finite, beyond) and not _outer_better(beyond, finite)
        assert not _outer_better(beyond, beyond.copy())
        assert _outer_better(0.5 * finite, finite) and not _outer_better(finite, 0.5 * finite)
        assert not _outer_better(finite + np.array([0.1, -0.1, 0.1, -0.1]), finite)  # within the margin


def test_no_numpy_warning_leaks_from_the_wide_lens_tie_break():
    """Simulated fisheye σ 0.1 seed 2: a tied member cannot reach some outer corners (inf energy);
    the tie-break compared them by subtraction and numpy warned (inf - inf) out of calibrate."""
    import warnings
    obs = lenscal.simulate("fisheye", 0.1, rng=2).train
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        calib = lenscal.calibrate(obs)
    rows = [r for r in calib.diagnostics["model_selection"]["candidates"] if r.get("extrapolation_rms_px") is not None]
    assert any(r["extrapolation_rms_px"] == float("inf") for r in rows)  # the case this test is about
    assert all(r["extrapolation_rms_px"] < float("inf") for r in rows if r["chosen"])


def _simulated(family, config, coeffs, centre, focal, sigma=0.1, seed=0):
    """bench_wide_lenses.py's lenses (15 training views, 5 test views)."""
    from lenscal.models import make_model
    truth = make_model(family, centre=centre, scale=focal, coeffs=coeffs, **config)
    return simulate("hard", sigma, rng=seed, distortion=truth, focal=focal)


def test_a_richer_member_beyond_the_neighbours_is_fitted_when_its_estimate_is_clearly_better():
    """A mustache lens (OpenCV k1 = -0.25, k2 = 0.35; benchmarks/bench_wide_lenses.py "mustache"):
    radial 3 looks worse than the base radial 2, radial 4 clearly better. Searching only the
    neighbours stopped at radial 2 (boards 0.055 px, whole image 0.26 px); the far member is
    fitted, which takes the selection on to the wide families (rational 2/2: 0.006 / 0.019)."""
    sim = _simulated("opencv", {"n": 5}, [-0.25, 0.35, 0.0, 0.0, 0.0], (322.0, 238.0), 500.0)
    calib = lenscal.calibrate(sim.train)
    fe = field_errors(calib, sim, train=sim.train)
    chosen = calib.diagnostics["model_selection"]["chosen"]
    assert chosen != "polynomial radial=2 tangential"
    assert fe["train_region"]["rms_px"] < 0.02 and fe["image"]["rms_px"] < 0.1, (chosen, fe)


def test_a_member_fit_lost_in_a_far_minimum_is_refitted_from_the_closed_form():
    """A ~167-degree equisolid fisheye: fisheye radial 3 fitted from its second-order estimate
    about radial 3 + tangential ended at 21 px RMS (estimate 0.22); refitted from the closed form
    on its neighbour's fit it is where its neighbours are."""
    sim = _simulated("kannala_brandt", {}, [-1 / 24, 1 / 1920, -1 / 322560, 1 / 92897280], (321.0, 241.0), 300.0)
    sel = lenscal.calibrate(sim.train).diagnostics["model_selection"]
    rows = {r["model"]: r for r in sel["candidates"] if r["fitted"]}
    assert "fisheye radial=3" in rows and "fisheye radial=3 tangential" in rows
    assert rows["fisheye radial=3"]["train_rms_px"] < 1.01 * rows["fisheye radial=3 tangential"]["train_rms_px"]
