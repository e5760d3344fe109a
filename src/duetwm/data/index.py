"""``duet data index``: scan a dataset once, run the filter pipeline, write a parquet index.

One row per episode, usable or not: ``status`` is ``ok`` or the reason it was skipped
(``unreadable``, ``missing_camera``, ``too_short``, ``idle``, ``failure``) with a ``detail`` message.
Training reads the ``ok`` rows and never rescans. The scan is resumable: progress is flushed to
``<out>.partial.parquet`` (atomically) and a rerun, or a rerun on a grown dataset, only scans the
episodes (RLDS: shards) it has not seen with the same options.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections import Counter
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from duetwm import geometry
from duetwm.core import atomic_path
from duetwm.data.config import IndexConfig
from duetwm.data.droid import find_rlds_shards, iter_tfrecord, parse_example, rlds_episode_from_example
from duetwm.data.episode import Episode, MissingCameraError, VideoFrames
from duetwm.data.readers import list_episodes, read_episode
from duetwm.errors import DataError

INDEX_VERSION = 1
REASONS = ("ok", "unreadable", "missing_camera", "too_short", "idle", "failure")
COLUMNS = (
    "unit",
    "format",
    "path",
    "key",
    "episode_id",
    "status",
    "detail",
    "length",
    "rate",
    "side_video",
    "wrist_video",
    "task",
    "success",
    "scene",
    "motion_m",
    "rotation_rad",
)


def clip_stride(rate: float, fps: float) -> int:
    """Rows between clip frames: ``round(rate / fps)``, at least 1 (15 Hz at 4 FPS -> 4)."""
    return max(1, int(round(rate / fps)))


def clip_span(rate: float, frames: int, fps: float) -> int:
    """Rows one clip covers: ``(frames - 1) * stride + 1``."""
    return (frames - 1) * clip_stride(rate, fps) + 1


def motion_stats(states: np.ndarray) -> tuple[float, float, float]:
    """Total xyz path (m), accumulated rotation (rad) and gripper range of ``states [N, 7]``."""
    if len(states) < 2:
        return 0.0, 0.0, 0.0
    a = geometry.actions_from_states(states)
    path = float(np.linalg.norm(a[:, :3], axis=1).sum())
    rot = float(np.linalg.norm(geometry.matrix_to_axis_angle(geometry.euler_to_matrix(a[:, 3:6])), axis=1).sum())
    return path, rot, float(states[:, 6].max() - states[:, 6].min())


def check_episode(ep: Episode, cfg: IndexConfig) -> tuple[str, str, dict[str, float]]:
    """Run the filter pipeline on a readable episode -> ``(status, detail, stats)``."""
    path, rot, grip = motion_stats(ep.states)
    stats = {"motion_m": path, "rotation_rad": rot}
    if cfg.check_decode:
        rows = sorted({0, ep.length - 1})
        try:
            ep.side_frames(rows)
            ep.wrist_frames(rows)
        except MissingCameraError as e:
            return "missing_camera", str(e), stats
        except DataError as e:
            return "unreadable", str(e), stats
    span = clip_span(ep.rate, cfg.frames, cfg.fps)
    for f in cfg.filters:
        if f == "length" and ep.length < span:
            return (
                "too_short",
                f"{ep.length} rows < {span} for {cfg.frames} frames at {cfg.fps} fps ({ep.rate} Hz)",
                stats,
            )
        if f == "motion" and path < cfg.min_motion and rot < cfg.min_rotation and grip < cfg.min_gripper:
            return "idle", f"moves {path:.4f} m, turns {rot:.4f} rad, gripper range {grip:.3f}", stats
        if f == "success" and not cfg.include_failures and ep.meta.get("success") is False:
            return "failure", "episode marked as a failure", stats
    return "ok", "", stats


def _row(unit: str, format: str, path: str, key: str, ep: Episode | None, status: str, detail: str, stats=None) -> dict:
    row = {c: None for c in COLUMNS}
    row.update({"unit": unit, "format": format, "path": path, "key": key, "status": status, "detail": detail})
    row["episode_id"] = f"{path}#{key}" if key else path
    if ep is not None:
        row.update(
            episode_id=str(ep.meta.get("episode_id") or row["episode_id"]),
            length=int(ep.length),
            rate=float(ep.rate),
            side_video=ep.side.path if isinstance(ep.side, VideoFrames) else "",
            wrist_video=ep.wrist.path if isinstance(ep.wrist, VideoFrames) else "",
            task=str(ep.meta.get("task") or ""),
            success=ep.meta.get("success"),
            scene=None if ep.meta.get("scene") is None else str(ep.meta.get("scene")),
        )
    row.update(stats or {})
    return row


def _scan_one(unit, format, path, key, cfg, reader_opts) -> dict:
    ep = None
    try:
        ep = read_episode(path, format=format, episode=key or None, **reader_opts)
        status, detail, stats = check_episode(ep, cfg)
        return _row(unit, format, path, key, ep, status, detail, stats)
    except MissingCameraError as e:
        return _row(unit, format, path, key, None, "missing_camera", str(e))
    except DataError as e:
        return _row(unit, format, path, key, None, "unreadable", str(e))
    finally:
        if ep is not None:
            ep.close()


def _units(root: str, format: str, reader_opts: dict) -> list[tuple[str, Any]]:
    """Scan units: one per episode, or one per shard for RLDS (a shard is read in one pass)."""
    if format == "droid-rlds":
        return [(s, None) for s in find_rlds_shards(root)]
    opts = {k: v for k, v in reader_opts.items() if k not in ("side_camera", "frame_slack")}
    return [(f"{p}#{k}" if k else p, (p, k)) for p, k in list_episodes(root, format, **opts)]


def _scan_unit(unit: str, ref, format: str, cfg: IndexConfig, reader_opts: dict) -> list[dict]:
    if format != "droid-rlds":
        return [_scan_one(unit, format, ref[0], ref[1], cfg, reader_opts)]
    rows, i = [], 0
    side = reader_opts.get("side_camera", "right")
    try:
        for i, (off, rec) in enumerate(iter_tfrecord(unit)):
            key, where = f"{i}:{off}", f"{unit}#{i}"
            try:
                ep = rlds_episode_from_example(parse_example(rec, f"{unit}@{off}"), where, side)
                status, detail, stats = check_episode(ep, cfg)
                rows.append(_row(unit, format, unit, key, ep, status, detail, stats))
            except MissingCameraError as e:
                rows.append(_row(unit, format, unit, key, None, "missing_camera", str(e)))
            except DataError as e:
                rows.append(_row(unit, format, unit, key, None, "unreadable", str(e)))
    except DataError as e:  # the shard itself is truncated/corrupt from here on
        rows.append(_row(unit, format, unit, f"{len(rows)}:", None, "unreadable", str(e)))
    return rows


def _write_table(rows: list[dict], meta: dict, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {
        "length": pa.int64(),
        "rate": pa.float64(),
        "success": pa.bool_(),
        "motion_m": pa.float64(),
        "rotation_rad": pa.float64(),
    }
    cols = {c: pa.array([r[c] for r in rows], type=types.get(c, pa.string())) for c in COLUMNS}
    table = pa.table(cols).replace_schema_metadata({b"duetwm_index": json.dumps(meta).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def load_index(path: str | os.PathLike) -> tuple[list[dict], dict]:
    """All rows and the metadata (format, root, reader options, filter config) of an index file."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: index file not found (run `duet data index`)")
    try:
        table = pq.read_table(path)
        meta = json.loads((table.schema.metadata or {}).get(b"duetwm_index", b"null"))
    except Exception as e:
        raise DataError(f"{path}: unreadable index ({type(e).__name__}: {e})") from None
    if not isinstance(meta, dict) or meta.get("version") != INDEX_VERSION:
        raise DataError(f"{path}: not a duetwm index (version {INDEX_VERSION}); rebuild it with `duet data index`")
    return table.to_pylist(), meta


