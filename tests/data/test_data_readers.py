"""Readers on tiny fixtures in the exact formats: right camera by extrinsics, row-exact frames, states."""

import numpy as np
import pytest

from duetwm.data import testing as T
from duetwm.data.readers import list_episodes, read_episode
from duetwm.errors import DataError


def rows_and_cams(frames):
    return [T.decode_row(f) for f in frames]


@pytest.mark.parametrize("ext1_y,ext2_y", [(0.4, -0.3), (-0.5, 0.2)])
def test_droid_raw_right_camera_is_smaller_y(tmp_path, ext1_y, ext2_y):
    info = T.write_droid_raw(tmp_path / "traj", n=20, ext1_y=ext1_y, ext2_y=ext2_y)
    right = T.CAMERA_IDS[info["right"]]
    left = 3 - right  # ext ids are 1 and 2
    ep = read_episode(tmp_path / "traj", format="droid-raw")  # default side_camera="right"
    assert rows_and_cams(ep.side_frames([0, 7, 18])) == [(0, right), (7, right), (18, right)]
    assert rows_and_cams(ep.wrist_frames([5])) == [(5, T.CAMERA_IDS["wrist"])]
    assert rows_and_cams(read_episode(tmp_path / "traj", "droid-raw", side_camera="left").side_frames([3])) == [
        (3, left)
    ]
    assert rows_and_cams(read_episode(tmp_path / "traj", "droid-raw", side_camera="ext1").side_frames([3])) == [(3, 1)]
    assert rows_and_cams(read_episode(tmp_path / "traj", "droid-raw", side_camera="ext2").side_frames([3])) == [(3, 2)]


def test_droid_raw_extrinsics_from_h5_when_metadata_lacks_them(tmp_path):
    T.write_droid_raw(tmp_path / "t", n=12, ext1_y=-0.2, ext2_y=0.3, extrinsics_in_metadata=False)
    ep = read_episode(tmp_path / "t" / "trajectory.h5", format="droid-raw")
    assert ep.meta["cameras"]["side"] == "ext1"
    assert rows_and_cams(ep.side_frames([2])) == [(2, 1)]


def test_droid_raw_states_meta_and_one_short_video(tmp_path):
    info = T.write_droid_raw(tmp_path / "lab" / "success" / "d" / "t", n=20, video_delta=-1)
    ep = read_episode(tmp_path / "lab" / "success" / "d" / "t", format="droid-raw")
    assert ep.length == 19 and ep.meta["h5_length"] == 20  # the one-short MP4 shortens the episode
    np.testing.assert_array_equal(ep.states, info["states"][:19])
    assert ep.rate == 15.0
    assert ep.meta["source"] == "droid-raw" and ep.meta["success"] is True
    assert ep.meta["task"] == "put the cup in the sink" and ep.meta["episode_id"] == info["uuid"]
    assert rows_and_cams(ep.side_frames([18, 0, 18])) == [(18, 2), (0, 2), (18, 2)]  # any order, repeats
    with pytest.raises(DataError, match="outside episode"):
        ep.side_frames([19])
    # equal lengths work too
    T.write_droid_raw(tmp_path / "same", n=15, video_delta=0)
    assert read_episode(tmp_path / "same", "droid-raw").length == 15


def test_droid_rlds_right_camera_from_episode_metadata(tmp_path):
    ex_a, s_a = T.rlds_example(n=14, ext1_y=0.4, ext2_y=-0.3)  # right = ext2
    ex_b, s_b = T.rlds_example(n=10, ext1_y=-0.4, ext2_y=0.3, file_path="/x/failure/2023/b/trajectory.h5")
    shard = tmp_path / "droid_101-train.tfrecord-00000-of-00002"
    T.write_rlds_shard(shard, [ex_a, ex_b])
    refs = list_episodes(tmp_path, "droid-rlds")
    assert [k.split(":")[0] for _, k in refs] == ["0", "1"]
    a = read_episode(shard, "droid-rlds", episode=0)
    b = read_episode(refs[1][0], "droid-rlds", episode=refs[1][1])  # "1:<byte offset>"
    assert rows_and_cams(a.side_frames([0, 13])) == [(0, 2), (13, 2)]
    assert rows_and_cams(b.side_frames([9])) == [(9, 1)]
    assert rows_and_cams(b.wrist_frames([4])) == [(4, 3)]
    np.testing.assert_allclose(a.states, s_a, atol=1e-6)  # TFRecord floats are float32
    assert b.length == 10 and b.meta["success"] is False and a.meta["success"] is True
    assert a.meta["task"] == "wipe the table" and a.rate == 15.0


