"""Shared stand-ins for the evaluation tests: a point environment with the simulator's interface."""

from types import SimpleNamespace

import numpy as np
import pytest

from duetwm import geometry
from duetwm.eval import runner


class PointEnv:
    """A tiny stand-in environment with the simulator's interface: the state integrates the actions."""

    episode_steps = 6
    stage = SimpleNamespace(name="point")
    action_limits = np.array([0.05] * 3 + [0.5] * 3 + [1.0])
    resets: list = []

    def __init__(self, task):
        self.task = task

    def reset(self, seed):
        PointEnv.resets.append((self.task, seed))
        rng = np.random.default_rng(seed)
        self.state = np.array([0.5, 0.0, 0.3, np.pi, 0.0, 0.0, 0.0]) + np.r_[rng.uniform(-0.1, 0.1, 3), 0, 0, 0, 0]
        self.goal = np.array([0.5, 0.0, 0.3, np.pi, 0.0, 0.0, 0.0])
        self.succeeded = False
        return self._obs(self.state)

    def _obs(self, s):
        img = np.zeros((8, 8, 3), np.uint8)
        return {"side": img, "wrist": img, "state": s.copy()}

    def goal_observation(self):
        return self._obs(self.goal)

    def step(self, action):
        self.state = geometry.apply_action(self.state, np.clip(action, -self.action_limits, self.action_limits))
        err = geometry.position_error(self.state[:3], self.goal[:3])
        self.succeeded |= bool(err <= 0.05)
        return self._obs(self.state), {"success": bool(err <= 0.05)}

    def episode_summary(self):
        return {"success": self.succeeded, "stages": [{"stage": "point", "success": self.succeeded}]}


@pytest.fixture
def point_env(monkeypatch):
    runner._ENVS.clear()
    PointEnv.resets = []
    monkeypatch.setattr(runner, "get_env", lambda case, image_size, render=True: PointEnv(case["task"]))
    monkeypatch.setattr(
        runner,
        "oracle_fn",
        lambda env: (lambda obs, goal: np.r_[np.clip(goal["state"][:3] - obs["state"][:3], -0.05, 0.05), np.zeros(4)]),
    )
    return PointEnv
