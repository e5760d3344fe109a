"""The action-conditioned predictor on its own: RoPE positions and the key/value cache."""

import torch

from duetwm.models.config import ModelConfig
from duetwm.models.predictor import ActionConditionedPredictor, apply_rope, rope_angles

CFG = ModelConfig(variant="single", views=("side",), depth=2, width=36, heads=3, max_frames=16)
GRID, D = (3, 4), 10


def make(seed=0):
    torch.manual_seed(seed)
    return ActionConditionedPredictor(CFG, D, GRID).eval()


def inputs(B=2, T=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, T, 12, D, generator=g), torch.randn(B, T, 7, generator=g), torch.randn(B, T, 7, generator=g))


def test_rope_layout_time_on_all_tokens_space_on_patches_only():
    spatial, time = rope_angles(12, GRID, 10000.0)  # head dim 12 -> 2 pairs per axis
    assert spatial.shape == time.shape == (14, 6)
    assert torch.all(spatial[:2] == 0)  # action and state tokens: no row/column rotation
    assert torch.all(time[:, :2] > 0) and torch.all(time[:, 2:] == 0)
    # patch k = (row k // 4, column k % 4), row-major
    k = 2 + 1 * 4 + 3
    assert torch.all(spatial[2 + 4, 2:4] > 0) and torch.all(spatial[2 + 4, 4:6] == 0)  # (row 1, col 0)
    assert torch.all(spatial[2 + 1, 4:6] > 0) and torch.all(spatial[2 + 1, 2:4] == 0)  # (row 0, col 1)
    torch.testing.assert_close(spatial[k, 2:4], 1.0 * spatial[2 + 4, 2:4])
    torch.testing.assert_close(spatial[k, 4:6], 3.0 * spatial[2 + 1, 4:6])


def test_rope_scores_depend_on_relative_position_only():
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 1, 1, 8, generator=g), torch.randn(1, 1, 1, 8, generator=g)
    freqs = torch.rand(4, generator=g)

    def score(pq, pk):
        rq, rk = (
            apply_rope(q, (pq * freqs).cos(), (pq * freqs).sin()),
            apply_rope(k, (pk * freqs).cos(), (pk * freqs).sin()),
        )
        return (rq * rk).sum()

    torch.testing.assert_close(score(3.0, 1.0), score(7.0, 5.0))
    assert abs(score(3.0, 1.0) - score(3.0, 2.0)) > 1e-4


def test_patch_positions_matter():
    """Without spatial RoPE the blocks would be equivariant to permuting the patches; with it they are not."""
    model = make()
    z, a, s = inputs(T=2)
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out = model(z, a, s)
        out_perm = model(z[:, :, perm], a, s)
    assert (out_perm - out[:, :, perm]).abs().max() > 1e-4


def test_cache_gives_the_same_predictions_as_the_full_sequence():
    model = make()
    z, a, s = inputs(T=5)
    with torch.no_grad():
        full = model(z, a, s)  # [B, 5, P, D]
        first, cache = model(z[:, :2], a[:, :2], s[:, :2], use_cache=True)  # two frames at once
        mid, cache = model(z[:, 2:3], a[:, 2:3], s[:, 2:3], cache=cache)  # one frame
        last, cache = model(z[:, 3:], a[:, 3:], s[:, 3:], cache=cache)  # two frames after a cache (masked)
    assert cache.frames == 5 and cache.keys[0].shape == (2, 3, 5 * 14, 12)
    torch.testing.assert_close(torch.cat([first, mid, last], 1), full, rtol=1e-4, atol=1e-5)


def test_flops_count_matches_two_per_multiply_add_of_the_linear_maps():
    model = make()
    n, p, w, hid = 14, 12, 36, 144
    linear_macs = p * D * w + 2 * 7 * w + 2 * (n * (4 * w * w + 2 * w * hid)) + p * w * D
    attn_macs = 2 * (2 * n * n * w)
    assert model.flops(new_frames=1, past_frames=0) == 2 * (linear_macs + attn_macs)
    # a cached step pays for attention over the earlier frames only
    assert model.flops(1, 2) - model.flops(1, 0) == 2 * 2 * (2 * n * (2 * n) * w)


def test_table_rotation_equals_the_reference_rope_for_both_layouts():
    """The attention's fast RoPE (whole-vector tables, q and k at once) is the readable pairwise rotation."""
    from duetwm.models.predictor import ROPE_LAYOUTS, rotate

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 14, 2, 3, 12, generator=g)  # [B, L, q|k, heads, hd]
    for name, layout in ROPE_LAYOUTS.items():
        spatial, time = layout.angles(12, GRID, 10000.0)
        ang = spatial + 3 * time  # frame 3: [14, hd/2] (duet) or [14, hd] (vjepa2)
        cos, sin = layout.tables(ang)
        fast = rotate(x, cos[:, None, None], sin[:, None, None], layout.swap)
        ref = layout.apply(x.permute(0, 2, 3, 1, 4), ang.cos(), ang.sin()).permute(0, 3, 1, 2, 4)
        torch.testing.assert_close(fast, ref, rtol=0, atol=1e-6, msg=name)
        assert (fast - x).abs().max() > 0.1  # it really rotates
