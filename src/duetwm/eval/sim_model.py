"""``cem-sim``: the planner's upper bound with a perfect predictor — the simulator as the world model.

:class:`SimulatorWorldModel` has the world-model interface the planner calls (``views``, ``encode``,
``rollout``), so the same :class:`~duetwm.plan.cem.CEMPlanner` and the same normalised goal cost
(paper eq. 7) run unchanged. Its "prediction" of a candidate action sequence is exact: the end pose
``rollout_states(s0, actions)`` (clipped into the workspace box as the environment clips its targets)
is set kinematically by IK in the episode's own environment (:meth:`DuetEnv.observe_at`, which restores
the simulation state), rendered from both cameras and encoded with the same frozen encoder the learned
models use. So a ``cem-sim`` row shows how far planning can go with this encoder and this cost when the
predictor makes no error; the gap to a learned model is the model's.

Only the last frame of a rollout is rendered (the cost reads only the last frame; earlier frames are
filled with it). A pose IK cannot reach is scored as the current observation (it does not move).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from duetwm.core import VIEWS


class SimulatorWorldModel:
    """The simulator + a frozen encoder behind the planner's world-model interface
    (:class:`duetwm.core.WorldModel`).

    Args:
        env: the episode's :class:`duetwm.sim.env.DuetEnv` (rendering on).
        encoder: a frozen encoder (``encode(images uint8 [B, 3, H, W]) -> [B, P, D]``).
        normalize: layer-normalise the features (as the learned models' latent space does).
    """

    cost_normalization = "joint"
    needs_state = False

    def __init__(self, env, encoder, normalize: bool = True):
        self.env, self.encoder, self.normalize = env, encoder, normalize
        self.views = VIEWS
        self.renders = 0

    def _latents(self, images: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for v in self.views:
            f = self.encoder.encode(images[v]).float()  # [B, P, D]
            out[v] = F.layer_norm(f, (f.shape[-1],)) if self.normalize else f
        return out

    def encode(self, images: dict[str, torch.Tensor], states: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Images ``{view: uint8 [B, 3, H, W]}`` -> latents ``{view: [B, P, D]}`` (``states`` unused)."""
        return self._latents(images)

    @torch.no_grad()
    def rollout(self, z0: dict[str, torch.Tensor], s0: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """Exact latents of the end pose of each sequence: ``actions [B, H, 7]`` -> ``{view: [B, H, P, D]}``."""
        from duetwm import geometry
        from duetwm.sim import tasks as T

        B, H = actions.shape[:2]
        ends = geometry.rollout_states(s0.double().cpu(), actions.double().cpu())[:, -1].numpy()  # [B, 7]
        imgs = {v: [] for v in self.views}
        moved = np.zeros(B, dtype=bool)
        for b in range(B):
            if not np.any(actions[b].abs().numpy() > 0):
                continue  # the zero-action sequence: the current observation, exactly
            pose = ends[b].copy()
            pose[:3] = np.clip(pose[:3], T.WORKSPACE_LOW, T.WORKSPACE_HIGH)
            obs = self.env.observe_at(pose)
            if obs is None:
                continue
            self.renders += 1
            moved[b] = True
            for v in self.views:
                imgs[v].append(torch.from_numpy(np.ascontiguousarray(obs[v])).permute(2, 0, 1))
        out = {v: z0[v].float().clone() for v in self.views}  # [B, P, D]: not moved = the current latents
        if moved.any():
            z = self._latents({v: torch.stack(imgs[v]) for v in self.views})
            idx = torch.from_numpy(np.flatnonzero(moved))
            for v in self.views:
                out[v][idx] = z[v]
        return {v: out[v][:, None].expand(B, H, *out[v].shape[1:]) for v in self.views}
