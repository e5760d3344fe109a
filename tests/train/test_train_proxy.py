"""The planning proxy of validation: error/copy and action/world on constructed predictors."""

import pytest
import torch

from duetwm.train.trainer import proxy_ratios, proxy_sums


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
