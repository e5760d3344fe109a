"""The demo's targeted reach data: real simulator episodes written as LeRobot v3, readable, resumable."""

import numpy as np
import pytest

from duetwm import geometry
from duetwm.data.readers import read_episode
from duetwm.eval.demo import FULL, QUICK, collect_reach_data

pytestmark = pytest.mark.slow


def test_collect_reach_data_moves_towards_goal_and_resumes(tmp_path):
    root = tmp_path / "data"
    s = collect_reach_data(root, ["reach_apple"], episodes=1, steps=10, image_size=32, seed=0, progress=False)
    assert s["episodes"] == 1 and s["frames"] == 10
    ep = read_episode(root, format="lerobot", episode=0)
    assert ep.length == 10 and abs(ep.rate - 4.0) < 1e-9
    frames = ep.side_frames(np.arange(10))
    assert frames.shape == (10, 32, 32, 3) and frames.dtype == np.uint8
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.5  # the arm moved in the image
    # the script heads for the reach goal (8 cm above the apple) from the home pose
    from duetwm.sim.env import make_env

    env = make_env("reach_apple", image_size=32, render=False)
    env.reset(1_000_000)
    goal = env.goal_state
    env.close()
    d0 = geometry.position_error(ep.states[0, :3], goal[:3])
    d_min = min(geometry.position_error(s_[:3], goal[:3]) for s_ in ep.states)
    assert d_min < 0.5 * d0
    # resumable: a second call with the same seeds writes nothing new
    again = collect_reach_data(root, ["reach_apple"], episodes=1, steps=10, image_size=32, seed=0, progress=False)
    assert again["episodes"] == 1


def test_demo_sizes_are_consistent():
    assert QUICK.episodes < FULL.episodes and QUICK.duet_steps < FULL.duet_steps
    assert FULL.reach_tasks is None and all(t.startswith("reach_") for t in QUICK.reach_tasks)
