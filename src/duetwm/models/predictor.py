"""The action-conditioned predictor head (the V-JEPA 2-AC architecture).

Per frame the tokens are ``[action, state, patch_1 .. patch_P]`` (N = P + 2 tokens): the action and
the state each go through their own linear map to the predictor width, the patch latents through a
linear map from the encoder width. Pre-norm transformer blocks attend block-causally over frames
(every token of frame t sees every token of frames <= t); with ``condition_patches`` the two
conditioning embeddings are also added to each patch token of their frame. Positions are 3-D RoPE on the patches
(time, row, column) and the time part only on the two conditioning tokens. A final norm and a linear
map back to the encoder width give the predicted next-frame patch latents.

Two RoPE layouts (``ModelConfig.rope``): ``duet`` rotates pairs ``(i, i + hd/2)``; ``vjepa2`` is the official
V-JEPA 2-AC layout (contiguous time / row / column chunks of the head dim, adjacent pairs ``(2i, 2i+1)``,
per-chunk frequencies laid out ``repeat(..., 2)`` so the two members of a pair turn by different angles,
columns scaled by ``rows / cols``), which its pretrained weights need.

Because attention is block-causal, the keys/values of earlier frames never change when a frame is
appended. :class:`KVCache` keeps them, so an autoregressive rollout processes only the new frame at
each step (``forward(..., cache=...)``); ``forward`` without a cache recomputes the whole sequence
(the reference path).

Reading order: config (``duetwm.models.config.ModelConfig``), RoPE, KV cache, attention, MLP, block,
predictor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from duetwm.models.config import ModelConfig

LN_EPS = 1e-6


# ----------------------------------------------------------------------------------------- RoPE


def rope_angles(head_dim: int, patch_grid: tuple[int, int], theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation angles of one frame's tokens, split into a spatial part and a per-frame time part.

    The head dimension is cut into three equal even chunks (time, row, column) of ``2 * (head_dim // 6)``
    dims; any remainder is left unrotated. Angles are per rotated pair (``head_dim / 2`` of them).
    Returns ``spatial [N, head_dim/2]`` (row/column angles of the patches, zero on the two conditioning
    tokens and on the time chunk) and ``time [N, head_dim/2]`` (angles for time position 1, on every token),
    so the angles of frame ``t`` are ``spatial + t * time``.
    """
    h, w = patch_grid
    n_pairs = head_dim // 2
    axis_pairs = head_dim // 6  # rotated pairs per axis
    freqs = 1.0 / theta ** (torch.arange(axis_pairs, dtype=torch.float64) / axis_pairs)  # [A]
    rows = torch.arange(h, dtype=torch.float64).repeat_interleave(w)  # [P] row-major
    cols = torch.arange(w, dtype=torch.float64).repeat(h)  # [P]
    n_tok = h * w + 2
    spatial = torch.zeros(n_tok, n_pairs, dtype=torch.float64)
    spatial[2:, axis_pairs : 2 * axis_pairs] = rows[:, None] * freqs  # conditioning tokens: no spatial part
    spatial[2:, 2 * axis_pairs : 3 * axis_pairs] = cols[:, None] * freqs
    time = torch.zeros(n_tok, n_pairs, dtype=torch.float64)
    time[:, :axis_pairs] = freqs  # every token, conditioning ones included
    return spatial.float(), time.float()


