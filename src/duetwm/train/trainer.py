"""Training loop of the world models, readable top to bottom.

``train(cfg, out_dir)`` runs on one CPU, one GPU, or N processes under ``torchrun`` (DDP):

1. distributed setup, seeds, datasets (train / held-out episodes), frozen encoder or feature cache;
2. world model, AdamW with the model's parameter groups (no decay on norms and biases), LR schedule;
3. optional resume from the newest checkpoint of ``out_dir`` (``checkpoint.resume``);
4. the loop: ``grad_accum`` micro-batches per step (bf16 autocast on CUDA), gradient clipping, a skipped
   update on a non-finite loss (:class:`LossWindow` keeps the counts), logging (tqdm, TensorBoard,
   ``metrics.jsonl``), validation, checkpoints; ``SIGUSR1`` / ``SIGTERM`` end it after the current step
   with a checkpoint (:mod:`duetwm.train.preempt`; ``summary["preempted"]`` names the signal);
5. ``summary.json`` with losses, validation metrics, throughput and FLOPs.

Only rank 0 writes files. Every rank follows the same deterministic sequence of collectives.
"""

from __future__ import annotations

import contextlib
import json
import random
import resource
import secrets
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from duetwm.core import exclusive_dir, write_json, write_text
from duetwm.errors import ConfigError, DuetError
from duetwm.train import dist
from duetwm.train.batches import CachedClips, EpochItems, build_clip_datasets, clip_features, collate_clips, val_indices
from duetwm.train.checkpoint import latest_checkpoint, save_checkpoint, trainable_state_dict
from duetwm.train.checkpoint import resume as resume_checkpoint
from duetwm.train.preempt import Preemption
from duetwm.train.sampler import StepBatchSampler, micro_batch_size
from duetwm.train.schedule import Schedule

PAPER_TRAIN_FLOPS = 5e20  # DUET-DINO, 120k steps at batch 256 (paper, Sec. "Implementation and Training Details")


class NonFiniteLossError(DuetError):
    """Too many consecutive non-finite losses; the run stopped, its last good checkpoint is kept."""


