"""The loss (paper eq. 4) by hand, and what an optimiser step touches."""

import copy
import types

import pytest
import torch
import torch.nn as nn
from wm_tiny_helpers import ENC_DIM, GRID, P, tiny_clip, tiny_model

from duetwm.errors import DataError, DuetError
from duetwm.models.config import ModelConfig
from duetwm.models.loss import prediction_loss
from duetwm.models.world_model import build_world_model


class CopyLastFrame:
    """A stand-in model with known predictions: TF predicts the previous true frame, AR repeats z0."""

    views = ("side", "wrist")

    def __init__(self, loss_norm="l1"):
        self.cfg = types.SimpleNamespace(ar_steps=2, loss_norm=loss_norm)

    def forward_clip(self, z, states, actions):
        return {v: z[v][:, :-1] for v in self.views}

    def rollout_teacher_states(self, z0, states, actions):
        K = actions.shape[1]
        return {v: z0[v][:, None].expand(-1, K, -1, -1) for v in self.views}


def test_loss_equals_hand_computed_value_on_small_tensors():
    # B=1, T=3, P=1, D=2
    side = torch.tensor([[[[0.0, 0.0]], [[1.0, 2.0]], [[3.0, 3.0]]]])
    wrist = torch.full((1, 3, 1, 2), 5.0)
    wrist[0, 2, 0, 1] = 9.0
    z = {"side": side, "wrist": wrist}
    states, actions = torch.zeros(1, 3, 7), torch.zeros(1, 2, 7)
    total, terms = prediction_loss(CopyLastFrame(), z, states, actions)
    # side TF: |1-0| |2-0| |3-1| |3-2| -> 6/4; side AR (z0 twice vs frames 2,3): 1+2+3+3 -> 9/4
    # wrist TF: 0 0 0 |9-5| -> 4/4; wrist AR: 0 0 0 4 -> 4/4
    assert terms["side/tf"].item() == pytest.approx(1.5)
    assert terms["side/ar"].item() == pytest.approx(2.25)
    assert terms["wrist/tf"].item() == pytest.approx(1.0)
    assert terms["wrist/ar"].item() == pytest.approx(1.0)
    assert total.item() == pytest.approx(5.75)
    # squared: side TF 1 4 4 1 -> 10/4, AR 1 4 9 9 -> 23/4; wrist TF 16/4, AR 16/4
    _, sq = prediction_loss(CopyLastFrame("l2"), z, states, actions)
    assert [sq[k].item() for k in ("side/tf", "side/ar", "wrist/tf", "wrist/ar")] == pytest.approx([2.5, 5.75, 4, 4])


class ConstantChange(nn.Module):
    """Predicts ``z_t + c`` with one ``c`` for every element, to read off the ``c`` each loss prefers."""

    views = ("side",)

    def __init__(self, loss_norm):
        super().__init__()
        self.cfg = types.SimpleNamespace(ar_steps=1, loss_norm=loss_norm)
        self.c = nn.Parameter(torch.zeros(()))

    def forward_clip(self, z, states, actions):
        return {"side": z["side"][:, :-1] + self.c}

    def rollout_teacher_states(self, z0, states, actions):
        return {"side": z0["side"][:, None] + self.c}


@pytest.mark.parametrize("loss_norm, want", [("l1", 0.0), ("l2", 0.2)])
def test_l1_is_lowest_at_the_median_change_and_l2_at_the_mean(loss_norm, want):
    """One element in five moves by 1, the rest stay: L1 is lowest at "no change", L2 at the mean move."""
    side = torch.zeros(1, 2, 1, 10)
    side[0, 1, 0, :2] = 1.0
    model, grid = ConstantChange(loss_norm), torch.linspace(-0.5, 1.0, 151)
    losses = []
    for c in grid:
        with torch.no_grad():
            model.c.fill_(float(c))
        losses.append(prediction_loss(model, {"side": side}, torch.zeros(1, 2, 7), torch.zeros(1, 1, 7))[0].item())
    assert float(grid[int(torch.tensor(losses).argmin())]) == pytest.approx(want, abs=1e-6)


def test_model_loss_matches_manual_sum_over_its_own_predictions():
    model = tiny_model("duet", ar_steps=2)
    z, s, a = tiny_clip(T=5)
    total, terms = model.loss(z, s, a)
    with torch.no_grad():
        tf = model.forward_clip(z, s, a)
        ar = model.rollout_teacher_states({v: z[v][:, 0] for v in model.views}, s[:, :2], a[:, :2])
    want = 0.0
    for v in model.views:
        e_tf = (tf[v] - z[v][:, 1:]).abs()
        e_ar = (ar[v] - z[v][:, 1:3]).abs()
        assert terms[f"{v}/tf"].item() == pytest.approx(e_tf.sum().item() / e_tf.numel(), rel=1e-5)
        assert terms[f"{v}/ar"].item() == pytest.approx(e_ar.sum().item() / e_ar.numel(), rel=1e-5)
        want += e_tf.mean() + e_ar.mean()
    assert total.item() == pytest.approx(float(want), rel=1e-5)
    # the first AR step is the first teacher-forced step (same inputs)
    torch.testing.assert_close(ar["side"][:, 0], tf["side"][:, 0], rtol=1e-4, atol=1e-5)


def test_loss_rejects_clips_shorter_than_ar_steps():
    model = tiny_model("duet", ar_steps=3)
    z, s, a = tiny_clip(T=3)
    with pytest.raises(DataError, match="ar_steps"):
        model.loss(z, s, a)


