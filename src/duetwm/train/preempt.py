"""Checkpoint on preemption: ``SIGUSR1`` / ``SIGTERM`` end training cleanly after the current step.

Cluster schedulers signal a job before they stop it (SLURM: ``--signal=USR1@300``, then ``SIGTERM`` at
the time limit or on preemption). :class:`Preemption` turns those signals into a request the training
loop checks once per optimiser step; every rank agrees on it (a sum over ranks), so all ranks leave
the loop after the same step, rank 0 writes that step's checkpoint atomically, and the process exits
with :data:`duetwm.errors.REQUEUE_EXIT_CODE` ("requeue me": ``--resume`` continues exactly from that checkpoint).
"""

from __future__ import annotations

import signal
import threading

import torch

from duetwm.train import dist

PREEMPT_SIGNALS = (signal.SIGUSR1, signal.SIGTERM)


class Preemption:
    """Context manager: while active, ``SIGUSR1`` / ``SIGTERM`` only record a stop request.

    ``requested(env)`` (once per step, on every rank) is True once any rank has received one. Outside
    the main thread (where Python cannot install handlers) it does nothing and never requests a stop.
    The previous handlers come back on exit.
    """

    def __init__(self, signals: tuple[signal.Signals, ...] = PREEMPT_SIGNALS):
        self.signals = signals
        self.received: signal.Signals | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        self.received = signal.Signals(signum)

    def __enter__(self) -> "Preemption":
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in self.signals}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    @property
    def signal_name(self) -> str:
        """The signal this process received (``SIGUSR1``), or that another rank did."""
        return self.received.name if self.received is not None else "a signal to another rank"

    def requested(self, env: dist.DistEnv) -> bool:
        """Whether any rank received a preemption signal (a collective: call it on every rank)."""
        flag = torch.tensor([0.0 if self.received is None else 1.0])
        return bool(dist.all_reduce_sum(flag, env).item() > 0)
