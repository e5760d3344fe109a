"""Clips on the control clock and the ``ClipDataset`` the trainer reads.

A clip is T frames (default 8) at a target rate (default 4 FPS) taken from one episode: rows
``start + stride * [0 .. T-1]`` with ``stride = round(rate / fps)`` (15 Hz at 4 FPS: every 4th row),
both views at the same rows, states ``s_t`` at those rows and actions
``a_t = geometry.actions_from_states(s)`` between consecutive clip frames (the one definition the
simulator and planner share). Frames are resized to the encoder's square input: ``squash`` (the
paper: the whole 16:9 frame squashed; done while decoding, swscale area filter) or ``crop`` (centre
square crop, then antialiased bilinear).

Clip starts lie on a grid (``start_grid``, default: the stride), so every row a clip can use is a
multiple of the stride: a frozen-feature cache then stores 1/stride of the rows
(:meth:`ClipDataset.usable_rows` lists exactly those).
"""

from __future__ import annotations

import os
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from duetwm import geometry
from duetwm.data.config import RESIZE_MODES, DataConfig, IndexConfig, SourceConfig
from duetwm.data.episode import Episode
from duetwm.data.index import build_index, clip_stride, load_index
from duetwm.data.readers import read_episode, read_states
from duetwm.data.video import resize_frames
from duetwm.errors import DataError, check


def clip_rows(start: int, frames: int, stride: int) -> np.ndarray:
    """Rows ``start + stride * arange(frames)`` as int64 ``[T]``."""
    return start + stride * np.arange(frames, dtype=np.int64)


