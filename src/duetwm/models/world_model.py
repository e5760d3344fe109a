"""World models behind one planner-facing interface: DUET, single-view, no-cross-attention, independent.

``WorldModel`` composes optional cross-view blocks (``duet``) with one action-conditioned predictor
head per view. Latents flow as follows (P patches, D encoder width)::

    z_t^v [B, P, D] --(cross-view, per frame, duet only)--> z~_t^v [B, P, D]
    (z~_{1..t}^v, a_{1..t}, s_{1..t}) --(predictor head v, block-causal)--> z^_{t+1}^v [B, P, D]

In a rollout the predictions of both views are fed back, in DUET through the cross-view blocks again,
and the state is propagated from the actions with ``duetwm.geometry.apply_action``. The frozen encoder
is attached but never registered as a submodule: it is not in ``parameters()`` nor ``state_dict()``.

``join_single_view`` combines separately trained single-view models into one dual-view model with the
same interface (the planner normalises its dual-view cost jointly, paper eq. 7, unless asked otherwise).
"""

from __future__ import annotations

import dataclasses
import inspect

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.profiler import record_function

from duetwm import geometry
from duetwm.core import VIEWS
from duetwm.errors import ConfigError, DataError, DuetError, check
from duetwm.models.config import ModelConfig
from duetwm.models.crossview import CrossView
from duetwm.models.loss import prediction_loss
from duetwm.models.predictor import ActionConditionedPredictor


def _check_latents(z: dict, views, num_patches: int, dim: int, frame_axis: bool, where: str) -> None:
    """Raise :class:`DataError` unless ``z`` has every view with shape ``[B, (T,) P, D]``."""
    if not isinstance(z, dict):
        raise DataError(f"{where}: latents must be a dict {{view: tensor}}, got {type(z).__name__}")
    missing = [v for v in views if v not in z]
    if missing:
        raise DataError(f"{where}: latents lack view(s) {missing} (have {sorted(z)})")
    nd = 4 if frame_axis else 3
    want = "[B, T, P, D]" if frame_axis else "[B, P, D]"
    for v in views:
        shape = tuple(z[v].shape)
        if len(shape) != nd or shape[-2] != num_patches or shape[-1] != dim:
            raise DataError(
                f"{where}: latents['{v}'] has shape {shape}, expected {want} with " f"P={num_patches}, D={dim}"
            )


def layer_norm_features(z: torch.Tensor) -> torch.Tensor:
    """Layer-normalise features ``[..., D]`` over the channel dim in float32 (no affine), as V-JEPA 2's targets."""
    return F.layer_norm(z.float(), z.shape[-1:])


def _check_vec(x: torch.Tensor, name: str, shape: tuple, where: str) -> None:
    if tuple(x.shape) != tuple(shape):
        raise DataError(f"{where}: {name} has shape {tuple(x.shape)}, expected {tuple(shape)}")


