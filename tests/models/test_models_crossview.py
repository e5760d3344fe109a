"""Cross-view blocks: the target view queries, the other view gives keys and values (paper eq. 2)."""

import pytest
import torch

from duetwm.models.crossview import CrossView

VIEWS = ("side", "wrist")
D = 16


def _crossview(depth=2, seed=0):
    torch.manual_seed(seed)
    return CrossView(VIEWS, dim=D, depth=depth, heads=2, mlp_ratio=2.0).eval()


def _inputs(seed=1, p_side=6, p_wrist=6):
    g = torch.Generator().manual_seed(seed)
    return {"side": torch.randn(3, p_side, D, generator=g), "wrist": torch.randn(3, p_wrist, D, generator=g)}


def _zero_(linear):
    linear.weight.zero_()
    linear.bias.zero_()


@torch.no_grad()
@pytest.mark.parametrize("depth", [1, 2])  # an odd depth: a view swap would not undo itself
def test_blocks_with_zeroed_output_layers_are_the_identity_for_each_view(depth):
    """Each block adds to its own view's stream: with every ``attn.proj`` and ``mlp.fc2`` zeroed the
    conditioned latents are the inputs, exactly, view by view (not the other view's latents)."""
    xv = _crossview(depth=depth)
    for stack in xv.stacks.values():
        for block in stack:
            _zero_(block.attn.proj)
            _zero_(block.mlp.fc2)
    z = _inputs()
    out = xv(z)
    for v in VIEWS:
        assert torch.equal(out[v], z[v]), v
    assert not torch.equal(z["side"], z["wrist"])  # so the check above can tell the views apart


@torch.no_grad()
def test_the_other_view_reaches_a_view_only_through_its_own_stacks_keys_and_values():
    """Depth 1: side output = side input + side-stack attention (queries from side, keys/values from wrist).
    A change of the wrist input moves the side output, and stops doing so once the side stack's own
    key/value projection ignores its input; the side view's token count sets the side output's."""
    xv = _crossview(depth=1)
    z = _inputs(p_side=4, p_wrist=7)
    out = xv(z)
    assert out["side"].shape == (3, 4, D) and out["wrist"].shape == (3, 7, D)  # queries set the length
    moved = {"side": z["side"], "wrist": z["wrist"] + 1.0 + torch.randn_like(z["wrist"])}
    assert not torch.allclose(xv(moved)["side"], out["side"], atol=1e-4)
    xv.stacks["side"][0].attn.kv.weight.zero_()  # side's keys and values: constants, whatever wrist says
    assert torch.allclose(xv(moved)["side"], xv(z)["side"], atol=1e-6)
    # ... while the wrist stack still reads the (unchanged) side latents and its own residual moves
    assert not torch.allclose(xv(moved)["wrist"], xv(z)["wrist"], atol=1e-4)


@torch.no_grad()
@pytest.mark.parametrize("target", VIEWS)
def test_each_stack_writes_only_its_own_view(target):
    """Zeroing one stack's output layers makes that view's output its input; the other view is untouched."""
    xv = _crossview(depth=1)
    z = _inputs()
    before = xv(z)
    for block in xv.stacks[target]:
        _zero_(block.attn.proj)
        _zero_(block.mlp.fc2)
    after = xv(z)
    other = xv.other(target)
    assert torch.equal(after[target], z[target])
    assert torch.equal(after[other], before[other]) and not torch.equal(after[other], z[other])
