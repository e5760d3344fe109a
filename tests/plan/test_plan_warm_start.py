"""Warm starts reach the planner: CEM starts from ``init_mean``, MPC passes the shifted previous plan;
and the zero-action baseline of the cost is rolled out over the whole horizon on a learned model."""

import numpy as np
import torch

from duetwm.models.config import ModelConfig
from duetwm.models.world_model import build_world_model
from duetwm.plan.cem import CEMPlanner, shift_plan
from duetwm.plan.config import PlanConfig
from duetwm.plan.costs import PlanningCost
from duetwm.plan.mpc import PlannerPolicy


def _learned(seed=0):
    """A randomly initialised DUET model: unlike the analytic model, zero actions still change its latents."""
    torch.manual_seed(seed)
    cfg = ModelConfig(variant="duet", depth=2, width=32, heads=2, xattn_depth=1, xattn_heads=2, max_frames=8)
    return build_world_model(cfg, enc_dim=16, patch_grid=(2, 3)).eval()


def _latents(model, seed):
    g = torch.Generator().manual_seed(seed)
    return {v: torch.randn(6, 16, generator=g) for v in model.views}


def test_zero_actions_cost_exactly_one_over_the_whole_horizon_on_a_learned_model():
    model, H = _learned(), 4
    z, goal = _latents(model, 1), _latents(model, 2)
    state = torch.tensor([0.5, 0.0, 0.3, 3.1, 0.0, 0.2, 0.0])
    cost = PlanningCost(model, z, state, goal, horizon=H)
    j, raw = cost(torch.zeros(1, H, 7))
    assert float(j[0]) == 1.0
    # the test is not vacuous: on this model the zero-action cost depends on the horizon
    short = PlanningCost(model, z, state, goal, horizon=1)
    assert abs(float(short.baseline["side"]) - float(cost.baseline["side"])) > 1e-4


class LinearModel:
    """Latents follow the summed actions: the cost is an L1 distance of ``sum_t a_t`` to the goal."""

    views = ("side",)
    cost_normalization = "joint"

    def rollout(self, z0, s0, actions):  # z0 {side: [B, 1, 7]}, actions [B, H, 7] -> {side: [B, H, 1, 7]}
        return {"side": z0["side"].unsqueeze(1) + actions.cumsum(1).unsqueeze(2) * 10}


def _plan(init_mean, cfg):
    z, goal = {"side": torch.zeros(1, 7)}, {"side": torch.full((1, 7), 0.3)}
    return CEMPlanner(cfg).plan(
        LinearModel(), z, torch.zeros(7), goal, torch.Generator().manual_seed(0), init_mean=init_mean
    )


def test_init_mean_is_where_cem_starts():
    cfg = PlanConfig(samples=16, topk=4, iterations=1, momentum=0.9, horizon=3)
    M = torch.tensor(cfg.max_action) * torch.tensor([[0.8], [-0.5], [0.3]])  # [H, 7] within the bounds
    warm, cold = _plan(M, cfg), _plan(None, cfg)
    assert not torch.allclose(warm.actions, cold.actions)
    d_warm, d_cold = (warm.actions - M).abs().sum(), (cold.actions - M).abs().sum()
    assert d_warm < 0.5 * d_cold
    # one iteration with momentum 0.9: plan = 0.9 * start + 0.1 * (an elite mean within the action bounds)
    bound = 0.1 * torch.tensor(cfg.max_action) + 1e-6
    assert torch.all((warm.actions - 0.9 * M).abs() <= bound) and torch.all(cold.actions.abs() <= bound)


class SpyPlanner(CEMPlanner):
    """A real CEM planner that records the warm starts it is handed."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.init_means = []

    def plan(self, *args, init_mean=None, **kw):
        self.init_means.append(None if init_mean is None else init_mean.clone())
        return super().plan(*args, init_mean=init_mean, **kw)


def _obs():
    return {"side": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7)}


class EncodingModel(LinearModel):
    needs_state = True  # latents from the state (duetwm.core.WorldModel)

    def encode(self, images, states=None):
        return {"side": torch.as_tensor(states, dtype=torch.float32).reshape(1, 1, 7)}


def _policy(warm_start):
    cfg = PlanConfig(samples=16, topk=4, iterations=1, horizon=4, execute=1, warm_start=warm_start)
    pol = PlannerPolicy(EncodingModel(), cfg, seed=0)
    pol.planner = SpyPlanner(cfg)
    goal = _obs()
    goal["state"] = np.full(7, 0.3)
    pol.set_goal(goal)
    return pol


def test_mpc_passes_the_previous_plan_shifted_by_the_executed_actions():
    pol = _policy(warm_start=True)
    pol.act(_obs())
    first = pol.prev_plan.clone()
    pol.act(_obs())
    spy = pol.planner
    assert spy.init_means[0] is None  # nothing to warm-start from at the first step
    expected = shift_plan(first, 1)
    assert torch.equal(spy.init_means[1], expected)
    assert torch.equal(expected[:3], first[1:]) and not torch.equal(expected, first)
    pol.set_goal(_obs())  # a new goal forgets the old plan
    pol.act(_obs())
    assert spy.init_means[2] is None


def test_mpc_without_warm_start_always_starts_cold():
    pol = _policy(warm_start=False)
    for _ in range(3):
        pol.act(_obs())
    assert pol.planner.init_means == [None, None, None]
