"""Configuration of datasets and clip sampling."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from duetwm.errors import check

FORMATS = ("droid-raw", "droid-rlds", "lerobot", "roboarena")


@dataclass
class SourceConfig:
    """One dataset in the training mixture.

    Attributes:
        format: ``droid-raw``, ``droid-rlds``, ``lerobot`` or ``roboarena``.
        root: dataset root directory.
        index: parquet index written by ``duet data index`` (``None``: scan ``root``).
        weight: sampling weight of this source in the mixture.
        side_camera: which exterior camera is the side view (``right``, ``left``, ``ext1``, ``ext2``)
            for DROID/RoboArena; for LeRobot the video feature key.
        wrist_camera: LeRobot video feature key of the wrist view (ignored by other formats).
        state_key: LeRobot feature holding the 6-D/7-D end-effector pose.
        gripper_key: LeRobot feature holding the gripper state (``None`` if inside ``state_key``).
    """

    format: Literal["droid-raw", "droid-rlds", "lerobot", "roboarena"] = "lerobot"
    root: str = ""
    index: str | None = None
    weight: float = 1.0
    side_camera: str = "right"
    wrist_camera: str = "observation.images.wrist"
    state_key: str = "observation.state"
    gripper_key: str | None = None

    def __post_init__(self):
        check(self.weight > 0, "data.sources.weight", self.weight, "must be > 0")


@dataclass
class DataConfig:
    """Datasets and clip sampling.

    Attributes:
        sources: the mixture; each source has a format, a root and a weight.
        frames: T, frames per clip (paper 8).
        fps: clip frame rate on the control clock (paper 4).
        resize: ``squash`` (paper: 1280x720 squashed to a square) or ``crop`` (centre crop, then resize).
        val_fraction: fraction of episodes held out for validation (by episode, deterministic).
        include_failures: keep episodes marked as failures.
        min_motion: episodes whose end-effector moves less than this many metres in total are idle.
        seed: seed of the clip sampler.
        num_workers: DataLoader worker processes.
    """

    sources: list[SourceConfig] = field(default_factory=list)
    frames: int = 8
    fps: float = 4.0
    resize: Literal["squash", "crop"] = "squash"
    val_fraction: float = 0.05
    include_failures: bool = True
    min_motion: float = 0.01
    seed: int = 0
    num_workers: int = 0

    def __post_init__(self):
        check(self.frames >= 2, "data.frames", self.frames, "a clip needs at least 2 frames")
        check(self.fps > 0, "data.fps", self.fps, "must be > 0")
        check(0 <= self.val_fraction < 1, "data.val_fraction", self.val_fraction, "must be in [0, 1)")
        check(self.num_workers >= 0, "data.num_workers", self.num_workers, "must be >= 0")
