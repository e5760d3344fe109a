"""Bad input gives a DataError naming the file and the problem; indexing skips and records it."""

import json
import shutil

import h5py
import numpy as np
import pytest

from duetwm.data import testing as T
from duetwm.data.config import IndexConfig
from duetwm.data.episode import MissingCameraError
from duetwm.data.index import build_index, load_index
from duetwm.data.readers import read_episode
from duetwm.errors import ConfigError, DataError


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """One good fixture per format, copied by the tests that damage it."""
    root = tmp_path_factory.mktemp("good")
    T.write_droid_raw(root / "droid", n=14)
    ex, _ = T.rlds_example(n=10)
    T.write_rlds_shard(root / "rlds" / "droid-train.tfrecord-00000-of-00001", [ex, ex])
    T.write_roboarena(root / "ra", n=12)
    T.write_lerobot(root / "lr", lengths=(10,))
    return root


def copy(good, name, tmp_path):
    dst = tmp_path / name
    shutil.copytree(good / name, dst)
    return dst


def mp4(folder, serial):
    return folder / "recordings" / "MP4" / f"{serial}.mp4"


# -- video ------------------------------------------------------------------------------------
def test_corrupt_and_truncated_mp4(good, tmp_path):
    d = copy(good, "droid", tmp_path)
    wrist = mp4(d, "33333333")
    data = bytearray(wrist.read_bytes())
    data[:64] = b"\x00garbage" * 8
    wrist.write_bytes(bytes(data))
    with pytest.raises(
        DataError, match="33333333.mp4.*unreadable video|33333333.mp4.*no frames|33333333.mp4.*no video"
    ):
        read_episode(d, "droid-raw")
    side = mp4(d, "22222222")  # the right camera
    side.write_bytes(side.read_bytes()[: side.stat().st_size // 2])
    shutil.copy(good / "droid" / "recordings" / "MP4" / "33333333.mp4", wrist)
    with pytest.raises(DataError, match="22222222.mp4"):
        read_episode(d, "droid-raw")


def test_missing_camera_and_frame_mismatch(good, tmp_path):
    d = copy(good, "droid", tmp_path)
    mp4(d, "33333333").unlink()
    with pytest.raises(MissingCameraError, match="wrist.*33333333"):
        read_episode(d, "droid-raw")
    # a left camera missing does not matter for the right view
    d2 = copy(good, "droid", tmp_path / "b")
    mp4(d2, "11111111").unlink()
    assert read_episode(d2, "droid-raw").length == 13
    # a video 4 frames short is more than the tolerated one
    d3 = tmp_path / "short"
    T.write_droid_raw(d3, n=14, video_delta=-4)
    with pytest.raises(DataError, match="10 frames but the trajectory has 14 steps"):
        read_episode(d3, "droid-raw")
    assert read_episode(d3, "droid-raw", frame_slack=4).length == 10


# -- h5 / metadata ----------------------------------------------------------------------------
def test_corrupt_truncated_h5_and_missing_keys(good, tmp_path):
    d = copy(good, "droid", tmp_path)
    h5 = d / "trajectory.h5"
    h5.write_bytes(h5.read_bytes()[:300])
    with pytest.raises(DataError, match="trajectory.h5: unreadable h5"):
        read_episode(d, "droid-raw")
    d = copy(good, "droid", tmp_path / "k")
    with h5py.File(d / "trajectory.h5", "a") as f:
        del f["observation/robot_state/gripper_position"]
    with pytest.raises(DataError, match="missing dataset 'observation/robot_state/gripper_position'"):
        read_episode(d, "droid-raw")
    d = copy(good, "droid", tmp_path / "m")
    with h5py.File(d / "trajectory.h5", "a") as f:
        g = f["observation/robot_state/gripper_position"][:5]
        del f["observation/robot_state/gripper_position"]
        f["observation/robot_state/gripper_position"] = g
    with pytest.raises(DataError, match="gripper_position has 5 rows"):
        read_episode(d, "droid-raw")
    d = copy(good, "droid", tmp_path / "j")
    meta = next(d.glob("metadata_*.json"))
    m = json.loads(meta.read_text())
    del m["wrist_cam_serial"]
    meta.write_text(json.dumps(m))
    with pytest.raises(DataError, match="missing key 'wrist_cam_serial'"):
        read_episode(d, "droid-raw")
    meta.write_text("[1, 2]")
    with pytest.raises(DataError, match="metadata must be a JSON object"):
        read_episode(d, "droid-raw")
    meta.write_text("{not json")
    with pytest.raises(DataError, match="corrupt JSON"):
        read_episode(d, "droid-raw")
    with pytest.raises(DataError, match="side_camera"):
        read_episode(good / "droid", "droid-raw", side_camera="top")
    with pytest.raises(DataError, match="unknown dataset format"):
        read_episode(good / "droid", "droid-v2")


# -- TFRecord / JPEG --------------------------------------------------------------------------
def test_truncated_and_corrupt_tfrecord(good, tmp_path):
    shard = copy(good, "rlds", tmp_path) / "droid-train.tfrecord-00000-of-00001"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) - 100])  # second record cut short
    assert read_episode(shard, "droid-rlds", episode=0).length == 10
    with pytest.raises(DataError, match="tfrecord-00000-of-00001: truncated TFRecord"):
        read_episode(shard, "droid-rlds", episode=1)
    flipped = bytearray(data)
    flipped[500] ^= 0xFF
    shard.write_bytes(bytes(flipped))
    with pytest.raises(DataError, match="corrupt TFRecord at byte 0 .data CRC mismatch"):
        read_episode(shard, "droid-rlds", episode=0)
    with pytest.raises(DataError, match="fewer than 4 episodes"):
        shard.write_bytes(data)
        read_episode(shard, "droid-rlds", episode=3)


