"""Resuming needs no RNG state: the training loop draws nothing from the global random generators.

The batch order is a function of ``(data.seed, step)`` (``StepBatchSampler``) and the models have no
dropout, so a checkpoint stores no generator states. If a change made the loop draw from Python's,
numpy's or torch's global generator (dropout, an epoch order seeded from ``np.random``, ...), a run
resumed at step k would start from a different generator state than the uninterrupted run had at step
k; this test then fails, and the checkpoint must store and restore those states again.
"""

import random

import numpy as np
import torch
from _train_helpers import tiny_config

from duetwm.train.trainer import train


def _global_states():
    return random.getstate(), np.random.get_state(), torch.get_rng_state()


def _same(a, b):
    (pa, na, ta), (pb, nb, tb) = a, b
    return pa == pb and all(np.array_equal(x, y) for x, y in zip(na, nb)) and torch.equal(ta, tb)


def test_training_steps_draw_nothing_from_the_global_generators(tiny_data, tiny_cache, tmp_path):
    # 28 training clips at batch 4: one epoch is 7 steps, so 9 steps cross into a second epoch order.
    cfg = tiny_config(tiny_data, steps=10, val_every=100, ckpt_every=100, log_every=100)
    ends = []
    for steps in (1, 9):
        train(cfg, tmp_path / f"run{steps}", cache_dir=tiny_cache, device="cpu", max_steps=steps, progress=False)
        ends.append(_global_states())
    # The same set-up, the same one validation and one checkpoint: any difference comes from the steps.
    assert _same(ends[0], ends[1]), "training steps consumed global random numbers: resume would not be exact"
