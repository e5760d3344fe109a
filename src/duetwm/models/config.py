"""Configuration of the world models: cross-view blocks, predictor heads, loss."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.core import VIEWS
from duetwm.errors import check, check_at_least, check_positive

VARIANTS = ("duet", "single", "noxattn", "independent")


@dataclass
class ModelConfig:
    """World-model variant and sizes. Defaults are the paper's (V-JEPA 2-AC predictor heads) where it
    gives them; the cross-view block sizes are ours (marked "ours" below).

    Attributes:
        variant: ``duet`` (cross-view blocks + one head per view, trained jointly), ``single``
            (one view, see ``views``), ``noxattn`` (two heads trained jointly, no cross-view blocks) or
            ``independent`` (two single-view heads in one module with no shared parameters: what
            ``join_single_view`` makes of two separately trained single-view models).
        views: views the model predicts; ``("side", "wrist")`` for duet/noxattn/independent, one view
            for single.
        depth: predictor blocks per head (paper 24).
        width: predictor width (paper 1024).
        heads: attention heads of the predictor (paper 16, head dim 64).
        mlp_ratio: MLP hidden width / width of the predictor blocks (paper 4).
        xattn_depth: cross-view blocks per target view (duet only, >= 1 there; ignored otherwise).
            Ours: the paper does not give the number (default 2).
        xattn_heads: heads of the cross-view attention; its width is the encoder width, which must
            be divisible by it (checked when the model is built, where the encoder width is known). Ours.
        xattn_mlp_ratio: MLP hidden width / encoder width of the cross-view blocks. Ours.
        rope: rotary-position layout of the predictor heads: ``duet`` (pairs ``(i, i + hd/2)``, ours) or
            ``vjepa2`` (the official V-JEPA 2-AC layout, bit for bit, its frequency quirk included;
            needed to load or fine-tune its pretrained predictor, see ``duetwm.models.vjepa2_ac``).
        rope_theta: RoPE base frequency (V-JEPA 2-AC: 10000).
        max_frames: longest clip (frames) the predictor accepts (bounds rollouts: context + horizon).
        ar_steps: K, the autoregressive rollout length of the loss (paper 2).
        loss_norm: the distance of the loss's terms, per element: ``l1`` (paper eq. 4, V-JEPA 2-AC) or
            ``l2`` (squared error; ours). L1 is minimised by the median of what may come next, so a
            head that cannot yet tell which patches an action moves predicts "no change" for them;
            the squared error is minimised by the mean, which moves with the action as soon as the
            head knows that a move is likely.
        normalize_targets: layer-normalise encoder features (no affine; inputs and targets) as
            V-JEPA 2 does, so the L1 loss and planning costs are on a per-patch unit scale.
        normalize_predictions: layer-normalise every predicted frame the same way (V-JEPA 2-AC's
            ``normalize_reps``), so predictions live in the targets' space in teacher forcing, in the
            autoregressive steps (which feed them back) and in planning rollouts. Applies only with
            ``normalize_targets`` (raw targets have no normalised space to match).
        residual: predict the change instead of the frame: the head's output is added to its input
            latents (``z_t + f(...)``, the output map zero-initialised, so an untrained head predicts "no
            change"). Ours, not the paper's: a head narrower than the encoder (``width < enc_dim``)
            cannot even pass the latents through, and most patches do not change between frames.
        cost_normalization: how the planner normalises a dual-view cost: ``joint`` (paper eq. 7,
            ``(l_side + l_wrist) / (l_side0 + l_wrist0)``, for every variant including the independent
            baseline) or ``per_view`` (ours: each view's cost over its own zero-action cost, summed).
            Both are the same for a single view.
        action_dim / state_dim: 7 (xyz, roll-pitch-yaw, gripper).
        action_scale: per-dimension divisor applied to the actions before the action token's linear
            map (``None``: raw actions, as V-JEPA 2-AC). Raw end-effector deltas of a few centimetres
            barely move a briefly trained head; the CPU presets divide by the simulator's per-step
            limits (6 cm, 0.3 rad, 1) so every input lies in [-1, 1].
        state_encoding: ``raw`` (the 7-D state as is, V-JEPA 2-AC's input, needed for its official
            weights) or ``sincos`` (xyz, sin and cos of roll-pitch-yaw, gripper: 10 inputs). A gripper
            pointing down has roll near +-pi, where the raw Euler angle jumps by 2 pi between nearly equal
            poses; ``sincos`` is continuous there.
        condition_patches: also add the frame's action and state embeddings to each of its patch tokens
            (ours, default off as in V-JEPA 2-AC, whose patches see the action only through attention to
            the action token). A patch then knows the action from its first block on, instead of having to
            learn to look it up among P + 2 tokens; the tokens themselves are kept.
    """

    variant: Literal["duet", "single", "noxattn", "independent"] = "duet"
    views: tuple[str, ...] = VIEWS
    depth: int = 24
    width: int = 1024
    heads: int = 16
    mlp_ratio: float = 4.0
    xattn_depth: int = 2
    xattn_heads: int = 16
    xattn_mlp_ratio: float = 4.0
    rope: Literal["duet", "vjepa2"] = "duet"
    rope_theta: float = 10000.0
    max_frames: int = 64
    ar_steps: int = 2
    loss_norm: Literal["l1", "l2"] = "l1"
    normalize_targets: bool = True
    normalize_predictions: bool = True
    residual: bool = False
    cost_normalization: Literal["joint", "per_view"] = "joint"
    action_dim: int = 7
    state_dim: int = 7
    action_scale: tuple[float, ...] | None = None
    state_encoding: Literal["raw", "sincos"] = "raw"
    condition_patches: bool = False

    def __post_init__(self):
        check(self.variant in VARIANTS, "model.variant", self.variant, f"must be one of {list(VARIANTS)}")
        check(isinstance(self.views, (list, tuple)), "model.views", self.views, "must be a list of view names")
        self.views = tuple(self.views)
        check(
            len(self.views) >= 1 and all(v in VIEWS for v in self.views) and len(set(self.views)) == len(self.views),
            "model.views",
            self.views,
            f"views must be distinct names from {VIEWS}",
        )
        if self.variant == "single":
            check(len(self.views) == 1, "model.views", self.views, "a single-view model has exactly one view")
        else:
            check(self.views == VIEWS, "model.views", self.views, f"variant {self.variant!r} needs both views {VIEWS}")
        check_at_least(self, "model", 1, "depth", "heads", "xattn_heads", "ar_steps", "action_dim", "state_dim")
        check_at_least(self, "model", 2, "max_frames")
        check_at_least(self, "model", 0, "xattn_depth")
        check_positive(self, "model", "mlp_ratio", "xattn_mlp_ratio", "rope_theta")
        check(
            self.width >= 8 and self.width % self.heads == 0,
            "model.width",
            self.width,
            f"must be >= 8 and divisible by model.heads={self.heads}",
        )
        head_dim = self.width // self.heads
        check(
            head_dim >= 6 and head_dim % 2 == 0,
            "model.heads",
            self.heads,
            f"head dim width/heads={head_dim} must be even and >= 6 for 3-D RoPE (time, row, column)",
        )
        if self.variant == "duet":
            check(
                self.xattn_depth >= 1,
                "model.xattn_depth",
                self.xattn_depth,
                "duet needs at least one cross-view block (use variant 'noxattn' for none)",
            )
        check(self.loss_norm in ("l1", "l2"), "model.loss_norm", self.loss_norm, "must be 'l1' or 'l2'")
        check(self.rope in ("duet", "vjepa2"), "model.rope", self.rope, "must be 'duet' or 'vjepa2'")
        if self.action_scale is not None:
            check(
                isinstance(self.action_scale, (list, tuple)),
                "model.action_scale",
                self.action_scale,
                f"must be a list of {self.action_dim} positive numbers or null",
            )
            self.action_scale = tuple(float(v) for v in self.action_scale)
            check(
                len(self.action_scale) == self.action_dim and all(v > 0 for v in self.action_scale),
                "model.action_scale",
                self.action_scale,
                f"needs {self.action_dim} positive numbers",
            )
        check(
            self.cost_normalization in ("joint", "per_view"),
            "model.cost_normalization",
            self.cost_normalization,
            "must be 'joint' or 'per_view'",
        )
        check(
            self.state_encoding in ("raw", "sincos"),
            "model.state_encoding",
            self.state_encoding,
            "must be 'raw' or 'sincos'",
        )
        check(
            isinstance(self.condition_patches, bool),
            "model.condition_patches",
            self.condition_patches,
            "must be true or false",
        )
        if self.state_encoding == "sincos":
            check(
                self.state_dim == 7,
                "model.state_dim",
                self.state_dim,
                "state_encoding 'sincos' needs the 7-D [xyz, roll, pitch, yaw, gripper] state",
            )

    @property
    def state_inputs(self) -> int:
        """Inputs of the state token's linear map: 7 raw, or 10 with ``sincos`` (xyz, sin/cos rpy, gripper)."""
        return 10 if self.state_encoding == "sincos" else self.state_dim
