"""The paper-scale path on one GPU, in one short run: training throughput, planning time, CUDA vs CPU.

Run by ``benchmarks/gpu_check.sh`` (which bounds it to 8 minutes) on a machine with CUDA:

1. **train**: the ``paper-duet-dino`` world model (two 24 x 1024 heads + cross-view blocks on 196 patches
   of 1280) for ``--steps`` optimiser steps from synthetic features, bf16 autocast, SDPA attention,
   fused AdamW; reports clips/s, model TFLOP/s, MFU against the card's dense bf16 peak, peak memory;
2. **plan**: one paper planning step (CEM N=800, top-50, I=2, H=1, both heads, KV-cached rollouts,
   bf16), one step of the `realtime` preset (the serving default) and one of the paper's hardware budget
   (N=500, I=1), eager and (paper and realtime) with
   ``torch.compile`` on the heads (compile time reported apart);
3. **check**: a small model's rollouts on CUDA (fp32 and bf16) against the CPU in fp32, and one
   planning step's chosen actions from the same seed on both.

Prints exactly one JSON line on stdout (progress goes to stderr). ``--dry-run`` runs every stage with
tiny sizes on the CPU (what can be checked without a GPU; it skips ``torch.compile``, whose C++ build
takes minutes on a small CPU).

    python benchmarks/gpu_check.py [--steps 50] [--batch 16] [--dry-run]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace

import torch

# dense bf16 tensor-core peaks (FLOP/s) of the cards these sessions are lent (no sparsity)
PEAKS = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def log(*a):
    print("[gpu_check]", *a, file=sys.stderr, flush=True)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def peak_flops(device, override):
    if override:
        return override * 1e12
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    return next((v for k, v in PEAKS.items() if k in name), None)


def synthetic_clip(B, T, P, D, device, seed=0):
    g = torch.Generator(device="cpu").manual_seed(seed)
    z = {v: torch.randn(B, T, P, D, generator=g).to(device) for v in ("side", "wrist")}
    states = (torch.randn(B, T, 7, generator=g) * 0.3).to(device)
    actions = (torch.randn(B, T - 1, 7, generator=g) * 0.05).to(device)
    return z, states, actions


def bench_train(model_cfg, enc_dim, grid, device, steps, batch, frames, peak):
    from duetwm.models.world_model import build_world_model

    torch.manual_seed(0)
    model = build_world_model(model_cfg, enc_dim, grid).to(device).train()
    opt = model.configure_optimizer(weight_decay=0.04, lr=1e-4)
    P = grid[0] * grid[1]
    batches = [synthetic_clip(batch, frames, P, enc_dim, device, seed=i) for i in range(2)]
    amp = torch.autocast(device.type, dtype=torch.bfloat16)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def step(i):
        z, s, a = batches[i % 2]
        with amp:
            loss, _ = model.loss(z, s, a)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return loss

    warm = min(3, steps)
    for i in range(warm):
        step(i)
    sync(device)
    t0 = time.perf_counter()
    for i in range(steps):
        loss = step(i)
    sync(device)
    dt = time.perf_counter() - t0
    flops = 3 * model.flops_per_clip(frames) * batch * steps
    out = {
        "steps": steps,
        "batch": batch,
        "frames": frames,
        "seconds": dt,
        "clips_per_s": batch * steps / dt,
        "model_tflops_per_s": flops / dt / 1e12,
        "final_loss": loss.item(),
        "params": int(sum(p.numel() for p in model.parameters())),
    }
    out["mfu"] = flops / dt / peak if peak else None
    if device.type == "cuda":
        out["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def bench_plan(model, plan_cfg, P, D, device, repeats, label):
    from duetwm.plan.cem import CEMPlanner

    g = torch.Generator().manual_seed(0)
    z = {v: torch.randn(P, D, generator=g).to(device) for v in model.views}
    goal = {v: torch.randn(P, D, generator=g).to(device) for v in model.views}
    state = torch.zeros(7)
    planner = CEMPlanner(plan_cfg)
    times = []
    for _ in range(repeats + 1):  # the first call warms up (kernels, allocator, compile)
        sync(device)
        t0 = time.perf_counter()
        res = planner.plan(model, z, state, goal, torch.Generator().manual_seed(1))
        sync(device)
        times.append(time.perf_counter() - t0)
    flops = model.flops_per_rollout(plan_cfg.horizon) * (plan_cfg.samples * plan_cfg.iterations + 2)
    best = min(times[1:]) if repeats else times[0]
    log(f"{label}: {best:.3f} s per planning step (first call {times[0]:.2f} s)")
    return {
        "samples": plan_cfg.samples,
        "iterations": plan_cfg.iterations,
        "horizon": plan_cfg.horizon,
        "seconds": best,
        "first_call_seconds": times[0],
        "tflops_per_s": flops / best / 1e12,
        "cost": res.cost,
    }


def compiled(model):
    """The same model with its heads (and cross-view stacks) wrapped in ``torch.compile`` (static shapes)."""
    from duetwm.models.world_model import compile_rollout

    return compile_rollout(model, dynamic=False)


def check_against_cpu(device, small_cfg, enc_dim, grid):
    """Max |CUDA - CPU fp32| of a small model's rollout (fp32 and bf16) and of one planned action."""
    from duetwm.models.world_model import build_world_model
    from duetwm.plan.cem import CEMPlanner
    from duetwm.plan.config import PlanConfig

    torch.manual_seed(0)
    cpu = build_world_model(small_cfg, enc_dim, grid).eval()
    dev = build_world_model(small_cfg, enc_dim, grid)
    dev.load_state_dict(cpu.state_dict())
    dev = dev.to(device).eval()
    P = grid[0] * grid[1]
    g = torch.Generator().manual_seed(3)
    z0 = {v: torch.randn(16, P, enc_dim, generator=g) for v in cpu.views}
    s0, acts = torch.randn(16, 7, generator=g) * 0.3, torch.randn(16, 3, 7, generator=g) * 0.05
    with torch.no_grad():
        ref = cpu.rollout(z0, s0, acts)
        naive = cpu.rollout_naive(z0, s0, acts)
        got32 = dev.rollout({v: z0[v].to(device) for v in z0}, s0.to(device), acts.to(device))
        with torch.autocast(device.type, dtype=torch.bfloat16):
            got16 = dev.rollout({v: z0[v].to(device) for v in z0}, s0.to(device), acts.to(device))
    err = lambda a, b: max(float((a[v].float().cpu() - b[v].float()).abs().max()) for v in b)  # noqa: E731
    plan_cfg = PlanConfig(samples=64, topk=8, iterations=2)
    goal = {v: torch.randn(P, enc_dim, generator=g) for v in cpu.views}
    z1 = {v: z0[v][0] for v in cpu.views}
    a_cpu = CEMPlanner(plan_cfg).plan(cpu, z1, torch.zeros(7), goal, torch.Generator().manual_seed(5)).actions
    a_dev = (
        CEMPlanner(plan_cfg)
        .plan(
            dev,
            {v: z1[v].to(device) for v in z1},
            torch.zeros(7),
            {v: goal[v].to(device) for v in goal},
            torch.Generator().manual_seed(5),
        )
        .actions
    )
    return {
        "kv_cache_vs_naive_cpu": err(ref, naive),
        "rollout_fp32_max_abs": err(got32, ref),
        "rollout_bf16_max_abs": err(got16, ref),
        "rollout_scale": max(float(ref[v].abs().max()) for v in ref),
        "plan_actions_fp32_max_abs": float((a_dev.cpu() - a_cpu).abs().max()),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=50, help="timed training steps (after 3 warm-up steps)")
    ap.add_argument("--batch", type=int, default=16, help="clips per training step on this GPU")
    ap.add_argument("--frames", type=int, default=8, help="frames per clip (paper 8)")
    ap.add_argument("--repeats", type=int, default=2, help="timed planning steps after the warm-up one")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    ap.add_argument(
        "--compile-after-s",
        type=float,
        default=200,
        help="skip the torch.compile variants if the earlier stages took longer (8-minute budget)",
    )
    ap.add_argument("--peak-tflops", type=float, default=None, help="dense bf16 peak for MFU (default: by card)")
    ap.add_argument("--dry-run", action="store_true", help="tiny sizes on the CPU: checks every stage runs")
    args = ap.parse_args(argv)

    from duetwm.config import load_config, plan_preset, plan_preset_fields
    from duetwm.models.world_model import build_world_model
    from duetwm.plan.config import PlanConfig

    t_start = time.perf_counter()
    device = torch.device("cuda" if torch.cuda.is_available() and not args.dry_run else "cpu")
    if device.type != "cuda" and not args.dry_run:
        print(json.dumps({"ok": False, "error": "no CUDA device (use --dry-run to check the stages on the CPU)"}))
        return 1
    torch.backends.cuda.matmul.allow_tf32 = True
    model_cfg = load_config("paper-duet-dino").model  # 2 x (24 x 1024) heads, 2 cross-view blocks per view
    enc_dim, grid = 1280, (14, 14)  # DINOv3 ViT-H+/16 at 224 px
    sim = PlanConfig(dtype="bfloat16", chunk_size=800)
    rt = replace(sim, **plan_preset_fields("realtime"))  # the serving default's search over the paper's std
    rt = replace(rt, chunk_size=rt.samples)
    hw = replace(plan_preset("paper-hardware"), dtype="bfloat16", chunk_size=500)
    steps, batch, repeats = args.steps, args.batch, args.repeats
    if args.dry_run:
        model_cfg = replace(model_cfg, depth=2, width=64, heads=4, xattn_depth=1, xattn_heads=4)
        enc_dim, grid = 32, (4, 4)
        sim, hw = replace(sim, samples=32, topk=4), replace(hw, samples=16, topk=4)
        rt = replace(rt, samples=min(rt.samples, 8), topk=min(rt.topk, 2), chunk_size=min(rt.samples, 8))
        steps, batch, repeats = min(steps, 2), min(batch, 2), min(repeats, 1)
    result = {
        "ok": True,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "dry_run": args.dry_run,
        "torch": torch.__version__,
    }
    peak = peak_flops(device, args.peak_tflops)
    result["peak_bf16_tflops"] = peak / 1e12 if peak else None

    log("train ...")
    try:
        result["train"] = bench_train(model_cfg, enc_dim, grid, device, steps, batch, args.frames, peak)
    except torch.OutOfMemoryError as e:
        result["train"] = {"error": f"out of memory at batch {batch}: {str(e)[:200]}"}
    if device.type == "cuda":
        torch.cuda.empty_cache()

    log("plan ...")
    torch.manual_seed(0)
    model = build_world_model(replace(model_cfg), enc_dim, grid).to(device).eval()
    P = grid[0] * grid[1]
    result["plan"] = {
        "paper_step": bench_plan(model, sim, P, enc_dim, device, repeats, "paper step (eager)"),
        "realtime_step": bench_plan(model, rt, P, enc_dim, device, repeats, "realtime step (eager)"),
        "hardware_step": bench_plan(model, hw, P, enc_dim, device, repeats, "hardware-budget step (eager)"),
    }
    elapsed = time.perf_counter() - t_start
    if args.dry_run:  # inductor's C++ compile of the heads takes many minutes on 2 CPU cores
        result["plan"]["compile_skipped"] = "dry run"
    elif args.no_compile or elapsed > args.compile_after_s:
        result["plan"]["compile_skipped"] = "--no-compile" if args.no_compile else f"{elapsed:.0f} s already spent"
    else:
        try:
            cm = compiled(model)
            result["plan"]["paper_step_compiled"] = bench_plan(
                cm, sim, P, enc_dim, device, repeats, "paper step (compiled)"
            )
            result["plan"]["realtime_step_compiled"] = bench_plan(
                cm, rt, P, enc_dim, device, repeats, "realtime step (compiled)"
            )
            del cm
        except Exception as e:  # a compiler failure is a finding, not a crash of the whole check
            result["plan"]["compile_error"] = f"{type(e).__name__}: {str(e)[:300]}"
    del model
    if device.type == "cuda":
        torch.cuda.empty_cache()

    log("check against the CPU ...")
    small = replace(model_cfg, depth=2, width=64, heads=4, xattn_depth=1, xattn_heads=4)
    result["check"] = check_against_cpu(device, small, 64, (4, 4))
    result["seconds"] = time.perf_counter() - t_start
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
