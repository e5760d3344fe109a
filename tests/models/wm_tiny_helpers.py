"""Tiny world-model configurations and inputs shared by the model tests (fast on 2 CPU cores)."""

import torch

from duetwm.models.config import ModelConfig
from duetwm.models.world_model import build_world_model

ENC_DIM, GRID = 16, (2, 3)
P = GRID[0] * GRID[1]


def tiny_model(variant="duet", views=("side", "wrist"), seed=0, **kw):
    torch.manual_seed(seed)
    opts = dict(depth=2, width=24, heads=2, xattn_depth=1, xattn_heads=2, max_frames=16)
    opts.update(kw)
    return build_world_model(ModelConfig(variant=variant, views=views, **opts), ENC_DIM, GRID)


def tiny_clip(views=("side", "wrist"), B=2, T=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    z = {v: torch.randn(B, T, P, ENC_DIM, generator=g) for v in views}
    states = torch.randn(B, T, 7, generator=g) * 0.3
    actions = torch.randn(B, T - 1, 7, generator=g) * 0.05
    return z, states, actions
