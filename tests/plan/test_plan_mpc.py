"""The MPC loop's bookkeeping: budgets, stage changes, per-step logs, video, baselines."""

import json
from types import SimpleNamespace

import av
import numpy as np
import torch

from duetwm import geometry
from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.cem import shift_plan
from duetwm.plan.config import PlanConfig
from duetwm.plan.mpc import MPCPolicy, PlannerPolicy, RandomPolicy, run_episode


class TwoStageEnv:
    """Integrates actions; stage 'a' (goal A) for 3 steps, then stage 'b' (goal B)."""

    episode_steps = 6
    goals = {"a": np.array([0.5, 0.1, 0.3, np.pi, 0, 0, 0]), "b": np.array([0.4, -0.1, 0.2, np.pi, 0, 0, 0])}

    def reset(self, seed):
        self.s = np.array([0.45, 0.0, 0.25, np.pi, 0, 0, 0])
        self.n = 0
        return self._obs(self.s)

    @property
    def stage(self):
        return SimpleNamespace(name="a" if self.n < 3 else "b")

    def _obs(self, s):
        img = np.full((16, 16, 3), int(100 * s[0]) % 255, np.uint8)
        return {"side": img, "wrist": img, "state": s.copy()}

    def goal_observation(self):
        return self._obs(self.goals[self.stage.name])

    def step(self, a):
        self.s = geometry.apply_action(self.s, a)
        self.n += 1
        return self._obs(self.s), {"success": False, "stage": "a" if self.n <= 3 else "b"}

    def episode_summary(self):
        return {"success": False, "stages": [{"stage": "a", "success": True}, {"stage": "b", "success": False}]}


class Recorder(MPCPolicy):
    name = "rec"

    def __init__(self):
        self.goals = []

    def set_goal(self, goal_obs):
        super().set_goal(goal_obs)
        self.goals.append(goal_obs["state"].copy())

    def act(self, obs):
        return np.zeros((2, 7)), {"cost": 1.0}


def test_stage_change_reencodes_goal_and_budget_is_respected(tmp_path):
    pol = Recorder()
    rec = run_episode(TwoStageEnv(), pol, seed=0, log_path=tmp_path / "r.json")
    assert rec["steps"] == 6 and len(rec["log"]) == 6
    assert [g[0] for g in pol.goals] == [0.5, 0.4]  # goal A at reset, goal B after the stage changed
    assert rec["stages"] == {"a": True, "b": False}
    # the errors at the end are measured against the final stage's goal
    assert (
        abs(
            rec["final_position_error"] - geometry.position_error(np.array([0.45, 0, 0.25]), TwoStageEnv.goals["b"][:3])
        )
        < 1e-9
    )
    assert json.loads((tmp_path / "r.json").read_text())["log"][0]["cost"] == 1.0


def test_planner_policy_executes_m_actions_and_warm_starts(tmp_path):
    cfg = PlanConfig(samples=32, topk=4, horizon=3, execute=2, warm_start=True)
    pol = PlannerPolicy(AnalyticWorldModel(), cfg, seed=0)
    env = TwoStageEnv()
    pol.set_goal(env.reset(0) and env.goal_observation())
    seen, plan = [], pol.planner.plan

    def recording_plan(*args, init_mean=None, **kw):
        seen.append(init_mean)
        return plan(*args, init_mean=init_mean, **kw)

    pol.planner.plan = recording_plan
    acts, info = pol.act(env._obs(env.s))
    assert acts.shape == (2, 7) and {"cost", "view_costs", "plan_seconds"} <= set(info)
    assert pol.prev_plan.shape == (3, 7)
    np.testing.assert_array_equal(acts, pol.prev_plan[:2].numpy())  # the first m actions of the plan
    first = pol.prev_plan.clone()
    pol.act(env._obs(env.s))
    # warm start: the second plan starts from the first one shifted by the 2 executed actions
    assert seen[0] is None and torch.equal(seen[1], shift_plan(first, 2))
    assert torch.equal(seen[1][0], first[2]) and not seen[1][1:].any()
    video = tmp_path / "ep.mp4"
    rec = run_episode(env, PlannerPolicy(AnalyticWorldModel(), cfg, seed=0), seed=0, max_steps=4, video=video)
    assert rec["steps"] == 4
    with av.open(str(video)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 5 and frames[0].shape == (16, 64, 3)  # side | wrist | goal side | goal wrist


def test_random_policy_is_seeded_and_bounded():
    cfg = PlanConfig(init_std=(1.0,) * 7, max_action=(0.02,) * 7)
    a = [RandomPolicy(cfg, seed=3).act({})[0] for _ in range(2)]
    assert np.array_equal(a[0], a[1]) and np.abs(a[0]).max() <= 0.02
