"""The study's goal-free collection: scenes built once, a fixed written order, reused scenes replay exactly."""

import json

import numpy as np

from duetwm.data.lerobot import EXTRA_COLUMN, LeRobotDataset
from duetwm.eval import goal_free as GF
from duetwm.eval.goal_free import COLLECT_SEED_OFFSET as O


class _FakeEnv:
    """The simulator's interface at no cost: the state follows the actions, the images show the state."""

    def __init__(self, image_size):
        self.size = image_size

    def _obs(self):
        img = np.full((self.size, self.size, 3), int(self.state[0] * 255) % 256, np.uint8)
        return {"side": img, "wrist": img, "state": self.state.copy()}

    def reset(self, seed):
        self.state = np.array([0.5, 0.0, 0.3, np.pi, 0.0, 0.0, 0.0]) + np.random.default_rng(seed).normal(0, 0.01, 7)
        return self._obs()

    def step(self, a):
        self.state[:6] += a[:6]
        return self._obs(), {}

    def target_state(self, a):
        return self.state + a

    def close(self):
        pass


def _written_seeds(root) -> list[int]:
    return [json.loads(r[EXTRA_COLUMN])["seed"] for r in LeRobotDataset(root).episodes]


def test_collection_order_groups_each_scene_in_one_block_whatever_the_order_asked():
    seeds = [O + i for i in range(60)]
    order = GF.collection_order(seeds)
    assert sorted(order) == seeds
    assert GF.collection_order(seeds[::-1]) == order
    keys = [GF.scene_key(s) for s in order]
    blocks = [k for i, k in enumerate(keys) if i == 0 or keys[i - 1] != k]
    assert len(blocks) == len(set(keys)) < len(seeds)  # one block per scene, and scenes do repeat
    for k in set(keys):
        same = [s for s in order if GF.scene_key(s) == k]
        assert same == sorted(same)


def test_a_collection_builds_each_scene_once_writes_in_collection_order_and_resumes(tmp_path, monkeypatch):
    import duetwm.sim.env as sim_env

    built = []

    def make_env(task, image_size, background, layout):
        built.append((task, layout, background))
        return _FakeEnv(image_size)

    monkeypatch.setattr(sim_env, "make_env", make_env)
    seeds = [O + i for i in range(12)]
    GF.collect_goal_free(tmp_path / "all", 12, 3, 16, progress=False)
    order = GF.collection_order(seeds)
    assert _written_seeds(tmp_path / "all") == order
    assert built == list(dict.fromkeys(GF.scene_key(s) for s in order))  # each scene once, in order
    assert len(built) < 12  # one per episode before scenes were grouped
    # a collection stopped after 5 episodes resumes with the other 7, each seed written once
    GF.collect_goal_free(tmp_path / "part", 5, 3, 16, progress=False)
    GF.collect_goal_free(tmp_path / "part", 12, 3, 16, progress=False)
    written = _written_seeds(tmp_path / "part")
    assert written[:5] == GF.collection_order(seeds[:5]) and sorted(written) == seeds


def test_an_episode_on_a_reused_scene_equals_the_episode_on_a_fresh_one():
    a, b = O + 3, O + 4  # two seeds of one scene (the order test above shows scenes repeat)
    assert GF.scene_key(a) == GF.scene_key(b)
    shared, own = {}, {}
    try:
        GF.goal_free_episode(a, 4, 32, env_cache=shared)
        reused = GF.goal_free_episode(b, 4, 32, env_cache=shared)
        fresh = GF.goal_free_episode(b, 4, 32, env_cache=own)
        assert len(shared) == 1
    finally:
        for env in [*shared.values(), *own.values()]:
            env.close()
    for k in ("side", "wrist", "states"):
        np.testing.assert_array_equal(reused[k], fresh[k])
    assert reused["extra"] == fresh["extra"]
