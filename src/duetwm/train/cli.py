"""``duet train`` and ``duet encode`` (also ``python -m duetwm.train``, e.g. under ``torchrun``)."""

from __future__ import annotations

import argparse
import json
import sys

from duetwm.config import add_command, add_set_argument


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="YAML file or preset name (e.g. cpu-duet, paper-duet-dino)")
    p.add_argument(
        "--data",
        action="append",
        default=None,
        metavar="[FORMAT:]PATH",
        help="dataset replacing the config's data.sources (repeatable; FORMAT is droid-raw, "
        "droid-rlds, lerobot or roboarena, detected from the files when left out)",
    )
    p.add_argument("--device", default=None, help="auto (default: CUDA if available), cpu, cuda, cuda:1")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_set_argument(p)


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--cache", default=None, metavar="CACHE_DIR", help="frozen-feature cache written by duet encode")
    p.add_argument("--out", default=None, metavar="RUN_DIR", help="run directory (default: runs/<config name>)")
    p.add_argument(
        "--max-steps",
        type=int,
        default=None,
        metavar="N",
        help="stop after N optimiser steps (same LR schedule as the full run)",
    )
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in RUN_DIR")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run_train)


def add_encode_arguments(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--out", required=True, metavar="CACHE_DIR", help="cache directory (resumed if it exists)")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.set_defaults(func=run_encode)


def add_parser(subparsers) -> None:
    """Add ``duet encode`` and ``duet train`` to the ``duet`` command."""
    add_encode_arguments(
        add_command(
            subparsers,
            "encode",
            help="encode every usable frame with the frozen encoder into a feature cache",
            description="Write the frozen-feature cache of a config's data (resumable, shards over torchrun ranks).",
        )
    )
    add_train_arguments(
        add_command(
            subparsers,
            "train",
            help="train a world model (single process or torchrun / DDP)",
            description="Train a world model; checkpoints, metrics.jsonl, TensorBoard and summary.json go to --out.",
        )
    )


def _config(args):
    """The config of ``--config`` with the ``--set`` overrides applied (validated by the strict loader)."""
    from duetwm.config import load_config, parse_overrides

    return load_config(args.config, overrides=parse_overrides(args.overrides))


def run_train(args) -> int:
    from pathlib import Path

    from duetwm.doctor import warn_if_cores_busy
    from duetwm.train.dist import resolve_device
    from duetwm.train.trainer import train

    cfg = _config(args)
    warn_if_cores_busy("duet train", resolve_device(args.device))
    out = Path(args.out) if args.out else Path("runs") / cfg.name
    s = train(
        cfg,
        out,
        sources=args.data,
        cache_dir=args.cache,
        max_steps=args.max_steps,
        resume=args.resume,
        device=args.device,
        progress=not args.no_progress,
    )
    if s["preempted"]:
        from duetwm.errors import REQUEUE_EXIT_CODE

        if s.get("checkpoint") is not None:  # rank 0
            print(
                f"duet train: {s['preempted']} at step {s['steps']}/{s['total_steps']}: checkpoint {s['checkpoint']}; "
                f"exit {REQUEUE_EXIT_CODE} (requeue me; --resume continues from it)",
                file=sys.stderr,
            )
        return REQUEUE_EXIT_CODE
    if s.get("checkpoint") is None:  # not rank 0
        return 0
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        val = s["val"].get("loss")
        resumed = f" (resumed at step {s['start_step']})" if s["start_step"] else ""
        print(
            f"trained to step {s['steps']}/{s['total_steps']}{resumed} in {s['wall_s']:.1f} s, "
            f"{s['clips_per_s']:.1f} clips/s; train loss {s['train'].get('loss/total', float('nan')):.4f}"
            + (f", val loss {val:.4f}" if val is not None else "")
            + f"; {s['total_flops']:.3g} FLOPs ({s['flops_per_step']:.3g}/step)"
        )
        print(f"checkpoint: {s['checkpoint']}\nsummary: {out / 'summary.json'}")
    return 0


def run_encode(args) -> int:
    from pathlib import Path

    from duetwm.core import write_text
    from duetwm.train.cache import encode_dataset

    cfg = _config(args)
    m = encode_dataset(cfg, args.out, sources=args.data, device=args.device, progress=not args.no_progress)
    write_text(Path(args.out) / "config.yaml", cfg.to_yaml())  # the resolved config, --set overrides included
    if args.json:
        print(json.dumps(m, indent=2))
    else:
        print(
            f"cache {args.out}: {m['index']['frames']} frames x {len(m['views'])} views of "
            f"{m['index']['episodes']} episodes in {m['num_shards']} shards ({m['dtype']}), "
            f"encoder {m['encoder']['fingerprint']}"
        )
    return 0
