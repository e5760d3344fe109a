"""Meta's V-JEPA 2-AC predictor loaded into our heads, exactly (``vjepa2`` RoPE).

The official checkpoint file is ``{"encoder": ..., "predictor": ...}``; the predictor's keys (after any
``module.`` / ``backbone.`` prefixes) map one to one onto :class:`ActionConditionedPredictor`::

    predictor_embed          -> patch_embed        [W, D]   encoder width D -> predictor width W
    action_encoder           -> action_embed       [W, 7]
    state_encoder            -> state_embed        [W, 7]
    predictor_blocks.N.*     -> blocks.N.*         norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2
    predictor_norm           -> norm
    predictor_proj           -> out                [D, W]
    extrinsics_encoder       (ignored: the released model runs without camera extrinsics)

Width, depth, MLP ratio, action/state widths and the encoder width come from the tensor shapes. The head
count is not in any shape (``qkv`` is ``[3W, W]`` for every split): V-JEPA 2's predictors use head dim 64,
so ``heads`` defaults to ``W // 64`` (16 for the released 1024-wide predictor) and can be given.

The official forward returns the raw projection; its training and planning layer-normalise it
(``normalize_reps``). :func:`import_vjepa2_ac_predictor` returns the raw forward by default (so it can be
compared with the official module); ``vjepa2_ac_model_config(..., normalize_predictions=True)`` is what a
world model built around it uses.
"""

from __future__ import annotations

import re

import torch

from duetwm.errors import CheckpointError
from duetwm.models.config import ModelConfig

PREFIXES = ("module.", "backbone.")
IGNORED = ("extrinsics_encoder.",)
_RENAMES = (
    ("predictor_embed.", "patch_embed."),
    ("action_encoder.", "action_embed."),
    ("state_encoder.", "state_embed."),
    ("predictor_blocks.", "blocks."),
    ("predictor_norm.", "norm."),
    ("predictor_proj.", "out."),
)
_BLOCK_KEY = re.compile(
    r"^predictor_blocks\.(\d+)\.(norm1|attn\.qkv|attn\.proj|norm2|mlp\.fc1|mlp\.fc2)\.(weight|bias)$"
)
OFFICIAL_HEAD_DIM = 64


def strip_prefixes(state_dict: dict) -> dict:
    """Keys without leading ``module.`` / ``backbone.`` (in any order, repeated: DDP around a wrapper)."""
    out = {}
    for key, value in state_dict.items():
        k = key
        while k.startswith(PREFIXES):
            k = k.split(".", 1)[1]
        if k in out:
            raise CheckpointError(
                f"V-JEPA 2-AC predictor: keys {key!r} and another one both become {k!r} "
                f"without the {list(PREFIXES)} prefixes"
            )
        out[k] = value
    return out


def _tensor(sd: dict, key: str, ndim: int) -> torch.Tensor:
    if key not in sd:
        raise CheckpointError(f"V-JEPA 2-AC predictor: missing key {key!r} (have {sorted(sd)[:8]}...)")
    t = sd[key]
    if not isinstance(t, torch.Tensor) or t.dim() != ndim:
        shape = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        raise CheckpointError(f"V-JEPA 2-AC predictor: {key!r} must be a {ndim}-D tensor, got {shape}")
    return t


def infer_sizes(state_dict: dict, heads: int | None = None) -> dict:
    """``{"width", "depth", "heads", "mlp_ratio", "enc_dim", "action_dim", "state_dim"}`` from the tensors."""
    sd = strip_prefixes(state_dict)
    width, enc_dim = _tensor(sd, "predictor_embed.weight", 2).shape
    action_dim = _tensor(sd, "action_encoder.weight", 2).shape[1]
    state_dim = _tensor(sd, "state_encoder.weight", 2).shape[1]
    blocks = sorted({int(m.group(1)) for k in sd if (m := _BLOCK_KEY.match(k))})
    if not blocks:
        raise CheckpointError("V-JEPA 2-AC predictor: no 'predictor_blocks.N.*' keys")
    depth = blocks[-1] + 1
    if blocks != list(range(depth)):
        missing = sorted(set(range(depth)) - set(blocks))
        raise CheckpointError(f"V-JEPA 2-AC predictor: blocks {missing} missing (found 0..{depth - 1} partially)")
    hidden = _tensor(sd, "predictor_blocks.0.mlp.fc1.weight", 2).shape[0]
    if heads is None:
        if width % OFFICIAL_HEAD_DIM:
            raise CheckpointError(
                f"V-JEPA 2-AC predictor: width {width} is not a multiple of head dim "
                f"{OFFICIAL_HEAD_DIM}; pass heads= explicitly"
            )
        heads = width // OFFICIAL_HEAD_DIM
    if width % heads:
        raise CheckpointError(f"V-JEPA 2-AC predictor: heads={heads} does not divide width {width}")
    out_shape = tuple(_tensor(sd, "predictor_proj.weight", 2).shape)
    if out_shape != (enc_dim, width):
        raise CheckpointError(
            f"V-JEPA 2-AC predictor: predictor_proj.weight has shape {out_shape}, "
            f"expected ({enc_dim}, {width}) from predictor_embed"
        )
    return {
        "width": int(width),
        "depth": depth,
        "heads": int(heads),
        "mlp_ratio": hidden / width,
        "enc_dim": int(enc_dim),
        "action_dim": int(action_dim),
        "state_dim": int(state_dim),
    }


