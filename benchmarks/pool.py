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
#: the thread counts a worker's libraries read when they load (OpenBLAS and MKL: when NumPy loads,
#: which in a spawned worker is while it imports its parent's main module, before the
#: initializer runs; so the pool sets them in the parent's environment while it starts workers)
BLAS_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def init_worker(parent_pid: int, threads: int) -> None:
    """A pool worker's initializer: ``NUMBA_NUM_THREADS`` set to ``threads`` in the worker (before
    it runs a kernel; unless set already), and a thread that ends the worker (``os._exit``) once
    its parent ``parent_pid`` has gone (the worker is then re-parented).

    Numba's thread count is set here, not in the parent: Numba rereads the variable whenever it
    compiles, and a process whose threads run refuses a new value (``RuntimeError: Cannot set
    NUMBA_NUM_THREADS to a different value once the threads have been launched``)."""
    os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


class ProcessPool(ProcessPoolExecutor):
    """The pool of ``process_pool``: the BLAS thread variables are set in this process's
    environment (unless set already) while the pool starts its workers, and restored when it
    shuts down, so that this process's own environment is what it was."""

    def __init__(self, workers: int) -> None:
        threads = max(1, (os.cpu_count() or 1) // workers)
        self._saved_env = {var: os.environ.get(var) for var in BLAS_VARIABLES}
        for var in BLAS_VARIABLES:
            os.environ.setdefault(var, str(threads))
        super().__init__(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                         initializer=init_worker, initargs=(os.getpid(), threads))

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        super().shutdown(wait=wait, cancel_futures=cancel_futures)
        for var, value in self._saved_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def process_pool(workers: int) -> ProcessPool:
    """A pool of ``workers`` spawned processes, each of ``cpu_count // workers`` threads, that
    end with their parent (see the module docstring)."""
    return ProcessPool(workers)