class StandInEncoder(nn.Module):
    """A tiny trainable-looking encoder: images [B, 3, 8, 12] -> [B, 6, 16] (grid 2x3)."""

    name, dim, patch_grid = "stand-in", ENC_DIM, GRID

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, ENC_DIM, kernel_size=4, stride=4)  # requires_grad stays True on purpose

    @torch.inference_mode()  # as the real encoders do
    def encode(self, images):
        return self.conv(images.float() / 255.0).flatten(2).transpose(1, 2)  # [B, P, D]


@pytest.mark.parametrize("normalize", [True, False])
def test_optimizer_step_leaves_encoder_untouched_and_updates_crossview(normalize):
    torch.manual_seed(0)
    enc = StandInEncoder()
    model = build_world_model(
        ModelConfig(depth=1, width=24, heads=2, xattn_depth=1, xattn_heads=2, normalize_targets=normalize),
        ENC_DIM,
        GRID,
        encoder=enc,
    )
    assert model.encoder is enc
    assert not any(k.startswith("_encoder") or "conv" in k for k in model.state_dict())
    enc_ids = {id(p) for p in enc.parameters()}
    assert not enc_ids & {id(p) for p in model.parameters()}
    assert copy.deepcopy(model).encoder is None and model.encoder is enc  # copies (e.g. EMA) leave it out
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    xv_before = [p.detach().clone() for p in model.crossview.parameters()]

    B, T = 2, 3
    g = torch.Generator().manual_seed(0)
    images = {v: torch.randint(0, 256, (B * T, 3, 8, 12), generator=g, dtype=torch.uint8) for v in model.views}
    z = {v: zz.reshape(B, T, P, ENC_DIM) for v, zz in model.encode(images).items()}
    s, a = torch.randn(B, T, 7, generator=g) * 0.1, torch.randn(B, T - 1, 7, generator=g) * 0.05
    opt = model.configure_optimizer(weight_decay=0.04, lr=1e-2, betas=(0.9, 0.95))
    loss, _ = model.loss(z, s, a)
    loss.backward()
    opt.step()
    for k, v in enc.state_dict().items():
        assert torch.equal(v, before[k])
    assert all(p.grad is None for p in enc.parameters())
    assert any(not torch.equal(p, q) for p, q in zip(model.crossview.parameters(), xv_before))


@pytest.mark.parametrize("view", ["side", "wrist"])
def test_each_views_loss_alone_sends_gradients_into_both_crossview_stacks(view):
    model = tiny_model("duet", xattn_depth=1, ar_steps=2)
    z, s, a = tiny_clip(T=4)
    _, terms = model.loss(z, s, a, detach_terms=False)
    (terms[f"{view}/tf"] + terms[f"{view}/ar"]).backward()
    for target in model.views:  # the other view's stack is reached through the AR step's cross-view pass
        norms = [p.grad.abs().sum().item() for p in model.crossview.stacks[target].parameters() if p.grad is not None]
        assert norms and sum(norms) > 0, f"{view} loss gave no gradient to the {target} cross-view stack"
    # teacher forcing alone never reaches the other view's head; with one block per view it reaches only
    # this view's stack (the block reads the other view's raw latents as keys/values)
    model.zero_grad(set_to_none=True)
    _, terms = model.loss(z, s, a, detach_terms=False)
    terms[f"{view}/tf"].backward()
    other = "wrist" if view == "side" else "side"
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.predictors[other].parameters())
    assert sum(p.grad.abs().sum().item() for p in model.crossview.stacks[view].parameters()) > 0
    assert all(p.grad is None for p in model.crossview.stacks[other].parameters())


def test_optimizer_groups_put_no_decay_on_norms_and_biases():
    model = tiny_model("duet")
    opt = model.configure_optimizer(weight_decay=0.04, lr=1e-3, betas=(0.9, 0.999))
    groups = {g["name"]: g for g in opt.param_groups}
    assert groups["decay"]["weight_decay"] == 0.04 and groups["no_decay"]["weight_decay"] == 0.0
    decay_ids = {id(p) for p in groups["decay"]["params"]}
    no_decay_ids = {id(p) for p in groups["no_decay"]["params"]}
    for name, p in model.named_parameters():
        is_norm_or_bias = name.endswith(".bias") or ".norm" in name or "norm_" in name
        assert (id(p) in no_decay_ids) == is_norm_or_bias, name
        assert (id(p) in decay_ids) != is_norm_or_bias, name
    assert len(decay_ids) + len(no_decay_ids) == len(list(model.parameters()))


def test_encode_without_encoder_is_a_clear_error():
    model = tiny_model("duet")
    with pytest.raises(DuetError, match="no encoder attached"):
        model.encode({"side": torch.zeros(1, 3, 8, 12), "wrist": torch.zeros(1, 3, 8, 12)})


def test_latents_layer_norm_without_affine_or_identity():
    feats = {"side": torch.randn(2, P, ENC_DIM) * 3 + 1, "wrist": torch.randn(2, P, ENC_DIM)}
    out = tiny_model("duet").latents(feats)
    torch.testing.assert_close(out["side"].mean(-1), torch.zeros(2, P), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["side"].var(-1, unbiased=False), torch.ones(2, P), atol=1e-3, rtol=0)
    same = tiny_model("duet", normalize_targets=False).latents(feats)
    assert same["side"] is feats["side"]


def test_loss_norm_is_validated():
    with pytest.raises(DuetError, match="model.loss_norm"):
        ModelConfig(loss_norm="huber")
