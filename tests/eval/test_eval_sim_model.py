"""``cem-sim``: the simulator as a perfect predictor behind the planner's world-model interface."""

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def scene():
    from duetwm.encoders.build import build_encoder
    from duetwm.encoders.config import EncoderConfig
    from duetwm.eval.sim_model import SimulatorWorldModel
    from duetwm.sim.env import make_env

    env = make_env("reach_apple", image_size=128)
    model = SimulatorWorldModel(env, build_encoder(EncoderConfig(image_size=128)))
    yield env, model
    env.close()


def _latents(model, obs):
    from duetwm.plan.mpc import encode_observation

    return encode_observation(model, obs)


def test_observe_at_leaves_the_episode_unchanged(scene):
    env, _ = scene
    obs = env.reset(3)
    before = env.data.qpos.copy(), env.state()
    pose = obs["state"].copy()
    pose[:3] += [0.05, -0.04, -0.03]
    seen = env.observe_at(pose)
    assert np.abs(seen["state"][:3] - pose[:3]).max() < 5e-3  # IK put the hand there
    assert np.abs(seen["side"].astype(int) - obs["side"].astype(int)).mean() > 0.1  # and the image shows it
    np.testing.assert_array_equal(env.data.qpos, before[0])
    np.testing.assert_allclose(env.state(), before[1], atol=1e-12)


def test_rollout_is_exact_for_the_pose_it_reaches(scene):
    env, model = scene
    obs = env.reset(4)
    z = _latents(model, obs)
    a = torch.tensor([[[0.04, 0.03, -0.02, 0.0, 0.0, 0.1, 0.0]]], dtype=torch.float64)
    s0 = torch.as_tensor(obs["state"])[None]  # float64: the same pose to the last bit (edges alias)
    pred = model.rollout({v: z[v][None] for v in model.views}, s0, a)
    from duetwm import geometry

    truth = _latents(model, env.observe_at(geometry.rollout_states(s0, a)[0, -1].numpy()))
    for v in model.views:
        torch.testing.assert_close(pred[v][0, -1], truth[v], rtol=1e-5, atol=1e-5)
    zero = model.rollout(
        {v: z[v][None] for v in model.views}, torch.as_tensor(obs["state"])[None].float(), torch.zeros(1, 1, 7)
    )
    for v in model.views:  # zero actions: the current latents, without rendering
        torch.testing.assert_close(zero[v][0, -1], z[v])


def test_cem_with_the_simulator_moves_towards_the_goal(scene):
    """The planner's known optimum: from home, CEM's plan lowers the position error to the reach goal."""
    from dataclasses import replace

    from duetwm.plan.cem import CEMPlanner
    from duetwm.plan.config import PlanConfig

    env, model = scene
    obs = env.reset(5)
    goal = env.goal_observation()
    cfg = replace(
        PlanConfig(), samples=16, topk=4, iterations=2, temperature=0.1, init_std=(0.04, 0.04, 0.04, 0.0, 0.0, 0.0, 0.0)
    )
    res = CEMPlanner(cfg).plan(
        model,
        _latents(model, obs),
        torch.as_tensor(obs["state"]).float(),
        _latents(model, goal),
        torch.Generator().manual_seed(0),
    )
    from duetwm import geometry

    end = geometry.apply_action(obs["state"], res.actions[0].double().numpy())
    d0 = np.linalg.norm(obs["state"][:3] - goal["state"][:3])
    d1 = np.linalg.norm(end[:3] - goal["state"][:3])
    assert res.cost < 1.0 and d1 < d0 - 0.02, (res.cost, d0, d1)
