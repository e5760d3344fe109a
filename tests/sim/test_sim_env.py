"""The environment: determinism, cameras, image orientation, goal images, control tracking, limits."""

import math

import numpy as np
import pytest

from duetwm import geometry as G
from duetwm.errors import ConfigError
from duetwm.sim import shifts
from duetwm.sim.env import ACTION_LIMITS, CAMERAS, make_env
from duetwm.sim.scene import SIDE_CAMERA


def _move(dx=0.0, dy=0.0, dz=0.0, dyaw=0.0, dg=0.0):
    return np.array([dx, dy, dz, 0.0, 0.0, dyaw, dg])


def test_observation_format(render_env):
    obs = render_env.reset(0)
    assert set(obs) == {"side", "wrist", "state"}
    for v in ("side", "wrist"):
        assert obs[v].dtype == np.uint8 and obs[v].shape == (64, 64, 3)
    assert obs["state"].dtype == np.float64 and obs["state"].shape == (7,)
    lo, hi = render_env.action_limits
    assert np.array_equal(hi, ACTION_LIMITS) and np.array_equal(lo, -ACTION_LIMITS)
    assert render_env.episode_steps == 100


def test_same_seed_same_scene_and_images(render_env):
    env = render_env
    a = env.reset(5)
    a1, _ = env.step(_move(dx=0.04, dyaw=0.2))
    b = env.reset(5)
    b1, _ = env.step(_move(dx=0.04, dyaw=0.2))
    for k in ("side", "wrist", "state"):
        assert np.array_equal(a[k], b[k]) and np.array_equal(a1[k], b1[k])
    pos5 = env.object_position("block")
    env.reset(6)
    assert np.linalg.norm(env.object_position("block") - pos5) > 1e-3  # another seed, another placement


def test_frames_change_when_the_robot_moves(render_env):
    env = render_env
    prev = env.reset(1)
    for a in (_move(dx=0.05), _move(dy=0.05), _move(dz=-0.05)):
        obs, _ = env.step(a)
        for v in ("side", "wrist"):
            diff = np.abs(obs[v].astype(int) - prev[v].astype(int)).mean()
            assert diff > 0.5, f"{v} frame did not change after a move (stale render?)"
        prev = obs


def test_wrist_camera_moves_with_the_hand(render_env):
    env = render_env
    env.reset(2)
    cam = env.model.camera(CAMERAS["wrist"]).id
    c0, s0 = env.data.cam_xpos[cam].copy(), env.state()
    env.step(_move(dx=0.05, dy=-0.04))
    c1, s1 = env.data.cam_xpos[cam].copy(), env.state()
    assert np.allclose(c1 - c0, s1[:3] - s0[:3], atol=3e-3)  # base frame is axis-aligned with the world
    side = env.model.camera(CAMERAS["side"]).id
    assert np.allclose(env.data.cam_xpos[side], SIDE_CAMERA.pos)  # the side camera is static


def _project(env, cam_name, p_world):
    cam = env.model.camera(cam_name).id
    c, r = env.data.cam_xpos[cam], env.data.cam_xmat[cam].reshape(3, 3)
    pc = r.T @ (p_world - c)
    s = env.image_size
    f = (s / 2) / math.tan(math.radians(env.model.cam_fovy[cam]) / 2)
    return (s / 2 - f * pc[1] / -pc[2], s / 2 + f * pc[0] / -pc[2])  # (row, col), row 0 at the top


def test_side_image_is_upright_and_shows_the_gripper(render_env):
    env = render_env
    env.reset(0)
    seg = env.render_segmentation("side")
    m = env.model
    grip = {g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name.startswith("gripper0_")}
    table = {m.geom("table_visual").id}
    rows, cols = np.nonzero(np.isin(seg, list(grip)))
    assert len(rows) > 5, "the side camera must see the gripper"
    r_eef, c_eef = _project(env, "side", env.data.site_xpos[env._site])
    d = np.min(np.hypot(rows - r_eef, cols - c_eef))
    assert d < 4, f"gripper pixels are {d:.1f} px from the projected end-effector (flipped image?)"
    trows, _ = np.nonzero(np.isin(seg, list(table)))
    assert trows.mean() > rows.mean()  # the table top lies below the raised gripper


