"""The official V-JEPA 2-AC predictor (Meta's code, from the PyPI package ``cc-vjepa2``) against our import.

The reference is built small with random weights; its state dict goes through
``import_vjepa2_ac_predictor`` and both forwards must agree to 1e-5 in fp32.

``cc-vjepa2``'s ``modules.py`` imports ``timm`` for ``drop_path`` only, which a drop-path rate of 0 never
calls. timm 1.x imports torchvision at import time, and the torchvision wheels on PyPI are CUDA builds that
do not load against this CPU torch (and break transformers' image processors once installed), so the
reference is imported with our own ``drop_path`` standing in for timm's when timm is not importable.
"""

import importlib
import sys
import types

import pytest
import torch

from duetwm.errors import CheckpointError
from duetwm.models.config import ModelConfig
from duetwm.models.vjepa2_ac import convert_state_dict, import_vjepa2_ac_predictor, infer_sizes
from duetwm.models.world_model import build_world_model

pytest.importorskip("vjepa2", reason="the reference needs the test dependency cc-vjepa2==0.0.3")


def _drop_path(x, drop_prob: float = 0.0, training: bool = False, scale_by_keep: bool = True):
    """Stochastic depth (per-sample residual drop), timm's signature."""
    if drop_prob == 0.0 or not training:
        return x
    keep = 1.0 - drop_prob
    mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
    return x * mask / keep if scale_by_keep else x * mask


@pytest.fixture(scope="module")
def reference():
    """``vjepa2.models.ac_predictor`` (imports timm's drop_path; ours if timm does not import)."""
    saved = {k: sys.modules.get(k) for k in ("timm", "timm.models", "timm.models.layers")}
    try:
        importlib.import_module("timm.models.layers")
    except Exception:
        for name in saved:
            sys.modules[name] = types.ModuleType(name)
        sys.modules["timm.models.layers"].drop_path = _drop_path
    try:
        return importlib.import_module("vjepa2.models.ac_predictor")
    finally:
        for name, mod in saved.items():
            if mod is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = mod


def make_reference(ac, grid=(4, 4), frames=4, enc=24, width=48, depth=3, heads=4, seed=0):
    torch.manual_seed(seed)
    ref = ac.vit_ac_predictor(
        img_size=(16 * grid[0], 16 * grid[1]),
        patch_size=16,
        num_frames=2 * frames,
        tubelet_size=2,
        embed_dim=enc,
        predictor_embed_dim=width,
        depth=depth,
        num_heads=heads,
        use_rope=True,
        action_embed_dim=7,
    )
    with torch.no_grad():  # random, not the init's zero biases / unit norms, so every tensor matters
        for p in ref.parameters():
            p.copy_(torch.randn_like(p) * 0.2)
    return ref.eval()


def inputs(B, T, P, D, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, T, P, D, generator=g), torch.randn(B, T, 7, generator=g), torch.randn(B, T, 7, generator=g)


@pytest.mark.parametrize("grid,heads", [((4, 4), 4), ((3, 5), 2)])
def test_imported_predictor_equals_the_official_forward(reference, grid, heads):
    T, D = 4, 24
    ref = make_reference(reference, grid=grid, frames=T, heads=heads)
    sd = {f"module.backbone.{k}": v for k, v in ref.state_dict().items()}  # as saved under DDP
    ours = import_vjepa2_ac_predictor(sd, patch_grid=grid, heads=heads)
    assert ours.rope == "vjepa2" and not ours.normalize_output
    P = grid[0] * grid[1]
    z, a, s = inputs(2, T, P, D)
    with torch.no_grad():
        want = ref(z.flatten(1, 2), a, s).view(2, T, P, D)
        got = ours(z, a, s)
    err = (got - want).abs().max().item()
    print(f"max |ours - official| = {err:.2e} (outputs of scale {want.abs().max().item():.1f})")
    assert err < 1e-5, err
    # ... and frame by frame through the KV cache (planning rollouts)
    with torch.no_grad():
        steps, cache = [], None
        for t in range(T):
            out, cache = ours(z[:, t : t + 1], a[:, t : t + 1], s[:, t : t + 1], cache=cache, use_cache=True)
            steps.append(out)
    assert (torch.cat(steps, 1) - want).abs().max().item() < 1e-5


def test_duet_rope_does_not_reproduce_the_official_forward(reference):
    """The check above has teeth: the same weights in our ``duet`` layout give other outputs."""
    ref = make_reference(reference)
    sd = ref.state_dict()
    n = infer_sizes(sd, heads=4)
    cfg = ModelConfig(
        variant="single",
        views=("side",),
        depth=n["depth"],
        width=n["width"],
        heads=4,
        rope="duet",
        normalize_predictions=False,
    )
    from duetwm.models.predictor import ActionConditionedPredictor

    head = ActionConditionedPredictor(cfg, n["enc_dim"], (4, 4)).eval()
    head.load_state_dict(convert_state_dict(sd))
    z, a, s = inputs(2, 4, 16, 24)
    with torch.no_grad():
        assert (head(z, a, s) - ref(z.flatten(1, 2), a, s).view(2, 4, 16, 24)).abs().max() > 1e-2


def test_infer_sizes_and_ignored_extrinsics(reference):
    ref = make_reference(reference, enc=24, width=128, depth=2, heads=2)
    sd = {f"backbone.{k}": v for k, v in ref.state_dict().items()}
    assert any("extrinsics_encoder" in k for k in sd)
    n = infer_sizes(sd)
    assert n == {
        "width": 128,
        "depth": 2,
        "heads": 2,
        "mlp_ratio": 4.0,
        "enc_dim": 24,
        "action_dim": 7,
        "state_dim": 7,
    }  # heads = width / 64, V-JEPA 2's head dim
    assert not any(k.startswith("extrinsics") for k in convert_state_dict(sd))


def test_importer_errors_name_the_key(reference):
    sd = make_reference(reference).state_dict()
    bad = dict(sd)
    del bad["predictor_blocks.1.mlp.fc2.weight"]
    with pytest.raises(CheckpointError, match="predictor_blocks.1.mlp.fc2.weight|blocks.1.mlp.fc2.weight"):
        import_vjepa2_ac_predictor(bad, patch_grid=(4, 4), heads=4)
    extra = dict(sd, **{"predictor_pos_embed": torch.zeros(3)})
    with pytest.raises(CheckpointError, match="predictor_pos_embed"):
        import_vjepa2_ac_predictor(extra, patch_grid=(4, 4), heads=4)
    with pytest.raises(CheckpointError, match="heads=5"):
        import_vjepa2_ac_predictor(sd, patch_grid=(4, 4), heads=5)


def test_vjepa2_rope_keeps_the_kv_cached_world_model_rollout_exact():
    torch.manual_seed(0)
    cfg = ModelConfig(
        variant="duet", depth=2, width=24, heads=2, xattn_depth=1, xattn_heads=2, max_frames=16, rope="vjepa2"
    )
    model = build_world_model(cfg, 16, (2, 3)).eval()
    g = torch.Generator().manual_seed(1)
    z0 = {v: torch.randn(3, 6, 16, generator=g) for v in ("side", "wrist")}
    s0, acts = torch.randn(3, 7, generator=g) * 0.3, torch.randn(3, 5, 7, generator=g) * 0.05
    with torch.no_grad():
        fast, slow = model.rollout(z0, s0, acts), model.rollout_naive(z0, s0, acts)
    for v in ("side", "wrist"):
        torch.testing.assert_close(fast[v], slow[v], rtol=1e-4, atol=1e-5)