class LossModule(nn.Module):
    """``forward(feats, states, actions) -> (total, terms)``: what DDP wraps, so gradients sync on backward."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, feats: dict[str, torch.Tensor], states: torch.Tensor, actions: torch.Tensor):
        z = self.model.latents(feats)  # {view: [B, T, P, D]} in model space
        return self.model.loss(z, states, actions)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def autocast_context(amp: str, device: torch.device):
    """bf16 autocast for ``amp='bf16'``, or ``'auto'`` on CUDA; otherwise a no-op."""
    if amp == "bf16" or (amp == "auto" and device.type == "cuda"):
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def peak_memory_gb(device: torch.device) -> dict[str, float]:
    """Peak GPU memory allocated by torch (CUDA) and the process's peak resident set size."""
    out = {"mem/peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}
    if device.type == "cuda":
        out["mem/peak_gpu_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def encoder_flops_per_image(encoder) -> int:
    """Forward FLOPs of one image through the frozen encoder: its convolutions and linear maps.

    Counted with forward hooks on one image (2 FLOPs per multiply-add). Attention score products of ViT
    encoders are not included (about 2% of DINOv3 ViT-H+/16 at 224 px).
    """
    total = [0]

    def hook(mod, inputs, out):
        if isinstance(mod, nn.Conv2d):
            total[0] += 2 * out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]
        elif isinstance(mod, nn.Linear):
            total[0] += 2 * out.numel() * mod.in_features

    handles = [m.register_forward_hook(hook) for m in encoder.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    try:
        encoder.encode(torch.zeros(1, 3, encoder.image_size, encoder.image_size, dtype=torch.uint8))
    finally:
        for h in handles:
            h.remove()
    return int(total[0])


def truncate_metrics(path: Path, step: int) -> int:
    """Drop the lines of ``metrics.jsonl`` logged after ``step`` (and a torn last line); returns how many.

    A run killed after its last checkpoint logged steps a resume repeats; cutting them keeps one curve.
    """
    if not path.is_file():
        return 0
    lines = path.read_text().splitlines()
    kept = [line for line in lines if _logged_step(line) <= step]
    if len(kept) < len(lines):
        write_text(path, "".join(f"{line}\n" for line in kept))
    return len(lines) - len(kept)


def _logged_step(line: str) -> float:
    """The ``step`` of one ``metrics.jsonl`` line (infinite for a torn or foreign line)."""
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return float("inf")


class RunLogger:
    """Rank-0 logging: TensorBoard scalars plus the same values as JSON lines in ``metrics.jsonl``, and
    to Weights & Biases when ``cfg.train.wandb`` is set (one W&B run per run directory, resumed with it).

    ``resume_step``: a resumed run first cuts both logs back to the checkpoint's step (TensorBoard's
    ``purge_step``, :func:`truncate_metrics`), so the steps it repeats appear once.
    """

    def __init__(self, run_dir: Path, enabled: bool, resume_step: int | None = None, cfg=None):
        self.enabled = enabled
        self.tb = self.wandb = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            wb = cfg.train.wandb if cfg is not None else None
            if wb is not None:
                self.wandb = _wandb_run(run_dir, wb, cfg)
            purge = None if resume_step is None else resume_step + 1
            self.tb = SummaryWriter(log_dir=str(run_dir / "tb"), purge_step=purge)
            if resume_step is not None:
                truncate_metrics(run_dir / "metrics.jsonl", resume_step)
            self.jsonl = open(run_dir / "metrics.jsonl", "a")

    def log(self, kind: str, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        for k, v in values.items():
            self.tb.add_scalar(f"{kind}/{k}", v, step)
        if self.wandb is not None:
            self.wandb.log({f"{kind}/{k}": v for k, v in values.items()}, step=step)
        self.jsonl.write(json.dumps({"kind": kind, "step": step, **values}) + "\n")
        self.jsonl.flush()

    def close(self) -> None:
        if self.enabled:
            self.tb.close()
            self.jsonl.close()
            if self.wandb is not None:
                self.wandb.finish()


def _wandb_run(run_dir: Path, wb, cfg):
    """A W&B run for ``run_dir``: its id is kept in ``RUN_DIR/wandb_id.txt`` so that ``--resume`` continues it."""
    from duetwm.errors import require

    wandb = require("wandb", "wandb", "train.wandb (Weights & Biases logging)")
    id_file = run_dir / "wandb_id.txt"
    run_id = id_file.read_text().strip() if id_file.is_file() else secrets.token_hex(6)
    write_text(id_file, run_id + "\n")
    return wandb.init(
        project=wb.project,
        entity=wb.entity,
        mode=wb.mode,
        dir=str(run_dir),
        id=run_id,
        resume="allow",
        name=cfg.name,
        config=cfg.to_dict(),
    )


@torch.no_grad()
def proxy_sums(
    model: nn.Module, z: dict[str, torch.Tensor], states: torch.Tensor, actions: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Sums behind the planning proxy, per view: ``[|f(a) - z'|, |z - z'|, |f(a) - f(0)|, elements]``.

    ``f(a)`` are the teacher-forced one-step predictions of every transition of the clips, ``f(0)`` the
    same with every action zeroed, ``z'`` the true next latents and ``z`` the current ones.
    """
    pred = model.forward_clip(z, states, actions)  # {v: [B, T-1, P, D]}
    still = model.forward_clip(z, states, torch.zeros_like(actions))
    out = {}
    for v in model.views:
        nxt, cur = z[v][:, 1:].float(), z[v][:, :-1].float()
        out[v] = torch.tensor(
            [
                float((pred[v].float() - nxt).abs().sum()),
                float((cur - nxt).abs().sum()),
                float((pred[v].float() - still[v].float()).abs().sum()),
                float(nxt.numel()),
            ],
            dtype=torch.float64,
        )
    return out


def proxy_ratios(sums) -> dict[str, float]:
    """The planning proxy from :func:`proxy_sums`: ``error_over_copy`` (one-step error over the error of
    predicting no change; < 1 beats copying) and ``action_over_world`` (how far the prediction moves with
    the action over how far the latents really move; ~1 when the action explains the change)."""
    err, copy, moved = float(sums[0]), float(sums[1]), float(sums[2])
    return {
        "error_over_copy": err / copy if copy > 0 else float("nan"),
        "action_over_world": moved / copy if copy > 0 else float("nan"),
    }


def val_rollout_steps(cfg) -> int:
    """Steps of the open-loop rollouts each validation scores: ``train.val_rollout_steps``, at most a clip's
    ``data.frames - 1`` (all of them when unset)."""
    return min(cfg.train.val_rollout_steps or cfg.data.frames - 1, cfg.data.frames - 1)


@torch.no_grad()
def validate(
    model: nn.Module,
    val_ds,
    indices: list[int],
    *,
    encoder,
    env: dist.DistEnv,
    micro_batch: int,
    rollout_steps: int,
    amp: str,
) -> dict[str, float]:
    """Loss terms and per-view L1 of ``rollout_steps``-step open-loop rollouts on held-out clips.

    ``indices`` are split over ranks (``indices[rank::world]``); sums are all-reduced so every rank returns
    the same means over all of them.
    """
    model.eval()
    mine = indices[env.rank :: env.world_size]
    keys = [f"{v}/{t}" for v in model.views for t in ("tf", "ar")] + [f"{v}/rollout_l1" for v in model.views]
    sums = torch.zeros(len(keys) + 2, dtype=torch.float64)  # terms..., total, count
    proxy = torch.zeros(len(model.views), 4, dtype=torch.float64)  # per view: the sums of proxy_sums
    for start in range(0, len(mine), micro_batch):
        batch = collate_clips([val_ds[i] for i in mine[start : start + micro_batch]])
        feats, states, actions = clip_features(batch, encoder, model.views, env.device)
        B = states.shape[0]
        with autocast_context(amp, env.device):
            z = model.latents(feats)  # {view: [B, T, P, D]}
            total, terms = model.loss(z, states, actions)
            z0 = {v: z[v][:, 0] for v in model.views}  # [B, P, D]
            pred = model.rollout(z0, states[:, 0], actions[:, :rollout_steps])  # {view: [B, K, P, D]}
        vals = [float(terms[k]) for k in keys[: 2 * len(model.views)]]
        vals += [float((pred[v].float() - z[v][:, 1 : rollout_steps + 1].float()).abs().mean()) for v in model.views]
        sums += torch.tensor([x * B for x in vals] + [float(total) * B, B], dtype=torch.float64)
        with autocast_context(amp, env.device):
            ps = proxy_sums(model, z, states, actions)
        proxy += torch.stack([ps[v] for v in model.views])
    dist.all_reduce_sum(sums, env)
    dist.all_reduce_sum(proxy, env)
    model.train()
    count = max(float(sums[-1]), 1.0)
    out = {k: float(s) / count for k, s in zip(keys, sums[:-2])}
    for v, row in zip(model.views, proxy.tolist()):
        out.update({f"{v}/{k}": r for k, r in proxy_ratios(row).items()})
    out["loss"] = float(sums[-2]) / count
    out["clips"] = int(sums[-1])
    return out


def train(
    cfg,
    out_dir: str | Path,
    *,
    sources=None,
    cache_dir: str | Path | None = None,
    max_steps: int | None = None,
    resume: bool = False,
    device: str | None = None,
    progress: bool = True,
) -> dict:
    """Train ``cfg``'s world model; write checkpoints and logs to ``out_dir``; return the summary dict.

    Args:
        cfg: the experiment :class:`duetwm.config.Config`.
        out_dir: run directory (config, ``metrics.jsonl``, ``tb/``, ``checkpoints/``, ``summary.json``).
        sources: optional list of ``duetwm.data.config.SourceConfig`` (or ``"FORMAT:ROOT"`` strings)
            replacing ``cfg.data.sources``.
        cache_dir: a feature cache written by ``duet encode`` for this encoder; frames are then read
            from it instead of being encoded on the fly (the encoder is only built to check it).
        max_steps: stop after this many optimiser steps (in total, counting resumed ones); the LR
            schedule still follows ``cfg.train.steps``.
        resume: continue from the newest checkpoint in ``out_dir`` (exactly: same data, optimiser, schedule;
            the loop draws from no global random generator, so there is no RNG state to restore).
        device: ``None``/``auto`` (CUDA if available), ``cpu``, ``cuda``, ``cuda:1``...
        progress: show a tqdm progress bar on rank 0.
    """
    from duetwm.config import Config
    from duetwm.train.batches import apply_sources

    if not isinstance(cfg, Config):
        raise TypeError(f"train() needs a duetwm.config.Config, got {type(cfg).__name__}")
    if max_steps is not None and int(max_steps) < 1:
        raise ConfigError(f"--max-steps / max_steps = {max_steps}: must be >= 1")
    if sources is not None:
        cfg = apply_sources(cfg, sources)
    env = dist.setup(device)
    try:
        # rank 0 writes the run directory; a second training into it would interleave checkpoints and logs
        held = exclusive_dir(out_dir, "a training") if env.is_main else contextlib.nullcontext()
        with held, Preemption() as preempt:
            return _train(
                cfg,
                Path(out_dir),
                env,
                cache_dir=cache_dir,
                max_steps=max_steps,
                resume=resume,
                progress=progress,
                preempt=preempt,
            )
    finally:
        dist.teardown(env)


class LossWindow:
    """Loss / gradient-norm sums over the steps since the last log line, and the non-finite counters.

    ``add`` records a good step (its terms, total and grad norm), ``skip`` a non-finite one; ``flush``
    averages the window over its good steps and all ranks (a collective) and starts a new one.
    """

    def __init__(self, term_keys: list[str], nonfinite_total: int = 0):
        self.term_keys, self.good, self.steps, self.t0 = term_keys, 0, 0, time.perf_counter()
        self.sums = torch.zeros(len(term_keys) + 2, dtype=torch.float64)  # terms..., total, grad_norm
        self.consecutive_nonfinite, self.nonfinite_total = 0, nonfinite_total

    def add(self, step_vals: torch.Tensor) -> None:
        self.sums += step_vals
        self.good, self.steps, self.consecutive_nonfinite = self.good + 1, self.steps + 1, 0

    def skip(self) -> None:
        self.steps += 1
        self.consecutive_nonfinite += 1
        self.nonfinite_total += 1

    def flush(self, env: dist.DistEnv, batch_size: int) -> dict[str, float]:
        dist.all_reduce_sum(self.sums, env)  # the window is per rank: average over ranks and good steps
        means = (self.sums / (self.good * env.world_size)).tolist() if self.good else [float("nan")] * len(self.sums)
        out = dict(zip([f"loss/{k}" for k in self.term_keys] + ["loss/total", "grad_norm"], means))
        out["clips_per_s"] = self.steps * batch_size / max(time.perf_counter() - self.t0, 1e-9)
        self.sums.zero_()
        self.good, self.steps, self.t0 = 0, 0, time.perf_counter()
        return out


def _encoder_and_data(cfg, env: dist.DistEnv, cache_dir):
    """The frozen encoder (``None`` when its features come from ``cache_dir``), its description, the
    fingerprints a resumed checkpoint may carry, its FLOPs per image, the feature cache, and the train / held-out clip datasets with the sources' weights."""
    from duetwm.encoders.build import build_encoder
    from duetwm.train.cache import FeatureCache

    encoder = build_encoder(cfg.encoder, device=env.device)
    enc_info = {
        "encoder_fingerprint": encoder.fingerprint(),
        "enc_dim": int(encoder.dim),
        "patch_grid": list(encoder.patch_grid),
        "image_size": int(encoder.image_size),
    }
    accepted = encoder.accepted_fingerprints()  # its fingerprint and the older, dtype-hashing forms
    enc_flops = encoder_flops_per_image(encoder)
    cache = None
    if cache_dir is not None:
        cache = FeatureCache(cache_dir)
        cache.check_matches(encoder, cfg.data.resize)
        encoder = None  # features come from the cache; free the backbone's memory
        if env.device.type == "cuda":
            torch.cuda.empty_cache()
    train_ds, val_ds, weights = build_clip_datasets(cfg, image_size=enc_info["image_size"], load_images=cache is None)
    if cache is not None:
        for ds in (train_ds, val_ds):  # fail now, not at the first batch that needs a missing frame
            if ds is not None:
                cache.check_covers(sorted(ds.usable_rows().items()))
        train_ds = CachedClips(train_ds, cache, cfg.model.views)
        val_ds = CachedClips(val_ds, cache, cfg.model.views) if val_ds is not None else None
    return encoder, enc_info, accepted, enc_flops, cache, train_ds, val_ds, weights


def _backward(
    ddp_model,
    loader_iter,
    encoder,
    views,
    term_keys,
    env: dist.DistEnv,
    accum: int,
    amp: str,
    clip_groups,
    grad_clip: float,
) -> torch.Tensor:
    """Forward/backward over ``accum`` micro-batches (DDP syncs gradients on the last one) and gradient
    clipping; returns ``[terms..., total, grad_norm]`` on the CPU (one host sync per step)."""
    micro_terms = torch.zeros(len(term_keys) + 1, device=env.device)  # stays on device: no sync
    for micro in range(accum):
        feats, states, actions = clip_features(next(loader_iter), encoder, views, env.device)
        sync = micro == accum - 1 or not env.distributed
        with contextlib.nullcontext() if sync else ddp_model.no_sync():
            with autocast_context(amp, env.device):
                total, terms = ddp_model(feats, states, actions)
            (total / accum).backward()
        micro_terms += torch.stack([terms[k].float() for k in term_keys] + [total.detach().float()]) / accum
    max_norm = grad_clip if grad_clip > 0 else float("inf")
    norm = torch.stack([torch.nn.utils.clip_grad_norm_(g, max_norm) for g in clip_groups]).norm()
    return torch.cat([micro_terms, norm.detach().float().reshape(1)]).double().cpu()


def _train(cfg, run_dir: Path, env: dist.DistEnv, *, cache_dir, max_steps, resume, progress, preempt) -> dict:
    from duetwm.models.world_model import build_world_model

    tcfg, world, accum = cfg.train, env.world_size, cfg.train.grad_accum
    last_step = tcfg.steps if max_steps is None else min(max_steps, tcfg.steps)
    micro_batch = micro_batch_size(tcfg.batch_size, accum, world)
    if env.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(tcfg.seed)
    encoder, enc_info, accepted, enc_flops, cache, train_ds, val_ds, weights = _encoder_and_data(cfg, env, cache_dir)
    val_idx = val_indices(val_ds, tcfg.val_clips, tcfg.seed)
    K_val = val_rollout_steps(cfg)

    # --- model, optimiser, schedule, sampler (then the state of a resumed run) -----------------------
    torch.manual_seed(tcfg.seed)
    model = build_world_model(cfg.model, enc_dim=enc_info["enc_dim"], patch_grid=tuple(enc_info["patch_grid"]))
    if tcfg.init_heads_from:
        from duetwm.train.import_vjepa2 import init_heads_from_vjepa2_ac

        init_heads_from_vjepa2_ac(model, tcfg.init_heads_from)
    model.to(env.device).train()
    optimizer = model.configure_optimizer(weight_decay=tcfg.weight_decay, lr=tcfg.lr, betas=tuple(tcfg.betas))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, Schedule.from_config(tcfg))
    n_params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    clip_groups = model.clip_groups()  # the global norm, or each head's (the independent baseline)
    # FLOPs: forward + backward of the world model ~ 3x its forward; the encoder runs forward only,
    # and only when features are not cached.
    model_flops_step = 3 * int(model.flops_per_clip(cfg.data.frames)) * tcfg.batch_size
    enc_flops_step = 0 if cache is not None else enc_flops * len(model.views) * cfg.data.frames * tcfg.batch_size
    flops_step = model_flops_step + enc_flops_step
    sampler = StepBatchSampler(
        len(train_ds), tcfg.batch_size, accum, rank=env.rank, world_size=world, seed=cfg.data.seed, weights=weights
    )
    counters = {"step": 0, "flops_done": 0.0, "nonfinite_total": 0, "resumed_from": None}
    if resume:
        counters = resume_checkpoint(
            run_dir,
            model=model,
            optimizer=optimizer,
            scheduler=scheduler,
            sampler=sampler,
            model_cfg=cfg.model,
            accepted_fingerprints=accepted,
        )
    start_step, flops_done = counters["step"], counters["flops_done"]
    sampler.start_step = start_step

    ddp_model: nn.Module = LossModule(model)
    if env.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp_model = DDP(ddp_model, device_ids=[env.device.index] if env.device.type == "cuda" else None)
    loader = DataLoader(
        EpochItems(train_ds),
        batch_sampler=sampler,
        num_workers=cfg.data.num_workers,
        collate_fn=collate_clips,
        pin_memory=env.device.type == "cuda",
        persistent_workers=cfg.data.num_workers > 0,
    )

    # --- logging --------------------------------------------------------------------------------------
    logger = RunLogger(run_dir, enabled=env.is_main, resume_step=start_step if resume else None, cfg=cfg)
    if env.is_main:
        write_text(run_dir / "config.yaml", cfg.to_yaml())
        if env.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(env.device)
    if env.is_main and progress:
        tqdm.write(
            f"duet train: {n_params / 1e6:.2f}M trainable parameters, {world} process(es), global batch "
            f"{tcfg.batch_size} = {world} x {accum} x {micro_batch}, {flops_step:.3g} FLOPs/step "
            f"({'cached features' if cache is not None else 'encoding on the fly'})",
            file=sys.stderr,
        )
    term_keys = [f"{v}/{t}" for v in model.views for t in ("tf", "ar")]
    stats = LossWindow(term_keys, counters["nonfinite_total"])

    def save(step: int) -> Path | None:
        path = None
        if env.is_main:
            state = {
                "step": step,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "sampler": sampler.state_dict(step),
                "flops_done": flops_done,
                "nonfinite_total": stats.nonfinite_total,
            }
            path = save_checkpoint(
                run_dir,
                step,
                model_state=trainable_state_dict(model),
                state=state,
                config_yaml=cfg.to_yaml(),
                meta={**enc_info, "world_size": world},
                keep_last=tcfg.keep_last,
            )
        dist.barrier(env)
        return path

    def validate_now() -> dict[str, float]:
        return validate(
            model, val_ds, val_idx, encoder=encoder, env=env, micro_batch=micro_batch, rollout_steps=K_val, amp=tcfg.amp
        )

    # --- the loop -----------------------------------------------------------------------------------
    last_train, last_val, t_start, data_iter = {}, {}, time.perf_counter(), iter(loader)
    bar = tqdm(
        total=last_step,
        initial=start_step,
        desc="train",
        unit="step",
        dynamic_ncols=True,
        disable=not (env.is_main and progress),
    )
    step = start_step
    try:
        while step < last_step and not preempt.requested(env):
            step_vals = _backward(
                ddp_model, data_iter, encoder, model.views, term_keys, env, accum, tcfg.amp, clip_groups, tcfg.grad_clip
            )  # [terms..., total, grad_norm]
            lr = scheduler.get_last_lr()[0]
            if _all_finite(step_vals, env):
                optimizer.step()
                stats.add(step_vals)
            else:
                stats.skip()
                _report_nonfinite(stats, step + 1, step_vals, logger, env, tcfg.max_nonfinite, run_dir)
            optimizer.zero_grad(set_to_none=True)
            scheduler.step()
            step += 1
            flops_done += flops_step
            bar.update(1)
            if step % tcfg.log_every == 0 or step == last_step:
                last_train = {
                    **stats.flush(env, tcfg.batch_size),
                    "lr": lr,
                    "flops/step": flops_step,
                    "flops/total": flops_done,
                    "nonfinite_total": stats.nonfinite_total,
                    **peak_memory_gb(env.device),
                }
                logger.log("train", step, last_train)
                bar.set_postfix(loss=f"{last_train['loss/total']:.4f}", lr=f"{lr:.2e}")
            if val_idx and (step % tcfg.val_every == 0 or step == last_step):
                last_val = validate_now()
                logger.log("val", step, last_val)
            if step % tcfg.ckpt_every == 0 or step == last_step:
                save(step)
        if step < last_step and step > start_step and step % tcfg.ckpt_every != 0:  # preempted: keep this step
            save(step)
    finally:
        bar.close()
        logger.close()

    wall = time.perf_counter() - t_start
    summary = {
        "name": cfg.name,
        "run_dir": str(run_dir),
        "variant": cfg.model.variant,
        "views": list(model.views),
        "steps": step,
        "start_step": start_step,
        "total_steps": tcfg.steps,
        "resumed_from": counters["resumed_from"],
        "preempted": preempt.signal_name if step < last_step else None,
        "world_size": world,
        "global_batch": tcfg.batch_size,
        "grad_accum": accum,
        "micro_batch": micro_batch,
        "device": str(env.device),
        "cache": str(cache_dir) if cache_dir is not None else None,
        "params_trainable": n_params,
        "train_clips": len(train_ds),
        "val_clips": len(val_idx),
        "model_flops_per_step": model_flops_step,
        "encoder_flops_per_step": enc_flops_step,
        "flops_per_step": flops_step,
        "total_flops": flops_done,
        "paper_config_flops": PAPER_TRAIN_FLOPS,
        "wall_s": wall,
        "clips_per_s": (step - start_step) * tcfg.batch_size / max(wall, 1e-9),
        "nonfinite_total": stats.nonfinite_total,
        "train": last_train,
        "val": last_val,
        "checkpoint": str(ckpt_path) if env.is_main and (ckpt_path := latest_checkpoint(run_dir)) else None,
        **peak_memory_gb(env.device),
        "encoder": enc_info,
    }
    if env.is_main:
        write_json(run_dir / "summary.json", summary)
    return summary


def _all_finite(step_vals: torch.Tensor, env: dist.DistEnv) -> bool:
    """Whether every rank's loss and gradient norm are finite: all ranks take the same decision (skip the
    update if any rank saw a non-finite value)."""
    bad = torch.tensor([0.0 if bool(torch.isfinite(step_vals).all()) else 1.0])
    dist.all_reduce_sum(bad, env)
    return bad.item() == 0


def _report_nonfinite(
    stats: LossWindow,
    step: int,
    step_vals: torch.Tensor,
    logger: RunLogger,
    env: dist.DistEnv,
    max_nonfinite: int,
    run_dir: Path,
) -> None:
    """Log a skipped update; stop the run (:class:`NonFiniteLossError`) after ``max_nonfinite`` in a row."""
    loss, grad_norm, n = float(step_vals[-2]), float(step_vals[-1]), stats.consecutive_nonfinite
    logger.log("nonfinite", step, {"loss": loss, "grad_norm": grad_norm, "consecutive": n})
    if env.is_main:
        tqdm.write(
            f"duet train: step {step}: non-finite loss/gradient (loss {loss}, grad norm {grad_norm}); "
            f"update skipped ({n}/{max_nonfinite} in a row)",
            file=sys.stderr,
        )
    if n >= max_nonfinite:
        good = latest_checkpoint(run_dir)
        raise NonFiniteLossError(
            f"{n} consecutive non-finite losses (train.max_nonfinite={max_nonfinite}) at step {step}; stopped. "
            f"Last good checkpoint: {good if good is not None else 'none yet'} (lower train.lr, check the data, "
            f"or resume with --resume)"
        )
