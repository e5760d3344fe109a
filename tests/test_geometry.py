"""The action convention and rotation conversions, checked against SciPy and by round trips."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from duetwm import geometry as g


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_euler(rng, n):
    return np.stack(
        [rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.4, 1.4, n), rng.uniform(-math.pi, math.pi, n)], -1
    )


def test_euler_matrix_matches_scipy(rng):
    e = random_euler(rng, 64)
    np.testing.assert_allclose(g.euler_to_matrix(e), Rotation.from_euler("xyz", e).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_euler(g.euler_to_matrix(e)), e, atol=1e-9)


def test_quaternion_matches_scipy_xyzw(rng):
    e = random_euler(rng, 64)
    q = g.euler_to_quat(e)
    ref = Rotation.from_euler("xyz", e).as_quat()
    ref = np.where(ref[:, 3:4] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-9)
    np.testing.assert_allclose(g.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-9)


def test_axis_angle_round_trip(rng):
    v = rng.normal(size=(32, 3))
    v = v / np.linalg.norm(v, axis=-1, keepdims=True) * rng.uniform(0, 3.0, (32, 1))
    m = g.axis_angle_to_matrix(v)
    np.testing.assert_allclose(m, Rotation.from_rotvec(v).as_matrix(), atol=1e-9)
    np.testing.assert_allclose(g.matrix_to_axis_angle(m), v, atol=1e-7)
    np.testing.assert_allclose(g.axis_angle_to_matrix(np.zeros(3)), np.eye(3))


def test_actions_are_relative_rotations_across_yaw_wrap():
    # yaw goes 179 deg -> -179 deg: a +2 deg rotation about z, not -358 deg.
    s = np.array(
        [[0.4, 0.0, 0.3, math.pi, 0.0, math.radians(179), 0.0], [0.41, 0.0, 0.3, math.pi, 0.0, math.radians(-179), 1.0]]
    )
    a = g.actions_from_states(s)
    assert a.shape == (1, 7)
    np.testing.assert_allclose(a[0, :3], [0.01, 0.0, 0.0], atol=1e-12)
    # R_{t+1} R_t^T about the world z axis by +2 deg
    np.testing.assert_allclose(a[0, 3:6], [0.0, 0.0, math.radians(2)], atol=1e-9)
    assert a[0, 6] == 1.0


def test_apply_action_inverts_actions_from_states(rng):
    e = random_euler(rng, 20)
    states = np.concatenate([rng.normal(size=(20, 3)), e, rng.uniform(0, 1, (20, 1))], -1)
    acts = g.actions_from_states(states)
    rec = g.rollout_states(states[0], acts)
    np.testing.assert_allclose(rec[:, :3], states[1:, :3], atol=1e-9)
    np.testing.assert_allclose(g.euler_to_matrix(rec[:, 3:6]), g.euler_to_matrix(states[1:, 3:6]), atol=1e-9)


def test_torch_and_numpy_agree(rng):
    states = np.concatenate(
        [rng.normal(size=(2, 6, 3)), random_euler(rng, 12).reshape(2, 6, 3), rng.uniform(0, 1, (2, 6, 1))], -1
    )
    a_np = g.actions_from_states(states)
    a_t = g.actions_from_states(torch.from_numpy(states))
    np.testing.assert_allclose(a_t.numpy(), a_np, atol=1e-9)
    q = g.euler_to_quat(torch.from_numpy(states[..., 3:6]))
    np.testing.assert_allclose(q.numpy(), g.euler_to_quat(states[..., 3:6]), atol=1e-9)


def test_orientation_error():
    q0 = g.euler_to_quat(np.array([0.0, 0.0, 0.0]))
    q1 = g.euler_to_quat(np.array([0.0, 0.0, math.radians(30)]))
    assert math.isclose(float(g.orientation_error(q0, q1)), math.radians(30), rel_tol=1e-9)
    assert math.isclose(float(g.orientation_error(q1, -q1)), 0.0, abs_tol=1e-6)  # q and -q are one rotation


def test_gimbal_lock_round_trip():
    e = np.array([0.3, math.pi / 2, 0.2])
    m = g.euler_to_matrix(e)
    np.testing.assert_allclose(g.euler_to_matrix(g.matrix_to_euler(m)), m, atol=1e-9)
