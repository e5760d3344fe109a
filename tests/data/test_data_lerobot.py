"""LeRobot v3 writer: valid layout, identical read-back, resume, durability, bad input."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from duetwm import geometry
from duetwm.data import testing as T
from duetwm.data.lerobot import LeRobotDataset, LeRobotWriter
from duetwm.data.readers import read_episode
from duetwm.errors import DataError

H, W = 32, 48


def test_writer_layout_is_v3(tmp_path):
    T.write_lerobot(tmp_path, lengths=(10, 12))
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15 and isinstance(info["fps"], int)
    assert info["total_episodes"] == 2 and info["total_frames"] == 22 and info["total_tasks"] == 2
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    assert feats["observation.images.side"]["dtype"] == "video" and feats["observation.images.side"]["shape"] == [
        H,
        W,
        3,
    ]
    assert feats["observation.state"]["shape"] == [7] and feats["observation.state"]["names"][5] == "yaw"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in feats
    eps = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["length"] for e in eps] == [10, 12]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 10), (10, 22)]
    assert eps[1]["videos/observation.images.wrist/file_index"] == 1
    assert eps[1]["videos/observation.images.wrist/to_timestamp"] == pytest.approx(12 / 15)
    assert eps[0]["tasks"] == ["task 0"]
    tasks = pq.read_table(tmp_path / "meta/tasks.parquet").to_pydict()
    assert dict(zip(tasks["task"], tasks["task_index"])) == {"task 0": 0, "task 1": 1}
    frames = pq.read_table(tmp_path / "data/chunk-000/file-001.parquet").to_pydict()
    assert frames["index"] == list(range(10, 22)) and frames["frame_index"] == list(range(12))
    assert frames["episode_index"] == [1] * 12 and frames["task_index"] == [1] * 12
    np.testing.assert_allclose(frames["timestamp"], np.arange(12) / 15, atol=1e-6)
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    all_states = np.concatenate([T.known_states(10, seed=0), T.known_states(12, seed=1)]).astype(np.float32)
    np.testing.assert_allclose(stats["observation.state"]["mean"], all_states.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], all_states.std(0), atol=1e-6)
    assert stats["observation.state"]["count"] == [22]
    assert np.asarray(stats["observation.images.side"]["mean"]).shape == (3, 1, 1)


@pytest.mark.parametrize("pix_fmt,crf,tol", [("yuv444p", 0, 2), ("yuv420p", 18, 7)])
def test_read_back_identical(tmp_path, pix_fmt, crf, tol):
    n = 17
    states = T.known_states(n, seed=3)
    side, wrist = T.row_frames(n, 1, H, W), T.row_frames(n, 3, H, W)
    with LeRobotWriter(tmp_path, fps=15, image_size=(H, W), pix_fmt=pix_fmt, crf=crf, state_dtype="float64") as w:
        assert w.add_episode(side, wrist, states, task="reach", extra={"seed": 5}) == 0
    ep = read_episode(tmp_path, "lerobot", episode=0)
    np.testing.assert_array_equal(ep.states, states)  # float64 storage: exact
    rows = np.arange(n)
    got = ep.side_frames(rows)
    assert np.abs(got.astype(int) - side).max() <= tol
    assert [T.decode_row(f) for f in got] == [(i, 1) for i in rows]
    assert [T.decode_row(f) for f in ep.wrist_frames(rows[::-1])] == [(i, 3) for i in rows[::-1]]
    assert ep.meta["extra"] == {"seed": 5} and ep.meta["task"] == "reach" and ep.rate == 15.0
    # default actions: actions_from_states with a zero last row
    act = np.asarray(pq.read_table(tmp_path / "data/chunk-000/file-000.parquet").column("action").to_pylist())
    np.testing.assert_allclose(act[:-1], geometry.actions_from_states(states), atol=1e-12)
    np.testing.assert_array_equal(act[-1], np.zeros(7))


def test_float32_states_and_explicit_actions(tmp_path):
    n = 8
    states = T.known_states(n)
    actions = np.random.default_rng(0).normal(size=(n, 7))
    with LeRobotWriter(tmp_path, fps=10, image_size=(H, W)) as w:
        w.add_episode(T.row_frames(n, 1), T.row_frames(n, 3), states, actions=actions)
    ep = read_episode(tmp_path, "lerobot")
    np.testing.assert_array_equal(ep.states, states.astype(np.float32).astype(np.float64))
    act = np.asarray(pq.read_table(tmp_path / "data/chunk-000/file-000.parquet").column("action").to_pylist())
    np.testing.assert_array_equal(act, actions.astype(np.float32))
    assert ep.rate == 10.0


def test_resume_appends_and_exposes_extras(tmp_path):
    with LeRobotWriter(tmp_path, fps=15, image_size=(H, W)) as w:
        for seed in (11, 12):
            w.add_episode(
                T.row_frames(6, 1), T.row_frames(6, 3), T.known_states(6, seed=seed), extra={"seed": np.int64(seed)}
            )
    w = LeRobotWriter(tmp_path, fps=15, image_size=(H, W))
    assert w.num_episodes == 2 and [e["seed"] for e in w.episode_extras()] == [11, 12]
    assert w.add_episode(T.row_frames(7, 1), T.row_frames(7, 3), T.known_states(7, seed=13), extra={"seed": 13}) == 2
    w.close()
    ds = LeRobotDataset(tmp_path)
    assert len(ds) == 3 and ds.episodes[2]["dataset_from_index"] == 12
    np.testing.assert_array_equal(ds.episode(2).states, T.known_states(7, seed=13).astype(np.float32))
    with pytest.raises(DataError, match="fps"):
        LeRobotWriter(tmp_path, fps=30, image_size=(H, W))
    with pytest.raises(DataError, match="camera"):
        LeRobotWriter(tmp_path, fps=15, image_size=(64, 64))


def test_kill_during_episode_loses_only_that_episode(tmp_path, monkeypatch):
    w = LeRobotWriter(tmp_path, fps=15, image_size=(H, W))
    w.add_episode(T.row_frames(6, 1), T.row_frames(6, 3), T.known_states(6), extra={"seed": 0})

    def crash(*a, **k):
        raise KeyboardInterrupt  # killed after the episode's files, before its metadata

    monkeypatch.setattr(LeRobotWriter, "_write_meta", crash)
    with pytest.raises(KeyboardInterrupt):
        w.add_episode(T.row_frames(9, 1), T.row_frames(9, 3), T.known_states(9), extra={"seed": 1})
    monkeypatch.undo()
    assert not list(tmp_path.rglob("*.tmp"))
    w2 = LeRobotWriter(tmp_path, fps=15, image_size=(H, W))
    assert w2.num_episodes == 1 and w2.episode_extras() == [{"seed": 0}]
    assert w2.add_episode(T.row_frames(5, 1), T.row_frames(5, 3), T.known_states(5), extra={"seed": 1}) == 1
    ep = read_episode(tmp_path, "lerobot", episode=1)
    assert ep.length == 5 and [T.decode_row(f)[0] for f in ep.side_frames(range(5))] == list(range(5))


def test_writer_rejects_bad_input(tmp_path):
    w = LeRobotWriter(tmp_path, fps=15, image_size=(H, W))
    s = T.known_states(4)
    with pytest.raises(DataError, match="side frames"):
        w.add_episode(T.row_frames(4, 1, 16, 16), T.row_frames(4, 3), s)
    with pytest.raises(DataError, match="wrist frames"):
        w.add_episode(T.row_frames(4, 1), T.row_frames(3, 3), s)
    bad = s.copy()
    bad[1, 2] = np.nan
    with pytest.raises(DataError, match="NaN"):
        w.add_episode(T.row_frames(4, 1), T.row_frames(4, 3), bad)
    with pytest.raises(DataError, match="states"):
        w.add_episode(T.row_frames(4, 1), T.row_frames(4, 3), s[:, :6])
    with pytest.raises(DataError, match="JSON"):
        w.add_episode(T.row_frames(4, 1), T.row_frames(4, 3), s, extra={"x": object()})
    assert w.num_episodes == 0
    (tmp_path / "old" / "meta").mkdir(parents=True)  # appending to a dataset whose info.json is damaged
    for text, msg in (('{"fps": 15', "unreadable info.json"), ("[15]", "not a LeRobot info object")):
        (tmp_path / "old" / "meta" / "info.json").write_text(text)
        with pytest.raises(DataError, match=msg):
            LeRobotWriter(tmp_path / "old", fps=15, image_size=(H, W))


def test_reads_episodes_packed_into_shared_files(tmp_path):
    """LeRobot itself packs many episodes per data file and per video file (from/to timestamps)."""
    lengths = (9, 13)
    T.write_lerobot(tmp_path, lengths=lengths)
    T.pack_lerobot(tmp_path, lengths)  # episode 0's rows 0..8 then episode 1's rows 0..12 (row-coded per episode)
    assert not (tmp_path / "videos/observation.images.side/chunk-000/file-001.mp4").exists()
    ep = read_episode(tmp_path, "lerobot", episode=1)
    assert ep.length == 13
    np.testing.assert_array_equal(ep.states, T.known_states(13, seed=1).astype(np.float32))
    assert [T.decode_row(f) for f in ep.side_frames([0, 6, 12])] == [(0, 1), (6, 1), (12, 1)]
    assert [T.decode_row(f) for f in ep.wrist_frames([12])] == [(12, 3)]
    ep0 = read_episode(tmp_path, "lerobot", episode=0)
    assert ep0.length == 9 and [T.decode_row(f)[0] for f in ep0.side_frames(range(9))] == list(range(9))


LEROBOT_STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def test_stats_have_lerobot_quantiles_and_index_features(tmp_path):
    """Every feature LeRobot computes stats for (index columns too) has LeRobot's statistics, quantiles
    included (pi0.5-style quantile normalisation reads q01/q99): the first value whose cumulative count
    reaches q * N, as LeRobot's histogram reads it; dataset quantiles are the count-weighted mean of the
    episodes' (LeRobot's aggregate_stats)."""
    lengths = (10, 12)
    T.write_lerobot(tmp_path, lengths=lengths)
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    keys = ("observation.images.side", "observation.images.wrist", "observation.state", "action")
    for key in (*keys, "timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert set(stats.get(key, {})) == LEROBOT_STATS, key
    eps = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    qs = (0.01, 0.10, 0.50, 0.90, 0.99)
    states = [T.known_states(n, seed=e).astype(np.float32).astype(np.float64) for e, n in enumerate(lengths)]
    for e, s in enumerate(states):
        for q in qs:
            name = f"q{round(q * 100):02d}"
            np.testing.assert_allclose(
                eps[e][f"stats/observation.state/{name}"], np.quantile(s, q, axis=0, method="inverted_cdf"), atol=1e-6
            )
    for q in qs:
        name = f"q{round(q * 100):02d}"
        want = sum(n * np.quantile(s, q, axis=0, method="inverted_cdf") for n, s in zip(lengths, states)) / sum(lengths)
        np.testing.assert_allclose(stats["observation.state"][name], want, atol=1e-6)
    ts = stats["timestamp"]
    assert ts["min"] == [0.0] and ts["max"] == pytest.approx([11 / 15]) and ts["count"] == [22]
    assert stats["index"]["max"] == [21] and stats["episode_index"]["mean"] == pytest.approx([12 / 22])
    assert stats["frame_index"]["q50"] == pytest.approx([(10 * 4 + 12 * 5) / 22])  # 5th of 10, 6th of 12
    # images: per channel in [0, 1], shaped [3, 1, 1]; exact over every pixel of the frames given
    side = T.row_frames(lengths[0], 1, H, W).reshape(-1, 3).astype(np.float64) / 255
    for name, want in (
        ("mean", side.mean(0)),
        ("std", side.std(0)),
        ("q10", np.quantile(side, 0.1, axis=0, method="inverted_cdf")),
    ):
        got = np.asarray(eps[0][f"stats/observation.images.side/{name}"])
        np.testing.assert_allclose(got, want, atol=1e-9)
    assert np.asarray(stats["observation.images.side"]["q99"]).shape == (3, 1, 1)


def test_frame_conversion_threads_argument_follows_pyav_version():
    """PyAV < 17 (LeRobot 0.4 pins av < 16) has no ``threads`` argument on reformat / to_ndarray."""
    import av

    from duetwm.data.video import single_thread_conversion

    assert single_thread_conversion("15.1.0") == {} and single_thread_conversion("16.1.0") == {}
    assert single_thread_conversion("17.0.0") == {"threads": 1} == single_thread_conversion("18.1.1")
    frame = av.VideoFrame.from_ndarray(np.zeros((4, 4, 3), np.uint8), format="rgb24")
    assert frame.reformat(format="yuv420p", **single_thread_conversion(av.__version__)).format.name == "yuv420p"


def test_resuming_a_dataset_written_without_quantiles(tmp_path):
    """Appending to a dataset from before quantile / index stats: no partial stats, every row keeps its columns."""
    T.write_lerobot(tmp_path, lengths=(6,))
    ep_path = tmp_path / "meta/episodes/chunk-000/file-000.parquet"
    old = pq.read_table(ep_path)
    keep = [c for c in old.column_names if not (c.split("/")[-1].startswith("q") or "_index/" in c or "/index/" in c)]
    keep = [c for c in keep if not c.startswith("stats/timestamp/")]
    pq.write_table(old.select(keep), ep_path)
    with LeRobotWriter(tmp_path, fps=15, image_size=(H, W)) as w:
        w.add_episode(T.row_frames(5, 1, H, W), T.row_frames(5, 3, H, W), T.known_states(5, seed=2), task="t")
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    assert set(stats) == {"observation.images.side", "observation.images.wrist", "observation.state", "action"}
    assert set(stats["observation.state"]) == {"min", "max", "mean", "std", "count"}
    assert stats["observation.state"]["count"] == [11]
    rows = pq.read_table(ep_path).to_pylist()
    assert rows[0]["stats/observation.state/q50"] is None and len(rows[1]["stats/observation.state/q50"]) == 7
    assert rows[1]["stats/index/min"] == [6]


def test_a_packed_video_is_scanned_once_per_process(tmp_path):
    """Episodes packed into one video share its scan (a demux reads the whole file), until the file changes."""
    from duetwm.data import video
    from duetwm.data.video import encode_video

    lengths = (9, 13, 7)
    T.write_lerobot(tmp_path, lengths=lengths)
    T.pack_lerobot(tmp_path, lengths)
    video._scan.cache_clear()
    for e, n in enumerate(lengths):
        with read_episode(tmp_path, "lerobot", episode=e) as ep:
            assert [T.decode_row(f)[0] for f in ep.side_frames([0, n - 1])] == [0, n - 1]
            assert [T.decode_row(f) for f in ep.wrist_frames([n - 1])] == [(n - 1, 3)]
    assert video._scan.cache_info().misses == 2  # one scan per camera's file, for three episodes
    # the shared file rewritten shorter: episode 1 is refused, not served from the old scan
    side = tmp_path / "videos/observation.images.side/chunk-000/file-000.mp4"
    encode_video(side, np.concatenate([T.row_frames(n, 1) for n in lengths])[:14], 15, pix_fmt="yuv444p", crf=0)
    with pytest.raises(DataError, match="5 frames but the trajectory has 13"):
        read_episode(tmp_path, "lerobot", episode=1)