class WorldModel(nn.Module):
    """DUET / single-view / no-cross-attention / independent world model (``cfg.variant``).

    Implements :class:`duetwm.core.WorldModel` (``views``, ``cost_normalization``, ``encode``, ``rollout``).
    """

    needs_state = False  # latents come from the images

    def __init__(self, cfg: ModelConfig, enc_dim: int, patch_grid: tuple[int, int]):
        super().__init__()
        self.cfg = cfg
        self.views = tuple(cfg.views)
        self.enc_dim = int(enc_dim)
        self.patch_grid = (int(patch_grid[0]), int(patch_grid[1]))
        self.num_patches = self.patch_grid[0] * self.patch_grid[1]
        self.tokens_per_frame = self.num_patches + 2
        self.cost_normalization = cfg.cost_normalization
        self.crossview = (
            CrossView(self.views, enc_dim, cfg.xattn_depth, cfg.xattn_heads, cfg.xattn_mlp_ratio)
            if cfg.variant == "duet"
            else None
        )
        self.predictors = nn.ModuleDict(
            {v: ActionConditionedPredictor(cfg, enc_dim, self.patch_grid) for v in self.views}
        )
        self.__dict__["_encoder"] = None  # plain attribute: never a submodule, never in state_dict

    # ------------------------------------------------------------------------------ encoder side

    @property
    def encoder(self):
        """The attached frozen encoder (or ``None``); not part of this module's parameters."""
        return self.__dict__["_encoder"]

    def attach_encoder(self, encoder) -> None:
        """Attach a frozen encoder for :meth:`encode`; its width and patch grid must match the model."""
        if encoder is not None:
            dim, grid = int(encoder.dim), tuple(int(g) for g in encoder.patch_grid)
            if dim != self.enc_dim or grid != self.patch_grid:
                raise ConfigError(
                    f"encoder {getattr(encoder, 'name', '?')!r} gives dim {dim}, grid {grid} but the "
                    f"model was built for dim {self.enc_dim}, grid {self.patch_grid}"
                )
        self.__dict__["_encoder"] = encoder

    def __getstate__(self):
        """Pickling / ``copy.deepcopy`` leave the frozen encoder out (re-attach it where needed)."""
        state = self.__dict__.copy()
        state["_encoder"] = None
        return state

    def latents(self, feats: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw encoder features ``{view: [..., P, D]}`` -> model space (layer norm without affine)."""
        if not self.cfg.normalize_targets:
            return {v: feats[v] for v in self.views}
        return {v: layer_norm_features(feats[v]) for v in self.views}

    @torch.no_grad()
    def encode(self, images: dict[str, torch.Tensor], states: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Images ``{view: [B, 3, H, W]}`` -> model-space latents ``{view: [B, P, D]}`` via the frozen encoder
        (``states`` are not used)."""
        enc = self.encoder
        if enc is None:
            raise DuetError(
                "this world model has no encoder attached: build it with "
                "build_world_model(..., encoder=build_encoder(cfg.encoder)) or load it with "
                "load_world_model(..., with_encoder=True)"
            )
        missing = [v for v in self.views if v not in images]
        if missing:
            raise DataError(f"encode: images lack view(s) {missing} (have {sorted(images)})")
        p = next(self.parameters())
        feats = {}
        for v in self.views:
            f = enc.encode(images[v]).to(device=p.device, dtype=torch.float32)  # [B, P, D]
            # encoders run under inference_mode; a clone makes a normal tensor that autograd may save
            feats[v] = f.clone() if f.is_inference() else f
        return self.latents(feats)

    # ----------------------------------------------------------------------------- the dynamics

    def condition(self, z: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Cross-view conditioning ``{view: [..., P, D]}`` -> ``{view: [..., P, D]}`` (identity without blocks)."""
        if self.crossview is None:
            return {v: z[v] for v in self.views}
        if all(z[v].dim() >= 3 and z[v].shape[0] > 1 and z[v].stride(0) == 0 for v in self.views):
            # a batch expanded from one sample (the planner's z0 for all samples): compute it once
            one = self.crossview({v: z[v][:1] for v in self.views})
            return {v: one[v].expand_as(z[v]).contiguous() for v in self.views}  # dense: faster matmuls
        return self.crossview(z)

    def forward_clip(self, z: dict[str, torch.Tensor], states: torch.Tensor, actions: torch.Tensor):
        """Teacher-forced one-step predictions of frames 2..T.

        ``z {view: [B, T, P, D]}``, ``states [B, T, 7]``, ``actions [B, T-1, 7]`` ->
        ``{view: [B, T-1, P, D]}`` where entry t is the prediction of frame t+1 from the true frames <= t.
        """
        _check_latents(z, self.views, self.num_patches, self.enc_dim, True, "forward_clip")
        B, T = z[self.views[0]].shape[:2]
        if T < 2 or T > self.cfg.max_frames:
            raise DataError(f"forward_clip: clips need 2..{self.cfg.max_frames} frames (model.max_frames), got {T}")
        _check_vec(states, "states", (B, T, self.cfg.state_dim), "forward_clip")
        _check_vec(actions, "actions", (B, T - 1, self.cfg.action_dim), "forward_clip")
        zc = self.condition({v: z[v][:, :-1] for v in self.views})  # {v: [B, T-1, P, D]}
        return {v: self.predictors[v](zc[v], actions, states[:, :-1]) for v in self.views}

    def forward(self, z, states, actions, detach_terms: bool = True):
        """The training loss, ``(total, terms)``: wrappers such as DDP see the whole step as one forward."""
        return self.loss(z, states, actions, detach_terms=detach_terms)

    def rollout_teacher_states(self, z0: dict[str, torch.Tensor], states: torch.Tensor, actions: torch.Tensor):
        """KV-cached autoregressive rollout with given input states (the loss uses the clip's states).

        ``z0 {view: [B, P, D]}``, ``states [B, H, 7]`` (state at each input frame: s_0 .. s_{H-1}),
        ``actions [B, H, 7]`` -> ``{view: [B, H, P, D]}`` (predicted frames 1..H).
        """
        H = actions.shape[1]
        cache = {v: None for v in self.views}
        zt = z0
        out = {v: [] for v in self.views}
        for h in range(H):
            zc = self.condition(zt)  # predicted latents of both views pass through cross-view again
            nxt = {}
            for v in self.views:
                pred, cache[v] = self.predictors[v](
                    zc[v][:, None], actions[:, h : h + 1], states[:, h : h + 1], cache=cache[v], use_cache=True
                )  # [B, 1, P, D]
                nxt[v] = pred[:, 0]
                out[v].append(pred[:, 0])
            zt = nxt
        return {v: torch.stack(out[v], dim=1) for v in self.views}

    def _rollout_inputs(self, z0, s0, actions, where):
        _check_latents(z0, self.views, self.num_patches, self.enc_dim, False, where)
        B = z0[self.views[0]].shape[0]
        check(
            self.cfg.state_dim == 7 and self.cfg.action_dim == 7,
            "model.state_dim",
            self.cfg.state_dim,
            "rollouts propagate 7-D end-effector states (geometry.apply_action)",
        )
        if actions.dim() != 3 or actions.shape[0] != B or actions.shape[2] != 7:
            raise DataError(f"{where}: actions has shape {tuple(actions.shape)}, expected [B={B}, H, 7]")
        _check_vec(s0, "s0", (B, 7), where)
        H = actions.shape[1]
        if H < 1 or H + 1 > self.cfg.max_frames:
            raise DataError(f"{where}: horizon {H} must be in 1..{self.cfg.max_frames - 1} (model.max_frames)")
        # propagate in float64 (rotation composition), feed the heads in their parameter dtype
        s64, a64 = s0.double(), actions.double()
        states = torch.cat([s64[:, None], geometry.rollout_states(s64, a64)[:, :-1]], dim=1)  # [B, H, 7]
        dtype = next(self.parameters()).dtype
        return states.to(dtype), actions.to(dtype)

    def rollout(self, z0: dict[str, torch.Tensor], s0: torch.Tensor, actions: torch.Tensor):
        """Autoregressive rollout with a KV cache (the planner's call).

        ``z0 {view: [B, P, D]}`` model-space latents, ``s0 [B, 7]``, ``actions [B, H, 7]`` ->
        ``{view: [B, H, P, D]}`` predicted latents after each action. States follow ``apply_action``
        (computed in float64; ``s0``/``actions`` of any float dtype are accepted).
        """
        with record_function("rollout/states"):
            states, actions = self._rollout_inputs(z0, s0, actions, "rollout")
        return self.rollout_teacher_states(z0, states, actions)

    def rollout_naive(self, z0: dict[str, torch.Tensor], s0: torch.Tensor, actions: torch.Tensor):
        """Reference rollout: at every step recompute all frames (cross-view and heads), views one by one."""
        states, actions = self._rollout_inputs(z0, s0, actions, "rollout_naive")
        H = actions.shape[1]
        frames = {v: [z0[v]] for v in self.views}  # raw (unconditioned) latents of frames 0..h
        for h in range(H):
            seq = {v: torch.stack(frames[v], dim=1) for v in self.views}  # [B, h+1, P, D]
            zc = self.condition(seq)
            for v in self.views:
                pred = self.predictors[v](zc[v], actions[:, : h + 1], states[:, : h + 1])  # [B, h+1, P, D]
                frames[v].append(pred[:, -1])
        return {v: torch.stack(frames[v][1:], dim=1) for v in self.views}

    def loss(self, z, states, actions, detach_terms: bool = True):
        """Paper eq. 4: ``(total, {"side/tf", "side/ar", "wrist/tf", "wrist/ar"})`` (see ``models.loss``)."""
        return prediction_loss(self, z, states, actions, detach_terms=detach_terms)

    # ------------------------------------------------------------------- optimiser and accounting

    def configure_optimizer(self, weight_decay: float, lr: float, betas=(0.9, 0.999)) -> torch.optim.AdamW:
        """AdamW with weight decay on 2-D weights (linear maps) only; none on norms and biases."""
        params = [p for p in self.parameters() if p.requires_grad]
        decay = [p for p in params if p.dim() >= 2]
        no_decay = [p for p in params if p.dim() < 2]
        groups = [
            {"params": decay, "weight_decay": weight_decay, "name": "decay"},
            {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"},
        ]
        extra = {}
        if params and params[0].device.type == "cuda" and "fused" in inspect.signature(torch.optim.AdamW).parameters:
            extra["fused"] = True
        return torch.optim.AdamW(groups, lr=lr, betas=tuple(betas), **extra)

    def clip_groups(self) -> list[list[nn.Parameter]]:
        """The parameter groups whose gradient norm is clipped together: all trainable parameters (the
        global norm), or each head on its own for the ``independent`` variant, so that it trains exactly
        like two separate single-view runs."""
        heads = [self.predictors[v] for v in self.views] if self.cfg.variant == "independent" else [self]
        return [[p for p in m.parameters() if p.requires_grad] for m in heads]

    def param_counts(self) -> dict[str, int]:
        """Parameters per component: ``xattn/<view>`` stacks and ``predictor/<view>`` heads."""
        counts = {}
        if self.crossview is not None:
            for v in self.views:
                counts[f"xattn/{v}"] = sum(p.numel() for p in self.crossview.stacks[v].parameters())
        for v in self.views:
            counts[f"predictor/{v}"] = sum(p.numel() for p in self.predictors[v].parameters())
        return counts

    def flops_per_step(self, context_frames: int = 1) -> dict[str, int]:
        """Forward FLOPs of one rollout step per sample and view.

        One step processes the newest frame (cross-view blocks of that view on it, then the head on its
        N tokens) attending to ``context_frames`` frames in total (cached ones + the new one).
        """
        out = {}
        for v in self.views:
            f = self.predictors[v].flops(new_frames=1, past_frames=context_frames - 1)
            if self.crossview is not None:
                f += self.crossview.flops(self.num_patches)
            out[v] = f
        return out

    def flops_per_rollout(self, horizon: int) -> int:
        """Forward FLOPs of a KV-cached rollout of ``horizon`` steps for one sample, all views."""
        return sum(sum(self.flops_per_step(h + 1).values()) for h in range(horizon))

    def flops_per_clip(self, frames: int) -> int:
        """Forward FLOPs of the training loss for one clip of ``frames`` frames, all views.

        Teacher forcing over T-1 frames (dense masked attention) plus the K-step cached AR rollout.
        The trainer counts 3x this for forward + backward.
        """
        T1 = frames - 1
        total = 0
        for v in self.views:
            total += self.predictors[v].flops(new_frames=T1, past_frames=0)
            if self.crossview is not None:
                total += T1 * self.crossview.flops(self.num_patches)
        return total + self.flops_per_rollout(self.cfg.ar_steps)


def build_world_model(cfg: ModelConfig, enc_dim: int, patch_grid: tuple[int, int], encoder=None) -> WorldModel:
    """Build the world model of ``cfg`` for an encoder of width ``enc_dim`` and grid ``patch_grid`` (h, w).

    ``encoder`` (optional) is attached for :meth:`WorldModel.encode` but not registered as a submodule.
    Works under ``torch.device("meta")`` to count parameters without allocating them.
    """
    if not isinstance(cfg, ModelConfig):
        raise ConfigError(f"build_world_model needs a ModelConfig, got {type(cfg).__name__}")
    check(isinstance(enc_dim, int) and enc_dim >= 1, "encoder.dim", enc_dim, "must be a positive integer")
    check(
        len(patch_grid) == 2 and all(int(g) >= 1 for g in patch_grid),
        "encoder.patch_grid",
        patch_grid,
        "must be (rows, cols) >= 1",
    )
    if cfg.variant == "duet":
        check(
            enc_dim % cfg.xattn_heads == 0,
            "model.xattn_heads",
            cfg.xattn_heads,
            f"the cross-view width is the encoder width {enc_dim}, which must be divisible by it",
        )
    model = WorldModel(cfg, enc_dim, patch_grid)
    if encoder is not None:
        model.attach_encoder(encoder)
    return model


RECOMPILE_LIMIT = 64  # graphs per compiled function: views x batch sizes x cache states, with room to spare


def compile_rollout(
    model: WorldModel, dynamic: bool | None = None, freeze: bool = False, backend: str = "inductor"
) -> WorldModel:
    """A copy of ``model`` whose predictor heads and cross-view stacks run under ``torch.compile``.

    Predictions equal the eager model's up to float rounding (tests check the compiled KV-cached rollout
    against ``rollout_naive`` in fp32). The first call of every new input shape compiles (planning meets a
    few: the one-sample baseline and final plan, the sample chunks, each cache length); ``dynamic`` is
    passed to ``torch.compile``. ``freeze``: inductor's freezing, which folds the weights into the graph
    as constants (on a CPU, oneDNN pre-packs the linear layers' weights); the weights must not change
    afterwards, and the calls must run under ``torch.no_grad``, as planning does. ``backend``: the
    ``torch.compile`` backend (``"eager"`` traces the graphs without compiling them, for tests).
    ``docs/performance.md`` has the first-call cost and the speed on a CPU.

    The heads of both views share one ``forward``, and a planning step calls it with several batch sizes
    and cache states (4 graphs per head at H=2), so torch's default limit of 8 graphs per function is met
    at once, and every call past it would silently run eagerly. ``compile_rollout`` therefore raises
    ``torch._dynamo.config.recompile_limit`` to at least ``RECOMPILE_LIMIT`` (it never lowers it).
    """
    import copy
    import functools

    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, RECOMPILE_LIMIT)
    compile_ = functools.partial(
        torch.compile, dynamic=dynamic, backend=backend, options={"freezing": True} if freeze else None
    )
    compiled = copy.deepcopy(model)
    for v in compiled.views:
        compiled.predictors[v] = compile_(compiled.predictors[v])
    if compiled.crossview is not None:
        compiled.crossview = compile_(compiled.crossview)
    compiled.attach_encoder(model.encoder)
    return compiled


def join_single_view(models: dict[str, WorldModel], cost_normalization: str = "joint") -> WorldModel:
    """The independent dual-view baseline from two separately trained single-view models ``{"side": m1, "wrist": m2}``.

    The result is the ``independent`` variant holding the given models' heads (shared, not copied) and
    the side model's encoder: each view is predicted by its own head only. The planner normalises the
    summed cost jointly (paper eq. 7) or, with ``cost_normalization="per_view"``, each view's cost on its
    own. The heads must have the same sizes and the same encoder.
    """
    if not isinstance(models, dict) or sorted(models) != sorted(VIEWS):
        raise ConfigError(
            f"join_single_view needs a dict {{view: model}} with the views {VIEWS}, "
            f"got {list(models) if isinstance(models, dict) else type(models).__name__}"
        )
    for v, m in models.items():
        if tuple(m.views) != (v,):
            raise ConfigError(f"join_single_view: the model given for view {v!r} predicts {m.views}")
    side, wrist = models["side"], models["wrist"]
    cfg = dataclasses.replace(side.cfg, variant="independent", views=VIEWS, cost_normalization=cost_normalization)
    other = dataclasses.replace(wrist.cfg, variant="independent", views=VIEWS, cost_normalization=cost_normalization)
    diff = [
        f"model.{k} (side {getattr(cfg, k)!r}, wrist {getattr(other, k)!r})"
        for k in cfg.__dict__
        if getattr(cfg, k) != getattr(other, k)
    ]
    if diff or (side.enc_dim, side.patch_grid) != (wrist.enc_dim, wrist.patch_grid):
        raise ConfigError(
            f"join_single_view: the single-view models differ: "
            f"{', '.join(diff) or f'encoder dim/grid {side.enc_dim}/{side.patch_grid} vs {wrist.enc_dim}/{wrist.patch_grid}'}"
        )
    encoders = [m.encoder for m in (side, wrist) if m.encoder is not None]
    if len({e.fingerprint() for e in encoders}) > 1:
        raise ConfigError("join_single_view: the single-view models were trained on different encoders")
    with torch.device("meta"):  # the heads are replaced by the given ones: allocate nothing
        joined = WorldModel(cfg, side.enc_dim, side.patch_grid)
    joined.predictors = nn.ModuleDict({v: models[v].predictors[v] for v in VIEWS})
    joined.attach_encoder(encoders[0] if encoders else None)
    return joined.train(side.training)
