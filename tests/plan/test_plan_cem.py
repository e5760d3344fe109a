"""The CEM / MPPI planner and its normalised cost, on models whose optimum is known."""

import pytest
import torch

from duetwm import geometry
from duetwm.config import plan_preset
from duetwm.errors import ConfigError
from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.cem import CEMPlanner, shift_plan, topk_weights
from duetwm.plan.config import PlanConfig
from duetwm.plan.costs import PlanningCost


class SequenceModel:
    """Its last predicted frame is the action sequence itself (per dimension in units of the proposal std),
    so the goal cost is a weighted L1 distance to a target sequence, minimal exactly at the target."""

    views = ("side",)
    cost_normalization = "joint"
    scale = torch.tensor(PlanConfig().init_std)

    def rollout(self, z0, s0, actions):  # actions [B, H, 7] -> {side: [B, H, H, 7]}
        B, H, _ = actions.shape
        return {"side": (actions / self.scale).unsqueeze(1).expand(B, H, H, 7)}


TARGET = torch.tensor([[0.03, -0.02, 0.01, 0.1, -0.15, 0.2, 0.3], [-0.01, 0.04, -0.03, -0.2, 0.05, 0.1, -0.4]])


def _plan(cfg, seed=0, model=None, goal=None):
    model = model or SequenceModel()
    goal = goal if goal is not None else {"side": TARGET / SequenceModel.scale}
    z = {"side": torch.zeros(2, 7)}
    return CEMPlanner(cfg).plan(model, z, torch.zeros(7), goal, torch.Generator().manual_seed(seed))


def test_cem_finds_known_minimum():
    cfg = PlanConfig(
        samples=400, topk=40, iterations=12, horizon=2, temperature=0.1, init_std=(0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 0.5)
    )
    res = _plan(cfg)
    assert res.actions.shape == (2, 7)
    assert torch.allclose(res.actions, TARGET, atol=0.01), res.actions - TARGET
    assert res.cost < 0.05
    assert res.info["iteration_costs"][-1] < res.info["iteration_costs"][0]


def test_mppi_improves_on_zero_plan():
    cfg = PlanConfig(optimizer="mppi", samples=400, iterations=8, horizon=2, temperature=0.1)
    res = CEMPlanner(cfg).plan(
        SequenceModel(),
        {"side": torch.zeros(2, 7)},
        torch.zeros(7),
        {"side": TARGET / SequenceModel.scale},
        torch.Generator().manual_seed(0),
    )
    assert res.cost < 0.5


def test_same_seed_same_plan_different_seed_different_plan():
    cfg = PlanConfig(samples=64, topk=8, iterations=2, horizon=2)
    a, b, c = _plan(cfg, 3), _plan(cfg, 3), _plan(cfg, 4)
    assert torch.equal(a.actions, b.actions)
    assert not torch.equal(a.actions, c.actions)


def test_plan_does_not_depend_on_chunk_size():
    a = _plan(PlanConfig(samples=64, topk=8, horizon=2, chunk_size=7))
    b = _plan(PlanConfig(samples=64, topk=8, horizon=2, chunk_size=1024))
    assert torch.allclose(a.actions, b.actions, atol=1e-6)


@pytest.mark.parametrize("normalization", ["joint", "per_view"])
def test_zero_action_cost_is_exactly_one(normalization):
    model = AnalyticWorldModel(cost_normalization=normalization)
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.2, 0.0])
    g = geometry.apply_action(s, torch.tensor([0.1, 0.05, -0.05, 0.0, 0.0, 0.3, 0.0]))
    cost = PlanningCost(model, model.latents_from_states(s), s, model.latents_from_states(g), horizon=3)
    j, raw = cost(torch.zeros(1, 3, 7))
    # joint: one ratio; per_view: a sum of one exact 1 per view (the independent baseline's rule)
    assert float(j[0]) == (1.0 if normalization == "joint" else 2.0)
    assert set(raw) == {"side", "wrist"}
    # a batch containing the zero sequence scores it ~1 too, and a move to the goal scores ~0
    good = torch.zeros(1, 3, 7)
    good[0, 0] = torch.tensor([0.1, 0.05, -0.05, 0.0, 0.0, 0.3, 0.0])
    j2, _ = cost(torch.cat([torch.zeros(1, 3, 7), good]))
    assert abs(float(j2[0]) - float(j[0])) < 1e-6 and float(j2[1]) < 1e-4


