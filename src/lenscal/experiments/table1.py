"""The paper's Table 1 on real data: every method's parameters and its training / testing error on
every data set with corner files."""
from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from .._io import write_atomic
from ..errors import InputError
from .runner import _meta, _run
from .sweeps import _csv_text, _md_header, _num
from .trials import DEFAULT_METHODS, DEFAULT_TIMEOUT, TABLE1_COLUMNS, _check_count, resolve_methods

__all__ = ["Table1Result", "find_datasets", "table1_experiment", "table1_markdown", "write_table1"]


@dataclass
class Table1Result:
    rows: list
    meta: dict


def find_datasets(data_dir, pattern="corners.*.json") -> list[tuple[str, Path]]:
    """(name, corners file) for every ``pattern`` file in ``data_dir`` or its sub-folders; a
    folder with several (e.g. corners.opencv.json and corners.bouguet.json) gives one data set
    each, named ``folder[detector]``."""
    root = Path(data_dir)
    if not root.is_dir():
        raise InputError(f"--data '{root}' is not a folder")
    files = sorted(root.glob(pattern)) + sorted(root.glob(f"*/{pattern}"))
    by_folder = {}
    for f in files:
        by_folder.setdefault(f.parent, []).append(f)
    out = []
    for folder, fs in sorted(by_folder.items()):
        for f in fs:
            name = folder.name
            if len(fs) > 1:
                det = f.name[len("corners."):-len(".json")] if f.name.startswith("corners.") else f.stem
                name = f"{folder.name}[{det}]"
            out.append((name, f))
    if not out:
        raise InputError(f"--data '{root}' holds no {pattern} file (nor do its sub-folders)")
    return out


def table1_experiment(data_dir, methods=DEFAULT_METHODS, *, seed=0, test_fraction=0.25, kfold=4, options=None,
                      workers=None, scheduler=None, timeout=DEFAULT_TIMEOUT, pattern="corners.*.json",
                      progress=True, checkpoint=None, resume=False, command=None) -> Table1Result:
    """Table 1 on real data: per data set and method, the parameters and the training/testing
    NCE (mode "pnp", the real-data NCE) and e_d on a fixed split (``test_fraction`` of the views,
    at least one, chosen by ``seed``), plus ``kfold``-fold cross-validation means (0 = off)."""
    datasets = find_datasets(data_dir, pattern)
    if not (isinstance(test_fraction, (int, float)) and 0 < test_fraction < 1):
        raise InputError(f"--test-fraction must be between 0 and 1, got {test_fraction!r}")
    kfold = _check_count(kfold, "--kfold", minimum=0)
    if kfold == 1:
        raise InputError("--kfold must be 0 (off) or >= 2")
    meths = resolve_methods(methods, options)
    used = {f.parent.resolve() for _, f in datasets}
    skipped = sorted(d.name for d in Path(data_dir).iterdir() if d.is_dir() and d.resolve() not in used
                     and not d.name.startswith((".", "_")))
    opts = {"data": str(data_dir), "pattern": pattern, "datasets": [n for n, _ in datasets], "skipped": skipped,
            "methods": [m for m, _ in meths], "method_options": {m: o for m, o in meths if o}, "seed": int(seed),
            "test_fraction": float(test_fraction), "kfold": kfold, "timeout": timeout}
    tasks = [{"kind": "table1", "dataset": n, "corners_file": str(f), "method": m, "options": o, "seed": int(seed),
              "test_fraction": float(test_fraction), "kfold": kfold, "timeout": timeout}
             for n, f in datasets for m, o in meths]
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    rows, wall, reused, workers = _run(tasks, label="table1", workers=workers, scheduler=scheduler, progress=progress,
                                       checkpoint=checkpoint, resume=resume, options=opts)
    notes = {"split": f"{1 - test_fraction:g}:{test_fraction:g} of the views (at least one test view), chosen by "
                      "numpy default_rng(seed).permutation", "nce": "eq. 18 mode pnp (estimated K, poses by PnP)",
             "e_d": "eq. 17, px", "parameters": "as each method reports them: polynomial (paper, undistort "
             "direction) coefficients for mldc/hmldc/nmldc, OpenCV (distort direction, opposite sign "
             "convention) for fccm; dimensionless on scale_px (the focal length)"}
    meta = _meta("table1", opts, wall=wall, started=started, workers=workers, scheduler=scheduler, rows=rows,
                 reused=reused, command=command, notes=notes)
    return Table1Result(rows, meta)


