"""Metric definitions: errors, per-step success, stage tracking and aggregation."""

import math

import numpy as np
import pytest

from duetwm import geometry as G
from duetwm.core import pose_errors
from duetwm.sim.metrics import StageTracker, aggregate, within


def _state(p, euler, g=0.0):
    return np.array([*p, *euler, g], dtype=np.float64)


def test_pose_errors_position_and_orientation():
    a = _state([0.1, 0.2, 0.3], [math.pi, 0.0, 0.5])
    b = _state([0.1, 0.2 + 0.03, 0.3 + 0.04], [math.pi, 0.0, 0.5 + math.radians(20)])
    pe, oe = pose_errors(a, b)
    assert pe == pytest.approx(0.05, abs=1e-12)
    assert math.degrees(oe) == pytest.approx(20.0, abs=1e-6)


def test_orientation_error_is_wrap_and_sign_safe():
    # roll +pi and -pi are the same orientation; a quaternion and its negative too
    pe, oe = pose_errors(_state([0, 0, 0], [math.pi, 0, 0]), _state([0, 0, 0], [-math.pi, 0, 0]))
    assert pe == 0 and oe == pytest.approx(0.0, abs=1e-6)
    q = G.euler_to_quat(np.array([0.3, -0.2, 1.0]))
    assert float(G.orientation_error(q, -q)) == pytest.approx(0.0, abs=1e-6)
    # 2 acos(|q_e . q_g|) by hand
    qg = G.euler_to_quat(np.array([0.3, -0.2, 1.4]))
    assert pose_errors(_state([0, 0, 0], [0.3, -0.2, 1.0]), _state([0, 0, 0], [0.3, -0.2, 1.4]))[1] == pytest.approx(
        2 * math.acos(abs(float(np.dot(q, qg)))), abs=1e-9
    )


def test_within_thresholds_inclusive_and_position_only():
    assert within(0.05, 3.0, 0.05, None)
    assert not within(0.0501, 0.0, 0.05, None)
    assert within(0.01, math.radians(12), 0.05, math.radians(12))
    assert not within(0.01, math.radians(12.1), 0.05, math.radians(12))


def test_stage_tracker_success_any_step_fpe_last_step():
    t = StageTracker("reach", steps=4, pos_tol=0.05, ori_tol=None)
    for pe in (0.3, 0.04, 0.2, 0.1):
        t.update(pe, 0.0)
    s = t.summary()
    assert s["success"] and s["success_step"] == 2
    assert s["fpe"] == pytest.approx(0.1) and s["min_pos_error"] == pytest.approx(0.04)
    assert t.done


def test_stage_tracker_needs_grasp():
    t = StageTracker("lift", steps=3, pos_tol=0.2, ori_tol=None, needs_grasp=True)
    assert not t.update(0.01, 0.0, grasped=False)
    assert t.update(0.01, 0.0, grasped=True)
    assert t.success_step == 2


def test_aggregate_rates_and_errors():
    def ep(ok1, ok2, fpe, fae):
        return {
            "stages": [
                {"stage": "a", "success": ok1, "fpe": 1.0, "fae": 0.0},
                {"stage": "b", "success": ok2, "fpe": fpe, "fae": fae},
            ]
        }

    agg = aggregate([ep(True, True, 0.02, math.radians(10)), ep(True, False, 0.10, math.radians(30))])
    assert agg["episodes"] == 2
    assert agg["success/a"] == 1.0 and agg["success/b"] == 0.5 and agg["success"] == 0.5
    assert agg["fpe_mean"] == pytest.approx(0.06) and agg["fae_mean_deg"] == pytest.approx(20.0)
    assert aggregate([]) == {"episodes": 0}
