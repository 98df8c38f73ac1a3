"""Process pools of the benchmarks: spawned workers, each on its share of the cores, that end
with their parent.

``process_pool(workers)`` is a ``concurrent.futures.ProcessPoolExecutor`` whose workers are
spawned, not forked (a forked child must not inherit Numba's or OpenBLAS's threads from a parent
that has started them), whose kernels take ``cpu_count // workers`` threads (two workers whose
threaded kernels each ask for every core wait on each other: a class-sweep task takes about
1.5x as long), and which end within ``PARENT_POLL_S`` of their parent's death, however it died (SIGKILL,
a closed terminal, a cluster's time limit), when the pool's own clean-up cannot run.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor

#: how often a worker checks that its parent is alive [s]
PARENT_POLL_S = 1.0
#: the thread counts a worker's libraries read when they load
THREAD_VARIABLES = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def end_with_parent(parent_pid: int) -> None:
    """A pool worker's initializer: a thread that ends the worker (``os._exit``) once its parent
    ``parent_pid`` has gone (the worker is then re-parented)."""

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes (see the module docstring). The thread variables
    are set in this process's environment, which the workers inherit, unless already set."""
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, threads)
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=end_with_parent, initargs=(os.getpid(),))
