"""The inputs lenscal refuses or sets aside, with the exit code and the message a user sees.

    python benchmarks/refused_inputs.py [--photos ../shared/data/opencv-stereo-left]

Each case is built in a temporary folder from ``simulate("hard", 0.1, rng=0)`` (the first 8
training views) and run through the command line (``lenscal calibrate --observations F --output
M``, or the command named); printed as a markdown table: case, exit code, the last line of
stderr (the warning for a view set aside), and whether an output was written (it never is on a refusal). ``--photos``: also the
wrong ``--board`` on real photos of a 9x6 board (skipped when the folder is absent).
"""
import argparse
import contextlib
import io
import json
import tempfile
from pathlib import Path


from lenscal.cli import main
from lenscal.evaluation.synthetic import simulate
from lenscal.observations import save_observations

ROOT = Path(__file__).resolve().parents[1]


def _run(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = int(e.code or 0)
    lines = [x for x in err.getvalue().splitlines() if x.strip()]
    if rc == 0:  # a view set aside: its warning
        lines = [x for x in lines if "set aside" in x or "warning" in x.lower()] or lines
        return rc, (lines[0] if lines else "")
    return rc, (lines[-1] if lines else "")


def _file_cases(d: dict):
    """(case, function of the observations dict returning the edited dict, extra argv)."""
    def scale(x):
        for v in x["views"]:
            v["corners"] = [None if p is None else [p[0] * 1e12, p[1] * 1e12] for p in v["corners"]]
        return x

    def small(x):
        x["image_size"] = [64, 48]
        return x

    def nan(x):
        x["views"][2]["corners"][7] = [float("nan"), 3.0]
        return x

    def two(x):
        x["views"] = x["views"][:2]
        return x

    def same(x):
        x["views"] = [dict(x["views"][0], name=f"view{k:02d}") for k in range(13)]
        return x

    def point(x):
        x["views"][6]["corners"] = [[300.0 + 1e-3 * k % 7, 300.0] for k in range(len(x["views"][6]["corners"]))]
        return x

    def line(x):
        x["views"][5]["corners"] = [None if p is None else [p[0], 200.0 + 0.25 * p[0]] for p in x["views"][5]["corners"]]
        return x

    cases = [("corners x1e12", scale, []), ("image_size 64x48, corners to 640 px", small, []),
             ("NaN in a corner", nan, []), ("2 views (hmldc)", two, [])]
    cases += [(f"2 views ({m})", two, ["--method", m]) for m in ("mldc", "fccm", "nmldc")]
    cases += [("13 identical views", same, []), ("one view's corners at one point (set aside, exit 0)", point, []),
              ("one collinear view (set aside, exit 0)", line, []), ("--max-iter 0", lambda x: x, ["--max-iter", "0"])]
    return cases


def main_():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=Path, default=ROOT.parent / "shared" / "data" / "opencv-stereo-left")
    a = ap.parse_args()
    sim = simulate("hard", 0.1, rng=0)
    print("| input | exit | what the user sees (last line of stderr) | output written |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        good = tmp / "obs.json"
        save_observations(sim.train.subset(range(8)), good)
        d = json.loads(good.read_text())
        for case, edit, extra in _file_cases(d):
            f, out = tmp / "case.json", tmp / "model.json"
            out.unlink(missing_ok=True)
            f.write_text(json.dumps(edit(json.loads(json.dumps(d)))))
            rc, msg = _run(["calibrate", "--observations", str(f), "--output", str(out)] + extra)
            print(f"| {case} | {rc} | `{msg.replace(str(tmp) + '/', '')}` | {'yes' if out.exists() else 'no'} |")
        (tmp / "existdir").mkdir()
        rc, msg = _run(["calibrate", "--observations", str(good), "--output", str(tmp / "existdir")])
        print(f"| --output naming a folder | {rc} | `{msg.replace(str(tmp) + '/', '')}` | no |")
        if a.photos.is_dir():
            out = tmp / "wrong"
            rc, msg = _run(["calibrate", str(a.photos), "--board", "8x6", "--spacing", "30", "--output-dir", str(out)])
            print(f"| --board 8x6 on photos of a 9x6 board | {rc} | `{msg}` | {'yes' if out.exists() else 'no'} |")


if __name__ == "__main__":
    main_()