def test_goal_observation_restores_the_state_exactly(render_env):
    env = render_env
    env.reset(3)
    obs, _ = env.step(_move(dx=0.03))
    qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
    goal = env.goal_observation()
    assert np.array_equal(env.data.qpos, qpos) and np.array_equal(env.data.qvel, qvel)
    after, _ = env.step(_move(dy=0.03))
    env.reset(3)
    env.step(_move(dx=0.03))
    twin, _ = env.step(_move(dy=0.03))
    assert np.array_equal(after["state"], twin["state"]) and np.array_equal(after["side"], twin["side"])
    pe, oe = (
        G.position_error(goal["state"][:3], env.goal_state[:3]),
        G.euler_orientation_error(goal["state"][3:6], env.goal_state[3:6]),
    )
    assert pe < 2e-3 and oe < 2e-2
    assert np.abs(goal["side"].astype(int) - obs["side"].astype(int)).mean() > 0.5
    assert np.abs(goal["wrist"].astype(int) - obs["wrist"].astype(int)).mean() > 0.5


def _box_walk_action(rng, s, rot_scale=0.5):
    """A random action within the limits that keeps the hand in a box around home, gripper down."""
    from duetwm.sim.tasks import HOME_STATE

    a = rng.uniform(-1, 1, 7) * ACTION_LIMITS * np.array([1, 1, 1, rot_scale / 2, rot_scale / 2, rot_scale, 0])
    off = s[:3] - HOME_STATE[:3]
    a[:3] = np.where(np.abs(off) > np.array([0.15, 0.2, 0.15]), -np.sign(off) * np.abs(a[:3]), a[:3])
    back = G.matrix_to_euler(G.euler_to_matrix(HOME_STATE[3:6]) @ G.euler_to_matrix(s[3:6]).T)
    if G.euler_orientation_error(s[3:6], HOME_STATE[3:6]) > 0.8:
        a[3:6] = np.clip(0.5 * back, -ACTION_LIMITS[3:6], ACTION_LIMITS[3:6])
    return a


def test_step_tracks_the_commanded_delta(breakfast_env):
    env = breakfast_env
    env.reset(0)
    rng = np.random.default_rng(0)
    pos_err, ori_err = [], []
    for _ in range(30):
        s = env.state()
        a = _box_walk_action(rng, s)
        tgt = G.apply_action(s, a)
        _, info = env.step(a)
        s1 = env.state()
        pos_err.append(float(G.position_error(s1[:3], tgt[:3])))
        ori_err.append(float(G.euler_orientation_error(s1[3:6], tgt[3:6])))
        assert info["tracking_pos_error"] == pytest.approx(pos_err[-1], abs=1e-9)
    # Random 6 cm / 8 deg steps in all directions (harder than planner output; see docs/benchmark.md).
    assert np.mean(pos_err) < 0.015 and np.max(pos_err) < 0.045
    assert math.degrees(np.mean(ori_err)) < 3.0 and math.degrees(np.max(ori_err)) < 9.0
    # From rest, a single step lands close to its target.
    env.reset(0)
    s = env.state()
    a = np.array([0.04, -0.03, -0.05, 0.0, 0.0, 0.15, 0.0])
    env.step(a)
    assert G.position_error(env.state()[:3], G.apply_action(s, a)[:3]) < 0.006


def test_chained_reaches_stay_clear_of_joint_limits(breakfast_env):
    """Pose-to-pose reaches for 100+ steps (the pitfall: the redundant joint drifting into a limit)."""
    from duetwm.sim.oracle import move_towards
    from duetwm.sim.tasks import HOME_STATE

    env = breakfast_env
    env.reset(1)
    rng = np.random.default_rng(2)
    lim = env.kin.joint_limits
    steps = 0
    for _ in range(8):
        goal = HOME_STATE.copy()
        goal[:3] += rng.uniform([-0.12, -0.25, -0.2], [0.25, 0.25, 0.1])
        goal[3:6] = G.matrix_to_euler(
            G.euler_to_matrix(np.array([0, 0, rng.uniform(-1.0, 1.0)])) @ G.euler_to_matrix(HOME_STATE[3:6])
        )
        for _ in range(15):
            env.step(move_towards(env.state(), goal))
            steps += 1
            q = env.joint_positions()
            assert np.all(q > lim[:, 0] + 0.02) and np.all(q < lim[:, 1] - 0.02)
        assert G.position_error(env.state()[:3], goal[:3]) < 0.02
        assert G.euler_orientation_error(env.state()[3:6], goal[3:6]) < math.radians(3)
    assert steps >= 100


