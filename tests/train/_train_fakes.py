"""Stand-in clip data for the trainer tests: deterministic images/states per (episode, row)."""

import zlib

import numpy as np
import torch
from torch.utils.data import Dataset

from duetwm.config import load_config

VIEWS = ("side", "wrist")


def frame(episode_id: str, row: int, view: str, size: int) -> np.ndarray:
    """uint8 [3, S, S]: a smooth pattern that moves with the row (so the encoder sees motion)."""
    seed = zlib.crc32(f"{episode_id}/{view}".encode())
    y, x = np.mgrid[0:size, 0:size] / size
    phase = (seed % 100) / 100.0 + 0.05 * row
    chans = [np.sin(2 * np.pi * (x * (c + 1) + y + phase)) for c in range(3)]
    return ((np.stack(chans) * 0.5 + 0.5) * 255).astype(np.uint8)


def states(episode_id: str, length: int) -> np.ndarray:
    rng = np.random.default_rng(zlib.crc32(episode_id.encode()))
    s = np.cumsum(rng.normal(0, 0.01, (length, 7)), axis=0)
    s[:, 6] = np.clip(s[:, 6] + 0.5, 0, 1)
    return s.astype(np.float32)


class FakeClips(Dataset):
    def __init__(self, episodes, length=24, frames=4, stride=2, size=64, load_images=True):
        self.episodes, self.length, self.frames, self.stride, self.size = list(episodes), length, frames, stride, size
        self.load_images = load_images
        self.items = [(e, s) for e in self.episodes for s in range(length - (frames - 1) * stride)]

    def __len__(self):
        return len(self.items)

    def usable_frames(self):
        span = (self.frames - 1) * self.stride
        return [(e, np.arange(0, self.length - span + span)) for e in self.episodes]

    def __getitem__(self, i):
        e, start = self.items[i]
        rows = start + self.stride * np.arange(self.frames)
        st = states(e, self.length)[rows]
        item = {"states": torch.from_numpy(st), "actions": torch.from_numpy(st[1:] - st[:-1]),
                "episode_id": e, "rows": torch.from_numpy(rows.astype(np.int64))}
        if self.load_images:
            for v in VIEWS:
                item[v] = torch.from_numpy(np.stack([frame(e, int(r), v, self.size) for r in rows]))
        return item


class FakeReader:
    def __init__(self, episodes, size):
        self.ds = FakeClips(episodes, size=size)

    def usable_frames(self):
        return self.ds.usable_frames()

    def frames(self, e, rows):
        eid = self.ds.episodes[e]
        return {v: torch.from_numpy(np.stack([frame(eid, int(r), v, self.ds.size) for r in rows])) for v in VIEWS}


TRAIN_EPISODES, VAL_EPISODES = ["a", "b", "c"], ["v"]


def install(monkeypatch):
    """Route the trainer's and the cache's data access to the stand-ins."""
    from duetwm.train import batches, trainer

    def build(cfg, image_size, load_images=True):
        tr = FakeClips(TRAIN_EPISODES, frames=cfg.data.frames, size=image_size, load_images=load_images)
        va = FakeClips(VAL_EPISODES, frames=cfg.data.frames, size=image_size, load_images=load_images)
        return tr, va, None

    monkeypatch.setattr(trainer, "build_clip_datasets", build)
    monkeypatch.setattr(batches, "build_frame_reader",
                        lambda cfg, image_size: FakeReader(TRAIN_EPISODES + VAL_EPISODES, image_size))


def tiny_config(**train):
    t = {"steps": 10, "batch_size": 4, "lr": 1e-3, "warmup_start_lr": 1e-4, "warmup_steps": 2, "anneal_steps": 3,
         "val_every": 5, "log_every": 2, "ckpt_every": 5, "val_clips": 4, "grad_clip": 1.0, "cache_shard_frames": 16}
    t.update(train)
    return load_config({
        "name": "tiny",
        "encoder": {"name": "efficientnet-lite0", "image_size": 32, "batch_size": 64},
        "model": {"variant": "duet", "depth": 1, "width": 16, "heads": 2, "xattn_depth": 1, "xattn_heads": 4,
                  "max_frames": 8},
        "data": {"sources": [{"format": "lerobot", "root": "unused"}], "frames": 4},
        "train": t,
    })
