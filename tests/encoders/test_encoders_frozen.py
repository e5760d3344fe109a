"""Frozen encoders: real loading paths (tiny random transformers checkpoints, real EfficientNet weights)."""

import pytest
import torch
import torch.nn.functional as F

from duetwm.encoders.base import IMAGENET_MEAN, IMAGENET_STD
from duetwm.encoders.build import build_encoder, describe_encoder
from duetwm.encoders.config import EncoderConfig
from duetwm.errors import CheckpointError, ConfigError, DataError


def _reference_preprocess(images: torch.Tensor, size: int) -> torch.Tensor:
    x = images.float() / 255.0
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)


def _images(n, h=72, w=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, h, w), generator=g, dtype=torch.uint8)


@pytest.fixture(scope="module")
def tiny_dinov3_dir(tmp_path_factory):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    torch.manual_seed(0)
    cfg = DINOv3ViTConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_register_tokens=3,
        patch_size=16,
        image_size=64,
        use_gated_mlp=True,
        hidden_act="silu",
    )
    d = tmp_path_factory.mktemp("dinov3")
    DINOv3ViTModel(cfg).eval().save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def tiny_vjepa2_dir(tmp_path_factory):
    from transformers import VJEPA2Config, VJEPA2Model

    torch.manual_seed(0)
    cfg = VJEPA2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        mlp_ratio=2.0,
        crop_size=64,
        frames_per_clip=4,
        pred_hidden_size=32,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
    )
    d = tmp_path_factory.mktemp("vjepa2")
    VJEPA2Model(cfg).eval().save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def effnet():
    return build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=64, batch_size=3))


def test_dinov3_roundtrip_drops_cls_and_registers(tiny_dinov3_dir):
    from transformers import DINOv3ViTModel

    enc = build_encoder(EncoderConfig(name="dinov3", path=str(tiny_dinov3_dir), image_size=64))
    assert (enc.dim, enc.patch_grid, enc.num_patches) == (32, (4, 4), 16)
    imgs = _images(2)
    z = enc.encode(imgs)
    assert z.shape == (2, 16, 32) and z.dtype == torch.float32
    raw = DINOv3ViTModel.from_pretrained(tiny_dinov3_dir).eval()
    with torch.no_grad():
        h = raw(pixel_values=_reference_preprocess(imgs, 64)).last_hidden_state
    assert h.shape[1] == 1 + 3 + 16
    torch.testing.assert_close(z, h[:, 1 + 3 :], atol=1e-5, rtol=1e-5)
    # a larger image size is a larger patch grid (RoPE positions)
    enc96 = build_encoder(EncoderConfig(name="dinov3", path=str(tiny_dinov3_dir), image_size=96))
    assert enc96.encode(imgs).shape == (2, 36, 32)
    assert enc96.fingerprint() != enc.fingerprint()


def test_vjepa2_roundtrip_tubelet_and_crop_size(tiny_vjepa2_dir):
    from transformers import VJEPA2Model

    enc = build_encoder(EncoderConfig(name="vjepa2", path=str(tiny_vjepa2_dir), image_size=64))
    imgs = _images(2)
    z = enc.encode(imgs)
    assert z.shape == (2, 16, 32) and enc.patch_grid == (4, 4)
    raw = VJEPA2Model.from_pretrained(tiny_vjepa2_dir).eval()
    video = _reference_preprocess(imgs, 64)[:, None].repeat(1, 2, 1, 1, 1)  # [B, 2, 3, S, S]
    with torch.no_grad():
        ref = raw.get_vision_features(pixel_values_videos=video)
    torch.testing.assert_close(z, ref, atol=1e-5, rtol=1e-5)
    # another image size overrides crop_size so the RoPE grid matches: 80 px -> 5x5 patches
    enc80 = build_encoder(EncoderConfig(name="vjepa2", path=str(tiny_vjepa2_dir), image_size=80))
    assert enc80.model.config.crop_size == 80
    assert enc80.encode(imgs).shape == (2, 25, 32)


