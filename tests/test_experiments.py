"""lenscal.experiments: tiny sweeps (2 sigma x 1 trial x 2 methods), determinism, failures as data,
outputs, Dask, the CLI. The full sweeps are not run here (benchmarks/bench_accuracy_table.py)."""
import argparse
import csv
import json
import math

import pytest

from lenscal import experiments as X
from lenscal.cli import experiment as XC
from lenscal.experiments import runner as XR
from lenscal.experiments import trials as XT
from lenscal.errors import InputError

FAST = ["hmldc", "fccm"]


def _read_csv(path):
    with open(path, encoding="utf-8") as f:
        lines = [line for line in f if not line.startswith("#")]
    return list(csv.DictReader(lines))


@pytest.fixture(scope="module")
def noise_run():
    return X.noise_experiment(["hard"], [0.0, 0.3], trials=1, methods=FAST, workers=0, progress=False)


# ------------------------------------------------------------------ parsing and seeding
@pytest.mark.parametrize("text, expected", [
    ("0:1:11", [round(0.1 * k, 10) for k in range(11)]),
    ("0,0.5,0.1", [0.0, 0.1, 0.5]),
    ("0.3", [0.3]),
    ("0.2:0.2:1", [0.2]),
])
def test_parse_sigmas(text, expected):
    assert X.parse_sigmas(text) == pytest.approx(expected)


@pytest.mark.parametrize("text", ["", "a,b", "1:0", "0:1:0", "-0.1,0.2", "0:1:2:3", "nan"])
def test_parse_sigmas_bad(text):
    with pytest.raises(InputError, match="--sigmas"):
        X.parse_sigmas(text)


def test_trial_seed_deterministic_and_distinct():
    a = X.trial_seed(0, "noise", "hard", 3, 0.1)
    assert a == X.trial_seed(0, "noise", "hard", 3, 0.1)
    others = {X.trial_seed(1, "noise", "hard", 3, 0.1), X.trial_seed(0, "noise", "soft", 3, 0.1),
              X.trial_seed(0, "noise", "hard", 4, 0.1), X.trial_seed(0, "noise", "hard", 3, 0.2),
              X.trial_seed(0, "points", "hard", 3, 0.1), X.trial_seed(0, "noise", "hard", 3)}
    assert a not in others and len(others) == 6
    assert 0 <= a < 2 ** 32


def test_resolve_methods():
    assert X.resolve_methods("hmldc,fccm") == [("hmldc", {"radial": 2}), ("fccm", {})]  # the paper's model
    assert X.resolve_methods(["fccm"], {"fccm": {"variant": "k3"}}) == [("fccm", {"variant": "k3"})]
    with pytest.raises(InputError, match="unknown method 'zhang'"):
        X.resolve_methods("hmldc,zhang")
    with pytest.raises(InputError, match="unknown option.*bogus"):
        X.resolve_methods("fccm", {"fccm": {"bogus": 1}})
    with pytest.raises(InputError, match="not in --methods"):
        X.resolve_methods("fccm", {"hmldc": {"refine": "full"}})
    with pytest.raises(InputError, match="twice"):
        X.resolve_methods("fccm,fccm")
    assert XT.parse_method_options(["hmldc:refine=full", "fccm:max_iter=50"]) == {"hmldc": {"refine": "full"},
                                                                         "fccm": {"max_iter": 50}}
    with pytest.raises(InputError, match="METHOD:KEY=VALUE"):
        XT.parse_method_options(["refine=full"])


# ------------------------------------------------------------------ the noise sweep
def test_noise_rows_and_metrics(noise_run):
    rows = noise_run.rows
    assert len(rows) == 2 * 1 * 2  # sigma x trial x method
    assert {(r["sigma"], r["method"]) for r in rows} == {(s, m) for s in (0.0, 0.3) for m in FAST}
    for r in rows:
        assert r["status"] == "ok", r
        assert r["n_train_views"] == 15 and r["n_test_views"] == 5 and r["points_per_view"] == 1120
        for k in ("nce_paper_train", "nce_paper_test", "nce_aligned_train", "nce_aligned_test", "nce_pnp_train",
                  "nce_pnp_test", "ed_train_px", "ed_test_px", "field_rms_px", "seconds", "centre_u", "k1"):
            assert isinstance(r[k], float) and math.isfinite(r[k]), (k, r)
    by = {(r["sigma"], r["method"]): r for r in rows}
    # noise-free: hmldc recovers the truth (NCE ~ 0 in every mode)
    h0 = by[(0.0, "hmldc")]
    assert h0["nce_aligned_test"] < 1e-6 and h0["field_rms_px"] < 1e-6 and h0["centre_err_px"] < 1e-3
    # noisy training views: the training NCE holds the noise (~ sqrt(6) * 1.5 sigma), the
    # noise-free test views much less
    h3 = by[(0.3, "hmldc")]
    assert 0.5 < h3["nce_aligned_train"] < 2.0
    assert h3["nce_aligned_test"] < 0.2 * h3["nce_aligned_train"]
    # fccm's OpenCV model: parameters not comparable coefficient by coefficient
    assert by[(0.3, "fccm")]["model"] == "opencv" and by[(0.3, "fccm")]["k1_err"] is None


