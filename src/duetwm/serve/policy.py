"""The protocol-agnostic policy core: observations in, safe action chunks out.

:class:`Policy` holds what every client shares: the world model, the planner settings, the default
goal latents (encoded once) and the safety / decision-log settings. Each client connection gets its
own :class:`PolicySession` (planner, seeded generator, robot model, safety filter, unsafe streak),
so clients never see each other's state.

One inference (:meth:`PolicySession.infer`):

1. encode the current observation (the goal latents are cached);
2. plan with CEM in the world model from the current state ``[x, y, z, roll, pitch, yaw, gripper]``;
3. interpolate the first ``execute`` planned 0.25 s steps into ``substeps`` control steps each
   (position linearly, rotation along the geodesic, gripper linearly) -> target poses ``[N, 7]``
   (``N = chunk``: cut to the chunk, or filled up by repeating the last target);
4. run the safety filter on the targets (IK on the Franka model gives the joint targets); on a
   rejection replan up to ``replan_attempts`` times, then hold; after ``max_consecutive_unsafe``
   unsafe planning steps the episode stops (every later request gets the stop response until reset);
5. return ``actions [N, 8]`` (joint positions or DROID joint velocities + gripper) or ``[N, 7]``
   (end-effector deltas + gripper), with the time spent per stage (``PolicyStep.timing``).

The protocol adapters (:mod:`duetwm.serve.openpi_server`, :mod:`duetwm.serve.vlagents_adapter`)
only translate keys and validate types with :func:`image_from` / :func:`vector_from`.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from duetwm import geometry as G
from duetwm.core import VIEWS, WorldModel
from duetwm.encoders.base import channels_first
from duetwm.errors import DuetError
from duetwm.serve.config import ServeConfig
from duetwm.serve.images import prepare_image
from duetwm.serve.safety import DecisionLog, SafetyFilter

log = logging.getLogger("duetwm.serve")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".npy")
# Control steps per reply in the joint-velocity space: openpi's DROID client asserts actions (10, 8).
DROID_VELOCITY_CHUNK = 10
# The wire name of each action space; only the joint ones are DROID ``RobotEnv`` action spaces.
ACTION_SPACE_NAMES = {"joint": "joint_position", "joint_velocity": "joint_velocity", "eef": "duetwm_eef_delta"}
TIMING_KEYS = ("encode_ms", "plan_ms", "safety_ms", "ik_ms")


class RequestError(DuetError, ValueError):
    """A request is malformed: a key is missing, an array has the wrong shape / dtype or is not finite."""


# ---------------------------------------------------------------------------------------------
# Validation of incoming values (shared by the protocol adapters)
# ---------------------------------------------------------------------------------------------
def image_from(key: str, value: Any, cfg: ServeConfig) -> np.ndarray:
    """A camera image ``uint8 [H, W, 3]`` from a request value, or :class:`RequestError` naming ``key``."""
    if not isinstance(value, np.ndarray):
        raise RequestError(f"'{key}' must be a uint8 image array [H, W, 3], got {type(value).__name__}")
    if value.dtype != np.uint8:
        raise RequestError(f"'{key}' has dtype {value.dtype}, expected uint8 [H, W, 3] (convert images to uint8)")
    if value.ndim != 3 or value.shape[2] != 3:
        raise RequestError(f"'{key}' has shape {list(value.shape)}, expected [H, W, 3] (channel-last RGB)")
    h, w = value.shape[:2]
    if not (cfg.min_image_side <= h <= cfg.max_image_side and cfg.min_image_side <= w <= cfg.max_image_side):
        raise RequestError(
            f"'{key}' is {h}x{w}; height and width must be in "
            f"[{cfg.min_image_side}, {cfg.max_image_side}] (requested: {list(cfg.image_resolution)})"
        )
    return value


def vector_from(key: str, value: Any, size: int) -> np.ndarray:
    """A finite float64 vector ``[size]`` from a request value (array, list or number)."""
    if isinstance(value, (bool, str, bytes, dict)) or value is None:
        raise RequestError(f"'{key}' must be {size} numbers, got {type(value).__name__}")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise RequestError(f"'{key}' must be {size} numbers, got {type(value).__name__}") from None
    if arr.shape != (size,):
        raise RequestError(f"'{key}' has {arr.size} values, expected {size}")
    if not np.all(np.isfinite(arr)):
        raise RequestError(f"'{key}' contains NaN or infinite values: {arr.tolist()}")
    return arr


@dataclass
class Observation:
    """One robot observation, already validated.

    Attributes:
        images: ``{view: uint8 [H, W, 3]}`` for the views the model uses.
        joints: joint positions ``[7]`` (radians) or ``None``.
        gripper: gripper position in [0, 1], 0 = open.
        pose: end-effector pose ``[6]`` (xyz metres, Euler "xyz" radians) in the robot base frame, or
            ``None`` (then computed from ``joints`` with the robot model).
    """

    images: dict[str, np.ndarray]
    joints: np.ndarray | None = None
    gripper: float = 0.0
    pose: np.ndarray | None = None


@dataclass
class Goal:
    """A goal given as images per view (and, for privileged-state models only, a state ``[7]``).

    ``client_resize`` says how the images were resized before they came (``None``: as the
    observations, ``ServeConfig.client_resize``; goal files are read as camera frames, ``"none"``).
    """

    images: dict[str, np.ndarray]
    state: np.ndarray | None = None
    client_resize: str | None = None


@dataclass
class PolicyStep:
    """What one inference returns.

    Attributes:
        actions: ``[N, 8]`` joint positions + gripper, or ``[N, 7]`` eef deltas + gripper.
        status: ``ok`` (planned and safe), ``hold`` (unsafe; hold the current pose) or ``stopped``.
        reason: ``ok`` or the safety reason.
        targets: end-effector target poses ``[N, 7]`` (xyz, Euler "xyz", gripper) of the proposal.
        plan: the executed planned actions ``[E, 7]`` (planning steps).
        info: diagnostics (cost, attempts, episode and step counters).
        timing: milliseconds per stage, :data:`TIMING_KEYS` (``encode_ms``, ``plan_ms`` summed over
            replans, ``safety_ms`` the filter without IK, ``ik_ms``).
    """

    actions: np.ndarray
    status: str
    reason: str
    targets: np.ndarray
    plan: np.ndarray
    info: dict = field(default_factory=dict)
    timing: dict = field(default_factory=lambda: dict.fromkeys(TIMING_KEYS, 0.0))

    def to_message(self) -> dict:
        """The wire form used by the protocol adapters."""
        return {
            "actions": self.actions.astype(np.float64),
            "status": self.status,
            "stop": self.status == "stopped",
            "reason": self.reason,
            "targets": self.targets.astype(np.float64),
            "plan": self.plan.astype(np.float64),
            "info": self.info,
            "server_timing": dict(self.timing),
        }


# ---------------------------------------------------------------------------------------------
# Goal files
# ---------------------------------------------------------------------------------------------
def read_image(path: str | Path) -> np.ndarray:
    """An image file (PNG / JPEG, or ``.npy`` uint8 ``[H, W, 3]``) -> ``uint8 [H, W, 3]``."""
    path = Path(path)
    if not path.is_file():
        raise DuetError(f"goal image {path} does not exist")
    try:
        if path.suffix.lower() == ".npy":
            arr = np.load(path, allow_pickle=False)
        else:
            from PIL import Image

            with Image.open(path) as im:
                arr = np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as e:
        raise DuetError(f"goal image {path} cannot be read: {e}") from None
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise DuetError(f"goal image {path} has shape {list(arr.shape)} / dtype {arr.dtype}, expected uint8 [H, W, 3]")
    return np.ascontiguousarray(arr)


def _find_view_file(folder: Path, view: str) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        p = folder / f"{view}{suffix}"
        if p.is_file():
            return p
    return None


def load_goal(paths: list[str] | tuple[str, ...], views: tuple[str, ...] = VIEWS) -> Goal:
    """Goal images from a folder (``side.png`` + ``wrist.png``, also .jpg / .npy; optional ``state.json``
    with the goal state ``[7]`` for privileged-state models) or from two files ``SIDE WRIST``.

    Only the views in ``views`` are required.
    """
    import json

    paths = [Path(p) for p in paths]
    if len(paths) == 1 and paths[0].is_dir():
        folder = paths[0]
        files = {v: _find_view_file(folder, v) for v in VIEWS}
        missing = [v for v in views if files[v] is None]
        if missing:
            raise DuetError(
                f"goal folder {folder} lacks {', '.join(f'{v}.png' for v in missing)} "
                f"(expected side.png and wrist.png; .jpg / .npy also work)"
            )
        images = {v: read_image(files[v]) for v in VIEWS if files[v] is not None}
        state = None
        if (folder / "state.json").is_file():
            try:
                state = vector_from("state.json", json.loads((folder / "state.json").read_text()), 7)
            except (RequestError, ValueError) as e:
                raise DuetError(f"goal state {folder / 'state.json'}: {e}") from None
        return Goal(images, state, client_resize="none")
    if len(paths) == 2:
        return Goal({"side": read_image(paths[0]), "wrist": read_image(paths[1])}, client_resize="none")
    raise DuetError(f"--goal takes a folder or two image files (side, wrist), got {[str(p) for p in paths]}")


# ---------------------------------------------------------------------------------------------
# Interpolation of planning steps into control steps
# ---------------------------------------------------------------------------------------------
def interpolate_plan(pose0: np.ndarray, actions: np.ndarray, substeps: int) -> np.ndarray:
    """Control-step targets ``[E * substeps, 7]`` from the current state ``[7]`` and planned actions ``[E, 7]``.

    Planning step ``k`` goes from ``s_k`` to ``s_{k+1} = apply_action(s_k, a_k)``; its ``j``-th control
    target (``f = j / substeps``) moves ``f`` of the way: position and gripper linearly, rotation by
    ``f`` of the relative rotation's axis-angle (constant angular velocity). The last target of each
    planning step is exactly ``s_{k+1}``.
    """
    pose0 = np.asarray(pose0, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    out = []
    s = pose0
    for a in actions:
        r0 = G.euler_to_matrix(s[3:6])
        rotvec = G.matrix_to_axis_angle(G.euler_to_matrix(a[3:6]))
        for j in range(1, substeps + 1):
            f = j / substeps
            r = G.axis_angle_to_matrix(f * rotvec) @ r0
            out.append(np.concatenate([s[:3] + f * a[:3], G.matrix_to_euler(r), s[6:7] + f * a[6:7]]))
        s = G.apply_action(s, a)
    return np.stack(out) if out else np.zeros((0, 7))


# ---------------------------------------------------------------------------------------------
# The shared policy and the per-connection session
# ---------------------------------------------------------------------------------------------
class Policy:
    """Model + planner settings + default goal, shared by all sessions.

    Args:
        model: the world model (:class:`duetwm.core.WorldModel`); one with ``needs_state`` (the
            analytic one) needs the robot state with every observation and goal.
        plan_cfg: planner settings (``duetwm.plan.config.PlanConfig``).
        cfg: serving settings.
        goal: default goal (``None``: clients must send one with ``reset``).
        make_planner: planner factory (default: ``duetwm.plan.cem.CEMPlanner(plan_cfg)``).
        make_kinematics: robot-model factory, one per session (default: ``PandaKinematics``).
        decision_log: where decisions go (default: in memory + logger).
        device: torch device of the model.
        name: model description for the metadata.
        data_resize: how the model's training frames were resized (its ``data.resize``: ``squash`` or
            ``crop``); received images are prepared the same way (:mod:`duetwm.serve.images`).
    """

    def __init__(
        self,
        model: WorldModel,
        plan_cfg,
        cfg: ServeConfig | None = None,
        goal: Goal | None = None,
        make_planner: Callable[[], Any] | None = None,
        make_kinematics: Callable[[], Any] | None = None,
        decision_log: DecisionLog | None = None,
        device: str = "cpu",
        name: str = "duetwm",
        data_resize: str = "squash",
    ):
        self.model = model
        self.plan_cfg = plan_cfg
        self.cfg = cfg or ServeConfig()
        self.views = tuple(model.views)
        self.device = torch.device(device)
        self.name = name
        self.data_resize = data_resize
        if make_planner is None:
            from duetwm.plan.cem import CEMPlanner

            def make_planner():
                return CEMPlanner(plan_cfg)

        if make_kinematics is None:
            from duetwm.sim.kinematics import PandaKinematics

            make_kinematics = PandaKinematics
        self.make_planner = make_planner
        self.make_kinematics = make_kinematics
        self.log = decision_log or DecisionLog(None)
        self.privileged = bool(model.needs_state)
        self._ids = itertools.count()
        self.chunk, self.execute = chunk_and_execute(self.cfg, plan_cfg)
        if self.execute * self.cfg.substeps < self.chunk:
            log.warning(
                "the planner's horizon (%d steps = %d control steps) is shorter than the chunk (%d): the last "
                "%d actions of every reply hold the last target (zero velocity); openpi's DROID client executes "
                "8 per reply: --horizon 2 plans all of them",
                plan_cfg.horizon,
                self.execute * self.cfg.substeps,
                self.chunk,
                self.chunk - self.execute * self.cfg.substeps,
            )
        sc = self.cfg.safety
        if not sc.enabled:
            log.warning("safety filter DISABLED: actions go to the robot unchecked (simulation only)")
        else:
            move, turn = max_step_of(plan_cfg.max_action)
            if move > sc.max_translation_per_step or turn > sc.max_rotation_per_step:
                log.warning(
                    "planner bounds plan.max_action=%s allow moves up to %.3f m / %.3f rad, beyond the "
                    "safety per-step limits (%.3f m, %.3f rad): such plans will be rejected; lower "
                    "plan.max_action or raise the limits",
                    list(plan_cfg.max_action),
                    move,
                    turn,
                    sc.max_translation_per_step,
                    sc.max_rotation_per_step,
                )
        self.default_goal = None if goal is None else self.encode_goal(goal)

    # -------------------------------------------------------------- encoding
    @torch.no_grad()
    def encode(
        self, images: dict[str, np.ndarray], state: np.ndarray | None, client_resize: str | None = None
    ) -> dict[str, torch.Tensor]:
        """Observation -> latents ``{view: [P, D]}`` (model space); images resized by the client as
        ``client_resize`` (default ``ServeConfig.client_resize``) are first prepared as in training."""
        if self.privileged and state is None:
            raise RequestError("this (privileged-state) model needs the robot state to encode an observation")
        missing = [v for v in self.views if v not in images]
        if missing and not self.privileged:
            raise RequestError(f"missing camera image(s) for view(s) {missing}")
        how = client_resize or self.cfg.client_resize
        prepared = {
            v: prepare_image(images[v], how, self.data_resize, self.cfg.camera_size, key=v)
            for v in self.views
            if v in images
        }
        batch = {v: channels_first(img)[None].to(self.device) for v, img in prepared.items()}  # [1, 3, H, W]
        states = None if state is None else torch.as_tensor(np.asarray(state, dtype=np.float32))[None].to(self.device)
        z = self.model.encode(batch, states)
        return {v: z[v][0] for v in self.views}  # [P, D]

    def encode_goal(self, goal: Goal) -> dict[str, torch.Tensor]:
        """Goal -> latents (checked for the views the model needs)."""
        if self.privileged and goal.state is None:
            raise RequestError("this (privileged-state) model needs a goal state [7] (state.json / 'goal/state')")
        return self.encode(goal.images, goal.state, goal.client_resize)

    # -------------------------------------------------------------- sessions
    @torch.no_grad()
    def warm_up(self) -> float:
        """Plan one step from zero latents to a zero goal and return its seconds (a learned
        :class:`duetwm.models.world_model.WorldModel`, whose ``num_patches`` and ``enc_dim`` shape the latents).

        A ``torch.compile``'d model compiles every input shape a planning step meets on its first step
        (5-15 s on a CPU, docs/performance.md); warming up at start-up moves that before the first client.
        """
        m = self.model
        zeros = {v: torch.zeros(m.num_patches, m.enc_dim, device=self.device) for v in self.views}
        t0 = time.perf_counter()
        self.make_planner().plan(m, zeros, torch.zeros(7), zeros, torch.Generator().manual_seed(0))
        return time.perf_counter() - t0

    def new_session(self, client: str = "") -> "PolicySession":
        """A fresh per-connection session (own planner, generator, robot model and safety state)."""
        n = next(self._ids)
        return PolicySession(self, client or f"client-{n}", seed=self.cfg.seed + n)

    def metadata(self) -> dict:
        """What a client should send and what it gets back (sent on connect by the openpi server)."""
        cfg = self.cfg
        joint = cfg.action_space != "eef"
        return {
            "image_resolution": list(cfg.image_resolution),
            "needs_wrist_camera": "wrist" in self.views,
            "n_external_cameras": 1 if "side" in self.views else 0,
            "needs_stereo_camera": False,
            "needs_session_id": False,
            "action_space": ACTION_SPACE_NAMES[cfg.action_space],
            "action_dim": 8 if joint else 7,
            "action_chunk": self.chunk,
            "planned_control_steps": min(self.chunk, self.execute * cfg.substeps),
            "max_joint_delta": cfg.max_joint_delta,
            "data": {"resize": self.data_resize},
            "client_resize": cfg.client_resize,
            "camera_size": list(cfg.camera_size),
            "control_hz": cfg.control_hz,
            "plan_dt": cfg.plan_dt,
            "side_image_key": cfg.side_key,
            "wrist_image_key": cfg.wrist_key,
            "goal_keys": ["goal/side_image", "goal/wrist_image"] + (["goal/state"] if self.privileged else []),
            "has_goal": self.default_goal is not None,
            "safety_filter": cfg.safety.enabled,
            "model": self.name,
            "views": list(self.views),
            "server": "duetwm",
        }


def chunk_and_execute(cfg: ServeConfig, plan_cfg) -> tuple[int, int]:
    """``(chunk, execute)``: control-step actions per reply and planned steps they come from.

    Without ``cfg.chunk`` the joint-position and eef spaces return ``execute x substeps`` actions
    (``execute`` = ``cfg.execute`` or the planner's), joint velocities :data:`DROID_VELOCITY_CHUNK`.
    A chunk needs ``ceil(chunk / substeps)`` planned steps, at most the planner's horizon.
    """
    if cfg.chunk is None and cfg.action_space != "joint_velocity":
        execute = min(cfg.execute or plan_cfg.execute, plan_cfg.horizon)
        return execute * cfg.substeps, execute
    chunk = cfg.chunk or DROID_VELOCITY_CHUNK
    return chunk, min(math.ceil(chunk / cfg.substeps), plan_cfg.horizon)


def max_step_of(max_action) -> tuple[float, float]:
    """Largest move (m) and turn (rad) one planning step clipped to ``+-max_action`` can make.

    The turn of an Euler "xyz" action is the angle of the composed rotation, largest at a corner of
    the box (0.543 rad for 0.3 rad per axis, more than the 0.520 rad norm of the Euler vector).
    """
    ma = np.abs(np.asarray(max_action, dtype=np.float64))
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=3))) * ma[3:6]  # [8, 3]
    turn = float(np.linalg.norm(G.matrix_to_axis_angle(G.euler_to_matrix(corners)), axis=-1).max())
    return float(np.linalg.norm(ma[:3])), turn


class PolicySession:
    """One client's planning state. Not thread-safe by design: one request at a time per session."""

    def __init__(self, policy: Policy, client: str, seed: int):
        self.policy = policy
        self.cfg = policy.cfg
        self.client = client
        self.seed = seed
        self.planner = policy.make_planner()
        self.kin = policy.make_kinematics() if policy.make_kinematics is not None else None
        self.filter = SafetyFilter(self.cfg.safety, self.kin)
        self.generator = torch.Generator().manual_seed(seed)
        self.goal = policy.default_goal
        self.episode = 0
        self.step = 0
        self.stopped: str | None = None
        self.prev_plan: torch.Tensor | None = None

    def _log(self, decision: str, reason: str, **extra) -> None:
        self.policy.log.write(
            client=self.client, episode=self.episode, step=self.step, decision=decision, reason=reason, **extra
        )

    def reset(self, goal: Goal | None = None) -> dict:
        """Start a new episode (optionally with a new goal); returns the reply message."""
        if goal is not None:
            self.goal = self.policy.encode_goal(goal)
        self.episode += 1
        self.step = 0
        self.stopped = None
        self.prev_plan = None
        self.filter.reset()
        self._log("reset", "new goal" if goal is not None else "same goal")
        return {"status": "reset", "episode": self.episode, "has_goal": self.goal is not None}

    # -------------------------------------------------------------- helpers
    def _hold(self, q: np.ndarray | None, gripper: float) -> np.ndarray:
        """``chunk`` actions that keep the robot where it is."""
        n, space = self.policy.chunk, self.cfg.action_space
        if space != "eef" and q is None:
            raise RequestError("joint action spaces need 'joint_position' in the observation")
        still = {"joint": q, "joint_velocity": np.zeros(7), "eef": np.zeros(6)}[space]
        return np.tile(np.concatenate([still, [gripper]]), (n, 1))

    def _outputs(
        self, pose0: np.ndarray, targets: np.ndarray, joints: np.ndarray | None, q0: np.ndarray | None
    ) -> np.ndarray:
        grip = np.clip(targets[:, 6:7], 0.0, 1.0)
        if self.cfg.action_space == "joint":
            return np.concatenate([joints, grip], axis=1)  # [N, 8]
        if self.cfg.action_space == "joint_velocity":
            # DROID moves each joint by velocity x max_joint_delta per control step, from where it is;
            # a row beyond +-1 (only without the filter's joint-step limit) is scaled down as DROID does.
            vel = np.diff(np.concatenate([q0[None], joints], axis=0), axis=0) / self.cfg.max_joint_delta  # [N, 7]
            vel /= np.maximum(1.0, np.abs(vel).max(axis=1, keepdims=True))
            return np.concatenate([vel, grip], axis=1)  # [N, 8]
        chain = np.concatenate([pose0[None], targets], axis=0)  # [N+1, 7]
        deltas = G.actions_from_states(chain)  # [N, 7]
        return np.concatenate([deltas[:, :6], grip], axis=1)  # [N, 7]

    def _targets(self, pose0: np.ndarray, executed: np.ndarray) -> np.ndarray:
        """Control-step targets ``[chunk, 7]``: interpolated, cut to the chunk or filled with the last one."""
        targets = interpolate_plan(pose0, executed, self.cfg.substeps)[: self.policy.chunk]  # [<=chunk, 7]
        fill = self.policy.chunk - len(targets)
        return np.concatenate([targets, np.tile(targets[-1:], (fill, 1))]) if fill > 0 else targets

    # -------------------------------------------------------------- inference
    def infer(self, obs: Observation) -> PolicyStep:
        """Plan, filter and return one action chunk for ``obs`` (see the module docstring)."""
        cfg, sc = self.cfg, self.cfg.safety
        if self.goal is None:
            raise RequestError("no goal: the server was started without --goal, send a 'reset' with goal images first")
        if cfg.action_space != "eef" and obs.joints is None:
            raise RequestError(f"the {cfg.action_space} action space needs 'joint_position' [7] in the observation")
        if obs.pose is None and (obs.joints is None or self.kin is None):
            raise RequestError("the observation needs 'cartesian_position' [6] (or joint positions and a robot model)")
        gripper = float(np.clip(obs.gripper, 0.0, 1.0))
        q = obs.joints
        # Pose in the robot model's frame (IK targets) and the state the world model plans from.
        kin_pose = self.kin.fk_state(q, gripper) if (self.kin is not None and q is not None) else None
        state = np.concatenate([obs.pose, [gripper]]) if obs.pose is not None else kin_pose
        pose0 = kin_pose if kin_pose is not None else state
        info: dict[str, Any] = {"episode": self.episode, "step": self.step}
        timing = dict.fromkeys(TIMING_KEYS, 0.0)

        if self.stopped is not None:
            hold = self._hold(q, gripper)
            self._log("stop", "stopped", detail=self.stopped, timing=timing)
            return PolicyStep(
                hold, "stopped", self.stopped, np.tile(pose0, (len(hold), 1)), np.zeros((0, 7)), info, timing
            )

        t0 = time.perf_counter()
        z = self.policy.encode(obs.images, state)
        timing["encode_ms"] = 1000 * (time.perf_counter() - t0)
        E, S = self.policy.execute, cfg.substeps
        attempts = 1 + (sc.replan_attempts if sc.enabled else 0)
        verdict = None
        for attempt in range(attempts):
            t_plan = time.perf_counter()
            init_mean = None
            if self.policy.plan_cfg.warm_start and self.prev_plan is not None and attempt == 0:
                from duetwm.plan.cem import shift_plan

                init_mean = shift_plan(self.prev_plan, E)
            result = self.planner.plan(
                self.policy.model,
                z,
                torch.as_tensor(state, dtype=torch.float32),
                self.goal,
                generator=self.generator,
                init_mean=init_mean,
            )
            plan = result.actions.detach().cpu().double().numpy()  # [H, 7]
            executed = plan[:E]
            targets = self._targets(pose0, executed)  # [chunk, 7]
            t_safety = time.perf_counter()
            verdict = self.filter.check(pose0, targets, q, S, need_joints=cfg.action_space != "eef")
            t_end = time.perf_counter()
            step_timing = {
                "plan_ms": 1000 * (t_safety - t_plan),
                "safety_ms": 1000 * (t_end - t_safety) - verdict.ik_ms,
                "ik_ms": verdict.ik_ms,
            }
            for k, v in step_timing.items():
                timing[k] += v
            self._log(
                "accept" if verdict.safe else "reject",
                verdict.reason,
                detail=verdict.detail,
                attempt=attempt,
                cost=result.cost,
                plan=executed.round(5).tolist(),
                timing={"encode_ms": timing["encode_ms"] if attempt == 0 else 0.0, **step_timing},
            )
            if verdict.safe:
                self.prev_plan = result.actions.detach().cpu()
                break
        info.update(cost=result.cost, attempts=attempt + 1)
        try:
            if verdict.safe:
                self.filter.record(True)
                actions = self._outputs(pose0, targets, verdict.joints, q)
                return PolicyStep(actions, "ok", "ok", targets, executed, info, timing)
            self.prev_plan = None
            hold = self._hold(q, gripper)
            hold_targets = np.tile(pose0, (len(hold), 1))
            if self.filter.record(False):
                self.stopped = (
                    f"{sc.max_consecutive_unsafe} consecutive unsafe planning steps; last: "
                    f"{verdict.reason}: {verdict.detail}"
                )
                self._log("stop", verdict.reason, detail=self.stopped, timing=timing)
                return PolicyStep(hold, "stopped", self.stopped, hold_targets, np.zeros((0, 7)), info, timing)
            self._log(
                "hold",
                verdict.reason,
                detail=verdict.detail,
                consecutive_unsafe=self.filter.consecutive_unsafe,
                timing=timing,
            )
            reason = f"{verdict.reason}: {verdict.detail}"
            return PolicyStep(hold, "hold", reason, hold_targets, np.zeros((0, 7)), info, timing)
        finally:
            self.step += 1


def build_policy(
    checkpoint: str | None = None,
    goal: list[str] | None = None,
    *,
    demo: bool = False,
    serve_cfg=None,
    plan: str = "realtime",
    plan_overrides: dict | None = None,
    device: str = "cpu",
    log_path: str | None = None,
    compile: str | None = None,
):
    """The :class:`Policy` ``duet serve`` runs (and the VLAgents adapter builds from a checkpoint).

    Args:
        checkpoint: run or checkpoint directory (``duetwm.train.checkpoint.load_world_model``).
        goal: goal folder or ``[side, wrist]`` image files (``None``: clients send goals with reset).
        demo: use the analytic world model (privileged state, no images) instead of a checkpoint.
            For testing clients and the protocol only; it cannot see the scene.
        serve_cfg: :class:`~duetwm.serve.config.ServeConfig` (default: defaults).
        plan: planner preset (``configs/plan/NAME.yaml``) whose fields replace the checkpoint's planner
            settings, the rest staying the model's; ``realtime`` (the default) sets only the search size,
            the cheapest that planned as well as the paper's search (docs/performance.md); ``checkpoint``
            keeps the checkpoint's settings.
        plan_overrides: fields replaced after the preset (``samples``, ``iterations``, ...).
        device: torch device.
        log_path: JSON-lines decision log.
        compile: a ``torch.compile`` backend (``inductor``; ``None``: eager) for the model's heads and
            cross-view blocks (:func:`duetwm.models.world_model.compile_rollout`), warmed up by one planning
            step before the policy is returned. Plans equal the eager model's up to float rounding.
    """
    from duetwm.config import plan_preset_fields
    from duetwm.plan.config import PlanConfig

    serve_cfg = serve_cfg or ServeConfig()
    if compile and demo:
        raise DuetError("--compile needs a trained --checkpoint (the --demo analytic model has nothing to compile)")
    if demo:
        from duetwm.plan.analytic import AnalyticWorldModel

        model, plan_cfg, name = AnalyticWorldModel(), PlanConfig(samples=128, topk=16, temperature=0.1), "DEMO analytic"
        data_resize = "squash"
    else:
        if checkpoint is None:
            raise DuetError("--checkpoint RUN is required (or --demo for the analytic test model)")
        from duetwm.train.checkpoint import load_world_model

        model, cfg = load_world_model(checkpoint, device=device, with_encoder=True)
        plan_cfg, name, data_resize = cfg.plan, f"{cfg.name} ({Path(checkpoint).name})", cfg.data.resize
        if compile:
            from duetwm.models.world_model import compile_rollout

            model, name = compile_rollout(model, backend=compile), f"{name}, compiled ({compile})"
    fields = {} if plan == "checkpoint" else dict(plan_preset_fields(plan))
    fields.update({k: v for k, v in (plan_overrides or {}).items() if v is not None})
    plan_cfg = replace(plan_cfg, **fields)
    goal_obj = load_goal(goal, tuple(model.views)) if goal else None
    policy = Policy(
        model,
        plan_cfg,
        serve_cfg,
        goal=goal_obj,
        decision_log=DecisionLog(log_path),
        device=device,
        name=name,
        data_resize=data_resize,
    )
    if compile:
        log.info("compiled the rollout (%s): the warm-up planning step took %.1f s", compile, policy.warm_up())
    return policy
