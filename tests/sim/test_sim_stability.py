"""The simulation never blows up under the collection's and the planners' actions; if MuJoCo still finds a
diverging state, ``step`` raises ``SimulationUnstable`` carrying the step (docs/benchmark.md, "Stability")."""

import pickle

import numpy as np
import pytest

from duetwm.errors import ConfigError, DuetError
from duetwm.sim.collect import close_cached_envs, generate_episode
from duetwm.sim.env import GRIPPER_ARMATURE, SimulationUnstable


@pytest.mark.parametrize("seed", [2, 19])
def test_collection_seeds_that_blew_up_now_complete(seed):
    # Seeds 2 and 19 of `duet collect --episodes 30 --image-size 64` (mixed scene, 60 steps) went unstable
    # at steps 26 and 48 before the gripper linkage had armature. Physics only: rendering does not touch it.
    try:
        ep = generate_episode("mixed", seed, 60, 64, render=False)
    finally:
        close_cached_envs()
    assert not ep.get("failed"), ep.get("reason")
    assert ep["states"].shape == (1 + 60 * 15 // 4, 7) and np.all(np.isfinite(ep["states"]))
    assert "side" not in ep


def test_gripper_armature_survives_reset(breakfast_env):
    env, m = breakfast_env, breakfast_env.model
    dofs = [m.jnt_dofadr[j] for j in range(m.njnt) if m.joint(j).name.startswith("gripper0_")]
    assert len(dofs) == 6
    env.reset(3)
    assert np.all(m.dof_armature[dofs] == GRIPPER_ARMATURE)


def test_divergence_raises_with_the_step_and_needs_a_reset(breakfast_env):
    env = breakfast_env
    env.reset(0)
    env.step(np.zeros(7))
    finger = env.model.joint("gripper0_right_finger_joint").dofadr[0]
    env.data.qfrc_applied[finger] = 1e14  # an absurd force: accelerations beyond MuJoCo's limit
    try:
        with pytest.raises(SimulationUnstable) as exc:
            env.step(np.zeros(7))
    finally:
        env.data.qfrc_applied[:] = 0
    e = exc.value
    assert isinstance(e, DuetError) and e.step == 2 and e.task == env.task.name and e.seed == 0
    assert "step 2" in str(e) and "QACC" in e.detail
    again = pickle.loads(pickle.dumps(e))  # crosses worker processes intact
    assert (again.step, again.task, again.seed, again.detail) == (e.step, e.task, e.seed, e.detail)
    with pytest.raises(ConfigError, match="reset"):
        env.step(np.zeros(7))
    env.reset(0)
    _, info = env.step(np.zeros(7))
    assert info["step"] == 1
