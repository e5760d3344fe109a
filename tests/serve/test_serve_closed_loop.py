"""Closed loop through the server: the simulated Franka reaches a goal with the analytic world model.

The client side is a DROID-style loop: it sends the robot's joint positions, gripper and Cartesian pose
to the openpi server and executes the returned joint targets. The benchmark simulator is driven by
end-effector pose targets (robosuite OSC), so the client executes a joint target by commanding the pose
the Franka model reaches at those joints (forward kinematics) - the server never sees the simulator.
"""

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from duetwm import geometry as G
from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.config import PlanConfig
from duetwm.serve.config import SafetyConfig, ServeConfig
from duetwm.serve.openpi_server import OpenPIServer
from duetwm.serve.policy import Goal, Policy
from duetwm.sim import tasks as T
from duetwm.sim.env import make_env
from duetwm.sim.kinematics import PandaKinematics

# The simulator's per-step limits (6 cm, 0.3 rad per axis): every plan then passes the default
# per-step safety limits (12 cm, 0.6 rad per planning step).
PLAN_LIMITS = (0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0)


@pytest.mark.slow
def test_sim_franka_reaches_goal_through_the_server():
    env = make_env("reach_milk", render=False)
    try:
        obs = env.reset(seed=0)
        goal_state = env.goal_state.copy()
        start_error = np.linalg.norm(obs["state"][:3] - goal_state[:3])
        assert start_error > 0.08  # a real reach, not already there
        safety = SafetyConfig(
            workspace_min=tuple(T.WORKSPACE_LOW),
            workspace_max=tuple(T.WORKSPACE_HIGH),
            table_height=float(T.TABLE_Z_BASE),
            table_margin=0.02,
        )
        policy = Policy(
            AnalyticWorldModel(),
            PlanConfig(samples=96, topk=12, iterations=2, temperature=0.1, max_action=PLAN_LIMITS),
            ServeConfig(safety=safety),
            goal=Goal({}, goal_state),
        )
        kin = PandaKinematics()
        img = np.zeros((64, 64, 3), np.uint8)
        statuses, errors = [], []
        with OpenPIServer(policy, port=0) as srv:
            client = WebsocketClientPolicy("127.0.0.1", srv.port)
            assert client.get_server_metadata()["action_space"] == "joint_position"
            for _ in range(25):
                s = env.state()
                out = client.infer(
                    {
                        "observation/exterior_image_1_left": img,
                        "observation/wrist_image_left": img,
                        "observation/joint_position": env.joint_positions(),
                        "observation/gripper_position": np.array([s[6]]),
                        "observation/cartesian_position": s[:6],
                    }
                )
                statuses.append(out["status"])
                assert out["status"] != "stopped", out["reason"]
                q_target = out["actions"][-1, :7]  # end of the 0.25 s planning step (4 control steps)
                target = kin.fk_state(q_target, float(out["actions"][-1, 7]))
                action = G.actions_from_states(np.stack([s, target]))[0]
                obs, info = env.step(action)
                errors.append(info["pos_error"])
                if info["success"]:
                    break
            client._ws.close()
        print(f"closed loop: {len(errors)} steps, position errors {np.round(errors, 3).tolist()}, {statuses}")
        assert info["success"], f"no success; position errors {np.round(errors, 3).tolist()}, statuses {statuses}"
        assert errors[-1] < start_error / 3
        assert statuses.count("ok") >= len(statuses) // 2
    finally:
        env.close()
