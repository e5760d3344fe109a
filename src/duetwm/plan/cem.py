"""Sampling-based latent planners over the full 7-DoF action space: CEM (the paper's) and MPPI.

One planning step (paper eq. 5-8):

1. sample ``N`` action sequences ``[N, H, 7]`` from ``N(mu, diag(std^2))`` with the caller's
   ``torch.Generator`` (so every model sees the same noise for the same seed) and clip them to
   ``+-max_action``;
2. roll all of them out in the world model from the current latents and state, all views in one
   batched call per chunk of samples (:class:`duetwm.plan.costs.PlanningCost`);
3. score the last predicted frame against the goal with the normalised per-view L1 cost;
4. CEM: take the k best, weight them with ``softmax(-J / temperature)`` and refit mean and std;
   MPPI: weight all samples with ``exp((min J - J) / temperature)`` and refit the mean only;
5. repeat for ``iterations``; the plan is the final mean (clipped).

Options beyond the paper: momentum on mean/std, a warm-start mean (the MPC controller passes the
previous plan shifted by the executed actions), MPPI.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch.profiler import record_function

from duetwm.core import WorldModel
from duetwm.errors import ConfigError
from duetwm.plan.config import PlanConfig
from duetwm.plan.costs import PlanningCost


@dataclass
class PlanResult:
    """What one planning step returns.

    Attributes:
        actions: the plan ``[H, 7]`` (physical units, within the action bounds).
        cost: normalised cost of ``actions`` (1.0 = as good as not moving).
        info: diagnostics: ``view_costs`` (raw per-view costs of the plan), ``baseline`` (per-view
            zero-action costs), ``best_sample_cost``, ``iteration_costs`` (mean elite cost per
            iteration), ``std`` (final proposal std ``[H, 7]``), ``seconds``, ``rollouts``.
    """

    actions: torch.Tensor
    cost: float
    info: dict = field(default_factory=dict)


def topk_weights(costs: torch.Tensor, k: int, temperature: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices ``[k]`` of the k lowest costs and their weights ``softmax(-J / temperature)`` (sum to 1)."""
    elite_costs, idx = torch.topk(costs, k, largest=False, sorted=True)
    weights = torch.softmax(-elite_costs.double() / temperature, dim=0)
    return idx, weights


def mppi_weights(costs: torch.Tensor, temperature: float) -> torch.Tensor:
    """MPPI weights ``exp((min J - J) / temperature)``, normalised to sum to 1, over all samples."""
    w = torch.exp((costs.min() - costs).double() / temperature)
    return w / w.sum()