def test_same_seed_same_numbers_any_scheduling(noise_run):
    """Two processes, tasks completing in any order: the same numbers as in-process (to 1e-4: the
    workers run single-threaded BLAS, this process may not, and summation order differs)."""
    again = X.noise_experiment(["hard"], [0.3, 0.0], trials=1, methods=FAST, workers=2, progress=False)
    key = lambda r: (r["sigma"], r["method"])  # noqa: E731
    a = sorted(noise_run.rows, key=key)
    b = sorted(again.rows, key=key)
    for ra, rb in zip(a, b):
        assert ra["seed"] == rb["seed"]
        for k in ("nce_aligned_test", "nce_paper_train", "field_rms_px", "k1", "centre_u"):
            assert ra[k] == pytest.approx(rb[k], rel=1e-4, abs=1e-8), (k, ra["method"], ra["sigma"], ra[k], rb[k])


def test_paired_sigma_uses_one_seed_per_trial():
    tasks_seeds = {X.trial_seed(0, "noise", "soft", 0, s) for s in (0.0, 0.1)}
    assert len(tasks_seeds) == 2
    r = X.noise_experiment(["soft"], [0.0, 0.1], trials=1, methods=["fccm"], workers=0, progress=False,
                           paired_sigma=True)
    assert len({row["seed"] for row in r.rows}) == 1


def test_failure_is_recorded_and_sweep_goes_on(monkeypatch):
    from lenscal import methods
    from lenscal.errors import EstimationError

    def broken(obs, **kw):
        raise EstimationError("degenerate on purpose")

    monkeypatch.setitem(methods.METHODS, "broken", broken)
    r = X.noise_experiment(["soft"], [0.1], trials=2, methods=["broken", "fccm"], workers=0, progress=False)
    bad = [row for row in r.rows if row["method"] == "broken"]
    good = [row for row in r.rows if row["method"] == "fccm"]
    assert len(bad) == 2 and all(row["status"] == "failed" and row["error_type"] == "EstimationError"
                                 and "degenerate" in row["error"] for row in bad)
    assert len(good) == 2 and all(row["status"] == "ok" for row in good)
    assert r.meta["n_failed_rows"] == 2 and r.meta["failures"] == {"broken: failed EstimationError": 2}
    s = {row["method"]: row for row in r.summary}
    assert s["broken"]["n_failed"] == 2 and s["broken"]["nce_paper_test_mean"] is None
    assert s["fccm"]["n_ok"] == 2


def test_timeout_is_recorded(monkeypatch):
    import time
    from lenscal import methods

    def slow(obs, **kw):
        time.sleep(5)

    monkeypatch.setitem(methods.METHODS, "slow", slow)
    r = X.noise_experiment(["soft"], [0.0], trials=1, methods=["slow"], workers=0, progress=False, timeout=0.3)
    assert r.rows[0]["status"] == "timeout" and r.rows[0]["seconds"] < 3


