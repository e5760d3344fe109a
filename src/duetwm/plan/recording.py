"""Wrappers that observe an MPC episode from outside the loop: a video of it and a progress bar.

Each wraps a :class:`duetwm.core.Environment`, passes every call through and records what it sees;
used as context managers, they finish their output when the episode ends (and discard a video when
it raises). :func:`duetwm.plan.mpc.run_episode` adds them on request.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from duetwm.core import VIEWS, Environment


class EnvWrapper:
    """An :class:`~duetwm.core.Environment` that hands every call to ``env``; subclasses watch some of them."""

    def __init__(self, env: Environment):
        self.env = env

    def __getattr__(self, name: str):  # reset, step, goal_observation, stage, ... of the wrapped environment
        return getattr(self.env, name)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        pass


def tile(obs: dict, goal_obs: dict) -> np.ndarray:
    """One video frame ``side | wrist | goal side | goal wrist`` (views that are present), even-sized for yuv420p."""
    tiles = [np.asarray(o[v]) for o in (obs, goal_obs) for v in VIEWS if v in o]
    h = min(t.shape[0] for t in tiles)
    frame = np.concatenate([t[:h] for t in tiles], axis=1)
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


class RecordVideo(EnvWrapper):
    """Writes each observation beside the current goal (:func:`tile`) to the MP4 ``path``: the first
    observation once the goal is known, then one frame per step."""

    def __init__(self, env: Environment, path: str | Path, fps: int = 10):
        from duetwm.data.video import VideoWriter

        super().__init__(env)
        self.writer = VideoWriter(path, fps)
        self.obs, self.goal, self.pending = None, None, False

    def reset(self, seed: int) -> dict:
        self.obs, self.pending = self.env.reset(seed), True
        return self.obs

    def goal_observation(self) -> dict:
        self.goal = self.env.goal_observation()
        if self.pending:
            self.writer.add(tile(self.obs, self.goal))
            self.pending = False
        return self.goal

    def step(self, action: np.ndarray) -> tuple[dict, dict]:
        self.obs, info = self.env.step(action)
        self.writer.add(tile(self.obs, self.goal))
        return self.obs, info

    def __exit__(self, exc_type, exc, tb) -> None:
        self.writer.__exit__(exc_type, exc, tb)


class ProgressBar(EnvWrapper):
    """A tqdm bar over the steps of one episode."""

    def __init__(self, env: Environment, total: int, desc: str = ""):
        from tqdm import tqdm

        super().__init__(env)
        self.bar = tqdm(total=total, desc=desc, leave=False)

    def step(self, action: np.ndarray) -> tuple[dict, dict]:
        out = self.env.step(action)
        self.bar.update(1)
        return out

    def __exit__(self, exc_type, exc, tb) -> None:
        self.bar.close()
