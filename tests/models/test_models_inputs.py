"""Inputs of the predictor heads: ``model.action_scale``, ``model.state_encoding``, ``model.condition_patches``."""

import math

import pytest
import torch
from wm_tiny_helpers import tiny_clip, tiny_model

from duetwm.errors import ConfigError
from duetwm.models.config import ModelConfig

SCALE = (0.06, 0.06, 0.06, 0.3, 0.3, 0.3, 1.0)


def test_action_scale_equals_rescaled_action_weights():
    """Dividing the actions by s is the same function as dividing the action map's columns by s."""
    z, states, actions = tiny_clip()
    scaled = tiny_model(action_scale=SCALE)
    plain = tiny_model()
    plain.load_state_dict(scaled.state_dict())
    with torch.no_grad():
        for v in plain.views:
            plain.predictors[v].action_embed.weight.div_(torch.tensor(SCALE))
    a, b = scaled.forward_clip(z, states, actions), plain.forward_clip(z, states, actions)
    for v in a:
        torch.testing.assert_close(a[v], b[v], rtol=1e-5, atol=1e-6)
    # and the scale really changes the function of the same weights
    plain.load_state_dict(scaled.state_dict())
    c = plain.forward_clip(z, states, actions)
    assert any((a[v] - c[v]).abs().max() > 1e-4 for v in a)


def test_sincos_state_is_continuous_across_the_roll_wrap():
    """A pointing-down gripper (roll near +-pi): nearly equal poses give nearly equal predictions."""
    z, states, actions = tiny_clip()
    near_pi, near_minus_pi = states.clone(), states.clone()
    near_pi[..., 3] = math.pi - 1e-4
    near_minus_pi[..., 3] = -math.pi + 1e-4
    for enc, continuous in (("sincos", True), ("raw", False)):
        m = tiny_model(state_encoding=enc)
        with torch.no_grad():
            for v in m.views:  # make the state token matter so that the raw encoding's jump shows
                m.predictors[v].state_embed.weight.mul_(50.0)
        with torch.no_grad():
            a, b = m.forward_clip(z, near_pi, actions), m.forward_clip(z, near_minus_pi, actions)
        gap = max(float((a[v] - b[v]).abs().max()) for v in a)
        assert (gap < 1e-3) == continuous, (enc, gap)


def test_sincos_state_keeps_kv_cached_rollout_exact():
    z, states, actions = tiny_clip()
    m = tiny_model(state_encoding="sincos", action_scale=SCALE).eval()
    z0 = {v: z[v][:, 0] for v in m.views}
    fast, naive = m.rollout(z0, states[:, 0], actions[:, :3]), m.rollout_naive(z0, states[:, 0], actions[:, :3])
    for v in fast:
        torch.testing.assert_close(fast[v], naive[v], rtol=1e-4, atol=1e-5)


def test_input_options_are_validated():
    with pytest.raises(ConfigError, match="model.action_scale"):
        ModelConfig(action_scale=[0.1, 0.1])
    with pytest.raises(ConfigError, match="model.action_scale"):
        ModelConfig(action_scale=[0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.0])
    with pytest.raises(ConfigError, match="model.state_encoding"):
        ModelConfig(state_encoding="quaternion")
    assert ModelConfig(state_encoding="sincos").state_inputs == 10 and ModelConfig().state_inputs == 7
    with pytest.raises(ConfigError, match="model.condition_patches"):
        ModelConfig(condition_patches="yes")


def test_predictions_live_in_the_targets_normalised_space():
    """normalize_predictions: every predicted patch has zero mean and unit variance over channels,
    in teacher forcing and in the KV-cached rollout (which feeds predictions back)."""
    z, states, actions = tiny_clip()
    for on in (True, False):
        m = tiny_model(normalize_predictions=on).eval()
        tf = m.forward_clip(z, states, actions)
        z0 = {v: z[v][:, 0] for v in m.views}
        ro = m.rollout(z0, states[:, 0], actions[:, :3])
        for out in (tf, ro):
            for v in m.views:
                mean, std = out[v].mean(-1), out[v].std(-1, unbiased=False)
                normed = bool(mean.abs().max() < 1e-4 and (std - 1).abs().max() < 1e-2)
                assert normed == on, (on, float(mean.abs().max()), float(std.mean()))
    raw = tiny_model(normalize_targets=False).eval().forward_clip(z, states, actions)  # raw targets: raw outputs
    assert all(float(raw[v].std(-1).mean()) < 0.5 for v in raw)


def test_residual_head_starts_as_copy_and_keeps_the_cache_exact():
    z, states, actions = tiny_clip()
    m = tiny_model(residual=True, normalize_predictions=False).eval()
    tf = m.forward_clip(z, states, actions)
    zc = m.condition({v: z[v][:, :-1] for v in m.views})
    for v in m.views:  # zero-initialised output map: the untrained head predicts "no change"
        torch.testing.assert_close(tf[v], zc[v])
    with torch.no_grad():
        for v in m.views:
            torch.nn.init.normal_(m.predictors[v].out.weight, std=0.05)
    z0 = {v: z[v][:, 0] for v in m.views}
    fast, naive = m.rollout(z0, states[:, 0], actions[:, :3]), m.rollout_naive(z0, states[:, 0], actions[:, :3])
    for v in fast:
        torch.testing.assert_close(fast[v], naive[v], rtol=1e-4, atol=1e-5)
        assert (fast[v][:, 0] - z0[v]).abs().mean() > 1e-3  # and it does predict a change once trained


def test_condition_patches_gives_the_patches_the_action_without_attention():
    """With the attention cut off (every block's output projection zeroed), a patch sees only itself:
    its prediction then depends on the action with ``condition_patches`` and not without it."""
    z, states, actions = tiny_clip()
    other = actions + 0.5
    for on in (True, False):
        m = tiny_model(condition_patches=on, action_scale=SCALE).eval()
        with torch.no_grad():
            for v in m.views:
                for blk in m.predictors[v].blocks:
                    blk.attn.proj.weight.zero_()
                    blk.attn.proj.bias.zero_()
            a, b = m.forward_clip(z, states, actions), m.forward_clip(z, states, other)
        gap = max(float((a[v] - b[v]).abs().max()) for v in a)
        assert (gap > 1e-3) == on, (on, gap)


def test_condition_patches_keeps_causality_and_the_cache_exact():
    """A later frame's action must not reach an earlier prediction through the patch path either."""
    z, states, actions = tiny_clip()
    m = tiny_model(condition_patches=True, action_scale=SCALE, residual=True).eval()
    with torch.no_grad():
        for v in m.views:
            torch.nn.init.normal_(m.predictors[v].out.weight, std=0.05)
    later = actions.clone()
    later[:, 2:] += 0.5
    a, b = m.forward_clip(z, states, actions), m.forward_clip(z, states, later)
    for v in a:
        torch.testing.assert_close(a[v][:, :2], b[v][:, :2])
        assert (a[v][:, 2:] - b[v][:, 2:]).abs().max() > 1e-3
    z0 = {v: z[v][:, 0] for v in m.views}
    fast, naive = m.rollout(z0, states[:, 0], actions[:, :3]), m.rollout_naive(z0, states[:, 0], actions[:, :3])
    for v in fast:
        torch.testing.assert_close(fast[v], naive[v], rtol=1e-4, atol=1e-5)
