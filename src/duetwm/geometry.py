"""Poses, rotations and the 7-D end-effector action convention, shared by data, models, sim and plan.

Conventions (the DROID ones, used everywhere in duetwm):

- A state is ``s = [x, y, z, roll, pitch, yaw, gripper]``: position in metres in the robot base
  frame, orientation as Euler angles "xyz" in radians, gripper in [0, 1] with 0 = open.
- Euler "xyz" means extrinsic rotations about the fixed x, then y, then z axes (SciPy's lower-case
  "xyz"), so ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
- An action is ``a_t = s_{t+1} - s_t`` with the rotation part replaced by the relative rotation
  ``R_{t+1} R_t^T`` written as Euler "xyz" (wrap-safe: a yaw going from +179 deg to -179 deg is a
  +2 deg action, not -358 deg). :func:`apply_action` is its exact inverse.
- Quaternions are ``[x, y, z, w]`` (SciPy's and robosuite's order).

Every function works on NumPy arrays and on torch tensors, with any leading batch dimensions.
"""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, Union

import numpy as np

if TYPE_CHECKING:  # torch is imported lazily: the simulator uses these functions without torch
    import torch

Array = Union[np.ndarray, "torch.Tensor"]

STATE_DIM = 7
ACTION_DIM = 7
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "dgripper")
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def _torch():
    import torch

    return torch


def _is_torch(x: Array) -> bool:
    torch = sys.modules.get("torch")  # a tensor can only exist once torch is imported
    return torch is not None and isinstance(x, torch.Tensor)


def _stack(xs: list[Array], axis: int) -> Array:
    return _torch().stack(xs, dim=axis) if _is_torch(xs[0]) else np.stack(xs, axis=axis)


def _cat(xs: list[Array], axis: int) -> Array:
    return _torch().cat(xs, dim=axis) if _is_torch(xs[0]) else np.concatenate(xs, axis=axis)


def _clip(x: Array, lo: float, hi: float) -> Array:
    return _torch().clamp(x, lo, hi) if _is_torch(x) else np.clip(x, lo, hi)


def _atan2(y: Array, x: Array) -> Array:
    return _torch().atan2(y, x) if _is_torch(y) else np.arctan2(y, x)


def _asin(x: Array) -> Array:
    return _torch().asin(x) if _is_torch(x) else np.arcsin(x)


def _sqrt(x: Array) -> Array:
    return _torch().sqrt(x) if _is_torch(x) else np.sqrt(x)


def _sin(x: Array) -> Array:
    return _torch().sin(x) if _is_torch(x) else np.sin(x)


def _cos(x: Array) -> Array:
    return _torch().cos(x) if _is_torch(x) else np.cos(x)


def _swap_last2(m: Array) -> Array:
    return m.transpose(-1, -2) if _is_torch(m) else np.swapaxes(m, -1, -2)


def euler_to_matrix(euler: Array) -> Array:
    """Euler "xyz" ``[..., 3]`` (roll, pitch, yaw) -> rotation matrices ``[..., 3, 3]``."""
    r, p, y = euler[..., 0], euler[..., 1], euler[..., 2]
    cr, sr, cp, sp, cy, sy = _cos(r), _sin(r), _cos(p), _sin(p), _cos(y), _sin(y)
    row0 = _stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = _stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = _stack([-sp, cp * sr, cp * cr], -1)
    return _stack([row0, row1, row2], -2)


