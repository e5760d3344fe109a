"""Episodes for the analyses: any source the data module reads, or a clip ``.npz`` from ``duet data clip``.

An episode is sampled at ``fps`` on its control clock (4 FPS by default, as the world models are
trained), and the actions between the sampled frames are derived from the states with the project's
convention (``duetwm.geometry.actions_from_states``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from duetwm.analysis.core import sample_rows
from duetwm.core import VIEWS
from duetwm.data.sources import split_source
from duetwm.errors import DataError


@dataclass
class AnalysisEpisode:
    """A sampled episode held in memory.

    Attributes:
        name: a label for plots and tables (episode id or file stem).
        side / wrist: ``uint8 [T, H, W, 3]`` frames.
        states: ``float32 [T, 7]``; actions: ``float32 [T-1, 7]`` between consecutive sampled frames.
        rows: ``int64 [T]`` rows of the source episode (``arange(T)`` for a clip file).
        fps: sampling rate of the frames (None when unknown, e.g. a clip without ``rate``/``rows``).
    """

    name: str
    side: np.ndarray
    wrist: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    rows: np.ndarray
    fps: float | None = None
    meta: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return len(self.states)

    def frames(self, view: str) -> np.ndarray:
        check_view(view)
        return self.side if view == "side" else self.wrist


def check_view(view: str) -> str:
    if view not in VIEWS:
        raise DataError(f"unknown view {view!r} (known: {list(VIEWS)})")
    return view


def _check_frames(x, key: str, where: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 4 or x.shape[-1] != 3 or x.dtype != np.uint8:
        raise DataError(f"{where}: '{key}' must be uint8 [T, H, W, 3], got {x.dtype} {list(x.shape)}")
    return x


def read_clip_npz(path: str | Path) -> AnalysisEpisode:
    """A clip file (``duet data clip``): ``side``/``wrist`` uint8 ``[T, H, W, 3]``, ``states [T, 7]``,
    ``actions [T-1, 7]`` (derived from the states when absent), optionally ``rows`` and ``rate``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"episode file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as e:  # zipfile / pickle / format errors all mean "not a clip file"
        raise DataError(f"{path}: not a readable .npz clip ({e})") from None
    missing = [k for k in ("side", "wrist", "states") if k not in data]
    if missing:
        raise DataError(f"{path}: clip is missing key(s) {missing} (has {sorted(data)})")
    side, wrist = _check_frames(data["side"], "side", path), _check_frames(data["wrist"], "wrist", path)
    states = np.asarray(data["states"], dtype=np.float64)
    T = len(states)
    if states.shape != (T, 7) or len(side) != T or len(wrist) != T:
        raise DataError(
            f"{path}: states {list(states.shape)}, side {len(side)} and wrist {len(wrist)} frames "
            "must agree on T (states [T, 7])"
        )
    if "actions" in data:
        actions = np.asarray(data["actions"], dtype=np.float64)
        if actions.shape != (T - 1, 7):
            raise DataError(f"{path}: actions must be [T-1, 7] = [{T - 1}, 7], got {list(actions.shape)}")
    else:
        from duetwm.geometry import actions_from_states

        actions = actions_from_states(states)
    rows = np.asarray(data["rows"], dtype=np.int64) if "rows" in data else np.arange(T, dtype=np.int64)
    fps = None  # `duet data clip` stores the source rate (Hz) and rows: fps = rate / stride
    if "rate" in data and len(rows) >= 2 and rows[1] > rows[0]:
        fps = float(data["rate"]) / float(rows[1] - rows[0])
    return AnalysisEpisode(
        name=path.stem,
        side=side,
        wrist=wrist,
        states=states.astype(np.float32),
        actions=actions.astype(np.float32),
        rows=rows,
        fps=fps,
        meta={"path": str(path)},
    )


def sample_episode(ep, fps: float | None = 4.0, name: str | None = None) -> AnalysisEpisode:
    """Sample a data-module ``Episode`` (``states``, ``rate``, ``side_frames``, ``wrist_frames``) at ``fps``."""
    from duetwm.geometry import actions_from_states

    rows = sample_rows(ep.length, float(ep.rate), fps)
    if len(rows) < 2:
        raise DataError(f"episode {name or ep.meta.get('path')} has {ep.length} rows: fewer than 2 frames at {fps} FPS")
    states = np.asarray(ep.states, dtype=np.float64)[rows]
    side, wrist = ep.side_frames(rows), ep.wrist_frames(rows)
    meta = dict(getattr(ep, "meta", {}) or {})
    label = name or meta.get("episode_id") or Path(str(meta.get("path", "episode"))).name
    return AnalysisEpisode(
        name=str(label),
        side=side,
        wrist=wrist,
        states=states.astype(np.float32),
        actions=actions_from_states(states).astype(np.float32),
        rows=rows,
        fps=float(ep.rate) / (rows[1] - rows[0]),
        meta={k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool, type(None)))},
    )


_INDEXED = re.compile(r"^(?P<path>.+?)(?:#|::)(?P<index>\d+)$")


def _is_clip(path: str) -> bool:
    try:
        with np.load(path, allow_pickle=False) as f:
            return "side" in f.files
    except Exception:
        return False


def load_episode(
    spec: str, fps: float | None = 4.0, fmt: str | None = None, side_camera: str = "right"
) -> AnalysisEpisode:
    """``spec``: a clip ``.npz`` (``duet data clip``); a path the data module reads; ``SOURCE#N`` for
    episode N of a dataset (``SOURCE`` is ``[FORMAT:]PATH`` as everywhere, e.g. ``lerobot:data/sim#0``); or ``INDEX.parquet#N`` for the N-th usable episode of an
    index written by ``duet data index``."""
    m = _INDEXED.match(spec)
    path, index = (m["path"], int(m["index"])) if m else (spec, None)
    prefix, path = split_source(path, "episode")  # the datasets' [FORMAT:]PATH syntax
    if prefix is not None and fmt is not None and prefix != fmt:
        raise DataError(f"episode {spec!r} says {prefix!r} but --format says {fmt!r}")
    fmt = prefix or fmt
    if path.endswith(".npz") and index is None and fmt is None and (not Path(path).is_file() or _is_clip(path)):
        return read_clip_npz(path)
    if not Path(path).exists():
        raise DataError(
            f"episode {spec!r}: {path} does not exist (give a clip .npz, an episode path the data "
            "module reads, or SOURCE#N)"
        )
    from duetwm.analysis import _data

    if path.endswith(".parquet"):
        if index is None:
            raise DataError(f"episode {spec!r}: give the episode of an index file as INDEX.parquet#N")
        ep, name = _data.read_from_index(path, index)
    else:
        ep = _data.read(path, index=index, fmt=fmt, side_camera=side_camera)
        name = f"{Path(path).name}#{index}" if index is not None else None
    try:
        return sample_episode(ep, fps, name=name)
    finally:
        ep.close()
