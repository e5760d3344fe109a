"""One dataset source syntax, ``[FORMAT:]PATH``, for every command that takes a dataset."""

import json

import numpy as np
import pytest

from duetwm.cli import main
from duetwm.data import testing as T
from duetwm.data.sources import parse_source, split_source
from duetwm.errors import DataError


@pytest.fixture(scope="module")
def lerobot_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr") / "sim"
    T.write_lerobot(root, lengths=(20, 24))
    return root


def test_parse_source_prefix_flag_and_detection(lerobot_root, tmp_path):
    assert split_source("lerobot:data/sim") == ("lerobot", "data/sim")
    assert split_source("/data/run:1") == (None, "/data/run:1")  # a path with a colon is a path
    for spec in (f"lerobot:{lerobot_root}", str(lerobot_root)):
        s = parse_source(spec)
        assert (s.format, s.root) == ("lerobot", str(lerobot_root))
    assert parse_source(str(lerobot_root), "lerobot").format == "lerobot"
    odd = tmp_path / "lerobot:odd"  # an existing path that looks like FORMAT:PATH stays a path
    T.write_lerobot(odd, lengths=(20,))
    assert parse_source(str(odd)).root == str(odd)
    with pytest.raises(DataError, match="unknown format 'parquet'"):
        parse_source("parquet:/x", what="--data")
    with pytest.raises(DataError, match="says 'lerobot' but --format says 'roboarena'"):
        parse_source(f"lerobot:{lerobot_root}", "roboarena")
    with pytest.raises(DataError, match="does not exist"):
        parse_source(str(tmp_path / "nothing"))
    with pytest.raises(DataError, match="write it as FORMAT:"):
        parse_source(str(tmp_path))  # exists but holds no dataset


def test_every_data_command_takes_the_same_source(lerobot_root, tmp_path, capsys):
    spec = f"lerobot:{lerobot_root}"
    for form in (spec, str(lerobot_root)):
        assert main(["data", "inspect", form, "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["format"] == "lerobot" and report["episodes"] == 2 and report["path"] == str(lerobot_root)
    out = tmp_path / "index.parquet"
    assert main(["data", "index", spec, "--out", str(out), "--frames", "4", "--quiet", "--no-check-decode"]) == 0
    assert "2 episodes, 2 usable" in capsys.readouterr().out
    assert json.loads(out.with_suffix(".json").read_text())["format"] == "lerobot"
    clip = tmp_path / "clip.npz"
    args = ["data", "clip", spec, "--episode", "1", "--start", "0", "--frames", "3", "--out", str(clip)]
    assert main(args) == 0
    np.testing.assert_array_equal(np.load(clip)["rows"], [0, 4, 8])  # 15 Hz at 4 FPS
    assert main(["data", "inspect", "lerobot:" + str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("duet data: error:") and str(tmp_path / "missing") in err


def test_analysis_episodes_take_the_source_syntax(lerobot_root):
    from duetwm.analysis.episodes import load_episode

    a = load_episode(f"lerobot:{lerobot_root}#1")
    b = load_episode(f"{lerobot_root}#1")
    assert a.length == b.length == 6 and np.array_equal(a.side, b.side) and np.array_equal(a.rows, b.rows)
