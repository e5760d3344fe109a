"""The safety filter: each unsafe case is rejected with its reason; 3 unsafe planning steps stop the episode."""

import json

import numpy as np
import pytest
from serve_helpers import analytic_policy, home_state

from duetwm import geometry as G
from duetwm.errors import ConfigError
from duetwm.serve.config import SafetyConfig
from duetwm.serve.policy import Goal, Observation, interpolate_plan
from duetwm.serve.safety import SafetyFilter
from duetwm.sim.kinematics import HOME_Q, PandaKinematics

# Everything wide open except the check under test.
OPEN = dict(
    workspace_min=(-2, -2, -2),
    workspace_max=(2, 2, 2),
    table_height=-2.0,
    max_translation_per_step=5.0,
    max_rotation_per_step=5.0,
    max_joint_step=3.0,
    min_manipulability=0.0,
)


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def _filter(kin, **kw):
    return SafetyFilter(SafetyConfig(**{**OPEN, **kw}), kin)


def _moved(pose, dxyz=(0, 0, 0), drot=(0, 0, 0)):
    a = np.concatenate([dxyz, drot, [0.0]])
    return G.apply_action(np.asarray(pose, float), a)


def test_a_small_move_is_accepted_with_matching_joint_targets(kin):
    f = SafetyFilter(
        SafetyConfig(workspace_min=(0.2, -0.5, -0.15), workspace_max=(0.8, 0.5, 0.6), table_height=-0.15), kin
    )
    s0 = kin.fk_state(HOME_Q)
    targets = interpolate_plan(s0, np.array([[0.03, -0.02, 0.02, 0.0, 0.0, 0.1, 0.0]]), 4)
    v = f.check(s0, targets, HOME_Q, substeps=4, need_joints=True)
    assert v.safe and v.reason == "ok" and v.joints.shape == (4, 7)
    for q, t in zip(v.joints, targets):
        p, quat = kin.fk(q)
        assert np.linalg.norm(p - t[:3]) < 1e-3
        assert G.orientation_error(quat, G.euler_to_quat(t[3:6])) < 5e-3


def test_workspace_box(kin):
    s0 = kin.fk_state(HOME_Q)
    v = _filter(kin, workspace_max=(0.48, 2, 2)).check(s0, _moved(s0, (0.05, 0, 0))[None], HOME_Q)
    assert not v.safe and v.reason == "workspace" and "on x" in v.detail


def test_below_table(kin):
    s0 = kin.fk_state(HOME_Q)
    v = _filter(kin, table_height=0.0, table_margin=0.02).check(s0, _moved(s0, (0, 0, -0.04))[None], HOME_Q)
    assert not v.safe and v.reason == "below_table"
    # The same move is fine with a lower table.
    assert _filter(kin, table_height=-0.1).check(s0, _moved(s0, (0, 0, -0.04))[None], HOME_Q).safe


def test_no_ik_solution(kin):
    s0 = kin.fk_state(HOME_Q)
    v = _filter(kin).check(s0, np.array([[1.5, 0.0, 0.3, np.pi, 0.0, np.pi / 2]]), HOME_Q)
    assert not v.safe and v.reason == "no_ik"


@pytest.mark.parametrize("joint,value,start", [(3, -0.08, -0.2), (5, 3.74, 3.6), (1, 1.75, 1.6)])
def test_joint_limits(kin, joint, value, start):
    q, q0 = HOME_Q.copy(), HOME_Q.copy()
    q[joint], q0[joint] = value, start
    v = _filter(kin, joint_limit_margin=0.03).check(kin.fk_state(q0), kin.fk_state(q)[None], q0)
    assert not v.safe and v.reason == "joint_limits" and f"joint {joint + 1}" in v.detail


def test_singularity(kin):
    q, q0 = HOME_Q.copy(), HOME_Q.copy()
    q[3], q0[3] = -0.5, -0.55  # elbow almost straight
    v = _filter(kin, min_manipulability=0.005).check(kin.fk_state(q0), kin.fk_state(q)[None], q0)
    assert not v.safe and v.reason == "singularity"
    assert _filter(kin, min_manipulability=0.0).check(kin.fk_state(q0), kin.fk_state(q)[None], q0).safe


def test_self_collision(kin):
    q = np.array([0.37, 0.57, -0.3, -2.97, -0.03, 2.23, 0.64])  # hand folded into the robot base, within limits
    target = kin.fk_state(q)[None]
    v = _filter(kin).check(target[0], target, q)
    assert not v.safe and v.reason == "self_collision" and "robot0_link0" in v.detail
    assert _filter(kin, check_self_collision=False).check(target[0], target, q).safe
    # Every IK'd pose of a workspace grid is collision-free: the check does not fire on normal poses.
    f = _filter(kin)
    s0 = kin.fk_state(HOME_Q)
    for x in (0.35, 0.5, 0.65):
        for y in (-0.25, 0.0, 0.25):
            t = s0.copy()
            t[:3] = (x, y, 0.1)
            assert f.check(s0, t[None], HOME_Q).reason == "ok"