def test_actions_are_clipped_and_validated(breakfast_env):
    env = breakfast_env
    env.reset(0)
    s = env.state()
    tgt = env.target_state(np.array([1.0, 0, 0, 0, 0, 2.0, 5.0]))
    assert tgt[0] - s[0] == pytest.approx(ACTION_LIMITS[0])
    assert G.euler_orientation_error(tgt[3:6], s[3:6]) == pytest.approx(ACTION_LIMITS[5], abs=1e-9)
    assert tgt[6] == 1.0
    with pytest.raises(ConfigError, match="action"):
        env.step(np.array([0.0, np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(ConfigError, match="action"):
        env.step(np.zeros(6))
    with pytest.raises(ConfigError, match="objects"):
        env.set_task("lift_cube_cw")


def test_shifted_scene_layout_background_camera():
    env = make_env("angled_diag_cw", layout="L1", background="flat", camera_seed=3, render=False)
    try:
        assert [o.name for o in env.objects] == ["bread"]
        pose = shifts.perturb_camera(SIDE_CAMERA, 3)
        cam = env.model.camera("side").id
        assert np.allclose(env.model.cam_pos[cam], pose.pos)
        assert np.allclose(np.abs(env.model.cam_quat[cam] @ pose.quat_wxyz), 1.0, atol=1e-6)
        env.reset(0)
        assert env.goal_state[2] > env.world_to_base(env.object_position("bread"))[2] + 0.1
    finally:
        env.close()
    with pytest.raises(ConfigError, match="image_size"):
        make_env("angled_diag_cw", image_size=3)


def test_targets_never_tilt_the_gripper_over(breakfast_env):
    from duetwm.sim.env import MAX_TILT, _tilt

    env = breakfast_env
    env.reset(0)
    for _ in range(12):  # keep pitching: the tilt saturates at the limit, yaw still applies
        env.step(np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.1, 0.0]))
    r = G.euler_to_matrix(env.state()[3:6])
    assert _tilt(r) < MAX_TILT + math.radians(5)
    s = env.state()
    tgt = env.target_state(np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.2, 0.0]))
    assert _tilt(G.euler_to_matrix(tgt[3:6])) <= max(_tilt(G.euler_to_matrix(s[3:6])), MAX_TILT) + 1e-6


def _replay(env, seed: int) -> list:
    """Everything an evaluation episode sees: the goal images, then each step's observation and errors."""
    seen = [env.reset(seed), env.goal_observation()]
    for a in ([0.03, 0.0, -0.02, 0.0, 0.0, 0.1, 0.0], [0.0, -0.03, 0.0, 0.05, 0.0, 0.0, 0.5]):
        obs, info = env.step(np.array(a))
        seen += [obs, {k: info[k] for k in ("pos_error", "ori_error", "success")}]
    return seen


def test_evaluation_shares_one_environment_across_tasks_of_a_scene_and_replays_a_fresh_one():
    from duetwm.eval import runner

    runner._ENVS.clear()
    try:
        shared = runner.get_env({"task": "reach_apple"}, 64)
        _replay(shared, 3)  # another task's episode first
        assert runner.get_env({"task": "reach_bottle"}, 64) is shared and shared.task.name == "reach_bottle"
        assert runner.get_env({"task": "angled_down_cw"}, 64) is not shared  # other objects: its own
        got = _replay(shared, 11)
    finally:
        for env in runner._ENVS.values():
            env.close()
        runner._ENVS.clear()
    fresh = make_env("reach_bottle", image_size=64)
    try:
        want = _replay(fresh, 11)
    finally:
        fresh.close()
    for g, w in zip(got, want, strict=True):
        assert g.keys() == w.keys()
        for k in g:
            assert np.array_equal(np.asarray(g[k]), np.asarray(w[k])), k
