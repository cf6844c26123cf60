"""The residual field (spline family, hmldc's ``residual`` option): the B-spline basis, the
penalty, recovery of a known field in simulation, no field on the paper's lens, serialisation.
The contract tests of the family run over the registry in ``tests/test_models.py``."""
import json

import numpy as np
import pytest

import lenscal
from lenscal import InputError
from lenscal.board import Board
from lenscal.evaluation.field import field_errors
from lenscal.evaluation.synthetic import simulate, truth_model
from lenscal.models import SplineModel, make_model, model_from_dict
from lenscal.models.spline import bspline_weights

SIZE = (640, 480)
BOARD = Board(rows=14, cols=20, spacing=15, unit="mm")


def bumped_lens():
    """The paper's hard lens plus a smooth bump of ~1.6 px over a 4 x 3 grid."""
    truth = SplineModel.on(truth_model("hard"), SIZE, cells=(4, 3))
    nu, nv = truth.shape
    gu, gv = np.meshgrid(np.linspace(-1, 1, nu), np.linspace(-1, 1, nv))
    bump = np.exp(-3 * ((gu - 0.3) ** 2 + (gv + 0.2) ** 2))
    return truth.with_coeffs(np.concatenate([2.0 * bump.ravel(), -1.5 * (gu * gv * bump).ravel()]) / 750)


def test_basis_partition_of_unity_and_linear_reproduction():
    t = np.linspace(-0.5, 6.5, 301)
    k, w, dw = bspline_weights(t, 6)
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-12)
    np.testing.assert_allclose(dw.sum(0), 0.0, atol=1e-12)
    centres = k[None] + np.arange(4)[:, None] - 1.0  # basis i is centred at t = i - 1
    np.testing.assert_allclose((w * centres).sum(0), t, atol=1e-12)
    np.testing.assert_allclose((dw * centres).sum(0), 1.0, atol=1e-12)


def test_basis_products_equal_the_dense_basis_products():
    """The closed form's sparse B B^T and rhs^T B^T (one 16 x 16 product per cell) equal the dense
    basis's, points beyond the image (the basis continued linearly) included."""
    m = SplineModel.on(truth_model("hard"), SIZE, cells=(5, 4))
    rng = np.random.default_rng(3)
    q = rng.uniform([-40, -30], [680, 510], (3000, 2))
    rhs = rng.normal(size=(3000, 2))
    BB, Br = m.basis_products(q[:, 0], q[:, 1], rhs)
    _, _, B = m.field_xy(q[:, 0], q[:, 1], 2, values=False)
    np.testing.assert_allclose(BB, B @ B.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Br, rhs.T @ B.T, rtol=1e-12, atol=1e-12)


def test_penalty_determines_every_coefficient_and_its_null_space_is_gauge_free():
    m = SplineModel.on(truth_model("hard"), SIZE, cells=(5, 4))
    E = m.penalty_matrix()[:, :-2]
    assert np.linalg.matrix_rank(E) == E.shape[1]  # smoothness + gauge: every coefficient determined
    nu, nv = m.shape
    gu, gv = np.meshgrid(np.arange(nu), np.arange(nv))
    smooth_only = SplineModel.on(truth_model("hard"), SIZE, cells=(5, 4), smooth=1.0).penalty_matrix()
    affine = np.concatenate([(1 + 0.5 * gu - 0.2 * gv).ravel(), (2 - gu + gv).ravel()]) / 750
    r = smooth_only[:, :-2] @ affine
    # the smoothness rows vanish on an affine field; the gauge rows do not (they hold it at zero)
    n_d = (nu - 2) * nv + nu * (nv - 2) + (nu - 1) * (nv - 1)
    np.testing.assert_allclose(r[:n_d], 0, atol=1e-9)
    assert np.abs(r[n_d:n_d + 3]).max() > 1


@pytest.mark.parametrize("config, match", [
    (dict(base="opencv"), "`base` must be one of polynomial, rational, fisheye"),
    (dict(cells=(0, 3)), "`cells` must be two integers 1..40"),
    (dict(cells=(2.5, 3)), "`cells` must be two integers"),
    (dict(domain=None), r"`domain` must be \(u_min, v_min, u_max, v_max\) px"),
    (dict(domain=(0, 0, -1, 5)), "`domain` must be"),
    (dict(smooth=-1), "`smooth` must be a number >= 0"),
    (dict(base_coeffs=[0.1]), "takes 4 coefficients"),
])
def test_bad_options(config, match):
    kw = dict(domain=(0, 0, 639, 479))
    kw.update(config)
    with pytest.raises(InputError, match=match):
        make_model("spline", centre=(320, 240), scale=400, **kw)


from lenscal.methods.residual import GATE_SAFETY  # noqa: E402


