"""Clips per second decoded by ClipDataset with 0 and 2 DataLoader workers (prints the ratio).

Writes a DROID-raw-format dataset of synthetic trajectories (H.264 MP4s at the chosen size, 15 Hz)
into a temporary folder, indexes it, then times random 8-frame 4-FPS clips resized to the encoder
input. Usage: ``python benchmarks/data_speed.py [--width 640 --height 360 --clips 96 --json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from duetwm.data import testing as T
from duetwm.data.clips import ClipDataset
from duetwm.data.config import IndexConfig
from duetwm.data.index import build_index
from duetwm.data.video import encode_video


def make_dataset(root: Path, episodes: int, rows: int, h: int, w: int) -> None:
    rng = np.random.default_rng(0)
    for e in range(episodes):
        folder = root / f"ep{e:03d}"
        T.write_droid_raw(folder, n=rows, h=32, w=48, video_delta=-1)
        # replace the tiny videos by full-size textured ones (moving noise, so H.264 has real work)
        base = rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8).repeat(8, 0).repeat(8, 1)
        for serial in ("11111111", "22222222", "33333333"):
            frames = np.stack([np.roll(base, 2 * i, axis=1) for i in range(rows - 1)])
            encode_video(folder / "recordings" / "MP4" / f"{serial}.mp4", frames, 15)


def time_loader(ds: ClipDataset, workers: int) -> float:
    """Clips per second over one epoch, after a warm-up epoch (workers started, files opened)."""
    loader = torch.utils.data.DataLoader(ds, batch_size=8, num_workers=workers, persistent_workers=workers > 0)
    for _ in loader:  # warm-up epoch
        pass
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    for batch in loader:
        n += batch["side"].shape[0]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return n / wall, 1000 * cpu / n  # clips/s, main-process CPU ms per clip (all the work when workers=0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--rows", type=int, default=60)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--clips", type=int, default=48)
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        make_dataset(root / "droid", args.episodes, args.rows, args.height, args.width)
        build_index(root / "droid", "droid-raw", out=root / "index.parquet", cfg=IndexConfig(), progress=False)
        results, cpu_ms = {}, {}
        for workers in (0, 2):
            ds = ClipDataset(root / "index.parquet", image_size=args.image_size, samples_per_epoch=args.clips, seed=0)
            results[workers], cpu_ms[workers] = time_loader(ds, workers)
    out = {
        "video": f"{args.width}x{args.height} H.264, 15 Hz",
        "clip": f"8 frames at 4 fps, 2 views, resized to {args.image_size}",
        "clips_per_s_0_workers": results[0],
        "clips_per_s_2_workers": results[2],
        "ratio_2_over_0": results[2] / results[0],
        "cpu_ms_per_clip_0_workers": cpu_ms[0],
        "load_average_1min": os.getloadavg()[0],
    }
    print(f"{out['video']}; {out['clip']}")
    print(
        f"0 workers: {results[0]:.1f} clips/s   2 workers: {results[2]:.1f} clips/s   ratio {out['ratio_2_over_0']:.2f}x"
    )
    print(
        f"CPU per clip (0 workers): {cpu_ms[0]:.0f} ms; machine load average {out['load_average_1min']:.1f} "
        f"on {os.cpu_count()} cores (the ratio needs idle cores to mean anything)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
