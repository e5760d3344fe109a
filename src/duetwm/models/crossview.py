"""Cross-view blocks (paper eq. 2): each view's latents query the other view's latents.

A block is pre-norm: ``x = x + proj(attn(Q=norm_q(x), K=V=norm_kv(other)))``, then
``x = x + mlp(norm(x))``. Its width is the encoder width, so the conditioned latents stay in the
encoder's space and the predictor heads consume them like raw latents. Side and wrist have separate
parameters. With several blocks both views are updated together: block ``i`` of the side stack reads
the wrist latents produced by block ``i - 1`` of the wrist stack and vice versa.

Cross-view attention works per frame: it mixes the two views of the same time step only.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from duetwm.models.predictor import LN_EPS, MLP, init_weights


class CrossAttention(nn.Module):
    """Queries from the target view, keys and values from the other view."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, context):
        B, L, C = x.shape  # [B, P, D] target view
        S = context.shape[1]  # [B, P', D] other view
        hd = C // self.heads
        q = self.q(x).view(B, L, self.heads, hd).transpose(1, 2)  # [B, H, P, hd]
        k, v = self.kv(context).view(B, S, 2, self.heads, hd).permute(2, 0, 3, 1, 4)  # [B, H, P', hd]
        y = F.scaled_dot_product_attention(q, k, v)  # [B, H, P, hd]
        return self.proj(y.transpose(1, 2).reshape(B, L, C))


class CrossViewBlock(nn.Module):
    """Pre-norm cross-attention + MLP block for one target view."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim, eps=LN_EPS)
        self.norm_kv = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = CrossAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, x, context):
        x = x + self.attn(self.norm_q(x), self.norm_kv(context))
        return x + self.mlp(self.norm2(x))


class CrossView(nn.Module):
    """One stack of ``depth`` cross-view blocks per target view (paper's C_phi_side, C_phi_wrist)."""

    def __init__(self, views: tuple[str, ...], dim: int, depth: int, heads: int, mlp_ratio: float):
        super().__init__()
        assert len(views) == 2, "cross-view blocks need exactly two views"
        self.views, self.dim, self.depth, self.heads = tuple(views), dim, depth, heads
        self.mlp_hidden = int(dim * mlp_ratio)
        self.stacks = nn.ModuleDict(
            {v: nn.ModuleList(CrossViewBlock(dim, heads, mlp_ratio) for _ in range(depth)) for v in views}
        )
        self._init_weights()

    def _init_weights(self):
        init_weights(self, self.stacks.values())

    def other(self, view: str) -> str:
        return self.views[1] if view == self.views[0] else self.views[0]

    def forward(self, z: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{view: [..., P, D]}`` -> cross-view-conditioned ``{view: [..., P, D]}`` (leading dims kept)."""
        lead = z[self.views[0]].shape[:-2]
        x = {v: z[v].reshape(-1, *z[v].shape[-2:]) for v in self.views}  # [B*, P, D]
        for i in range(self.depth):
            x = {v: self.stacks[v][i](x[v], x[self.other(v)]) for v in self.views}
        return {v: x[v].reshape(*lead, *x[v].shape[-2:]) for v in self.views}

    def flops(self, num_patches: int) -> int:
        """Forward FLOPs of one target view's stack for one frame of one sample."""
        p, d = num_patches, self.dim
        linear = p * (d * d + 2 * d * d + d * d + 2 * d * self.mlp_hidden)  # q, kv, proj, mlp (MACs)
        attn = 2 * p * p * d  # QK^T and AV (MACs)
        return 2 * self.depth * (linear + attn)
