"""Datasets: DROID (raw, RLDS), LeRobot v3 (read and write) and RoboArena as one ``Episode`` record,
clip sampling on the control clock, and the ``ClipDataset`` the trainer uses (docs/data.md).

Names are imported lazily, so ``from duetwm.data import LeRobotWriter`` (the simulator's collector)
and ``duetwm.data.config`` do not import torch; only ``ClipDataset`` and friends do.
"""

from duetwm._lazy import lazy_exports

_EXPORTS = {
    "ClipDataset": "clips", "clip_rows": "clips", "resize_frames": "clips", "sample_clip": "clips", "split_of": "clips",
    "DataConfig": "config", "IndexConfig": "config", "SourceConfig": "config",
    "ArrayFrames": "episode", "Episode": "episode", "MissingCameraError": "episode",
    "build_index": "index", "clip_span": "index", "clip_stride": "index", "load_index": "index",
    "LeRobotDataset": "lerobot", "LeRobotWriter": "lerobot",
    "list_episodes": "readers", "read_episode": "readers",
}
__all__ = sorted(_EXPORTS)


__getattr__ = lazy_exports(__name__, _EXPORTS)
