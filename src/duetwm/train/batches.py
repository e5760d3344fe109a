"""From datasets to model inputs: clip datasets for training / validation, cached features, collation.

A training item is the data package's clip (``duetwm.data.ClipDataset``): images of both views, states,
actions, the episode id and rows. With a feature cache the clip is built with ``load_images=False`` and
its frames' encoder features are read from the cache instead (``CachedClips``), so the model sees the same
raw features either way and ``model.latents`` maps both into model space.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import torch
from torch.utils.data import Dataset, default_collate

from duetwm.core import VIEWS
from duetwm.errors import ConfigError


def apply_sources(cfg, sources):
    """A copy of ``cfg`` whose ``data.sources`` are ``sources`` (``[FORMAT:]PATH`` strings or SourceConfigs)."""
    from duetwm.data.sources import parse_source

    parsed = [parse_source(s, what="--data") for s in sources]
    if not parsed:
        raise ConfigError("no data sources given")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, sources=parsed))


class EpochDataset(Protocol):
    """A map-style dataset whose items depend on the epoch (``duetwm.data.clips.ClipDataset``: a mixture draws
    each item from ``(seed, epoch, i)``)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> dict: ...

    def set_epoch(self, epoch: int) -> None: ...


class CachedClips(Dataset):
    """A ``load_images=False`` clip dataset whose items get ``"feats": {view: [T, P, D]}`` from a cache."""

    def __init__(self, clips: EpochDataset, cache, views=VIEWS):
        self.clips, self.cache, self.views = clips, cache, tuple(views)

    def __len__(self) -> int:
        return len(self.clips)

    def set_epoch(self, epoch: int) -> None:
        self.clips.set_epoch(epoch)

    def __getitem__(self, i: int) -> dict:
        item = dict(self.clips[i])
        item["feats"] = self.cache.features(item["episode_id"], np.asarray(item["rows"]), self.views)
        return item


def collate_clips(items: list[dict]) -> dict:
    """Stack clip items into a batch (``episode_id`` becomes a list of strings)."""
    return default_collate(items)


def clip_features(batch: dict, encoder, views, device: torch.device):
    """``(feats {view: [B, T, P, D]} float32, states [B, T, 7], actions [B, T-1, 7])`` on ``device``.

    Cached features are upcast from the cache dtype; otherwise ``encoder`` encodes the batch's images
    ``[B, T, 3, S, S]`` of each view (under ``inference_mode``, frozen).
    """
    states = torch.as_tensor(batch["states"]).to(device, torch.float32, non_blocking=True)
    actions = torch.as_tensor(batch["actions"]).to(device, torch.float32, non_blocking=True)
    feats = {}
    for v in views:
        if "feats" in batch:
            feats[v] = batch["feats"][v].to(device, non_blocking=True).float()
        else:
            if encoder is None:
                raise ConfigError(
                    "clips carry no images and no cached features: build the dataset with "
                    "load_images=True or pass a feature cache"
                )
            images = torch.as_tensor(batch[v])  # [B, T, 3, S, S] uint8
            B, T = images.shape[:2]
            z = encoder.encode(images.flatten(0, 1))  # [B*T, P, D]
            feats[v] = z.view(B, T, *z.shape[1:]).clone()  # clone: leave inference mode for autograd
    return feats, states, actions


def val_indices(val_ds, n: int, seed: int) -> list[int]:
    """A fixed, seeded choice of ``n`` held-out clips (the same at every validation and on every rank)."""
    if val_ds is None or len(val_ds) == 0 or n == 0:
        return []
    order = np.random.default_rng([seed, 7]).permutation(len(val_ds))
    return sorted(order[:n].tolist())


def build_clip_datasets(cfg, image_size: int, load_images: bool = True):
    """``(train_ds, val_ds, weights)``: clips of the training episodes and of the held-out ones.

    Episodes go to validation by a hash of their id (``data.val_fraction``, ``duetwm.data.split_of``);
    ``val_ds`` is ``None`` when no held-out episode has a clip. A mixture's weights are applied inside
    the dataset (each item is a weighted draw), so ``weights`` is ``None`` here.
    """
    from duetwm.data.clips import ClipDataset
    from duetwm.errors import DataError

    train = ClipDataset.from_config(cfg.data, image_size=image_size, split="train", load_images=load_images)
    val = None
    if cfg.data.val_fraction > 0 and cfg.train.val_clips > 0:
        try:
            val = ClipDataset.from_config(cfg.data, image_size=image_size, split="val", load_images=load_images)
        except DataError as e:
            if "no clips" not in str(e):
                raise
    return train, val, None


def build_frame_reader(cfg, image_size: int):
    """Frames for the feature cache: every episode of every source (training and held out).

    The returned dataset has ``usable_rows() -> {episode_id: rows}`` and
    ``read_frames(episode_id, rows) -> {view: uint8 [n, 3, S, S]}``, resized exactly as the clips are.
    """
    from duetwm.data.clips import ClipDataset

    return ClipDataset.from_config(cfg.data, image_size=image_size, split="all", load_images=True)


class EpochItems(Dataset):
    """Decodes the sampler's stream ids ``epoch * len(ds) + i`` into ``ds[i]`` at that epoch.

    A mixture ``ClipDataset`` draws which clip item ``i`` is from ``(seed, epoch, i)``; setting the epoch
    per item (instead of per epoch in the main process) keeps DataLoader workers in step.
    """

    def __init__(self, ds: EpochDataset):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, j: int) -> dict:
        epoch, i = divmod(int(j), len(self.ds))
        self.ds.set_epoch(epoch)
        return self.ds[i]