def vjepa2_ac_model_config(
    state_dict: dict,
    *,
    heads: int | None = None,
    normalize_predictions: bool = True,
    views: tuple[str, ...] = ("side",),
    max_frames: int = 64,
) -> tuple[ModelConfig, int]:
    """``(ModelConfig, enc_dim)`` of a single-view model whose head is the official predictor.

    ``vjepa2`` RoPE with theta 10000, raw actions and states (its convention), layer-normalised targets
    and, by default, predictions (its ``normalize_reps``).
    """
    n = infer_sizes(state_dict, heads)
    if n["action_dim"] != n["state_dim"]:
        raise CheckpointError(
            f"V-JEPA 2-AC predictor: action width {n['action_dim']} != state width "
            f"{n['state_dim']} (its state token maps the 7-D end-effector state)"
        )
    cfg = ModelConfig(
        variant="single",
        views=tuple(views),
        depth=n["depth"],
        width=n["width"],
        heads=n["heads"],
        mlp_ratio=n["mlp_ratio"],
        rope="vjepa2",
        rope_theta=10000.0,
        max_frames=max_frames,
        normalize_targets=True,
        normalize_predictions=normalize_predictions,
        action_dim=n["action_dim"],
        state_dim=n["state_dim"],
        action_scale=None,
        state_encoding="raw",
    )
    return cfg, n["enc_dim"]


def convert_state_dict(state_dict: dict) -> dict[str, torch.Tensor]:
    """Official predictor keys -> :class:`ActionConditionedPredictor` keys (``extrinsics_encoder`` dropped)."""
    out = {}
    for key, value in strip_prefixes(state_dict).items():
        if key.startswith(IGNORED):
            continue
        for old, new in _RENAMES:
            if key.startswith(old):
                out[new + key[len(old) :]] = value
                break
        else:
            raise CheckpointError(
                f"V-JEPA 2-AC predictor: unexpected key {key!r} (known prefixes: "
                f"{[o for o, _ in _RENAMES] + list(IGNORED)})"
            )
    return out


def load_into(predictor, state_dict: dict) -> None:
    """Copy the official weights into an existing head (``rope='vjepa2'``), naming any mismatch."""
    if getattr(predictor, "rope", None) != "vjepa2":
        raise CheckpointError(
            f"V-JEPA 2-AC weights need a head with model.rope='vjepa2', " f"got {getattr(predictor, 'rope', None)!r}"
        )
    ours = convert_state_dict(state_dict)
    want = predictor.state_dict()
    missing = sorted(set(want) - set(ours))
    unexpected = sorted(set(ours) - set(want))
    if missing or unexpected:
        raise CheckpointError(
            f"V-JEPA 2-AC predictor does not fit the head: missing {missing[:5]}, " f"unexpected {unexpected[:5]}"
        )
    for k, v in ours.items():
        if tuple(v.shape) != tuple(want[k].shape):
            raise CheckpointError(
                f"V-JEPA 2-AC predictor: {k!r} has shape {tuple(v.shape)}, the head " f"needs {tuple(want[k].shape)}"
            )
    predictor.load_state_dict(ours, strict=True)


def import_vjepa2_ac_predictor(
    state_dict: dict,
    patch_grid: tuple[int, int] = (16, 16),
    *,
    heads: int | None = None,
    normalize_predictions: bool = False,
    max_frames: int = 64,
):
    """The official predictor as an :class:`ActionConditionedPredictor` in ``vjepa2`` RoPE mode.

    ``predictor(z [B, T, P, D], actions [B, T, 7], states [B, T, 7])`` equals the official
    ``forward(z.flatten(1, 2), actions, states)`` viewed as ``[B, T, P, D]`` (raw projection unless
    ``normalize_predictions``). ``patch_grid`` is the encoder's (16 x 16 for ViT-g/16 at 256 px).
    """
    from duetwm.models.predictor import ActionConditionedPredictor

    if len(patch_grid) != 2 or any(int(g) < 1 for g in patch_grid):
        raise CheckpointError(f"patch_grid {patch_grid!r} must be (rows, cols) >= 1")
    cfg, enc_dim = vjepa2_ac_model_config(
        state_dict, heads=heads, normalize_predictions=normalize_predictions, max_frames=max_frames
    )
    first = next(iter(strip_prefixes(state_dict).values()))
    predictor = ActionConditionedPredictor(cfg, enc_dim, tuple(int(g) for g in patch_grid))
    load_into(predictor, state_dict)
    return predictor.to(first.device).eval()  # fp32 parameters whatever the file's dtype