def table1_markdown(result: Table1Result) -> str:
    rows = result.rows
    lines = _md_header(result.meta)
    lines.append("# Table 1 (real data): parameters and training / testing error")
    lines.append("")
    lines.append("NCE: eq. 18 (Weng, z^2) with the estimated K and PnP poses; e_d: eq. 17 (px). Fixed seeded split "
                 f"{1 - result.meta['options']['test_fraction']:g}:{result.meta['options']['test_fraction']:g}"
                 f"; k-fold means over {result.meta['options']['kfold']} folds. Coefficients as each method "
                 "reports them (dimensionless on `scale`, the focal length; fccm = OpenCV's distort-direction "
                 "model, opposite sign convention to the paper's undistort-direction polynomial).")
    lines.append("")
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    quantities = [("centre_u", "c_x (px)"), ("centre_v", "c_y (px)"), ("k1", "k1"), ("k2", "k2"), ("p1", "p1"),
                  ("p2", "p2"), ("scale_px", "scale (px)"), ("nce_train", "training NCE"),
                  ("nce_test", "testing NCE"), ("ed_train_px", "training e_d (px)"), ("ed_test_px", "testing e_d (px)"),
                  ("kfold_nce_train", "k-fold training NCE"), ("kfold_nce_test", "k-fold testing NCE"),
                  ("kfold_ed_train_px", "k-fold training e_d (px)"), ("kfold_ed_test_px", "k-fold testing e_d (px)"),
                  ("seconds", "seconds")]
    for ds in datasets:
        rs = [r for r in rows if r["dataset"] == ds]
        methods = [r["method"] for r in rs]
        r0 = rs[0]
        lines.append(f"## {ds}")
        lines.append("")
        if r0.get("n_views") is not None:
            lines.append(f"{r0['n_views']} views: {r0.get('n_train')} train, {r0.get('n_test')} test "
                         f"({r0.get('test_views')})")
            lines.append("")
        lines.append("| | " + " | ".join(methods) + " |")
        lines.append("|---|" + "|".join(["---"] * len(methods)) + "|")
        for key, label in quantities:
            lines.append(f"| {label} | " + " | ".join(_num(r.get(key)) for r in rs) + " |")
        notes = [f"- {r['method']}: {r.get('status')} — {r.get('error_type')}: {r.get('error')}" for r in rs
                 if r.get("status") != "ok"]
        notes += [f"- {r['method']} k-fold: {r['kfold_error']}" for r in rs if r.get("kfold_error")]
        if notes:
            lines.append("")
            lines.extend(notes)
        lines.append("")
    skipped = result.meta["options"].get("skipped")
    if skipped:
        lines.append(f"Folders without a {result.meta['options'].get('pattern')} file (skipped): {', '.join(skipped)}")
        lines.append("")
    # overview
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for key, label in (("nce_test", "testing NCE (fixed split)"), ("nce_train", "training NCE (fixed split)"),
                       ("kfold_nce_test", "testing NCE (k-fold mean)")):
        lines.append(f"## Overview: {label}")
        lines.append("")
        lines.append("| dataset | " + " | ".join(methods) + " |")
        lines.append("|---|" + "|".join(["---"] * len(methods)) + "|")
        for ds in datasets:
            cells = []
            for m in methods:
                r = next((r for r in rows if r["dataset"] == ds and r["method"] == m), {})
                cells.append(_num(r.get(key)))
            lines.append(f"| {ds} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_table1(result: Table1Result, folder) -> list[Path]:
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--output '{folder}' exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    p = folder / "table1.csv"
    write_atomic(p, _csv_text(result.rows, TABLE1_COLUMNS, result.meta,
                              "lenscal experiment table1: one row per data set x method"))
    files.append(p)
    p = folder / "table1.md"
    write_atomic(p, table1_markdown(result))
    files.append(p)
    p = folder / "table1.meta.json"
    write_atomic(p, json.dumps(dict(result.meta, files=[f.name for f in files]), indent=1, default=str) + "\n")
    files.append(p)
    return files
