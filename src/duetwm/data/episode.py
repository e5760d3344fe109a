"""The one ``Episode`` record every reader returns, and the lazy frame sources behind its views.

An episode is N steps on the robot's control clock (``rate`` Hz): ``states [N, 7]`` (xyz metres,
Euler "xyz" radians, gripper in [0, 1], 0 = open) and, per step, one side-camera frame and one
wrist-camera frame. Frames are decoded only when asked for, by row: ``side_frames(rows)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from duetwm.core import VIEWS
from duetwm.data.video import VideoReader, decode_jpeg, resize_frames
from duetwm.errors import DataError


class MissingCameraError(DataError):
    """A camera (video file, image key) an episode needs is absent; indexing records it as ``missing_camera``."""


class FrameSource(Protocol):
    """Frames of one camera addressed by episode row."""

    num_frames: int

    def read(self, rows: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:  # -> uint8 [T, H, W, 3]
        ...

    def close(self) -> None: ...


class VideoFrames:
    """Rows ``[offset, offset + num_frames)`` of a video file (LeRobot packs episodes into one file)."""

    def __init__(self, path: str, offset: int = 0, num_frames: int | None = None, start_time: float | None = None):
        self.reader = VideoReader(path)
        self.path = path
        self._offset, self._num, self._start_time = offset, num_frames, start_time

    def _resolve(self):
        if self._start_time is not None:  # frame offset from the episode's from_timestamp
            self._offset = self.reader.index_at_time(self._start_time)
            self._start_time = None
        if self._num is None:
            self._num = self.reader.num_frames - self._offset

    @property
    def num_frames(self) -> int:
        self._resolve()
        return self._num

    def read(self, rows, size: tuple[int, int] | None = None) -> np.ndarray:
        self._resolve()
        rows = np.asarray(rows, dtype=np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= self._num):
            raise DataError(
                f"{self.path}: row out of range (asked {rows.min()}..{rows.max()}, episode has {self._num})"
            )
        return self.reader.read(rows + self._offset, size=size)

    def close(self) -> None:
        self.reader.close()


class JpegFrames:
    """Per-step encoded images held in memory (DROID RLDS stores one JPEG per step)."""

    def __init__(self, images: Sequence[bytes], where: str):
        self.images, self.where = list(images), where
        self.num_frames = len(self.images)

    def read(self, rows, size: tuple[int, int] | None = None) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= self.num_frames):
            raise DataError(f"{self.where}: row out of range (asked {rows.min()}..{rows.max()}, has {self.num_frames})")
        out = [decode_jpeg(self.images[r], f"{self.where} step {r}", size) for r in rows.tolist()]
        if len({o.shape for o in out}) > 1:
            raise DataError(f"{self.where}: images of different sizes {sorted({o.shape for o in out})}")
        return np.stack(out) if out else np.zeros((0, 0, 0, 3), np.uint8)

    def close(self) -> None:
        pass


class ArrayFrames:
    """Frames already in memory ``uint8 [N, H, W, 3]`` (simulator output, tests)."""

    def __init__(self, frames: np.ndarray):
        self.frames = np.asarray(frames, dtype=np.uint8)
        self.num_frames = len(self.frames)

    def read(self, rows, size: tuple[int, int] | None = None) -> np.ndarray:
        out = self.frames[np.asarray(rows, dtype=np.int64)]
        if size is None or out.shape[1:3] == tuple(size):
            return out
        return resize_frames(out, tuple(size), channels="last").numpy()

    def close(self) -> None:
        pass


@dataclass
class Episode:
    """One trajectory with synchronised side and wrist frames.

    Attributes:
        states: ``float64 [N, 7]`` end-effector pose and gripper per control step.
        rate: control rate in Hz (DROID and RoboArena: 15).
        side, wrist: frame sources, one frame per row.
        meta: ``source`` (format), ``path``, ``episode_id`` (unique string), ``task`` (text),
            ``success`` (bool or None), ``scene`` (str or None), plus reader-specific extras
            (camera serials, file paths).
    """

    states: np.ndarray
    rate: float
    side: FrameSource
    wrist: FrameSource
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.states = np.asarray(self.states, dtype=np.float64)
        where = self.meta.get("path", "episode")
        if self.states.ndim != 2 or self.states.shape[1] != 7:
            raise DataError(f"{where}: states must be [N, 7], got {list(self.states.shape)}")
        if not np.isfinite(self.states).all():
            raise DataError(f"{where}: states contain NaN or inf")
        for key in ("source", "path", "episode_id", "task", "success", "scene"):
            self.meta.setdefault(key, None)

    @property
    def length(self) -> int:
        return len(self.states)

    def frames(self, view: str, rows, size: tuple[int, int] | None = None) -> np.ndarray:
        """``uint8 [T, H, W, 3]`` frames of ``view`` ("side" or "wrist") at episode ``rows``
        (squashed to ``size=(h, w)`` while decoding if given)."""
        if view not in VIEWS:
            raise DataError(f"unknown view {view!r} (known: {VIEWS})")
        rows = np.asarray(rows, dtype=np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= self.length):
            raise DataError(f"{self.meta['path']}: rows {rows.min()}..{rows.max()} outside episode of {self.length}")
        return (self.side if view == "side" else self.wrist).read(rows, size=size)

    def side_frames(self, rows, size: tuple[int, int] | None = None) -> np.ndarray:
        return self.frames("side", rows, size)

    def wrist_frames(self, rows, size: tuple[int, int] | None = None) -> np.ndarray:
        return self.frames("wrist", rows, size)

    def close(self) -> None:
        self.side.close()
        self.wrist.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def check_frame_count(n_states: int, n_frames: int, camera: str, where: str, slack: int = 1) -> int:
    """Reconcile state rows with a camera's frame count; returns the usable episode length.

    DROID videos often have one frame fewer than the h5 (recording stops a step early): up to
    ``slack`` missing frames are tolerated by dropping the last state rows; a larger mismatch (or a
    video with more frames than rows, beyond ``slack``) is a :class:`DataError`.
    """
    if n_frames == n_states:
        return n_states
    if abs(n_frames - n_states) <= slack:
        return min(n_frames, n_states)
    raise DataError(f"{where}: camera {camera} has {n_frames} frames but the trajectory has {n_states} steps")
