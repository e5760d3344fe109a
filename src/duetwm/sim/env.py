"""The benchmark environment: ``make_env(task) -> DuetEnv`` with ``reset`` / ``step`` / ``goal_observation``.

Control. An action is a 7-D end-effector delta in the robot base frame in physical units,
``[dx, dy, dz, droll, dpitch, dyaw, dgripper]`` (m, rad, gripper in [0, 1] with 0 open), the convention
of ``duetwm.geometry``: the target pose is ``geometry.apply_action(state, action)``. One ``step`` lasts
0.25 s of simulated time (one planning step of the 4 FPS clips): 15 controller ticks at 60 Hz, each
sending robosuite's operational-space controller (``BASIC`` composite controller, OSC_POSE with absolute
base-frame targets) a point of a cubic Hermite curve from the measured pose and velocity to the target
pose (reached after 0.1 s; the rest of the step settles). Robosuite's OSC null-space term pulls the
redundant joint towards the home configuration, which keeps 100+ step episodes away from joint limits.
The gripper channel integrates a position command ``c <- clip(c + dgripper, 0, 1)`` (so holding an
object needs no further action); the state reports the measured opening.

Time. Physics runs at 300 Hz (OSC torques recomputed at every physics step) so that 60 Hz control
ticks (new OSC targets), DROID's 15 Hz recording clock (every 4th
tick) and the 4 FPS step (15 ticks) all line up. With ``record=True`` each step also keeps the frames
and states at 15 Hz (:meth:`DuetEnv.pop_recording`), which is what data collection writes.

Stability. The gripper's linkage joints get an armature (``GRIPPER_ARMATURE``; without it fast wrist
motion made robosuite's open-chain Robotiq linkage diverge). Should MuJoCo still find a diverging state,
``step`` raises :class:`SimulationUnstable` (the step, task, seed and MuJoCo's message) instead of
running on from the state MuJoCo reset to.

Rendering. MuJoCo's own offscreen ``Renderer`` (correctly oriented, top row first), shadows, reflections
and multi-sampling off; robosuite's renderer is not used. The side camera is placed like DROID's right
exterior camera; the wrist camera is robosuite's ``robot0_eye_in_hand``.
"""

from __future__ import annotations

import atexit
import logging
import math
import weakref

import numpy as np

from duetwm import geometry as G
from duetwm.core import VIEWS, pose_errors
from duetwm.errors import ConfigError, SimulationUnstable
from duetwm.sim import tasks as T
from duetwm.sim.kinematics import PandaKinematics
from duetwm.sim.metrics import StageTracker
from duetwm.sim.rendering import mujoco, open_renderer
from duetwm.sim.scene import OBJECT_KINDS, SIDE_CAMERA, TABLE_TOP_Z, build_scene_class
from duetwm.sim.shifts import get_background, perturb_camera

CAMERAS = {"side": "side", "wrist": "robot0_eye_in_hand"}
PHYSICS_HZ = 300
CONTROL_HZ = 60
RECORD_HZ = 15
STEP_SECONDS = 0.25
TICKS_PER_STEP = int(round(STEP_SECONDS * CONTROL_HZ))  # 15
RAMP_SECONDS = 0.1  # the reference reaches the target after 0.1 s; the rest of the step settles
# Reflected inertia (kg m^2) given to the six joints of the Robotiq 2F-85's linkage. Robosuite's model
# leaves the four-bar open (a soft tendon and the links' own mesh contacts hold it in shape) with bare
# link inertias down to 1.6e-5 kg m^2 and no armature: under fast wrist motion the passive inner-finger
# joints rattled in those self-contacts until one spun through the linkage ("Nan, Inf or huge value in
# QACC"). 0.001 (1/5 of what MuJoCo Menagerie's 2F-85 gives its driver joints) removed every
# instability in the stress tests of docs/benchmark.md ("Stability") and costs no time.
GRIPPER_ARMATURE = 0.001
OSC_KP = 800.0  # stiffer than robosuite's 150: random 6 cm steps track to ~1 cm instead of ~1.6 cm
TICKS_PER_RECORD = CONTROL_HZ // RECORD_HZ  # 4
# Per-step action limits (|a_i| <= limit): 6 cm, 0.3 rad (17 deg) per axis, full gripper range.
ACTION_LIMITS = np.array([0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0])
GRIPPER_CLOSED_QPOS = 0.8  # finger_joint range [0, 0.8]: the actuator command for "closed"
FINGER_CLOSED_MEASURED = 0.5  # finger_joint where the empty hand stops closing (fingers touch): state 1.0
OBJECT_JITTER = 0.02  # +- metres of seeded object placement noise
OBJECT_YAW_JITTER = math.radians(5.0)
HOLD_LIFT = 0.03  # an object counts as lifted this far above its resting height

