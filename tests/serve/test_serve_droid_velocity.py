"""openpi's DROID example loop against `duet serve --action-space joint_velocity`, on the simulated Franka.

The client below does what ``examples/droid/main.py`` in openpi does with ``RobotEnv(action_space=
"joint_velocity", gripper_action_space="position")``: it sends the DROID keys (both images letterboxed
to 224 with openpi-client's ``resize_with_pad``, joint and gripper positions, a prompt, no Cartesian
pose), asserts that ``actions`` is ``(10, 8)``, executes 8 of them at 15 Hz, binarises the gripper at 0.5
and clips every dimension to [-1, 1]. The robot is the Franka model: each control step the joint
velocity (normalised, x 0.2 rad per step as DROID's ``RobotEnv`` scales it) is integrated over 1/15 s.
"""

import numpy as np
from openpi_client import image_tools
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from serve_helpers import analytic_policy

from duetwm.serve.openpi_server import OpenPIServer
from duetwm.sim.kinematics import HOME_Q, PandaKinematics

DROID_CONTROL_FREQUENCY = 15  # Hz
OPEN_LOOP_HORIZON = 8  # actions executed per chunk
MAX_JOINT_DELTA = 0.2  # rad per control step at velocity 1 (DROID's relative_max_joint_delta)


class SimFrankaJointVelocity:
    """DROID's joint-velocity ``RobotEnv`` on the Franka model: perfect tracking, joint limits enforced."""

    def __init__(self, q0: np.ndarray):
        self.kin = PandaKinematics()
        self.q = np.array(q0, dtype=np.float64)
        self.gripper = 0.0
        self.camera = np.random.default_rng(0).integers(30, 255, (180, 320, 3), dtype=np.uint8)  # 16:9 frames

    def get_observation(self) -> dict:
        return {
            "left_image": self.camera,
            "wrist_image": self.camera[::-1],
            "joint_position": self.q.copy(),
            "gripper_position": np.array([self.gripper]),
        }

    def step(self, action: np.ndarray) -> None:
        joint_velocity = action[:7] * MAX_JOINT_DELTA * DROID_CONTROL_FREQUENCY  # rad/s
        lo, hi = self.kin.joint_limits.T
        self.q = np.clip(self.q + joint_velocity / DROID_CONTROL_FREQUENCY, lo, hi)
        self.gripper = float(action[7])


def droid_example_loop(client, env, goal_xyz: np.ndarray, max_timesteps: int) -> list[float]:
    """The openpi DROID example's rollout loop (one episode); returns the position error per step."""
    actions_from_chunk_completed, pred_action_chunk, errors = 0, None, []
    for _ in range(max_timesteps):
        curr_obs = env.get_observation()
        if actions_from_chunk_completed == 0 or actions_from_chunk_completed >= OPEN_LOOP_HORIZON:
            actions_from_chunk_completed = 0
            request_data = {
                "observation/exterior_image_1_left": image_tools.resize_with_pad(curr_obs["left_image"], 224, 224),
                "observation/wrist_image_left": image_tools.resize_with_pad(curr_obs["wrist_image"], 224, 224),
                "observation/joint_position": curr_obs["joint_position"],
                "observation/gripper_position": curr_obs["gripper_position"],
                "prompt": "move to the goal",
            }
            reply = client.infer(request_data)
            assert reply["status"] != "stopped", reply["reason"]
            pred_action_chunk = reply["actions"]
            assert pred_action_chunk.shape == (10, 8)
        action = pred_action_chunk[actions_from_chunk_completed]
        actions_from_chunk_completed += 1
        action = np.concatenate([action[:-1], np.ones(1) if action[-1].item() > 0.5 else np.zeros(1)])
        action = np.clip(action, -1, 1)
        env.step(action)
        errors.append(float(np.linalg.norm(env.kin.fk(env.q)[0] - goal_xyz)))
    return errors


