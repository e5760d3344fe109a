"""Behaviour of the predictor and the world-model variants: causality, cross-view coupling, rollouts."""

import pytest
import torch
from wm_tiny_helpers import tiny_clip, tiny_model

from duetwm import geometry
from duetwm.models.world_model import join_single_view

VARIANTS = [
    ("duet", ("side", "wrist")),
    ("noxattn", ("side", "wrist")),
    ("independent", ("side", "wrist")),
    ("single", ("wrist",)),
    ("single", ("side",)),
]


@pytest.mark.parametrize("variant,views", VARIANTS)
def test_block_causal_future_frame_and_action_do_not_change_earlier_predictions(variant, views):
    model = tiny_model(variant, views).eval()
    z, s, a = tiny_clip(views, T=6)
    with torch.no_grad():
        base = model.forward_clip(z, s, a)
        cut = 3  # change frame 3 onwards (latents of every view, the state) and action 3 onwards
        z2 = {v: z[v].clone() for v in views}
        for v in views:
            z2[v][:, cut:] += torch.randn_like(z2[v][:, cut:])
        s2, a2 = s.clone(), a.clone()
        s2[:, cut:] += 0.5
        a2[:, cut:] += 0.5
        out = model.forward_clip(z2, s2, a2)
    for v in views:
        # predictions 0..cut-1 (of frames 1..cut) only use frames <= cut-1: unchanged
        torch.testing.assert_close(out[v][:, :cut], base[v][:, :cut], rtol=0, atol=1e-5)
        assert (out[v][:, cut:] - base[v][:, cut:]).abs().max() > 1e-3  # and the later ones do change


def test_changing_an_action_changes_that_step_prediction():
    model = tiny_model("duet").eval()
    z, s, a = tiny_clip()
    with torch.no_grad():
        base = model.forward_clip(z, s, a)
        a2 = a.clone()
        a2[:, 1, :3] += 0.3
        out = model.forward_clip(z, s, a2)
    for v in model.views:
        torch.testing.assert_close(out[v][:, :1], base[v][:, :1], rtol=0, atol=1e-5)
        assert (out[v][:, 1] - base[v][:, 1]).abs().max() > 1e-3


@pytest.mark.parametrize(
    "variant,views,coupled",
    [
        ("duet", ("side", "wrist"), True),
        ("noxattn", ("side", "wrist"), False),
        ("independent", ("side", "wrist"), False),
        ("single", ("side",), False),
    ],
)
def test_wrist_input_changes_side_prediction_only_in_duet(variant, views, coupled):
    model = tiny_model(variant, views).eval()
    z, s, a = tiny_clip(("side", "wrist"))
    z2 = dict(z)
    z2["wrist"] = z["wrist"] + torch.randn_like(z["wrist"])
    with torch.no_grad():
        side_tf = model.forward_clip({v: z[v] for v in views}, s, a)["side"]
        side_tf2 = model.forward_clip({v: z2[v] for v in views}, s, a)["side"]
        z0 = {v: z[v][:, 0] for v in views}
        z0b = {v: z2[v][:, 0] for v in views}
        side_ro = model.rollout(z0, s[:, 0], a)["side"]
        side_ro2 = model.rollout(z0b, s[:, 0], a)["side"]
    diff_tf = (side_tf - side_tf2).abs().max().item()
    diff_ro = (side_ro - side_ro2).abs().max().item()
    if coupled:
        assert diff_tf > 1e-5 and diff_ro > 1e-5  # uncoupled models give exactly 0
    else:
        assert diff_tf == 0.0 and diff_ro == 0.0


