"""The scripted oracle solves every task (so tasks are solvable and the success logic fires); rendering off."""

import pytest

from duetwm.sim.env import make_env
from duetwm.sim.oracle import OraclePolicy, oracle_action
from duetwm.sim.tasks import TASKS, get_suite


def _run_until_success(env, seed=0):
    env.reset(seed)
    for _ in range(env.episode_steps):
        _, info = env.step(oracle_action(env))
        if info["episode_success"] or info["done"]:
            break
    return info


def test_oracle_solves_every_reach_task(breakfast_env):
    env = breakfast_env
    for case in get_suite("reach"):
        env.set_task(case.task)
        info = _run_until_success(env, seed=1)
        assert info["episode_success"], f"{case.task}: oracle failed, final error {info['pos_error']:.3f} m"
        assert info["step"] <= 40


@pytest.mark.parametrize("task", [c.task for c in get_suite("angled_reach")])
def test_oracle_solves_every_angled_reach_task(task):
    env = make_env(task, render=False)
    try:
        info = _run_until_success(env, seed=2)
        assert info["episode_success"], f"{task}: pos {info['pos_error']:.3f} m, ori {info['ori_error']:.3f} rad"
    finally:
        env.close()


@pytest.mark.parametrize("task", [n for n, t in TASKS.items() if t.family == "lift"])
def test_oracle_grasps_and_lifts(task):
    env = make_env(task, render=False)
    try:
        env.reset(3)
        policy = OraclePolicy()
        seen = []
        for _ in range(env.episode_steps):
            _, info = env.step(policy(env))
            seen.append((info["stage"], info["success"]))
            if info["stage"] == "lift_to_home" and info["success"]:
                break
        assert info["stage_success"] == [True, True, True], info
        stages = [s for s, _ in seen]
        assert stages.count("angled_reach") == 60 and stages.count("grasp") == 10  # fixed stage budgets
        assert env.is_holding()
    finally:
        env.close()


def test_lift_fails_without_closing_the_gripper():
    """The grasp / lift stages are not trivially satisfied: reaching alone does not lift the object."""
    env = make_env("lift_cube_cw", render=False)
    try:
        env.reset(0)
        for _ in range(80):  # 60 reach + 10 grasp + 10 lift steps
            a = oracle_action(env)
            a[6] = -1.0  # never close
            _, info = env.step(a)
        assert info["stage"] == "lift_to_home"
        assert info["stage_success"] == [True, False, False] and not env.is_holding()
    finally:
        env.close()
