"""Scripted collection writes a LeRobot v3 dataset the readers understand, and resumes without redoing work."""

import json

import numpy as np
import pytest

from duetwm.errors import ConfigError
from duetwm.sim.collect import CollectConfig, collect, scene_for_seed


def test_scene_choice_is_deterministic_and_varied():
    a = [scene_for_seed("mixed", s) for s in range(12)]
    assert a == [scene_for_seed("mixed", s) for s in range(12)]
    assert {x["kind"] for x in a} == {"reach", "lift"}
    assert len({x["background"] for x in a}) >= 3


def test_config_validation():
    with pytest.raises(ConfigError, match="collect.scene"):
        CollectConfig(scene="kitchen")
    with pytest.raises(ConfigError, match="collect.episodes"):
        CollectConfig(episodes=0)


@pytest.mark.slow
def test_collect_writes_readable_dataset_and_resumes(tmp_path):
    from duetwm.data.readers import read_episode
    from duetwm.sim.env import RECORD_HZ

    out = tmp_path / "sim"
    cfg = CollectConfig(scene="lift", episodes=1, steps=8, image_size=48, seed=10)
    s1 = collect(cfg, str(out), progress=False)
    assert s1["written_now"] == 1 and s1["episodes_total"] == 1
    # "Killed" after one episode: a rerun asking for two keeps the first and adds only the second.
    s2 = collect(CollectConfig(scene="lift", episodes=2, steps=8, image_size=48, seed=10), str(out), progress=False)
    assert s2["skipped_done"] == 1 and s2["written_now"] == 1 and s2["episodes_total"] == 2
    assert json.loads((out / "collect_summary.json").read_text())["episodes_total"] == 2
    with pytest.raises(ConfigError, match="steps=8"):  # resuming with other settings would skip seeds wrongly
        collect(CollectConfig(scene="lift", episodes=2, steps=6, image_size=48, seed=10), str(out), progress=False)
    seeds = []
    for i in range(2):
        ep = read_episode(str(out), format="lerobot", episode=i)
        assert ep.rate == RECORD_HZ
        assert ep.length == 8 * 15 // 4 + 1  # 15 Hz frames over 8 steps of 0.25 s, plus the first frame
        assert ep.states.shape == (ep.length, 7)
        side = ep.side_frames(np.arange(ep.length))
        wrist = ep.wrist_frames(np.array([0, ep.length - 1]))
        assert side.shape == (ep.length, 48, 48, 3) and wrist.shape == (2, 48, 48, 3)
        assert np.abs(side[-1].astype(int) - side[0].astype(int)).mean() > 0.5  # the robot moved
        assert np.linalg.norm(ep.states[-1, :3] - ep.states[0, :3]) > 0.01
        seeds.append(ep.meta["extra"]["seed"])
    assert sorted(seeds) == [10, 11]


def test_cli_parses_collect_arguments():
    import argparse

    from duetwm.sim.cli import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        [
            "collect",
            "--scene",
            "lift",
            "--episodes",
            "3",
            "--out",
            "x",
            "--workers",
            "2",
            "--image-size",
            "96",
            "--steps",
            "40",
            "--seed",
            "7",
        ]
    )
    assert (args.scene, args.episodes, args.workers, args.image_size, args.steps, args.seed) == (
        "lift",
        3,
        2,
        96,
        40,
        7,
    )
    assert callable(args.func)
