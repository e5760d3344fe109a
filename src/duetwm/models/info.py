"""``duet info --config CONFIG [--json]``: sizes and compute of a configuration, without real weights.

The world model is built on the meta device (shapes only, nothing allocated); the encoder is described
by ``duetwm.encoders.describe_encoder`` (also without weights). Printed: parameters per component,
trainable vs frozen, tokens per frame, forward FLOPs of one predictor step per sample and per view,
and forward FLOPs of one training clip.
"""

from __future__ import annotations

import json

from duetwm.config import add_command


def model_info(cfg) -> dict:
    """The numbers ``duet info`` prints, for a loaded :class:`duetwm.config.Config`."""
    import torch

    from duetwm.encoders.build import describe_encoder
    from duetwm.models.world_model import build_world_model

    enc = describe_encoder(cfg.encoder)
    grid = tuple(int(g) for g in enc["patch_grid"])
    with torch.device("meta"):
        model = build_world_model(cfg.model, int(enc["dim"]), grid)
    params = {"encoder": int(enc["params"]), **model.param_counts()}
    trainable = sum(p.numel() for p in model.parameters())
    flops_step = model.flops_per_step(context_frames=1)
    return {
        "config": cfg.name,
        "variant": cfg.model.variant,
        "views": list(model.views),
        "encoder": {
            "name": enc["name"],
            "dim": int(enc["dim"]),
            "patch_grid": list(grid),
            "image_size": int(enc["image_size"]),
        },
        "params": params,
        "trainable_params": int(trainable),
        "frozen_params": int(enc["params"]),
        "tokens_per_frame": model.tokens_per_frame,
        "flops_per_step": flops_step,
        "flops_per_step_all_views": int(sum(flops_step.values())),
        "flops_per_clip_forward": int(model.flops_per_clip(cfg.data.frames)),
        "clip_frames": cfg.data.frames,
        "cost_normalization": model.cost_normalization,
    }


def _fmt(n: float) -> str:
    for unit, scale in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.2f}{unit}"
    return str(int(n))


def format_info(info: dict) -> str:
    """Human-readable table of :func:`model_info`."""
    e = info["encoder"]
    lines = [
        f"config {info['config']}: variant {info['variant']}, views {', '.join(info['views'])}",
        f"encoder {e['name']} at {e['image_size']} px: dim {e['dim']}, patch grid "
        f"{e['patch_grid'][0]}x{e['patch_grid'][1]} (frozen)",
        "",
        f"{'component':<20} {'params':>15}",
        "-" * 36,
    ]
    for name, n in info["params"].items():
        lines.append(f"{name:<20} {n:>15,}")
    lines += [
        "-" * 36,
        f"{'trainable':<20} {info['trainable_params']:>15,}",
        f"{'frozen':<20} {info['frozen_params']:>15,}",
        "",
        f"tokens per frame: {info['tokens_per_frame']} (patches + action + state)",
    ]
    for v, f in info["flops_per_step"].items():
        lines.append(f"forward FLOPs of one predictor step, per sample, {v}: {f:,} ({_fmt(f)})")
    lines.append(
        f"forward FLOPs of the loss on one {info['clip_frames']}-frame clip: "
        f"{info['flops_per_clip_forward']:,} ({_fmt(info['flops_per_clip_forward'])}); x3 with backward"
    )
    lines.append(f"planner cost normalisation: {info['cost_normalization']}")
    return "\n".join(lines)


def run(args) -> int:
    from duetwm.config import load_config

    info = model_info(load_config(args.config))
    print(json.dumps(info) if args.json else format_info(info))
    return 0


def add_parser(subparsers) -> None:
    summary = "parameters, tokens and FLOPs of a configuration (no weights)"
    p = add_command(subparsers, "info", run, help=summary, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="YAML file or preset name (e.g. paper-duet-dino, cpu-duet)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
