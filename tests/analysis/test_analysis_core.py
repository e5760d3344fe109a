"""The analysis numbers on constructed inputs: known changes give known curves, a patch is at distance 0 to itself."""

import numpy as np
import pytest
import torch

from duetwm.analysis.core import (
    aggregate_curves,
    check_patch,
    consecutive_l1,
    one_step_predictions,
    patch_distance_map,
    patch_maps,
    pixel_to_patch,
    prediction_l1,
    sample_rows,
)
from duetwm.analysis.episodes import AnalysisEpisode, check_view
from duetwm.analysis.patches import check_time
from duetwm.errors import DataError
from duetwm.models.world_model import layer_norm_features


def test_consecutive_l1_known_change():
    z = torch.zeros(6, 4, 3)
    z[3:] = 2.0  # one jump of 2 between frames 2 and 3
    z[5, 0] = 2.0 + 1.2  # then one patch of four moves by 1.2 in every channel
    curve = consecutive_l1(z)
    torch.testing.assert_close(curve, torch.tensor([0.0, 0.0, 2.0, 0.0, 0.3]))


def test_prediction_l1_and_shapes():
    z_in = torch.zeros(3, 2, 4)
    z_pred = torch.zeros(3, 2, 4)
    z_pred[1] = -0.5
    torch.testing.assert_close(prediction_l1(z_in, z_pred), torch.tensor([0.0, 0.5, 0.0]))
    with pytest.raises(DataError, match="one shape"):
        prediction_l1(z_in, z_pred[:2])
    with pytest.raises(DataError, match="T >= 2"):
        consecutive_l1(torch.zeros(1, 2, 3))


def test_patch_map_reference_is_zero_and_values_known():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(12, 5, generator=g)  # 3x4 grid
    feats[7] = feats[2]  # a patch identical to the reference
    feats[11] = feats[2] + 0.25
    m = patch_distance_map(feats[2], feats, (3, 4))
    assert m.shape == (3, 4)
    assert m[0, 2] == 0 and m[1, 3] == 0
    assert m[2, 3] == pytest.approx(0.25)
    assert (m.flatten()[[0, 1, 3, 4, 5, 6, 8, 9, 10]] > 0).all()
    maps = patch_maps(feats, feats + 1.0, (0, 2), (3, 4), z_pred=feats)
    assert maps["t"][0, 2] == 0 and maps["pred_t1"][0, 2] == 0
    assert maps["t1"][0, 2] == pytest.approx(1.0)


def test_patch_and_pixel_checks():
    assert check_patch((2, 3), (3, 4)) == 11
    with pytest.raises(DataError, match="outside the 3x4 patch grid"):
        check_patch((3, 0), (3, 4))
    with pytest.raises(DataError, match="outside"):
        check_patch((0, -1), (3, 4))
    assert pixel_to_patch((0, 0), (180, 320), (14, 14)) == (0, 0)
    assert pixel_to_patch((319.9, 179.9), (180, 320), (14, 14)) == (13, 13)
    assert pixel_to_patch((160, 90), (180, 320), (16, 16)) == (8, 8)
    with pytest.raises(DataError, match="outside the 320x180 frame"):
        pixel_to_patch((320, 10), (180, 320), (14, 14))


