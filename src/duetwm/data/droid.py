"""DROID readers: the raw release (h5 + MP4 per trajectory folder) and the RLDS TFRecord shards.

Side camera names (both formats): ``right`` (default, the paper's choice) is the exterior camera
whose extrinsic y is smaller (+y is the robot's left), ``left`` the other one, ``ext1``/``ext2``
the cameras as the dataset numbers them (by serial, not by side).
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from duetwm.data.episode import Episode, JpegFrames, MissingCameraError, VideoFrames, check_frame_count
from duetwm.errors import DataError, require

DROID_RATE = 15.0
SIDE_CAMERAS = ("right", "left", "ext1", "ext2")
H5_POSE = "observation/robot_state/cartesian_position"
H5_GRIPPER = "observation/robot_state/gripper_position"


def pick_exterior(side_camera: str, y1: float | None, y2: float | None, where: str) -> str:
    """Which exterior camera (``"ext1"`` or ``"ext2"``) is ``side_camera``, given extrinsic y's."""
    if side_camera not in SIDE_CAMERAS:
        raise DataError(f"{where}: side_camera must be one of {SIDE_CAMERAS}, got {side_camera!r}")
    if side_camera in ("ext1", "ext2"):
        return side_camera
    if y1 is None or y2 is None:
        raise DataError(f"{where}: exterior camera extrinsics are missing, cannot tell {side_camera!r} (use ext1/ext2)")
    right = "ext1" if y1 <= y2 else "ext2"
    return right if side_camera == "right" else ("ext2" if right == "ext1" else "ext1")


# ---------------------------------------------------------------------------------------------
# Raw release
# ---------------------------------------------------------------------------------------------
def find_droid_raw(root: str | os.PathLike) -> list[str]:
    """Trajectory folders (those holding a ``trajectory.h5``) under ``root``, sorted."""
    root = Path(root)
    if (root / "trajectory.h5").exists():
        return [str(root)]
    return sorted(str(p.parent) for p in root.rglob("trajectory.h5"))


