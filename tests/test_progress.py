"""Progress of the long stages (issue 11.6): library code marks them with lenscal._runtime.stage,
they draw on stderr only when the caller (the CLI) asks with show_progress, only the outermost
one, and not before their delay."""
from lenscal._runtime import show_progress, stage, staged, step


@staged("outer job", unit="fit")
def _job(inner=False):
    for k in range(3):
        step(f"item {k}")
        if inner:
            with stage("inner job", total=2, delay=0) as bar:
                bar.update(2)


def test_silent_unless_the_caller_asks(capsys):
    with stage("lonely", total=2, delay=0) as bar:
        bar.update(2)
    _job()
    assert capsys.readouterr().err == ""
    with show_progress(False):
        with stage("off", total=1, delay=0) as bar:
            bar.update(1)
    assert capsys.readouterr().err == ""


def test_shown_under_show_progress_outermost_only(capsys):
    with show_progress(True):
        with stage("cross-validation", total=2, unit="fold", delay=0) as bar:
            for _ in range(2):
                _job(inner=True)  # nested stages stay silent
                bar.update(1)
        step("outside any stage")  # nothing to advance: no error
    err = capsys.readouterr().err
    assert "cross-validation" in err and "2/2" in err
    assert "outer job" not in err and "inner job" not in err


def test_quick_stages_print_nothing(capsys):
    with show_progress(True):
        with stage("quick", total=3) as bar:  # default delay: 1 s
            bar.update(3)
    assert capsys.readouterr().err == ""
