"""Forward / inverse kinematics of the simulated Panda + Robotiq 2F-85, straight from robosuite's MJCF.

The model is robosuite's own ``Panda`` robot with the ``Robotiq85Gripper`` attached, compiled by MuJoCo
on its own (no robosuite environment, no physics stepping), so it is cheap to build and matches the
simulated arm exactly. The controlled end-effector frame is the gripper's ``grip_site`` (the frame
robosuite's OSC controls and that ``robot0_eef_quat_site`` reports), expressed in the robot base frame
(``robot0_base``), which is the frame of the state ``[x, y, z, roll, pitch, yaw, gripper]``.

Used by the simulator (goal images, resets) and by the serving safety filter / joint-space output.
No torch.
"""

from __future__ import annotations

import threading

import numpy as np

from duetwm import geometry as G
from duetwm.errors import check, require
from duetwm.sim.rendering import mujoco

ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
EEF_SITE = "gripper0_right_grip_site"
BASE_BODY = "robot0_base"
# robosuite's Panda ``init_qpos``: the home configuration of every episode.
HOME_Q = np.array([0.0, np.pi / 16.0, 0.0, -np.pi / 2.0 - np.pi / 3.0, 0.0, np.pi - 0.2, np.pi / 4])
# DROID's ``RobotEnv.reset_joints``, where DROID / RoboArena episodes start. Unlike ``HOME_Q`` (wrist
# folded: turning the hand about the base x axis takes ~3 rad of joint motion per rad) it is well
# conditioned (~0.7 rad per rad).
DROID_HOME_Q = np.array([0.0, -np.pi / 5, 0.0, -4 * np.pi / 5, 0.0, 3 * np.pi / 5, 0.0])

_MODEL_LOCK = threading.Lock()
_MODEL_CACHE: dict[str, mujoco.MjModel] = {}


def panda_robotiq_model() -> mujoco.MjModel:
    """The compiled MuJoCo model of robosuite's Panda with the Robotiq 2F-85 (cached per process)."""
    with _MODEL_LOCK:
        if "panda" not in _MODEL_CACHE:
            require("robosuite", "sim", "the robot model")
            from robosuite.models.grippers import Robotiq85Gripper
            from robosuite.models.robots import Panda

            robot = Panda()
            robot.add_gripper(Robotiq85Gripper(idn="0_right"))
            _MODEL_CACHE["panda"] = robot.get_model(mode="mujoco")
        return _MODEL_CACHE["panda"]


