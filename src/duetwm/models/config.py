"""Configuration of the world models: cross-view blocks, predictor heads, loss."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.errors import check

VIEWS = ("side", "wrist")


@dataclass
class ModelConfig:
    """World-model variant and sizes. Defaults are the paper's (V-JEPA 2-AC predictor heads).

    Attributes:
        variant: ``duet`` (cross-view blocks + one head per view, trained jointly), ``single``
            (one view, see ``views``), ``noxattn`` (two heads trained jointly, no cross-view blocks).
            The independent dual-view baseline is two ``single`` runs combined at planning time.
        views: views the model predicts; ``("side", "wrist")`` for duet/noxattn, one view for single.
        depth: predictor blocks per head (paper 24).
        width: predictor width (paper 1024).
        heads: attention heads of the predictor (paper 16, head dim 64).
        mlp_ratio: MLP hidden width / width (paper 4).
        xattn_depth: cross-view blocks per view (duet only).
        xattn_heads: heads of the cross-view attention; its width is the encoder width.
        rope_theta: RoPE base frequency.
        max_frames: longest clip (frames) the time RoPE is built for.
        ar_steps: K, the autoregressive rollout length of the loss (paper 2).
        normalize_targets: layer-normalise encoder features (inputs and targets) as V-JEPA 2 does.
        action_dim / state_dim: 7 (xyz, roll-pitch-yaw, gripper).
    """

    variant: Literal["duet", "single", "noxattn"] = "duet"
    views: tuple[str, ...] = VIEWS
    depth: int = 24
    width: int = 1024
    heads: int = 16
    mlp_ratio: float = 4.0
    xattn_depth: int = 2
    xattn_heads: int = 16
    rope_theta: float = 10000.0
    max_frames: int = 64
    ar_steps: int = 2
    normalize_targets: bool = True
    action_dim: int = 7
    state_dim: int = 7

    def __post_init__(self):
        self.views = tuple(self.views)
        check(all(v in VIEWS for v in self.views) and len(set(self.views)) == len(self.views),
              "model.views", self.views, f"views must be distinct names from {VIEWS}")
        if self.variant == "single":
            check(len(self.views) == 1, "model.views", self.views, "a single-view model has exactly one view")
        else:
            check(self.views == VIEWS, "model.views", self.views, f"variant {self.variant!r} needs both views {VIEWS}")
        check(self.depth >= 1, "model.depth", self.depth, "must be >= 1")
        check(self.width >= 8 and self.width % self.heads == 0, "model.width", self.width,
              f"must be >= 8 and divisible by model.heads={self.heads}")
        check((self.width // self.heads) % 2 == 0, "model.heads", self.heads, "head dim must be even for RoPE")
        check(self.mlp_ratio > 0, "model.mlp_ratio", self.mlp_ratio, "must be > 0")
        check(self.xattn_depth >= 0, "model.xattn_depth", self.xattn_depth, "must be >= 0")
        check(self.xattn_heads >= 1, "model.xattn_heads", self.xattn_heads, "must be >= 1")
        check(self.ar_steps >= 1, "model.ar_steps", self.ar_steps, "must be >= 1")
        check(self.max_frames >= 2, "model.max_frames", self.max_frames, "must be >= 2")