def _droid_metadata(folder: Path) -> tuple[dict[str, Any], Path]:
    files = sorted(folder.glob("metadata_*.json"))
    if not files:
        raise DataError(f"{folder}: no metadata_*.json in the trajectory folder")
    try:
        meta = json.loads(files[0].read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{files[0]}: corrupt JSON ({e})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{files[0]}: metadata must be a JSON object, got {type(meta).__name__}")
    return meta, files[0]


def _droid_video(folder: Path, meta: dict, cam: str, serial: str) -> Path:
    """MP4 of camera ``cam`` (ext1/ext2/wrist): ``recordings/MP4/<serial>.mp4`` or the metadata path."""
    mp4_dir = folder / "recordings" / "MP4"
    cands = [mp4_dir / f"{serial}.mp4"]
    if meta.get(f"{cam}_mp4_path"):
        cands.append(mp4_dir / Path(str(meta[f"{cam}_mp4_path"])).name)
    for c in cands:
        if c.exists():
            return c
    raise MissingCameraError(f"{folder}: camera {cam} (serial {serial}) has no video: {cands[0]} is missing")


def _read_h5(path: str | os.PathLike):
    """``(folder, metadata, its path, camera serials, states float64 [T, 7], exterior camera y's)`` of a DROID
    raw trajectory folder, one state per h5 row: everything but the videos."""
    h5py = require("h5py", "droid", "the DROID raw reader")
    folder = Path(path)
    if folder.name == "trajectory.h5":
        folder = folder.parent
    if not folder.is_dir():
        raise DataError(f"{folder}: DROID trajectory folder not found")
    meta, meta_path = _droid_metadata(folder)
    h5_path = folder / "trajectory.h5"
    if not h5_path.exists():
        raise DataError(f"{folder}: trajectory.h5 is missing")
    for key in ("wrist_cam_serial", "ext1_cam_serial", "ext2_cam_serial"):
        if not meta.get(key):
            raise DataError(f"{meta_path}: missing key {key!r}")
    serials = {c: str(meta[f"{c}_cam_serial"]) for c in ("ext1", "ext2", "wrist")}
    try:
        with h5py.File(h5_path, "r") as f:
            for key in (H5_POSE, H5_GRIPPER):
                if key not in f:
                    raise DataError(f"{h5_path}: missing dataset {key!r}")
            pose = np.asarray(f[H5_POSE], dtype=np.float64)
            grip = (
                np.asarray(f[H5_GRIPPER], dtype=np.float64).reshape(len(pose), -1)[:, :1]
                if len(f[H5_GRIPPER]) == len(pose)
                else None
            )
            if grip is None:
                raise DataError(f"{h5_path}: {H5_GRIPPER} has {len(f[H5_GRIPPER])} rows, {H5_POSE} has {len(pose)}")
            ys = {}
            for c in ("ext1", "ext2"):
                ext = meta.get(f"{c}_cam_extrinsics")
                if ext is None:  # fall back to the per-step extrinsics in the h5
                    k = f"observation/camera_extrinsics/{serials[c]}_left"
                    ext = np.asarray(f[k][0]) if k in f else None
                ys[c] = None if ext is None else float(np.asarray(ext, dtype=np.float64).reshape(-1)[1])
    except DataError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:  # h5py raises OSError for corrupt/truncated files
        raise DataError(f"{h5_path}: unreadable h5 ({type(e).__name__}: {e})") from None
    if pose.ndim != 2 or pose.shape[1] != 6:
        raise DataError(f"{h5_path}: {H5_POSE} must be [T, 6], got {list(pose.shape)}")
    return folder, meta, meta_path, serials, np.concatenate([pose, np.clip(grip, 0.0, 1.0)], 1), ys


def read_droid_raw_states(path: str | os.PathLike) -> np.ndarray:
    """``float64 [T, 7]`` states of a DROID raw trajectory from its h5 alone, one row per h5 row (no video is
    opened, so no row is dropped for a shorter video: the index's ``length`` says how many are usable)."""
    return _read_h5(path)[4]


def read_droid_raw(path: str | os.PathLike, side_camera: str = "right", frame_slack: int = 1) -> Episode:
    """One DROID raw trajectory folder (or its ``trajectory.h5``) -> :class:`Episode`.

    The episode is indexed by h5 rows (15 Hz). A video with up to ``frame_slack`` frames fewer than
    the h5 shortens the episode to the video; a larger mismatch is a :class:`DataError`.
    """
    folder, meta, meta_path, serials, states, ys = _read_h5(path)
    side_cam = pick_exterior(side_camera, ys["ext1"], ys["ext2"], str(meta_path))
    side = VideoFrames(str(_droid_video(folder, meta, side_cam, serials[side_cam])))
    wrist = VideoFrames(str(_droid_video(folder, meta, "wrist", serials["wrist"])))
    n = len(states)
    for cam, src in ((side_cam, side), ("wrist", wrist)):
        n = min(n, check_frame_count(len(states), src.num_frames, cam, src.path, slack=frame_slack))
    side._num, wrist._num = n, n
    parts = folder.parts
    success = meta.get("success")
    if success is None and ("success" in parts or "failure" in parts):
        success = "success" in parts
    info = {
        "source": "droid-raw",
        "path": str(folder),
        "episode_id": str(meta.get("uuid") or folder.as_posix()),
        "task": str(meta.get("current_task") or ""),
        "success": None if success is None else bool(success),
        "scene": None if meta.get("scene_id") is None else str(meta.get("scene_id")),
        "building": meta.get("building"),
        "cameras": {"side": side_cam, "side_serial": serials[side_cam], "wrist_serial": serials["wrist"]},
        "h5_length": len(states),
    }
    return Episode(states=states[:n], rate=DROID_RATE, side=side, wrist=wrist, meta=info)


# ---------------------------------------------------------------------------------------------
# RLDS (TFRecord) without TensorFlow
# ---------------------------------------------------------------------------------------------
RLDS_IMAGES = {
    "ext1": "steps/observation/exterior_image_1_left",
    "ext2": "steps/observation/exterior_image_2_left",
    "wrist": "steps/observation/wrist_image_left",
}
RLDS_POSE = "steps/observation/cartesian_position"
RLDS_GRIPPER = "steps/observation/gripper_position"
RLDS_TASK = "steps/language_instruction"
RLDS_EXTRINSICS = {
    "ext1": "episode_metadata/extrinsics_exterior_cam_1",
    "ext2": "episode_metadata/extrinsics_exterior_cam_2",
}
RLDS_FILE_PATH = "episode_metadata/file_path"


def find_rlds_shards(root: str | os.PathLike) -> list[str]:
    """TFRecord shards under ``root`` (``*.tfrecord*``), sorted; ``root`` may itself be a shard."""
    root = Path(root)
    if root.is_file():
        return [str(root)]
    return sorted(str(p) for p in root.rglob("*.tfrecord*") if p.is_file() and not p.name.endswith(".tmp"))


def _masked_crc():
    return require("tfrecord.writer", "droid", "the DROID RLDS reader").TFRecordWriter.masked_crc


def _record_length(f, offset: int, size: int, path: str, crc) -> int:
    """The payload length of the record at ``offset`` from its 12-byte header (length + its masked CRC32C);
    :class:`DataError` if the header is cut short or corrupt, or the record runs past the end of the file."""
    f.seek(offset)
    head = f.read(12)
    if len(head) < 12:
        raise DataError(f"{path}: truncated TFRecord at byte {offset} (incomplete record header)")
    if crc(head[:8]) != head[8:12]:
        raise DataError(f"{path}: corrupt TFRecord at byte {offset} (length CRC mismatch)")
    (length,) = struct.unpack("<Q", head[:8])
    if offset + 16 + length > size:
        raise DataError(f"{path}: truncated TFRecord at byte {offset} (record of {length} bytes cut short)")
    return length


def _records(path: str, start: int, with_data: bool) -> Iterator[tuple[int, int, bytes | None]]:
    """``(offset, length, payload)`` of every record from ``start``: payloads read and CRC-checked with
    ``with_data``, else seeked past (``None``)."""
    crc = _masked_crc()
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        offset = start
        while offset < size:
            length = _record_length(f, offset, size, path, crc)
            data = None
            if with_data:
                data, tail = f.read(length), f.read(4)
                if crc(data) != tail:
                    raise DataError(f"{path}: corrupt TFRecord at byte {offset} (data CRC mismatch)")
            yield offset, length, data
            offset += 16 + length


def scan_tfrecord(path: str | os.PathLike, start: int = 0) -> Iterator[tuple[int, int]]:
    """``(byte offset, payload length)`` of every record of a TFRecord file, without reading the payloads:
    each 12-byte header is read (its length CRC checked) and the payload and its CRC are seeked past.
    Listing a shard so costs one small read per record; :func:`read_tfrecord` checks the data CRC of the
    records that are actually read."""
    return ((offset, length) for offset, length, _ in _records(str(path), start, with_data=False))


def read_tfrecord(path: str | os.PathLike, offset: int) -> bytes:
    """The payload of the record at byte ``offset``, CRC-checked (length and data)."""
    for _, _, data in _records(str(path), int(offset), with_data=True):
        return data
    raise DataError(f"{path}: no record at byte {offset}")


def iter_tfrecord(path: str | os.PathLike, start: int = 0) -> Iterator[tuple[int, bytes]]:
    """``(byte offset, record)`` of every record in a TFRecord file, CRC-checked, in one sequential pass
    (indexing reads every episode anyway).

    The framing (length, masked CRC32C of the length, data, masked CRC32C of the data) is read
    here so that truncation and corruption become a :class:`DataError` naming the file and offset;
    the CRC is the ``tfrecord`` package's.
    """
    return ((offset, data) for offset, _, data in _records(str(path), start, with_data=True))


def parse_example(record: bytes, where: str) -> dict[str, Any]:
    """A serialised ``tf.train.Example`` -> ``{key: list of bytes | float32 array | int64 array}``."""
    from google.protobuf.message import DecodeError

    example_pb2 = require("tfrecord.example_pb2", "droid", "the DROID RLDS reader")

    ex = example_pb2.Example()
    try:
        ex.ParseFromString(bytes(record))
    except DecodeError as e:
        raise DataError(f"{where}: not a tf.train.Example ({e})") from None
    out: dict[str, Any] = {}
    for key, feat in ex.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind == "bytes_list":
            out[key] = list(feat.bytes_list.value)
        elif kind == "float_list":
            out[key] = np.asarray(feat.float_list.value, dtype=np.float32)
        elif kind == "int64_list":
            out[key] = np.asarray(feat.int64_list.value, dtype=np.int64)
    return out


def rlds_episode_from_example(ex: dict[str, Any], where: str, side_camera: str = "right") -> Episode:
    """Build an :class:`Episode` from one parsed DROID RLDS example."""
    for key in (RLDS_POSE, RLDS_GRIPPER):
        if key not in ex:
            raise DataError(f"{where}: missing key {key!r}")
    for key in (RLDS_IMAGES["wrist"], RLDS_IMAGES["ext1"], RLDS_IMAGES["ext2"]):
        if key not in ex or not len(ex[key]):
            raise MissingCameraError(f"{where}: missing camera key {key!r}")
    ys = {}
    for c, key in RLDS_EXTRINSICS.items():
        v = ex.get(key)
        ys[c] = float(v[1]) if v is not None and len(v) >= 2 else None
    side_cam = pick_exterior(side_camera, ys["ext1"], ys["ext2"], where)
    n = len(ex[RLDS_IMAGES["wrist"]])
    pose = np.asarray(ex[RLDS_POSE], dtype=np.float64)
    grip = np.asarray(ex[RLDS_GRIPPER], dtype=np.float64)
    if pose.size != 6 * n or grip.size != n:
        raise DataError(
            f"{where}: {n} wrist images but {pose.size} pose values (want {6 * n}) and {grip.size} gripper values"
        )
    side_imgs = ex[RLDS_IMAGES[side_cam]]
    if len(side_imgs) != n:
        raise DataError(f"{where}: camera {side_cam} has {len(side_imgs)} images, wrist has {n}")
    states = np.concatenate([pose.reshape(n, 6), np.clip(grip.reshape(n, 1), 0.0, 1.0)], 1)
    file_path = ex.get(RLDS_FILE_PATH, [b""])
    file_path = file_path[0].decode("utf-8", "replace") if file_path else ""
    tasks = [t.decode("utf-8", "replace") for t in ex.get(RLDS_TASK, []) if t]
    success = None
    if "/success/" in file_path:
        success = True
    elif "/failure/" in file_path:
        success = False
    meta = {
        "source": "droid-rlds",
        "path": where,
        "episode_id": file_path or where,
        "task": tasks[0] if tasks else "",
        "success": success,
        "scene": None,
        "cameras": {"side": side_cam},
    }
    return Episode(
        states=states,
        rate=DROID_RATE,
        side=JpegFrames(side_imgs, f"{where} {RLDS_IMAGES[side_cam]}"),
        wrist=JpegFrames(ex[RLDS_IMAGES["wrist"]], f"{where} {RLDS_IMAGES['wrist']}"),
        meta=meta,
    )


def read_droid_rlds(
    path: str | os.PathLike, episode: int = 0, side_camera: str = "right", offset: int | None = None
) -> Episode:
    """Episode number ``episode`` of a TFRecord shard (or the record at byte ``offset`` if given)."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: TFRecord shard not found")
    if offset is None:
        for i, (off, _) in enumerate(scan_tfrecord(path)):
            if i == int(episode):
                offset = off
                break
        else:
            raise DataError(f"{path}: shard has fewer than {int(episode) + 1} episodes")
    elif not 0 <= int(offset) < os.path.getsize(path):
        raise DataError(f"{path}: no record at byte {offset}")
    rec = read_tfrecord(path, int(offset))
    return rlds_episode_from_example(parse_example(rec, f"{path}@{offset}"), f"{path}#{episode}", side_camera)
