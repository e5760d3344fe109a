"""RoboArena evaluation dumps: per session a ``metadata.yaml`` and, per policy run, files sharing a
prefix ``{policy}_{time}_``: ``video_left.mp4``, ``video_right.mp4``, ``video_wrist.mp4`` and
``npz_file.npz`` (``data``: an object array with one dict per 15 Hz step holding
``cartesian_position`` (6), ``gripper_position`` (1), ``joint_position`` (7), ``action`` (8)).

The MP4s claim 10 fps but hold one frame per 15 Hz step, so frames are indexed by step, never by
time. The npz is a pickled object array: only read dumps you trust.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from duetwm.data.episode import Episode, MissingCameraError, VideoFrames, check_frame_count
from duetwm.errors import DataError

ROBOARENA_RATE = 15.0
NPZ_SUFFIX = "_npz_file.npz"
VIDEO_SUFFIX = {"left": "_video_left.mp4", "right": "_video_right.mp4", "wrist": "_video_wrist.mp4"}


def find_roboarena(root: str | os.PathLike) -> list[str]:
    """Every run (its ``*_npz_file.npz``) under ``root``, sorted. ``root`` may be one npz."""
    root = Path(root)
    if root.is_file():
        return [str(root)]
    return sorted(str(p) for p in root.rglob(f"*{NPZ_SUFFIX}"))


def _session_metadata(folder: Path) -> dict[str, Any]:
    import yaml

    for d in (folder, *folder.parents[:2]):
        f = d / "metadata.yaml"
        if f.exists():
            try:
                data = yaml.safe_load(f.read_text()) or {}
            except yaml.YAMLError as e:
                raise DataError(f"{f}: corrupt YAML ({e})") from None
            return data if isinstance(data, dict) else {}
    return {}


def _find_value(obj: Any, keys: tuple[str, ...]) -> Any:
    """First value under any of ``keys`` in a nested dict/list (metadata layouts vary between dumps)."""
    if isinstance(obj, dict):
        for k in keys:
            if k in obj and not isinstance(obj[k], (dict, list)):
                return obj[k]
        for v in obj.values():
            r = _find_value(v, keys)
            if r is not None:
                return r
    elif isinstance(obj, list):
        for v in obj:
            r = _find_value(v, keys)
            if r is not None:
                return r
    return None


def _policy_entry(meta: dict, policy: str) -> Any:
    """The part of the session metadata that talks about ``policy`` (or the whole metadata)."""

    def walk(obj):
        if isinstance(obj, dict):
            if any(str(v) == policy for v in obj.values() if not isinstance(v, (dict, list))):
                return obj
            for k, v in obj.items():
                if str(k) == policy and isinstance(v, dict):
                    return v
                r = walk(v)
                if r is not None:
                    return r
        elif isinstance(obj, list):
            for v in obj:
                r = walk(v)
                if r is not None:
                    return r
        return None

    return walk(meta)


def read_roboarena(path: str | os.PathLike, side_camera: str = "right") -> Episode:
    """One RoboArena run, given its ``*_npz_file.npz`` (or its prefix) -> :class:`Episode`."""
    path = Path(path)
    if not str(path).endswith(NPZ_SUFFIX):
        path = Path(str(path) + NPZ_SUFFIX)
    if side_camera not in ("right", "left"):
        raise DataError(f"{path}: RoboArena side_camera must be 'right' or 'left', got {side_camera!r}")
    if not path.exists():
        raise DataError(f"{path}: RoboArena npz file not found")
    prefix = str(path)[: -len(NPZ_SUFFIX)]
    try:
        with np.load(path, allow_pickle=True) as z:
            if "data" not in z.files:
                raise DataError(f"{path}: npz has no 'data' array (has {z.files})")
            steps = list(z["data"])
    except DataError:
        raise
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError, pickle errors
        raise DataError(f"{path}: unreadable npz ({type(e).__name__}: {e})") from None
    if not steps:
        raise DataError(f"{path}: 'data' has no steps")
    try:
        pose = np.stack([np.asarray(s["cartesian_position"], dtype=np.float64).reshape(6) for s in steps])
        grip = np.stack([np.asarray(s["gripper_position"], dtype=np.float64).reshape(-1)[:1] for s in steps])
    except (KeyError, TypeError, IndexError) as e:
        raise DataError(f"{path}: a step lacks cartesian_position/gripper_position ({type(e).__name__}: {e})") from None
    except ValueError as e:
        raise DataError(f"{path}: bad cartesian_position/gripper_position shape ({e})") from None
    cams = {}
    for view, cam in (("side", side_camera), ("wrist", "wrist")):
        vpath = prefix + VIDEO_SUFFIX[cam]
        if not os.path.exists(vpath):
            raise MissingCameraError(f"{path}: camera {cam} is missing ({vpath})")
        cams[view] = VideoFrames(vpath)
    n = len(pose)
    for view, src in cams.items():
        n = min(n, check_frame_count(len(pose), src.num_frames, view, src.path, slack=1))
    for src in cams.values():
        src._num = n
    states = np.concatenate([pose, np.clip(grip, 0.0, 1.0)], 1)[:n]
    name = Path(prefix).name
    policy = name.split("_")[0]
    smeta = _session_metadata(path.parent)
    entry = _policy_entry(smeta, policy) or {}
    task = _find_value(smeta, ("language_instruction", "task", "prompt", "instruction"))
    partial = _find_value(entry, ("partial_success", "progress"))
    success = None
    if partial is not None:
        try:
            p = float(partial)
            success = p >= (100.0 if p > 1.0 else 1.0)
        except (TypeError, ValueError):
            success = None
    meta = {
        "source": "roboarena",
        "path": str(path),
        "episode_id": f"{path.parent.name}/{name}",
        "task": "" if task is None else str(task),
        "success": success,
        "scene": path.parent.name,
        "policy": policy,
        "partial_success": partial,
        "cameras": {"side": side_camera},
    }
    return Episode(states=states, rate=ROBOARENA_RATE, side=cams["side"], wrist=cams["wrist"], meta=meta)
