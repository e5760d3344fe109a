"""Clips on the control clock, actions across the yaw wrap, and the ClipDataset (determinism, workers, mixture)."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from duetwm.data import testing as T
from duetwm.data.clips import ClipDataset, sample_clip, split_of
from duetwm.data.config import DataConfig, IndexConfig, SourceConfig
from duetwm.data.index import build_index
from duetwm.data.readers import read_episode
from duetwm.data.video import resize_frames
from duetwm.errors import ConfigError, DataError

CFG = IndexConfig(frames=4, fps=4.0)


def wrap_states(n):
    """Yaw from 3.0 rad in +0.06 steps: crosses +pi -> -pi; small roll/pitch wobble; gripper closes."""
    t = np.arange(n, dtype=np.float64)
    s = np.zeros((n, 7))
    s[:, 0], s[:, 1], s[:, 2] = 0.5 + 0.01 * t, 0.02 * np.sin(t), 0.2
    s[:, 3], s[:, 4] = 0.05 * np.sin(0.3 * t), -0.04 * np.cos(0.2 * t)
    s[:, 5] = (3.0 + 0.06 * t + np.pi) % (2 * np.pi) - np.pi
    s[:, 6] = np.clip(t / n, 0, 1)
    return s


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("clips")
    T.write_droid_raw(root / "droid" / "a", n=30, states=wrap_states(30))  # video one short -> 29 rows
    T.write_droid_raw(root / "droid" / "b", n=21, ext1_y=-1.0, ext2_y=1.0)
    build_index(root / "droid", "droid-raw", out=root / "droid.parquet", cfg=CFG, progress=False)
    T.write_lerobot(root / "lr", lengths=(16, 20, 24, 13))
    build_index(root / "lr", "lerobot", out=root / "lr.parquet", cfg=CFG, progress=False)
    return root


def test_clip_rows_frames_and_wrap_safe_actions(data):
    ep = read_episode(data / "droid" / "a", "droid-raw")
    assert ep.length == 29
    clip = sample_clip(ep, start=0, frames=8, fps=4.0)  # 15 Hz / 4 FPS -> every 4th row
    np.testing.assert_array_equal(clip["rows"], 4 * np.arange(8))
    assert [T.decode_row(f) for f in clip["side"]] == [(int(r), 2) for r in clip["rows"]]
    assert [T.decode_row(f) for f in clip["wrist"]] == [(int(r), 3) for r in clip["rows"]]
    s = wrap_states(30)[clip["rows"]]
    np.testing.assert_array_equal(clip["states"], s)
    # reference: relative rotation R_{t+1} R_t^T as Euler "xyz" by SciPy, independent of duetwm.geometry
    r = Rotation.from_euler("xyz", s[:, 3:6])
    d_rot = (r[1:] * r[:-1].inv()).as_euler("xyz")
    np.testing.assert_allclose(clip["actions"][:, 3:6], d_rot, atol=1e-9)
    np.testing.assert_allclose(clip["actions"][:, :3], np.diff(s[:, :3], axis=0), atol=1e-12)
    np.testing.assert_allclose(clip["actions"][:, 6], np.diff(s[:, 6]), atol=1e-12)
    assert np.abs(clip["actions"][:, 5]).max() < 0.4  # the yaw wrap is a small step, not ~2 pi
    assert np.abs(np.diff(s[:, 5])).max() > 6  # ... although the absolute yaw jumps
    with pytest.raises(DataError, match="clip start"):
        sample_clip(ep, start=1, frames=8, fps=4.0)  # would need row 29


def test_resize_squash_and_crop():
    f = np.zeros((1, 20, 40, 3), np.uint8)
    f[:, :, :10] = 200  # left quarter bright
    sq = resize_frames(f, 10, channels="first", mode="squash")
    cr = resize_frames(f, 10, channels="first", mode="crop")
    assert sq.shape == cr.shape == (1, 3, 10, 10) and sq.dtype == torch.uint8
    last = resize_frames(f, (5, 10), channels="last")
    assert last.shape == (1, 5, 10, 3) and torch.equal(
        last.permute(0, 3, 1, 2), resize_frames(f, (5, 10), channels="first")
    )
    assert sq[0, 0, :, :2].float().mean() > 150  # squash keeps the left quarter (2.5 of 10 columns)
    assert cr.float().max() == 0  # the centre square (columns 10..30) is dark
    with pytest.raises(DataError):
        resize_frames(f, 10, channels="first", mode="pad")


def test_dataset_items_match_index_and_grid(data):
    ds = ClipDataset(data / "droid.parquet", frames=4, fps=4.0, image_size=24)
    # episode a: 29 rows, span 13, grid 4 -> starts 0..16 (5); b: 20 rows -> starts 0,4 (2)
    assert len(ds) == 7
    item = ds[0]
    assert item["side"].shape == (4, 3, 24, 24) and item["side"].dtype == torch.uint8
    assert item["states"].dtype == torch.float32 and item["actions"].shape == (3, 7)
    assert item["rows"].dtype == torch.int64
    for i in range(len(ds)):
        it = ds[i]
        side = [T.decode_row(f.permute(1, 2, 0).numpy())[0] for f in it["side"]]
        assert side == it["rows"].tolist()
        assert it["rows"][0] % 4 == 0
    rows = ds.usable_rows()
    assert set(rows) == {"TEST+a", "TEST+b"}
    np.testing.assert_array_equal(rows["TEST+a"], np.arange(0, 29, 4))  # every 4th row, nothing else
    fr = ds.read_frames("TEST+b", [0, 8])
    assert [T.decode_row(f.permute(1, 2, 0).numpy()) for f in fr["side"]] == [(0, 1), (8, 1)]
    nofr = ClipDataset(data / "droid.parquet", frames=4, fps=4.0, load_images=False)
    it = nofr[3]
    assert (
        "side" not in it and torch.equal(it["states"], ds[3]["states"]) and torch.equal(it["actions"], ds[3]["actions"])
    )
    all_starts = ClipDataset(data / "droid.parquet", frames=4, fps=4.0, start_grid=1, load_images=False)
    assert len(all_starts) == (29 - 13 + 1) + (20 - 13 + 1)


def test_mixture_is_deterministic_weighted_and_worker_safe(data):
    kw = dict(frames=4, fps=4.0, image_size=16, samples_per_epoch=600, load_images=False)
    ds = ClipDataset([(data / "lr.parquet", 3.0), (data / "droid.parquet", 1.0)], seed=7, **kw)
    ids = [ds[i]["episode_id"] for i in range(600)]
    frac = np.mean([i.startswith("lr/") for i in ids])
    assert 0.69 < frac < 0.81  # weight 3:1 -> 0.75, whatever the sources' sizes
    again = ClipDataset([(data / "lr.parquet", 3.0), (data / "droid.parquet", 1.0)], seed=7, **kw)
    assert [again[i]["episode_id"] for i in range(50)] == ids[:50]
    other = ClipDataset([(data / "lr.parquet", 3.0), (data / "droid.parquet", 1.0)], seed=8, **kw)
    assert [other[i]["rows"].tolist() for i in range(50)] != [ds[i]["rows"].tolist() for i in range(50)]
    ds.set_epoch(1)
    assert [ds[i]["rows"].tolist() for i in range(50)] != [again[i]["rows"].tolist() for i in range(50)]
    # decoding in 2 DataLoader workers gives exactly the items of the main process
    img = ClipDataset(
        [(data / "lr.parquet", 1.0), (data / "droid.parquet", 1.0)],
        frames=4,
        fps=4.0,
        image_size=16,
        samples_per_epoch=12,
        seed=1,
    )
    _ = img[0]  # the parent holds open files before forking
    ref = [img[i] for i in range(12)]
    loader = torch.utils.data.DataLoader(img, batch_size=3, num_workers=2, shuffle=False)
    got = [b for b in loader]
    for k in range(12):
        b, j = got[k // 3], k % 3
        assert b["episode_id"][j] == ref[k]["episode_id"]
        assert torch.equal(b["side"][j], ref[k]["side"]) and torch.equal(b["wrist"][j], ref[k]["wrist"])
        assert torch.equal(b["actions"][j], ref[k]["actions"])


def test_split_by_episode_and_config(data):
    full = ClipDataset(data / "lr.parquet", frames=4, load_images=False)
    tr = ClipDataset(data / "lr.parquet", frames=4, load_images=False, split="train", val_fraction=0.5)
    va = ClipDataset(data / "lr.parquet", frames=4, load_images=False, split="val", val_fraction=0.5)
    ids_tr, ids_va = {r["episode_id"] for r in tr.episodes()}, {r["episode_id"] for r in va.episodes()}
    assert ids_tr.isdisjoint(ids_va) and ids_tr | ids_va == {r["episode_id"] for r in full.episodes()}
    assert all(split_of(i, 0.5) == "val" for i in ids_va)
    assert len(tr) + len(va) == len(full)
    cfg = DataConfig(
        sources=[
            SourceConfig(format="lerobot", root=str(data / "lr"), weight=2.0),
            SourceConfig(format="droid-raw", index=str(data / "droid.parquet")),
        ],
        frames=4,
    )
    ds = ClipDataset.from_config(cfg, image_size=16, split="train", samples_per_epoch=20)
    assert len(ds.sources) == 2 and ds[0]["side"].shape == (4, 3, 16, 16)
    with pytest.raises(ConfigError, match="data.resize"):
        ClipDataset(data / "lr.parquet", resize="stretch")
    with pytest.raises(DataError, match="no clips"):
        ClipDataset(data / "lr.parquet", frames=40)


def test_states_only_clips_open_no_video(data, tmp_path):
    """A run on a feature cache reads states alone: its clips are the same with every video deleted, and
    only a dataset that decodes frames needs them (DROID raw and LeRobot read their h5 / data file)."""
    import shutil

    for name, fmt in (("droid", "droid-raw"), ("lr", "lerobot")):
        shutil.copytree(data / name, tmp_path / name)
        index = tmp_path / f"{name}.parquet"
        build_index(tmp_path / name, fmt, out=index, cfg=CFG, progress=False)
        want = ClipDataset(index, frames=4, fps=4.0, start_grid=1, load_images=False)
        expected = [want[i] for i in range(len(want))]
        videos = sorted((tmp_path / name).rglob("*.mp4"))
        assert videos
        for v in videos:
            v.unlink()
        got = ClipDataset(index, frames=4, fps=4.0, start_grid=1, load_images=False)
        assert len(got) == len(expected)
        for i, it in enumerate(expected):
            again = got[i]
            assert again["episode_id"] == it["episode_id"] and torch.equal(again["rows"], it["rows"])
            assert torch.equal(again["states"], it["states"]) and torch.equal(again["actions"], it["actions"])
        with pytest.raises(DataError, match="missing"):
            ClipDataset(index, frames=4, fps=4.0, image_size=16)[0]


def test_states_only_read_refuses_an_episode_shorter_than_its_index(data, tmp_path):
    import shutil

    import h5py

    shutil.copytree(data / "droid" / "b", tmp_path / "droid" / "b")
    index = tmp_path / "droid.parquet"
    build_index(tmp_path / "droid", "droid-raw", out=index, cfg=CFG, progress=False)
    with h5py.File(tmp_path / "droid" / "b" / "trajectory.h5", "a") as f:  # the h5 rewritten 6 rows shorter
        for key in ("observation/robot_state/cartesian_position", "observation/robot_state/gripper_position"):
            kept = f[key][:15]
            del f[key]
            f[key] = kept
    ds = ClipDataset(index, frames=4, fps=4.0, load_images=False)
    with pytest.raises(DataError, match=r"15 states, the index says 20 \(re-index\)"):
        ds[0]
