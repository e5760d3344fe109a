"""Every task, layout and suite of the simulated benchmark, defined once.

Task families (the paper's RoboLab tasks rebuilt on MuJoCo, see docs/benchmark.md):

- ``reach``: a breakfast table with ten semantically distinct objects; one task per object; the goal is
  the end-effector 8 cm above the object's top, gripper pointing down; success within 5 cm within 100
  steps; FPE at the last step.
- ``angled_reach``: four goals relative to the home pose that need a yaw change (two mainly vertical,
  two with coordinated x/y/z motion; clockwise and counter-clockwise); success within 5 cm and 12 deg.
- ``lift``: angled grasp and lift-to-home in three stages (60 steps reach to the grasp pose within
  15 cm / 20 deg, 10 steps grasp, 60 steps back to home within 20 cm while holding the object).

Positions are in the robot base frame unless they say "world". The home pose is ``HOME_STATE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from duetwm.errors import ConfigError
from duetwm.sim.scene import BACKGROUNDS, ObjectSpec

# Robot base in the world (robosuite's Panda on the table arena) and the table top in base frame.
BASE_WORLD = np.array([-0.56, 0.0, 0.912])
TABLE_Z_BASE = 0.8 - 0.912
# Home: 36 cm above the table, gripper pointing straight down, fingers closing along the base y axis.
HOME_STATE = np.array([0.42, 0.0, 0.25, math.pi, 0.0, math.pi / 2, 0.0])
# Safety box for the controlled frame (base frame, metres): targets are clipped into it.
WORKSPACE_LOW = np.array([0.20, -0.45, TABLE_Z_BASE + 0.008])
WORKSPACE_HIGH = np.array([0.80, 0.45, 0.55])
REACH_CLEARANCE = 0.08  # goal height above an object's top for reach tasks


@dataclass(frozen=True)
class StageSpec:
    """One stage of a multi-stage task: name, step budget, tolerances, and what success also needs."""

    name: str
    steps: int
    pos_tol: float
    ori_tol: float | None  # radians; None = position only
    needs_grasp: bool = False  # the target object must be held
    gripper: float = 0.0  # the goal's gripper value (0 open, 1 closed)


@dataclass(frozen=True)
class TaskSpec:
    """A task: scene objects, the target, how its goal pose is built, and the success stages.

    goal: "above_object" (reach), "offset" (angled reach: ``offset`` applied to the home pose with
    ``geometry.apply_action``), "grasp" (lift: grasp pose on the target, then home).
    """

    name: str
    family: str
    instruction: str
    objects: tuple[ObjectSpec, ...]
    target: str | None
    goal: str
    stages: tuple[StageSpec, ...]
    offset: tuple[float, ...] = (0.0,) * 6
    layout: str = "breakfast"

    @property
    def episode_steps(self) -> int:
        return sum(s.steps for s in self.stages)


@dataclass(frozen=True)
class EvalCase:
    """One entry of a suite: which task under which background / layout / side-camera perturbation."""

    task: str
    background: str | None = None
    layout: str | None = None
    camera_seed: int | None = None

    @property
    def name(self) -> str:
        parts = [self.task]
        if self.background is not None:
            parts.append(f"bg={self.background}")
        if self.layout is not None:
            parts.append(f"layout={self.layout}")
        if self.camera_seed is not None:
            parts.append(f"cam={self.camera_seed}")
        return "/".join(parts)


# --------------------------------------------------------------------------- scenes
# The breakfast table: ten semantically distinct objects at nominal world positions (x, y).
BREAKFAST = (
    ("bread", (-0.10, -0.26)),
    ("can", (0.04, -0.28)),
    ("milk", (0.17, -0.20)),
    ("cereal", (0.20, 0.06)),
    ("lemon", (-0.12, 0.12)),
    ("bottle", (0.10, 0.24)),
    ("plate", (-0.08, 0.30)),
    ("apple", (0.00, -0.12)),
    ("butter", (0.06, 0.08)),
    ("cup", (0.20, -0.06)),
)


def breakfast_objects() -> tuple[ObjectSpec, ...]:
    return tuple(ObjectSpec(kind, kind, xy) for kind, xy in BREAKFAST)


# Layouts for the shift suites: the target plus 0-4 distractors; "similar" ones share the target's
# shape or colour. Slots are world (x, y) positions at least 12 cm from the target's position.
LAYOUT_SLOTS = ((0.16, -0.18), (-0.10, 0.20), (0.18, 0.16), (-0.12, -0.20))
LAYOUTS: dict[str, tuple[str, ...]] = {
    "L1": (),
    "L2": ("milk",),
    "L3": ("orange_cube", "milk"),
    "L4": ("orange_cube", "apple", "milk"),
    "L5": ("orange_cube", "apple", "milk", "bread"),
}
SHIFT_TARGET_XY = (0.04, 0.0)


def layout_objects(layout: str, target: ObjectSpec | None) -> tuple[ObjectSpec, ...]:
    """Objects of ``layout`` ("breakfast" or L1..L5) around ``target`` (kept at its own position)."""
    if layout == "breakfast":
        objs = list(breakfast_objects())
        if target is not None and target.name not in {o.name for o in objs}:
            objs.append(target)
        return tuple(objs)
    if layout not in LAYOUTS:
        raise ConfigError(f"unknown layout {layout!r}; known: ['breakfast', {', '.join(map(repr, LAYOUTS))}]")
    objs = [] if target is None else [target]
    used = {o.name for o in objs}
    slots = [s for s in LAYOUT_SLOTS if target is None or math.dist(s, target.xy) >= 0.12]
    for kind, xy in zip(LAYOUTS[layout], slots):
        name = kind if kind not in used else f"{kind}_2"
        objs.append(ObjectSpec(kind, name, xy))
        used.add(name)
    return tuple(objs)


# --------------------------------------------------------------------------- tasks
def _reach_tasks() -> list[TaskSpec]:
    from duetwm.sim.scene import OBJECT_KINDS

    stage = (StageSpec("reach", 100, 0.05, None),)
    out = []
    for kind, _ in BREAKFAST:
        out.append(TaskSpec(f"reach_{kind}", "reach", f"reach above {OBJECT_KINDS[kind]['text']}",
                            breakfast_objects(), kind, "above_object", stage))
    # The shift / camera suites' reach task: a red cube among layout-dependent distractors.
    cube = ObjectSpec("cube", "cube", SHIFT_TARGET_XY)
    out.append(TaskSpec("reach_red_cube", "reach", "reach above the red cube", layout_objects("L3", cube),
                        "cube", "above_object", stage, layout="L3"))
    return out


def _angled_reach_tasks() -> list[TaskSpec]:
    stage = (StageSpec("angled_reach", 100, 0.05, math.radians(12.0)),)
    scenery = layout_objects("L3", ObjectSpec("cube", "cube", SHIFT_TARGET_XY))
    d = math.radians(45.0)
    specs = [
        ("angled_down_cw", "move down and turn the gripper clockwise", (0.0, 0.0, -0.20, 0.0, 0.0, -d)),
        ("angled_down_ccw", "move down and turn the gripper counter-clockwise", (0.0, 0.0, -0.20, 0.0, 0.0, d)),
        ("angled_diag_cw", "move forward-left, down, turning clockwise", (0.12, 0.15, -0.12, 0.0, 0.0, -d)),
        ("angled_diag_ccw", "move back-right, down, turning counter-clockwise", (-0.08, -0.16, -0.10, 0.0, 0.0, d)),
    ]
    return [TaskSpec(n, "angled_reach", t, scenery, None, "offset", stage, offset=o, layout="L3") for n, t, o in specs]


def _lift_tasks() -> list[TaskSpec]:
    stages = (
        StageSpec("angled_reach", 60, 0.15, math.radians(20.0)),
        StageSpec("grasp", 10, 0.15, math.radians(20.0), needs_grasp=True, gripper=1.0),
        StageSpec("lift_to_home", 60, 0.20, None, needs_grasp=True, gripper=1.0),
    )
    specs = [
        ("lift_cube_ccw", "cube", (0.02, -0.10), math.radians(30.0)),
        ("lift_cube_cw", "cube", (0.06, 0.10), math.radians(-30.0)),
        ("lift_block_ccw", "block", (-0.02, 0.06), math.radians(40.0)),
        ("lift_block_cw", "block", (0.08, -0.04), math.radians(-40.0)),
    ]
    from duetwm.sim.scene import OBJECT_KINDS

    out = []
    for name, kind, xy, yaw in specs:
        target = ObjectSpec(kind, kind, xy, yaw=yaw, free=True)
        scenery = (target, ObjectSpec("milk", "milk", (0.18, 0.24)), ObjectSpec("bread", "bread", (-0.12, -0.26)))
        out.append(TaskSpec(name, "lift", f"pick up {OBJECT_KINDS[kind]['text']} and lift it",
                            scenery, kind, "grasp", stages, layout="lift"))
    return out


TASKS: dict[str, TaskSpec] = {t.name: t for t in _reach_tasks() + _angled_reach_tasks() + _lift_tasks()}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


def _suites() -> dict[str, list[EvalCase]]:
    return {
        "reach": [EvalCase(f"reach_{k}") for k, _ in BREAKFAST],
        "angled_reach": [EvalCase(t.name) for t in TASKS.values() if t.family == "angled_reach"],
        "lift": [EvalCase(t.name) for t in TASKS.values() if t.family == "lift"],
        "shifts": [EvalCase("reach_red_cube", bg, lay) for bg in BACKGROUNDS for lay in LAYOUTS],
        "camera": [EvalCase(f"reach_{k}", camera_seed=i + 1) for i, (k, _) in enumerate(BREAKFAST)],
    }


SUITES: dict[str, list[EvalCase]] = _suites()


def get_suite(name: str) -> list[EvalCase]:
    if name not in SUITES:
        raise ConfigError(f"unknown suite {name!r}; known: {sorted(SUITES)}")
    return list(SUITES[name])


def with_layout(task: TaskSpec, layout: str | None) -> tuple[ObjectSpec, ...]:
    """The task's objects, or the objects of ``layout`` around the task's target."""
    if layout is None or layout == task.layout:
        return task.objects
    target = next((o for o in task.objects if o.name == task.target), None)
    return layout_objects(layout, target)
