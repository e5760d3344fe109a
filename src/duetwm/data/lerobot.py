"""LeRobotDataset v3.0, read and written with pyarrow + PyAV (the ``lerobot`` package needs Python >= 3.12).

Layout written by :class:`LeRobotWriter` (one data file and one video file per episode, which v3.0
allows; ``chunks_size`` files per chunk folder)::

    meta/info.json                          codebase_version "v3.0", fps, features, path templates, totals
    meta/episodes/chunk-000/file-000.parquet one row per episode: length, tasks, data/video file indices,
                                             from/to timestamps, per-episode stats, our ``duet/extra``
    meta/tasks.parquet                      task text -> task_index
    meta/stats.json                         per-feature min/max/mean/std/count over all frames
    data/chunk-XXX/file-YYY.parquet         one row per frame
    videos/{camera_key}/chunk-XXX/file-YYY.mp4

Every file is written to ``name.tmp`` and renamed, and the episodes table (the source of truth for
what exists) is updated last, so a killed collector loses at most the episode in progress.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from duetwm import geometry
from duetwm.core import HUB_ID, atomic_path, write_json
from duetwm.data.episode import Episode, JpegFrames, MissingCameraError, VideoFrames, check_frame_count
from duetwm.data.video import encode_video
from duetwm.errors import DataError

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
EXTRA_COLUMN = "duet/extra"
_CODEC_NAMES = {"libx264": "h264", "libx264rgb": "h264", "libsvtav1": "av1", "libaom-av1": "av1", "libx265": "hevc"}


def _pa():
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


def _json_default(o: Any) -> Any:
    """numpy scalars and arrays in ``extra`` become plain JSON numbers and lists."""
    if isinstance(o, (np.generic, np.ndarray)):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _write_parquet(path: Path, table) -> None:
    _, pq = _pa()
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's q01 q10 q50 q90 q99 (its quantile normalisation)
QUANTILE_NAMES = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILE_NAMES)
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension stats of ``x [N, D]`` (or ``[N]``, then shaped ``[1]``) as LeRobot computes them."""
    x = np.asarray(x, dtype=np.float64)
    x = x.reshape(len(x), -1)
    s = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    # LeRobot's quantile is the smallest value whose cumulative count reaches q * N (read off a fine histogram)
    return s | dict(zip(QUANTILE_NAMES, np.quantile(x, QUANTILES, axis=0, method="inverted_cdf")))


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of ``uint8 [N, H, W, 3]`` over every pixel, in [0, 1], shaped ``[3, 1, 1]`` as LeRobot
    stores them (``count``: frames). Exact, from each channel's histogram of the 256 values."""
    values = np.arange(256, dtype=np.float64)
    out: dict[str, list] = {name: [] for name in STAT_NAMES if name != "count"}
    for c in range(3):
        hist = np.bincount(frames[..., c].reshape(-1), minlength=256).astype(np.float64)
        total = hist.sum()
        mean = (hist * values).sum() / total
        present = np.flatnonzero(hist)
        out["min"].append(values[present[0]])
        out["max"].append(values[present[-1]])
        out["mean"].append(mean)
        out["std"].append(np.sqrt((hist * (values - mean) ** 2).sum() / total))
        cum = np.cumsum(hist)
        for name, q in zip(QUANTILE_NAMES, QUANTILES):  # as _stats: the first value whose count reaches q * N
            out[name].append(values[np.searchsorted(cum, q * total, side="left")])
    return {k: (np.asarray(v) / 255.0).reshape(3, 1, 1) for k, v in out.items()} | {"count": np.array([len(frames)])}


