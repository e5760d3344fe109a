"""The process pool of the simulator-bound jobs (data collection, evaluation), defined once.

Workers are spawned, not forked: a MuJoCo/EGL context and torch's thread pool do not survive a fork.
Each worker also exits as soon as the process that started it is gone. Without that, a job killed with
SIGTERM (``kill``, a scheduler's time limit) leaves its workers behind. They go on running the jobs
already queued to them, writing into an output directory the user may be deleting or restarting into,
and then sit idle holding their memory (about 1.3 GB per evaluation worker).
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import multiprocessing.connection
import multiprocessing.pool
import os
import threading
from collections.abc import Callable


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
    if at_exit is not None:  # runs when the pool closes normally (a spawned worker exits via sys.exit)
        atexit.register(at_exit)


def worker_pool(processes: int, at_exit: Callable[[], None] | None = None) -> multiprocessing.pool.Pool:
    """A spawned ``multiprocessing`` pool of ``processes`` workers that exit with their parent.

    ``at_exit``: a module-level function each worker runs when the pool is closed and joined (e.g. to
    close its cached simulator environments). Use the pool as a context manager, or ``terminate()`` it
    in a ``finally``, so that an error in one job stops the others.
    """
    return mp.get_context("spawn").Pool(processes, initializer=_start_worker, initargs=(at_exit,))
