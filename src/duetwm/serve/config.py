"""Configuration of the policy server (``duet serve``) and of its safety filter.

Loadable from YAML with :func:`duetwm.config.from_dict` (``from_dict(ServeConfig, data)``); the
planner's own settings stay in ``PlanConfig`` (taken from the checkpoint, optionally overridden).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

from duetwm.errors import check, check_at_least, check_each, check_positive


@dataclass
class SafetyConfig:
    """The safety filter between planner and robot (on by default). Frame: the robot base, metres/radians.

    Attributes:
        enabled: run the filter. Turning it off is for simulation only; the server logs a warning.
        workspace_min: lower corner ``(x, y, z)`` of the box every target position must stay inside.
        workspace_max: upper corner ``(x, y, z)`` of that box.
        table_height: z of the table top; no target may go below ``table_height + table_margin``.
        table_margin: clearance kept above the table (fingers, objects).
        max_translation_per_step: largest end-effector move per planning step (metres).
        max_rotation_per_step: largest end-effector rotation per planning step (radians).
        max_joint_step: largest change of any joint between consecutive control steps (radians).
        joint_limit_margin: how far inside the model's joint limits every joint target must stay (radians).
        min_manipulability: Yoshikawa manipulability ``sqrt(det(J J^T))`` below which a pose counts as
            near-singular and is rejected.
        check_self_collision: reject joint targets at which the robot model's links or gripper penetrate
            each other or the robot base (contacts inside the gripper are ignored; needs a MuJoCo robot
            model such as ``PandaKinematics``).
        ik_tolerance_pos: largest position error (metres) of an IK solution still accepted as reaching the target.
        ik_tolerance_rot: largest orientation error (radians) of an accepted IK solution.
        replan_attempts: replans (with fresh samples) tried after a rejected proposal before holding.
        max_consecutive_unsafe: planning steps in a row without a safe proposal after which the episode
            stops (the paper: 3).
    """

    enabled: bool = True
    workspace_min: tuple[float, float, float] = (0.15, -0.6, 0.0)
    workspace_max: tuple[float, float, float] = (0.85, 0.6, 0.9)
    table_height: float = 0.0
    table_margin: float = 0.02
    max_translation_per_step: float = 0.12
    max_rotation_per_step: float = 0.6
    max_joint_step: float = 0.15
    joint_limit_margin: float = 0.03
    min_manipulability: float = 0.005
    check_self_collision: bool = True
    ik_tolerance_pos: float = 0.005
    ik_tolerance_rot: float = 0.02
    replan_attempts: int = 1
    max_consecutive_unsafe: int = 3

    def __post_init__(self):
        check(len(self.workspace_min) == 3, "safety.workspace_min", self.workspace_min, "needs 3 values (x, y, z)")
        check(len(self.workspace_max) == 3, "safety.workspace_max", self.workspace_max, "needs 3 values (x, y, z)")
        check(
            all(lo < hi for lo, hi in zip(self.workspace_min, self.workspace_max)),
            "safety.workspace_max",
            self.workspace_max,
            f"must be above safety.workspace_min={self.workspace_min} on every axis",
        )
        floats = [f.name for f in fields(self) if f.type == "float"]  # lengths and angles
        check_each(self, "safety", floats, math.isfinite, "must be finite")
        check_positive(self, "safety", "max_translation_per_step", "max_rotation_per_step", "max_joint_step")
        check_positive(self, "safety", "ik_tolerance_pos", "ik_tolerance_rot")
        check_at_least(self, "safety", 0, "table_margin", "joint_limit_margin", "min_manipulability", "replan_attempts")
        check_at_least(self, "safety", 1, "max_consecutive_unsafe")


@dataclass
class ServeConfig:
    """How observations come in and actions go out.

    Attributes:
        action_space: ``joint`` = joint position targets (7) + gripper, what RoboArena clients execute
            (DROID ``RobotEnv(action_space="joint_position")``); ``joint_velocity`` = DROID's normalised
            joint velocities (7; joint delta per control step = velocity x ``max_joint_delta``) +
            gripper position, what openpi's DROID example client executes; ``eef`` = end-effector deltas
            ``[dx, dy, dz, droll, dpitch, dyaw]`` per control step (duetwm's own convention, no DROID
            action space) + absolute gripper target.
        chunk: control-step actions per reply; ``None`` = 10 for ``joint_velocity`` (the length
            openpi's DROID client asserts), else ``execute`` x ``substeps``. The server plans
            ``ceil(chunk / substeps)`` steps ahead (at most the planner's horizon); control steps beyond
            the planned ones repeat the last target (zero velocity).
        max_joint_delta: joint change (radians) per control step of a unit joint velocity (DROID's
            ``relative_max_joint_delta``, 0.2 for every joint).
        control_hz: rate at which the client executes the returned actions (DROID: 15 Hz).
        plan_dt: duration of one planning step (the world model's frame interval; 4 fps -> 0.25 s).
        execute: planned steps returned per request (each becomes ``substeps`` control steps);
            ``None`` = the planner config's ``execute``.
        side_key: observation key of the side (exterior) camera image.
        wrist_key: observation key of the wrist camera image.
        image_resolution: ``(height, width)`` the client is asked to resize images to (metadata only;
            any size within ``[min_image_side, max_image_side]`` is accepted, the encoder resizes).
        client_resize: how the client resized its camera frames to ``image_resolution``, undone
            before the model's own resize (``data.resize`` of its training config): ``pad``
            (letterboxed, openpi-client's ``resize_with_pad``: the black bands are cut off), ``squash``
            (stretched, RoboArena's client) or ``none`` (frames arrive at the camera's aspect ratio).
        camera_size: ``(height, width)`` of the robot's camera frames before the client resized them
            (DROID's ZED cameras: 720 x 1280); gives the aspect ratio ``pad`` / ``squash`` undo.
        min_image_side: smallest accepted image height/width.
        max_image_side: largest accepted image height/width.
        max_message_bytes: largest accepted request (websocket frame) in bytes.
        max_connections: clients served at once; further ones get a "busy" error frame and are closed.
        planning_threads: planning requests run at once (thread pool off the event loop).
        seed: base seed of the per-connection planner generators.
        safety: the safety filter.
    """

    action_space: Literal["joint", "joint_velocity", "eef"] = "joint"
    chunk: int | None = None
    max_joint_delta: float = 0.2
    control_hz: float = 15.0
    plan_dt: float = 0.25
    execute: int | None = None
    side_key: str = "observation/exterior_image_1_left"
    wrist_key: str = "observation/wrist_image_left"
    image_resolution: tuple[int, int] = (224, 224)
    client_resize: Literal["none", "pad", "squash"] = "none"
    camera_size: tuple[int, int] = (720, 1280)
    min_image_side: int = 16
    max_image_side: int = 1280
    max_message_bytes: int = 16 * 1024 * 1024
    max_connections: int = 8
    planning_threads: int = 2
    seed: int = 0
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self):
        check(
            self.control_hz > 0 and math.isfinite(self.control_hz), "serve.control_hz", self.control_hz, "must be > 0"
        )
        check(self.plan_dt > 0 and math.isfinite(self.plan_dt), "serve.plan_dt", self.plan_dt, "must be > 0")
        check(self.execute is None or self.execute >= 1, "serve.execute", self.execute, "must be >= 1 or null")
        check(self.chunk is None or self.chunk >= 1, "serve.chunk", self.chunk, "must be >= 1 or null")
        check(self.max_joint_delta > 0, "serve.max_joint_delta", self.max_joint_delta, "must be > 0")
        check(bool(self.side_key), "serve.side_key", self.side_key, "must be a non-empty string")
        check(
            bool(self.wrist_key) and self.wrist_key != self.side_key,
            "serve.wrist_key",
            self.wrist_key,
            "must be non-empty and differ from serve.side_key",
        )
        check(
            len(self.image_resolution) == 2 and all(v >= 1 for v in self.image_resolution),
            "serve.image_resolution",
            self.image_resolution,
            "needs two positive values (height, width)",
        )
        check(
            len(self.camera_size) == 2 and all(v >= 1 for v in self.camera_size),
            "serve.camera_size",
            self.camera_size,
            "needs two positive values (height, width)",
        )
        check(self.min_image_side >= 1, "serve.min_image_side", self.min_image_side, "must be >= 1")
        check(
            self.max_image_side >= self.min_image_side,
            "serve.max_image_side",
            self.max_image_side,
            f"must be >= serve.min_image_side={self.min_image_side}",
        )
        check(self.max_message_bytes >= 1024, "serve.max_message_bytes", self.max_message_bytes, "must be >= 1024")
        check(self.max_connections >= 1, "serve.max_connections", self.max_connections, "must be >= 1")
        check(self.planning_threads >= 1, "serve.planning_threads", self.planning_threads, "must be >= 1")

    @property
    def substeps(self) -> int:
        """Control steps per planning step: ``round(plan_dt * control_hz)`` (0.25 s at 15 Hz -> 4)."""
        return max(1, round(self.plan_dt * self.control_hz))
