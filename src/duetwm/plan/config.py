"""Configuration of the latent planner (CEM / MPPI) and the receding-horizon controller."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.errors import check


@dataclass
class PlanConfig:
    """Planner settings. Defaults are the paper's simulation setting (N=800, top-k 50, 2 iterations).

    Attributes:
        optimizer: ``cem`` (weighted top-k) or ``mppi``.
        samples: N action sequences per iteration.
        topk: k elites for the weighted update.
        iterations: I optimiser iterations per planning step.
        horizon: H, actions per planned sequence.
        temperature: softmax temperature over negative (normalised) costs of the elites.
        init_std: initial standard deviation per action dimension ``[dx,dy,dz,droll,dpitch,dyaw,dgrip]``.
        max_action: clipping bound per action dimension (metres, radians, gripper units).
        min_std: floor on the proposal standard deviation.
        momentum: blend of the previous mean/std into the update (0 = paper).
        warm_start: initialise the mean from the previous step's shifted plan.
        execute: m, actions executed before replanning.
        chunk_size: samples per rollout chunk (bounds memory).
        seed: seed of the planner's torch.Generator.
    """

    optimizer: Literal["cem", "mppi"] = "cem"
    samples: int = 800
    topk: int = 50
    iterations: int = 2
    horizon: int = 1
    temperature: float = 1.0
    init_std: tuple[float, ...] = (0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 0.5)
    max_action: tuple[float, ...] = (0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 1.0)
    min_std: float = 1e-3
    momentum: float = 0.0
    warm_start: bool = False
    execute: int = 1
    chunk_size: int = 1024
    seed: int = 0

    def __post_init__(self):
        check(self.samples >= 1, "plan.samples", self.samples, "must be >= 1")
        check(1 <= self.topk <= self.samples, "plan.topk", self.topk, f"must be in [1, plan.samples={self.samples}]")
        check(self.iterations >= 1, "plan.iterations", self.iterations, "must be >= 1")
        check(self.horizon >= 1, "plan.horizon", self.horizon, "must be >= 1")
        check(self.temperature > 0, "plan.temperature", self.temperature, "must be > 0")
        check(len(self.init_std) == 7, "plan.init_std", self.init_std, "needs 7 values")
        check(len(self.max_action) == 7, "plan.max_action", self.max_action, "needs 7 values")
        check(0 <= self.momentum < 1, "plan.momentum", self.momentum, "must be in [0, 1)")
        check(1 <= self.execute <= self.horizon, "plan.execute", self.execute, f"must be in [1, plan.horizon={self.horizon}]")
        check(self.chunk_size >= 1, "plan.chunk_size", self.chunk_size, "must be >= 1")
