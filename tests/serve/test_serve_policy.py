"""The protocol-agnostic policy core: outputs match the planned targets, goals are encoded once."""

import numpy as np
import pytest
import torch
from serve_helpers import IMAGE, analytic_policy, home_state, write_goal_dir, write_tiny_checkpoint

from duetwm import geometry as G
from duetwm.plan.config import PlanConfig
from duetwm.serve.config import SafetyConfig, ServeConfig
from duetwm.serve.policy import Goal, Observation, Policy, RequestError, build_policy
from duetwm.sim.kinematics import HOME_Q, PandaKinematics


def _goal():
    return home_state() + np.array([0.06, -0.04, 0.05, 0, 0, 0.2, 0])


def test_joint_targets_reach_the_interpolated_poses():
    session = analytic_policy(_goal(), samples=48).new_session()
    step = session.infer(Observation({}, HOME_Q.copy(), 0.0, None))
    assert step.status == "ok" and step.actions.shape == (4, 8) and step.targets.shape == (4, 7)
    kin = PandaKinematics()
    for row, target in zip(step.actions, step.targets):
        assert np.linalg.norm(kin.fk_state(row[:7])[:3] - target[:3]) < 1e-3
        assert row[7] == pytest.approx(np.clip(target[6], 0, 1))
    # The chunk ends on the planned state and moves towards the goal.
    end = G.apply_action(kin.fk_state(HOME_Q), step.plan[0])
    np.testing.assert_allclose(step.targets[-1], end, atol=1e-9)
    assert np.linalg.norm(end[:3] - _goal()[:3]) < np.linalg.norm(home_state()[:3] - _goal()[:3])


def test_eef_deltas_chain_to_the_targets():
    policy = analytic_policy(_goal(), samples=48, action_space="eef")
    assert policy.metadata()["action_space"] == "duetwm_eef_delta" and policy.metadata()["action_dim"] == 7
    s0 = home_state()
    step = policy.new_session().infer(Observation({}, None, 0.0, s0[:6].copy()))  # pose only, no joints
    assert step.status == "ok" and step.actions.shape == (4, 7)
    chained = G.rollout_states(
        np.concatenate([s0[:6], [0.0]]), np.concatenate([step.actions[:, :6], np.zeros((4, 1))], 1)
    )
    np.testing.assert_allclose(chained[:, :6], step.targets[:, :6], atol=1e-9)


def test_learned_model_encodes_the_goal_once(tmp_path):
    from duetwm.train.checkpoint import load_world_model

    model, cfg = load_world_model(write_tiny_checkpoint(tmp_path / "run"))
    calls = []
    encode = model.encode

    def counting_encode(images, states=None):
        calls.append({v: tuple(x.shape) for v, x in images.items()})
        return encode(images, states)

    model.encode = counting_encode
    rng = np.random.default_rng(0)
    img = lambda: rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8)  # noqa: E731
    policy = Policy(
        model, cfg.plan, ServeConfig(safety=SafetyConfig(enabled=False)), goal=Goal({"side": img(), "wrist": img()})
    )
    assert len(calls) == 1  # the goal, at start
    session = policy.new_session()
    for _ in range(3):
        step = session.infer(Observation({"side": img(), "wrist": img()}, HOME_Q.copy(), 0.0, None))
        assert step.actions.shape == (4, 8)
    assert len(calls) == 4  # one per inference: only the current observation
    assert calls[1] == {"side": (1, 3, IMAGE, IMAGE), "wrist": (1, 3, IMAGE, IMAGE)}
    with pytest.raises(RequestError, match="wrist"):
        session.infer(Observation({"side": img()}, HOME_Q.copy(), 0.0, None))


@pytest.mark.slow
def test_compiled_policy_compiles_at_start_up_and_plans_as_the_eager_one(tmp_path):
    """``duet serve --compile``: the warm-up step traces every shape a planning step meets, so the first
    request compiles nothing; the compiled policy's plans are the eager one's (the ``eager`` backend traces
    the graphs without compiling them, which keeps the test fast; inductor is timed in benchmarks/)."""
    from torch._dynamo.utils import counters

    run, goal = str(write_tiny_checkpoint(tmp_path / "run")), [str(write_goal_dir(tmp_path / "goal"))]
    serve = ServeConfig(safety=SafetyConfig(enabled=False))
    torch._dynamo.reset()
    counters.clear()
    compiled = build_policy(run, goal, serve_cfg=serve, plan="checkpoint", compile="eager")
    graphs = counters["stats"]["unique_graphs"]
    assert graphs > 0 and "compiled (eager)" in compiled.metadata()["model"]
    eager = build_policy(run, goal, serve_cfg=serve, plan="checkpoint")
    rng = np.random.default_rng(0)
    for _ in range(2):
        obs = Observation(
            {v: rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8) for v in ("side", "wrist")},
            HOME_Q.copy(),
            0.0,
            None,
        )
        a, b = compiled.new_session().infer(obs), eager.new_session().infer(obs)
        np.testing.assert_allclose(a.plan, b.plan, atol=1e-5)
    assert counters["stats"]["unique_graphs"] == graphs  # requests met no new shape


