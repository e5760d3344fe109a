"""``flops_per_rollout`` / ``flops_per_clip`` (and the trainer's 3x for forward + backward) against
``torch.utils.flop_counter``, which counts every matmul the modules actually run.

The counter sees attention only through its matmuls, so it runs with SDPA's math backend (the dense
QK^T and AV products our count charges, masked or not).
"""

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode
from wm_tiny_helpers import tiny_clip, tiny_model

CASES = [
    ("duet", ("side", "wrist"), {}),
    ("single", ("side",), {}),
    ("duet", ("side", "wrist"), {"rope": "vjepa2", "xattn_depth": 2, "state_encoding": "sincos"}),
]


def counted(fn) -> int:
    with sdpa_kernel(SDPBackend.MATH), FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops()


@pytest.mark.parametrize("variant,views,kw", CASES)
@pytest.mark.parametrize("horizon", [1, 3])
def test_flops_per_rollout_equals_the_flop_counter(variant, views, kw, horizon):
    model = tiny_model(variant, views, **kw).eval()
    z, s, a = tiny_clip(views, B=1, T=5)
    z0 = {v: z[v][:, 0] for v in views}
    with torch.no_grad():  # the heads and cross-view blocks only (state propagation is float64 geometry)
        n = counted(lambda: model.rollout_teacher_states(z0, s[:, :horizon], a[:, :horizon]))
    assert n == model.flops_per_rollout(horizon)


@pytest.mark.parametrize("variant,views,kw", CASES)
def test_flops_per_clip_equals_the_loss_forward_and_3x_bounds_its_backward(variant, views, kw):
    model = tiny_model(variant, views, **kw)
    z, s, a = tiny_clip(views, B=1, T=5)
    with torch.no_grad():
        assert counted(lambda: model.loss(z, s, a)) == model.flops_per_clip(5)  # what the trainer counts
    B = 3
    z, s, a = tiny_clip(views, B=B, T=5)
    fwd_bwd = counted(lambda: model.loss(z, s, a)[0].backward())
    estimate = 3 * B * model.flops_per_clip(5)  # the trainer's count (MFU, flops/total)
    # backward costs 2x forward except that no gradient flows into the frozen latents' embedding input
    assert 0.98 * estimate <= fwd_bwd <= estimate