def sample_clip(
    ep: Episode,
    start: int,
    frames: int = 8,
    fps: float = 4.0,
    load_images: bool = True,
    size: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """One clip of ``ep``: side/wrist ``uint8 [T, H, W, 3]`` (native resolution, or squashed to ``size``),
    states ``float64 [T, 7]``, actions ``float64 [T-1, 7]``, rows ``int64 [T]``."""
    if int(frames) < 2 or not float(fps) > 0:
        raise DataError(f"{ep.meta.get('path')}: a clip needs frames >= 2 and fps > 0, got frames={frames}, fps={fps}")
    stride = clip_stride(ep.rate, fps)
    rows = clip_rows(start, frames, stride)
    if start < 0 or rows[-1] >= ep.length:
        raise DataError(
            f"{ep.meta.get('path')}: clip start {start} with {frames} frames every {stride} rows needs rows up to "
            f"{rows[-1]}, episode has {ep.length}"
        )
    states = ep.states[rows]
    out = {"states": states, "actions": geometry.actions_from_states(states), "rows": rows}
    if load_images:
        out["side"], out["wrist"] = ep.side_frames(rows, size), ep.wrist_frames(rows, size)
    return out


def split_of(episode_id: str, val_fraction: float) -> str:
    """``"val"`` or ``"train"``, stable per episode id (CRC32 hash), independent of dataset order and seed."""
    return "val" if (zlib.crc32(episode_id.encode()) % 100_000) / 100_000 < val_fraction else "train"


@dataclass
class _Source:
    name: str
    format: str
    reader_options: dict
    weight: float
    episodes: list[dict] = field(default_factory=list)  # index rows with status "ok"
    clip_ep: np.ndarray | None = None  # [C] episode position per clip
    clip_start: np.ndarray | None = None  # [C] start row per clip


class ClipDataset(torch.utils.data.Dataset):
    """Synchronised side/wrist clips with states and actions, over one index or a weighted mixture.

    Args:
        index_or_sources: an index parquet path, a list of them, a list of :class:`SourceConfig`
            (indexed in memory when ``index`` is None), or a :class:`DataConfig`.
        frames, fps: T and the clip rate on the control clock.
        image_size: S of the square output frames.
        resize: ``squash`` or ``crop``.
        seed: drives which clip each item is for a mixture (and nothing else).
        load_images: False skips decoding (items have no ``side``/``wrist``; for feature caches).
        split: ``train``, ``val`` or ``all``; episodes go to val by a hash of their id (``val_fraction``).
        start_grid: clip starts are multiples of this many rows (None: the stride).
        samples_per_epoch: length of the dataset (None: number of distinct clips).
        cache_episodes: open episodes kept per process (each holds its open video files).

    With one source and no ``samples_per_epoch`` item ``i`` is clip ``i`` (in index order). With
    several sources item ``i`` picks a source with probability proportional to its weight and a
    uniform clip in it, from a generator seeded by ``(seed, epoch, i)``, so items are the same in
    every process and worker. Items: ``side``/``wrist`` ``uint8 [T, 3, S, S]``, ``states`` ``float32 [T, 7]``,
    ``actions`` ``float32 [T-1, 7]``, ``episode_id`` str, ``rows`` ``int64 [T]``.
    """

    def __init__(
        self,
        index_or_sources: Any,
        frames: int = 8,
        fps: float = 4.0,
        image_size: int = 224,
        resize: str = "squash",
        seed: int = 0,
        load_images: bool = True,
        split: str = "all",
        val_fraction: float = 0.0,
        start_grid: int | None = None,
        samples_per_epoch: int | None = None,
        cache_episodes: int = 8,
    ):
        check(frames >= 2, "data.frames", frames, "a clip needs at least 2 frames")
        check(fps > 0, "data.fps", fps, "must be > 0")
        check(image_size > 0, "image_size", image_size, "must be > 0")
        check(resize in RESIZE_MODES, "data.resize", resize, f"must be one of {list(RESIZE_MODES)}")
        check(split in ("train", "val", "all"), "split", split, "must be train, val or all")
        check(0 <= val_fraction < 1, "data.val_fraction", val_fraction, "must be in [0, 1)")
        check(start_grid is None or start_grid >= 1, "data.start_grid", start_grid, "must be >= 1")
        check(
            samples_per_epoch is None or samples_per_epoch >= 1, "samples_per_epoch", samples_per_epoch, "must be >= 1"
        )
        self.frames, self.fps, self.image_size, self.resize = frames, fps, image_size, resize
        self.seed, self.load_images, self.split, self.val_fraction = seed, load_images, split, val_fraction
        self.start_grid, self.samples_per_epoch, self.cache_episodes = start_grid, samples_per_epoch, cache_episodes
        self.epoch = 0
        self.sources = self._resolve(index_or_sources)
        ids: dict[str, str] = {}
        for src in self.sources:
            src.episodes = [
                r for r in src.episodes if split == "all" or split_of(r["episode_id"], val_fraction) == split
            ]
            for r in src.episodes:
                if r["episode_id"] in ids:
                    raise DataError(f"episode id {r['episode_id']!r} appears in {ids[r['episode_id']]} and {src.name}")
                ids[r["episode_id"]] = src.name
            self._make_clips(src)
        self.sources = [s for s in self.sources if len(s.clip_ep)]
        if not self.sources:
            raise DataError(f"no clips of {frames} frames at {fps} fps in the {split} split of {index_or_sources!r}")
        w = np.array([s.weight for s in self.sources], dtype=np.float64)
        self._probs = w / w.sum()
        self._where = {
            r["episode_id"]: (si, e) for si, src in enumerate(self.sources) for e, r in enumerate(src.episodes)
        }
        self._cache: OrderedDict = OrderedDict()
        self._states_cache: OrderedDict = OrderedDict()
        self._pid = os.getpid()

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_config(cls, cfg: DataConfig, image_size: int, split: str = "train", **kw) -> "ClipDataset":
        """The dataset a training config describes (``cfg.sources`` with their weights)."""
        return cls(
            cfg,
            frames=cfg.frames,
            fps=cfg.fps,
            image_size=image_size,
            resize=cfg.resize,
            seed=cfg.seed,
            split=split,
            val_fraction=cfg.val_fraction,
            start_grid=cfg.start_grid,
            **kw,
        )

    def _resolve(self, spec: Any) -> list[_Source]:
        if isinstance(spec, DataConfig):
            cfg = spec
            if not cfg.sources:
                raise DataError("data.sources is empty: name at least one dataset")
            return [self._from_source_config(s, i, cfg) for i, s in enumerate(cfg.sources)]
        if isinstance(spec, (str, Path)):
            spec = [spec]
        out = []
        for i, item in enumerate(spec):
            if isinstance(item, SourceConfig):
                out.append(self._from_source_config(item, i, None))
            elif isinstance(item, (str, Path)):
                rows, meta = load_index(item)
                out.append(
                    _Source(
                        str(item), meta["format"], meta["reader_options"], 1.0, [r for r in rows if r["status"] == "ok"]
                    )
                )
            elif isinstance(item, tuple) and len(item) == 2:  # (index path, weight)
                rows, meta = load_index(item[0])
                out.append(
                    _Source(
                        str(item[0]),
                        meta["format"],
                        meta["reader_options"],
                        float(item[1]),
                        [r for r in rows if r["status"] == "ok"],
                    )
                )
            else:
                raise DataError(
                    f"ClipDataset source {i}: expected an index path, (path, weight) or SourceConfig, got {item!r}"
                )
        if not out:
            raise DataError("ClipDataset: no sources given")
        return out

    def _from_source_config(self, s: SourceConfig, i: int, cfg: DataConfig | None) -> _Source:
        opts: dict[str, Any] = {"side_camera": s.side_camera}
        if s.format == "lerobot":
            opts.update(wrist_key=s.wrist_camera, state_key=s.state_key, gripper_key=s.gripper_key)
        if s.index:
            rows, meta = load_index(s.index)
            opts = meta["reader_options"]
        else:
            icfg = IndexConfig(frames=self.frames, fps=self.fps, check_decode=False)
            if cfg is not None:
                icfg = IndexConfig(
                    frames=self.frames,
                    fps=self.fps,
                    check_decode=False,
                    min_motion=cfg.min_motion,
                    include_failures=cfg.include_failures,
                )
            rows, _ = build_index(s.root, s.format, out=None, cfg=icfg, reader_options=opts, progress=False)
        return _Source(
            s.index or s.root or f"source{i}", s.format, opts, s.weight, [r for r in rows if r["status"] == "ok"]
        )

    def _make_clips(self, src: _Source) -> None:
        eps, starts = [], []
        for e, r in enumerate(src.episodes):
            stride = clip_stride(r["rate"], self.fps)
            span = (self.frames - 1) * stride + 1
            grid = self.start_grid or stride
            s = np.arange(0, int(r["length"]) - span + 1, grid, dtype=np.int64)
            eps.append(np.full(len(s), e, dtype=np.int64))
            starts.append(s)
        src.clip_ep = np.concatenate(eps) if eps else np.zeros(0, np.int64)
        src.clip_start = np.concatenate(starts) if starts else np.zeros(0, np.int64)

    # -- indexing -------------------------------------------------------------------------------
    @property
    def num_clips(self) -> int:
        return int(sum(len(s.clip_ep) for s in self.sources))

    def __len__(self) -> int:
        return self.samples_per_epoch or self.num_clips

    def set_epoch(self, epoch: int) -> None:
        """Changes which clips a mixture's items are (call it per epoch, like DistributedSampler)."""
        self.epoch = int(epoch)

    def clip(self, i: int) -> tuple[int, int, int]:
        """Item ``i`` -> ``(source, episode position, start row)``."""
        if not 0 <= i < len(self):
            raise IndexError(f"item {i} out of range for {len(self)} items")
        if len(self.sources) == 1 and self.samples_per_epoch is None:
            s = 0
            c = i
        else:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            s = int(rng.choice(len(self.sources), p=self._probs))
            c = int(rng.integers(len(self.sources[s].clip_ep)))
        src = self.sources[s]
        return s, int(src.clip_ep[c]), int(src.clip_start[c])

    def _episode(self, s: int, e: int) -> Episode:
        if os.getpid() != self._pid:  # forked into a worker: never share the parent's open files
            self._cache, self._states_cache, self._pid = OrderedDict(), OrderedDict(), os.getpid()
        key = (s, e)
        ep = self._cache.get(key)
        if ep is None:
            src, row = self.sources[s], self.sources[s].episodes[e]
            ep = read_episode(row["path"], format=src.format, episode=row["key"] or None, **src.reader_options)
            if ep.length != row["length"]:
                raise DataError(
                    f"{row['path']}: episode has {ep.length} rows, the index says {row['length']} (re-index)"
                )
            self._cache[key] = ep
            while len(self._cache) > self.cache_episodes:
                _, old = self._cache.popitem(last=False)
                old.close()
        else:
            self._cache.move_to_end(key)
        return ep

    def _states(self, s: int, e: int) -> np.ndarray:
        """``float64 [N, 7]`` states of an episode, cached (4096 episodes); read without opening its videos
        where the format allows (``read_states``), since a cached run never decodes a frame."""
        if os.getpid() != self._pid:
            self._cache, self._states_cache, self._pid = OrderedDict(), OrderedDict(), os.getpid()
        key = (s, e)
        st = self._states_cache.get(key)
        if st is None:
            if key in self._cache:
                st = self._cache[key].states
            else:
                src, row = self.sources[s], self.sources[s].episodes[e]
                st = read_states(row["path"], format=src.format, episode=row["key"] or None, **src.reader_options)
                if len(st) < row["length"]:
                    raise DataError(
                        f"{row['path']}: episode has {len(st)} states, the index says {row['length']} (re-index)"
                    )
                st = st[: row["length"]]  # DROID raw: the rows past a shorter video
            self._states_cache[key] = st
            while len(self._states_cache) > 4096:
                self._states_cache.popitem(last=False)
        else:
            self._states_cache.move_to_end(key)
        return st

    def __getitem__(self, i: int) -> dict[str, Any]:
        s, e, start = self.clip(int(i))
        row = self.sources[s].episodes[e]
        stride = clip_stride(row["rate"], self.fps)
        rows = clip_rows(start, self.frames, stride)
        if self.load_images:
            size = (self.image_size, self.image_size) if self.resize == "squash" else None  # squash while decoding
            clip = sample_clip(self._episode(s, e), start, self.frames, self.fps, load_images=True, size=size)
            states = clip["states"]
        else:  # no frame is decoded; states come from a per-process cache of episode states
            states = self._states(s, e)[rows]
        item = {
            "states": torch.from_numpy(states.astype(np.float32)),
            "actions": torch.from_numpy(geometry.actions_from_states(states).astype(np.float32)),
            "episode_id": row["episode_id"],
            "rows": torch.from_numpy(rows),
        }
        if self.load_images:
            item["side"] = resize_frames(clip["side"], self.image_size, channels="first", mode=self.resize)
            item["wrist"] = resize_frames(clip["wrist"], self.image_size, channels="first", mode=self.resize)
        return item

    # -- for feature caches -------------------------------------------------------------------
    def episodes(self) -> list[dict]:
        """Index rows of every episode in this dataset (all sources, this split)."""
        return [r for s in self.sources for r in s.episodes]

    def usable_rows(self) -> dict[str, np.ndarray]:
        """``{episode_id: sorted int64 rows}``: every row any clip of this dataset can contain."""
        out = {}
        for src in self.sources:
            for e, r in enumerate(src.episodes):
                starts = src.clip_start[src.clip_ep == e]
                if not len(starts):
                    continue
                stride = clip_stride(r["rate"], self.fps)
                rows = (starts[:, None] + stride * np.arange(self.frames)[None, :]).reshape(-1)
                out[r["episode_id"]] = np.unique(rows)
        return out

    def read_frames(self, episode_id: str, rows: Sequence[int]) -> dict[str, torch.Tensor]:
        """``{"side", "wrist"}`` ``uint8 [len(rows), 3, S, S]`` of one episode, resized as the items are."""
        if episode_id not in self._where:
            raise DataError(f"episode {episode_id!r} is not in this dataset")
        ep = self._episode(*self._where[episode_id])
        rows = np.asarray(rows, dtype=np.int64)
        size = (self.image_size, self.image_size) if self.resize == "squash" else None
        return {
            "side": resize_frames(ep.side_frames(rows, size), self.image_size, channels="first", mode=self.resize),
            "wrist": resize_frames(ep.wrist_frames(rows, size), self.image_size, channels="first", mode=self.resize),
        }

    def close(self) -> None:
        for ep in self._cache.values():
            ep.close()
        self._cache.clear()

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()  # open files stay in their process
        state["_states_cache"] = OrderedDict()
        return state
