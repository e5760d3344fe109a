"""PandaKinematics: FK agrees with the simulator, Jacobian with finite differences, IK round trips."""

import numpy as np
import pytest

from duetwm import geometry as G
from duetwm.sim.kinematics import PandaKinematics


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def test_fk_matches_simulated_controlled_frame(kin, breakfast_env):
    env = breakfast_env
    env.reset(3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.2, 0.2, 3), [0.0]]))
        p, q = kin.fk(env.joint_positions())
        s = env.state()
        assert np.allclose(p, s[:3], atol=1e-6)
        assert float(G.orientation_error(q, G.euler_to_quat(s[3:6]))) < 1e-5
        assert (
            np.allclose(kin.fk_state(env.joint_positions())[:6], s[:6], atol=1e-5)
            or float(G.euler_orientation_error(kin.fk_state(env.joint_positions())[3:6], s[3:6])) < 1e-5
        )


def test_jacobian_matches_finite_differences(kin):
    q = kin.home_q + np.array([0.1, -0.2, 0.15, 0.3, -0.1, 0.2, 0.3])
    j = kin.jacobian(q)
    assert j.shape == (6, 7)
    p0, r0 = kin.fk_matrix(q)
    eps = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = eps
        p1, r1 = kin.fk_matrix(q + dq)
        assert np.allclose((p1 - p0) / eps, j[:3, i], atol=1e-4)
        w = G.matrix_to_axis_angle(r1 @ r0.T) / eps
        assert np.allclose(w, j[3:, i], atol=1e-4)


def test_ik_round_trip_within_limits(kin):
    rng = np.random.default_rng(1)
    solved = 0
    for _ in range(8):
        q_true = kin.home_q + rng.uniform(-0.4, 0.4, 7)
        q_true = np.clip(q_true, kin.joint_limits[:, 0] + 0.05, kin.joint_limits[:, 1] - 0.05)
        p, quat = kin.fk(q_true)
        q = kin.ik(p, quat, kin.home_q)
        if q is None:
            continue
        solved += 1
        p2, quat2 = kin.fk(q)
        assert np.linalg.norm(p2 - p) < 1e-3
        assert float(G.orientation_error(quat2, quat)) < 2e-3
        assert kin.within_limits(q)
    assert solved >= 6


def test_ik_unreachable_returns_none(kin):
    assert kin.ik(np.array([2.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]), max_iters=50) is None


def test_manipulability_drops_towards_singularity(kin):
    stretched = np.array([0.0, 0.0, 0.0, -0.07, 0.0, 0.0, 0.0])  # elbow almost straight
    assert kin.manipulability(kin.home_q) > 3 * kin.manipulability(stretched)
    assert kin.joint_limits.shape == (7, 2) and np.all(kin.joint_limits[:, 0] < kin.joint_limits[:, 1])


def test_bad_joint_vector_is_rejected(kin):
    with pytest.raises(ValueError, match="shape"):
        kin.fk(np.zeros(6))
