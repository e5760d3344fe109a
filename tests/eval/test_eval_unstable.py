"""A run whose simulation blows up is a failure of that run: recorded, counted, kept out of FPE."""

from types import SimpleNamespace

import numpy as np

from duetwm.errors import SimulationUnstable
from duetwm.eval import tables
from duetwm.plan.mpc import ZeroPolicy, run_episode


class BlowsUp:
    """An environment that succeeds at every step but raises SimulationUnstable in step ``at``."""

    episode_steps = 10
    stage = SimpleNamespace(name="reach")

    def episode_summary(self):
        return {"success": self.n >= 1, "stages": [{"stage": "reach", "success": self.n >= 1}]}

    def __init__(self, at):
        self.at, self.n = at, 0

    def _obs(self):
        return {"state": np.array([0.4, 0.0, 0.2, np.pi, 0.0, 0.0, 0.0])}

    def reset(self, seed):
        self.n = 0
        return self._obs()

    def goal_observation(self):
        return self._obs()

    def step(self, action):
        self.n += 1
        if self.n == self.at:
            raise SimulationUnstable(self.n, "fake", 0, "test")
        return self._obs(), {"success": True}


def test_unstable_step_ends_the_episode_as_a_failure():
    rec = run_episode(BlowsUp(at=4), ZeroPolicy(), seed=0)
    assert rec["unstable_step"] == 4 and rec["steps"] == 3 and rec["success"] is False
    ok = run_episode(BlowsUp(at=99), ZeroPolicy(), seed=0)
    assert ok["unstable_step"] is None and ok["success"] is True and ok["steps"] == 10


def test_tables_count_unstable_runs_as_failures_and_leave_them_out_of_fpe():
    recs = [
        {
            "task": "t",
            "run": 0,
            "success": True,
            "final_position_error": 0.02,
            "final_orientation_error": 1.0,
            "unstable_step": None,
        },
        {
            "task": "t",
            "run": 1,
            "success": False,
            "final_position_error": 3.0,
            "final_orientation_error": 90.0,
            "unstable_step": 7,
        },
    ]
    m = tables.summarize(recs)
    assert m["runs"] == 2 and m["sr"] == 50.0 and m["unstable"] == 1
    assert m["fpe_mean"] == 2.0 and m["fae_mean"] == 1.0  # only the stable run (2 cm, 1 deg)
    res = tables.aggregate({"DUET": recs})
    assert res["entries"]["DUET"]["unstable_runs"] == ["t run 1 (step 7)"]
    assert "t run 1 (step 7)" in tables.markdown_tables(res)