class CEMPlanner:
    """CEM / MPPI (``cfg.optimizer``) over action sequences of horizon H in a world model (see the module docstring).

    ``planner.plan(model, z, state, goal, generator)`` plans one step; the planner holds no state
    between calls (warm starts are passed in explicitly as ``init_mean``).
    """

    def __init__(self, cfg: PlanConfig | None = None):
        self.cfg = cfg or PlanConfig()
        self.max_action = torch.tensor(self.cfg.max_action, dtype=torch.float32)
        self.init_std = torch.tensor(self.cfg.init_std, dtype=torch.float32)

    def clip(self, actions: torch.Tensor) -> torch.Tensor:
        """Clip ``[..., 7]`` actions to ``+-max_action``."""
        return torch.maximum(torch.minimum(actions, self.max_action), -self.max_action)

    def sample(self, mean: torch.Tensor, std: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``N`` clipped samples ``[N, H, 7]`` from ``N(mean, std^2)``; the noise depends only on the generator."""
        noise = torch.randn((self.cfg.samples, *mean.shape), generator=generator, dtype=torch.float32)
        return self.clip(mean + std * noise)

    def update(self, actions: torch.Tensor, costs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        """One CEM / MPPI refit from samples ``[N, H, 7]`` and their costs ``[N]``.

        Returns the new ``(mean, std)`` ``[H, 7]`` and this iteration's summary cost (mean elite cost for
        CEM, weighted mean cost for MPPI). MPPI keeps ``std``.
        """
        cfg = self.cfg
        if cfg.optimizer == "cem":
            idx, w = topk_weights(costs, cfg.topk, cfg.temperature)
            elites, w = actions[idx].double(), w[:, None, None]  # [k, H, 7], [k, 1, 1]
            new_mean = (w * elites).sum(0).float()  # [H, 7]
            new_std = (w * (elites - new_mean.double()) ** 2).sum(0).sqrt().float()
            new_std = (cfg.momentum * std + (1 - cfg.momentum) * new_std).clamp_min(cfg.min_std)
            summary = float(costs[idx].mean())
        else:
            w = mppi_weights(costs, cfg.temperature)
            new_mean = (w[:, None, None] * actions.double()).sum(0).float()
            new_std, summary = std, float((w * costs.double()).sum())
        return cfg.momentum * mean + (1 - cfg.momentum) * new_mean, new_std, summary

    @torch.no_grad()
    def cost(self, model: WorldModel, z: dict, state, goal: dict) -> PlanningCost:
        """The planning cost of this planner's settings (horizon, chunk, dtype, normalisation) from ``z`` and
        ``state`` to ``goal``."""
        cfg = self.cfg
        return PlanningCost(
            model,
            z,
            torch.as_tensor(state, dtype=torch.float32),
            goal,
            cfg.horizon,
            chunk_size=cfg.chunk_size,
            dtype=cfg.dtype,
            normalization=None if cfg.normalization == "model" else cfg.normalization,
        )

    def start(self, init_mean: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The first iteration's ``(mean, std)``, each ``[H, 7]``: zeros or the (clipped) warm start, and
        ``plan.init_std``."""
        H = self.cfg.horizon
        if init_mean is None:
            mean = torch.zeros(H, 7)
        else:
            mean = torch.as_tensor(init_mean, dtype=torch.float32).clone()
            if mean.shape != (H, 7):
                raise ConfigError(f"init_mean has shape {tuple(mean.shape)}, expected ({H}, 7) for plan.horizon={H}")
            mean = self.clip(mean)
        return mean, self.init_std.expand(H, 7).clone()

    def plan(
        self,
        model: WorldModel,
        z: dict,
        state,
        goal: dict,
        generator: torch.Generator | None = None,
        init_mean: torch.Tensor | None = None,
    ) -> PlanResult:
        """Plan one step.

        Args:
            model: the world model (:class:`duetwm.core.WorldModel`).
            z: current latents ``{view: [P, D]}`` (model space).
            state: current state ``[7]``.
            goal: goal latents ``{view: [P, D]}`` (model space).
            generator: seeded ``torch.Generator`` (``None``: one seeded with ``cfg.seed``).
            init_mean: warm-start mean ``[H, 7]`` (``None``: zeros).
        """
        cfg = self.cfg
        t0 = time.perf_counter()
        if generator is None:
            generator = torch.Generator().manual_seed(cfg.seed)
        H = cfg.horizon
        cost = self.cost(model, z, state, goal)
        mean, std = self.start(init_mean)
        best_cost, best_actions, iteration_costs = float("inf"), mean, []
        for _ in range(cfg.iterations):
            with record_function("plan/sample"):
                actions = self.sample(mean, std, generator)  # [N, H, 7]
            costs, raw = cost(actions)  # [N], {v: [N]}
            with record_function("plan/update"):
                i_best = int(torch.argmin(costs))
                if float(costs[i_best]) < best_cost:
                    best_cost, best_actions = float(costs[i_best]), actions[i_best]
                    best_raw = {v: float(c[i_best]) for v, c in raw.items()}
                mean, std, summary = self.update(actions, costs, mean, std)
                iteration_costs.append(summary)
        plan = self.clip(mean)
        final, raw = cost(plan.unsqueeze(0))
        plan_cost, plan_raw = float(final[0]), {v: float(c[0]) for v, c in raw.items()}
        if cfg.select != "mean":
            # Every candidate already has its cost: the final mean, the best sample (`best` only), not moving.
            options = [(plan_cost, plan, plan_raw)]
            if cfg.select == "best":
                options.append((best_cost, best_actions, best_raw))
            options.append((cost.zero_cost, torch.zeros(H, 7), {v: float(c) for v, c in cost.baseline.items()}))
            plan_cost, plan, plan_raw = min(options, key=lambda o: o[0])
        return PlanResult(
            actions=plan,
            cost=plan_cost,
            info={
                "view_costs": plan_raw,
                "baseline": {v: float(c) for v, c in cost.baseline.items()},
                "best_sample_cost": best_cost,
                "best_sample_actions": best_actions.tolist(),
                "iteration_costs": iteration_costs,
                "std": std.tolist(),
                "seconds": time.perf_counter() - t0,
                "rollouts": cost.rollouts + 1,  # + the zero-action baseline
            },
        )


def shift_plan(actions: torch.Tensor, executed: int) -> torch.Tensor:
    """Warm start for the next step: drop the ``executed`` first actions of ``[H, 7]``, pad with zeros."""
    H = actions.shape[0]
    out = torch.zeros_like(actions)
    if executed < H:
        out[: H - executed] = actions[executed:]
    return out