def test_requests_the_session_cannot_serve():
    policy = analytic_policy(None, samples=16)
    session = policy.new_session()
    with pytest.raises(RequestError, match="no goal"):
        session.infer(Observation({}, HOME_Q.copy(), 0.0, None))
    session.reset(Goal({}, _goal()))
    with pytest.raises(RequestError, match="joint_position"):
        session.infer(Observation({}, None, 0.0, home_state()[:6]))  # joint actions need joints
    assert session.infer(Observation({}, HOME_Q.copy(), 0.0, None)).status == "ok"


class SpyPlanner:
    """A real CEM planner that records the warm starts it is handed."""

    def __init__(self, cfg):
        from duetwm.plan.cem import CEMPlanner

        self.planner, self.init_means = CEMPlanner(cfg), []

    def plan(self, *args, init_mean=None, **kw):
        self.init_means.append(None if init_mean is None else init_mean.clone())
        return self.planner.plan(*args, init_mean=init_mean, **kw)


def test_warm_start_and_seeded_sessions_are_reproducible():
    plan = PlanConfig(
        samples=32,
        topk=4,
        iterations=2,
        temperature=0.1,
        horizon=3,
        execute=1,
        warm_start=True,
        max_action=(0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0),
    )
    from duetwm.plan.analytic import AnalyticWorldModel
    from duetwm.plan.cem import shift_plan

    cfg = ServeConfig(safety=SafetyConfig(workspace_min=(0.2, -0.5, -0.15), table_height=-0.15))
    runs = []
    for _ in range(2):
        spies = []

        def make_planner(spies=spies):
            spies.append(SpyPlanner(plan))
            return spies[-1]

        policy = Policy(AnalyticWorldModel(), plan, cfg, goal=Goal({}, _goal()), make_planner=make_planner)
        session = policy.new_session()
        (spy,) = spies
        q, out, plans, first_calls = HOME_Q.copy(), [], [], []
        for _ in range(3):
            first_calls.append(len(spy.init_means))
            step = session.infer(Observation({}, q, 0.0, None))
            assert step.status == "ok"
            plans.append(session.prev_plan.clone())
            q = step.actions[-1, :7]
            out.append(step.actions)
        runs.append(np.stack(out))
        # the first plan of each step starts from the accepted plan of the step before, shifted by the
        # executed action; a replan after a rejection starts cold
        assert spy.init_means[0] is None
        for k in (1, 2):
            assert torch.equal(spy.init_means[first_calls[k]], shift_plan(plans[k - 1], policy.execute))
        replans = [m for i, m in enumerate(spy.init_means) if i not in first_calls]
        assert all(m is None for m in replans)
        session.reset()  # a new episode starts cold
        n = len(spy.init_means)
        session.infer(Observation({}, HOME_Q.copy(), 0.0, None))
        assert spy.init_means[n] is None
    np.testing.assert_array_equal(runs[0], runs[1])


def test_default_planner_bounds_fit_the_default_safety_step_limits(caplog):
    """The default ``plan.max_action`` (simulator limits) passes the default per-step checks, no warning."""
    import itertools

    from duetwm.plan.analytic import AnalyticWorldModel
    from duetwm.serve.policy import max_step_of
    from duetwm.serve.safety import SafetyFilter

    ma = np.asarray(PlanConfig().max_action)
    move, turn = max_step_of(ma)
    assert move == pytest.approx(np.linalg.norm(ma[:3])) and turn > np.linalg.norm(ma[3:6])  # true angle
    filt, s0 = SafetyFilter(SafetyConfig()), np.array([0.5, 0.0, 0.4, np.pi, 0.1, 0.2, 0.0])  # mid-workspace
    for signs in itertools.product((-1.0, 1.0), repeat=6):  # every corner of the action box
        target = G.apply_action(s0, np.concatenate([np.array(signs) * ma[:6], [0.0]]))
        assert filt.check(s0, target[None]).reason == "ok"
    with caplog.at_level("WARNING", logger="duetwm.serve"):
        Policy(AnalyticWorldModel(), PlanConfig(), ServeConfig())
    assert "max_action" not in caplog.text
    # A rotation limit between the Euler vector's norm (0.520) and the true worst turn (0.543) warns.
    with caplog.at_level("WARNING", logger="duetwm.serve"):
        Policy(AnalyticWorldModel(), PlanConfig(), ServeConfig(safety=SafetyConfig(max_rotation_per_step=0.53)))
    assert "max_action" in caplog.text
