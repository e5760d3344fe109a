"""A scripted oracle that knows the goal pose: the upper bound for planners and a check that tasks are solvable.

``oracle_action(env)`` returns the next action for a :class:`duetwm.sim.env.DuetEnv`: a straight move
towards the current stage's goal, limited to ``max_pos`` metres and ``max_rot`` radians per step
(rotation limited as one axis-angle, so it stays a proper partial rotation). For the grasp stage of
lift tasks it first goes to a pre-grasp pose 10 cm above the grasp and descends from there.
"""

from __future__ import annotations

import numpy as np

from duetwm import geometry as G

PREGRASP_HEIGHT = 0.10


def move_towards(
    state: np.ndarray, goal: np.ndarray, max_pos: float = 0.05, max_rot: float = 0.25, gripper: float | None = None
) -> np.ndarray:
    """Action ``[7]`` moving ``state`` towards ``goal`` with bounded step; ``gripper``: explicit dgripper."""
    dp = goal[:3] - state[:3]
    n = np.linalg.norm(dp)
    if n > max_pos:
        dp = dp * (max_pos / n)
    rel = G.matrix_to_axis_angle(G.euler_to_matrix(goal[3:6]) @ G.euler_to_matrix(state[3:6]).T)
    ang = np.linalg.norm(rel)
    if ang > max_rot:
        rel = rel * (max_rot / ang)
    drot = G.matrix_to_euler(G.axis_angle_to_matrix(rel))
    dg = (goal[6] - state[6]) if gripper is None else gripper
    return np.concatenate([dp, drot, [dg]])


def oracle_action(env) -> np.ndarray:
    """The oracle's next action for ``env`` (uses its true goal pose and stage)."""
    s, goal = env.state(), env.goal_state
    stage = env.stage.name
    if env.task.family != "lift":
        return move_towards(s, goal, gripper=0.0 if goal[6] == 0 else None)
    if stage == "angled_reach":
        pre = goal.copy()
        pre[2] += PREGRASP_HEIGHT
        xy_err = np.linalg.norm(s[:2] - goal[:2])
        ori_err = float(G.euler_orientation_error(s[3:6], goal[3:6]))
        aligned = xy_err < 0.01 and ori_err < np.radians(4.0)
        target = goal if aligned or s[2] < pre[2] - 0.02 else pre
        return move_towards(s, target, max_pos=0.05 if not aligned else 0.03, gripper=-1.0)
    if stage == "grasp":
        return move_towards(s, goal, max_pos=0.01, gripper=1.0)
    return move_towards(s, goal, max_pos=0.04, gripper=0.0)  # lift to home: keep the grip command


class OraclePolicy:
    """Callable wrapper: ``OraclePolicy()(env, obs) -> action``, for evaluation loops."""

    name = "oracle"

    def __call__(self, env, obs=None) -> np.ndarray:
        return oracle_action(env)
