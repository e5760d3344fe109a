"""Configuration of datasets and clip sampling."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from duetwm.errors import check, check_at_least, check_positive

FORMATS = ("droid-raw", "droid-rlds", "lerobot", "roboarena")
RESIZE_MODES = ("squash", "crop")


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
        start_grid: clip starts are multiples of this many rows (``None``: the clip stride, so all
            clip rows are multiples of the stride and a feature cache holds 1/stride of the rows).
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
    start_grid: int | None = None

    def __post_init__(self):
        check(self.frames >= 2, "data.frames", self.frames, "a clip needs at least 2 frames")
        check(self.fps > 0, "data.fps", self.fps, "must be > 0")
        check(0 <= self.val_fraction < 1, "data.val_fraction", self.val_fraction, "must be in [0, 1)")
        check(self.num_workers >= 0, "data.num_workers", self.num_workers, "must be >= 0")
        check(self.start_grid is None or self.start_grid >= 1, "data.start_grid", self.start_grid, "must be >= 1")


FILTERS = ("length", "motion", "success")


@dataclass
class IndexConfig:
    """The filter pipeline of ``duet data index`` (docs/data.md, "Filtering").

    Every episode is first read (metadata, states, video headers; with ``check_decode`` also its
    first and last frame of both views); one that cannot be read is skipped as ``unreadable`` or
    ``missing_camera``. Then the enabled ``filters`` run in this order:

    - ``length``: ``too_short`` unless the episode holds one clip of ``frames`` frames at ``fps``
      on its control clock, i.e. ``(frames - 1) * round(rate / fps) + 1`` rows.
    - ``motion``: ``idle`` if the end effector travels less than ``min_motion`` metres and turns
      less than ``min_rotation`` radians in total and the gripper never moves more than ``min_gripper``.
    - ``success``: ``failure`` for episodes marked unsuccessful, unless ``include_failures``.

    Attributes:
        frames: T of the clips the index must support.
        fps: clip rate on the control clock.
        min_motion: metres of end-effector path below which an episode may be idle.
        min_rotation: radians of accumulated rotation below which an episode may be idle.
        min_gripper: gripper range (0..1) below which an episode may be idle.
        include_failures: keep episodes whose metadata marks them as failures.
        check_decode: decode the first and last frame of both cameras while indexing.
        filters: which of ``length``, ``motion``, ``success`` run.
    """

    frames: int = 8
    fps: float = 4.0
    min_motion: float = 0.01
    min_rotation: float = 0.05
    min_gripper: float = 0.1
    include_failures: bool = True
    check_decode: bool = True
    filters: tuple[str, ...] = FILTERS

    def __post_init__(self):
        check(self.frames >= 2, "index.frames", self.frames, "a clip needs at least 2 frames")
        check_positive(self, "index", "fps")
        check_at_least(self, "index", 0, "min_motion", "min_rotation", "min_gripper")
        self.filters = tuple(self.filters)
        for f in self.filters:
            check(f in FILTERS, "index.filters", list(self.filters), f"unknown filter {f!r} (known: {list(FILTERS)})")
