"""The robosuite scene: a Panda with a Robotiq 2F-85 at a table, objects, backgrounds and the side camera.

``DuetScene`` is a small robosuite ``ManipulationEnv`` subclass that only builds the MJCF model (arena,
robot, objects, cameras) and resets the robot to the home configuration; stepping, rendering and task
logic live in :mod:`duetwm.sim.env`. Objects are either *fixed* (welded to the world, moved between
episodes through ``model.body_pos``: cheap and they never roll away) or *free* (a free joint; the
objects the gripper must pick up).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from duetwm.errors import ConfigError, require

# World-frame geometry of the scene (robosuite's table arena; metres).
TABLE_FULL_SIZE = (0.8, 1.0, 0.05)
TABLE_TOP_Z = 0.8


@dataclass(frozen=True)
class ObjectSpec:
    """One object on the table.

    kind: catalogue entry (see :data:`OBJECT_KINDS`); name: unique name in the scene; xy: nominal
    world position on the table (metres); yaw: rotation about z (radians); free: give it a free joint
    (graspable) instead of welding it to the world; tint: RGBA multiplier of its colour/material.
    """

    kind: str
    name: str
    xy: tuple[float, float]
    yaw: float = 0.0
    free: bool = False
    tint: tuple[float, float, float, float] | None = None


# kind -> description used in task prompts and builder info. "xml" kinds load robosuite's object
# MJCF; the others are robosuite primitives with a colour (size: half extents / radius, half length).
# grasp_symmetry: yaw period of a top-down grasp across the object's y axis (default pi).
OBJECT_KINDS: dict[str, dict] = {
    "bread": dict(text="the bread", xml="objects/bread.xml"),
    "can": dict(text="the soda can", xml="objects/can.xml"),
    "milk": dict(text="the milk carton", xml="objects/milk.xml"),
    "cereal": dict(text="the cereal box", xml="objects/cereal.xml"),
    "lemon": dict(text="the lemon", xml="objects/lemon.xml"),
    "bottle": dict(text="the bottle", xml="objects/bottle.xml"),
    "plate": dict(text="the plate", xml="objects/plate-with-hole.xml"),
    "apple": dict(text="the red apple", prim="ball", size=(0.035,), rgba=(0.75, 0.08, 0.08, 1)),
    "butter": dict(text="the butter", prim="box", size=(0.045, 0.03, 0.018), rgba=(0.98, 0.9, 0.45, 1)),
    "cup": dict(text="the blue cup", prim="cylinder", size=(0.035, 0.045), rgba=(0.15, 0.3, 0.8, 1)),
    "cube": dict(
        text="the red cube", prim="box", size=(0.022, 0.022, 0.022), rgba=(0.85, 0.1, 0.1, 1), grasp_symmetry=np.pi / 2
    ),
    "block": dict(text="the green block", prim="box", size=(0.04, 0.02, 0.022), rgba=(0.1, 0.65, 0.2, 1)),
    "orange_cube": dict(text="the orange cube", prim="box", size=(0.022, 0.022, 0.022), rgba=(0.95, 0.45, 0.1, 1)),
    "yellow_ball": dict(text="the yellow ball", prim="ball", size=(0.033,), rgba=(0.95, 0.85, 0.15, 1)),
}


@dataclass(frozen=True)
class Background:
    """Textures of floor, walls and table (robosuite texture file names, or ``rgb:r,g,b`` flat colours)."""

    floor: str
    walls: str
    table: str


BACKGROUNDS: dict[str, Background] = {
    "default": Background("light-gray-floor-tile.png", "light-gray-plaster.png", "ceramic.png"),
    "wood": Background("wood-tiles.png", "cream-plaster.png", "light-wood.png"),
    "dark": Background("dark-wood.png", "gray-plaster.png", "gray-felt.png"),
    "brick": Background("wood-varnished-panels.png", "white-bricks.png", "red-wood.png"),
    "flat": Background("rgb:0.35,0.45,0.35", "rgb:0.75,0.6,0.7", "rgb:0.85,0.85,0.8"),
}


@dataclass
class CameraPose:
    """A fixed camera in the world frame: position ``[3]`` and MuJoCo quaternion ``[w, x, y, z]``."""

    pos: np.ndarray
    quat_wxyz: np.ndarray
    fovy: float = 60.0


def look_at_quat_wxyz(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion ``[w, x, y, z]`` for a camera at ``eye`` looking at ``target``.

    MuJoCo cameras look along their -z axis with +y up.
    """
    from duetwm import geometry as G

    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    z = -fwd
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = G.matrix_to_quat(np.stack([x, y, z], axis=1))  # xyzw
    return np.array([q[3], q[0], q[1], q[2]])


