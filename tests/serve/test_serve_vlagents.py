"""The VLAgents adapter, served by vlagents' own AgentService over rpyc on loopback, driven by RemoteAgent."""

import threading
import time

import numpy as np
import pytest
from serve_helpers import analytic_policy, home_state

from duetwm.sim.kinematics import HOME_Q

vlagents = pytest.importorskip("vlagents")
from vlagents.client import RemoteAgent  # noqa: E402
from vlagents.policies.interface import Obs, SingleObs  # noqa: E402

from duetwm.serve.vlagents_adapter import AGENT_NAME, DuetAgent, serve_vlagents  # noqa: E402


def _serve(agent):
    server = serve_vlagents(agent, host="127.0.0.1", port=0)
    thread = threading.Thread(target=server.start, daemon=True)
    thread.start()
    deadline = time.time() + 30
    while not server.active:  # start() binds at construction but listens in its thread
        assert time.time() < deadline, "rpyc server did not start listening"
        time.sleep(0.01)
    return server, thread


def _remote(port, **kw):
    remote = RemoteAgent("127.0.0.1", port, AGENT_NAME, **kw)
    deadline = time.time() + 60
    while not remote.is_initialized():
        assert time.time() < deadline, "agent did not initialise"
        time.sleep(0.05)
    return remote


@pytest.mark.parametrize("mode", ["xyzrpy", "joints"])
def test_remote_agent_act(mode):
    s0 = home_state()
    goal = s0 + np.array([0.05, 0.05, -0.05, 0, 0, 0, 0])
    agent = DuetAgent(policy=analytic_policy(goal, samples=48), action_mode=mode)
    server, thread = _serve(agent)
    try:
        remote = _remote(server.port)
        img = np.zeros((96, 96, 3), np.uint8)
        obs = Obs(
            obs={
                "right": SingleObs(
                    cameras={"rgb_side": img, "rgb_wrist": img},
                    xyzrpy=s0[:6].astype(np.float32),
                    joints=HOME_Q.astype(np.float32),
                    gripper=1.0,
                )
            },
            language_instruction="reach",
        )
        act = remote.act(obs)
        assert len(act.acts) == 4  # one 0.25 s planning step at 15 Hz
        last = act.acts[-1]["right"]
        assert last.info["status"] == "ok" and last.done is False
        assert all(0.0 <= a["right"].gripper <= 1.0 for a in act.acts)
        if mode == "xyzrpy":
            assert last.action.shape == (6,)
            pos = np.asarray(last.action[:3], dtype=np.float64)
        else:
            assert last.action.shape == (7,)
            from duetwm.sim.kinematics import PandaKinematics

            pos = PandaKinematics().fk(np.asarray(last.action, dtype=np.float64))[0]
        # The chunk moves the hand towards the goal.
        assert np.linalg.norm(pos - goal[:3]) < 0.6 * np.linalg.norm(s0[:3] - goal[:3])
        # A missing camera is a clear error on the client side, and the agent keeps serving.
        with pytest.raises(Exception, match="rgb_wrist"):
            remote.act(
                Obs(obs={"right": SingleObs(cameras={"rgb_side": img}, xyzrpy=s0[:6], joints=HOME_Q, gripper=1.0)})
            )
        assert len(remote.act(obs).acts) == 4
        remote.close()
    finally:
        server.close()
        thread.join(10)


def test_agent_reports_stop_as_done_and_converts_the_gripper():
    s0 = home_state()
    goal = s0 + np.array([0.0, 0.0, -0.3, 0, 0, 0, 0])  # through the table: every plan is unsafe
    policy = analytic_policy(goal, samples=32, safety={"table_height": 0.0, "max_joint_step": 1.0})
    agent = DuetAgent(policy=policy, action_mode="xyzrpy")
    agent.initialize()
    img = np.zeros((64, 64, 3), np.uint8)

    def obs(open_gripper):
        return Obs(
            obs={
                "arm": SingleObs(
                    cameras={"rgb_side": img, "rgb_wrist": img}, xyzrpy=s0[:6], joints=HOME_Q, gripper=open_gripper
                )
            }
        )

    acts = [agent.act(obs(1.0)) for _ in range(3)]
    assert [a.acts[-1]["arm"].info["status"] for a in acts] == ["hold", "hold", "stopped"]
    assert [a.acts[-1]["arm"].done for a in acts] == [False, False, True]
    for a in acts:  # hold: the current pose, gripper still open (VLAgents 1 = open)
        np.testing.assert_allclose(a.acts[0]["arm"].action, s0[:6], atol=1e-5)
        assert a.acts[0]["arm"].gripper == pytest.approx(1.0)
    # A closed gripper (VLAgents 0) reaches the planner as duetwm's 1 = closed.
    agent.reset()
    assert agent.act(obs(0.0)).acts[0]["arm"].gripper == pytest.approx(0.0)


