"""Running the trials of an experiment: in worker processes, in this process or on a Dask cluster;
progress, checkpoints (``<name>.partial.jsonl``) and resuming; the run's metadata."""
from __future__ import annotations

import json
import os
import platform
import time
import zlib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .._runtime import init_worker
from .._runtime import progress as progress_bar
from .._runtime import single_thread_blas, single_threaded_env
from ..errors import InputError
from .trials import FORMAT_META, _check_count, _short, _task_failure_rows, run_task

__all__ = ["SweepResult", "default_workers"]


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _execute(tasks, *, workers, scheduler):
    """Yield ``(index, rows)`` for every task as it completes."""
    if scheduler:
        yield from _execute_dask(tasks, scheduler)
        return
    if workers == 0:
        limit = single_thread_blas()  # the same single-threaded BLAS as the worker processes
        try:
            for i, t in enumerate(tasks):
                try:
                    rows = run_task(t)
                except Exception as e:  # noqa: BLE001 - run_task should not raise; be safe
                    rows = _task_failure_rows(t, e)
                yield i, rows
        finally:
            limit.restore_original_limits()
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    with single_threaded_env():
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=init_worker,
                                 initargs=(True,))
        futs = {ex.submit(run_task, t): i for i, t in enumerate(tasks)}
    try:
        pending = set(futs)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                i = futs[f]
                try:
                    rows = f.result()
                except Exception as e:  # noqa: BLE001 - a dead worker (BrokenProcessPool ...)
                    rows = _task_failure_rows(tasks[i], e)
                yield i, rows
    except BaseException:  # Ctrl-C: stop now; finished trials are in the checkpoint
        procs = list((getattr(ex, "_processes", None) or {}).values())  # the workers this call started
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        raise
    ex.shutdown(wait=True)


def _execute_dask(tasks, address, connect_timeout="30s"):
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs the `distributed` package (pip install dask distributed)") from None
    try:
        client = Client(address, set_as_default=False, timeout=connect_timeout)
    except Exception as e:  # noqa: BLE001 - OSError, TimeoutError ...
        raise InputError(f"cannot connect to the Dask scheduler at {address!r}: {_short(e)}") from None
    try:
        with client.as_current():
            futs = client.map(run_task, tasks, pure=False)
            index = {f.key: i for i, f in enumerate(futs)}
            for f in as_completed(futs):
                i = index[f.key]
                try:
                    rows = f.result()
                except Exception as e:  # noqa: BLE001 - a lost worker, a pickling error
                    rows = _task_failure_rows(tasks[i], e)
                f.release()
                yield i, rows
    finally:
        client.close()


def _versions() -> dict:
    import cv2
    import scipy

    from lenscal import __version__
    v = {"lenscal": __version__, "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__,
         "python": platform.python_version(), "platform": platform.platform()}
    try:
        import subprocess
        here = Path(__file__).resolve().parent
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
        if rev.returncode == 0:
            v["git"] = rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except Exception:  # noqa: BLE001 - no git: fine
        pass
    return v


def _digest(options) -> str:
    return f"{zlib.crc32(json.dumps(options, sort_keys=True, default=str).encode()):08x}"


def _task_id(t) -> str:
    if t.get("kind") == "table1":
        return f"{t['corners_file']}|{t['method']}"
    return f"{t['level']}|sigma={t['sigma']!r}|vary={t.get('vary')}|step={t.get('grid_step')}|" \
           f"views={t.get('n_views')}|trial={t['trial']}"


def _run(tasks, *, label, workers, scheduler, progress, checkpoint, resume, options):
    """Run the tasks (with checkpointing) -> (rows in task order, wall seconds, reused count)."""
    if workers is None:
        workers = default_workers()
    workers = _check_count(workers, "--workers", minimum=0)
    done = {}
    digest = _digest(options)
    ck = Path(checkpoint) if checkpoint else None
    if ck is not None and resume and ck.exists():
        with open(ck, encoding="utf-8") as f:
            lines = [json.loads(line) for line in f if line.strip()]
        if not lines or lines[0].get("digest") != digest:
            raise InputError(f"--resume: '{ck}' was written by a run with other options; remove it or drop --resume")
        ids = {_task_id(t) for t in tasks}
        done = {d["task"]: d["rows"] for d in lines[1:] if d.get("task") in ids}
    if ck is not None and not done:
        ck.write_text(json.dumps({"digest": digest, "options": options}, default=str) + "\n", encoding="utf-8")
    todo = [i for i, t in enumerate(tasks) if _task_id(t) not in done]
    results = [done.get(_task_id(t)) for t in tasks]
    bar = progress_bar(len(tasks), label, unit="trial", enabled=progress, initial=len(tasks) - len(todo))
    failed = 0
    t0 = time.perf_counter()
    fh = open(ck, "a", encoding="utf-8") if ck is not None else None
    try:
        sub = [tasks[i] for i in todo]
        for j, rows in _execute(sub, workers=workers, scheduler=scheduler):
            i = todo[j]
            results[i] = rows
            if fh is not None:
                fh.write(json.dumps({"task": _task_id(tasks[i]), "rows": rows}) + "\n")
                fh.flush()
            bar.update(1)
            if any(r.get("status") != "ok" for r in rows):
                failed += 1
                bar.set_postfix(failed=failed)
    finally:
        if fh is not None:
            fh.close()
        bar.close()
    wall = time.perf_counter() - t0
    return [r for rows in results for r in rows], wall, len(tasks) - len(todo), workers


@dataclass
class SweepResult:
    """Rows of a simulation sweep (one per trial x method x x-value x level) and its metadata."""

    experiment: str
    rows: list
    meta: dict
    summary: list = field(default_factory=list)

    @property
    def failures(self) -> list:
        return [r for r in self.rows if r.get("status") != "ok"]


def _meta(experiment, options, *, wall, started, workers, scheduler, rows, reused, command=None, notes=None):
    by_type = {}
    for r in rows:
        if r.get("status") != "ok":
            key = f"{r.get('method')}: {r.get('status')} {r.get('error_type') or ''}".strip()
            by_type[key] = by_type.get(key, 0) + 1
    return {"format": FORMAT_META, "experiment": experiment, "command": command, "seed": options.get("seed"),
            "options": options, "versions": _versions(), "started": started,
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"), "wall_seconds": wall,
            "cpu_count": os.cpu_count(), "workers": 0 if scheduler else workers, "scheduler": scheduler,
            "tasks_reused_from_checkpoint": reused, "n_rows": len(rows),
            "n_failed_rows": sum(r.get("status") != "ok" for r in rows), "failures": by_type, "notes": notes or {}}