def _unique_ids(rows: list[dict]) -> None:
    """Make ``episode_id`` unique (datasets occasionally repeat one) by appending the key."""
    seen = Counter(r["episode_id"] for r in rows)
    for r in rows:
        if seen[r["episode_id"]] > 1:
            r["episode_id"] = f"{r['episode_id']}#{r['path']}#{r['key']}"


def build_index(
    root: str | os.PathLike,
    format: str,
    out: str | os.PathLike | None = None,
    cfg: IndexConfig | None = None,
    reader_options: dict | None = None,
    progress: bool = True,
    flush_seconds: float = 30.0,
) -> tuple[list[dict], dict]:
    """Scan ``root`` and return ``(rows, meta)``; with ``out``, write the index there (resumably).

    ``reader_options`` go to :func:`read_episode` (``side_camera``, LeRobot keys, ``frame_slack``).
    """
    from tqdm import tqdm

    cfg = cfg or IndexConfig()
    reader_options = dict(reader_options or {})
    root = str(root)
    meta = {
        "version": INDEX_VERSION,
        "format": format,
        "root": os.path.abspath(root),
        "reader_options": reader_options,
        "filters": dataclasses.asdict(cfg),
    }
    meta["filters"]["filters"] = list(cfg.filters)
    done: dict[str, list[dict]] = {}
    partial = Path(str(out) + ".partial.parquet") if out else None
    if out:
        for prev in (Path(out), partial):
            if prev.exists():
                try:
                    rows, pmeta = load_index(prev)
                except DataError:
                    continue
                if {k: pmeta.get(k) for k in meta} == meta:  # same options: reuse what was scanned
                    for r in rows:
                        done.setdefault(r["unit"], []).append(r)
    units = _units(root, format, reader_options)
    todo = [(u, ref) for u, ref in units if u not in done]
    results = {u: done[u] for u, _ in units if u in done}
    last_flush = time.monotonic()
    bar = tqdm(todo, desc=f"index {format}", unit="ep" if format != "droid-rlds" else "shard", disable=not progress)
    for unit, ref in bar:
        results[unit] = _scan_unit(unit, ref, format, cfg, reader_options)
        if partial is not None and time.monotonic() - last_flush > flush_seconds:
            _write_table([r for rs in results.values() for r in rs], meta, partial)
            last_flush = time.monotonic()
    rows = [r for u, _ in units for r in results[u]]
    _unique_ids(rows)
    meta["counts"] = dict(Counter(r["status"] for r in rows))
    if out:
        _write_table(rows, meta, Path(out))
        if partial.exists():
            partial.unlink()
    return rows, meta


def summary(rows: list[dict]) -> dict[str, Any]:
    """Counts per status, usable episodes and rows (for the CLI's table and JSON)."""
    counts = Counter(r["status"] for r in rows)
    ok = [r for r in rows if r["status"] == "ok"]
    return {
        "episodes": len(rows),
        "usable": len(ok),
        "usable_rows": int(sum(r["length"] or 0 for r in ok)),
        "counts": {k: counts.get(k, 0) for k in REASONS if counts.get(k, 0)}
        | {k: v for k, v in counts.items() if k not in REASONS},
    }


def iter_usable(rows: list[dict]) -> Iterator[dict]:
    yield from (r for r in rows if r["status"] == "ok")
