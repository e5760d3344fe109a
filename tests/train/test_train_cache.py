"""The frozen-feature cache: same loss as encoding on the fly, refused when it does not match, resumable."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _train_helpers import tiny_config

from duetwm.data.clips import ClipDataset
from duetwm.encoders.build import build_encoder
from duetwm.errors import CheckpointError
from duetwm.models.world_model import build_world_model
from duetwm.train.batches import CachedClips, clip_features, collate_clips
from duetwm.train.cache import FeatureCache, encode_dataset, shard_path
from duetwm.train.trainer import LossModule, train


def _loss_both_ways(cfg, cache_dir):
    """The trainer's loss on one batch of clips, from images (encoded now) and from the cache."""
    enc = build_encoder(cfg.encoder)
    torch.manual_seed(0)
    model = build_world_model(cfg.model, enc_dim=enc.dim, patch_grid=enc.patch_grid)
    idx = [0, 7, 20, 27]
    images = ClipDataset.from_config(cfg.data, image_size=32, split="train")
    cached = CachedClips(
        ClipDataset.from_config(cfg.data, image_size=32, split="train", load_images=False), FeatureCache(cache_dir)
    )
    b1, b2 = collate_clips([images[i] for i in idx]), collate_clips([cached[i] for i in idx])
    assert "side" in b1 and "side" not in b2  # one batch carries images, the other cached features only
    f1 = clip_features(b1, enc, model.views, torch.device("cpu"))
    f2 = clip_features(b2, None, model.views, torch.device("cpu"))
    with torch.no_grad():
        (l1, t1), (l2, t2) = LossModule(model)(*f1), LossModule(model)(*f2)
    return f1, f2, (float(l1), float(l2)), (t1, t2)


def test_cache_gives_the_same_loss_as_encoding_on_the_fly(tiny_data, tiny_cache, tmp_path):
    cfg = tiny_config(tiny_data)
    f1, f2, (l1, l2), (t1, t2) = _loss_both_ways(cfg, tiny_cache)
    for v in ("side", "wrist"):
        torch.testing.assert_close(f1[0][v], f2[0][v], rtol=1e-5, atol=1e-5)
    assert l1 == pytest.approx(l2, rel=1e-5)
    for k in t1:
        assert float(t1[k]) == pytest.approx(float(t2[k]), rel=1e-5)
    # the default half-precision cache agrees to fp16 rounding
    m = encode_dataset(cfg, tmp_path / "fp16", device="cpu", progress=False)
    assert m["dtype"] == "float16" and m["index"]["frames"] == 6 * 10  # every other row of 6 episodes
    _, f3, (_, l3), _ = _loss_both_ways(cfg, tmp_path / "fp16")
    assert f3[0]["side"].dtype == torch.float32
    assert l3 == pytest.approx(l1, rel=1e-2)
    saved = json.loads((tmp_path / "fp16" / "manifest.json").read_text())
    assert saved["encoder"]["fingerprint"] == build_encoder(cfg.encoder).fingerprint() and saved["complete"]


def test_cache_of_another_encoder_is_refused(tiny_data, tiny_cache, tmp_path):
    other = tiny_config(tiny_data)
    other.encoder.image_size = 48
    with pytest.raises(CheckpointError, match=r"does not match the config's encoder: fingerprint.*image_size"):
        train(other, tmp_path / "run", cache_dir=tiny_cache, device="cpu", progress=False)
    assert not (tmp_path / "run" / "checkpoints").exists()
    other = tiny_config(tiny_data)
    other.encoder.block = 9  # same size, another layer: the fingerprint differs
    with pytest.raises(CheckpointError, match="fingerprint"):
        FeatureCache(tiny_cache).check_matches(build_encoder(other.encoder), "squash")
    with pytest.raises(CheckpointError, match="resize"):
        FeatureCache(tiny_cache).check_matches(build_encoder(tiny_config(tiny_data).encoder), "crop")
    with pytest.raises(CheckpointError, match="not a feature cache"):
        FeatureCache(tmp_path)
    with pytest.raises(CheckpointError, match="no episode 'zzz'"):
        FeatureCache(tiny_cache).features("zzz", [0])
    with pytest.raises(CheckpointError, match="lacks rows"):
        FeatureCache(tiny_cache).features("ds/000001", [1])  # odd rows are never in a clip


def test_encode_resumes_after_a_kill(tiny_data, tiny_cache, tmp_path, monkeypatch):
    cfg = tiny_config(tiny_data, cache_dtype="float32")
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
    real_encode = type(build_encoder(cfg.encoder)).encode

    def counting(self, images):
        encoded["frames"] += len(images)
        return real_encode(self, images)

    monkeypatch.setattr(type(build_encoder(cfg.encoder)), "encode", counting)
    m = encode_dataset(cfg, out, device="cpu", progress=False)
    n_left = m["index"]["frames"] - 2 * cfg.train.cache_shard_frames
    assert m["complete"] and encoded["frames"] == 2 * n_left  # only the unfinished shards, both views
    resumed, fresh = FeatureCache(out), FeatureCache(tiny_cache)
    for e in ("ds/000000", "ds/000003", "ds/000005"):
        rows = list(range(0, 20, 2))
        for v in ("side", "wrist"):
            torch.testing.assert_close(resumed.features(e, rows)[v], fresh.features(e, rows)[v], rtol=1e-4, atol=1e-4)
    # a directory holding a cache for another config is not overwritten
    with pytest.raises(CheckpointError, match="another dtype"):
        encode_dataset(tiny_config(tiny_data, cache_dtype="float16"), out, device="cpu", progress=False)


def test_encode_into_a_corrupt_manifest_is_a_clear_error(tiny_data, tmp_path):
    out = tmp_path / "cache"
    out.mkdir()
    (out / "manifest.json").write_text('{"version": ')  # e.g. a disk filled up while someone edited it
    with pytest.raises(CheckpointError, match="unreadable cache manifest"):
        encode_dataset(tiny_config(tiny_data), out, device="cpu", progress=False)
    (out / "manifest.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="not a feature-cache manifest"):
        encode_dataset(tiny_config(tiny_data), out, device="cpu", progress=False)
    np.savez(out / "index.npz", episode_ids=np.array(["a"]), ep_offsets=np.array([0, 1]), rows=np.array([0]))
    with pytest.raises(CheckpointError, match="not a feature-cache manifest"):
        FeatureCache(out)
