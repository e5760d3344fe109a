"""The frozen-feature cache: same loss as encoding on the fly, refused when it does not match, resumable."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
import _train_fakes as F  # noqa: E402

from duetwm.encoders import build_encoder  # noqa: E402
from duetwm.errors import CheckpointError  # noqa: E402
from duetwm.models import build_world_model  # noqa: E402
from duetwm.train import batches  # noqa: E402
from duetwm.train.batches import CachedClips, clip_features, collate_clips  # noqa: E402
from duetwm.train.cache import FeatureCache, encode_dataset, shard_path  # noqa: E402
from duetwm.train.trainer import LossModule, train  # noqa: E402


@pytest.fixture(scope="module")
def cache32(tmp_path_factory):
    """A float32 cache of the stand-in data (encoded once for this module)."""
    out = tmp_path_factory.mktemp("cache32")
    with pytest.MonkeyPatch.context() as mp:
        F.install(mp)
        encode_dataset(F.tiny_config(cache_dtype="float32"), out, device="cpu", progress=False)
    return out


def _loss_both_ways(cfg, cache_dir):
    enc = build_encoder(cfg.encoder)
    torch.manual_seed(0)
    model = build_world_model(cfg.model, enc_dim=enc.dim, patch_grid=enc.patch_grid)
    loss_module = LossModule(model)
    idx = [0, 7, 20, 33]
    images = F.FakeClips(F.TRAIN_EPISODES, frames=cfg.data.frames, size=32)
    cached = CachedClips(F.FakeClips(F.TRAIN_EPISODES, frames=cfg.data.frames, size=32, load_images=False),
                         FeatureCache(cache_dir))
    b1, b2 = collate_clips([images[i] for i in idx]), collate_clips([cached[i] for i in idx])
    assert "side" in b1 and "side" not in b2  # one batch carries images, the other cached features only
    f1 = clip_features(b1, enc, model.views, torch.device("cpu"))
    f2 = clip_features(b2, None, model.views, torch.device("cpu"))
    (l1, t1), (l2, t2) = loss_module(*f1), loss_module(*f2)
    return f1, f2, (float(l1.detach()), float(l2.detach())), (t1, t2)


def test_cache_gives_the_same_loss_as_encoding_on_the_fly(cache32, tmp_path, monkeypatch):
    F.install(monkeypatch)
    cfg = F.tiny_config()
    f1, f2, (l1, l2), (t1, t2) = _loss_both_ways(cfg, cache32)
    for v in ("side", "wrist"):
        torch.testing.assert_close(f1[0][v], f2[0][v], rtol=1e-5, atol=1e-5)
    assert l1 == pytest.approx(l2, rel=1e-5)
    for k in t1:
        assert float(t1[k]) == pytest.approx(float(t2[k]), rel=1e-5)
    # the default half-precision cache agrees to fp16 rounding
    encode_dataset(cfg, tmp_path / "fp16", device="cpu", progress=False)
    _, f3, (_, l3), _ = _loss_both_ways(cfg, tmp_path / "fp16")
    assert f3[0]["side"].dtype == torch.float32
    assert l3 == pytest.approx(l1, rel=1e-2)
    assert json.loads((tmp_path / "fp16" / "manifest.json").read_text())["dtype"] == "float16"


def test_cache_of_another_encoder_is_refused(cache32, tmp_path, monkeypatch):
    F.install(monkeypatch)
    other = F.tiny_config()
    other.encoder.image_size = 48
    with pytest.raises(CheckpointError, match=r"does not match the config's encoder: fingerprint.*image_size"):
        train(other, tmp_path / "run", cache_dir=cache32, device="cpu", progress=False)
    other = F.tiny_config()
    other.encoder.block = 9  # same size, other layer: only the fingerprint and width differ
    with pytest.raises(CheckpointError, match="fingerprint"):
        FeatureCache(cache32).check_matches(build_encoder(other.encoder), "squash")
    with pytest.raises(CheckpointError, match="resize"):
        FeatureCache(cache32).check_matches(build_encoder(F.tiny_config().encoder), "crop")
    with pytest.raises(CheckpointError, match="not a feature cache"):
        FeatureCache(tmp_path)
    with pytest.raises(CheckpointError, match="no episode 'zzz'"):
        FeatureCache(cache32).features("zzz", [0])


def test_encode_resumes_after_a_kill(cache32, tmp_path, monkeypatch):
    F.install(monkeypatch)
    cfg = F.tiny_config(cache_dtype="float32")
    import safetensors.torch as st

    real_save, calls = st.save_file, {"n": 0}

    def dying_save(tensors, filename, metadata=None):
        calls["n"] += 1
        if calls["n"] == 3:  # killed while writing the third shard
            Path(filename).write_bytes(b"half a shard")
            raise KeyboardInterrupt
        real_save(tensors, filename, metadata=metadata)

    monkeypatch.setattr(st, "save_file", dying_save)
    out = tmp_path / "cache"
    with pytest.raises(KeyboardInterrupt):
        encode_dataset(cfg, out, device="cpu", progress=False)
    assert shard_path(out, 0).is_file() and shard_path(out, 1).is_file() and not shard_path(out, 2).is_file()
    with pytest.raises(CheckpointError, match="incomplete"):
        FeatureCache(out)
    monkeypatch.setattr(st, "save_file", real_save)

    encoded = {"frames": 0}
    real_frames = F.FakeReader.frames

    def counting(self, e, rows):
        encoded["frames"] += len(rows)
        return real_frames(self, e, rows)

    monkeypatch.setattr(F.FakeReader, "frames", counting)
    m = encode_dataset(cfg, out, device="cpu", progress=False)
    assert m["complete"] and encoded["frames"] == m["index"]["frames"] - 2 * cfg.train.cache_shard_frames
    resumed, fresh = FeatureCache(out), FeatureCache(cache32)
    for e in ("a", "c", "v"):
        rows = np.arange(0, 24, 5)
        for v in ("side", "wrist"):
            assert torch.equal(resumed.features(e, rows)[v], fresh.features(e, rows)[v])
    # a directory holding a cache of another config is not overwritten
    with pytest.raises(CheckpointError, match="another dtype"):
        encode_dataset(F.tiny_config(cache_dtype="float16"), out, device="cpu", progress=False)