def test_per_view_rule_sums_normalised_view_costs():
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.2, 0.0])
    g = geometry.apply_action(s, torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0]))
    a = torch.zeros(1, 1, 7)
    a[0, 0, 0] = 0.1  # fixes position, not orientation
    costs = {}
    for rule in ("joint", "per_view"):
        m = AnalyticWorldModel(cost_normalization=rule)
        costs[rule] = float(PlanningCost(m, m.latents_from_states(s), s, m.latents_from_states(g), 1)(a)[0][0])
    # per_view is a sum of two ratios, each in [0, 1] here; the joint rule is one ratio
    assert 0 < costs["joint"] < 1 and 0 < costs["per_view"] < 2 and costs["joint"] != costs["per_view"]


def test_plan_normalization_overrides_the_models_rule():
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.2, 0.0])
    g = geometry.apply_action(s, torch.tensor([0.04, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0]))
    joint, per_view = AnalyticWorldModel(cost_normalization="joint"), AnalyticWorldModel(cost_normalization="per_view")

    def plan(model, **over):
        cfg = PlanConfig(samples=32, topk=4, iterations=2, **over)
        z, goal = model.latents_from_states(s), model.latents_from_states(g)
        return CEMPlanner(cfg).plan(model, z, s, goal, torch.Generator().manual_seed(0))

    imposed, own, default = plan(joint, normalization="per_view"), plan(per_view), plan(joint)
    assert torch.equal(imposed.actions, own.actions) and imposed.cost == own.cost
    assert not torch.equal(default.actions, own.actions)
    assert torch.equal(plan(per_view, normalization="joint").actions, default.actions)
    with pytest.raises(ConfigError, match="plan.normalization"):
        PlanConfig(normalization="sum")


def test_topk_weights_sum_to_one_and_favour_low_costs():
    costs = torch.tensor([5.0, 0.1, 3.0, 0.2, 9.0, 0.3])
    idx, w = topk_weights(costs, 3, temperature=0.1)
    assert sorted(idx.tolist()) == [1, 3, 5]
    assert abs(float(w.sum()) - 1.0) < 1e-12
    assert w[0] > w[1] > w[2]


def test_samples_are_clipped_to_bounds():
    planner = CEMPlanner(PlanConfig(samples=500, topk=10, horizon=2, max_action=(0.01,) * 7, init_std=(1.0,) * 7))
    s = planner.sample(torch.zeros(2, 7), planner.init_std.expand(2, 7), torch.Generator().manual_seed(0))
    assert s.shape == (500, 2, 7) and float(s.abs().max()) <= 0.01 + 1e-9


def test_analytic_model_plans_toward_goal_pose():
    model = AnalyticWorldModel()
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.2, 0.0])
    g = geometry.apply_action(s, torch.tensor([0.04, -0.03, 0.02, 0.0, 0.0, 0.2, 0.0]))
    res = CEMPlanner(plan_preset("cpu", samples=200, iterations=3)).plan(
        model, model.latents_from_states(s), s, model.latents_from_states(g), torch.Generator().manual_seed(0)
    )
    before = float(geometry.position_error(s[:3], g[:3]))
    after = float(geometry.position_error(geometry.apply_action(s, res.actions[0])[:3], g[:3]))
    assert after < 0.3 * before and res.cost < 0.5


class StayModel(SequenceModel):
    """Every move takes the prediction away from the goal: not moving is the optimum."""

    def rollout(self, z0, s0, actions):
        B, H, _ = actions.shape
        return {"side": (1.0 + (actions / self.scale).abs()).unsqueeze(1).expand(B, H, H, 7)}


def test_select_best_does_not_move_when_every_move_is_worse():
    goal = {"side": torch.zeros(2, 7)}
    cfg = dict(samples=16, topk=4, iterations=2, horizon=2)
    mean = _plan(PlanConfig(**cfg), model=StayModel(), goal=goal)
    best = _plan(PlanConfig(**cfg, select="best"), model=StayModel(), goal=goal)
    assert mean.cost > 1.0 and float(mean.actions.abs().max()) > 0  # the paper's mean moves anyway
    assert best.cost == 1.0 and torch.equal(best.actions, torch.zeros(2, 7))
    assert best.info["view_costs"] == best.info["baseline"]