def test_recovers_a_residual_field_the_polynomial_cannot_fit():
    truth = bumped_lens()
    sim = simulate("hard", 0.1, rng=0, n_train=10, n_test=0, distortion=truth, board=BOARD)
    poly = lenscal.calibrate(sim.train, residual="none")
    spl = lenscal.calibrate(sim.train)  # the default tries the field and keeps it
    assert poly.distortion.name == "polynomial"
    assert spl.distortion.name == "spline" and spl.diagnostics["model_selection"]["family"] == "spline"
    row = [r for r in spl.diagnostics["model_selection"]["candidates"] if r["family"] == "spline"][0]
    assert row["chosen"] and row["one_to_one"] and row["heldout_rms_px"] < row["base_heldout_rms_px"]
    # the cheap training gain that gates the trial, against the held-out gain: within the gate's
    # safety factor (here 2.6 % vs 3.5 %: the held-out gain can exceed it, by 1.33x at most measured)
    held_gain = 1 - row["heldout_rms_px"] / row["base_heldout_rms_px"]
    assert held_gain > 0.02 and row["training_gain"] > held_gain / GATE_SAFETY
    e_poly = field_errors(poly, sim.truth_dict(), train=sim.train)
    e_spl = field_errors(spl, sim.truth_dict(), train=sim.train)
    assert e_spl["train_region"]["rms_px"] < 0.5 * e_poly["train_region"]["rms_px"]  # 0.030 vs 0.090 px
    assert e_spl["image"]["rms_px"] < e_poly["image"]["rms_px"]


def test_not_chosen_on_the_paper_lens_and_round_trips():
    sim = simulate("hard", 0.5, rng=1, n_train=10, n_test=0, board=BOARD)
    c = lenscal.calibrate(sim.train)
    sel = c.diagnostics["model_selection"]
    assert sel["family"] == "polynomial" and c.distortion.name == "polynomial"
    row = [r for r in sel["candidates"] if r["family"] == "spline"][0]
    assert not row["chosen"] and not row["kept_by_auto"] and not row["fitted"]
    # fitted to the ideal corners with the poses fixed it gains almost nothing: not scored further
    assert row["training_gain"] < 0.005 and row["heldout_rms_px"] is None and "not tried further" in row["note"]
    forced_scores = lenscal.calibrate(sim.train, residual="auto")  # the same gate with residual="auto"
    assert forced_scores.distortion.name == "polynomial"
    assert sum(r["chosen"] for r in sel["candidates"]) == 1
    # forced: the field is kept whatever the held-out error; the file round trips exactly
    f = lenscal.calibrate(sim.train, residual="spline", residual_cells=(6, 4))
    assert f.distortion.name == "spline" and f.distortion.config["cells"] == [6, 4]
    d = json.loads(json.dumps(f.to_dict()))
    g = lenscal.Calibration.from_dict(d)
    q = np.random.default_rng(0).uniform([0, 0], [639, 479], (100, 2))
    np.testing.assert_array_equal(g.undistort(q), f.undistort(q))
    np.testing.assert_allclose(g.distort(g.undistort(q)), q, atol=1e-8)
    assert model_from_dict(f.distortion.to_dict()) == f.distortion


def test_noise_free_data_keep_no_field():
    sim = simulate("hard", 0.0, rng=2, n_train=6, n_test=0, board=BOARD)
    c = lenscal.calibrate(sim.train)
    assert c.distortion.name == "polynomial"  # held-out errors are round-off for both


def test_residual_option_is_checked():
    sim = simulate("soft", 0.1, rng=0, n_train=3, n_test=0, board=BOARD)
    with pytest.raises(InputError, match="option `residual` must be None, 'none', 'spline' or 'auto'"):
        lenscal.calibrate(sim.train, residual="bspline")
    with pytest.raises(InputError, match="option `residual` needs refine='full'"):
        lenscal.calibrate(sim.train, residual="spline", refine="none")


def test_field_continues_linearly_beyond_the_image():
    t = np.array([-3.0, -1.0, 0.0, 6.0, 7.5])
    k, w, dw = bspline_weights(t, 6)
    _, w0, dw0 = bspline_weights(np.array([0.0, 6.0]), 6)
    np.testing.assert_allclose(w[:, 0], w0[:, 0] - 3 * dw0[:, 0], atol=1e-12)
    np.testing.assert_allclose(w[:, 4], w0[:, 1] + 1.5 * dw0[:, 1], atol=1e-12)
    np.testing.assert_allclose(dw[:, [0, 1, 2]], np.repeat(dw0[:, :1], 3, axis=1), atol=1e-12)


def test_cli_residual_flag(tmp_path, capsys):
    from lenscal.cli import main
    sim = simulate("soft", 0.2, rng=4, n_train=6, n_test=0, board=BOARD)
    lenscal.save_observations(sim.train, tmp_path / "obs.json")
    out = tmp_path / "model.json"
    assert main(["calibrate", "--observations", str(tmp_path / "obs.json"), "--output", str(out),
                 "--residual", "spline", "--set", "residual_cells=[4,3]"]) == 0
    err = capsys.readouterr().err
    assert "spline 4x3 on polynomial" in err and "spline model, 84 coefficients" in err
    c = lenscal.load_model(out)
    assert c.distortion.name == "spline" and c.options["residual"] == "spline"
