"""Planning speed: one CEM planning step, optimised vs. a naive reference, measured in one run.

Optimised: all samples and both views through one batched, KV-cached ``model.rollout`` per chunk.
Naive reference: ``model.rollout_naive`` (recomputes every earlier frame at every rollout step, views
one after the other), in chunks of ``--naive-chunk`` samples (default: the same chunks). Both plan from the
same latents with the same seed, so they do the same search.

Prints the speed-up, seconds per planning step, the achieved FLOP rate next to this machine's fp32
matrix-multiply rate measured in the same run, and the FLOPs of one paper-configuration planning
step (DUET-DINO: two 24x1024 heads, 196 patches, N=800, 2 iterations). ``--json`` prints one JSON
object instead (``speedup_vs_naive``, ``seconds_per_step``, ...).

    python benchmarks/plan_speed.py                # cpu-duet preset, random weights, N=128, H=2
    python benchmarks/plan_speed.py --json --samples 64
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from duetwm.config import load_config
from duetwm.models.world_model import build_world_model
from duetwm.plan.cem import CEMPlanner
from duetwm.plan.config import PlanConfig


class NaiveRollout:
    """Planner-facing wrapper whose ``rollout`` is the model's naive reference rollout."""

    def __init__(self, model):
        self.model, self.views = model, model.views
        self.cost_normalization = getattr(model, "cost_normalization", "joint")

    def rollout(self, z0, s0, actions):
        return self.model.rollout_naive(z0, s0, actions)


def matmul_rate(n: int = 1024, repeats: int = 5) -> float:
    """Achieved fp32 matmul FLOP/s on ``n x n`` matrices (best of ``repeats``)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def time_plan(planner, model, z, s, goal, seed, repeats):
    """Best wall time of one planning step over ``repeats`` and the plan (same seed every time)."""
    best, res = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = planner.plan(model, z, s, goal, torch.Generator().manual_seed(seed))
        best = min(best, time.perf_counter() - t0)
    return best, res


def paper_step_flops(horizon: int = 1, samples: int = 800, iterations: int = 2) -> int:
    """FLOPs of one planning step of the paper configuration (counted on the meta device)."""
    cfg = load_config("paper-duet-dino")
    with torch.device("meta"):
        m = build_world_model(cfg.model, enc_dim=1280, patch_grid=(14, 14))
    return samples * iterations * m.flops_per_rollout(horizon)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu-duet", help="model preset (random weights)")
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--horizon", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--chunk-size", type=int, default=256)
    ap.add_argument(
        "--naive-chunk", type=int, default=None, help="samples per naive rollout call (default: --chunk-size)"
    )
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave the default)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_config(args.config)
    # EfficientNet-Lite0 block 10 at 128 px: 8x8 patches of 112 channels (the CPU presets' encoder).
    grid = (cfg.encoder.image_size // 16, cfg.encoder.image_size // 16)
    dim = 112 if cfg.encoder.name == "efficientnet-lite0" else 1280
    model = build_world_model(cfg.model, enc_dim=dim, patch_grid=grid).eval()
    P = grid[0] * grid[1]
    z = {v: torch.randn(P, dim) for v in model.views}
    goal = {v: torch.randn(P, dim) for v in model.views}
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.0, 0.0])
    plan_cfg = PlanConfig(
        samples=args.samples,
        topk=min(16, args.samples),
        iterations=args.iterations,
        horizon=args.horizon,
        chunk_size=args.chunk_size,
        dtype=args.dtype,
    )
    naive_cfg = PlanConfig(
        samples=args.samples,
        topk=min(16, args.samples),
        iterations=args.iterations,
        horizon=args.horizon,
        chunk_size=args.naive_chunk or args.chunk_size,
        dtype=args.dtype,
    )
    rate = matmul_rate()
    with torch.no_grad():
        t_opt, r_opt = time_plan(CEMPlanner(plan_cfg), model, z, s, goal, 0, args.repeats)
        t_naive, r_naive = time_plan(CEMPlanner(naive_cfg), NaiveRollout(model), z, s, goal, 0, args.repeats)
    rollouts = r_opt.info["rollouts"]  # sampled sequences + the zero-action baseline + the final plan
    step_flops = rollouts * model.flops_per_rollout(args.horizon)
    out = {
        "config": args.config,
        "samples": args.samples,
        "horizon": args.horizon,
        "iterations": args.iterations,
        "dtype": args.dtype,
        "threads": torch.get_num_threads(),
        "seconds_per_step": t_opt,
        "seconds_per_step_naive": t_naive,
        "speedup_vs_naive": t_naive / t_opt,
        "plans_match": bool(torch.allclose(r_opt.actions, r_naive.actions, atol=1e-4)),
        "flops_per_step": step_flops,
        "achieved_flops_per_s": step_flops / t_opt,
        "matmul_flops_per_s": rate,
        "fraction_of_matmul_rate": step_flops / t_opt / rate,
        "paper_step_flops_h1": paper_step_flops(1),
        "paper_step_flops_h2": paper_step_flops(2),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"planning step ({args.config}, N={args.samples}, H={args.horizon}, I={args.iterations}, {args.dtype}, "
            f"{out['threads']} threads)"
        )
        print(f"  optimised (KV cache, views batched): {t_opt:.3f} s")
        print(f"  naive (recompute frames, views sequential): {t_naive:.3f} s")
        print(f"  speed-up: {out['speedup_vs_naive']:.2f}x   plans match: {out['plans_match']}")
        print(
            f"  achieved {out['achieved_flops_per_s'] / 1e9:.1f} GFLOP/s of {step_flops / 1e9:.2f} GFLOP; "
            f"matmul on this machine {rate / 1e9:.1f} GFLOP/s ({100 * out['fraction_of_matmul_rate']:.0f}%)"
        )
        print(
            f"  paper configuration (DUET-DINO, N=800, I=2): {out['paper_step_flops_h1'] / 1e12:.0f} TFLOP per step "
            f"at H=1, {out['paper_step_flops_h2'] / 1e12:.0f} TFLOP at H=2"
        )
    return out


if __name__ == "__main__":
    main()
