"""The per-planning-step limits also hold for a trailing partial planning step (targets % substeps != 0)."""

import numpy as np
import pytest

from duetwm import geometry as G
from duetwm.serve.config import SafetyConfig
from duetwm.serve.safety import SafetyFilter

# Cartesian checks only (no robot model); everything wide open except the per-step limits.
OPEN = dict(workspace_min=(-2, -2, -2), workspace_max=(2, 2, 2), table_height=-2.0)
POSE0 = np.array([0.5, 0.0, 0.4, np.pi, 0.0, 0.0, 0.0])


def _targets(last_move, last_turn=0.0):
    """6 control targets at 4 substeps per planning step: one full step of 4 cm, then a partial step of
    2 targets whose last one moves ``last_move`` metres and turns ``last_turn`` rad beyond the first step."""
    first = [G.apply_action(POSE0, np.array([0.01 * (k + 1), 0, 0, 0, 0, 0, 0])) for k in range(4)]
    end = G.apply_action(first[-1], np.array([last_move, 0, 0, 0, 0, last_turn, 0]))
    mid = G.apply_action(first[-1], np.array([last_move / 2, 0, 0, 0, 0, last_turn / 2, 0]))
    return np.stack(first + [mid, end])


@pytest.mark.parametrize("move, turn, what", [(0.2, 0.0, "moves"), (0.0, 0.9, "turns")])
def test_an_over_limit_last_partial_step_is_rejected(move, turn, what):
    f = SafetyFilter(SafetyConfig(**OPEN, max_translation_per_step=0.1, max_rotation_per_step=0.6))
    v = f.check(POSE0, _targets(move, turn), substeps=4)
    assert not v.safe and v.reason == "step_limit" and "control step 5" in v.detail and what in v.detail
    # within the limits, the same shape of proposal passes
    assert f.check(POSE0, _targets(move / 4, turn / 4), substeps=4).reason == "ok"