def test_per_step_limits(kin):
    s0 = kin.fk_state(HOME_Q)
    far = interpolate_plan(s0, np.array([[0.1, 0.1, 0.0, 0, 0, 0, 0]]), 4)  # 14 cm in one planning step
    v = _filter(kin, max_translation_per_step=0.1).check(s0, far, HOME_Q, substeps=4)
    assert not v.safe and v.reason == "step_limit" and "control step 3" in v.detail
    turn = _moved(s0, drot=(0, 0, 0.8))[None]
    v = _filter(kin, max_rotation_per_step=0.6).check(s0, turn, HOME_Q)
    assert not v.safe and v.reason == "step_limit" and "turns" in v.detail
    # Joint-space speed: the same turn in one control step moves the last joint ~0.8 rad.
    v = _filter(kin, max_joint_step=0.15).check(s0, turn, HOME_Q)
    assert not v.safe and v.reason == "joint_step"


def test_non_finite_and_disabled_filter(kin):
    s0 = kin.fk_state(HOME_Q)
    bad = _moved(s0)[None].copy()
    bad[0, 1] = np.nan
    assert _filter(kin).check(s0, bad, HOME_Q).reason == "non_finite"
    off = SafetyFilter(SafetyConfig(enabled=False, workspace_max=(0.3, 2, 2)), kin)
    v = off.check(s0, _moved(s0, (0.05, 0, 0))[None], HOME_Q, need_joints=True)
    assert v.safe and v.joints.shape == (1, 7)  # workspace ignored, IK still done for joint output
    assert off.check(s0, np.array([[1.5, 0, 0.3, 3.1, 0, 0]]), HOME_Q, need_joints=True).reason == "no_ik"


def test_stops_after_three_consecutive_unsafe_steps(kin):
    f = _filter(kin)
    assert f.record(False) is False and f.record(False) is False
    assert f.record(True) is False  # a safe step breaks the streak
    assert [f.record(False) for _ in range(3)] == [False, False, True]
    f.reset()
    assert f.consecutive_unsafe == 0


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="safety.workspace_max"):
        SafetyConfig(workspace_min=(0, 0, 0), workspace_max=(1, -1, 1))
    with pytest.raises(ConfigError, match="safety.max_consecutive_unsafe"):
        SafetyConfig(max_consecutive_unsafe=0)


def test_interpolation_ends_on_the_planned_states():
    s0 = np.array([0.4, 0.0, 0.2, np.pi, 0.1, 0.3, 0.0])
    acts = np.array([[0.04, 0.0, -0.02, 0.0, 0.0, 0.4, 1.0], [0.0, 0.04, 0.0, 0.2, 0.0, 0.0, 0.0]])
    t = interpolate_plan(s0, acts, 4)
    assert t.shape == (8, 7)
    states = G.rollout_states(s0, acts)
    np.testing.assert_allclose(t[3], states[0], atol=1e-9)
    np.testing.assert_allclose(t[7], states[1], atol=1e-9)
    # Half way through the first step: half the translation, half the yaw, half the gripper.
    np.testing.assert_allclose(t[1, :3], s0[:3] + acts[0, :3] / 2, atol=1e-12)
    half = G.euler_orientation_error(t[1, 3:6], s0[3:6])
    assert abs(half - 0.2) < 1e-6 and abs(t[1, 6] - 0.5) < 1e-12


def test_session_holds_then_stops_and_logs_every_decision(tmp_path):
    s0 = home_state()
    goal = s0 + np.array([0.0, 0.0, -0.3, 0, 0, 0, 0])  # straight down through the table
    log = tmp_path / "decisions.jsonl"
    policy = analytic_policy(
        goal, samples=32, safety={"table_height": 0.0, "table_margin": 0.02, "max_joint_step": 1.0}, log_path=log
    )
    session = policy.new_session("test")
    obs = Observation({}, HOME_Q.copy(), 0.0, None)
    statuses = [session.infer(obs) for _ in range(4)]
    assert [s.status for s in statuses] == ["hold", "hold", "stopped", "stopped"]
    for s in statuses:  # hold = stay where you are
        np.testing.assert_allclose(s.actions[:, :7], np.tile(HOME_Q, (4, 1)))
    assert "3 consecutive unsafe" in statuses[2].reason and "below_table" in statuses[2].reason
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    decisions = [r["decision"] for r in recs]
    assert decisions.count("reject") == 6  # 3 planning steps x (1 plan + 1 replan)
    assert decisions.count("hold") == 2 and decisions.count("stop") == 2
    assert all(r["reason"] == "below_table" for r in recs if r["decision"] == "reject")
    # A reset starts a new episode; with a reachable goal it plans again.
    session.reset()
    session.goal = policy.encode_goal(Goal({}, s0 + np.array([0.05, 0, 0.05, 0, 0, 0, 0])))
    assert session.infer(obs).status == "ok"
