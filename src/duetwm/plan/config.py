"""Configuration of the latent planner (CEM / MPPI) and the receding-horizon controller."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.errors import check, check_at_least, check_positive


@dataclass
class PlanConfig:
    """Planner settings. Defaults are the paper's simulation setting (N=800, top-k 50, 2 iterations) where
    it gives them; horizon, temperature, initial std and clipping bounds are ours (marked below).

    Attributes:
        optimizer: ``cem`` (weighted top-k, the paper's) or ``mppi`` (all samples weighted by
            ``exp((min J - J) / temperature)``, mean update only).
        samples: N action sequences per iteration.
        topk: k elites for the weighted update (``cem`` only).
        iterations: I optimiser iterations per planning step.
        horizon: H, actions per planned sequence; the cost is taken at the last predicted frame.
            Ours: the paper plans with a fixed receding horizon H without giving its value (default 1).
        temperature: softmax temperature over the negative normalised costs of the elites
            (the costs are ~1 at "no progress", so 1.0 weights the elites almost uniformly). Ours: the
            paper weights the top-k by a softmax without giving its temperature.
        init_std: initial standard deviation per action dimension ``[dx,dy,dz,droll,dpitch,dyaw,dgrip]``.
            Ours: the paper does not give it.
        max_action: ours; clipping bound per action dimension (metres, radians, gripper units); samples
            are clipped to ``[-max_action, +max_action]``. The default is the simulator's per-step limit
            (6 cm, 0.3 rad per axis per 0.25 s step), which also passes the server's default safety
            limits (12 cm, 0.6 rad per step) on every diagonal.
        normalization: how the per-view goal costs combine (:mod:`duetwm.plan.costs`). ``model``: the
            model's own rule (``joint`` for DUET, the paper's eq. 7: the views' summed costs over the
            zero-action rollout's; ``per_view`` for the independent baseline). ``joint`` / ``per_view``
            impose one; ``per_view`` weighs each view by its own zero-action cost, so a view whose
            features differ more from the goal in every pose (a wrist camera) does not drown the other.
            Ours.
        select: which sequence a planning step returns. ``mean``: the final CEM / MPPI mean (the paper's).
            ``best``: the lowest-cost of the final mean, the best sequence sampled in any iteration and
            the zero-action sequence (the normaliser itself), so a step never executes a plan its own cost
            scores worse than not moving. ``mean_or_zero``: the final mean, or the zero-action sequence where
            that scores lower; unlike ``best`` it never executes a single sample, whose full proposal noise
            on the dimensions the cost hardly sees (a rotation the heads barely predict) would otherwise
            accumulate step after step, while the mean averages it over the elites (measured on the CPU
            study: no better reach, much worse angled reach; docs/results.md). Ours; neither costs extra
            rollouts.
        min_std: floor on the proposal standard deviation.
        momentum: blend of the previous mean/std into each update (0 = paper).
        warm_start: initialise the mean from the previous step's plan shifted by ``execute``.
        execute: m, actions executed before replanning.
        chunk_size: samples per rollout call (bounds memory; results do not depend on it).
        dtype: ``float32`` or ``bfloat16`` (CPU/GPU autocast around the rollouts).
        seed: seed of the planner's torch.Generator when the caller does not pass one.
    """

    optimizer: Literal["cem", "mppi"] = "cem"
    samples: int = 800
    topk: int = 50
    iterations: int = 2
    horizon: int = 1
    temperature: float = 1.0
    init_std: tuple[float, ...] = (0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 0.5)
    max_action: tuple[float, ...] = (0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0)
    normalization: Literal["model", "joint", "per_view"] = "model"
    select: Literal["mean", "best", "mean_or_zero"] = "mean"
    min_std: float = 1e-3
    momentum: float = 0.0
    warm_start: bool = False
    execute: int = 1
    chunk_size: int = 1024
    dtype: Literal["float32", "bfloat16"] = "float32"
    seed: int = 0

    def __post_init__(self):
        self.init_std = tuple(float(v) for v in self.init_std)
        self.max_action = tuple(float(v) for v in self.max_action)
        check(self.optimizer in ("cem", "mppi"), "plan.optimizer", self.optimizer, "must be 'cem' or 'mppi'")
        check_at_least(self, "plan", 1, "samples", "iterations", "horizon", "chunk_size")
        check_at_least(self, "plan", 0, "min_std")
        check_positive(self, "plan", "temperature")
        check(1 <= self.topk <= self.samples, "plan.topk", self.topk, f"must be in [1, plan.samples={self.samples}]")
        check(len(self.init_std) == 7, "plan.init_std", self.init_std, "needs 7 values")
        check(all(v >= 0 for v in self.init_std), "plan.init_std", self.init_std, "must be >= 0")
        check(len(self.max_action) == 7, "plan.max_action", self.max_action, "needs 7 values")
        check(all(v > 0 for v in self.max_action), "plan.max_action", self.max_action, "must be > 0")
        check(0 <= self.momentum < 1, "plan.momentum", self.momentum, "must be in [0, 1)")
        check(
            1 <= self.execute <= self.horizon,
            "plan.execute",
            self.execute,
            f"must be in [1, plan.horizon={self.horizon}]",
        )
        check(
            self.normalization in ("model", "joint", "per_view"),
            "plan.normalization",
            self.normalization,
            "must be 'model', 'joint' or 'per_view'",
        )
        check(
            self.select in ("mean", "best", "mean_or_zero"),
            "plan.select",
            self.select,
            "must be 'mean', 'best' or 'mean_or_zero'",
        )
        check(self.dtype in ("float32", "bfloat16"), "plan.dtype", self.dtype, "must be 'float32' or 'bfloat16'")
