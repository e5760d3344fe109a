"""Deterministic, resumable, rank-sharded batch sampling.

The global stream of clip indices is a function of ``(seed, position)`` only: epoch ``e`` is a
permutation of all items drawn from ``numpy.random.default_rng([seed, e])`` (or, for a weighted
mixture, ``n`` draws with replacement with the items' probabilities). Optimiser step ``k`` uses stream
positions ``[k * B, (k + 1) * B)``; they are cut into ``grad_accum`` micro-batches and each micro-batch
into ``world_size`` equal, contiguous slices, one per rank (DistributedSampler style). So

* 1 process with batch B and K processes with B / K each see the same global batch at every step,
* resuming at step k only needs k (no iterator has to be replayed).

Yielded values are *stream ids* ``epoch * num_items + item`` (``item = id % num_items``); the trainer's
``EpochItems`` wrapper decodes them, so a mixture dataset can draw fresh clips every epoch.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import KW_ONLY, dataclass

import numpy as np

from duetwm.errors import ConfigError


def micro_batch_size(batch_size: int, grad_accum: int, world_size: int) -> int:
    """Clips per micro-batch on each rank: ``batch_size / (grad_accum * world_size)``, which must be whole."""
    if batch_size % (grad_accum * world_size) != 0:
        raise ConfigError(
            f"config field 'train.batch_size' = {batch_size}: must be divisible by "
            f"train.grad_accum ({grad_accum}) x number of processes ({world_size})"
        )
    return batch_size // (grad_accum * world_size)


@dataclass(eq=False)
class StepBatchSampler:
    """Yields this rank's micro-batches (lists of dataset indices), step after step, from ``start_step``.

    Usable as a ``torch.utils.data.DataLoader(batch_sampler=...)``: iteration is infinite; the trainer
    stops after the steps it needs. ``len(micro-batch) == batch_size // (grad_accum * world_size)``.

    Attributes:
        num_items: items (clips) of the dataset.
        batch_size: global batch of one optimiser step (all ranks and micro-batches together).
        grad_accum: micro-batches per optimiser step.
        rank / world_size: this process and the number of processes.
        seed: seed of the stream.
        weights: per-item sampling weights of a mixture (``None``: every epoch a permutation).
        start_step: the optimiser step iteration starts at.
    """

    num_items: int
    batch_size: int
    grad_accum: int = 1
    _: KW_ONLY
    rank: int = 0
    world_size: int = 1
    seed: int = 0
    weights: Sequence[float] | np.ndarray | None = None
    start_step: int = 0

    def __post_init__(self):
        if self.num_items < 1:
            raise ConfigError("the training set has no clips: check data.sources, data.frames and data.fps")
        self.micro_batch = micro_batch_size(self.batch_size, self.grad_accum, self.world_size)
        self.probs = None
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float64)
            if w.shape != (self.num_items,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
                raise ConfigError(f"sampling weights must be {self.num_items} finite non-negative numbers, not all 0")
            self.probs = w / w.sum()
        self._epoch_cache: tuple[int, np.ndarray] | None = None

    def _epoch(self, epoch: int) -> np.ndarray:
        if self._epoch_cache is None or self._epoch_cache[0] != epoch:
            rng = np.random.default_rng([self.seed, epoch])
            if self.probs is None:
                order = rng.permutation(self.num_items)
            else:
                order = rng.choice(self.num_items, size=self.num_items, replace=True, p=self.probs)
            self._epoch_cache = (epoch, order)
        return self._epoch_cache[1]

    def global_batch(self, step: int) -> np.ndarray:
        """Stream ids of all ``batch_size`` items of step ``step`` (every rank's share, in order)."""
        pos = np.arange(step * self.batch_size, (step + 1) * self.batch_size)
        out = np.empty(self.batch_size, dtype=np.int64)
        for epoch in np.unique(pos // self.num_items):
            sel = (pos // self.num_items) == epoch
            out[sel] = epoch * self.num_items + self._epoch(int(epoch))[pos[sel] % self.num_items]
        return out

    def micro_batches(self, step: int) -> list[list[int]]:
        """This rank's ``grad_accum`` micro-batches of step ``step``."""
        batch = self.global_batch(step)
        per_micro = self.batch_size // self.grad_accum
        out = []
        for m in range(self.grad_accum):
            micro = batch[m * per_micro : (m + 1) * per_micro]
            out.append(micro[self.rank * self.micro_batch : (self.rank + 1) * self.micro_batch].tolist())
        return out

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        while True:
            yield from self.micro_batches(step)
            step += 1

    def state_dict(self, next_step: int) -> dict:
        """What a checkpoint needs to continue the stream at ``next_step``."""
        return {
            "seed": self.seed,
            "num_items": self.num_items,
            "batch_size": self.batch_size,
            "weighted": self.probs is not None,
            "next_step": next_step,
        }

    def check_state(self, state: dict) -> None:
        """Refuse to resume on a different data stream (other dataset size, seed or global batch)."""
        mine = self.state_dict(state.get("next_step", 0))
        diff = [k for k in ("seed", "num_items", "batch_size", "weighted") if state.get(k) != mine[k]]
        if diff:
            from duetwm.errors import CheckpointError

            raise CheckpointError(
                "cannot resume: the data sampler differs from the checkpoint's in "
                + ", ".join(f"{k} (checkpoint {state.get(k)!r}, now {mine[k]!r})" for k in diff)
            )
