"""`duet data index | inspect | clip` through the real command line entry point."""

import json

import numpy as np

from duetwm import geometry
from duetwm.cli import main
from duetwm.data import testing as T


def test_index_inspect_clip(tmp_path, capsys):
    root = tmp_path / "ra"
    T.write_roboarena(root / "s1", policy="pi0", n=20)
    T.write_roboarena(root / "s1", policy="octo", n=6)  # too short for 4 frames at 4 fps
    T.write_roboarena(root / "s2", policy="pi0", n=20, cameras=("left", "wrist"))  # no right camera
    out = tmp_path / "index" / "ra.parquet"
    assert (
        main(["data", "index", str(root), "--format", "roboarena", "--out", str(out), "--frames", "4", "--quiet"]) == 0
    )
    text = capsys.readouterr().out
    assert "3 episodes, 1 usable" in text and "too_short" in text and "missing_camera" in text
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["counts"] == {"ok": 1, "missing_camera": 1, "too_short": 1}

    assert main(["data", "inspect", str(root / "s1"), "--json"]) == 0  # format detected
    report = json.loads(capsys.readouterr().out)
    assert report["format"] == "roboarena" and report["episodes"] == 2
    pi0 = [r for r in report["read"] if "pi0" in r["episode_id"]][0]
    assert pi0["length"] == 20 and pi0["rate_hz"] == 15.0 and pi0["cameras"]["side"]["fps_tag"] == 10.0
    assert pi0["cameras"]["wrist"]["width"] == 48 and pi0["cameras"]["wrist"]["height"] == 32
    assert main(["data", "inspect", str(root / "s1")]) == 0
    assert "roboarena, 2 episodes" in capsys.readouterr().out

    clip = tmp_path / "clip.npz"
    rc = main(
        [
            "data",
            "clip",
            str(root / "s1"),
            "--format",
            "roboarena",
            "--episode",
            "1",
            "--start",
            "3",
            "--frames",
            "4",
            "--fps",
            "5",
            "--out",
            str(clip),
        ]
    )
    assert rc == 0
    z = np.load(clip)
    rows = 3 + 3 * np.arange(4)  # 15 Hz at 5 FPS -> every 3rd row
    np.testing.assert_array_equal(z["rows"], rows)
    assert z["side"].shape == (4, 32, 48, 3) and z["side"].dtype == np.uint8 and z["wrist"].shape == (4, 32, 48, 3)
    assert [T.decode_row(f) for f in z["side"]] == [(int(r), 2) for r in rows]
    assert [T.decode_row(f) for f in z["wrist"]] == [(int(r), 3) for r in rows]
    states = T.known_states(20)[rows]
    assert z["states"].dtype == np.float64 and z["actions"].shape == (3, 7)
    np.testing.assert_allclose(z["states"], states, atol=1e-12)
    np.testing.assert_allclose(z["actions"], geometry.actions_from_states(states), atol=1e-12)


def test_cli_errors_exit_2(tmp_path, capsys):
    assert main(["data", "inspect", str(tmp_path)]) == 2
    assert "cannot tell the dataset format" in capsys.readouterr().err
    T.write_lerobot(tmp_path / "lr", lengths=(10,))
    assert (
        main(["data", "clip", str(tmp_path / "lr"), "--episode", "3", "--start", "0", "--out", str(tmp_path / "c.npz")])
        == 2
    )
    assert "--episode 3 out of range" in capsys.readouterr().err
    assert main(["data", "clip", str(tmp_path / "lr"), "--start", "5", "--out", str(tmp_path / "c.npz")]) == 2
    assert "clip start 5" in capsys.readouterr().err
    for bad in (["--fps", "0"], ["--fps", "-4"], ["--frames", "1"]):  # no ZeroDivisionError, no 1-frame clip
        assert main(["data", "clip", str(tmp_path / "lr"), "--start", "0", *bad, "--out", str(tmp_path / "c.npz")]) == 2
        assert "frames >= 2 and fps > 0" in capsys.readouterr().err
    assert (
        main(
            [
                "data",
                "index",
                str(tmp_path / "lr"),
                "--format",
                "lerobot",
                "--out",
                str(tmp_path / "i.parquet"),
                "--filters",
                "length,colour",
                "--quiet",
            ]
        )
        == 2
    )
    assert "colour" in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()