def test_efficientnet_real_weights_distinguish_images(effnet):
    a, b = _images(1, seed=1), _images(1, seed=2)
    za, za2, zb = effnet.encode(a), effnet.encode(a), effnet.encode(b)
    assert za.shape == (1, 16, 112)
    assert torch.equal(za, za2)
    assert (za - zb).abs().mean() > 1e-2


def test_efficientnet_folded_channels_last_network_equals_the_package_forward(effnet):
    """The batch norms folded into the convolutions and the channels-last layout compute the package's own
    network: its ImageNet weights, stem and blocks 0-10, batch norms applied as it applies them."""
    import contextlib
    import io

    from duetwm.encoders.efficientnet import _packages, _truncate

    EfficientNet, weights = _packages()
    with contextlib.redirect_stdout(io.StringIO()):
        raw = _truncate(EfficientNet.from_pretrained("efficientnet-lite0", weights_path=weights, image_size=64), 10)
    raw.eval()
    assert not torch.allclose(raw._bn0.running_var, torch.ones_like(raw._bn0.running_var))  # ImageNet stats
    imgs = _images(3)
    with torch.no_grad():
        x = effnet.preprocess(imgs)
        ref = raw._swish(raw._bn0(raw._conv_stem(x)))
        for blk in raw._blocks:
            ref = blk(ref)
        ref = ref.flatten(2).transpose(1, 2)
    z = effnet.encode(imgs)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in effnet.net.modules())
    assert effnet.net._conv_stem.weight.is_contiguous(memory_format=torch.channels_last)
    assert (z - ref).abs().max() < 1e-4 * ref.abs().max()


def test_uint8_float_numpy_agree_and_chunking(effnet):
    imgs = _images(7)
    z_u8 = effnet.encode(imgs)
    torch.testing.assert_close(effnet.encode(imgs.float() / 255.0), z_u8, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(effnet.encode(imgs.numpy()), z_u8)
    one = build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=64, batch_size=64))
    torch.testing.assert_close(one.encode(imgs), z_u8, atol=1e-4, rtol=1e-4)  # batch_size 3 chunks vs one batch
    per_image = torch.cat([effnet.encode(imgs[i : i + 1]) for i in range(7)])
    torch.testing.assert_close(per_image, z_u8, atol=1e-4, rtol=1e-4)


def test_frozen_no_grads_params_unchanged(effnet):
    before = {k: v.clone() for k, v in effnet.state_dict().items()}
    effnet.train()  # a parent model's train() must not unfreeze BatchNorm
    assert not effnet.training and not any(m.training for m in effnet.net.modules())
    x = (_images(2).float() / 255).requires_grad_(True)
    z = effnet.encode(x)
    assert not z.requires_grad
    assert all(not p.requires_grad for p in effnet.parameters())
    after = effnet.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_fingerprint_stable_and_sensitive(effnet):
    same = build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=64, batch_size=17))
    assert same.fingerprint() == effnet.fingerprint()  # batch size does not change features
    other_size = build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=96))
    other_block = build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=64, block=7))
    assert len({effnet.fingerprint(), other_size.fingerprint(), other_block.fingerprint()}) == 3
    assert other_block.dim == 80 and other_block.encode(_images(1)).shape == (1, 16, 80)


def test_describe_paper_presets_offline():
    d = describe_encoder(EncoderConfig(name="dinov3", image_size=224))
    assert d == {"name": "dinov3", "dim": 1280, "patch_grid": (14, 14), "image_size": 224, "params": 840_592_640}
    v = describe_encoder(EncoderConfig(name="vjepa2", image_size=256))
    assert v == {"name": "vjepa2", "dim": 1408, "patch_grid": (16, 16), "image_size": 256, "params": 1_012_173_952}
    e = describe_encoder(EncoderConfig(name="efficientnet-lite0", image_size=128))
    assert (e["dim"], e["patch_grid"]) == (112, (8, 8))