def test_aggregate_curves_mean_spread_different_lengths():
    a = aggregate_curves([np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0])])
    np.testing.assert_allclose(a["mean"], [2.0, 3.0, 3.0])
    np.testing.assert_allclose(a["std"], [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(a["n"], [2, 2, 1])


def test_sample_rows_control_clock():
    np.testing.assert_array_equal(sample_rows(17, 15.0, 4.0), [0, 4, 8, 12, 16])  # round(15/4) = 4 rows
    np.testing.assert_array_equal(sample_rows(5, 15.0, None), np.arange(5))
    np.testing.assert_array_equal(sample_rows(3, 4.0, 10.0), np.arange(3))
    with pytest.raises(DataError):
        sample_rows(10, 15.0, 0.0)


def test_layer_norm_features_per_patch():
    z = torch.randn(2, 3, 8) * 5 + 3
    n = layer_norm_features(z)
    torch.testing.assert_close(n.mean(-1), torch.zeros(2, 3), atol=1e-5, rtol=0)


class _CausalToy:
    """forward_clip: prediction of frame k+1 = mean of frames 0..k + the action's first entry (block-causal)."""

    views = ("side",)

    def forward_clip(self, z, states, actions):
        x = z["side"]  # [B, T, P, D]
        csum = x.cumsum(1)[:, :-1] / torch.arange(1, x.shape[1], dtype=x.dtype).view(1, -1, 1, 1)
        return {"side": csum + actions[..., :1, None]}


def test_one_step_predictions_context_windows():
    T = 6
    z = {"side": torch.arange(T, dtype=torch.float32).view(T, 1, 1).expand(T, 2, 3).clone()}
    states = torch.zeros(T, 7)
    actions = torch.zeros(T - 1, 7)
    actions[:, 0] = 10 * torch.arange(T - 1)
    p1 = one_step_predictions(_CausalToy(), z, states, actions, context=1, batch_size=2)["side"]
    # from frame t alone: t + 10 t
    torch.testing.assert_close(p1[:, 0, 0], torch.tensor([11.0 * t for t in range(T - 1)]))
    p3 = one_step_predictions(_CausalToy(), z, states, actions, context=3)["side"]
    # mean of frames max(0, t-2)..t, plus the action at t
    expect = [np.mean(range(max(0, t - 2), t + 1)) + 10 * t for t in range(T - 1)]
    torch.testing.assert_close(p3[:, 0, 0], torch.tensor(expect, dtype=torch.float32))
    with pytest.raises(DataError, match="actions"):
        one_step_predictions(_CausalToy(), z, states, actions[:-1])


def test_one_step_predictions_match_real_rollout():
    from duetwm.models.config import ModelConfig
    from duetwm.models.world_model import build_world_model

    torch.manual_seed(0)
    cfg = ModelConfig(variant="duet", depth=1, width=16, heads=2, xattn_depth=1, xattn_heads=2, max_frames=8)
    model = build_world_model(cfg, enc_dim=8, patch_grid=(2, 2)).eval()
    T = 4
    z = model.latents({v: torch.randn(T, 4, 8) for v in model.views})
    states = torch.randn(T, 7) * 0.1
    actions = torch.randn(T - 1, 7) * 0.05
    pred = one_step_predictions(model, z, states, actions, context=1)
    with torch.no_grad():
        for t in range(T - 1):
            ref = model.rollout({v: z[v][t : t + 1] for v in model.views}, states[t : t + 1], actions[None, t : t + 1])
            for v in model.views:
                torch.testing.assert_close(pred[v][t], ref[v][0, 0], atol=1e-5, rtol=1e-4)


def test_bad_view_and_time():
    ep = AnalysisEpisode(
        name="e",
        side=np.zeros((3, 8, 8, 3), np.uint8),
        wrist=np.zeros((3, 8, 8, 3), np.uint8),
        states=np.zeros((3, 7), np.float32),
        actions=np.zeros((2, 7), np.float32),
        rows=np.arange(3),
    )
    with pytest.raises(DataError, match="unknown view 'top'"):
        check_view("top")
    with pytest.raises(DataError, match="last frame"):
        check_time(2, ep)
    with pytest.raises(DataError, match="0..1"):
        check_time(-1, ep)
    assert check_time(1, ep) == 1


def test_unique_encoder_labels():
    from duetwm.analysis.sources import FeatureSource, unique_encoder_labels

    class Enc:
        name, image_size = "dinov3", 224

        def __init__(self, fp):
            self.fp = fp

        def fingerprint(self):
            return self.fp

    a, b = Enc("dinov3-224px-aaaaaa111111"), Enc("dinov3-224px-bbbbbb222222")
    encs = [FeatureSource("x", a), FeatureSource("y", b)]
    preds = [FeatureSource("run1", b, model=object())]
    unique_encoder_labels(encs, preds)
    assert [e.label for e in encs] == ["dinov3@224", "dinov3@224-222222"]
    assert preds[0].encoder_label == "dinov3@224-222222" and preds[0].label == "run1"