@pytest.mark.slow
def test_goal_image_from_the_remote_agent_is_the_planning_goal(tmp_path):
    """`Obs.goal_image` ([2, H, W, 3]: side, wrist) is encoded like an openpi reset goal; the same image
    again changes nothing, a different one starts a new episode; a wrongly shaped one is a clear error."""
    import torch
    from serve_helpers import IMAGE, write_tiny_checkpoint

    from duetwm.serve.policy import Goal, build_policy

    policy = build_policy(str(write_tiny_checkpoint(tmp_path / "run")), None)  # no default goal
    agent = DuetAgent(policy=policy, action_mode="xyzrpy")
    server, thread = _serve(agent)
    rng = np.random.default_rng(3)
    goals = [rng.integers(0, 255, (2, IMAGE, IMAGE, 3), dtype=np.uint8) for _ in range(2)]
    s0 = home_state()

    def obs(goal_image=None):
        img = rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8)
        single = SingleObs(cameras={"rgb_side": img, "rgb_wrist": img}, xyzrpy=s0[:6], joints=HOME_Q, gripper=1.0)
        return Obs(obs={"right": single}, goal_image=goal_image)

    try:
        remote = _remote(server.port, image_size=None)  # as they are (its default stretches to 224 x 224)
        with pytest.raises(Exception, match="no goal"):
            remote.act(obs())
        infos = [remote.act(obs(goals[0])).acts[-1]["right"].info for _ in range(2)]
        assert [(i["episode"], i["step"]) for i in infos] == [(1, 0), (1, 1)]  # sent again: same episode
        assert all(i["status"] in ("ok", "hold") for i in infos)
        want = policy.encode_goal(Goal({"side": goals[0][0], "wrist": goals[0][1]}))
        for v in policy.views:
            torch.testing.assert_close(agent.session.goal[v], want[v])
        assert remote.act(obs(goals[1])).acts[-1]["right"].info["episode"] == 2  # a new goal: a new episode
        want = policy.encode_goal(Goal({"side": goals[1][0], "wrist": goals[1][1]}))
        torch.testing.assert_close(agent.session.goal["wrist"], want["wrist"])
        with pytest.raises(Exception, match=r"goal_image.*expected \[2, H, W, 3\]"):
            remote.act(obs(goals[1][0]))  # one image for a dual-view model
        remote.close()
    finally:
        server.close()
        thread.join(10)


@pytest.mark.slow
def test_agent_built_from_a_checkpoint_compiles_when_asked(tmp_path):
    """What ``vlagents start-server duetwm --kwargs '{"checkpoint": ..., "compile": ...}'`` builds: the policy
    compiles in ``initialize`` (the ``eager`` backend traces without inductor's compile time); a ready policy
    is the caller's to compile."""
    from serve_helpers import write_goal_dir, write_tiny_checkpoint

    from duetwm.errors import DuetError

    run, goal = str(write_tiny_checkpoint(tmp_path / "run")), str(write_goal_dir(tmp_path / "goal"))
    agent = DuetAgent(checkpoint=run, goal=goal, compile="eager")
    agent.initialize()
    assert "compiled (eager)" in agent.policy.metadata()["model"]
    plain = DuetAgent(checkpoint=run, goal=goal)
    plain.initialize()
    assert "compiled" not in plain.policy.metadata()["model"]
    with pytest.raises(DuetError, match="compile applies to a policy built from checkpoint"):
        DuetAgent(policy=plain.policy, compile="inductor")
