"""Closed loop on the real simulated arm: planner + MPC controller reach the goal with the analytic model.

The analytic model's latents are a function of the end-effector pose, so this checks the planner, the
cost and the controller independently of learning; rendering is off (the model reads the state).
"""

import json

import numpy as np
import pytest

from duetwm.config import plan_preset
from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.mpc import PlannerPolicy, ZeroPolicy, run_episode

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reach_env():
    from duetwm.sim.env import make_env

    env = make_env("reach_bread", image_size=32, render=False)
    yield env
    env.close()


def test_analytic_model_reaches_goal_in_sim(reach_env, tmp_path):
    limits = tuple(float(x) for x in reach_env.action_limits[1])
    cfg = plan_preset("cpu", samples=64, iterations=2, max_action=limits, warm_start=True)
    rec = run_episode(
        reach_env,
        PlannerPolicy(AnalyticWorldModel(), cfg, seed=0),
        seed=0,
        max_steps=25,
        stop_on_success=True,
        log_path=tmp_path / "run.json",
    )
    first = rec["log"][0]["position_error"]
    assert rec["success"], [round(e["position_error"], 3) for e in rec["log"]]
    assert rec["final_position_error"] <= 0.05 < first
    assert rec["steps"] < 25
    saved = json.loads((tmp_path / "run.json").read_text())
    assert saved["success"] and {"cost", "action", "position_error", "orientation_error"} <= set(saved["log"][0])
    assert saved["log"][-1]["cost"] < 0.5  # normalised cost: well below "not moving"


def test_zero_policy_does_not_reach(reach_env):
    rec = run_episode(reach_env, ZeroPolicy(), seed=0, max_steps=3)
    assert not rec["success"] and rec["final_position_error"] > 0.1 and rec["steps"] == 3
    assert np.allclose(rec["log"][0]["action"], 0.0)