def test_roboarena_frames_by_step_not_by_fps_tag(tmp_path):
    T.write_roboarena(tmp_path / "session1", policy="pi0", n=18, partial_success=1.0)
    T.write_roboarena(tmp_path / "session1", policy="octo", n=16, partial_success=0.4)
    refs = list_episodes(tmp_path, "roboarena")
    assert len(refs) == 2
    ep = read_episode(tmp_path / "session1" / "pi0_2025_05_01_10_00_00_npz_file.npz", "roboarena")
    assert ep.side.reader.fps_tag == 10.0 and ep.rate == 15.0  # the tag says 10, the clock is 15 Hz
    assert ep.length == 18
    assert rows_and_cams(ep.side_frames([0, 9, 17])) == [(0, 2), (9, 2), (17, 2)]  # right camera
    assert rows_and_cams(read_episode(refs[1][0], "roboarena", side_camera="left").side_frames([4])) == [(4, 1)]
    assert ep.meta["success"] is True and ep.meta["task"] == "stack the cups"
    octo = read_episode(refs[0][0], "roboarena")
    assert octo.meta["policy"] == "octo" and octo.meta["success"] is False


def test_lerobot_reads_droid_port_keys(tmp_path):
    """The DROID LeRobot port: 6-D cartesian state + separate gripper, exterior_1_left / wrist_left videos."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from duetwm.data.lerobot import LeRobotWriter

    n = 12
    states = T.known_states(n)
    w = LeRobotWriter(
        tmp_path,
        fps=15,
        image_size=(32, 48),
        pix_fmt="yuv444p",
        crf=0,
        camera_keys=("observation.images.exterior_1_left", "observation.images.wrist_left"),
        state_key="observation.state.cartesian_position_full",
    )
    w.add_episode(T.row_frames(n, 1), T.row_frames(n, 3), states, task="open the drawer")
    w.close()
    # Rewrite the frame table the way the port stores it: a 6-D pose and a 1-D gripper column.
    path = tmp_path / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    full = np.asarray(t.column("observation.state.cartesian_position_full").to_pylist())
    t = t.drop(["observation.state.cartesian_position_full"])
    t = t.append_column(
        "observation.state.cartesian_position", pa.array(list(full[:, :6]), type=pa.list_(pa.float32(), 6))
    )
    t = t.append_column(
        "observation.state.gripper_position", pa.array(list(full[:, 6:]), type=pa.list_(pa.float32(), 1))
    )
    pq.write_table(t, path)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    info["features"]["observation.state.cartesian_position"] = {"dtype": "float32", "shape": [6], "names": None}
    info["features"]["observation.state.gripper_position"] = {"dtype": "float32", "shape": [1], "names": None}
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    ep = read_episode(
        tmp_path,
        "lerobot",
        episode=0,
        side_camera="observation.images.exterior_1_left",
        wrist_key="observation.images.wrist_left",
        state_key="observation.state.cartesian_position",
        gripper_key="observation.state.gripper_position",
    )
    np.testing.assert_array_equal(ep.states, states.astype(np.float32).astype(np.float64))
    assert rows_and_cams(ep.side_frames([0, 11])) == [(0, 1), (11, 1)]
    assert rows_and_cams(ep.wrist_frames([6])) == [(6, 3)]
    assert ep.meta["task"] == "open the drawer"
    with pytest.raises(DataError, match="gripper_key"):
        read_episode(
            tmp_path,
            "lerobot",
            side_camera="observation.images.exterior_1_left",
            wrist_key="observation.images.wrist_left",
            state_key="observation.state.cartesian_position",
        )
