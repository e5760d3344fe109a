"""World-model speed on this machine, measured in one run (no thresholds: ratios and rates are printed).

* KV-cached ``rollout`` vs ``rollout_naive`` (recomputes every earlier frame, views one after another)
  for several horizons: the cache is what makes multi-step planning cheap.
* One training step (loss forward + backward + AdamW) of the configuration.

Usage: ``python benchmarks/model_speed.py [--config cpu-duet] [--samples 128] [--horizons 1 2 4] [--json]``
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def best_of(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="cpu-duet")
    ap.add_argument("--samples", type=int, default=128, help="rollout batch (planner samples)")
    ap.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--batch", type=int, default=None, help="training batch (default: the config's)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from duetwm.config import load_config
    from duetwm.encoders.build import describe_encoder
    from duetwm.models.world_model import build_world_model

    cfg = load_config(args.config)
    enc = describe_encoder(cfg.encoder)
    torch.manual_seed(0)
    model = build_world_model(cfg.model, enc["dim"], tuple(enc["patch_grid"])).eval()
    P, D, N = model.num_patches, model.enc_dim, args.samples
    g = torch.Generator().manual_seed(0)
    z0 = {v: torch.randn(N, P, D, generator=g) for v in model.views}
    s0 = torch.zeros(N, 7)
    result = {"config": args.config, "threads": torch.get_num_threads(), "samples": N, "rollout": []}
    lines = [
        f"{args.config}: {sum(p.numel() for p in model.parameters()):,} params, {N} samples, "
        f"{torch.get_num_threads()} threads"
    ]
    for H in args.horizons:
        actions = torch.randn(N, H, 7, generator=g) * 0.02
        with torch.inference_mode():
            fast = best_of(lambda a=actions: model.rollout(z0, s0, a), args.repeats)
            slow = best_of(lambda a=actions: model.rollout_naive(z0, s0, a), args.repeats)
        flops = model.flops_per_rollout(H) * N
        row = {
            "horizon": H,
            "cached_s": fast,
            "naive_s": slow,
            "speedup_vs_naive": slow / fast,
            "gflop": flops / 1e9,
            "cached_gflops_per_s": flops / fast / 1e9,
        }
        result["rollout"].append(row)
        lines.append(
            f"H={H}: cached {fast * 1e3:8.1f} ms, naive {slow * 1e3:8.1f} ms, speed-up {slow / fast:5.2f}x, "
            f"{flops / 1e9:6.1f} GFLOP -> {flops / fast / 1e9:5.1f} GFLOP/s"
        )

    B, T = args.batch or cfg.train.batch_size, cfg.data.frames
    z = {v: torch.randn(B, T, P, D, generator=g) for v in model.views}
    states, actions = torch.randn(B, T, 7, generator=g) * 0.1, torch.randn(B, T - 1, 7, generator=g) * 0.02
    model.train()
    opt = model.configure_optimizer(cfg.train.weight_decay, cfg.train.lr, cfg.train.betas)

    def step():
        loss, _ = model.loss(z, states, actions)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    dt = best_of(step, args.repeats)
    train_flops = 3 * model.flops_per_clip(T) * B
    result["train_step"] = {
        "batch": B,
        "frames": T,
        "seconds": dt,
        "gflop": train_flops / 1e9,
        "gflops_per_s": train_flops / dt / 1e9,
    }
    lines.append(
        f"train step (batch {B}, {T} frames): {dt:.3f} s, {train_flops / 1e9:.1f} GFLOP -> "
        f"{train_flops / dt / 1e9:.1f} GFLOP/s"
    )
    print(json.dumps(result) if args.json else "\n".join(lines))


if __name__ == "__main__":
    main()