def _merge_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, list]:
    """Combine per-episode stats into dataset stats as LeRobot's ``aggregate_stats`` does: parallel
    mean/variance, and quantiles as the count-weighted mean of the episodes' (where every episode has them)."""
    counts = np.array([float(p["count"][0]) for p in parts])
    total = counts.sum()
    w = (counts / total).reshape(-1, *([1] * np.asarray(parts[0]["mean"]).ndim))
    means = np.stack([np.asarray(p["mean"], dtype=np.float64) for p in parts])
    stds = np.stack([np.asarray(p["std"], dtype=np.float64) for p in parts])
    mean = (w * means).sum(0)
    var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
    out = {
        "min": np.min(np.stack([p["min"] for p in parts]), 0).tolist(),
        "max": np.max(np.stack([p["max"] for p in parts]), 0).tolist(),
        "mean": mean.tolist(),
        "std": np.sqrt(np.maximum(var, 0)).tolist(),
        "count": [int(total)],
    }
    for name in QUANTILE_NAMES:
        if all(name in p for p in parts):
            out[name] = (w * np.stack([np.asarray(p[name], dtype=np.float64) for p in parts])).sum(0).tolist()
    return out


def _num(x: float) -> int | float:
    return int(x) if float(x).is_integer() else float(x)


class LeRobotWriter:
    """Append episodes to a LeRobot v3.0 dataset at ``root`` (creating it, or resuming an existing one).

    Args:
        root: dataset folder.
        fps: control rate of the episodes (frames per second of the videos).
        image_size: ``(H, W)`` of every camera frame.
        camera_keys: feature keys of the side and wrist videos, in that order.
        state_key, action_key: feature keys of the 7-D state and action.
        robot_type: stored in info.json.
        codec, pix_fmt, crf, gop: video encoding (see :func:`duetwm.data.video.encode_video`);
            the default is widely decodable H.264 yuv420p at high quality with a keyframe every 8 frames.
        chunks_size: files per chunk folder.
        state_dtype: ``float32`` (LeRobot's usual) or ``float64`` (exact round trip of float64 states).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        fps: float,
        image_size: tuple[int, int] = (224, 224),
        camera_keys: tuple[str, str] = ("observation.images.side", "observation.images.wrist"),
        state_key: str = "observation.state",
        action_key: str = "action",
        robot_type: str = "franka",
        codec: str = "libx264",
        pix_fmt: str = "yuv420p",
        crf: int | None = 18,
        gop: int = 8,
        chunks_size: int = 1000,
        state_dtype: str = "float32",
    ):
        if fps <= 0:
            raise DataError(f"LeRobotWriter: fps must be > 0, got {fps}")
        if len(camera_keys) != 2:
            raise DataError(f"LeRobotWriter: camera_keys must name the side and the wrist camera, got {camera_keys}")
        if state_dtype not in ("float32", "float64"):
            raise DataError(f"LeRobotWriter: state_dtype must be float32 or float64, got {state_dtype!r}")
        self.root = Path(root)
        self.fps = float(fps)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.camera_keys = tuple(camera_keys)
        self.state_key, self.action_key = state_key, action_key
        self.robot_type = robot_type
        self.video = {"codec": codec, "pix_fmt": pix_fmt, "crf": crf, "gop": gop}
        self.chunks_size = int(chunks_size)
        self.state_dtype = state_dtype
        self._episodes: list[dict[str, Any]] = []  # rows of the episodes table
        self._tasks: dict[str, int] = {}
        self._closed = False
        self.root.mkdir(parents=True, exist_ok=True)
        if (self.root / "meta" / "info.json").exists():
            self._resume()

    # -- resuming -------------------------------------------------------------------------------
    def _resume(self) -> None:
        where = self.root / "meta" / "info.json"
        try:
            info = json.loads(where.read_text())
        except (OSError, ValueError) as e:  # ValueError: JSONDecodeError, bad UTF-8
            raise DataError(f"{where}: cannot append, unreadable info.json ({e})") from None
        if not isinstance(info, dict) or "fps" not in info:
            raise DataError(f"{where}: cannot append, info.json is not a LeRobot info object with 'fps'")
        if info.get("codebase_version") != CODEBASE_VERSION:
            raise DataError(f"{where}: codebase_version {info.get('codebase_version')!r}, can only append to v3.0")
        if abs(float(info["fps"]) - self.fps) > 1e-9:
            raise DataError(f"{where}: existing dataset has fps {info['fps']}, writer was opened with {self.fps}")
        feats = info.get("features", {})
        for key in self.camera_keys:
            if key not in feats:
                raise DataError(f"{where}: existing dataset has no camera {key!r} (has {sorted(feats)})")
            if tuple(feats[key]["shape"][:2]) != self.image_size:
                raise DataError(
                    f"{where}: camera {key!r} is {feats[key]['shape'][:2]}, writer has {list(self.image_size)}"
                )
        for key in (self.state_key, self.action_key):
            if key not in feats:
                raise DataError(f"{where}: existing dataset has no feature {key!r}")
        self.state_dtype = feats[self.state_key]["dtype"]
        self.chunks_size = int(info.get("chunks_size", self.chunks_size))
        _, pq = _pa()
        ep_path = self.root / EPISODES_PATH
        if ep_path.exists():
            self._episodes = pq.read_table(ep_path).to_pylist()
        tasks_path = self.root / "meta" / "tasks.parquet"
        if tasks_path.exists():
            t = pq.read_table(tasks_path).to_pydict()
            self._tasks = dict(zip(t["task"], t["task_index"]))
        for e in self._episodes:  # tasks.parquet is written after the episodes table: catch up if a kill came between
            for task in e.get("tasks") or []:
                self._tasks.setdefault(task, len(self._tasks))

    # -- public API -----------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return int(sum(e["length"] for e in self._episodes))

    def episode_extras(self) -> list[dict]:
        """The ``extra`` dict stored with each episode, in episode order (lets collectors skip done seeds)."""
        return [json.loads(e.get(EXTRA_COLUMN) or "{}") for e in self._episodes]

    def add_episode(
        self,
        side: np.ndarray,
        wrist: np.ndarray,
        states: np.ndarray,
        actions: np.ndarray | None = None,
        task: str = "",
        extra: dict | None = None,
    ) -> int:
        """Write one episode (durable when this returns) and return its ``episode_index``.

        ``side``/``wrist`` ``uint8 [N, H, W, 3]``, ``states [N, 7]``; ``actions [N, 7]`` or ``None``
        (then ``actions_from_states(states)`` with a zero last row). ``extra`` must be JSON-serialisable.
        """
        if self._closed:
            raise DataError(f"{self.root}: writer is closed")
        side, wrist = np.asarray(side), np.asarray(wrist)
        states = np.asarray(states, dtype=np.float64)
        n = len(states)
        where = f"{self.root}: episode {self.num_episodes}"
        if states.ndim != 2 or states.shape[1] != 7 or n < 1:
            raise DataError(f"{where}: states must be [N, 7] with N >= 1, got {list(states.shape)}")
        if not np.isfinite(states).all():
            raise DataError(f"{where}: states contain NaN or inf")
        for name, frames in (("side", side), ("wrist", wrist)):
            if frames.dtype != np.uint8 or frames.shape != (n, *self.image_size, 3):
                raise DataError(
                    f"{where}: {name} frames must be uint8 [{n}, {self.image_size[0]}, {self.image_size[1]}, 3], "
                    f"got {frames.dtype} {list(frames.shape)}"
                )
        if actions is None:
            actions = np.zeros((n, 7))
            actions[:-1] = geometry.actions_from_states(states)
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (n, 7):
            raise DataError(f"{where}: actions must be [{n}, 7], got {list(actions.shape)}")
        try:
            extra_json = json.dumps(extra or {}, default=_json_default)
        except TypeError as e:
            raise DataError(f"{where}: extra is not JSON-serialisable ({e})") from None

        pa, _ = _pa()
        ep = self.num_episodes
        chunk, file = ep // self.chunks_size, ep % self.chunks_size
        start = self.num_frames
        if task not in self._tasks:
            self._tasks[task] = len(self._tasks)
        stats: dict[str, dict[str, np.ndarray]] = {}
        row: dict[str, Any] = {"episode_index": ep, "tasks": [task], "length": n}
        # 1. videos
        for key, frames in zip(self.camera_keys, (side, wrist)):
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            encode_video(path, frames, self.fps, **self.video)
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = file
            row[f"videos/{key}/from_timestamp"] = 0.0
            row[f"videos/{key}/to_timestamp"] = n / self.fps
            stats[key] = _image_stats(frames)
        # 2. frame table
        fdt = pa.float32() if self.state_dtype == "float32" else pa.float64()
        npdt = np.float32 if self.state_dtype == "float32" else np.float64
        frame_index = np.arange(n, dtype=np.int64)
        table = pa.table(
            {
                self.state_key: pa.array(list(states.astype(npdt)), type=pa.list_(fdt, 7)),
                self.action_key: pa.array(list(actions.astype(npdt)), type=pa.list_(fdt, 7)),
                "timestamp": pa.array((frame_index / self.fps).astype(np.float32)),
                "frame_index": pa.array(frame_index),
                "episode_index": pa.array(np.full(n, ep, dtype=np.int64)),
                "index": pa.array(start + frame_index),
                "task_index": pa.array(np.full(n, self._tasks[task], dtype=np.int64)),
            }
        )
        _write_parquet(self.root / DATA_PATH.format(chunk_index=chunk, file_index=file), table)
        stats[self.state_key] = _stats(states.astype(npdt))
        stats[self.action_key] = _stats(actions.astype(npdt))
        for key in INDEX_FEATURES:  # LeRobot keeps stats of these too
            stats[key] = _stats(table.column(key).to_numpy())
        row.update({"data/chunk_index": chunk, "data/file_index": file})
        row.update({"dataset_from_index": start, "dataset_to_index": start + n})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        for key, s in stats.items():
            for name, v in s.items():
                row[f"stats/{key}/{name}"] = np.asarray(v).reshape(-1).tolist()
        row[EXTRA_COLUMN] = extra_json
        # 3. metadata, episodes table first (it is what resuming and reading trust)
        self._episodes.append(row)
        try:
            self._write_meta()
        except BaseException:
            self._episodes.pop()
            raise
        return ep

    def close(self) -> None:
        if not self._closed:
            self._write_meta()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- metadata -------------------------------------------------------------------------------
    def _features(self) -> dict[str, Any]:
        h, w = self.image_size
        feats: dict[str, Any] = {}
        for key in self.camera_keys:
            feats[key] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": _CODEC_NAMES.get(self.video["codec"], self.video["codec"]),
                    "video.pix_fmt": self.video["pix_fmt"],
                    "video.is_depth_map": False,
                    "video.fps": _num(self.fps),
                    "video.channels": 3,
                    "has_audio": False,
                },
            }
        feats[self.state_key] = {"dtype": self.state_dtype, "shape": [7], "names": list(geometry.STATE_NAMES)}
        feats[self.action_key] = {"dtype": self.state_dtype, "shape": [7], "names": list(geometry.ACTION_NAMES)}
        for key in ("timestamp",):
            feats[key] = {"dtype": "float32", "shape": [1], "names": None}
        for key in ("frame_index", "episode_index", "index", "task_index"):
            feats[key] = {"dtype": "int64", "shape": [1], "names": None}
        return feats

    def _write_meta(self) -> None:
        pa, _ = _pa()
        meta = self.root / "meta"
        if self._episodes:
            # every row's columns (from_pylist keeps only the first row's: an episode resumed from an older
            # dataset may lack the stats columns later episodes have)
            columns = list(dict.fromkeys(k for e in self._episodes for k in e))
            rows = [{k: e.get(k) for k in columns} for e in self._episodes]
            _write_parquet(self.root / EPISODES_PATH, pa.Table.from_pylist(rows))
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        task_table = pa.table({"task_index": [i for _, i in tasks], "task": [t for t, _ in tasks]})
        pandas_meta = {  # so that pandas readers (lerobot) see "task" as the index, as lerobot writes it
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": "task",
                    "field_name": "task",
                    "pandas_type": "unicode",
                    "numpy_type": "object",
                    "metadata": None,
                },
            ],
            "pandas_version": "2.2.0",
        }
        task_table = task_table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
        _write_parquet(meta / "tasks.parquet", task_table)
        stats = {}
        for key in (*self.camera_keys, self.state_key, self.action_key, *INDEX_FEATURES):
            shape = (3, 1, 1) if key in self.camera_keys else (-1,)
            parts = [
                {
                    n: np.asarray(e[f"stats/{key}/{n}"]).reshape(shape if n != "count" else (-1,))
                    for n in STAT_NAMES
                    if e.get(f"stats/{key}/{n}") is not None
                }
                for e in self._episodes
                if e.get(f"stats/{key}/mean") is not None
            ]
            if parts and len(parts) == len(self._episodes):  # not for episodes written before a feature had stats
                stats[key] = _merge_stats(parts)
        write_json(meta / "stats.json", stats)
        total_frames = self.num_frames
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": self.num_episodes,
            "total_frames": total_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": _num(self.fps),
            "splits": {"train": f"0:{self.num_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": self._features(),
        }
        write_json(meta / "info.json", info)


# ---------------------------------------------------------------------------------------------
# Hub repo ids
# ---------------------------------------------------------------------------------------------
def lerobot_home() -> Path:
    """Where LeRobot keeps datasets by repo id: ``$HF_LEROBOT_HOME``, else ``$HF_HOME/lerobot``
    (``~/.cache/huggingface/lerobot``)."""
    if os.environ.get("HF_LEROBOT_HOME"):
        return Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    return Path(os.environ.get("HF_HOME", "~/.cache/huggingface")).expanduser() / "lerobot"


def resolve_dataset_root(root: str, revision: str | None = None) -> str:
    """A LeRobot dataset root: ``root`` itself when it exists on disk, else, for a hub repo id ``user/name``,
    LeRobot's local copy ``lerobot_home()/user/name``, downloaded there first (as LeRobot does, at the
    codebase-version tag ``v3.0`` unless ``revision`` is given) when it is missing. Offline
    (``HF_HUB_OFFLINE=1``) a missing copy is a :class:`DataError`."""
    if Path(root).exists() or not HUB_ID.match(root):
        return root
    local = lerobot_home() / root
    if (local / "meta" / "info.json").is_file():
        return str(local)
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        snapshot_download(root, repo_type="dataset", revision=revision or CODEBASE_VERSION, local_dir=local)
    except LocalEntryNotFoundError:
        raise DataError(
            f"{root}: not a local dataset, not in {local} and the hub is offline (HF_HUB_OFFLINE=1 or no network)"
        ) from None
    except (HfHubHTTPError, OSError) as e:
        raise DataError(f"{root}: not a local dataset, and downloading hub dataset {root!r} failed ({e})") from None
    return str(local)


def push_dataset(root: str | os.PathLike, repo_id: str, private: bool = False) -> str:
    """Upload a dataset to hub dataset repo ``repo_id`` and tag the commit ``v3.0`` (the codebase version
    LeRobot resolves a dataset's revision by); returns the commit URL."""
    from huggingface_hub import HfApi

    LeRobotDataset(root)  # refuse to upload something that does not read back
    api = HfApi()
    api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
    info = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=str(root), commit_message="duet collect")
    from huggingface_hub.errors import HfHubHTTPError

    try:  # move the tag to this commit (a tag left on an older upload would keep serving the old data)
        api.delete_tag(repo_id, tag=CODEBASE_VERSION, repo_type="dataset")
    except HfHubHTTPError:  # no such tag yet
        pass
    api.create_tag(repo_id, tag=CODEBASE_VERSION, repo_type="dataset", revision=info.oid)
    return str(info)


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------
class LeRobotDataset:
    """Read-only view of a v3.0 dataset: ``info``, ``episodes`` (rows of the episodes table), ``episode(i)``.

    Keys are configurable so that both our writer's output and the DROID port read:
    ``side_key="observation.images.exterior_1_left"``, ``wrist_key="observation.images.wrist_left"``,
    ``state_key="observation.state.cartesian_position"``, ``gripper_key="observation.state.gripper_position"``.
    The state feature has 7 values (pose + gripper) or 6 (pose; then ``gripper_key`` is required).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        side_key: str = "observation.images.side",
        wrist_key: str = "observation.images.wrist",
        state_key: str = "observation.state",
        gripper_key: str | None = None,
    ):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.exists():
            raise DataError(f"{self.root}: not a LeRobot dataset (meta/info.json is missing)")
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{info_path}: corrupt JSON ({e})") from None
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DataError(f"{info_path}: codebase_version {version!r}; only LeRobot v3.x is supported")
        for field in ("fps", "features", "data_path"):
            if field not in self.info:
                raise DataError(f"{info_path}: missing field {field!r}")
        self.fps = float(self.info["fps"])
        feats = self.info["features"]
        self.side_key, self.wrist_key, self.state_key, self.gripper_key = side_key, wrist_key, state_key, gripper_key
        for key, what in ((side_key, "side camera"), (wrist_key, "wrist camera"), (state_key, "state")):
            if key not in feats:
                raise DataError(f"{info_path}: {what} feature {key!r} not found (features: {sorted(feats)})")
        for key in (side_key, wrist_key):
            if feats[key].get("dtype") not in ("video", "image"):
                raise DataError(
                    f"{info_path}: camera {key!r} has dtype {feats[key].get('dtype')!r}; expected video or image"
                )
        width = int(np.prod(feats[state_key].get("shape", [0])))
        if gripper_key is None and width != 7:
            raise DataError(f"{info_path}: state {state_key!r} has {width} values; give gripper_key for a 6-D pose")
        if gripper_key is not None and (gripper_key not in feats or width != 6):
            raise DataError(
                f"{info_path}: gripper_key {gripper_key!r} needs a 6-D {state_key!r} and an existing feature"
            )
        self.episodes = self._read_episodes_table()
        self._by_index = {int(r["episode_index"]): r for r in self.episodes}

    def _read_episodes_table(self) -> list[dict[str, Any]]:
        _, pq = _pa()
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DataError(f"{self.root}: meta/episodes/*/*.parquet is missing")
        rows = []
        for f in files:
            try:
                cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
                rows += pq.read_table(f, columns=cols).to_pylist()
            except Exception as e:  # pyarrow raises ArrowInvalid, OSError for corrupt files
                raise DataError(f"{f}: unreadable episodes table ({e})") from None
        rows.sort(key=lambda r: r["episode_index"])
        return rows

    def __len__(self) -> int:
        return len(self.episodes)

    def _row(self, i: int) -> dict[str, Any]:
        r = self._by_index.get(int(i))
        if r is None:
            raise DataError(f"{self.root}: no episode {i} (has {len(self.episodes)})")
        return r

    def video_path(self, i: int, key: str) -> tuple[Path, float]:
        """Path of camera ``key``'s video for episode ``i`` and the episode's start time in it."""
        r = self._row(i)
        try:
            chunk, file = r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]
        except KeyError:
            raise DataError(f"{self.root}: episodes table has no video entry for {key!r}") from None
        template = self.info.get("video_path", VIDEO_PATH)
        path = self.root / template.format(video_key=key, chunk_index=chunk, file_index=file)
        return path, float(r.get(f"videos/{key}/from_timestamp") or 0.0)

    def _image_bytes(self, cells: list, order: np.ndarray, key: str, where: Path) -> list[bytes]:
        """The encoded frames of an ``image`` feature: ``{"bytes", "path"}`` structs (the bytes, or a file
        relative to the dataset root), in frame order."""
        out = []
        for r in order.tolist():
            cell = cells[r] or {}
            if cell.get("bytes"):
                out.append(cell["bytes"])
            elif cell.get("path"):
                f = self.root / cell["path"]
                if not f.is_file():
                    raise MissingCameraError(f"{f}: image of camera {key!r} is missing")
                out.append(f.read_bytes())
            else:
                raise DataError(f"{where}: camera {key!r} has an empty image cell (frame row {r})")
        return out

    def _read_rows(self, i: int, extra_cols: list[str]):
        """``(episodes-table row, data table, frame order, states float64 [n, 7], data file)`` of episode
        ``i``: its rows of its data file, with the state columns and ``extra_cols``."""
        _, pq = _pa()
        r = self._row(i)
        n = int(r["length"])
        path = self.root / self.info["data_path"].format(
            chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
        )
        cols = [self.state_key] + ([self.gripper_key] if self.gripper_key else []) + extra_cols
        try:
            table = pq.read_table(
                path, columns=cols + ["episode_index", "frame_index"], filters=[("episode_index", "=", i)]
            )
        except FileNotFoundError:
            raise DataError(f"{path}: data file of episode {i} is missing") from None
        except Exception as e:
            raise DataError(f"{path}: unreadable data file ({type(e).__name__}: {e})") from None
        if table.num_rows != n:
            raise DataError(f"{path}: episode {i} has {table.num_rows} frames, the episodes table says {n}")
        order = np.argsort(np.asarray(table.column("frame_index")))
        pose = np.asarray(table.column(self.state_key).to_pylist(), dtype=np.float64)[order]
        if self.gripper_key:
            g = np.asarray(table.column(self.gripper_key).to_pylist(), dtype=np.float64).reshape(n, -1)[order, :1]
            pose = np.concatenate([pose.reshape(n, 6), g], 1)
        states = pose.reshape(n, 7).copy()
        if not np.isfinite(states).all():
            raise DataError(f"{path}: states of episode {i} contain NaN or inf")
        states[:, 6] = np.clip(states[:, 6], 0.0, 1.0)
        return r, table, order, states, path

    def states(self, i: int) -> np.ndarray:
        """``float64 [n, 7]`` states of episode ``i`` from its data file alone (no video is opened)."""
        return self._read_rows(i, [])[3]

    def episode(self, i: int) -> Episode:
        feats = self.info["features"]
        image_keys = [k for k in (self.side_key, self.wrist_key) if feats[k]["dtype"] == "image"]
        r, table, order, states, path = self._read_rows(i, list(dict.fromkeys(image_keys)))
        n = len(states)
        cams = {}
        for view, key in (("side", self.side_key), ("wrist", self.wrist_key)):
            if key in image_keys:  # one encoded image (PNG / JPEG) per frame in the data file
                cams[view] = JpegFrames(self._image_bytes(table.column(key).to_pylist(), order, key, path), key)
                continue
            vpath, t0 = self.video_path(i, key)
            if not vpath.exists():
                raise MissingCameraError(f"{vpath}: video of camera {key!r} for episode {i} is missing")
            cams[view] = VideoFrames(str(vpath), num_frames=None, start_time=t0)
            available = cams[view].reader.num_frames - cams[view].reader.index_at_time(t0)
            if available < n:
                check_frame_count(n, available, key, str(vpath), slack=0)
            cams[view]._num = n
        extra = json.loads(r.get(EXTRA_COLUMN) or "{}")
        tasks = r.get("tasks") or []
        meta = {
            "source": "lerobot",
            "path": str(self.root),
            "episode_id": f"{self.root.name}/{i:06d}",
            "task": tasks[0] if tasks else "",
            "success": extra.get("success"),
            "scene": extra.get("scene"),
            "episode_index": i,
            "extra": extra,
            "cameras": {"side": self.side_key, "wrist": self.wrist_key},
        }
        return Episode(states=states, rate=self.fps, side=cams["side"], wrist=cams["wrist"], meta=meta)
