"""LeRobot datasets by hub repo id (through LeRobot's local copies, offline) and cameras stored as ``image``
features (one PNG per frame in the data files) instead of videos."""

import io
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from duetwm.cli import main
from duetwm.data import testing as T
from duetwm.data.lerobot import LeRobotDataset, resolve_dataset_root
from duetwm.data.readers import list_episodes, read_episode
from duetwm.errors import DataError

H, W = 32, 48


def test_a_repo_id_resolves_to_lerobots_local_copy(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot"))
    states = T.write_lerobot(tmp_path / "lerobot" / "someone" / "pick-cups", lengths=(10, 12))
    assert resolve_dataset_root("someone/pick-cups") == str(tmp_path / "lerobot" / "someone" / "pick-cups")
    refs = list_episodes("someone/pick-cups", "lerobot")
    assert [k for _, k in refs] == ["0", "1"] and refs[0][0] == str(tmp_path / "lerobot/someone/pick-cups")
    with read_episode("someone/pick-cups", format="lerobot", episode=1) as ep:
        np.testing.assert_allclose(ep.states, states[1], atol=1e-6)
        assert ep.meta["episode_id"] == "pick-cups/000001"
    local = tmp_path / "here"
    T.write_lerobot(local, lengths=(5,))
    monkeypatch.chdir(tmp_path)
    assert resolve_dataset_root("here") == "here"  # a path that exists is never a repo id
    assert main(["data", "inspect", "someone/pick-cups", "--format", "lerobot", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == 2 and [r["length"] for r in report["read"]] == [10, 12]


def test_a_repo_id_missing_offline_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot"))
    with pytest.raises(DataError, match="not in .*someone/absent and the hub is offline"):
        list_episodes("someone/absent", "lerobot")


def _png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def _to_image_features(root, lengths, by_path: bool = False):
    """Rewrite a dataset's cameras as ``image`` features: PNG structs in the data files, no videos."""
    info = json.loads((root / "meta/info.json").read_text())
    keys = {"observation.images.side": 1, "observation.images.wrist": 3}
    for key in keys:
        info["features"][key] = {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]}
    (root / "meta/info.json").write_text(json.dumps(info))
    for e, n in enumerate(lengths):
        f = root / info["data_path"].format(chunk_index=0, file_index=e)
        table = pq.read_table(f)
        table = table.take(pa.array(np.arange(n)[::-1]))  # rows stored out of order: the reader sorts them
        for key, cam in keys.items():
            cells = []
            for row, frame in enumerate(T.row_frames(n, cam, H, W)):
                if by_path:
                    rel = f"images/{key}/episode_{e:06d}/frame_{row:06d}.png"
                    (root / rel).parent.mkdir(parents=True, exist_ok=True)
                    (root / rel).write_bytes(_png(frame))
                    cells.append({"bytes": None, "path": rel})
                else:
                    cells.append({"bytes": _png(frame), "path": None})
            table = table.append_column(key, pa.array(cells[::-1]))
        pq.write_table(table, f)
    for v in (root / "videos").rglob("*.mp4"):
        v.unlink()


@pytest.mark.parametrize("by_path", [False, True])
def test_image_feature_cameras_are_read(tmp_path, by_path):
    lengths = (6, 8)
    states = T.write_lerobot(tmp_path, lengths=lengths)
    _to_image_features(tmp_path, lengths, by_path)
    ds = LeRobotDataset(tmp_path)
    ep = ds.episode(1)
    np.testing.assert_allclose(ep.states, states[1], atol=1e-6)
    for view, cam in (("side", 1), ("wrist", 3)):
        frames = ep.frames(view, [0, 3, 7])
        assert frames.shape == (3, H, W, 3)
        assert [T.decode_row(f) for f in frames] == [(0, cam), (3, cam), (7, cam)]
    assert ep.frames("side", [2], size=(16, 24)).shape == (1, 16, 24, 3)


def test_bad_camera_dtype_and_missing_image_file_are_errors(tmp_path):
    T.write_lerobot(tmp_path, lengths=(4,))
    _to_image_features(tmp_path, (4,), by_path=True)
    next((tmp_path / "images").rglob("frame_000002.png")).unlink()
    with pytest.raises(DataError, match="frame_000002.png: image of camera"):
        LeRobotDataset(tmp_path).episode(0)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    info["features"]["observation.images.side"]["dtype"] = "float32"
    (tmp_path / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DataError, match="'observation.images.side' has dtype 'float32'; expected video or image"):
        LeRobotDataset(tmp_path)


def test_collect_push_needs_a_repo_id(tmp_path, capsys):
    assert main(["collect", "--episodes", "1", "--out", str(tmp_path / "d"), "--push", "not/a/repo"]) == 2
    assert "expected a hub dataset repo id USER/DATASET" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
