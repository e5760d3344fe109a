"""Task registry, suites, layouts, backgrounds and side-camera perturbations."""

import math

import numpy as np
import pytest

from duetwm import geometry as G
from duetwm.errors import ConfigError
from duetwm.sim import shifts, tasks
from duetwm.sim.scene import BACKGROUNDS, SIDE_CAMERA


def test_task_families_and_budgets():
    fam = {}
    for t in tasks.TASKS.values():
        fam.setdefault(t.family, []).append(t)
    assert len(tasks.get_suite("reach")) == 10
    assert len({c.task for c in tasks.get_suite("reach")}) == 10
    assert len(fam["angled_reach"]) == 4 and len(fam["lift"]) == 4
    for t in fam["angled_reach"]:
        assert t.episode_steps == 100 and t.stages[0].pos_tol == 0.05
        assert math.degrees(t.stages[0].ori_tol) == pytest.approx(12.0)
    lift = fam["lift"][0]
    assert [s.steps for s in lift.stages] == [60, 10, 60]
    assert lift.stages[0].pos_tol == 0.15 and math.degrees(lift.stages[0].ori_tol) == pytest.approx(20.0)
    assert lift.stages[2].pos_tol == 0.20 and lift.stages[2].needs_grasp
    # two angled tasks turn clockwise, two counter-clockwise
    yaws = sorted(np.sign(t.offset[5]) for t in fam["angled_reach"])
    assert yaws == [-1, -1, 1, 1]


def test_reach_objects_are_distinct():
    kinds = [o.kind for o in tasks.breakfast_objects()]
    assert len(kinds) == 10 and len(set(kinds)) == 10
    xy = np.array([o.xy for o in tasks.breakfast_objects()])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(10)
    assert d.min() > 0.1  # well separated, so each target is unambiguous


def test_layouts_one_to_five_objects_with_similar_distractors():
    task = tasks.get_task("angled_down_cw")
    tgt = next(o for o in task.objects if o.name == task.target)
    counts = [len(tasks.layout_objects(f"L{i}", tgt)) for i in range(1, 6)]
    assert counts == [1, 2, 3, 4, 5]
    l5 = tasks.layout_objects("L5", tgt)
    similar = [o for o in l5[1:] if o.kind == tgt.kind]
    assert len(similar) == 2 and all(o.tint is not None for o in similar)  # recoloured copies of the target
    assert len({o.name for o in l5}) == 5
    for i in range(1, 6):
        for o in tasks.layout_objects(f"L{i}", tgt)[1:]:
            assert math.dist(o.xy, tgt.xy) >= 0.12
    with pytest.raises(ConfigError, match="layout"):
        tasks.layout_objects("L9", tgt)


def test_angled_targets_lie_under_their_goals():
    for name in tasks.ANGLED:
        t = tasks.get_task(name)
        tgt = next(o for o in t.objects if o.name == t.target)
        goal_xy = tasks.BASE_WORLD[:2] + tasks.HOME_STATE[:2] + np.array(t.offset[:2])
        assert np.allclose(tgt.xy, goal_xy)


def test_suites_cover_shifts_and_camera():
    shift = tasks.get_suite("shifts")
    assert len(shift) == 100 and len({(c.task, c.background, c.layout) for c in shift}) == 100
    cam = tasks.get_suite("camera")
    assert len(cam) == 30 and len({c.camera_seed for c in cam}) == 30
    with pytest.raises(ConfigError, match="suite"):
        tasks.get_suite("nope")
    with pytest.raises(ConfigError, match="task"):
        tasks.get_task("nope")


def test_backgrounds_by_name_and_seed():
    assert len(BACKGROUNDS) == 5
    assert shifts.get_background("wood") is BACKGROUNDS["wood"]
    assert shifts.get_background(7) == shifts.get_background(2)
    assert {shifts.get_background(i) for i in range(5)} == set(BACKGROUNDS.values())
    with pytest.raises(ConfigError, match="background"):
        shifts.get_background("neon")


def test_camera_perturbation_bounds_and_determinism():
    for seed in range(200):
        dpos, drot = shifts.camera_perturbation(seed)
        assert np.all(np.abs(dpos[:2]) <= 0.20) and abs(dpos[2]) <= 0.10
        assert np.all(np.abs(drot) <= math.radians(11.5) + 1e-12)
    a, b = shifts.camera_perturbation(5), shifts.camera_perturbation(5)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.allclose(shifts.camera_perturbation(5)[0], shifts.camera_perturbation(6)[0])
    pose = shifts.perturb_camera(SIDE_CAMERA, 5)
    assert np.allclose(pose.pos - SIDE_CAMERA.pos, a[0])
    w, x, y, z = SIDE_CAMERA.quat_wxyz
    w2, x2, y2, z2 = pose.quat_wxyz
    rel = G.quat_to_matrix(np.array([x, y, z, w])).T @ G.quat_to_matrix(np.array([x2, y2, z2, w2]))
    assert np.allclose(G.matrix_to_euler(rel), a[1], atol=1e-9)
    assert shifts.perturb_camera(SIDE_CAMERA, None) is SIDE_CAMERA