def test_listing_rlds_reads_headers_and_checks_data_crcs_only_of_records_read(good, tmp_path):
    from duetwm.data.droid import scan_tfrecord
    from duetwm.data.readers import list_episodes

    shard = copy(good, "rlds", tmp_path) / "droid-train.tfrecord-00000-of-00001"
    data = bytearray(shard.read_bytes())
    (first, n0), (second, n1) = list(scan_tfrecord(shard))[:2]
    assert second == first + 16 + n0
    data[second + 12 + n1 // 2] ^= 0xFF  # corrupt the payload of record 1 only
    shard.write_bytes(bytes(data))
    refs = list_episodes(shard, "droid-rlds")  # listing does not read payloads, so it still sees every record
    assert [k for _, k in refs][:2] == [f"0:{first}", f"1:{second}"]
    assert read_episode(shard, "droid-rlds", episode=refs[0][1]).length == 10
    with pytest.raises(DataError, match=f"corrupt TFRecord at byte {second} .data CRC mismatch"):
        read_episode(shard, "droid-rlds", episode=refs[1][1])
    with pytest.raises(DataError, match="length CRC mismatch"):  # an offset that is not a record start
        read_episode(shard, "droid-rlds", episode=f"1:{second + 1}")
    data[second + 3] ^= 0xFF  # a corrupt header is still found when listing
    shard.write_bytes(bytes(data))
    with pytest.raises(DataError, match=f"corrupt TFRecord at byte {second} .length CRC mismatch"):
        list_episodes(shard, "droid-rlds")


def test_rlds_corrupt_jpeg_missing_keys_and_lengths(tmp_path):
    ex, _ = T.rlds_example(n=6)
    imgs = list(ex["steps/observation/wrist_image_left"][0])
    imgs[2] = imgs[2][: len(imgs[2]) // 2]  # truncated JPEG
    imgs[3] = b"\xff\xd8 this is not a jpeg"
    ex["steps/observation/wrist_image_left"] = (imgs, "byte")
    no_pose, _ = T.rlds_example(n=6, drop=("steps/observation/cartesian_position",))
    no_wrist, _ = T.rlds_example(n=6, drop=("steps/observation/wrist_image_left",))
    bad_len, _ = T.rlds_example(n=6)
    bad_len["steps/observation/gripper_position"] = ([0.0] * 4, "float")
    shard = tmp_path / "x.tfrecord"
    T.write_rlds_shard(shard, [ex, no_pose, no_wrist, bad_len])
    ep = read_episode(shard, "droid-rlds", episode=0)
    assert T.decode_row(ep.wrist_frames([1])[0]) == (1, 3)
    with pytest.raises(DataError, match=r"x.tfrecord#0 steps/observation/wrist_image_left step 2: corrupt image"):
        ep.wrist_frames([2])
    with pytest.raises(DataError, match="step 3: corrupt image"):
        ep.wrist_frames([3])
    with pytest.raises(DataError, match="missing key 'steps/observation/cartesian_position'"):
        read_episode(shard, "droid-rlds", episode=1)
    with pytest.raises(MissingCameraError, match="wrist_image_left"):
        read_episode(shard, "droid-rlds", episode=2)
    with pytest.raises(DataError, match="4 gripper values"):
        read_episode(shard, "droid-rlds", episode=3)


# -- RoboArena / LeRobot ----------------------------------------------------------------------
def test_roboarena_bad_input(good, tmp_path):
    d = copy(good, "ra", tmp_path)
    npz = next(d.glob("*_npz_file.npz"))
    next(d.glob("*_video_wrist.mp4")).unlink()
    with pytest.raises(MissingCameraError, match="camera wrist is missing"):
        read_episode(npz, "roboarena")
    np.savez(npz, other=np.zeros(3))
    with pytest.raises(DataError, match="npz has no 'data' array"):
        read_episode(npz, "roboarena")
    npz.write_bytes(b"PK\x03\x04 broken zip")
    with pytest.raises(DataError, match="unreadable npz"):
        read_episode(npz, "roboarena")
    steps = np.empty(2, dtype=object)
    steps[0], steps[1] = {"cartesian_position": np.zeros(6)}, {}
    np.savez(npz, data=steps)
    with pytest.raises(DataError, match="lacks cartesian_position/gripper_position"):
        read_episode(npz, "roboarena")


def test_lerobot_bad_input(good, tmp_path):
    d = copy(good, "lr", tmp_path)
    with pytest.raises(DataError, match="side camera feature 'observation.images.top' not found"):
        read_episode(d, "lerobot", side_camera="observation.images.top")
    with pytest.raises(DataError, match="no episode 5"):
        read_episode(d, "lerobot", episode=5)
    with pytest.raises(DataError, match="unknown LeRobot reader option"):
        read_episode(d, "lerobot", colour="red")
    next((d / "videos" / "observation.images.wrist").rglob("*.mp4")).unlink()
    with pytest.raises(MissingCameraError, match="observation.images.wrist"):
        read_episode(d, "lerobot", episode=0)
    data = next((d / "data").rglob("*.parquet"))
    data.write_bytes(b"PAR1 not parquet")
    with pytest.raises(DataError, match="unreadable data file"):
        read_episode(d, "lerobot", episode=0)
    (d / "meta" / "info.json").write_text("{")
    with pytest.raises(DataError, match="info.json: corrupt JSON"):
        read_episode(d, "lerobot", episode=0)
    with pytest.raises(DataError, match="not a LeRobot dataset"):
        read_episode(tmp_path, "lerobot")


# -- indexing ---------------------------------------------------------------------------------
def test_index_skips_and_records_reasons(tmp_path):
    root = tmp_path / "droid"
    T.write_droid_raw(root / "ok1", n=20)
    T.write_droid_raw(root / "ok2", n=20, success=False)
    T.write_droid_raw(root / "short", n=8)
    T.write_droid_raw(root / "idle", n=20, states=np.tile(T.known_states(1), (20, 1)))
    T.write_droid_raw(root / "nocam", n=20)
    mp4(root / "nocam", "33333333").unlink()
    T.write_droid_raw(root / "badh5", n=20)
    (root / "badh5" / "trajectory.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 50)
    T.write_droid_raw(root / "badvid", n=20)
    p = mp4(root / "badvid", "22222222")
    p.write_bytes(p.read_bytes()[:200])
    cfg = IndexConfig(frames=4, fps=4.0, include_failures=False)
    out = tmp_path / "idx.parquet"
    rows, meta = build_index(root, "droid-raw", out=out, cfg=cfg, progress=False)
    status = {r["path"].rsplit("/", 1)[1]: r["status"] for r in rows}
    assert status == {
        "ok1": "ok",
        "ok2": "failure",
        "short": "too_short",
        "idle": "idle",
        "nocam": "missing_camera",
        "badh5": "unreadable",
        "badvid": "unreadable",
    }
    assert meta["counts"] == {"ok": 1, "failure": 1, "too_short": 1, "idle": 1, "missing_camera": 1, "unreadable": 2}
    detail = {r["path"].rsplit("/", 1)[1]: r["detail"] for r in rows}
    assert "trajectory.h5" in detail["badh5"] and "22222222.mp4" in detail["badvid"]
    loaded, lmeta = load_index(out)
    assert [r["status"] for r in loaded] == [r["status"] for r in rows] and lmeta["format"] == "droid-raw"
    ok = [r for r in loaded if r["status"] == "ok"][0]
    assert ok["length"] == 19 and ok["side_video"].endswith("22222222.mp4") and ok["success"] is True
    # filters are configurable: without "success" the failure is kept, without "motion" idle too
    rows2, _ = build_index(
        root, "droid-raw", cfg=IndexConfig(frames=4, filters=("length",), include_failures=False), progress=False
    )
    assert {r["path"].rsplit("/", 1)[1] for r in rows2 if r["status"] == "ok"} == {"ok1", "ok2", "idle"}
    with pytest.raises(ConfigError, match="index.filters"):
        IndexConfig(filters=("length", "colour"))


def test_index_resumes_and_only_scans_new_episodes(tmp_path, monkeypatch):
    import duetwm.data.index as index_mod

    root = tmp_path / "lr"
    T.write_lerobot(root, lengths=(16, 16))
    out = tmp_path / "idx.parquet"
    build_index(root, "lerobot", out=out, cfg=IndexConfig(frames=4), progress=False)
    T.write_lerobot(root, lengths=(14,))  # resumes the dataset: a third episode
    scanned = []
    real = index_mod._scan_unit
    monkeypatch.setattr(index_mod, "_scan_unit", lambda unit, *a: scanned.append(unit) or real(unit, *a))
    rows, meta = build_index(root, "lerobot", out=out, cfg=IndexConfig(frames=4), progress=False)
    assert len(rows) == 3 and meta["counts"] == {"ok": 3} and scanned == [f"{root}#2"]
    scanned.clear()
    build_index(root, "lerobot", out=out, cfg=IndexConfig(frames=6), progress=False)  # new options: full rescan
    assert len(scanned) == 3
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob("*.partial.parquet"))
    out.write_bytes(b"garbage")
    with pytest.raises(DataError, match="unreadable index"):
        load_index(out)


def test_index_rlds_truncated_shard_is_recorded(good, tmp_path):
    shard = copy(good, "rlds", tmp_path) / "droid-train.tfrecord-00000-of-00001"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) - 50])
    rows, meta = build_index(shard.parent, "droid-rlds", cfg=IndexConfig(frames=3), progress=False)
    assert [r["status"] for r in rows] == ["ok", "unreadable"]
    assert "truncated TFRecord" in rows[1]["detail"]
