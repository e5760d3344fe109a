"""The planner's KV-cached batched rollouts agree with the naive reference on the real world models."""

import pytest
import torch

from duetwm.models.config import ModelConfig
from duetwm.models.world_model import build_world_model, join_single_view
from duetwm.plan.cem import CEMPlanner
from duetwm.plan.config import PlanConfig


def _duet(variant="duet", views=("side", "wrist"), seed=0):
    torch.manual_seed(seed)
    cfg = ModelConfig(
        variant=variant, views=views, depth=2, width=32, heads=2, xattn_depth=1, xattn_heads=2, max_frames=8
    )
    return build_world_model(cfg, enc_dim=16, patch_grid=(2, 3)).eval()


def _rollout_inputs(views, B, H):
    """Latents ``{view: [B, 6, 16]}``, states ``[B, 7]`` and actions ``[B, H, 7]`` from a fixed seed."""
    g = torch.Generator().manual_seed(0)
    z = {v: torch.randn(B, 6, 16, generator=g) for v in views}
    return z, torch.randn(B, 7, generator=g) * 0.1, torch.randn(B, H, 7, generator=g) * 0.05


class Naive:
    def __init__(self, m):
        self.m, self.views, self.cost_normalization = m, m.views, m.cost_normalization

    def rollout(self, z0, s0, a):
        return self.m.rollout_naive(z0, s0, a)


@pytest.mark.parametrize("kind", ["duet", "noxattn", "independent"])
def test_cached_rollout_matches_naive_and_plans_agree(kind):
    if kind == "independent":
        model = join_single_view({"side": _duet("single", ("side",), 1), "wrist": _duet("single", ("wrist",), 2)})
    else:
        model = _duet(kind)
    B, H = 5, 3
    z, s, a = _rollout_inputs(model.views, B, H)
    with torch.no_grad():
        fast, slow = model.rollout(z, s, a), model.rollout_naive(z, s, a)
    for v in model.views:
        assert fast[v].shape == (B, H, 6, 16)
        assert torch.allclose(fast[v], slow[v], atol=1e-5), (fast[v] - slow[v]).abs().max()
    # same seed -> the same plan through both rollouts
    z1 = {v: z[v][0] for v in model.views}
    goal = {v: z[v][1] for v in model.views}
    cfg = PlanConfig(samples=32, topk=4, horizon=2, chunk_size=10)
    p1 = CEMPlanner(cfg).plan(model, z1, s[0], goal, torch.Generator().manual_seed(7))
    p2 = CEMPlanner(cfg).plan(Naive(model), z1, s[0], goal, torch.Generator().manual_seed(7))
    assert torch.allclose(p1.actions, p2.actions, atol=1e-5)
    assert p1.cost == pytest.approx(p2.cost, abs=1e-5)


def test_same_seed_same_noise_for_every_model():
    """Two different models planned with the same seed draw identical samples (seeded per run, not per model)."""

    class Recorder:
        def __init__(self, m):
            self.m, self.views, self.cost_normalization = m, m.views, m.cost_normalization
            self.batches = []

        def rollout(self, z0, s0, a):
            self.batches.append(a.clone())
            return self.m.rollout(z0, s0, a)

    cfg = PlanConfig(samples=16, topk=4, iterations=2, horizon=2)
    sampled = []
    for seed in (0, 1):
        m = Recorder(_duet(seed=seed))
        z = {v: torch.randn(6, 16) for v in m.views}
        CEMPlanner(cfg).plan(m, z, torch.zeros(7), z, torch.Generator().manual_seed(3))
        # the sample batches, whatever other rollouts (baseline, final plan) the planner makes around them
        sampled.append([a for a in m.batches if a.shape[0] == cfg.samples])
    assert len(sampled[0]) == len(sampled[1]) == cfg.iterations
    assert torch.equal(sampled[0][0], sampled[1][0])  # the first iteration's noise is the seed's alone
    assert not torch.equal(sampled[0][0], sampled[0][1])  # and each iteration draws fresh noise


@pytest.mark.slow
def test_compiled_rollout_matches_naive():
    """torch.compile (inductor) on the heads and cross-view blocks: the KV-cached rollout still equals the
    naive reference in fp32 (each new shape compiles for minutes on 2 cores, so one rollout only)."""
    from duetwm.models.world_model import compile_rollout

    model = _duet()
    compiled = compile_rollout(model)
    z, s, a = _rollout_inputs(model.views, B=4, H=2)
    with torch.no_grad():
        fast, slow = compiled.rollout(z, s, a), model.rollout_naive(z, s, a)
    for v in model.views:
        assert torch.allclose(fast[v], slow[v], atol=1e-5), (fast[v] - slow[v]).abs().max()


@pytest.mark.slow
def test_compiled_planning_at_several_horizons_stays_compiled_and_plans_as_eager():
    """Planning at H = 1, 2 and 3 in one process calls the heads' shared forward with 13 batch sizes and
    cache states; past torch's default of 8 graphs per function the rest would silently run eagerly."""
    from duetwm.models.world_model import compile_rollout

    model = _duet()
    compiled = compile_rollout(model, backend="eager")  # dynamo's graphs, without inductor's compile time
    z = {v: torch.randn(6, 16, generator=torch.Generator().manual_seed(1)) for v in model.views}
    goal = {v: z[v].flip(0) for v in model.views}
    with torch._dynamo.config.patch(fail_on_recompile_limit_hit=True), torch.no_grad():
        for H in (1, 2, 3):
            cfg = PlanConfig(samples=12, topk=4, iterations=2, horizon=H, chunk_size=8)
            fast, ref = (
                CEMPlanner(cfg).plan(m, z, torch.zeros(7), goal, torch.Generator().manual_seed(0))
                for m in (compiled, model)
            )
            assert torch.allclose(fast.actions, ref.actions, atol=1e-5), H
