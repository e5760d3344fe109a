"""Training throughput: clips per second from the frozen-feature cache vs encoding on the fly.

One run on a small CPU configuration (the ``cpu-duet`` preset: EfficientNet-Lite0 at 128 px, a depth-4
width-128 DUET, 4-frame clips) on a LeRobot v3 dataset written here:

1. ``duet encode`` writes the cache (its time is reported: the one-off cost the cache moves out of training);
2. ``train`` runs the same steps from the cache and, in a fresh process, encoding on the fly.

Each measurement runs in its own process so that peak resident memory is per mode. Prints a table and,
with ``--json``, one JSON object. Numbers depend on the machine; only the ratio measured in one run means
something.

    python benchmarks/train_speed.py [--steps 4] [--batch 8] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _config(data_root: str, steps: int, batch: int):
    from duetwm.config import load_config

    cfg = load_config(
        "cpu-duet",
        overrides={
            "data": {
                "sources": [{"format": "lerobot", "root": data_root}],
                "frames": 4,
                "fps": 7.5,
                "val_fraction": 0.0,
                "num_workers": 0,
            },
            "train": {
                "steps": steps,
                "batch_size": batch,
                "warmup_steps": 1,
                "anneal_steps": 1,
                "log_every": 1,
                "val_every": steps,
                "ckpt_every": steps,
                "val_clips": 0,
            },
        },
    )
    return cfg


def _worker(mode: str, work: Path, steps: int, batch: int) -> dict:
    """Run one measurement in this process and return its numbers."""
    from duetwm.train.cache import encode_dataset
    from duetwm.train.trainer import train

    cfg = _config(str(work / "data"), steps, batch)
    if mode == "encode":
        t0 = time.perf_counter()
        m = encode_dataset(cfg, work / "cache", device="cpu", progress=False)
        return {"encode_s": time.perf_counter() - t0, "frames": m["index"]["frames"]}
    run = work / f"run-{mode}"
    s = train(cfg, run, cache_dir=work / "cache" if mode == "cache" else None, device="cpu", progress=False)
    # per-step throughput from metrics.jsonl, leaving out the first (warm-up) step
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    per_step = [x["clips_per_s"] for x in lines if x["kind"] == "train"][1:]
    clips_per_s = len(per_step) / sum(1.0 / c for c in per_step)  # total clips / total time
    return {
        "clips_per_s": clips_per_s,
        "peak_rss_gb": s["mem/peak_rss_gb"],
        "flops_per_step": s["flops_per_step"],
        "loss": s["train"]["loss/total"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=4, help="optimiser steps per mode (the first is not timed)")
    ap.add_argument("--batch", type=int, default=8, help="clips per step")
    ap.add_argument("--episodes", type=int, default=6, help="episodes in the generated dataset")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--worker", choices=["encode", "cache", "fly"], help=argparse.SUPPRESS)
    ap.add_argument("--work", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.worker:
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        print(json.dumps(_worker(args.worker, Path(args.work), args.steps, args.batch)))
        return 0

    with tempfile.TemporaryDirectory(prefix="duet-train-bench-") as tmp:
        work = Path(tmp)
        from duetwm.data.testing import write_lerobot

        write_lerobot(work / "data", lengths=(40,) * args.episodes, h=96, w=160)  # 16:9-ish frames, squashed

        def run(mode):
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--worker",
                    mode,
                    "--work",
                    str(work),
                    "--steps",
                    str(args.steps),
                    "--batch",
                    str(args.batch),
                ]
                + (["--threads", str(args.threads)] if args.threads else []),
                check=True,
                capture_output=True,
                text=True,
            )
            return json.loads(out.stdout.strip().splitlines()[-1])

        enc = run("encode")
        cache = run("cache")
        fly = run("fly")
    result = {
        "config": "cpu-duet (efficientnet-lite0 128 px, depth 4 x width 128, 4-frame clips)",
        "steps": args.steps,
        "batch": args.batch,
        "threads": args.threads or "default",
        "encode_s": enc["encode_s"],
        "cache_frames": enc["frames"],
        "cache_clips_per_s": cache["clips_per_s"],
        "fly_clips_per_s": fly["clips_per_s"],
        "speedup_cache_vs_fly": cache["clips_per_s"] / fly["clips_per_s"],
        "cache_peak_rss_gb": cache["peak_rss_gb"],
        "fly_peak_rss_gb": fly["peak_rss_gb"],
        "cache_flops_per_step": cache["flops_per_step"],
        "fly_flops_per_step": fly["flops_per_step"],
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"training throughput, {result['config']}, batch {args.batch}, {args.steps} steps (CPU)")
        print(f"  {'mode':<18}{'clips/s':>10}{'peak RSS GB':>14}{'FLOPs/step':>14}")
        print(
            f"  {'feature cache':<18}{cache['clips_per_s']:>10.2f}{cache['peak_rss_gb']:>14.2f}"
            f"{cache['flops_per_step']:>14.3g}"
        )
        print(
            f"  {'encode on the fly':<18}{fly['clips_per_s']:>10.2f}{fly['peak_rss_gb']:>14.2f}"
            f"{fly['flops_per_step']:>14.3g}"
        )
        print(
            f"  cache / on-the-fly throughput ratio: {result['speedup_cache_vs_fly']:.2f}x "
            f"(one-off duet encode of {enc['frames']} frames x 2 views: {enc['encode_s']:.1f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