# Like DROID's right exterior camera: on a stand at the robot's right (-y) side of the table, 55 cm
# above the table top, looking diagonally across the workspace towards the arm, so the whole arm, the
# gripper and the objects are in view (a camera that barely sees the arm is useless for planning).
SIDE_CAMERA_EYE = np.array([0.30, -0.90, 1.35])
SIDE_CAMERA_TARGET = np.array([-0.20, 0.0, 1.0])
SIDE_CAMERA = CameraPose(SIDE_CAMERA_EYE, look_at_quat_wxyz(SIDE_CAMERA_EYE, SIDE_CAMERA_TARGET), fovy=60.0)


def _texture_file(name: str) -> str:
    import robosuite

    path = os.path.join(os.path.dirname(robosuite.__file__), "models", "assets", "textures", name)
    if not os.path.isfile(path):
        raise ConfigError(f"background texture {name!r} not found in robosuite's textures ({path})")
    return path


def _make_object(spec: ObjectSpec):
    """A robosuite ``MujocoObject`` for ``spec`` (free joint or welded)."""
    from robosuite.models.objects import BallObject, BoxObject, CylinderObject, MujocoXMLObject
    from robosuite.utils.mjcf_utils import xml_path_completion

    if spec.kind not in OBJECT_KINDS:
        raise ConfigError(f"unknown object kind {spec.kind!r}; known: {sorted(OBJECT_KINDS)}")
    info = OBJECT_KINDS[spec.kind]
    joints = [dict(type="free", damping="0.0005")] if spec.free else None
    if "xml" in info:
        return MujocoXMLObject(
            xml_path_completion(info["xml"]),
            name=spec.name,
            joints=joints,
            obj_type="all",
            duplicate_collision_geoms=True,
        )
    cls = {"ball": BallObject, "box": BoxObject, "cylinder": CylinderObject}[info["prim"]]
    rgba = np.array(info["rgba"]) * (np.array(spec.tint) if spec.tint is not None else 1.0)
    kw = dict(name=spec.name, size=list(info["size"]), rgba=list(np.clip(rgba, 0, 1)), obj_type="all")
    if spec.free:
        kw.update(density=300.0, friction=[1.5, 0.01, 0.001], solref=[0.01, 1.0])
    else:
        kw["joints"] = None
    return cls(**kw)


def build_scene_class():
    """Create the ``DuetScene`` class lazily (importing robosuite takes ~2 s; keep it out of import time)."""
    require("robosuite", "sim", "the simulator")
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.tasks import ManipulationTask

    class DuetScene(ManipulationEnv):
        """Table, robot, objects and cameras; no reward, the task logic lives in ``duetwm.sim.env``."""

        def __init__(self, objects: list[ObjectSpec], background: Background, side_camera: CameraPose, home_q, **kw):
            self.object_specs = list(objects)
            self.background = background
            self.side_camera = side_camera
            self.home_q = np.asarray(home_q, dtype=np.float64)
            self.objects = {}
            super().__init__(**kw)

        def reward(self, action=None):
            return 0.0

        def _load_model(self):
            super()._load_model()
            robot = self.robots[0]
            robot.robot_model.set_base_xpos(robot.robot_model.base_xpos_offset["table"](TABLE_FULL_SIZE[0]))
            arena = TableArena(
                table_full_size=TABLE_FULL_SIZE, table_friction=(1.0, 0.005, 0.0001), table_offset=(0, 0, TABLE_TOP_Z)
            )
            arena.set_origin([0, 0, 0])
            self._apply_background(arena)
            arena.set_camera(
                "side",
                self.side_camera.pos,
                self.side_camera.quat_wxyz,
                camera_attribs={"fovy": f"{self.side_camera.fovy:.3f}"},
            )
            objs = []
            for spec in self.object_specs:
                obj = _make_object(spec)
                if not spec.free:
                    body = obj.get_obj()
                    z = TABLE_TOP_Z - obj.bottom_offset[2] + 0.001
                    body.set("pos", f"{spec.xy[0]} {spec.xy[1]} {z}")
                    body.set("quat", f"{np.cos(spec.yaw / 2)} 0 0 {np.sin(spec.yaw / 2)}")
                self.objects[spec.name] = obj
                objs.append(obj)
            self.model = ManipulationTask(
                mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=objs or None
            )

        def _apply_background(self, arena):
            textures = {
                "texplane": self.background.floor,
                "tex-light-gray-plaster": self.background.walls,
                "tex-ceramic": self.background.table,
            }
            for tex in arena.asset.findall("texture"):
                name = tex.get("name")
                if name not in textures:
                    continue
                value = textures[name]
                if value.startswith("rgb:"):
                    rgb = value[4:].replace(",", " ")
                    for attr in ("file",):
                        tex.attrib.pop(attr, None)
                    tex.set("builtin", "flat")
                    tex.set("rgb1", rgb)
                    tex.set("rgb2", rgb)
                    tex.set("width", "64")
                    tex.set("height", "64")
                    if tex.get("type") == "cube":
                        tex.set("type", "cube")
                else:
                    tex.set("file", _texture_file(value))

        def _reset_internal(self):
            for robot in self.robots:
                robot.init_qpos = self.home_q.copy()
            super()._reset_internal()

    return DuetScene