def rotation_error(r_target: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Axis-angle ``[3]`` of ``r_target @ r.T`` (the rotation still to go, in the base frame)."""
    return G.matrix_to_axis_angle(r_target @ r.T)


class PandaKinematics:
    """FK, Jacobian, damped-least-squares IK and manipulability of the controlled eef frame.

    All poses are in the robot base frame; quaternions are ``[x, y, z, w]``. Each instance owns its
    own ``MjData``; create one per thread.
    """

    def __init__(self, home_q: np.ndarray | None = None):
        self.model = panda_robotiq_model()
        self.data = mujoco.MjData(self.model)
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in ARM_JOINTS])
        self._dadr = np.array([self.model.joint(n).dofadr[0] for n in ARM_JOINTS])
        self._site = self.model.site(EEF_SITE).id
        self._base = self.model.body(BASE_BODY).id
        rng = np.array([self.model.joint(n).range for n in ARM_JOINTS], dtype=np.float64)
        self.joint_limits = rng  # [7, 2] (lower, upper), radians
        self.home_q = np.array(HOME_Q if home_q is None else home_q, dtype=np.float64)
        check(self.home_q.shape == (7,), "home_q", self.home_q.shape, "needs 7 joint angles")
        self._jp = np.zeros((3, self.model.nv))
        self._jr = np.zeros((3, self.model.nv))

    # ------------------------------------------------------------------ core
    def _set(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,):
            raise ValueError(f"joint vector must have shape (7,), got {q.shape}")
        self.data.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def _base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.xpos[self._base].copy(), self.data.xmat[self._base].reshape(3, 3).copy()

    def _site_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Site position ``[3]`` and rotation ``[3, 3]`` in the base frame (after ``_set``)."""
        bp, br = self._base_pose()
        p = self.data.site_xpos[self._site]
        r = self.data.site_xmat[self._site].reshape(3, 3)
        return br.T @ (p - bp), br.T @ r

    def fk_matrix(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q [7]`` -> (position ``[3]``, rotation matrix ``[3, 3]``) in the base frame."""
        self._set(q)
        return self._site_pose()

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``q [7]`` -> (position ``[3]``, quaternion xyzw ``[4]``) of the eef in the base frame."""
        p, r = self.fk_matrix(q)
        return p, G.matrix_to_quat(r)

    def fk_state(self, q: np.ndarray, gripper: float = 0.0) -> np.ndarray:
        """``q [7]`` -> state ``[x, y, z, roll, pitch, yaw, gripper]`` (the datasets' convention)."""
        p, r = self.fk_matrix(q)
        return np.concatenate([p, G.matrix_to_euler(r), [gripper]])

    def _jac(self) -> np.ndarray:
        mujoco.mj_jacSite(self.model, self.data, self._jp, self._jr, self._site)
        _, br = self._base_pose()
        return np.concatenate([br.T @ self._jp[:, self._dadr], br.T @ self._jr[:, self._dadr]], 0)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian ``[6, 7]`` (rows: linear xyz, angular xyz) in the base frame."""
        self._set(q)
        return self._jac()

    def manipulability(self, q: np.ndarray) -> float:
        """Yoshikawa's measure ``sqrt(det(J J^T))``; near 0 at a singularity."""
        j = self.jacobian(q)
        return float(np.sqrt(max(np.linalg.det(j @ j.T), 0.0)))

    def within_limits(self, q: np.ndarray, margin: float = 0.0) -> bool:
        """True when every joint is inside its limits shrunk by ``margin`` radians."""
        q = np.asarray(q)
        return bool(np.all(q >= self.joint_limits[:, 0] + margin) and np.all(q <= self.joint_limits[:, 1] - margin))

    # ------------------------------------------------------------------ IK
    def ik(
        self,
        pos: np.ndarray,
        quat: np.ndarray,
        q_init: np.ndarray | None = None,
        *,
        pos_tol: float = 1e-4,
        rot_tol: float = 1e-3,
        max_iters: int = 300,
        damping: float = 0.02,
        posture_gain: float = 0.05,
        limit_margin: float = 0.02,
    ) -> np.ndarray | None:
        """Joint angles reaching ``pos [3]`` / ``quat [4]`` (xyzw, base frame), or None if unreachable.

        Damped least squares from ``q_init`` (default: home), joint angles clipped to their limits
        shrunk by ``limit_margin``, and a null-space pull towards the home posture so the redundant
        joint stays central. If the first start fails, it retries once from the home configuration.
        """
        pos = np.asarray(pos, dtype=np.float64)
        r_goal = G.quat_to_matrix(np.asarray(quat, dtype=np.float64))
        starts = [self.home_q] if q_init is None else [np.asarray(q_init, dtype=np.float64), self.home_q]
        lo = self.joint_limits[:, 0] + limit_margin
        hi = self.joint_limits[:, 1] - limit_margin
        for q0 in starts:
            q = np.clip(q0.copy(), lo, hi)
            for _ in range(max_iters):
                self._set(q)
                p, r = self._site_pose()
                e = np.concatenate([pos - p, rotation_error(r_goal, r)])
                if np.linalg.norm(e[:3]) < pos_tol and np.linalg.norm(e[3:]) < rot_tol:
                    return q
                # One SVD gives both terms (a LAPACK solve of the 6x6 system is up to 30x slower with
                # multi-threaded OpenBLAS on a busy machine): damped least squares
                # J^T (J J^T + d^2 I)^-1 e = V diag(s / (s^2 + d^2)) U^T e, and the exact null-space
                # projector I - pinv(J) J = I - V_r V_r^T, so the posture pull towards home (which keeps
                # the elbow / redundant joint central) does not leak into the task error.
                u, sv, vt = np.linalg.svd(self._jac(), full_matrices=False)  # [6, 6], [6], [6, 7]
                dq = vt.T @ (sv / (sv**2 + damping**2) * (u.T @ e))
                vr = vt[sv > 1e-4 * sv[0]]
                pull = posture_gain * (self.home_q - q)
                dq += pull - vr.T @ (vr @ pull)
                step = np.linalg.norm(dq)
                if step > 0.3:  # trust region: at most ~17 deg of joint motion per iteration
                    dq *= 0.3 / step
                q = np.clip(q + dq, lo, hi)
        return None

    def ik_state(self, state: np.ndarray, q_init: np.ndarray | None = None, **kw) -> np.ndarray | None:
        """IK for a state ``[7]`` (position + Euler "xyz"; the gripper entry is ignored)."""
        state = np.asarray(state, dtype=np.float64)
        return self.ik(state[:3], G.euler_to_quat(state[3:6]), q_init, **kw)
