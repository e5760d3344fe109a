"""The planning cost of the paper (eq. 6-7): per-view L1 goal distances, normalised by a zero-action rollout.

For a candidate action sequence ``a_{0:H-1}`` the world model predicts the latents ``z^_H`` of the
last frame; each view's deviation is the mean absolute difference to the goal latents (mean over
patches and channels, i.e. the L1 norm divided by ``P * D``; the normalisation cancels the scale).

- ``joint`` normalisation (DUET, no-cross-attention and every single-view model):
  ``J = sum_v l_v / sum_v l_v^0``, where ``l^0`` is the cost of rolling out zero actions over the
  same horizon from the same observation.
- ``per_view`` normalisation (the independent dual-view baseline, two separately trained models):
  ``J = sum_v l_v / l_v^0``, the sum of the single-view models' own normalised costs.

A single-view model's two formulas agree: its own normalised cost. The zero-action sequence scores
exactly 1 under ``joint`` and one per view under ``per_view`` (:attr:`PlanningCost.zero_cost`).
"""

from __future__ import annotations

import contextlib

import torch
from torch.profiler import record_function

from duetwm.core import WorldModel
from duetwm.errors import ConfigError, DataError

_EPS = 1e-12


def view_costs(pred: dict[str, torch.Tensor], goal: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-view goal deviations: ``pred[v] [B, P, D]``, ``goal[v] [P, D]`` -> ``{v: [B]}`` (mean |.|)."""
    return {v: (pred[v].float() - goal[v].float()).abs().mean(dim=(-2, -1)) for v in pred}


def combine(costs: dict[str, torch.Tensor], baseline: dict[str, torch.Tensor], normalization: str) -> torch.Tensor:
    """Normalised total cost ``[B]`` from per-view costs and the zero-action baseline's per-view costs."""
    if normalization == "joint":
        num = sum(costs[v] for v in costs)
        den = sum(baseline[v] for v in costs)
        return num / den.clamp_min(_EPS)
    if normalization == "per_view":
        return sum(costs[v] / baseline[v].clamp_min(_EPS) for v in costs)
    raise ConfigError(f"cost normalisation {normalization!r}: must be 'joint' or 'per_view'")


def autocast(dtype: str, device: torch.device):
    """Autocast context for the rollouts on ``device`` (``bfloat16``) or a no-op (``float32``)."""
    if dtype == "bfloat16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


class PlanningCost:
    """The normalised goal cost of action sequences from one observation (``z``, ``state``) to a goal.

    Built once per planning step: it rolls out the zero-action sequence of length ``horizon`` (one
    sample) to get the normaliser, then scores candidate batches with :meth:`__call__`.

    Args:
        model: the world model (:class:`duetwm.core.WorldModel`: ``views``, ``cost_normalization``, ``rollout``).
        z: current latents ``{view: [P, D]}`` in model space.
        state: current end-effector state ``[7]``.
        goal: goal latents ``{view: [P, D]}`` in model space.
        horizon: H.
        chunk_size: samples per rollout call.
        dtype: ``float32`` or ``bfloat16`` autocast of the rollouts.
        normalization: ``joint`` or ``per_view`` instead of the model's own rule (``None``: the model's).
    """

    def __init__(
        self,
        model: WorldModel,
        z: dict,
        state: torch.Tensor,
        goal: dict,
        horizon: int,
        chunk_size: int = 1024,
        dtype: str = "float32",
        normalization: str | None = None,
    ):
        self.model = model
        self.views = tuple(model.views)
        missing = [v for v in self.views if v not in z or v not in goal]
        if missing:
            raise ConfigError(
                f"planning needs latents and goal latents for view(s) {missing} (model views {self.views})"
            )
        # Rollouts run where the latents live (the model's device); sampling and the CEM update stay on
        # the CPU so that a seed gives the same candidates on every device.
        self.device = z[self.views[0]].device
        self.z = {v: z[v] for v in self.views}
        self.goal = {v: goal[v].to(self.device) for v in self.views}
        self.state = torch.as_tensor(state, dtype=torch.float32).to(self.device)
        if tuple(self.state.shape) != (7,):
            raise DataError(
                f"planning state has shape {tuple(self.state.shape)}, expected (7,) "
                "[x, y, z, roll, pitch, yaw, gripper]"
            )
        for v in self.views:
            if self.z[v].dim() != 2 or self.z[v].shape != self.goal[v].shape:
                raise DataError(
                    f"view {v!r}: current latents {tuple(self.z[v].shape)} and goal latents "
                    f"{tuple(self.goal[v].shape)} must both be [P, D]"
                )
        self.horizon = horizon
        self.chunk_size = chunk_size
        self.dtype = dtype
        self.normalization = normalization or model.cost_normalization
        zero = torch.zeros(1, horizon, 7, dtype=torch.float32)
        self.baseline = {v: c[0] for v, c in self.raw(zero).items()}  # {v: scalar}
        self.rollouts = 0  # number of sampled sequences scored (for FLOP accounting)

    @torch.no_grad()
    def raw(self, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """Un-normalised per-view costs ``{v: [B]}`` of ``actions [B, H, 7]``, rolled out in chunks."""
        out: dict[str, list[torch.Tensor]] = {v: [] for v in self.views}
        for start in range(0, actions.shape[0], self.chunk_size):
            a = actions[start : start + self.chunk_size].to(self.device)
            b = a.shape[0]
            z0 = {v: self.z[v].unsqueeze(0).expand(b, *self.z[v].shape) for v in self.views}  # [b, P, D]
            s0 = self.state.unsqueeze(0).expand(b, 7)
            with autocast(self.dtype, self.device):
                pred = self.model.rollout(z0, s0, a)  # {v: [b, H, P, D]}
            with record_function("plan/cost"):
                last = {v: pred[v][:, -1] for v in self.views}  # [b, P, D]
                for v, c in view_costs(last, self.goal).items():
                    out[v].append(c.float().cpu())
        return {v: torch.cat(cs) for v, cs in out.items()}

    @property
    def zero_cost(self) -> float:
        """The normalised cost of not moving (the baseline itself): 1 under ``joint``, one per view under
        ``per_view``."""
        return float(combine({v: c.reshape(1) for v, c in self.baseline.items()}, self.baseline, self.normalization))

    def __call__(self, actions: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Normalised costs ``[B]`` and the raw per-view costs ``{v: [B]}`` of ``actions [B, H, 7]``."""
        raw = self.raw(actions)
        self.rollouts += actions.shape[0]
        return combine(raw, self.baseline, self.normalization), raw
