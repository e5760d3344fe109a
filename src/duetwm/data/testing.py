"""Tiny datasets in the exact on-disk formats, with known poses and row-coded frames (for tests).

Every frame written here encodes its episode row and camera in three vertical bands
(:func:`row_frame`), so a test can decode a clip and check that frame i is the frame of the
expected row from the expected camera (:func:`decode_row`), through lossy codecs too.
Other stages' tests may use these writers to make small episodes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from duetwm.data.video import encode_jpeg, encode_video

# Camera ids coded into the third band of every frame.
CAMERA_IDS = {"ext1": 1, "ext2": 2, "wrist": 3, "left": 1, "right": 2, "side": 1}


def row_frame(row: int, camera: int, h: int = 32, w: int = 48) -> np.ndarray:
    """``uint8 [h, w, 3]``: bands (row // 16), (row % 16), camera, each as 16 * v + 8 (robust to +-7)."""
    if not 0 <= row < 256 or not 0 <= camera < 16:
        raise ValueError(f"row {row} / camera {camera} cannot be coded (row < 256, camera < 16)")
    f = np.empty((h, w, 3), np.uint8)
    third = w // 3
    f[:, :third] = (row // 16) * 16 + 8
    f[:, third : 2 * third] = (row % 16) * 16 + 8
    f[:, 2 * third :] = camera * 16 + 8
    return f


def decode_row(frame: np.ndarray) -> tuple[int, int]:
    """Inverse of :func:`row_frame` on a possibly resized / lossy frame -> ``(row, camera)``."""
    w = frame.shape[1]
    third = w // 3
    pad = max(1, third // 4)  # stay away from band edges (resizing and codecs blur them)

    def band(a, b):
        return int(np.clip(round((float(frame[:, a + pad : b - pad].mean()) - 8) / 16), 0, 15))

    return band(0, third) * 16 + band(third, 2 * third), band(2 * third, w)


def row_frames(n: int, camera: int, h: int = 32, w: int = 48) -> np.ndarray:
    return np.stack([row_frame(i, camera, h, w) for i in range(n)])


def known_states(n: int, yaw0: float = 3.0, yaw_step: float = 0.05, seed: int = 0) -> np.ndarray:
    """``float64 [n, 7]``: a smooth pose walk whose yaw crosses +pi -> -pi (wrapped) and a gripper ramp."""
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=np.float64)
    s = np.zeros((n, 7))
    s[:, 0] = 0.4 + 0.01 * t
    s[:, 1] = -0.1 + 0.005 * t
    s[:, 2] = 0.3 + 0.002 * np.sin(t)
    s[:, 3] = np.pi - 0.02 + 0.001 * rng.standard_normal(n)  # roll near pi (gripper pointing down)
    s[:, 4] = 0.1 + 0.01 * np.cos(t)
    yaw = yaw0 + yaw_step * t
    s[:, 5] = (yaw + np.pi) % (2 * np.pi) - np.pi
    s[:, 3] = (s[:, 3] + np.pi) % (2 * np.pi) - np.pi
    s[:, 6] = np.clip(t / max(n - 1, 1), 0, 1)
    return s


def write_droid_raw(
    folder: str | os.PathLike,
    n: int = 24,
    h: int = 32,
    w: int = 48,
    ext1_y: float = 0.4,
    ext2_y: float = -0.3,
    video_delta: int = -1,
    success: bool = True,
    states: np.ndarray | None = None,
    serials: tuple[str, str, str] = ("11111111", "22222222", "33333333"),
    extrinsics_in_metadata: bool = True,
) -> dict:
    """A DROID raw trajectory folder: ``metadata_<uuid>.json``, ``trajectory.h5``, ``recordings/MP4``.

    Videos have ``n + video_delta`` frames (DROID's usual one-short MP4 is ``-1``). Returns the
    states, serials and which camera is the right one.
    """
    import h5py

    folder = Path(folder)
    (folder / "recordings" / "MP4").mkdir(parents=True, exist_ok=True)
    states = known_states(n) if states is None else states
    ext1, ext2, wrist = serials
    uuid = f"TEST+{folder.name}"
    meta = {
        "uuid": uuid,
        "wrist_cam_serial": wrist,
        "ext1_cam_serial": ext1,
        "ext2_cam_serial": ext2,
        "wrist_mp4_path": f"recordings/MP4/{wrist}.mp4",
        "ext1_mp4_path": f"recordings/MP4/{ext1}.mp4",
        "ext2_mp4_path": f"recordings/MP4/{ext2}.mp4",
        "trajectory_length": n,
        "success": success,
        "scene_id": 7,
        "building": "test",
        "current_task": "put the cup in the sink",
    }
    ext = {ext1: [0.1, ext1_y, 0.5, 0.0, 0.5, 0.0], ext2: [0.1, ext2_y, 0.5, 0.0, 0.5, 0.0]}
    if extrinsics_in_metadata:
        meta["ext1_cam_extrinsics"], meta["ext2_cam_extrinsics"] = ext[ext1], ext[ext2]
    (folder / f"metadata_{uuid}.json").write_text(json.dumps(meta))
    with h5py.File(folder / "trajectory.h5", "w") as f:
        f["observation/robot_state/cartesian_position"] = states[:, :6]
        f["observation/robot_state/gripper_position"] = states[:, 6]
        f["observation/robot_state/joint_positions"] = np.zeros((n, 7))
        f["observation/timestamp/robot_state/robot_timestamp_seconds"] = np.arange(n) // 15
        for serial in (ext1, ext2):
            f[f"observation/camera_extrinsics/{serial}_left"] = np.tile(ext[serial], (n, 1))
        f["action/cartesian_position"] = states[:, :6]
    m = n + video_delta
    for cam, serial in (("ext1", ext1), ("ext2", ext2), ("wrist", wrist)):
        encode_video(folder / "recordings" / "MP4" / f"{serial}.mp4", row_frames(m, CAMERA_IDS[cam], h, w), 15)
    return {"states": states, "serials": serials, "right": "ext1" if ext1_y < ext2_y else "ext2", "uuid": uuid}


def rlds_example(
    n: int = 20,
    h: int = 32,
    w: int = 48,
    ext1_y: float = 0.4,
    ext2_y: float = -0.3,
    states: np.ndarray | None = None,
    file_path: str = "/data/AUTOLab/success/2023-07-07/Fri_Jul__7_09:42:23_2023/trajectory.h5",
    drop: tuple[str, ...] = (),
) -> tuple[dict, np.ndarray]:
    """A DROID RLDS episode as ``tfrecord`` writer features (``{key: (value, dtype)}``), and its states."""
    states = known_states(n) if states is None else states
    feats = {
        "steps/observation/exterior_image_1_left": ([encode_jpeg(row_frame(i, 1, h, w)) for i in range(n)], "byte"),
        "steps/observation/exterior_image_2_left": ([encode_jpeg(row_frame(i, 2, h, w)) for i in range(n)], "byte"),
        "steps/observation/wrist_image_left": ([encode_jpeg(row_frame(i, 3, h, w)) for i in range(n)], "byte"),
        "steps/observation/cartesian_position": (states[:, :6].reshape(-1).tolist(), "float"),
        "steps/observation/gripper_position": (states[:, 6].tolist(), "float"),
        "steps/observation/joint_position": ([0.0] * (7 * n), "float"),
        "steps/action_dict/cartesian_position": (states[:, :6].reshape(-1).tolist(), "float"),
        "steps/language_instruction": ([b"wipe the table"] * n, "byte"),
        "steps/is_first": ([1] + [0] * (n - 1), "int"),
        "steps/is_last": ([0] * (n - 1) + [1], "int"),
        "episode_metadata/file_path": (file_path.encode(), "byte"),
        "episode_metadata/recording_folderpath": (file_path.rsplit("/", 1)[0].encode(), "byte"),
        "episode_metadata/extrinsics_exterior_cam_1": ([0.1, ext1_y, 0.5, 0.0, 0.5, 0.0], "float"),
        "episode_metadata/extrinsics_exterior_cam_2": ([0.1, ext2_y, 0.5, 0.0, 0.5, 0.0], "float"),
    }
    for k in drop:
        feats.pop(k)
    return feats, states


def write_rlds_shard(path: str | os.PathLike, examples: list[dict]) -> None:
    """Write ``tf.train.Example`` records with the ``tfrecord`` package's writer."""
    from tfrecord.writer import TFRecordWriter

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    writer = TFRecordWriter(str(path))
    for ex in examples:
        writer.write(ex)
    writer.close()


def write_roboarena(
    folder: str | os.PathLike,
    policy: str = "pi0",
    time: str = "2025_05_01_10_00_00",
    n: int = 20,
    h: int = 32,
    w: int = 48,
    cameras: tuple[str, ...] = ("left", "right", "wrist"),
    partial_success: float = 1.0,
    states: np.ndarray | None = None,
) -> dict:
    """One RoboArena run in a session folder: videos tagged 10 fps (one frame per 15 Hz step) + npz."""
    import yaml

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    states = known_states(n) if states is None else states
    prefix = folder / f"{policy}_{time}"
    steps = np.empty(n, dtype=object)
    for i in range(n):
        steps[i] = {
            "cartesian_position": states[i, :6].copy(),
            "gripper_position": np.array([states[i, 6]]),
            "joint_position": np.zeros(7),
            "action": np.zeros(8),
        }
    np.savez(str(prefix) + "_npz_file.npz", data=steps)
    ids = {"left": 1, "right": 2, "wrist": 3}
    for cam in cameras:
        encode_video(f"{prefix}_video_{cam}.mp4", row_frames(n, ids[cam], h, w), 10)
    meta_path = folder / "metadata.yaml"
    meta = (
        yaml.safe_load(meta_path.read_text())
        if meta_path.exists()
        else {"language_instruction": "stack the cups", "policies": {}}
    )
    meta["policies"][policy] = {"policy_name": policy, "partial_success": partial_success}
    meta_path.write_text(yaml.safe_dump(meta))
    return {"states": states, "npz": str(prefix) + "_npz_file.npz"}


def write_lerobot(
    root: str | os.PathLike, lengths=(20, 24), h: int = 32, w: int = 48, fps: float = 15.0, **writer_kw
) -> list[np.ndarray]:
    """A LeRobot v3 dataset through :class:`LeRobotWriter`, with row-coded frames; returns the states."""
    from duetwm.data.lerobot import LeRobotWriter

    out = []
    kw = {"codec": "libx264", "pix_fmt": "yuv444p", "crf": 0} | writer_kw
    with LeRobotWriter(root, fps=fps, image_size=(h, w), **kw) as wr:
        for e, n in enumerate(lengths):
            s = known_states(n, seed=e)
            wr.add_episode(
                row_frames(n, 1, h, w),
                row_frames(n, 3, h, w),
                s,
                task=f"task {e % 2}",
                extra={"seed": e, "success": True},
            )
            out.append(s)
    return out


def pack_lerobot(root: str | os.PathLike, lengths, h: int = 32, w: int = 48, fps: float = 15.0) -> None:
    """Rewrite a :func:`write_lerobot` dataset of ``lengths`` as LeRobot itself packs one: every episode's rows
    in one data file and, per camera, every episode's frames one after another in one video, each episode
    found by its ``from_timestamp``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    table_path = root / "meta/episodes/chunk-000/file-000.parquet"
    eps = pq.read_table(table_path).to_pylist()
    data = sorted((root / "data/chunk-000").glob("file-*.parquet"))
    pq.write_table(pa.concat_tables([pq.read_table(f) for f in data]), data[0])
    for f in data[1:]:
        f.unlink()
    starts = np.concatenate([[0], np.cumsum(lengths)])
    for key, cam in (("observation.images.side", 1), ("observation.images.wrist", 3)):
        videos = sorted((root / f"videos/{key}/chunk-000").glob("file-*.mp4"))
        frames = np.concatenate([row_frames(n, cam, h, w) for n in lengths])
        encode_video(videos[0], frames, fps, pix_fmt="yuv444p", crf=0)
        for f in videos[1:]:
            f.unlink()
        for e, ep in enumerate(eps):
            ep[f"videos/{key}/file_index"] = 0
            ep[f"videos/{key}/from_timestamp"] = starts[e] / fps
            ep[f"videos/{key}/to_timestamp"] = starts[e + 1] / fps
    for ep in eps:
        ep["data/file_index"] = 0
    pq.write_table(pa.Table.from_pylist(eps), table_path)


def write_hub_snapshot(
    cache_dir: str | os.PathLike,
    repo_id: str,
    files: str | os.PathLike,
    repo_type: str = "model",
    revisions: tuple[str, ...] = ("main",),
    commit: str = "0123456789abcdef0123456789abcdef01234567",
) -> Path:
    """Lay the folder ``files`` out in a Hugging Face cache as repo ``repo_id`` at ``commit``, with each of
    ``revisions`` (branches / tags) pointing at it, as ``huggingface_hub`` downloads leave it; returns
    the snapshot folder. With ``HF_HUB_OFFLINE=1`` the hub client then resolves the repo from here alone."""
    import shutil

    root = Path(cache_dir) / f"{repo_type}s--{repo_id.replace('/', '--')}"
    snap = root / "snapshots" / commit
    shutil.copytree(files, snap, dirs_exist_ok=True)
    (root / "refs").mkdir(parents=True, exist_ok=True)
    for rev in revisions:
        (root / "refs" / rev).parent.mkdir(parents=True, exist_ok=True)
        (root / "refs" / rev).write_text(commit)
    return snap
