"""Run-time plumbing shared by the commands: thread limits and progress bars.

Thread limits. lenscal's hot paths are many small matrix products, which multi-threaded OpenBLAS
slows down (2-3x measured on 2 cores under load), and its worker processes (detection,
experiments) each take one image or trial: nested thread pools only oversubscribe the cores.

Progress. `tqdm <https://tqdm.github.io>`_ draws the bars: it is small, well kept, redraws in
place on a terminal and rate-limits itself; on a non-terminal (a log file, CI) we ask it for a
line at most every ``log_interval`` seconds.

Stages. Library code marks its long stretches (choosing the model, cross-validation, the
exports' fits, the report's sections) with :func:`stage` and advances them with :func:`step`;
they stay silent unless the caller (the CLI) asked for progress with :func:`show_progress`.
Only the outermost stage draws (a cross-validation fold's own model choice does not), and only
once it has lasted ``delay`` seconds on a terminal, 10 s elsewhere (then a line every 10 s and
one at the end): quick stages print nothing.
"""
from __future__ import annotations

import contextvars
import functools
import os
import signal
import sys
from contextlib import contextmanager

__all__ = ["single_thread_blas", "single_threaded_env", "init_worker", "progress", "THREAD_VARIABLES", "show_progress",
           "stage", "staged", "step"]

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                    "NUMEXPR_NUM_THREADS")


def single_thread_blas(n: int = 1):
    """Context manager limiting BLAS to ``n`` threads in this process (threadpoolctl)."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(int(n), user_api="blas")


@contextmanager
def single_threaded_env():
    """Set the BLAS/OpenMP thread variables to 1 (unless the user set them) while worker processes
    are started: they inherit the environment and read it when numpy loads."""
    old = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    for k in THREAD_VARIABLES:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def init_worker(ignore_interrupt: bool = False) -> None:
    """Initialiser of a worker process: one OpenCV thread, one BLAS thread (in case the BLAS was
    loaded before the environment took effect); ``ignore_interrupt`` leaves Ctrl-C to the parent."""
    import cv2
    cv2.setNumThreads(1)
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    if ignore_interrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def progress(total: int | None, label: str, *, unit: str = "it", enabled: bool = True, initial: int = 0,
             log_interval: float = 30.0, delay: float = 0.0):
    """A tqdm progress bar on stderr (a no-op bar when not ``enabled``). On a terminal it redraws in
    place; elsewhere it writes a line at most every ``log_interval`` seconds. ``total`` None: a
    counter; ``delay``: nothing is shown before that many seconds."""
    from tqdm import tqdm
    tty = sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=label, unit=unit, file=sys.stderr, disable=not enabled,
                dynamic_ncols=tty, mininterval=0.1 if tty else log_interval, leave=True, delay=delay)


# (enabled, the innermost stage's bar or None, whether a stage is drawing)
_STAGES = contextvars.ContextVar("lenscal_stages", default=(False, None, False))


@contextmanager
def show_progress(enabled: bool = True):
    """The caller's side (the CLI): while inside, the library's :func:`stage` s draw progress bars
    on stderr (``enabled`` False: they stay silent, e.g. ``--no-progress``)."""
    token = _STAGES.set((bool(enabled), None, False))
    try:
        yield
    finally:
        _STAGES.reset(token)


@contextmanager
def stage(label: str, total: int | None = None, *, unit: str = "step", delay: float = 1.0):
    """The library's side: a long stretch of work named ``label`` with ``total`` steps (None: a
    counter), advanced by :func:`step` (or the yielded bar's ``update``). Draws only under
    :func:`show_progress`, when no outer stage is drawing, after ``delay`` seconds."""
    enabled, _, drawing = _STAGES.get()
    bar = progress(total, label, unit=unit, enabled=enabled and not drawing, delay=delay, log_interval=10.0)
    token = _STAGES.set((enabled, bar, drawing or not bar.disable))
    try:
        yield bar
    finally:
        _STAGES.reset(token)
        bar.close()


def staged(label: str, *, unit: str = "step"):
    """Decorator: the function runs as one :func:`stage` (its steps counted by :func:`step`)."""
    def wrap(fn):
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            with stage(label, unit=unit):
                return fn(*args, **kwargs)
        return inner
    return wrap


def step(note: str | None = None, n: int = 1) -> None:
    """Advance the innermost :func:`stage` by ``n`` (``note``: what is being done, shown after the
    bar); nothing outside a stage."""
    bar = _STAGES.get()[1]
    if bar is not None and not bar.disable:
        if note is not None:
            bar.set_postfix_str(note, refresh=False)
        bar.update(n)