def matrix_to_euler(m: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` -> Euler "xyz" ``[..., 3]`` with pitch in [-pi/2, pi/2].

    At gimbal lock (|pitch| = pi/2) roll is set to 0 and the whole rotation goes into yaw.
    """
    sp = _clip(-m[..., 2, 0], -1.0, 1.0)
    pitch = _asin(sp)
    cp = _sqrt(m[..., 0, 0] ** 2 + m[..., 1, 0] ** 2)
    regular = cp > 1e-6
    roll = _atan2(m[..., 2, 1], m[..., 2, 2])
    yaw = _atan2(m[..., 1, 0], m[..., 0, 0])
    # Gimbal lock: R = Rz(yaw) Ry(+-pi/2) Rx(roll) only fixes yaw -+ roll; put it all in yaw.
    yaw_lock = _atan2(-m[..., 0, 1], m[..., 1, 1])
    if _is_torch(m):
        roll = _torch().where(regular, roll, _torch().zeros_like(roll))
        yaw = _torch().where(regular, yaw, yaw_lock)
    else:
        roll = np.where(regular, roll, 0.0)
        yaw = np.where(regular, yaw, yaw_lock)
    return _stack([roll, pitch, yaw], -1)


def quat_to_matrix(q: Array) -> Array:
    """Quaternions ``[..., 4]`` as ``[x, y, z, w]`` (normalised here) -> ``[..., 3, 3]``."""
    norm = _sqrt((q * q).sum(-1, keepdims=True)) if not _is_torch(q) else q.norm(dim=-1, keepdim=True)
    q = q / norm
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    row0 = _stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1)
    row1 = _stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1)
    row2 = _stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return _stack([row0, row1, row2], -2)


def matrix_to_quat(m: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` ``[x, y, z, w]``, w >= 0.

    Uses the numerically stable branch per element (largest diagonal term).
    """
    is_t = _is_torch(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate solutions; pick the one with the largest denominator.
    cands = [
        _stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
        _stack(
            [
                1 + m00 - m11 - m22,
                m[..., 0, 1] + m[..., 1, 0],
                m[..., 0, 2] + m[..., 2, 0],
                m[..., 2, 1] - m[..., 1, 2],
            ],
            -1,
        ),
        _stack(
            [
                m[..., 0, 1] + m[..., 1, 0],
                1 - m00 + m11 - m22,
                m[..., 1, 2] + m[..., 2, 1],
                m[..., 0, 2] - m[..., 2, 0],
            ],
            -1,
        ),
        _stack(
            [
                m[..., 0, 2] + m[..., 2, 0],
                m[..., 1, 2] + m[..., 2, 1],
                1 - m00 - m11 + m22,
                m[..., 1, 0] - m[..., 0, 1],
            ],
            -1,
        ),
    ]
    keys = _stack([trace, m00, m11, m22], -1)
    choice = keys.argmax(-1) if is_t else np.argmax(keys, axis=-1)
    allq = _stack(cands, -2)  # [..., 4 candidates, 4]
    if is_t:
        q = _torch().gather(allq, -2, choice[..., None, None].expand(*choice.shape, 1, 4)).squeeze(-2)
        q = q / q.norm(dim=-1, keepdim=True)
        q = _torch().where(q[..., 3:4] < 0, -q, q)
    else:
        q = np.take_along_axis(allq, choice[..., None, None], axis=-2)[..., 0, :]
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        q = np.where(q[..., 3:4] < 0, -q, q)
    return q


def euler_to_quat(euler: Array) -> Array:
    """Euler "xyz" ``[..., 3]`` -> quaternions ``[..., 4]`` ``[x, y, z, w]``."""
    return matrix_to_quat(euler_to_matrix(euler))


def quat_to_euler(q: Array) -> Array:
    """Quaternions ``[..., 4]`` ``[x, y, z, w]`` -> Euler "xyz" ``[..., 3]``."""
    return matrix_to_euler(quat_to_matrix(q))


def axis_angle_to_matrix(v: Array) -> Array:
    """Rotation vectors ``[..., 3]`` (axis * angle, radians) -> ``[..., 3, 3]`` (Rodrigues)."""
    if _is_torch(v):
        theta = v.norm(dim=-1, keepdim=True)[..., None]  # [..., 1, 1]
        eye = _torch().eye(3, dtype=v.dtype, device=v.device).expand(*v.shape[:-1], 3, 3)
    else:
        theta = np.linalg.norm(v, axis=-1, keepdims=True)[..., None]
        eye = np.broadcast_to(np.eye(3, dtype=v.dtype if v.dtype.kind == "f" else np.float64), (*v.shape[:-1], 3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = x * 0
    k = _stack([_stack([zero, -z, y], -1), _stack([z, zero, -x], -1), _stack([-y, x, zero], -1)], -2)
    small = theta < 1e-8
    safe = theta + small * 1.0  # avoid 0/0; the small-angle limit is I + K
    a = _sin(safe) / safe
    b = (1 - _cos(safe)) / (safe * safe)
    if _is_torch(v):
        a = _torch().where(small, _torch().ones_like(a), a)
        b = _torch().where(small, _torch().full_like(b, 0.5), b)
    else:
        a = np.where(small, 1.0, a)
        b = np.where(small, 0.5, b)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(m: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` -> rotation vectors ``[..., 3]`` with angle in [0, pi]."""
    q = matrix_to_quat(m)  # w >= 0, so the angle is in [0, pi]
    xyz, w = q[..., :3], q[..., 3]
    s = _sqrt((xyz * xyz).sum(-1))
    angle = 2 * _atan2(s, w)
    small = s < 1e-8
    scale = angle / (s + small * 1.0)
    if _is_torch(m):
        scale = _torch().where(small, _torch().full_like(scale, 2.0), scale)
    else:
        scale = np.where(small, 2.0, scale)
    return xyz * scale[..., None]


def actions_from_states(states: Array) -> Array:
    """States ``[..., T, 7]`` -> actions ``[..., T-1, 7]``, ``a_t = s_{t+1} - s_t`` (module docstring).

    The rotation part is the relative rotation ``R_{t+1} R_t^T`` as Euler "xyz", so it is small
    and continuous across the +-pi wrap of the absolute angles.
    """
    cur, nxt = states[..., :-1, :], states[..., 1:, :]
    r_cur, r_nxt = euler_to_matrix(cur[..., 3:6]), euler_to_matrix(nxt[..., 3:6])
    d_rot = matrix_to_euler(r_nxt @ _swap_last2(r_cur))
    return _cat([nxt[..., :3] - cur[..., :3], d_rot, nxt[..., 6:7] - cur[..., 6:7]], -1)


def apply_action(state: Array, action: Array) -> Array:
    """One step of the action convention: ``state [..., 7]``, ``action [..., 7]`` -> next state.

    Position and gripper add; rotation composes, ``R_{t+1} = R(a_rot) R_t``. This is the exact
    inverse of :func:`actions_from_states` and is how world models propagate the state in rollouts.
    """
    r = euler_to_matrix(action[..., 3:6]) @ euler_to_matrix(state[..., 3:6])
    return _cat([state[..., :3] + action[..., :3], matrix_to_euler(r), state[..., 6:7] + action[..., 6:7]], -1)


def rollout_states(state: Array, actions: Array) -> Array:
    """Propagate ``state [..., 7]`` through ``actions [..., H, 7]`` -> states ``[..., H, 7]`` (s_1..s_H)."""
    out = []
    s = state
    for h in range(actions.shape[-2]):
        s = apply_action(s, actions[..., h, :])
        out.append(s)
    return _stack(out, -2)


def orientation_error(q_a: Array, q_b: Array) -> Array:
    """Angle in radians between orientations ``[..., 4]`` (xyzw): ``2 * acos(|q_a . q_b|)``."""
    if _is_torch(q_a):
        qa = q_a / q_a.norm(dim=-1, keepdim=True)
        qb = q_b / q_b.norm(dim=-1, keepdim=True)
        return 2 * _torch().acos(_torch().clamp((qa * qb).sum(-1).abs(), 0.0, 1.0))
    qa = q_a / np.linalg.norm(q_a, axis=-1, keepdims=True)
    qb = q_b / np.linalg.norm(q_b, axis=-1, keepdims=True)
    return 2 * np.arccos(np.clip(np.abs((qa * qb).sum(-1)), 0.0, 1.0))


def euler_orientation_error(e_a: Array, e_b: Array) -> Array:
    """Orientation error in radians between Euler "xyz" orientations ``[..., 3]``."""
    return orientation_error(euler_to_quat(e_a), euler_to_quat(e_b))


def position_error(p_a: Array, p_b: Array) -> Array:
    """Euclidean distance in metres between positions ``[..., 3]``."""
    d = p_a - p_b
    return _sqrt((d * d).sum(-1))


def wrap_angle(a: Array) -> Array:
    """Wrap angles to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi
