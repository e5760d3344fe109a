"""Clips per second decoded by ClipDataset with 0 and 2 DataLoader workers (prints the ratio), the
rate of listing a DROID RLDS dataset's episodes before and after listing by record headers, and the cost
of opening the episodes of a packed LeRobot dataset before and after sharing each video's scan.

Clips: writes a DROID-raw-format dataset of synthetic trajectories (H.264 MP4s at the chosen size, 15 Hz)
into a temporary folder, indexes it, then times random 8-frame 4-FPS clips resized to the encoder input.
RLDS listing: writes a multi-shard DROID RLDS dataset (three 180x320 JPEG cameras per step, textured so
the JPEGs have DROID-like sizes) and lists it as ``duet data inspect`` does, once reading and CRC-checking
every record (before) and once reading only the record headers and seeking past the payloads (after);
prints episodes/s and the bytes read from the files (``/proc/self/io`` ``rchar``), each after a warm-up
pass (page cache warm for both).
Packed LeRobot: writes a LeRobot v3 dataset whose episodes share one data file and one video per camera, as
LeRobot packs DROID, then opens every episode (its frame counts checked, as indexing does) and reads every
episode's states (as a run on a feature cache does). "Before" clears the per-process scan cache before each
episode, which is what every open cost until the scans were shared (one demux of both whole files per
episode); "after" is the code's path (``read_episode``, and ``read_states``, which opens no video at all).
Usage: ``python benchmarks/data_speed.py [--only clips|rlds|packed] [--width 640 --height 360 --clips 96
--json out.json]``.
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


def make_rlds(root: Path, shards: int, episodes: int, steps: int) -> int:
    """``shards`` TFRecord shards of ``episodes`` DROID RLDS episodes each; returns the bytes written."""
    from duetwm.data.video import encode_jpeg

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (180 // 4, 320 // 4, 3), dtype=np.uint8).repeat(4, 0).repeat(4, 1)
    jpegs = [encode_jpeg(np.roll(base, 3 * i, axis=1)) for i in range(steps)]
    feats, _ = T.rlds_example(n=steps, h=180, w=320)
    for key in ("exterior_image_1_left", "exterior_image_2_left", "wrist_image_left"):
        feats[f"steps/observation/{key}"] = (jpegs, "byte")
    for s in range(shards):
        T.write_rlds_shard(root / f"droid_101-train.tfrecord-{s:05d}-of-{shards:05d}", [feats] * episodes)
    return sum(p.stat().st_size for p in root.iterdir())


def _bytes_read() -> int:
    with open("/proc/self/io") as f:
        return int(next(line for line in f if line.startswith("rchar:")).split()[1])


def time_listing(root: Path, method) -> tuple[float, int, int]:
    """Episodes/s and bytes read by one listing pass with ``method(shard)`` (after a warm-up pass)."""
    from duetwm.data.droid import find_rlds_shards

    shards = find_rlds_shards(root)
    for shard in shards:
        sum(1 for _ in method(shard))
    b0, t0 = _bytes_read(), time.perf_counter()
    n = sum(sum(1 for _ in method(shard)) for shard in shards)
    return n / (time.perf_counter() - t0), _bytes_read() - b0, n


def rlds_listing(args) -> dict:
    from duetwm.data.droid import iter_tfrecord, scan_tfrecord

    with tempfile.TemporaryDirectory() as tmp:
        size = make_rlds(Path(tmp), args.shards, args.shard_episodes, args.rlds_steps)
        before = time_listing(Path(tmp), iter_tfrecord)  # every record read and CRC-checked (the old listing)
        after = time_listing(Path(tmp), scan_tfrecord)  # headers only, payloads seeked past
    out = {
        "rlds": f"{args.shards} shards x {args.shard_episodes} episodes x {args.rlds_steps} steps, "
        f"3 JPEG cameras 320x180; {size / 1e6:.1f} MB",
        "episodes": before[2],
        "episodes_per_s_before": before[0],
        "episodes_per_s_after": after[0],
        "bytes_read_before": before[1],
        "bytes_read_after": after[1],
        "speedup": after[0] / before[0],
        "bytes_ratio": before[1] / max(after[1], 1),
    }
    print(out["rlds"])
    print(
        f"listing {out['episodes']} episodes: before {before[0]:.0f} episodes/s, {before[1] / 1e6:.1f} MB read; "
        f"after {after[0]:.0f} episodes/s, {after[1] / 1e3:.1f} kB read; {out['speedup']:.0f}x faster, "
        f"{out['bytes_ratio']:.0f}x fewer bytes"
    )
    return out


def packed_reads(args) -> dict:
    from duetwm.data import video
    from duetwm.data.readers import read_episode, read_states

    lengths = [args.packed_rows] * args.packed_episodes
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        T.write_lerobot(root, lengths=lengths, h=args.packed_height, w=args.packed_width)
        T.pack_lerobot(root, lengths, h=args.packed_height, w=args.packed_width)
        size = sum(p.stat().st_size for p in root.rglob("*.mp4"))

        def timed(fn, clear_each: bool) -> tuple[float, int]:
            video._scan.cache_clear()
            b0, t0 = _bytes_read(), time.perf_counter()
            for e in range(len(lengths)):
                if clear_each:
                    video._scan.cache_clear()
                fn(e)
            return time.perf_counter() - t0, _bytes_read() - b0

        def open_episode(e):
            read_episode(root, "lerobot", episode=e).close()

        def old_states(e):
            with read_episode(root, "lerobot", episode=e) as ep:
                return ep.states

        timed(open_episode, False)  # warm-up: page cache and imports
        opened = {"before": timed(open_episode, True), "after": timed(open_episode, False)}
        states = {
            "before": timed(old_states, True),
            "after": timed(lambda e: read_states(root, "lerobot", episode=e), False),
        }
    E = len(lengths)
    out = {
        "packed": f"{E} episodes x {args.packed_rows} rows in one video per camera "
        f"({args.packed_width}x{args.packed_height}, lossless H.264, {size / 1e6:.1f} MB both)",
        "open_ms_per_episode_before": 1000 * opened["before"][0] / E,
        "open_ms_per_episode_after": 1000 * opened["after"][0] / E,
        "open_bytes_before": opened["before"][1],
        "open_bytes_after": opened["after"][1],
        "states_ms_per_episode_before": 1000 * states["before"][0] / E,
        "states_ms_per_episode_after": 1000 * states["after"][0] / E,
        "states_bytes_before": states["before"][1],
        "states_bytes_after": states["after"][1],
    }
    out["open_speedup"] = out["open_ms_per_episode_before"] / out["open_ms_per_episode_after"]
    out["states_speedup"] = out["states_ms_per_episode_before"] / out["states_ms_per_episode_after"]
    print(out["packed"])
    for what in ("open", "states"):
        print(
            f"{what} every episode: before {out[f'{what}_ms_per_episode_before']:.1f} ms/episode, "
            f"{out[f'{what}_bytes_before'] / 1e6:.1f} MB read; after {out[f'{what}_ms_per_episode_after']:.1f} "
            f"ms/episode, {out[f'{what}_bytes_after'] / 1e6:.1f} MB read; {out[f'{what}_speedup']:.1f}x faster"
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--rows", type=int, default=60)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--clips", type=int, default=48)
    p.add_argument("--json", default=None, help="also write the numbers here")
    p.add_argument("--only", choices=("clips", "rlds", "packed"), default=None, help="run one of the benchmarks")
    p.add_argument("--shards", type=int, default=4, help="RLDS listing: shards")
    p.add_argument("--shard-episodes", type=int, default=8, help="RLDS listing: episodes per shard")
    p.add_argument("--rlds-steps", type=int, default=60, help="RLDS listing: steps per episode")
    p.add_argument("--packed-episodes", type=int, default=60, help="packed LeRobot: episodes")
    p.add_argument("--packed-rows", type=int, default=60, help="packed LeRobot: rows per episode")
    p.add_argument("--packed-width", type=int, default=320, help="packed LeRobot: frame width")
    p.add_argument("--packed-height", type=int, default=192, help="packed LeRobot: frame height")
    args = p.parse_args()
    torch.set_num_threads(1)
    out = {}
    if args.only in (None, "rlds"):
        out["rlds_listing"] = rlds_listing(args)
    if args.only in (None, "packed"):
        out["packed_lerobot"] = packed_reads(args)
    if args.only in (None, "clips"):
        out.update(clip_speed(args))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


def clip_speed(args) -> dict:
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
    return out


if __name__ == "__main__":
    main()
