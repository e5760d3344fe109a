"""Configuration of training: optimiser, schedule, batches, checkpoints, logging."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.errors import check, check_at_least, check_positive


@dataclass
class WandbConfig:
    """Weights & Biases logging of the same scalars as TensorBoard (needs ``pip install 'duetwm[wandb]'``).

    Attributes:
        project: W&B project.
        entity: W&B team or user (``None``: the logged-in account's default).
        mode: ``online``, ``offline`` (written under ``RUN_DIR/wandb``; upload later with ``wandb sync``)
            or ``disabled``.
    """

    project: str = "duetwm"
    entity: str | None = None
    mode: Literal["online", "offline", "disabled"] = "online"

    def __post_init__(self):
        check(bool(self.project), "train.wandb.project", self.project, "must be a non-empty name")


@dataclass
class TrainConfig:
    """Training settings. Defaults are the paper's (AdamW, 120k steps, batch 256) where it gives them;
    gradient clipping is ours.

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
        grad_clip: max global gradient norm (``0`` disables clipping). Ours: the paper does not say
            whether it clips (default 1.0).
        amp: ``auto`` (bf16 autocast on CUDA), ``bf16`` or ``off``.
        val_every / log_every / ckpt_every: intervals in steps.
        keep_last: checkpoints kept on disk.
        max_nonfinite: consecutive non-finite losses that stop the run.
        seed: seed of the parameters' initialisation and of the held-out clips each validation uses (the
            data order and the train / held-out split follow ``data.seed``).
        val_clips: held-out clips evaluated at every validation (spread over ranks).
        val_rollout_steps: K of the validation rollouts (per-view L1 of K-step open-loop predictions);
            ``None`` uses the whole clip (``data.frames - 1``).
        init_heads_from: an official V-JEPA 2-AC checkpoint file (``{"encoder", "predictor"}``) whose
            predictor initialises every predictor head before step 0: the way to start DUET-V-JEPA from
            V-JEPA 2-AC. Needs ``model.rope: vjepa2``, raw states and the V-JEPA 2 ViT-g encoder (the
            ``paper-duet-vjepa-from-vjepa2ac`` preset); cross-view blocks keep their fresh init. A resumed
            run loads its own checkpoint over it. ``None``: random init.
        cache_dtype: storage dtype of the frozen-feature cache written by ``duet encode``.
        cache_shard_frames: frames (per view) per cache shard file.
        wandb: also log to Weights & Biases (:class:`WandbConfig`); ``None``: TensorBoard and
            ``metrics.jsonl`` only.

    The schedule always follows ``steps``; ``duet train --max-steps`` stops early on the same schedule,
    so a short run is an exact prefix of the full one.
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
    val_clips: int = 256
    val_rollout_steps: int | None = None
    init_heads_from: str | None = None
    cache_dtype: Literal["float16", "bfloat16", "float32"] = "float16"
    cache_shard_frames: int = 2048
    wandb: WandbConfig | None = None

    def __post_init__(self):
        self.betas = tuple(self.betas)
        check_at_least(self, "train", 1, "steps", "batch_size", "grad_accum", "keep_last", "max_nonfinite")
        check_positive(self, "train", "lr")
        check(
            self.warmup_steps + self.anneal_steps <= self.steps,
            "train.warmup_steps",
            self.warmup_steps,
            f"warmup_steps + anneal_steps must be <= steps ({self.steps})",
        )
        check_at_least(self, "train", 0, "weight_decay", "warmup_steps", "anneal_steps")
        check(
            0 < self.warmup_start_lr <= self.lr or self.warmup_steps == 0,
            "train.warmup_start_lr",
            self.warmup_start_lr,
            f"must be in (0, train.lr={self.lr}]",
        )
        check(
            len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
            "train.betas",
            self.betas,
            "needs two values in [0, 1)",
        )
        check(self.grad_clip >= 0, "train.grad_clip", self.grad_clip, "must be >= 0 (0 disables clipping)")
        check(
            self.batch_size % self.grad_accum == 0,
            "train.grad_accum",
            self.grad_accum,
            f"must divide train.batch_size={self.batch_size}",
        )
        check_at_least(self, "train", 1, "val_every", "log_every", "ckpt_every", "cache_shard_frames")
        check(self.val_clips >= 0, "train.val_clips", self.val_clips, "must be >= 0 (0 disables validation)")
        check(
            self.val_rollout_steps is None or self.val_rollout_steps >= 1,
            "train.val_rollout_steps",
            self.val_rollout_steps,
            "must be >= 1 or null",
        )
