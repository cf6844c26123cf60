"""Run-time plumbing shared by the commands: thread limits and progress bars.

Thread limits. lenscal's hot paths are many small matrix products, which multi-threaded OpenBLAS
slows down (2-3x measured on 2 cores under load), and its worker processes (detection,
experiments) each take one image or trial: nested thread pools only oversubscribe the cores.

Progress. `tqdm <https://tqdm.github.io>`_ draws the bars: it is small, well kept, redraws in
place on a terminal and rate-limits itself; on a non-terminal (a log file, CI) we ask it for a
line at most every ``log_interval`` seconds.
"""
from __future__ import annotations

import os
import signal
import sys
from contextlib import contextmanager

__all__ = ["single_thread_blas", "single_threaded_env", "init_worker", "progress", "THREAD_VARIABLES"]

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


def progress(total: int, label: str, *, unit: str = "it", enabled: bool = True, initial: int = 0,
             log_interval: float = 30.0):
    """A tqdm progress bar on stderr (a no-op bar when not ``enabled``). On a terminal it redraws in
    place; elsewhere it writes a line at most every ``log_interval`` seconds."""
    from tqdm import tqdm
    tty = sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=label, unit=unit, file=sys.stderr, disable=not enabled,
                dynamic_ncols=tty, mininterval=0.1 if tty else log_interval, leave=True)
