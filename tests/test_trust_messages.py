"""Issue "Trust": messages name the user's paths and options, never lenscal's internal names
(the temporary file of an atomic write, a method's option spelling)."""
import os

import pytest

from lenscal._io import write_atomic
from lenscal.cli import main
from lenscal.errors import InputError


@pytest.fixture(scope="module")
def simdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--level", "hard", "--sigma", "0.1", "--seed", "0", "--output", str(d)]) == 0
    return d


def _err(capsys, argv, code=2):
    capsys.readouterr()
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("lenscal: error:"), err
    assert ".tmp" not in err[-1] and "Traceback" not in err[-1]
    return err[-1]


def _commands(simdir, out):
    train = str(simdir / "train.json")
    return {
        "calibrate": (["calibrate", "--observations", train, "--output", out], "--output"),
        "calibrate --save-observations": (["calibrate", "a.png", "--board", "9x6", "--save-observations", out,
                                           "--output", "m.json"], "--save-observations"),
        "detect": (["detect", "a.png", "--board", "9x6", "--output", out], "--output"),
        "export": (["export", "--model", "m.json", "--format", "opencv", "--output", out], "--output"),
        "undistort-points": (["undistort-points", "--model", "m.json", "--input", "p.csv", "--output", out],
                             "--output"),
        "evaluate": (["evaluate", "--observations", train, "--truth", str(simdir / "truth.json"), "--output", out],
                     "--output"),
        "report": (["report", "--model", "m.json", "--observations", train, "--output", out], "--output"),
        "undistort --save-maps": (["undistort", "a.png", "--model", "m.json", "--output", "und", "--save-maps", out],
                                  "--save-maps"),
    }


@pytest.mark.parametrize("command", ["calibrate", "calibrate --save-observations", "detect", "export",
                                     "undistort-points", "evaluate", "report", "undistort --save-maps"])
def test_output_file_naming_a_folder(simdir, tmp_path, capsys, monkeypatch, command):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "existdir").mkdir()
    argv, opt = _commands(simdir, "existdir")[command]
    assert _err(capsys, argv) == f"lenscal: error: {opt} existdir: is a folder, expected a file to write"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existdir"]  # nothing written, no temporary left
    assert list((tmp_path / "existdir").iterdir()) == []
    argv, opt = _commands(simdir, "nodir/x.out")[command]
    assert _err(capsys, argv) == f"lenscal: error: {opt} nodir/x.out: the folder 'nodir' does not exist"


def test_write_atomic_names_the_file_not_its_temporary(tmp_path, monkeypatch, capsys):
    (tmp_path / "d").mkdir()
    with pytest.raises(InputError, match=r"'.*d' is a folder, expected a file to write$"):
        write_atomic(tmp_path / "d", "x")

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", src)
    monkeypatch.setattr(os, "replace", refuse)
    target = tmp_path / "model.json"
    with pytest.raises(PermissionError) as e:
        write_atomic(target, "x")
    assert e.value.filename == str(target) and e.value.strerror == "Permission denied"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]  # the temporary file is gone
    # on the command line: one line naming the file
    (tmp_path / "p.csv").write_text("u,v\n1,2\n")
    monkeypatch.undo()  # the real os.replace to write the model
    monkeypatch.chdir(tmp_path)
    from lenscal.calibration import save_model
    from lenscal.evaluation.synthetic import simulate
    from lenscal.methods import calibrate
    save_model(calibrate(simulate("hard", 0.1, rng=0).train, method="fccm"), tmp_path / "m.json")
    monkeypatch.setattr(os, "replace", refuse)
    assert main(["undistort-points", "--model", "m.json", "--input", "p.csv", "--output", "out.csv"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lenscal: error: Permission denied: out.csv"]


def test_option_names_as_on_the_command_line(simdir, tmp_path, capsys):
    train, out = str(simdir / "train.json"), str(tmp_path / "m.json")
    base = ["calibrate", "--observations", train, "--output", out]
    assert _err(capsys, base + ["--max-iter", "0"]) == "lenscal: error: --max-iter must be a positive integer, got 0"
    assert _err(capsys, base + ["--radial", "9"]) == "lenscal: error: --radial must be an integer 0..6, got 9"
    assert "--f-scale must be" in _err(capsys, base + ["--f-scale", "-1"])
    # given with --set, the option keeps the name it was given by
    assert "`max_iter`" in _err(capsys, base + ["--set", "max_iter=0"])
    assert not (tmp_path / "m.json").exists()


def test_warnings_name_command_line_options():
    from lenscal.cli.common import FIT_FLAGS, cli_option_names
    w = 'worst: view v1 corner 3, 5.01 px); `outliers="keep"` keeps them'
    assert cli_option_names(w, FIT_FLAGS).endswith("`--outliers keep` keeps them")
    assert cli_option_names("option `max_iter` must be a positive integer", FIT_FLAGS) == \
        "--max-iter must be a positive integer"
    assert cli_option_names('`centre="x"`', FIT_FLAGS) == '`centre="x"`'  # not an option: unchanged