def test_write_sweep_outputs(noise_run, tmp_path):
    files = X.write_sweep(noise_run, tmp_path / "out")
    names = {f.name for f in files}
    assert {"noise_trials.csv", "noise_summary.csv", "noise_summary.md", "noise.meta.json"} <= names
    pytest.importorskip("matplotlib")
    assert {"noise_nce_paper.png", "noise_nce_aligned.png", "noise_nce_pnp.png", "noise_field.png",
            "noise_nce_paper_log.png"} <= names
    png = (tmp_path / "out" / "noise_nce_paper.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and b"numpy" in png  # metadata in a text chunk
    text = (tmp_path / "out" / "noise_trials.csv").read_text()
    assert text.startswith("# lenscal experiment noise")
    meta_line = [line for line in text.splitlines() if line.startswith("# meta: ")][0]
    meta = json.loads(meta_line[len("# meta: "):])
    assert meta["seed"] == 0 and {"lenscal", "numpy", "opencv"} <= set(meta["versions"]) and meta["wall_seconds"] > 0
    rows = _read_csv(tmp_path / "out" / "noise_trials.csv")
    assert len(rows) == 4 and rows[0]["method"] in FAST and float(rows[0]["nce_paper_test"]) >= 0
    summ = _read_csv(tmp_path / "out" / "noise_summary.csv")
    assert len(summ) == 4 and "nce_aligned_test_mean" in summ[0]
    side = json.loads((tmp_path / "out" / "noise.meta.json").read_text())
    assert side["format"] == X.FORMAT_META and side["options"]["sigmas"] == [0.0, 0.3]
    assert "noise_trials.csv" in side["files"]
    md = (tmp_path / "out" / "noise_summary.md").read_text()
    assert "| hard | 0.3 |" in md and "## test NCE (paper)" in md


def test_load_sweep_round_trip(noise_run, tmp_path):
    X.write_sweep(noise_run, tmp_path)
    back = X.load_sweep(tmp_path, "noise")
    assert len(back.rows) == len(noise_run.rows) and back.meta["seed"] == 0
    key = lambda r: (r["sigma"], r["method"])  # noqa: E731
    for a, b in zip(sorted(noise_run.rows, key=key), sorted(back.rows, key=key)):
        assert a["nce_paper_test"] == b["nce_paper_test"] and a["seed"] == b["seed"] and a["status"] == b["status"]
    assert [s["nce_paper_test_mean"] for s in back.summary] == [s["nce_paper_test_mean"] for s in noise_run.summary]
    with pytest.raises(InputError, match="holds no points_trials.csv"):
        X.load_sweep(tmp_path, "points")


def test_checkpoint_and_resume(tmp_path, monkeypatch):
    ck = tmp_path / "noise.partial.jsonl"
    a = X.noise_experiment(["soft"], [0.0, 0.1], trials=1, methods=["fccm"], workers=0, progress=False,
                           checkpoint=ck)
    lines = ck.read_text().splitlines()
    assert len(lines) == 3  # header + 2 tasks
    # drop the last task, resume: only it is recomputed
    ck.write_text("\n".join(lines[:2]) + "\n")
    calls = []
    real = XR.run_task
    monkeypatch.setattr(XR, "run_task", lambda t: calls.append(t) or real(t))
    b = X.noise_experiment(["soft"], [0.0, 0.1], trials=1, methods=["fccm"], workers=0, progress=False,
                           checkpoint=ck, resume=True)
    assert len(calls) == 1 and b.meta["tasks_reused_from_checkpoint"] == 1
    assert [r["nce_paper_test"] for r in a.rows] == pytest.approx([r["nce_paper_test"] for r in b.rows])
    with pytest.raises(InputError, match="other options"):
        X.noise_experiment(["soft"], [0.0, 0.2], trials=1, methods=["fccm"], workers=0, progress=False,
                           checkpoint=ck, resume=True)


# ------------------------------------------------------------------ points
def test_subsample_grid_truth_consistent():
    from lenscal.evaluation import as_truth, nce
    from lenscal.methods import hmldc
    from lenscal.evaluation.synthetic import simulate
    sim = simulate("soft", 0.0, rng=5, n_train=4, n_test=1)
    t = as_truth(sim)
    sub, st = XT._subsample_grid(sim.train, t, 9)
    assert (sub.board.rows, sub.board.cols) == (4, 5) and sub.board.spacing == pytest.approx(67.5)
    calib = hmldc(sub)
    # noise-free: the sub-board truth (moved origin) agrees with the data to numerical precision
    assert nce(calib, sub, truth=st, mode="aligned")["mean"] < 1e-5


def test_points_grid_and_views():
    r = X.points_experiment(["soft"], steps=[9, 1], trials=1, methods=FAST, workers=0, progress=False)
    assert sorted({row["points_per_view"] for row in r.rows}) == [20, 1120]
    assert all(row["status"] == "ok" for row in r.rows), [row for row in r.rows if row["status"] != "ok"]
    assert {row["n_train_points"] for row in r.rows} == {15 * 20, 15 * 1120}
    assert len({row["seed"] for row in r.rows}) == 1  # nested subsets of one simulation
    v = X.points_experiment(["hard"], vary="views", views=[3, 5], trials=1, methods=["fccm"], workers=0,
                            progress=False)
    assert sorted(row["n_train_views"] for row in v.rows) == [3, 5]
    assert all(row["n_test_views"] == 5 and row["status"] == "ok" for row in v.rows)
    with pytest.raises(InputError, match="--views"):
        X.points_experiment(["hard"], vary="views", views=[20], trials=1, methods=["fccm"], workers=0)


# ------------------------------------------------------------------ table 1
def _write_dataset(folder, name, sim_obs):
    from lenscal.observations import save_observations
    d = folder / name
    d.mkdir(parents=True)
    save_observations(sim_obs, d / "corners.opencv.json")
    return d


def test_table1_on_simulated_folders(tmp_path):
    from lenscal.evaluation.synthetic import simulate
    from lenscal.board import Board
    board = Board(rows=6, cols=9, spacing=30.0, unit="mm")
    sim = simulate("soft", 0.2, rng=2, n_train=8, n_test=0, board=board)
    _write_dataset(tmp_path / "data", "cam_a", sim.train)
    (tmp_path / "data" / "no_corners_here").mkdir()
    r = X.table1_experiment(tmp_path / "data", ["hmldc", "fccm"], workers=0, progress=False, kfold=2)
    assert [row["method"] for row in r.rows] == ["hmldc", "fccm"]
    for row in r.rows:
        assert row["status"] == "ok", row
        assert row["n_views"] == 8 and row["n_test"] == 2 and row["n_train"] == 6
        for k in ("centre_u", "centre_v", "k1", "k2", "p1", "p2", "nce_train", "nce_test", "ed_test_px",
                  "kfold_nce_test"):
            assert isinstance(row[k], float), (k, row)
    assert r.rows[0]["test_views"] == r.rows[1]["test_views"]  # same fixed split for every method
    files = X.write_table1(r, tmp_path / "out")
    md = (tmp_path / "out" / "table1.md").read_text()
    assert "## cam_a" in md and "| testing NCE |" in md and "| k1 |" in md
    assert "no_corners_here" in md and r.meta["options"]["skipped"] == ["no_corners_here"]
    rows = _read_csv(tmp_path / "out" / "table1.csv")
    assert len(rows) == 2 and {f.name for f in files} == {"table1.csv", "table1.md", "table1.meta.json"}


def test_table1_bad_data(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        X.table1_experiment(tmp_path / "missing", ["fccm"], workers=0, progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no corners"):
        X.table1_experiment(tmp_path / "empty", ["fccm"], workers=0, progress=False)
    d = tmp_path / "broken" / "cam"
    d.mkdir(parents=True)
    (d / "corners.opencv.json").write_text("{not json")
    r = X.table1_experiment(tmp_path / "broken", ["fccm"], workers=0, progress=False)
    assert r.rows[0]["status"] == "failed" and "data:" in r.rows[0]["error"]


def test_table1_real_data_smoke(shared_data):
    path = shared_data / "yakir12-monitor-board" / "corners.opencv.json"
    if not path.exists():
        pytest.skip("yakir12-monitor-board not present")
    r = X.table1_experiment(shared_data / "yakir12-monitor-board", ["fccm"], workers=0, progress=False, kfold=0)
    assert r.rows[0]["status"] == "ok" and r.rows[0]["nce_test"] > 0


# ------------------------------------------------------------------ Dask
def test_dask_scheduler_same_results(noise_run):
    pytest.importorskip("distributed")
    from distributed import LocalCluster
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster:
        r = X.noise_experiment(["hard"], [0.0, 0.3], trials=1, methods=FAST, scheduler=cluster.scheduler_address,
                               progress=False)
    key = lambda r: (r["sigma"], r["method"])  # noqa: E731
    for ra, rb in zip(sorted(noise_run.rows, key=key), sorted(r.rows, key=key)):
        assert ra["seed"] == rb["seed"] and rb["status"] == "ok"
        assert ra["nce_aligned_test"] == pytest.approx(rb["nce_aligned_test"], rel=1e-4, abs=1e-8)
    assert r.meta["scheduler"] == cluster.scheduler_address


def test_dask_bad_address():
    pytest.importorskip("distributed")
    with pytest.raises(InputError, match="Dask scheduler"):
        list(XR._execute_dask([{}], "tcp://127.0.0.1:9", connect_timeout="2s"))


# ------------------------------------------------------------------ CLI
def _parser():
    ap = argparse.ArgumentParser(prog="lenscal")
    sub = ap.add_subparsers(dest="command")
    XC.register_cli(sub)
    return ap


def test_register_cli_parses():
    args = _parser().parse_args(["experiment", "noise", "--output", "o", "--sigmas", "0,0.1", "--trials", "2",
                                 "--methods", "fccm", "--workers", "0", "--set", "fccm:variant=k3"])
    assert args.run is XC._cmd_noise and args.trials == 2 and args.level == "both" and args.set == ["fccm:variant=k3"]
    args = _parser().parse_args(["experiment", "table1", "--data", "d", "--output", "o"])
    assert args.run is XC._cmd_table1 and args.kfold == 4 and args.test_fraction == 0.25


@pytest.fixture
def cli_main():
    from lenscal import cli
    return cli.main


def test_cli_noise_and_points(cli_main, tmp_path, capsys):
    out = tmp_path / "o"
    rc = cli_main(["experiment", "noise", "--level", "soft", "--sigmas", "0,0.2", "--trials", "1",
                   "--methods", "hmldc,fccm", "--workers", "0", "--output", str(out), "--seed", "3"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "noise: 4 rows" in err and (out / "noise_trials.csv").exists()
    assert not (out / "noise.partial.jsonl").exists()
    meta = json.loads((out / "noise.meta.json").read_text())
    assert meta["seed"] == 3 and meta["command"].startswith("lenscal experiment noise")
    assert "--seed 3" in meta["command"]
    rc = cli_main(["experiment", "points", "--level", "hard", "--steps", "6", "--trials", "1", "--methods", "fccm",
                   "--workers", "0", "--output", str(out), "--no-progress"])
    assert rc == 0 and (out / "points_summary.csv").exists()


@pytest.mark.parametrize("argv, msg", [
    (["experiment", "noise", "--sigmas", "x", "--output", "{o}"], "--sigmas"),
    (["experiment", "noise", "--methods", "nope", "--output", "{o}"], "unknown method"),
    (["experiment", "noise", "--trials", "0", "--output", "{o}"], "--trials"),
    (["experiment", "noise", "--set", "bad", "--output", "{o}"], "METHOD:KEY=VALUE"),
    (["experiment", "table1", "--data", "{o}/missing", "--output", "{o}"], "not a folder"),
    (["experiment", "points", "--vary", "views", "--views", "2", "--output", "{o}"], "--views"),
    (["experiment"], "give an experiment"),
])
def test_cli_bad_input_exit_2(cli_main, tmp_path, capsys, argv, msg):
    argv = [a.replace("{o}", str(tmp_path)) for a in argv]
    rc = cli_main(argv + ["--workers", "0"] if len(argv) > 1 else argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert msg in err and len(err.strip().splitlines()) == 1


def test_cli_output_is_a_file(cli_main, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    rc = cli_main(["experiment", "noise", "--output", str(f), "--trials", "1", "--sigmas", "0", "--methods", "fccm"])
    assert rc == 2 and "is not a folder" in capsys.readouterr().err


def test_cli_all_failed_exit_1(cli_main, tmp_path, capsys, monkeypatch):
    from lenscal import methods
    from lenscal.errors import EstimationError

    def broken(obs, **kw):
        raise EstimationError("no")

    monkeypatch.setitem(methods.METHODS, "broken", broken)
    rc = cli_main(["experiment", "noise", "--output", str(tmp_path), "--trials", "1", "--sigmas", "0", "--level",
                   "soft", "--methods", "broken", "--workers", "0", "--no-progress"])
    assert rc == 1 and "failures" in capsys.readouterr().err
    rows = _read_csv(tmp_path / "noise_trials.csv")
    assert rows[0]["status"] == "failed" and rows[0]["error_type"] == "EstimationError"


def test_progress_counter(capsys):
    from lenscal._runtime import progress
    p = progress(3, "demo", unit="trial")
    for _ in range(3):
        p.update(1)
    p.close()
    err = capsys.readouterr().err
    assert "demo" in err and "3/3" in err and "trial" in err
