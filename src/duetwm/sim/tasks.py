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


# The parts of a case name after its task, in order: (prefix in the name, EvalCase field).
_CASE_PARTS = (("bg", "background"), ("layout", "layout"), ("cam", "camera_seed"))


@dataclass(frozen=True)
class EvalCase:
    """One entry of a suite: which task under which background / layout / side-camera perturbation."""

    task: str
    background: str | None = None
    layout: str | None = None
    camera_seed: int | None = None

    @property
    def name(self) -> str:
        """``reach_milk/bg=wood/layout=L2``: the task, then each part that is set."""
        parts = [f"{key}={getattr(self, f)}" for key, f in _CASE_PARTS if getattr(self, f) is not None]
        return "/".join([self.task, *parts])

    @classmethod
    def from_name(cls, name: str) -> EvalCase:
        """The case a :attr:`name` names (``reach_milk/bg=wood/layout=L2`` -> task, background, layout)."""
        task, *parts = name.split("/")
        keys = dict(_CASE_PARTS)
        fields: dict = {}
        for part in parts:
            k, _, v = part.partition("=")
            if k not in keys:
                raise ConfigError(f"suite case {name!r}: unknown part {part!r} (expected bg=, layout=, cam=)")
            fields[keys[k]] = int(v) if k == "cam" else v
        return cls(task, **fields)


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


# Layouts for the shift suites: the target plus 0-4 objects; "similar" stands for a distractor that
# looks like the target (a recoloured copy of a primitive, another instance of a textured object).
# Slots are world (x, y) positions; those closer than 12 cm to the target are skipped.
LAYOUT_SLOTS = ((0.16, -0.18), (-0.10, 0.22), (0.18, 0.16), (-0.12, -0.24), (0.06, 0.28), (0.08, -0.30))
LAYOUTS: dict[str, tuple[str, ...]] = {
    "L1": (),
    "L2": ("milk",),
    "L3": ("similar", "milk"),
    "L4": ("similar", "apple", "milk"),
    "L5": ("similar", "similar", "milk", "bread"),
}
SIMILAR_TINTS = ((0.55, 0.75, 1.6, 1.0), (1.4, 1.2, 0.5, 1.0))


def layout_objects(layout: str, target: ObjectSpec | None) -> tuple[ObjectSpec, ...]:
    """Objects of ``layout`` ("breakfast" or L1..L5) around ``target`` (kept at its own position)."""
    from duetwm.sim.scene import OBJECT_KINDS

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
    n_similar = 0
    for kind, xy in zip(LAYOUTS[layout], slots):
        tint = None
        if kind == "similar":
            kind = target.kind if target is not None else "cube"
            if "prim" in OBJECT_KINDS[kind]:
                tint = SIMILAR_TINTS[n_similar % len(SIMILAR_TINTS)]
            n_similar += 1
        name, i = kind, 2
        while name in used:
            name, i = f"{kind}_{i}", i + 1
        objs.append(ObjectSpec(kind, name, xy, tint=tint))
        used.add(name)
    return tuple(objs)


# --------------------------------------------------------------------------- tasks
def _reach_tasks() -> list[TaskSpec]:
    from duetwm.sim.scene import OBJECT_KINDS

    stage = (StageSpec("reach", 100, 0.05, None),)
    out = []
    for kind, _ in BREAKFAST:
        out.append(
            TaskSpec(
                f"reach_{kind}",
                "reach",
                f"reach above {OBJECT_KINDS[kind]['text']}",
                breakfast_objects(),
                kind,
                "above_object",
                stage,
            )
        )
    return out


def _angled_reach_tasks() -> list[TaskSpec]:
    """Goals relative to home (``offset`` through ``geometry.apply_action``) above a target object whose
    own yaw matches the goal's turn; each task has its own tabletop scene (target + 2 others)."""
    from duetwm.sim.scene import OBJECT_KINDS

    stage = (StageSpec("angled_reach", 100, 0.05, math.radians(12.0)),)
    d = math.radians(45.0)
    specs = [
        ("angled_down_cw", "block", (0.0, 0.0, -0.20, 0.0, 0.0, -d)),
        ("angled_down_ccw", "butter", (0.0, 0.0, -0.20, 0.0, 0.0, d)),
        ("angled_diag_cw", "bread", (0.12, 0.15, -0.12, 0.0, 0.0, -d)),
        ("angled_diag_ccw", "can", (-0.08, -0.16, -0.10, 0.0, 0.0, d)),
    ]
    out = []
    for name, kind, off in specs:
        goal_world = BASE_WORLD[:2] + HOME_STATE[:2] + np.array(off[:2])
        target = ObjectSpec(kind, kind, (float(goal_world[0]), float(goal_world[1])), yaw=off[5])
        turn = "clockwise" if off[5] < 0 else "counter-clockwise"
        text = f"reach over {OBJECT_KINDS[kind]['text']}, turning the gripper {turn}"
        out.append(
            TaskSpec(
                name, "angled_reach", text, layout_objects("L3", target), kind, "offset", stage, offset=off, layout="L3"
            )
        )
    return out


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
        out.append(
            TaskSpec(
                name,
                "lift",
                f"pick up {OBJECT_KINDS[kind]['text']} and lift it",
                scenery,
                kind,
                "grasp",
                stages,
                layout="lift",
            )
        )
    return out


TASKS: dict[str, TaskSpec] = {t.name: t for t in _reach_tasks() + _angled_reach_tasks() + _lift_tasks()}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


ANGLED = ("angled_down_cw", "angled_down_ccw", "angled_diag_cw", "angled_diag_ccw")


def _suites() -> dict[str, list[EvalCase]]:
    return {
        "reach": [EvalCase(f"reach_{k}") for k, _ in BREAKFAST],
        "angled_reach": [EvalCase(t.name) for t in TASKS.values() if t.family == "angled_reach"],
        "lift": [EvalCase(t.name) for t in TASKS.values() if t.family == "lift"],
        # The paper's shift study: the four angled-reach tasks x 5 backgrounds x 5 layouts (100 runs).
        "shifts": [EvalCase(t, bg, lay) for t in ANGLED for bg in BACKGROUNDS for lay in LAYOUTS],
        # Camera-pose shifts on one reach task with 30 matched perturbation seeds (paper: ReachBanana).
        "camera": [EvalCase("reach_lemon", camera_seed=i) for i in range(1, 31)],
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
