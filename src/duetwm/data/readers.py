"""One entry point for every format: ``read_episode`` and ``list_episodes``.

An episode is addressed by ``(path, key)``: ``path`` is a DROID trajectory folder, a RoboArena npz,
a TFRecord shard or a LeRobot root; ``key`` is ``""``, the record (``"i:offset"`` for RLDS) or the
LeRobot episode index. The index stores both, so training reopens episodes without rescanning.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from duetwm.data.config import FORMATS
from duetwm.data.droid import (
    SIDE_CAMERAS,
    find_droid_raw,
    find_rlds_shards,
    read_droid_raw,
    read_droid_raw_states,
    read_droid_rlds,
    scan_tfrecord,
)
from duetwm.data.episode import Episode
from duetwm.data.lerobot import LeRobotDataset, resolve_dataset_root
from duetwm.data.roboarena import find_roboarena, read_roboarena
from duetwm.errors import DataError

LEROBOT_DEFAULTS = {
    "side_key": "observation.images.side",
    "wrist_key": "observation.images.wrist",
    "state_key": "observation.state",
    "gripper_key": None,
}


def _check_format(format: str) -> None:
    if format not in FORMATS:
        raise DataError(f"unknown dataset format {format!r} (known: {list(FORMATS)})")


@functools.lru_cache(maxsize=16)
def _lerobot_cached(root, side_key, wrist_key, state_key, gripper_key, stamp) -> LeRobotDataset:
    return LeRobotDataset(root, side_key=side_key, wrist_key=wrist_key, state_key=state_key, gripper_key=gripper_key)


def _lerobot(root: str, side_key: str, wrist_key: str, state_key: str, gripper_key: str | None) -> LeRobotDataset:
    """Metadata of a LeRobot dataset, read once per process and again when its episodes table changes."""
    files = [Path(root, "meta", "info.json"), *sorted(Path(root, "meta", "episodes").glob("chunk-*/file-*.parquet"))]
    stamp = tuple((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in files if p.exists())
    return _lerobot_cached(root, side_key, wrist_key, state_key, gripper_key, stamp)


@functools.lru_cache(maxsize=64)
def _resolved(root: str) -> str:
    """A LeRobot root or hub repo id -> a local root (``resolve_dataset_root``, once per process)."""
    return resolve_dataset_root(root)


def lerobot_options(side_camera: str = "right", **format_options) -> dict:
    """LeRobot keys from reader options: ``side_camera`` is a video key unless it is a DROID camera name."""
    opts = dict(LEROBOT_DEFAULTS)
    unknown = set(format_options) - set(opts) - {"wrist_camera"}
    if unknown:
        raise DataError(f"unknown LeRobot reader option(s) {sorted(unknown)} (known: {sorted(opts)})")
    opts.update({k: v for k, v in format_options.items() if k in opts})
    if format_options.get("wrist_camera"):
        opts["wrist_key"] = format_options["wrist_camera"]
    if side_camera not in SIDE_CAMERAS:
        opts["side_key"] = side_camera
    return opts


def _lerobot_at(path: str, side_camera: str = "right", **format_options) -> LeRobotDataset:
    """The LeRobot dataset at a root or hub repo id, with the keys the reader options name."""
    opts = lerobot_options(side_camera, **format_options)
    root = _resolved(path)
    if not Path(root, "meta", "info.json").exists():
        raise DataError(f"{root}: not a LeRobot dataset (meta/info.json is missing)")
    return _lerobot(
        str(Path(root).resolve()), opts["side_key"], opts["wrist_key"], opts["state_key"], opts["gripper_key"]
    )


def read_episode(
    path: str | os.PathLike,
    format: str = "droid-raw",
    side_camera: str = "right",
    episode: int | str | None = None,
    **format_options,
) -> Episode:
    """Read one episode (frames stay on disk until asked for).

    Args:
        path: trajectory folder (droid-raw), TFRecord shard (droid-rlds), dataset root (lerobot),
            run npz (roboarena).
        format: ``droid-raw``, ``droid-rlds``, ``lerobot`` or ``roboarena``.
        side_camera: ``right`` (default), ``left``, ``ext1``, ``ext2``; for LeRobot a video key
            (a DROID name selects ``observation.images.side``).
        episode: record number (RLDS, or ``"i:offset"``) / episode index (LeRobot); unused otherwise.
        format_options: droid-raw ``frame_slack``; LeRobot ``side_key``, ``wrist_key`` (or
            ``wrist_camera``), ``state_key``, ``gripper_key``.
    """
    _check_format(format)
    path = str(path)
    if format == "droid-raw":
        return read_droid_raw(path, side_camera=side_camera, **format_options)
    if format == "roboarena":
        if format_options:
            raise DataError(f"unknown RoboArena reader option(s) {sorted(format_options)}")
        return read_roboarena(path, side_camera=side_camera)
    if format == "droid-rlds":
        if format_options:
            raise DataError(f"unknown RLDS reader option(s) {sorted(format_options)}")
        key = "0" if episode in (None, "") else str(episode)
        num, _, off = key.partition(":")
        return read_droid_rlds(path, episode=int(num), side_camera=side_camera, offset=int(off) if off else None)
    return _lerobot_at(path, side_camera, **format_options).episode(int(episode or 0))


def read_states(
    path: str | os.PathLike,
    format: str = "droid-raw",
    side_camera: str = "right",
    episode: int | str | None = None,
    **format_options,
) -> np.ndarray:
    """``float64 [N, 7]`` states of one episode (the arguments of :func:`read_episode`), reading no video
    where the format allows: DROID raw reads its h5, LeRobot its data file. The frame counts are not
    checked, so DROID raw may give a row or two more than :func:`read_episode` (its video was shorter): the
    caller keeps the index's ``length`` rows. RoboArena and RLDS read the whole episode, as
    :func:`read_episode` does (an RLDS record holds its images; a RoboArena npz holds no frame count)."""
    _check_format(format)
    if format == "droid-raw":
        return read_droid_raw_states(path)
    if format == "lerobot":
        return _lerobot_at(str(path), side_camera, **format_options).states(int(episode or 0))
    with read_episode(path, format, side_camera, episode, **format_options) as ep:
        return ep.states


def list_episodes(root: str | os.PathLike, format: str, **format_options) -> list[tuple[str, str]]:
    """Every episode ``(path, key)`` under ``root`` without reading frames (RLDS shards are walked once)."""
    _check_format(format)
    root = str(root)
    if format == "lerobot":
        root = _resolved(root)
    if not os.path.exists(root):
        raise DataError(f"{root}: dataset root not found")
    if format == "droid-raw":
        return [(p, "") for p in find_droid_raw(root)]
    if format == "roboarena":
        return [(p, "") for p in find_roboarena(root)]
    if format == "droid-rlds":
        out = []
        for shard in find_rlds_shards(root):
            out += [(shard, f"{i}:{off}") for i, (off, _) in enumerate(scan_tfrecord(shard))]  # headers only
        return out
    return [(root, str(r["episode_index"])) for r in _lerobot_at(root, **format_options).episodes]
