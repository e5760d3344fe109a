"""The frozen-feature cache: encode every usable frame once, train many times.

The encoder never trains, so ``duet encode`` runs it once over every (episode, row) the clip sampler
can use, for both views, and stores the raw features (before ``model.latents``) in shards::

    CACHE_DIR/manifest.json            encoder fingerprint, name, dim, patch grid, image size, resize mode,
                                       dtype, views, the data sources and a hash of the frame index,
                                       shard size and count, ``complete``
    CACHE_DIR/index.npz                episode_ids [E], ep_offsets [E+1], rows [N]: frame p of the cache is
                                       row rows[p] of episode e where ep_offsets[e] <= p < ep_offsets[e+1]
    CACHE_DIR/shards/shard_00000.safetensors   {"side": [n, P, D], "wrist": [n, P, D]} (n <= shard_frames)

Frame p lives in shard ``p // shard_frames`` at offset ``p % shard_frames``. Each shard is written to a
``.tmp`` file and renamed into place, so an existing shard file is a complete one: a killed
``duet encode`` resumes by skipping them. Under ``torchrun`` rank r encodes shards r, r + K, ...

``FeatureCache`` reads it back (memory-mapped through ``safetensors.safe_open``) and refuses a cache
whose manifest does not match the encoder the config builds (:class:`CheckpointError` naming the field).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from duetwm.core import VIEWS, atomic_path, write_json
from duetwm.errors import CheckpointError, DataError
from duetwm.train import dist

CACHE_VERSION = 1
DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}


def shard_path(cache_dir: Path, shard: int) -> Path:
    return Path(cache_dir) / "shards" / f"shard_{shard:05d}.safetensors"


def frame_index(frames: list[tuple[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """``[(episode_id, rows)]`` -> the CSR arrays of ``index.npz`` (rows sorted and unique per episode)."""
    ids, offsets, rows = [], [0], []
    for episode_id, r in frames:
        r = np.unique(np.asarray(r, dtype=np.int64))
        ids.append(str(episode_id))
        rows.append(r)
        offsets.append(offsets[-1] + len(r))
    if len(set(ids)) != len(ids):
        raise DataError("duplicate episode ids in the data sources; the cache needs unique ids")
    return {
        "episode_ids": np.array(ids, dtype=str),
        "ep_offsets": np.array(offsets, dtype=np.int64),
        "rows": np.concatenate(rows) if rows else np.zeros(0, np.int64),
    }


def index_hash(index: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in ("episode_ids", "ep_offsets", "rows"):
        arr = index[key]
        h.update("\n".join(arr.tolist()).encode() if arr.dtype.kind == "U" else np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:16]


def encoder_record(encoder, resize: str) -> dict:
    """What the cache records about the encoder and must match at training time."""
    return {
        "fingerprint": encoder.fingerprint(),
        "name": encoder.name,
        "dim": int(encoder.dim),
        "patch_grid": [int(g) for g in encoder.patch_grid],
        "image_size": int(encoder.image_size),
        "resize": resize,
    }


class FeatureCache:
    """Read access to a complete cache written by :func:`encode_dataset`.

    ``features(episode_id, rows) -> {view: tensor [T, P, D]}`` in the cache's dtype. Safe to pickle into
    DataLoader workers (file handles are reopened lazily in each process).
    """

    def __init__(self, cache_dir: str | Path):
        self.dir = Path(cache_dir)
        mpath = self.dir / "manifest.json"
        if not mpath.is_file():
            raise CheckpointError(f"{self.dir}: not a feature cache (no manifest.json; write one with duet encode)")
        try:
            self.manifest = json.loads(mpath.read_text())
            with np.load(self.dir / "index.npz") as z:
                index = {k: z[k] for k in ("episode_ids", "ep_offsets", "rows")}
        except (OSError, ValueError, KeyError) as e:
            raise CheckpointError(f"{self.dir}: unreadable cache manifest or index: {e}") from None
        if not isinstance(self.manifest, dict):
            raise CheckpointError(f"{mpath}: not a feature-cache manifest (a JSON object); re-run duet encode")
        if self.manifest.get("version") != CACHE_VERSION:
            raise CheckpointError(
                f"{mpath}: cache version {self.manifest.get('version')!r}, this duetwm reads "
                f"version {CACHE_VERSION}"
            )
        if not self.manifest.get("complete"):
            raise CheckpointError(
                f"{self.dir}: the cache is incomplete (duet encode was interrupted); "
                "re-run the same duet encode command to finish it"
            )
        if index_hash(index) != self.manifest["index"]["sha256"]:
            raise CheckpointError(f"{self.dir}/index.npz does not match the manifest's index hash")
        self.episode_ids = index["episode_ids"]
        self.ep_offsets = index["ep_offsets"]
        self.rows = index["rows"]
        self._episode = {e: i for i, e in enumerate(self.episode_ids.tolist())}
        self.shard_frames = int(self.manifest["shard_frames"])
        self.views = tuple(self.manifest["views"])
        self._handles: dict[int, object] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_handles"] = {}
        return state

    @property
    def num_frames(self) -> int:
        return int(self.ep_offsets[-1])

    def check_matches(self, encoder, resize: str) -> None:
        """Raise :class:`CheckpointError` unless the cache was made by ``encoder`` with ``resize``."""
        want, have = encoder_record(encoder, resize), dict(self.manifest["encoder"])
        if encoder.fingerprint_matches(str(have.get("fingerprint"))):  # also a cache written before the dtype left it
            have["fingerprint"] = want["fingerprint"]
        diff = [f"{k} (cache {have.get(k)!r}, config {want[k]!r})" for k in want if have.get(k) != want[k]]
        if diff:
            raise CheckpointError(
                f"feature cache {self.dir} does not match the config's encoder: "
                + "; ".join(diff)
                + ". Re-run duet encode with this config."
            )

    def positions(self, episode_id: str, rows) -> np.ndarray:
        """Cache positions of ``rows`` of ``episode_id``; :class:`CheckpointError` if any is not cached."""
        e = self._episode.get(str(episode_id))
        rows = np.asarray(rows, dtype=np.int64)
        if e is None:
            raise CheckpointError(
                f"feature cache {self.dir} has no episode {episode_id!r}; "
                "it was encoded from other data (re-run duet encode)"
            )
        lo, hi = self.ep_offsets[e], self.ep_offsets[e + 1]
        cached = self.rows[lo:hi]
        pos = np.searchsorted(cached, rows)
        ok = (
            (pos < len(cached)) & (cached[np.minimum(pos, len(cached) - 1)] == rows)
            if len(cached)
            else np.zeros(len(rows), bool)
        )
        if not ok.all():
            raise CheckpointError(
                f"feature cache {self.dir} lacks rows {rows[~ok].tolist()[:5]} of episode "
                f"{episode_id!r} (encoded with other data.frames/fps? re-run duet encode)"
            )
        return lo + pos

    def check_covers(self, frames: list[tuple[str, np.ndarray]]) -> None:
        """Fail early, before training, if any (episode, rows) the sampler may use is not cached."""
        for episode_id, rows in frames:
            self.positions(episode_id, rows)

    def _shard(self, shard: int):
        h = self._handles.get(shard)
        if h is None:
            from safetensors import safe_open

            path = shard_path(self.dir, shard)
            try:
                h = safe_open(str(path), framework="pt")
            except Exception as e:  # missing or corrupt file
                raise CheckpointError(f"{path}: unreadable cache shard: {e}") from None
            self._handles[shard] = h
        return h

    def features(self, episode_id: str, rows, views=None) -> dict[str, torch.Tensor]:
        """``{view: [T, P, D]}`` raw encoder features of ``rows`` of ``episode_id`` (cache dtype)."""
        pos = self.positions(episode_id, rows)
        out = {}
        for v in views or self.views:
            frames = []
            for p in pos.tolist():
                s, o = divmod(p, self.shard_frames)
                frames.append(self._shard(s).get_slice(v)[o : o + 1])
            out[v] = torch.cat(frames, dim=0)  # [T, P, D]
        return out


def encode_dataset(cfg, out_dir: str | Path, *, sources=None, device: str | None = None, progress: bool = True) -> dict:
    """``duet encode``: write (or finish) the feature cache of ``cfg``'s data and encoder in ``out_dir``.

    Every (episode, row) that the clip sampler of ``cfg.data`` can use (all episodes: training and held
    out) is encoded for both views with ``cfg.encoder`` and stored as ``cfg.train.cache_dtype``. Runs under
    ``torchrun`` (shards split over ranks). Re-running after a kill skips the finished shards; a cache
    directory made for another encoder, dtype or index is refused. Returns the manifest.
    """
    from tqdm.auto import tqdm

    from duetwm.encoders.build import build_encoder
    from duetwm.train.batches import apply_sources, build_frame_reader

    if sources is not None:
        cfg = apply_sources(cfg, sources)
    env = dist.setup(device)
    try:
        out = Path(out_dir)
        encoder = build_encoder(cfg.encoder, device=env.device)
        reader = build_frame_reader(cfg, image_size=encoder.image_size)
        index = frame_index(sorted(reader.usable_rows().items()))
        n_frames = int(index["ep_offsets"][-1])
        if n_frames == 0:
            raise DataError(
                "the data sources have no frames the clip sampler can use (check data.sources, "
                "data.frames and data.fps)"
            )
        shard_frames = cfg.train.cache_shard_frames
        n_shards = -(-n_frames // shard_frames)
        manifest = {
            "version": CACHE_VERSION,
            "encoder": encoder_record(encoder, cfg.data.resize),
            "dtype": cfg.train.cache_dtype,
            "views": list(VIEWS),
            "index": {
                "sha256": index_hash(index),
                "episodes": len(index["episode_ids"]),
                "frames": n_frames,
                "sources": [{"format": s.format, "root": s.root, "index": s.index} for s in cfg.data.sources],
                "frames_per_clip": cfg.data.frames,
                "fps": cfg.data.fps,
            },
            "shard_frames": shard_frames,
            "num_shards": n_shards,
            "complete": False,
        }
        mpath = out / "manifest.json"
        if mpath.is_file():
            try:
                old = json.loads(mpath.read_text())
            except (OSError, ValueError) as e:  # ValueError covers JSONDecodeError and bad UTF-8
                raise CheckpointError(
                    f"{mpath}: unreadable cache manifest ({e}); delete {out} or use another --out"
                ) from None
            if not isinstance(old, dict):
                raise CheckpointError(f"{mpath}: not a feature-cache manifest; delete {out} or use another --out")
            if isinstance(old.get("encoder"), dict) and encoder.fingerprint_matches(
                str(old["encoder"].get("fingerprint"))
            ):
                manifest["encoder"]["fingerprint"] = old["encoder"]["fingerprint"]  # same features, earlier form
            keys = ("version", "encoder", "dtype", "views", "index", "shard_frames")
            diff = [k for k in keys if old.get(k) != manifest[k]]
            if diff:
                raise CheckpointError(
                    f"{out} holds a feature cache for another {', '.join(diff)}; "
                    "use another --out directory or delete it"
                )
        if env.is_main:
            (out / "shards").mkdir(parents=True, exist_ok=True)
            if not mpath.is_file():
                with atomic_path(out / "index.npz") as tmp:
                    np.savez(tmp, **index)
                write_json(mpath, manifest)
        dist.barrier(env)

        mine = [s for s in range(env.rank, n_shards, env.world_size) if not shard_path(out, s).is_file()]
        todo = sum(min(shard_frames, n_frames - s * shard_frames) for s in mine)
        bar = tqdm(
            total=todo,
            desc=f"encode[{env.rank}]" if env.distributed else "encode",
            unit="frame",
            disable=not progress,
            dynamic_ncols=True,
        )
        # frame position -> (episode index, row)
        ep_of = np.repeat(np.arange(len(index["episode_ids"])), np.diff(index["ep_offsets"]))
        dtype = DTYPES[cfg.train.cache_dtype]
        from safetensors.torch import save_file

        for s in mine:
            lo, hi = s * shard_frames, min((s + 1) * shard_frames, n_frames)
            parts = {v: [] for v in VIEWS}
            for e in np.unique(ep_of[lo:hi]).tolist():
                sel = np.arange(lo, hi)[ep_of[lo:hi] == e]
                images = reader.read_frames(str(index["episode_ids"][e]), index["rows"][sel])  # {v: u8 [n, 3, S, S]}
                for v in VIEWS:
                    parts[v].append(encoder.encode(images[v]).to("cpu", dtype))  # [n, P, D]
                bar.update(len(sel))
            tensors = {v: torch.cat(parts[v]).contiguous() for v in VIEWS}
            final = shard_path(out, s)
            with atomic_path(final) as tmp:
                save_file(tensors, str(tmp), metadata={"first_frame": str(lo), "rank": str(env.rank)})
        bar.close()
        dist.barrier(env)
        if env.is_main:
            missing = [s for s in range(n_shards) if not shard_path(out, s).is_file()]
            if missing:
                raise CheckpointError(f"{out}: shards {missing[:5]} are missing after encoding")
            manifest["complete"] = True
            write_json(mpath, manifest)
        dist.barrier(env)
        return manifest
    finally:
        dist.teardown(env)
