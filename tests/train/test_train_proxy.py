"""The planning proxy of validation: error/copy and action/world on constructed predictors."""

import pytest
import torch

from duetwm.config import load_config
from duetwm.models.world_model import build_world_model
from duetwm.train.dist import DistEnv
from duetwm.train.trainer import proxy_ratios, proxy_sums, validate


class Constructed:
    """A 'model' whose one-step prediction is ``z_t + gain * (z_{t+1} - z_t)`` when the action is non-zero."""

    views = ("side",)

    def __init__(self, gain):
        self.gain = gain

    def forward_clip(self, z, states, actions):
        cur, nxt = z["side"][:, :-1], z["side"][:, 1:]
        moving = (actions.abs().sum(-1) > 0).float()[..., None, None]  # [B, T-1, 1, 1]
        return {"side": cur + self.gain * moving * (nxt - cur)}


@pytest.mark.parametrize("gain, err, act", [(0.0, 1.0, 0.0), (1.0, 0.0, 1.0), (0.5, 0.5, 0.5)])
def test_proxy_of_constructed_predictors(gain, err, act):
    g = torch.Generator().manual_seed(0)
    z = {"side": torch.randn(3, 4, 5, 6, generator=g)}
    states, actions = torch.zeros(3, 4, 7), torch.full((3, 3, 7), 0.01)
    r = proxy_ratios(proxy_sums(Constructed(gain), z, states, actions)["side"])
    assert r["error_over_copy"] == pytest.approx(err, abs=1e-6)
    assert r["action_over_world"] == pytest.approx(act, abs=1e-6)


def test_validation_builds_no_autograd_graph(monkeypatch):
    # held-out scoring must not record a graph: it would hold every activation of the rollouts in memory
    small = {"depth": 1, "width": 32, "heads": 2, "xattn_heads": 2}
    model = build_world_model(load_config("study-duet", overrides={"model": small}).model, enc_dim=8, patch_grid=(2, 2))
    grad_on, loss = [], model.loss

    def spy(*args, **kw):
        grad_on.append(torch.is_grad_enabled())
        return loss(*args, **kw)

    monkeypatch.setattr(model, "loss", spy)
    g = torch.Generator().manual_seed(0)
    clips = [
        {
            "states": torch.zeros(4, 7),
            "actions": torch.full((3, 7), 0.01),
            "feats": {v: torch.randn(4, 4, 8, generator=g) for v in model.views},
            "episode_id": f"ep{i}",
            "rows": torch.arange(4),
        }
        for i in range(3)
    ]
    out = validate(model, clips, [0, 1, 2], encoder=None, env=DistEnv(), micro_batch=2, rollout_steps=3, amp="off")
    assert grad_on == [False, False]  # two micro-batches, both without autograd
    assert out["clips"] == 3 and 0 < out["side/error_over_copy"] < float("inf")
    assert model.training  # validation hands the model back in training mode