def test_describe_local_dir_matches_built(tiny_dinov3_dir, effnet):
    cfg = EncoderConfig(name="dinov3", path=str(tiny_dinov3_dir), image_size=64)
    d = describe_encoder(cfg)
    enc = build_encoder(cfg)
    assert (d["dim"], d["patch_grid"], d["params"]) == (enc.dim, enc.patch_grid, enc.num_params)
    e = describe_encoder(EncoderConfig(name="efficientnet-lite0", image_size=64))
    assert e["params"] == effnet.num_params


def test_bad_inputs_give_clear_errors(effnet, tmp_path, tiny_vjepa2_dir):
    with pytest.raises(DataError, match="3 channels"):
        effnet.encode(torch.zeros(1, 4, 32, 32, dtype=torch.uint8))
    with pytest.raises(DataError, match="permute"):
        effnet.encode(torch.zeros(1, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(DataError, match="3-D"):
        effnet.encode(torch.zeros(3, 32, 32, dtype=torch.uint8))
    with pytest.raises(DataError, match=r"\[0, 1\]"):
        effnet.encode(torch.full((1, 3, 32, 32), 255.0))
    with pytest.raises(ConfigError, match="encoder.name"):
        EncoderConfig(name="resnet")
    bad = EncoderConfig()
    bad.name = "resnet"
    with pytest.raises(ConfigError, match="unknown encoder"):
        build_encoder(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        build_encoder(EncoderConfig(name="dinov3", path=str(tmp_path / "missing")))
    with pytest.raises(CheckpointError, match="config.json"):
        build_encoder(EncoderConfig(name="dinov3", path=str(tmp_path)))
    with pytest.raises(CheckpointError, match="model_type"):
        build_encoder(EncoderConfig(name="dinov3", path=str(tiny_vjepa2_dir)))


def test_uncached_hub_id_offline_is_a_checkpoint_error():
    with pytest.raises(CheckpointError, match="hf auth login"):
        build_encoder(EncoderConfig(name="dinov3"))  # gated paper checkpoint, not in the offline cache


def test_bfloat16_runs_and_returns_float32():
    cfg = EncoderConfig(name="efficientnet-lite0", image_size=64, dtype="bfloat16")
    enc = build_encoder(cfg)
    ref = build_encoder(EncoderConfig(name="efficientnet-lite0", image_size=64, dtype="float32"))
    imgs = _images(2)
    z, zr = enc.encode(imgs), ref.encode(imgs)
    assert z.dtype == torch.float32 and enc.dtype == torch.bfloat16
    assert (z - zr).abs().mean() < 0.1 * zr.abs().mean()
    # portable: the fingerprint names weights and preprocessing, not the compute dtype (bf16 on CUDA,
    # fp32 on a CPU under dtype auto), so a model trained on one device loads on the other
    assert enc.fingerprint() == ref.fingerprint()


def test_corrupt_or_missing_weights_are_checkpoint_errors(tiny_dinov3_dir, tmp_path):
    import shutil

    d = tmp_path / "ckpt"
    shutil.copytree(tiny_dinov3_dir, d)
    weights = next(d.glob("*.safetensors"))
    weights.write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="cannot load dinov3 weights"):
        build_encoder(EncoderConfig(name="dinov3", path=str(d), image_size=64))
    weights.unlink()
    with pytest.raises(CheckpointError, match="cannot load dinov3 weights") as info:
        build_encoder(EncoderConfig(name="dinov3", path=str(d), image_size=64))
    assert "hf auth login" not in str(info.value)  # a local directory: the gated-hub hint would mislead


def test_unavailable_or_malformed_device_is_a_config_error():
    with pytest.raises(ConfigError, match="not a valid torch device"):
        build_encoder(EncoderConfig(image_size=64), device="bogus")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="not available on this machine"):
            build_encoder(EncoderConfig(image_size=64), device="cuda")
    with pytest.raises(ConfigError, match="not available on this machine"):
        build_encoder(EncoderConfig(image_size=64), device=f"cuda:{torch.cuda.device_count() + 3}")


SAT_MEAN, SAT_STD = (0.430, 0.411, 0.296), (0.213, 0.156, 0.143)  # DINOv3's satellite (SAT-493M) statistics


def _with_preprocessor(src, dst, **fields):
    import json
    import shutil

    shutil.copytree(src, dst)
    (dst / "preprocessor_config.json").write_text(
        json.dumps({"image_processor_type": "DINOv3ViTImageProcessorFast", "do_normalize": True} | fields)
    )
    return dst


def test_dinov3_normalises_with_its_preprocessor_config(tiny_dinov3_dir, tmp_path):
    from transformers import DINOv3ViTModel

    d = _with_preprocessor(tiny_dinov3_dir, tmp_path / "sat", image_mean=list(SAT_MEAN), image_std=list(SAT_STD))
    enc = build_encoder(EncoderConfig(name="dinov3", path=str(d), image_size=64))
    imagenet = build_encoder(EncoderConfig(name="dinov3", path=str(tiny_dinov3_dir), image_size=64))
    assert (enc.image_mean, enc.image_std) == (SAT_MEAN, SAT_STD)
    assert (imagenet.image_mean, imagenet.image_std) == (IMAGENET_MEAN, IMAGENET_STD)
    imgs = _images(2)
    x = F.interpolate(imgs.float() / 255.0, size=(64, 64), mode="bilinear", antialias=True, align_corners=False)
    x = (x - torch.tensor(SAT_MEAN).view(1, 3, 1, 1)) / torch.tensor(SAT_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        ref = DINOv3ViTModel.from_pretrained(d).eval()(pixel_values=x).last_hidden_state[:, 1 + 3 :]
    torch.testing.assert_close(enc.encode(imgs), ref, atol=1e-5, rtol=1e-5)
    assert enc.fingerprint() != imagenet.fingerprint()  # other statistics, other features
    bad = _with_preprocessor(tiny_dinov3_dir, tmp_path / "bad", image_mean=[0.5, 0.5], image_std=[0.2, 0.2, 0.2])
    with pytest.raises(CheckpointError, match="image_mean / image_std must be 3 numbers"):
        build_encoder(EncoderConfig(name="dinov3", path=str(bad), image_size=64))


@pytest.mark.slow
def test_dinov3_from_a_hub_id_at_a_revision_offline(tiny_dinov3_dir, tmp_path):
    """A hub id and ``encoder.revision`` resolve through a test-written Hugging Face cache, offline."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    from duetwm.data.testing import write_hub_snapshot

    files = _with_preprocessor(tiny_dinov3_dir, tmp_path / "f", image_mean=list(SAT_MEAN), image_std=list(SAT_STD))
    write_hub_snapshot(tmp_path / "cache", "someone/tiny-dinov3", files, revisions=("main", "v1"), commit="c" * 40)
    code = (
        "import json; from duetwm.encoders.build import build_encoder; from duetwm.encoders.config import EncoderConfig\n"
        "for rev in ('v1', None):\n"
        "    e = build_encoder(EncoderConfig(name='dinov3', path='someone/tiny-dinov3', revision=rev, image_size=64))\n"
        "    print(json.dumps([e._weights_identity(), e.image_mean, list(e.encode(__import__('torch').zeros(1, 3, 8, 8,"
        " dtype=__import__('torch').uint8)).shape)]))\n"
        "try:\n"
        "    build_encoder(EncoderConfig(name='dinov3', path='someone/tiny-dinov3', revision='v2', image_size=64))\n"
        "except Exception as err:\n"
        "    print(type(err).__name__)\n"
    )
    src = str(Path(__file__).resolve().parents[2] / "src")
    env = os.environ | {"HF_HUB_CACHE": str(tmp_path / "cache"), "HF_HUB_OFFLINE": "1", "PYTHONPATH": src}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    for line in lines[:2]:
        ident, mean, shape = json.loads(line)
        assert ident == "someone/tiny-dinov3@" + "c" * 40 and tuple(mean) == SAT_MEAN and shape == [1, 16, 32]
    assert lines[2] == "CheckpointError"