def test_openpi_droid_example_reaches_goal_with_joint_velocities():
    kin = PandaKinematics()
    start = kin.fk_state(HOME_Q)
    goal = start + np.array([0.16, -0.12, 0.10, 0, 0, 0, 0])  # 0.22 m: several chunks
    policy = analytic_policy(goal, samples=64, plan={"horizon": 2}, action_space="joint_velocity", client_resize="pad")
    env = SimFrankaJointVelocity(HOME_Q)
    with OpenPIServer(policy, port=0) as srv:
        client = WebsocketClientPolicy("127.0.0.1", srv.port)
        meta = client.get_server_metadata()
        assert (meta["action_space"], meta["action_chunk"], meta["action_dim"]) == ("joint_velocity", 10, 8)
        assert meta["planned_control_steps"] == 8  # 2 planning steps: what the client executes; 2 fill
        errors = droid_example_loop(client, env, goal[:3], max_timesteps=8 * 8)
        client._ws.close()
    start_error = float(np.linalg.norm(start[:3] - goal[:3]))
    statuses = [r["decision"] for r in policy.log.records]
    assert errors[0] < start_error - 0.005  # the first velocity already moves towards the goal
    ends = errors[OPEN_LOOP_HORIZON - 1 :: OPEN_LOOP_HORIZON]  # where each executed chunk ends (planned states)
    assert max(ends[2:]) < 0.03, f"did not reach the goal: {np.round(ends, 3).tolist()}, {statuses}"
    assert statuses.count("accept") >= 0.7 * sum(d in ("accept", "hold") for d in statuses)


def test_joint_velocities_integrate_to_the_filtered_joint_targets_and_fill_the_chunk():
    """Velocity x 0.2 rad summed from the measured joints gives the IK joint targets; with a horizon of one
    planning step (4 control steps) the other 6 actions of the 10 hold still (zero velocity)."""
    from duetwm.serve.policy import Observation

    goal = PandaKinematics().fk_state(HOME_Q) + np.array([0.05, 0.04, -0.03, 0, 0, 0, 0])
    policy = analytic_policy(goal, samples=32, action_space="joint_velocity")
    assert (policy.chunk, policy.execute) == (10, 1)
    img = np.zeros((64, 64, 3), np.uint8)
    step = policy.new_session().infer(Observation({"side": img, "wrist": img}, HOME_Q.copy(), 0.0))
    assert step.status == "ok" and step.actions.shape == (10, 8)
    assert np.abs(step.actions[:4, :7]).max() > 0.01 and np.all(step.actions[4:, :7] == 0)
    q = HOME_Q + np.cumsum(step.actions[:, :7] * MAX_JOINT_DELTA, axis=0)
    kin = PandaKinematics()
    reached = np.array([kin.fk(qi)[0] for qi in q])
    np.testing.assert_allclose(reached, step.targets[:, :3], atol=0.006)  # IK tolerance 5 mm
    assert set(step.timing) == {"encode_ms", "plan_ms", "safety_ms", "ik_ms"} and step.timing["ik_ms"] > 0


def test_hold_and_stop_replies_keep_the_chunk_shape_and_log_timing():
    """openpi's DROID client asserts (10, 8) on every reply: holds and stops are 10 zero velocities."""
    from duetwm.serve.policy import Observation

    policy = analytic_policy(
        PandaKinematics().fk_state(HOME_Q), samples=16, action_space="joint_velocity", safety={"table_height": 0.3}
    )
    session, img = policy.new_session(), np.zeros((64, 64, 3), np.uint8)
    steps = [session.infer(Observation({"side": img, "wrist": img}, HOME_Q.copy(), 1.0)) for _ in range(4)]
    assert [s.status for s in steps] == ["hold", "hold", "stopped", "stopped"]
    for s in steps:
        assert s.actions.shape == (10, 8) and np.all(s.actions[:, :7] == 0) and np.all(s.actions[:, 7] == 1.0)
    rejects = [r for r in policy.log.records if r["decision"] == "reject"]
    assert rejects and all(set(r["timing"]) == {"encode_ms", "plan_ms", "safety_ms", "ik_ms"} for r in rejects)
