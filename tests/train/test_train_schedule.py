"""The LR schedule at its key steps, and the deterministic rank-sharded sampler."""

import numpy as np
import pytest
import torch

from duetwm.config import load_config
from duetwm.errors import ConfigError
from duetwm.train.sampler import StepBatchSampler
from duetwm.train.schedule import Schedule, lr_at


def test_paper_schedule_key_steps():
    cfg = load_config({}).train  # paper defaults
    s = Schedule.from_config(cfg)
    assert s.lr_at(0) == pytest.approx(7.5e-5)
    assert s.lr_at(2250) == pytest.approx((7.5e-5 + 4.25e-4) / 2)  # half-way through warm-up
    assert s.lr_at(4500) == pytest.approx(4.25e-4)
    assert s.lr_at(60_000) == pytest.approx(4.25e-4)
    assert s.lr_at(90_000) == pytest.approx(4.25e-4)  # anneal starts at 120k - 30k
    assert s.lr_at(105_000) == pytest.approx(4.25e-4 / 2)
    assert s.lr_at(119_999) == pytest.approx(4.25e-4 / 30_000)
    assert s.lr_at(120_000) == 0.0
    lrs = [s.lr_at(i) for i in range(0, 120_001, 500)]
    assert all(a <= b + 1e-15 for a, b in zip(lrs[:10], lrs[1:10]))  # warm-up rises
    assert all(a >= b - 1e-15 for a, b in zip(lrs[180:], lrs[181:]))  # anneal falls


def test_lambda_lr_follows_schedule():
    cfg = load_config(
        {"train": {"steps": 20, "warmup_steps": 4, "anneal_steps": 8, "lr": 1e-3, "warmup_start_lr": 1e-4}}
    ).train
    p = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([p], lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, Schedule.from_config(cfg))
    seen = []
    for _ in range(20):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    want = [lr_at(i, lr=1e-3, warmup_start_lr=1e-4, warmup_steps=4, anneal_steps=8, total_steps=20) for i in range(20)]
    np.testing.assert_allclose(seen, want, rtol=1e-12)
    assert seen[0] == pytest.approx(1e-4) and seen[4] == pytest.approx(1e-3) and seen[19] == pytest.approx(1e-3 / 8)


def test_config_rejects_bad_schedule():
    with pytest.raises(ConfigError, match="train.warmup_steps"):
        load_config({"train": {"steps": 10, "warmup_steps": 6, "anneal_steps": 6}})
    with pytest.raises(ConfigError, match="train.grad_clip"):
        load_config({"train": {"grad_clip": -1.0}})


def test_sampler_shards_the_same_global_batch():
    single = StepBatchSampler(10, batch_size=4, grad_accum=1, seed=3)
    accum = StepBatchSampler(10, batch_size=4, grad_accum=2, seed=3)
    ranks = [StepBatchSampler(10, batch_size=4, grad_accum=1, rank=r, world_size=2, seed=3) for r in range(2)]
    for step in range(7):  # crosses epoch boundaries (10 items, 4 per step)
        (g,) = single.micro_batches(step)
        assert sum(accum.micro_batches(step), []) == g
        assert ranks[0].micro_batches(step)[0] + ranks[1].micro_batches(step)[0] == g
    # each epoch is a permutation: the first 10 stream positions cover every item once
    stream = np.concatenate([single.global_batch(s) for s in range(3)])[:10]
    assert sorted(stream.tolist()) == list(range(10))
    # iteration starting at step 3 continues the stream exactly
    it = iter(StepBatchSampler(10, batch_size=4, seed=3, start_step=3))
    assert next(it) == single.micro_batches(3)[0] and next(it) == single.micro_batches(4)[0]
    # another seed, another order
    assert StepBatchSampler(10, 4, seed=4).global_batch(0).tolist() != single.global_batch(0).tolist()


def test_weighted_sampler_follows_weights():
    w = np.array([1.0] * 5 + [9.0] * 5)
    s = StepBatchSampler(10, batch_size=100, weights=w, seed=0)
    draws = np.concatenate([s.global_batch(k) for k in range(20)])
    frac_heavy = np.mean(draws % 10 >= 5)  # stream ids are epoch * n + item
    assert 0.85 < frac_heavy < 0.95
    with pytest.raises(ConfigError, match="divisible"):
        StepBatchSampler(10, batch_size=5, grad_accum=1, world_size=2)
