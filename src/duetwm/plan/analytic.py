"""An analytic "world model": latents computed from the end-effector pose instead of images.

It implements the planner-facing interface of the learned models (:class:`duetwm.core.WorldModel`)
with exact dynamics: states are propagated with
:func:`duetwm.geometry.rollout_states` and each view's latent is a fixed random projection of pose
features into ``[P, D]``. Because the projection is linear and of full column rank, the L1 goal
cost is a norm of the pose difference: it is zero exactly at the goal and grows with the error,
so a correct planner and controller must reach any goal with it. Tests use it to check the planner,
the MPC loop and the policy server independently of learning.

Pose features per view: position (divided by ``pos_scale`` metres), the rotation matrix entries
(times ``rot_weight``; a rotation of about 1 rad costs like ``rot_weight * pos_scale`` metres) and
the gripper (times ``grip_weight``). The ``side`` view weights orientation by ``side_rot_weight``
(a static camera sees orientation poorly, as measured with real encoders), the ``wrist`` view fully.

Observations: ``encode(images, states)`` reads the states (privileged, ``needs_state = True``) and
ignores the images. ``rollout`` ignores ``z0`` and uses ``s0``, which is consistent because the
latents are a function of the state.
"""

from __future__ import annotations

import torch

from duetwm import geometry
from duetwm.errors import DataError

FEATURES = 3 + 9 + 1  # position, rotation matrix, gripper


class AnalyticWorldModel:
    """Exact pose dynamics with random linear "latents" per view.

    Args:
        views: views to produce, e.g. ``("side", "wrist")`` or ``("wrist",)``.
        num_patches: P.
        dim: D.
        seed: seed of the projections (fixed per model).
        pos_scale: metres per unit of position feature.
        rot_weight: weight of the rotation features in the wrist view.
        side_rot_weight: weight of the rotation features in the side view.
        grip_weight: weight of the gripper feature.
        cost_normalization: ``joint`` or ``per_view`` (to exercise both planner cost rules).
    """

    def __init__(
        self,
        views=("side", "wrist"),
        num_patches: int = 16,
        dim: int = 8,
        seed: int = 0,
        pos_scale: float = 0.1,
        rot_weight: float = 0.5,
        side_rot_weight: float = 0.1,
        grip_weight: float = 0.0,
        cost_normalization: str = "joint",
    ):
        self.views = tuple(views)
        self.num_patches, self.dim = num_patches, dim
        self.cost_normalization = cost_normalization
        self.pos_scale = pos_scale
        g = torch.Generator().manual_seed(seed)
        self.proj, self.weights = {}, {}
        for v in self.views:
            self.proj[v] = torch.randn(FEATURES, num_patches * dim, generator=g) / FEATURES**0.5  # [F, P*D]
            rw = side_rot_weight if v == "side" else rot_weight
            self.weights[v] = torch.tensor([1.0] * 3 + [rw] * 9 + [grip_weight])

    def features(self, states: torch.Tensor) -> torch.Tensor:
        """States ``[..., 7]`` -> pose features ``[..., 13]`` (unweighted)."""
        states = torch.as_tensor(states, dtype=torch.float32)
        rot = geometry.euler_to_matrix(states[..., 3:6]).flatten(-2)  # [..., 9]
        return torch.cat([states[..., :3] / self.pos_scale, rot, states[..., 6:7]], dim=-1)

    def latents_from_states(self, states: torch.Tensor) -> dict[str, torch.Tensor]:
        """States ``[..., 7]`` -> ``{view: [..., P, D]}``."""
        f = self.features(states)
        out = {}
        for v in self.views:
            flat = (f * self.weights[v]) @ self.proj[v]  # [..., P*D]
            out[v] = flat.reshape(*f.shape[:-1], self.num_patches, self.dim)
        return out

    needs_state = True

    def encode(self, images: dict, states: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """States ``[B, 7]`` -> ``{view: [B, P, D]}``; the images are not looked at."""
        if states is None:
            raise DataError("the analytic world model computes latents from the robot state: pass states [B, 7]")
        return self.latents_from_states(torch.as_tensor(states, dtype=torch.float32))

    def rollout(self, z0: dict, s0: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """``s0 [B, 7]``, ``actions [B, H, 7]`` -> ``{view: [B, H, P, D]}`` (``z0`` is implied by ``s0``)."""
        states = geometry.rollout_states(
            torch.as_tensor(s0, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32)
        )  # [B, H, 7]
        return self.latents_from_states(states)

    rollout_naive = rollout