def test_select_best_stays_under_the_per_view_rule_too():
    # not moving costs one per view there (2 for two views), not 1: a far move scoring 1.5 must still win
    s = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.2, 0.0])
    g = geometry.apply_action(s, torch.tensor([0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))  # beyond one 6 cm step
    model = AnalyticWorldModel(cost_normalization="per_view")
    cfg = PlanConfig(samples=32, topk=4, iterations=2, select="best")
    res = CEMPlanner(cfg).plan(
        model, model.latents_from_states(s), s, model.latents_from_states(g), torch.Generator().manual_seed(0)
    )
    assert float(res.actions[0, 0]) > 0.01 and 1.0 < res.cost < 2.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_select_best_returns_the_lowest_scored_candidate(seed):
    cfg = dict(samples=12, topk=3, iterations=2, horizon=2, temperature=0.1)
    mean, best = _plan(PlanConfig(**cfg), seed), _plan(PlanConfig(**cfg, select="best"), seed)
    assert best.cost <= min(mean.cost, mean.info["best_sample_cost"], 1.0)
    assert best.cost in (mean.cost, mean.info["best_sample_cost"], 1.0)
    # the reported cost is the returned sequence's own
    z, goal = {"side": torch.zeros(2, 7)}, {"side": TARGET / SequenceModel.scale}
    again, _ = PlanningCost(SequenceModel(), z, torch.zeros(7), goal, 2)(best.actions.unsqueeze(0))
    assert abs(float(again[0]) - best.cost) < 1e-6
    with pytest.raises(ConfigError, match="plan.select"):
        PlanConfig(select="last")


class MirrorModel(SequenceModel):
    """Only each action's magnitude matters: elites from mirror images of the target average to a mean
    that scores worse than the best of them."""

    def rollout(self, z0, s0, actions):
        B, H, _ = actions.shape
        return {"side": (actions / self.scale).abs().unsqueeze(1).expand(B, H, H, 7)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_select_mean_or_zero_never_returns_a_lone_sample(seed):
    cfg = dict(samples=12, topk=3, iterations=2, horizon=2, temperature=0.1)
    model, goal = MirrorModel(), {"side": (TARGET / SequenceModel.scale).abs()}
    mean = _plan(PlanConfig(**cfg), seed, model=model, goal=goal)
    guarded = _plan(PlanConfig(**cfg, select="mean_or_zero"), seed, model=model, goal=goal)
    # a search this small has a sample better than its mean: `best` would return it, this must not
    assert mean.info["best_sample_cost"] < mean.cost < 1.0
    assert guarded.cost == mean.cost and torch.equal(guarded.actions, mean.actions)
    # and where every move is worse, it stays
    stay = _plan(PlanConfig(**cfg, select="mean_or_zero"), seed, model=StayModel(), goal={"side": torch.zeros(2, 7)})
    assert stay.cost == 1.0 and torch.equal(stay.actions, torch.zeros(2, 7))


def test_warm_start_shift_and_bad_init_mean():
    plan = torch.arange(21, dtype=torch.float32).reshape(3, 7)
    shifted = shift_plan(plan, 1)
    assert torch.equal(shifted[:2], plan[1:]) and torch.equal(shifted[2], torch.zeros(7))
    with pytest.raises(ConfigError, match="init_mean"):
        CEMPlanner(PlanConfig(samples=8, topk=2, horizon=2)).plan(
            SequenceModel(), {"side": torch.zeros(2, 7)}, torch.zeros(7), {"side": TARGET}, init_mean=torch.zeros(3, 7)
        )


def test_config_validation_names_field():
    with pytest.raises(ConfigError, match="plan.topk"):
        PlanConfig(samples=10, topk=20)
    with pytest.raises(ConfigError, match="plan.execute"):
        PlanConfig(horizon=1, execute=2)
    with pytest.raises(ConfigError, match="unknown planner preset"):
        plan_preset("nope")
    assert plan_preset("paper-hardware").samples == 500 and plan_preset("paper-hardware").iterations == 1
    assert PlanConfig().samples == 800 and PlanConfig().topk == 50 and PlanConfig().iterations == 2


def test_bad_state_or_latent_shapes_are_named():
    from duetwm.errors import DataError

    model, goal = SequenceModel(), {"side": TARGET / SequenceModel.scale}
    with pytest.raises(DataError, match=r"state has shape \(6,\)"):
        PlanningCost(model, {"side": torch.zeros(2, 7)}, torch.zeros(6), goal, 2)
    with pytest.raises(DataError, match="view 'side'"):
        PlanningCost(model, {"side": torch.zeros(3, 7)}, torch.zeros(7), goal, 2)
