"""Shared simulator fixtures: environments are built once per test session (building one takes 1-3 s)."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def breakfast_env():
    """The ten-object reach scene, rendering off (fast physics-only checks)."""
    from duetwm.sim.env import make_env

    env = make_env("reach_bread", render=False)
    yield env
    env.close()


@pytest.fixture(scope="session")
def render_env():
    """A small rendered scene (64 px images) for image checks."""
    from duetwm.sim.env import make_env

    env = make_env("angled_down_cw", image_size=64, render=True)
    yield env
    env.close()
