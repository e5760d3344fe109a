"""The process pool of the simulator-bound jobs (data collection, evaluation), defined once.

- Workers are spawned, not forked: a MuJoCo/EGL context and torch's thread pool do not survive a fork.
- A worker that dies (a segfault, the kernel's OOM killer) fails the job with ``BrokenProcessPool``
  instead of leaving the caller waiting forever for its result.
- An error in one job drops the jobs still queued; those already running finish.
- Workers exit as soon as the process that started them is gone. Without that, a job killed with
  SIGTERM (``kill``, a scheduler's time limit) leaves its workers behind. They go on running the jobs
  already queued to them, writing into an output directory the user may be deleting or restarting
  into, and then sit idle holding their memory (about 1.3 GB per evaluation worker).
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import multiprocessing as mp
import multiprocessing.connection
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager


def _exit_with_parent() -> None:
    parent = mp.parent_process()  # None only in the main process
    if parent is None:
        return

    def watch():
        multiprocessing.connection.wait([parent.sentinel])  # ready once the parent has exited
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _start_worker(at_exit: Callable[[], None] | None) -> None:
    _exit_with_parent()
    if at_exit is not None:  # runs when the pool shuts down normally (a spawned worker exits via sys.exit)
        atexit.register(at_exit)


@contextmanager
def worker_pool(processes: int, at_exit: Callable[[], None] | None = None) -> Iterator[cf.ProcessPoolExecutor]:
    """A ``ProcessPoolExecutor`` of ``processes`` spawned workers that exit with their parent.

    ``at_exit``: a module-level function each worker runs when the pool shuts down normally (e.g. to close
    its cached simulator environments). Leaving the block normally waits for every job; leaving it with
    an error cancels the jobs not yet started.
    """
    pool = cf.ProcessPoolExecutor(
        processes, mp_context=mp.get_context("spawn"), initializer=_start_worker, initargs=(at_exit,)
    )
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def as_finished(pool: cf.Executor, fn: Callable, jobs: Iterable) -> Iterator:
    """``fn(job)`` for every job, in the order they finish (``pool.map`` keeps the jobs' order)."""
    return (f.result() for f in cf.as_completed([pool.submit(fn, job) for job in jobs]))