def rope_angles_vjepa2(head_dim: int, patch_grid: tuple[int, int], theta: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension rotation angles of the official V-JEPA 2-AC layout, as ``spatial, time [N, head_dim]``.

    The head dimension holds a time, a row and a column chunk of ``d = 2 * ((head_dim // 3) // 2)`` dims each,
    then unrotated dims. In a chunk, dim ``k`` turns by ``pos * f[k mod d/2]`` with ``f[j] = 1 / theta^(j / (d/2))``
    (the official ``repeat(..., 2)`` layout: dims ``2i`` and ``2i+1`` of a pair get different frequencies).
    Its spatial positions are scaled by ``grid_size / H`` and ``grid_size / W`` with ``grid_size`` the row count:
    rows unscaled, columns times ``rows / cols``. Conditioning tokens get the time chunk only.
    """
    h, w = patch_grid
    d = 2 * ((head_dim // 3) // 2)
    freqs = 1.0 / theta ** (torch.arange(d // 2, dtype=torch.float64) / (d // 2))  # [d/2]
    per_dim = freqs.repeat(2)  # [d]: f0..f_{d/2-1}, f0..f_{d/2-1}
    rows = torch.arange(h, dtype=torch.float64).repeat_interleave(w)  # [P] row-major (scale h / h = 1)
    cols = torch.arange(w, dtype=torch.float64).repeat(h) * (h / w)  # [P]
    n_tok = h * w + 2
    spatial = torch.zeros(n_tok, head_dim, dtype=torch.float64)
    spatial[2:, d : 2 * d] = rows[:, None] * per_dim
    spatial[2:, 2 * d : 3 * d] = cols[:, None] * per_dim
    time = torch.zeros(n_tok, head_dim, dtype=torch.float64)
    time[:, :d] = per_dim  # every token, conditioning ones included
    return spatial.float(), time.float()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate ``x [B, H, L, hd]`` by angles given as ``cos, sin [L, hd/2]`` (pairs = (i, i + hd/2))."""
    x1, x2 = x.chunk(2, dim=-1)  # [B, H, L, hd/2] each
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def apply_rope_adjacent(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """The official layout: ``x * cos + rot(x) * sin`` with ``cos, sin [L, hd]`` per dim and
    ``rot(x)[2i], rot(x)[2i+1] = -x[2i+1], x[2i]`` (adjacent pairs)."""
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)  # [B, H, L, hd/2] each
    rot = torch.stack((-x2, x1), dim=-1).flatten(-2)  # [B, H, L, hd]
    return x * cos + rot * sin


def swap_halves(x: torch.Tensor) -> torch.Tensor:
    """``[..., hd]`` -> its halves swapped, ``[x2, x1]`` (the partners of the ``duet`` pairs ``(i, i + hd/2)``)."""
    return x.unflatten(-1, (2, -1)).flip(-2).flatten(-2)


def swap_adjacent(x: torch.Tensor) -> torch.Tensor:
    """``[..., hd]`` -> each adjacent pair swapped, ``x[2i+1], x[2i]`` (the ``vjepa2`` pairs' partners)."""
    return x.unflatten(-1, (-1, 2)).flip(-1).flatten(-2)


@dataclass(frozen=True)
class RopeLayout:
    """One RoPE layout: its angles, its reference rotation, and the table form the attention applies.

    The attention rotates with ``x * cos_t + swap(x) * sin_t`` (:func:`rotate`), where the tables
    ``cos_t, sin_t [L, hd]`` are per head dimension and ``sin_t`` carries each pair's sign; this is
    :attr:`apply` written as two whole-vector products, which runs in far fewer passes over memory.

    Attributes:
        angles: ``(head_dim, patch_grid, theta) -> spatial, time`` angles of one frame's tokens.
        apply: the reference rotation ``(x, cos, sin) -> x`` with ``cos, sin`` as :attr:`angles` gives them.
        swap: ``x -> the partner of each dimension in its pair``.
        pairs_in_halves: pairs are ``(i, i + hd/2)`` with angles per pair (``duet``), else adjacent
            ``(2i, 2i+1)`` with angles per dimension (``vjepa2``).
    """

    angles: object
    apply: object
    swap: object
    pairs_in_halves: bool

    def tables(self, ang: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Angles ``[L, hd/2]`` (halves) or ``[L, hd]`` (adjacent) -> ``cos_t, sin_t [L, hd]`` for :func:`rotate`."""
        if self.pairs_in_halves:
            cos, sin = ang.cos(), ang.sin()
            return torch.cat([cos, cos], -1), torch.cat([-sin, sin], -1)
        sign = torch.tensor([-1.0, 1.0], dtype=ang.dtype, device=ang.device).repeat(ang.shape[-1] // 2)
        return ang.cos(), ang.sin() * sign


def rotate(x: torch.Tensor, cos_t: torch.Tensor, sin_t: torch.Tensor, swap) -> torch.Tensor:
    """RoPE from per-dimension tables (:meth:`RopeLayout.tables`): ``x * cos_t + swap(x) * sin_t``."""
    return torch.addcmul(x * cos_t, swap(x), sin_t)


ROPE_LAYOUTS = {
    "duet": RopeLayout(rope_angles, apply_rope, swap_halves, pairs_in_halves=True),
    "vjepa2": RopeLayout(rope_angles_vjepa2, apply_rope_adjacent, swap_adjacent, pairs_in_halves=False),
}


# ------------------------------------------------------------------------------------- KV cache


@dataclass
class KVCache:
    """Keys and values of the frames a predictor has already processed, per block.

    ``keys[i]``/``values[i]`` are ``[B, heads, frames * N, head_dim]`` (RoPE already applied to keys).
    The cache is functional: :meth:`ActionConditionedPredictor.forward` returns a new one, so it can be
    used under autograd (the training loss's autoregressive steps) as well as in inference.
    """

    keys: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)
    frames: int = 0


# ------------------------------------------------------------------------------------ the blocks


class Attention(nn.Module):
    """Multi-head self-attention with qkv bias, RoPE, an explicit mask and an optional KV cache."""

    def __init__(self, width: int, heads: int, rope: str = "duet"):
        super().__init__()
        self.heads = heads
        self.swap = ROPE_LAYOUTS[rope].swap
        self.qkv = nn.Linear(width, 3 * width, bias=True)
        self.proj = nn.Linear(width, width)

    def forward(self, x, cos, sin, mask=None, past_kv=None):
        """``x [B, L, C]``; ``cos, sin [L, 2, heads, hd]``: the RoPE tables (:func:`rotate`) for q and k."""
        B, L, C = x.shape  # L = new tokens
        qkv = self.qkv(x).view(B, L, 3, self.heads, C // self.heads)  # [B, L, 3, H, hd]
        qk = rotate(qkv[:, :, :2], cos, sin, self.swap)  # q and k rotated together, [B, L, 2, H, hd]
        q, k = qk.permute(2, 0, 3, 1, 4)  # [B, H, L, hd] views
        v = qkv[:, :, 2].transpose(1, 2)  # [B, H, L, hd]
        if past_kv is not None:
            k = torch.cat([past_kv[0], k], dim=2)  # [B, H, L_past + L, hd]
            v = torch.cat([past_kv[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [B, H, L, hd], laid out as [B, L, H, hd]
        return self.proj(y.transpose(1, 2).reshape(B, L, C)), (k, v)


class MLP(nn.Module):
    """Linear -> GELU -> linear."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm(x))``, then ``x + mlp(norm(x))``."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, rope: str = "duet"):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, eps=LN_EPS)
        self.attn = Attention(width, heads, rope)
        self.norm2 = nn.LayerNorm(width, eps=LN_EPS)
        self.mlp = MLP(width, int(width * mlp_ratio))

    def forward(self, x, cos, sin, mask=None, past_kv=None):
        y, kv = self.attn(self.norm1(x), cos, sin, mask, past_kv)
        x = x + y
        x = x + self.mlp(self.norm2(x))
        return x, kv


def init_weights(module: nn.Module, stacks) -> None:
    """Truncated-normal(0.02) linears, zero biases, unit LayerNorms; in each stack of blocks, block i's
    residual projections (``attn.proj``, ``mlp.fc2``) are scaled by 1/sqrt(2 * (i + 1))."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    with torch.no_grad():
        for stack in stacks:
            for i, blk in enumerate(stack):
                blk.attn.proj.weight.div_(math.sqrt(2.0 * (i + 1)))
                blk.mlp.fc2.weight.div_(math.sqrt(2.0 * (i + 1)))


# ----------------------------------------------------------------------------------- the predictor


class ActionConditionedPredictor(nn.Module):
    """One view's predictor head: ``(z_t, a_t, s_t)`` for frames ``t < T`` -> predicted ``z_{t+1}``."""

    def __init__(self, cfg: ModelConfig, enc_dim: int, patch_grid: tuple[int, int]):
        super().__init__()
        self.enc_dim, self.patch_grid = enc_dim, tuple(patch_grid)
        self.num_patches = patch_grid[0] * patch_grid[1]
        self.tokens_per_frame = self.num_patches + 2
        self.width, self.depth, self.heads, self.max_frames = cfg.width, cfg.depth, cfg.heads, cfg.max_frames
        self.mlp_hidden = int(cfg.width * cfg.mlp_ratio)
        self.action_dim, self.state_dim = cfg.action_dim, cfg.state_dim
        self.state_encoding = cfg.state_encoding
        self.condition_patches = cfg.condition_patches
        scale = torch.tensor(cfg.action_scale if cfg.action_scale is not None else [1.0] * cfg.action_dim)
        self.register_buffer("action_scale", scale, persistent=False)  # [7], from the config
        self.action_embed = nn.Linear(cfg.action_dim, cfg.width)
        self.state_embed = nn.Linear(cfg.state_inputs, cfg.width)
        self.patch_embed = nn.Linear(enc_dim, cfg.width)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio, cfg.rope) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width, eps=LN_EPS)
        self.out = nn.Linear(cfg.width, enc_dim)
        self.normalize_output = cfg.normalize_predictions and cfg.normalize_targets
        self.residual = cfg.residual
        self.rope = cfg.rope
        spatial, time = ROPE_LAYOUTS[cfg.rope].angles(cfg.width // cfg.heads, self.patch_grid, cfg.rope_theta)
        self.register_buffer("rope_spatial", spatial, persistent=False)  # [N, hd/2] (duet) or [N, hd] (vjepa2)
        self.register_buffer("rope_time", time, persistent=False)  # same shape
        self._init_weights()

    def _init_weights(self):
        init_weights(self, [self.blocks])
        if self.residual:  # an untrained residual head predicts exactly "no change"
            nn.init.zeros_(self.out.weight)

    def _state_inputs(self, states: torch.Tensor) -> torch.Tensor:
        """``[B, T, 7]`` states -> the state token's inputs (``[B, T, 10]`` with ``sincos``)."""
        if self.state_encoding == "raw":
            return states
        rpy = states[..., 3:6]
        return torch.cat([states[..., :3], rpy.sin(), rpy.cos(), states[..., 6:]], dim=-1)

    def _rope(self, first_frame: int, frames: int, dtype: torch.dtype):
        """RoPE tables ``cos, sin [frames * N, 2, heads, hd]`` (q and k of every head, see :func:`rotate`) for
        frames ``first_frame .. first_frame + frames - 1``."""
        t = torch.arange(first_frame, first_frame + frames, device=self.rope_time.device, dtype=torch.float32)
        # angles in fp32 even if the module was cast to bf16 (positions up to max_frames need the precision)
        ang = self.rope_spatial.float()[None] + t[:, None, None] * self.rope_time.float()[None]  # [F, N, hd/2|hd]
        cos, sin = ROPE_LAYOUTS[self.rope].tables(ang.reshape(frames * self.tokens_per_frame, -1))  # [L, hd]
        # dense over (q|k, head): the rotation then broadcasts over the batch only, its fastest form
        shape = (cos.shape[0], 2, self.heads, cos.shape[1])
        return (
            cos.to(dtype)[:, None, None].expand(shape).contiguous(),
            sin.to(dtype)[:, None, None].expand(shape).contiguous(),
        )

    def _mask(self, past_frames: int, frames: int, device) -> torch.Tensor | None:
        """Block-causal boolean mask ``[frames * N, (past + frames) * N]`` (True = may attend)."""
        if frames == 1:
            return None  # one new frame sees all earlier frames and itself: nothing to mask
        n = self.tokens_per_frame
        q_frame = torch.arange(past_frames, past_frames + frames, device=device).repeat_interleave(n)
        k_frame = torch.arange(past_frames + frames, device=device).repeat_interleave(n)
        return q_frame[:, None] >= k_frame[None, :]

    def forward(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        states: torch.Tensor,
        cache: KVCache | None = None,
        use_cache: bool = False,
    ):
        """Predict the next latents of each given frame.

        Args:
            z: ``[B, T, P, D]`` (conditioned) latents of T frames, which follow the ``cache.frames``
                frames already in ``cache`` (if given).
            actions: ``[B, T, 7]``, the action taken at each of these frames.
            states: ``[B, T, 7]``, the end-effector state at each of these frames.
            cache: keys/values of earlier frames; the new frames attend to them.
            use_cache: also return the cache extended by these frames.
        Returns:
            ``[B, T, P, D]`` predicted latents of the frames after each given frame, and the extended
            :class:`KVCache` when ``use_cache`` (or ``cache``) is given.
        """
        B, T, P, D = z.shape
        past = cache.frames if cache is not None else 0
        if B > 1 and z.stride(0) == 0:  # one observation expanded to all samples (planning): embed it once
            patches = self.patch_embed(z[:1]).expand(B, -1, -1, -1)
        else:
            patches = self.patch_embed(z)  # [B, T, P, W]
        action_tok = self.action_embed(actions / self.action_scale.to(actions.dtype))[:, :, None]  # [B, T, 1, W]
        state_tok = self.state_embed(self._state_inputs(states))[:, :, None]  # [B, T, 1, W]
        if self.condition_patches:
            patches = patches + action_tok + state_tok  # [B, T, P, W]
        x = torch.cat([action_tok, state_tok, patches], dim=2)  # [B, T, N, W]
        x = x.reshape(B, T * self.tokens_per_frame, self.width)  # [B, T*N, W]
        cos, sin = self._rope(past, T, x.dtype)
        mask = self._mask(past, T, x.device)
        new_k, new_v = [], []
        for i, blk in enumerate(self.blocks):
            past_kv = (cache.keys[i], cache.values[i]) if cache is not None else None
            x, (k, v) = blk(x, cos, sin, mask, past_kv)
            new_k.append(k)
            new_v.append(v)
        x = x.view(B, T, self.tokens_per_frame, self.width)[:, :, 2:]  # [B, T, P, W] patch tokens only
        out = self.out(self.norm(x))  # [B, T, P, D]
        if self.residual:
            out = out + z  # the head predicts the change of its input latents
        if self.normalize_output:  # into the layer-normalised space of the targets (no affine)
            out = F.layer_norm(out, (out.shape[-1],))
        if use_cache or cache is not None:
            return out, KVCache(new_k, new_v, past + T)
        return out

    def flops(self, new_frames: int = 1, past_frames: int = 0) -> int:
        """Forward FLOPs for one sample: ``new_frames`` frames after ``past_frames`` cached ones.

        Matrix multiplies count 2 FLOPs per multiply-add; attention counts the dense score and value
        products the kernel computes (QK^T and AV over all keys, masked or not).
        """
        n, p, w = self.tokens_per_frame, self.num_patches, self.width
        tokens = new_frames * n
        keys = (past_frames + new_frames) * n
        embed = new_frames * (p * self.enc_dim * w + (self.action_dim + self.state_embed.in_features) * w)
        per_block = tokens * (3 * w * w + w * w + 2 * w * self.mlp_hidden)
        out = new_frames * p * w * self.enc_dim
        attn = self.depth * 2 * tokens * keys * w
        return 2 * (embed + self.depth * per_block + out) + 2 * attn