MAX_TILT = math.radians(75.0)  # largest angle between the gripper axis and straight down

_HOME_Q_CACHE: dict[str, np.ndarray] = {}
_BAD_STATE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
_LAST_MUJOCO_WARNING = [""]  # MuJoCo's last warning text (its warning callback is process-wide)


def _on_mujoco_warning(msg: str) -> None:
    _LAST_MUJOCO_WARNING[0] = msg.strip()
    logging.getLogger("duetwm.sim").warning("MuJoCo: %s", msg)


def _tilt(r: np.ndarray) -> float:
    """Angle between a gripper rotation's approach axis (its z column) and straight down."""
    return float(np.arccos(np.clip(-r[2, 2], -1.0, 1.0)))


def home_joint_positions() -> np.ndarray:
    """The joint configuration of ``tasks.HOME_STATE`` (IK from robosuite's Panda home; cached)."""
    if "home" not in _HOME_Q_CACHE:
        kin = PandaKinematics()
        q = kin.ik_state(T.HOME_STATE, kin.home_q)
        if q is None:
            raise RuntimeError("IK failed for the home pose")
        _HOME_Q_CACHE["home"] = q
    return _HOME_Q_CACHE["home"].copy()


class DuetEnv:
    """One task in one scene; see the module docstring for units and timing.

    Attributes: ``task`` (TaskSpec), ``episode_steps``, ``action_limits`` ((low [7], high [7])),
    ``image_size``, ``views``, ``model`` / ``data`` (MuJoCo, for tests and tools).
    """

    views = VIEWS

    def __init__(
        self,
        task: T.TaskSpec,
        image_size: int = 224,
        background: str | int | None = None,
        layout: str | None = None,
        camera_seed: int | None = None,
        render: bool = True,
        record: bool = False,
        sim_seed: int = 0,
    ):
        from robosuite.controllers import load_composite_controller_config

        # MuJoCo's warnings go to Python logging, not to MUJOCO_LOG.TXT in the working directory; a step
        # with diverging accelerations raises SimulationUnstable.
        mujoco.set_mju_user_warning(_on_mujoco_warning)

        if not isinstance(image_size, int) or image_size < 16 or image_size > 1024:
            raise ConfigError(f"image_size = {image_size!r}: needs an int in [16, 1024]")
        self.task = task
        self.image_size = image_size
        self.background_name = background
        self.layout = layout
        self.camera_seed = camera_seed
        self._seed: int | None = None  # of the episode, set by reset
        self.render_enabled = render
        self.record = record
        self.objects = T.with_layout(task, layout)
        self.side_camera = perturb_camera(SIDE_CAMERA, camera_seed)
        self.home_q = home_joint_positions()
        self.kin = PandaKinematics()

        cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
        arm = cfg["body_parts"]["right"]
        arm.update(input_type="absolute", input_ref_frame="base", kp=OSC_KP, damping_ratio=1.0)
        scene_cls = build_scene_class()
        self._scene = scene_cls(
            objects=list(self.objects),
            background=get_background(background),
            side_camera=self.side_camera,
            home_q=self.home_q,
            robots="Panda",
            gripper_types="Robotiq85Gripper",
            controller_configs=cfg,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            control_freq=CONTROL_HZ,
            horizon=10**9,
            ignore_done=True,
            hard_reset=False,
            seed=sim_seed,
        )
        self._scene.reset()
        self.model: mujoco.MjModel = self._scene.sim.model._model
        self.data: mujoco.MjData = self._scene.sim.data._data
        m = self.model
        m.opt.timestep = 1.0 / PHYSICS_HZ
        gripper_dofs = [m.jnt_dofadr[j] for j in range(m.njnt) if m.joint(j).name.startswith("gripper0_")]
        m.dof_armature[gripper_dofs] = GRIPPER_ARMATURE
        self._substeps = PHYSICS_HZ // CONTROL_HZ
        self._robot = self._scene.robots[0]
        self._arm_qadr = np.array([m.joint(f"robot0_joint{i}").qposadr[0] for i in range(1, 8)])
        self._arm_dadr = np.array([m.joint(f"robot0_joint{i}").dofadr[0] for i in range(1, 8)])
        self._grip_act = np.array([m.actuator("gripper0_right_finger_1").id, m.actuator("gripper0_right_finger_2").id])
        self._finger_qadr = {
            n: m.joint(f"gripper0_right_{n}").qposadr[0]
            for n in (
                "finger_joint",
                "left_inner_finger_joint",
                "left_inner_knuckle_joint",
                "right_outer_knuckle_joint",
                "right_inner_finger_joint",
                "right_inner_knuckle_joint",
            )
        }
        self._site = m.site("gripper0_right_grip_site").id
        self._base = m.body("robot0_base").id
        self._obj_body = {s.name: m.body(self._scene.objects[s.name].root_body).id for s in self.objects}
        self._obj_nominal_z = {s.name: float(m.body_pos[self._obj_body[s.name]][2]) for s in self.objects}
        self._obj_joint = {
            s.name: m.joint(self._scene.objects[s.name].joints[0]).qposadr[0] for s in self.objects if s.free
        }
        self._obj_geoms = {
            s.name: [g for g in range(m.ngeom) if m.geom_bodyid[g] == self._obj_body[s.name]] for s in self.objects
        }
        self._state_buf = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
        # Warm up robosuite's numba-compiled controller code before any GL context exists: on a cold numba
        # cache the first step compiles for seconds, and renderers created before that can return stale frames.
        self._reset_physics(np.random.default_rng(0))
        self._renderer: mujoco.Renderer | None = None
        if render:
            m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), image_size)
            m.vis.global_.offheight = max(int(m.vis.global_.offheight), image_size)
            m.vis.quality.offsamples = 0
            self._renderer = open_renderer(m, image_size, image_size)
        self._opt = mujoco.MjvOption()
        self._seg_renderer: mujoco.Renderer | None = None
        self.episode_steps = task.episode_steps
        self.observe_images = True  # False: step/reset return only the state (e.g. while recording)
        self._started = False
        # GL contexts must be freed before EGL is torn down at exit (else noisy EGLErrors).
        atexit.register(_close_if_alive, weakref.ref(self))

    # ------------------------------------------------------------------ properties
    @property
    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return -ACTION_LIMITS.copy(), ACTION_LIMITS.copy()

    @property
    def stage(self) -> T.StageSpec:
        return self.task.stages[min(self._stage_idx, len(self.task.stages) - 1)]

    # ------------------------------------------------------------------ state
    def _base_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.xpos[self._base].copy(), self.data.xmat[self._base].reshape(3, 3).copy()

    def world_to_base(self, p: np.ndarray) -> np.ndarray:
        bp, br = self._base_pose()
        return br.T @ (np.asarray(p) - bp)

    def eef_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Controlled frame's position ``[3]`` and rotation ``[3, 3]`` in the base frame."""
        bp, br = self._base_pose()
        p = self.data.site_xpos[self._site]
        r = self.data.site_xmat[self._site].reshape(3, 3)
        return br.T @ (p - bp), br.T @ r

    def eef_velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear ``[3]`` (m/s) and angular ``[3]`` (rad/s) velocity of the controlled frame, base frame."""
        res = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self._site, res, 0)
        _, br = self._base_pose()
        return br.T @ res[3:], br.T @ res[:3]

    def gripper_opening(self) -> float:
        """Measured gripper closure in [0, 1] (0 open)."""
        q = self.data.qpos[self._finger_qadr["finger_joint"]]
        return float(np.clip(q / FINGER_CLOSED_MEASURED, 0.0, 1.0))

    def state(self) -> np.ndarray:
        """``[x, y, z, roll, pitch, yaw, gripper]`` float64 (base frame, Euler "xyz")."""
        p, r = self.eef_pose()
        return np.concatenate([p, G.matrix_to_euler(r), [self.gripper_opening()]])

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self._arm_qadr].copy()

    def object_position(self, name: str) -> np.ndarray:
        """World position of object ``name``'s body."""
        return self.data.xpos[self._obj_body[name]].copy()

    def is_grasped(self, name: str | None = None) -> bool:
        """Both finger pads touch the object (robosuite's grasp test)."""
        name = name or self.task.target
        if name is None:
            return False
        return bool(
            self._scene._check_grasp(gripper=self._robot.gripper["right"], object_geoms=self._scene.objects[name])
        )

    def is_holding(self, name: str | None = None) -> bool:
        """Grasped and lifted at least ``HOLD_LIFT`` above its resting height."""
        name = name or self.task.target
        if name is None or name not in self._rest_z:
            return False
        return self.is_grasped(name) and self.object_position(name)[2] > self._rest_z[name] + HOLD_LIFT

    # ------------------------------------------------------------------ physics
    def _tick(self, pos: np.ndarray, rot: np.ndarray) -> None:
        """One 60 Hz controller tick towards the base-frame pose (pos, rot matrix)."""
        arm = np.concatenate([pos, G.matrix_to_axis_angle(rot), [0.0]])
        m, d = self.model, self.data
        for k in range(self._substeps):  # OSC torques recomputed at every physics step
            mujoco.mj_step1(m, d)
            self._robot.control(arm, policy_step=(k == 0))
            d.ctrl[self._grip_act] = self._grip_cmd * GRIPPER_CLOSED_QPOS
            mujoco.mj_step2(m, d)
        self._ticks += 1

    def _reset_physics(self, rng: np.random.Generator) -> None:
        self._scene.reset()  # soft reset: robot at home_q, controllers reset
        m, d = self.model, self.data
        bad_before = self._bad_state_count()
        self._grip_cmd = 0.0
        for spec in self.objects:
            dxy = rng.uniform(-OBJECT_JITTER, OBJECT_JITTER, 2)
            yaw = spec.yaw + rng.uniform(-OBJECT_YAW_JITTER, OBJECT_YAW_JITTER)
            quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
            if spec.free:
                obj = self._scene.objects[spec.name]
                z = TABLE_TOP_Z - obj.bottom_offset[2] + 0.002
                a = self._obj_joint[spec.name]
                d.qpos[a : a + 7] = np.concatenate([[spec.xy[0] + dxy[0], spec.xy[1] + dxy[1], z], quat])
            else:
                b = self._obj_body[spec.name]
                m.body_pos[b] = [spec.xy[0] + dxy[0], spec.xy[1] + dxy[1], self._obj_nominal_z[spec.name]]
                m.body_quat[b] = quat
        d.qvel[:] = 0
        d.qpos[self._arm_qadr] = self.home_q
        mujoco.mj_forward(m, d)
        self._ticks = 0
        p, r = self.eef_pose()
        for _ in range(20):  # let free objects settle and the controller take hold (1/3 s)
            self._tick(p, r)
        mujoco.mj_forward(m, d)
        self._check_stable(bad_before, 0)
        self._ticks = 0
        self._rest_z = {n: float(self.object_position(n)[2]) for n in self._obj_joint}

    # ------------------------------------------------------------------ goals
    def _compute_goals(self) -> list[np.ndarray]:
        """Goal state ``[7]`` of every stage, from the scene after reset."""
        task, home = self.task, T.HOME_STATE.copy()
        if task.goal == "above_object":
            obj = self._scene.objects[task.target]
            top = self.object_position(task.target) + np.array([0.0, 0.0, obj.top_offset[2] + T.REACH_CLEARANCE])
            return [np.concatenate([self.world_to_base(top), home[3:6], [0.0]])]
        if task.goal == "offset":
            return [G.apply_action(home, np.concatenate([task.offset, [0.0]]))]
        if task.goal == "grasp":
            name = task.target
            centre = self.world_to_base(self.object_position(name))
            xmat = self.data.xmat[self._obj_body[name]].reshape(3, 3)
            obj_yaw = math.atan2(xmat[1, 0], xmat[0, 0])
            sym = OBJECT_KINDS[next(s.kind for s in self.objects if s.name == name)].get("grasp_symmetry", math.pi)
            # Fingers close along the gripper's x axis; align it with the object's y axis (short side),
            # using the object's symmetry to pick the smallest rotation from home.
            turn = obj_yaw - sym * round(obj_yaw / sym)
            r = G.euler_to_matrix(np.array([0.0, 0.0, turn])) @ G.euler_to_matrix(home[3:6])
            grasp = np.concatenate([centre + np.array([0.0, 0.0, -0.008]), G.matrix_to_euler(r), [0.0]])
            closed = grasp.copy()
            closed[6] = 1.0
            home_closed = home.copy()
            home_closed[6] = 1.0
            return [grasp, closed, home_closed]
        raise ConfigError(f"task {task.name}: unknown goal type {task.goal!r}")

    @property
    def goal_state(self) -> np.ndarray:
        """Goal state ``[7]`` of the current stage."""
        return self._goals[min(self._stage_idx, len(self._goals) - 1)].copy()

    # ------------------------------------------------------------------ rendering
    def render_view(self, view: str) -> np.ndarray:
        """``uint8 [S, S, 3]`` image of ``view`` ("side" or "wrist") of the current scene."""
        if self._renderer is None:
            raise ConfigError("this environment was made with render=False")
        if view not in CAMERAS:
            raise ConfigError(f"unknown view {view!r}; known: {list(CAMERAS)}")
        self._renderer.update_scene(self.data, camera=CAMERAS[view], scene_option=self._opt)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._renderer.render().copy()

    def render_segmentation(self, view: str) -> np.ndarray:
        """``int32 [S, S]`` geom id per pixel (-1 background) for ``view`` (tests / tools)."""
        if self._seg_renderer is None:
            self._seg_renderer = open_renderer(self.model, self.image_size, self.image_size)
            self._seg_renderer.enable_segmentation_rendering()
        self._seg_renderer.update_scene(self.data, camera=CAMERAS[view], scene_option=self._opt)
        seg = self._seg_renderer.render()
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int32)

    def _observation(self) -> dict:
        obs = {"state": self.state()}
        if self._renderer is not None and self.observe_images:
            for v in VIEWS:
                obs[v] = self.render_view(v)
        return obs

    def _clear_recording(self) -> None:
        self._rec_states: list[np.ndarray] = []
        self._rec_frames: dict[str, list[np.ndarray]] = {v: [] for v in VIEWS}

    def _record_frame(self) -> None:
        if not self.record:
            return
        self._rec_states.append(self.state())
        if self._renderer is not None:
            for v in VIEWS:
                self._rec_frames[v].append(self.render_view(v))

    def pop_recording(self) -> dict:
        """The 15 Hz frames recorded since the last call / reset: ``{"side": [N,S,S,3], "wrist", "states": [N,7]}``."""
        out = {"states": np.array(self._rec_states, dtype=np.float64).reshape(-1, 7)}
        if self._renderer is not None:
            s = self.image_size
            for v in VIEWS:
                out[v] = np.array(self._rec_frames[v], dtype=np.uint8).reshape(-1, s, s, 3)
        self._clear_recording()
        return out

    # ------------------------------------------------------------------ API
    def reset(self, seed: int = 0) -> dict:
        """Place objects (seeded jitter), put the robot at home; returns the first observation."""
        self._seed = int(seed)
        self._reset_physics(np.random.default_rng([int(seed), 0xD0E7]))
        self._goals = self._compute_goals()
        self._stage_idx = 0
        self._trackers = [StageTracker(s.name, s.steps, s.pos_tol, s.ori_tol, s.needs_grasp) for s in self.task.stages]
        self._steps = 0
        self._clear_recording()
        self._record_frame()
        self._started = True
        return self._observation()

    def set_task(self, task_name: str) -> None:
        """Switch to another task with the same objects (e.g. the ten reach tasks) without rebuilding.

        Takes effect at the next ``reset``.
        """
        task = T.get_task(task_name)
        objects = T.with_layout(task, self.layout)
        if objects != self.objects:
            raise ConfigError(f"task {task_name!r} needs other objects than this environment's ({self.task.name!r})")
        self.task = task
        self.episode_steps = task.episode_steps
        self._started = False

    def clip_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ConfigError(f"action must be 7 finite numbers [dx, dy, dz, droll, dpitch, dyaw, dgripper], got {a!r}")
        return np.clip(a, -ACTION_LIMITS, ACTION_LIMITS)

    def target_state(self, action) -> np.ndarray:
        """The pose ``step(action)`` drives to: ``apply_action(state, clip(action))``, inside the workspace box."""
        a = self.clip_action(action)
        s = self.state()
        tgt = G.apply_action(s, a)
        tgt[:3] = np.clip(tgt[:3], T.WORKSPACE_LOW, T.WORKSPACE_HIGH)
        # Safety: a target whose gripper axis would tilt more than MAX_TILT from pointing down keeps
        # the current tilt (only the action's yaw is applied), so the hand never turns up or over.
        if _tilt(G.euler_to_matrix(tgt[3:6])) > MAX_TILT and _tilt(G.euler_to_matrix(tgt[3:6])) > _tilt(
            G.euler_to_matrix(s[3:6])
        ):
            r = G.euler_to_matrix(np.array([0.0, 0.0, a[5]])) @ G.euler_to_matrix(s[3:6])
            tgt[3:6] = G.matrix_to_euler(r)
        tgt[6] = float(np.clip(self._grip_cmd + a[6], 0.0, 1.0))
        return tgt

    def step(self, action) -> tuple[dict, dict]:
        """Execute one 0.25 s step; returns ``(obs, info)``."""
        if not self._started:
            raise ConfigError("call reset() before step()")
        tgt = self.target_state(action)
        bad_before = self._bad_state_count()
        p0, r0 = self.eef_pose()
        r1 = G.euler_to_matrix(tgt[3:6])
        rel = G.matrix_to_axis_angle(r1 @ r0.T)
        self._grip_cmd = float(tgt[6])
        v0, w0 = self.eef_velocity()
        T_ = RAMP_SECONDS
        dt = 1.0 / CONTROL_HZ
        for k in range(1, TICKS_PER_STEP + 1):
            # Reference: a cubic Hermite curve from the measured pose and velocity to the target at
            # rest over RAMP_SECONDS; the OSC follows it point by point.
            tau = min(1.0, k * dt / T_)
            if tau < 1.0:  # Hermite basis: weights of (start, start velocity * T, end)
                c = np.array([2 * tau**3 - 3 * tau**2 + 1, tau**3 - 2 * tau**2 + tau, -2 * tau**3 + 3 * tau**2])
            else:
                c = np.array([0.0, 0.0, 1.0])
            pos = c[0] * p0 + c[1] * T_ * v0 + c[2] * tgt[:3]
            theta = c[1] * T_ * w0 + c[2] * rel  # axis-angle from r0 (small-angle blend)
            self._tick(pos, G.axis_angle_to_matrix(theta) @ r0)
            if self._ticks % TICKS_PER_RECORD == 0 and self.record:
                mujoco.mj_forward(self.model, self.data)  # positions / contacts of the integrated state
                self._record_frame()
        mujoco.mj_forward(self.model, self.data)
        self._steps += 1
        self._check_stable(bad_before, self._steps)
        return self._observation(), self._evaluate(tgt)

    def _bad_state_count(self) -> int:
        """How often MuJoCo found NaN / Inf / huge positions, velocities or accelerations (and reset)."""
        return sum(int(self.data.warning[w].number) for w in _BAD_STATE_WARNINGS)

    def _check_stable(self, bad_before: int, step: int) -> None:
        """Raise :class:`SimulationUnstable` if MuJoCo reported a diverging state since ``bad_before``.

        MuJoCo then resets the simulation data, so the episode cannot continue.
        """
        if self._bad_state_count() > bad_before:
            self._started = False
            raise SimulationUnstable(step, self.task.name, self._seed, _LAST_MUJOCO_WARNING[0])

    def _evaluate(self, tgt: np.ndarray) -> dict:
        s = self.state()
        idx = min(self._stage_idx, len(self._trackers) - 1)
        tracker, stage = self._trackers[idx], self.task.stages[idx]
        pe, oe = pose_errors(s, self.goal_state)
        grasped = self.is_grasped() if stage.needs_grasp else False
        holding = self.is_holding() if stage.name == "lift_to_home" else grasped
        ok = tracker.update(pe, oe, holding)
        last_stage = idx == len(self._trackers) - 1
        if not last_stage and tracker.done:
            self._stage_idx += 1  # stages have fixed budgets (60 / 10 / 60 steps for lift)
        done = last_stage and tracker.done
        tpe, toe = pose_errors(s, tgt)
        return {
            "step": self._steps,
            "stage": stage.name,
            "stage_index": idx,
            "pos_error": pe,
            "ori_error": oe,
            "success": ok,
            "stage_success": [t.success for t in self._trackers],
            "episode_success": all(t.success for t in self._trackers),
            "grasped": grasped,
            "tracking_pos_error": tpe,
            "tracking_ori_error": toe,
            "done": done,
        }

    def episode_summary(self) -> dict:
        """Per-stage results of the episode so far (see ``metrics.StageTracker.summary``)."""
        return {
            "task": self.task.name,
            "family": self.task.family,
            "seed": self._seed,
            "background": self.background_name,
            "layout": self.layout,
            "camera_seed": self.camera_seed,
            "stages": [t.summary() for t in self._trackers],
            "success": all(t.success for t in self._trackers),
        }

    def goal_observation(self) -> dict:
        """Images of the current stage's goal: robot posed at the goal by IK, scene otherwise unchanged.

        The simulation state is saved and restored exactly, so calling this does not change the episode.
        For a goal that holds the object (lift-to-home) the object is drawn in the closed gripper.
        """
        goal = self.goal_state
        carry = None
        if self.stage.name == "lift_to_home" and self.task.target in self._obj_joint:
            # Keep the object's pose relative to the hand as at the grasp goal.
            gp = self._goals[0]
            hand_p, hand_r = self.world_pose_of_base(gp[:3], G.euler_to_matrix(gp[3:6]))
            obj_p = self.object_position(self.task.target).copy()
            obj_p[2] = self._rest_z[self.task.target]
            obj_r = self.data.xmat[self._obj_body[self.task.target]].reshape(3, 3).copy()
            carry = (hand_r.T @ (obj_p - hand_p), hand_r.T @ obj_r)
        obs = self.observe_at(goal, carry)
        if obs is None:
            raise ConfigError(f"task {self.task.name}: goal pose {goal.tolist()} is not reachable")
        return obs

    def observe_at(self, pose: np.ndarray, carry: tuple | None = None) -> dict | None:
        """The observation with the robot posed at ``pose [7]`` by IK (``None`` if IK finds no solution).

        Kinematic only: nothing is integrated, and the simulation state is saved and restored exactly, so
        the episode is unchanged. ``carry`` (object position and rotation in the hand frame) draws the
        task's target object in the hand. The returned state's gripper is ``pose``'s.
        """
        q = self.kin.ik_state(pose, self.joint_positions())
        if q is None:
            return None
        m, d = self.model, self.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_getState(m, d, self._state_buf, spec)
        try:
            d.qpos[self._arm_qadr] = q
            d.qvel[:] = 0
            self._pose_fingers(pose[6])
            mujoco.mj_kinematics(m, d)
            if carry is not None:
                hp = d.site_xpos[self._site].copy()
                hr = d.site_xmat[self._site].reshape(3, 3).copy()
                a = self._obj_joint[self.task.target]
                qo = G.matrix_to_quat(hr @ carry[1])
                d.qpos[a : a + 7] = np.concatenate([hp + hr @ carry[0], [qo[3], qo[0], qo[1], qo[2]]])
            mujoco.mj_forward(m, d)
            obs = {"state": self.state()}
            obs["state"][6] = pose[6]
            if self._renderer is not None:
                for v in VIEWS:
                    obs[v] = self.render_view(v)
        finally:
            mujoco.mj_setState(m, d, self._state_buf, spec)
            mujoco.mj_forward(m, d)
        return obs

    def world_pose_of_base(self, p: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        bp, br = self._base_pose()
        return bp + br @ p, br @ r

    def _pose_fingers(self, g: float) -> None:
        """Set the finger joints for a gripper value (visual only; ratios measured from the closed hand)."""
        v = float(np.clip(g, 0, 1)) * 0.45  # closed on a 4-5 cm object
        d, a = self.data, self._finger_qadr
        d.qpos[a["finger_joint"]] = d.qpos[a["right_outer_knuckle_joint"]] = v
        d.qpos[a["left_inner_knuckle_joint"]] = d.qpos[a["right_inner_knuckle_joint"]] = 0.5 * v
        d.qpos[a["left_inner_finger_joint"]] = d.qpos[a["right_inner_finger_joint"]] = -0.25 * v

    def close(self) -> None:
        """Free the GL contexts and the simulation (idempotent; also run at interpreter exit)."""
        for r in (self._renderer, self._seg_renderer):
            if r is not None:
                r.close()
        self._renderer = self._seg_renderer = None
        if self._scene is not None:
            self._scene.close()
            self._scene = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _close_if_alive(ref) -> None:
    env = ref()
    if env is not None:
        env.close()


def make_env(task_name: str, **options) -> DuetEnv:
    """Build the environment of task ``task_name`` (``tasks.TASKS``); ``options`` are the keyword arguments
    of :class:`DuetEnv` (``image_size``, the shifts ``background`` / ``layout`` / ``camera_seed``, ``render``,
    ``record``, ``sim_seed``)."""
    return DuetEnv(T.get_task(task_name), **options)
