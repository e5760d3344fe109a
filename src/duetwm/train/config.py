"""Configuration of training: optimiser, schedule, batches, checkpoints, logging."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.errors import check


@dataclass
class TrainConfig:
    """Training settings. Defaults are the paper's (AdamW, 120k steps, batch 256).

    Attributes:
        steps: optimiser steps (paper 120k).
        batch_size: global batch in clips (paper 256), split over ranks and accumulation steps.
        grad_accum: micro-batches per optimiser step.
        lr: peak learning rate (paper 4.25e-4).
        warmup_start_lr: learning rate at step 0 (paper 7.5e-5).
        warmup_steps: linear warm-up length (paper 4.5k).
        anneal_steps: linear decay to zero over the last this many steps (paper 30k).
        weight_decay: AdamW weight decay on 2-D weights only (paper 0.04).
        betas: AdamW betas.
        grad_clip: max global gradient norm (``0`` disables clipping).
        amp: ``auto`` (bf16 autocast on CUDA), ``bf16`` or ``off``.
        val_every / log_every / ckpt_every: intervals in steps.
        keep_last: checkpoints kept on disk.
        max_nonfinite: consecutive non-finite losses that stop the run.
        seed: seed of parameters init and data order.
    """

    steps: int = 120_000
    batch_size: int = 256
    grad_accum: int = 1
    lr: float = 4.25e-4
    warmup_start_lr: float = 7.5e-5
    warmup_steps: int = 4_500
    anneal_steps: int = 30_000
    weight_decay: float = 0.04
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0
    amp: Literal["auto", "bf16", "off"] = "auto"
    val_every: int = 2_000
    log_every: int = 50
    ckpt_every: int = 2_000
    keep_last: int = 3
    max_nonfinite: int = 10
    seed: int = 0

    def __post_init__(self):
        check(self.steps >= 1, "train.steps", self.steps, "must be >= 1")
        check(self.batch_size >= 1, "train.batch_size", self.batch_size, "must be >= 1")
        check(self.grad_accum >= 1, "train.grad_accum", self.grad_accum, "must be >= 1")
        check(self.lr > 0, "train.lr", self.lr, "must be > 0")
        check(self.warmup_steps + self.anneal_steps <= self.steps, "train.warmup_steps", self.warmup_steps,
              f"warmup_steps + anneal_steps must be <= steps ({self.steps})")
        check(self.weight_decay >= 0, "train.weight_decay", self.weight_decay, "must be >= 0")
        check(self.keep_last >= 1, "train.keep_last", self.keep_last, "must be >= 1")
        check(self.max_nonfinite >= 1, "train.max_nonfinite", self.max_nonfinite, "must be >= 1")