@pytest.mark.parametrize("variant,views", VARIANTS[:4])
def test_rollout_equals_manual_one_step_calls_fed_their_own_predictions(variant, views):
    model = tiny_model(variant, views).eval()
    z, s, a = tiny_clip(views, T=5)
    K = 4
    z0 = {v: z[v][:, 0] for v in views}
    with torch.no_grad():
        ro = model.rollout(z0, s[:, 0], a[:, :K])
        frames = {v: [z0[v]] for v in views}
        states = [s[:, 0]]
        for k in range(K):
            # one teacher-forced call on the frames so far (+ a placeholder next frame), its last prediction
            seq = {v: torch.stack(frames[v] + [torch.zeros_like(z0[v])], 1) for v in views}
            st = torch.stack(states + [torch.zeros_like(states[0])], 1)
            pred = model.forward_clip(seq, st, a[:, : k + 1])
            for v in views:
                frames[v].append(pred[v][:, -1])
            states.append(geometry.apply_action(states[-1], a[:, k]))
    for v in views:
        torch.testing.assert_close(ro[v], torch.stack(frames[v][1:], 1), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("variant,views", VARIANTS[:4])
def test_kv_cached_rollout_equals_naive_rollout(variant, views):
    model = tiny_model(variant, views, xattn_depth=2).eval()
    z, s, a = tiny_clip(views, B=3, T=6)
    z0 = {v: z[v][:, 0] for v in views}
    with torch.no_grad():
        fast = model.rollout(z0, s[:, 0], a)
        slow = model.rollout_naive(z0, s[:, 0], a)
    for v in views:
        assert fast[v].shape == (3, 5, *z0[v].shape[1:])
        torch.testing.assert_close(fast[v], slow[v], rtol=1e-4, atol=1e-5)


def test_rollout_states_follow_apply_action():
    """The state fed at step h is s0 composed with actions 0..h-1 (geometry's convention)."""
    model = tiny_model("single", ("wrist",)).eval()
    z, s, a = tiny_clip(("wrist",), T=4)
    z0 = {"wrist": z["wrist"][:, 0]}
    seen = []
    orig = model.predictors["wrist"].state_embed.forward
    model.predictors["wrist"].state_embed.forward = lambda x: (seen.append(x.clone()), orig(x))[1]
    with torch.no_grad():
        model.rollout(z0, s[:, 0], a)
    want = torch.cat([s[:, :1], geometry.rollout_states(s[:, 0], a)[:, :-1]], 1)
    torch.testing.assert_close(torch.cat(seen, 1), want)


def test_independent_dual_view_combines_two_single_view_models():
    side, wrist = tiny_model("single", ("side",), seed=1), tiny_model("single", ("wrist",), seed=2)
    both = join_single_view({"wrist": wrist, "side": side}).eval()
    assert both.views == ("side", "wrist") and both.cost_normalization == "joint"  # paper eq. 7
    z, s, a = tiny_clip()
    z0 = {v: z[v][:, 0] for v in both.views}
    with torch.no_grad():
        ro = both.rollout(z0, s[:, 0], a)
        torch.testing.assert_close(ro["side"], side.rollout({"side": z0["side"]}, s[:, 0], a)["side"])
        torch.testing.assert_close(ro["wrist"], wrist.rollout({"wrist": z0["wrist"]}, s[:, 0], a)["wrist"])
        total, terms = both.loss(z, s, a)
    assert set(terms) == {"side/tf", "side/ar", "wrist/tf", "wrist/ar"}
    torch.testing.assert_close(total, sum(terms.values()))


def test_cost_normalization_attribute():
    assert tiny_model("duet").cost_normalization == "joint"
    assert tiny_model("noxattn").cost_normalization == "joint"
    assert tiny_model("independent").cost_normalization == "joint"  # paper eq. 7 for every variant
    assert tiny_model("independent", cost_normalization="per_view").cost_normalization == "per_view"


def test_bad_shapes_raise_clear_errors():
    from duetwm.errors import DataError

    model = tiny_model("duet")
    z, s, a = tiny_clip()
    with pytest.raises(DataError, match="lack view"):
        model.forward_clip({"side": z["side"]}, s, a)
    with pytest.raises(DataError, match="actions"):
        model.forward_clip(z, s, a[:, :-1])
    with pytest.raises(DataError, match=r"latents\['wrist'\]"):
        model.rollout({"side": z["side"][:, 0], "wrist": z["wrist"][:, 0, :, :3]}, s[:, 0], a)


@pytest.mark.parametrize("variant", ["duet", "noxattn"])
def test_rollout_from_an_expanded_batch_equals_the_repeated_batch(variant):
    """The planner expands one observation to N samples; the shortcuts for expanded inputs are exact."""
    model = tiny_model(variant).eval()
    z, s, a = tiny_clip(B=1, T=4)
    N = 3
    acts = torch.randn(N, 3, 7, generator=torch.Generator().manual_seed(5)) * 0.05
    s0 = s[:, 0].expand(N, 7)
    with torch.no_grad():
        fast = model.rollout({v: z[v][:, 0].expand(N, -1, -1) for v in model.views}, s0, acts)
        ref = model.rollout_naive({v: z[v][:, 0].repeat(N, 1, 1) for v in model.views}, s0.clone(), acts)
    for v in model.views:
        torch.testing.assert_close(fast[v], ref[v], rtol=1e-4, atol=1e-5)
        assert (fast[v][0] - fast[v][1]).abs().max() > 0  # different actions, different predictions


def test_module_call_is_the_training_loss():
    model = tiny_model("duet")
    z, s, a = tiny_clip()
    total, terms = model(z, s, a)
    total2, _ = model.loss(z, s, a)
    torch.testing.assert_close(total, total2)
    assert set(terms) == {"side/tf", "side/ar", "wrist/tf", "wrist/ar"}
