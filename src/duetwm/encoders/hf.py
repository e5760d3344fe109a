"""DINOv3 and V-JEPA 2 through Hugging Face transformers, from a hub id or a local directory.

* ``dinov3``: ``DINOv3ViTModel``; ``last_hidden_state`` is ``[B, 1 + R + P, D]`` (CLS, R register
  tokens, patches row-major) — we keep the patches only.
* ``vjepa2``: ``VJEPA2Model.get_vision_features`` on a video ``[B, T, C, H, W]``; a single image is
  duplicated into the 2-frame tubelet, which yields exactly one frame of ``P`` patch tokens. Its RoPE
  grid is built from ``config.crop_size``, so we set ``crop_size = image_size`` when loading (a
  mismatch would silently use wrong positions).

The weights of the paper's checkpoints cannot be downloaded on an offline machine; their configs are
known here so that ``describe_encoder`` (and ``duet info``) work without network access.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import torch

from duetwm.core import HUB_ID
from duetwm.encoders.base import FrozenEncoder
from duetwm.encoders.config import EncoderConfig
from duetwm.errors import CheckpointError

# The paper's checkpoints (the DINOv3 one is gated: accept the licence on the hub, then `hf auth login`).
DEFAULT_PATHS = {
    "dinov3": "facebook/dinov3-vith16plus-pretrain-lvd1689m",
    "vjepa2": "facebook/vjepa2-vitg-fpc64-256",
}
MODEL_TYPES = {"dinov3": "dinov3_vit", "vjepa2": "vjepa2"}

# Architectures of known hub checkpoints (only the fields that differ from the class defaults).
# The V-JEPA 2 checkpoints share their tokenizer: 16 px patches, 2-frame tubelets, 256 px crops, 64-frame clips.
_VJEPA2_FPC64_256 = dict(patch_size=16, tubelet_size=2, crop_size=256, frames_per_clip=64)
KNOWN_CONFIGS = {
    "facebook/dinov3-vith16plus-pretrain-lvd1689m": dict(
        hidden_size=1280,
        intermediate_size=5120,
        num_hidden_layers=32,
        num_attention_heads=20,
        num_register_tokens=4,
        use_gated_mlp=True,
        hidden_act="silu",
        patch_size=16,
        layerscale_value=1e-5,
    ),
    # ViT-g/16: MLP width 6144 = 1408 * 48 / 11
    "facebook/vjepa2-vitg-fpc64-256": dict(
        _VJEPA2_FPC64_256, hidden_size=1408, num_hidden_layers=40, num_attention_heads=22, mlp_ratio=48 / 11
    ),
    "facebook/vjepa2-vitl-fpc64-256": dict(
        _VJEPA2_FPC64_256, hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, mlp_ratio=4.0
    ),
}

log = logging.getLogger(__name__)


def _classes(kind: str):
    from duetwm.quiet import quiet_transformers

    quiet_transformers()  # no "Loading weights" bar
    if kind == "dinov3":
        from transformers import DINOv3ViTConfig, DINOv3ViTModel

        return DINOv3ViTConfig, DINOv3ViTModel
    from transformers import VJEPA2Config, VJEPA2Model

    return VJEPA2Config, VJEPA2Model


def resolve_path(cfg: EncoderConfig) -> tuple[str, bool]:
    """``(path, is_local_dir)`` for the checkpoint of ``cfg``; raises if a local directory is missing."""
    path = cfg.path or DEFAULT_PATHS[cfg.name]
    p = Path(path).expanduser()
    if p.is_dir():
        if not (p / "config.json").is_file():
            raise CheckpointError(
                f"encoder checkpoint directory {p} has no config.json "
                "(expected a directory written by save_pretrained)"
            )
        return str(p), True
    if p.exists():
        raise CheckpointError(
            f"encoder.path {path!r} is a file; expected a hub id or a directory " "written by save_pretrained"
        )
    looks_local = path.startswith((".", "/", "~")) or os.sep in path.replace("/", "", 1) or not HUB_ID.match(path)
    if looks_local:
        raise CheckpointError(
            f"encoder checkpoint directory {path!r} does not exist "
            "(encoder.path is a local directory or a hub id like 'facebook/dinov3-...')"
        )
    return path, False


def _local_config_dict(path: str, kind: str) -> dict:
    try:
        data = json.loads((Path(path) / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"cannot read {Path(path) / 'config.json'}: {e}") from None
    mt = data.get("model_type")
    if mt != MODEL_TYPES[kind]:
        raise CheckpointError(
            f"{Path(path) / 'config.json'} has model_type {mt!r}; encoder {kind!r} "
            f"needs a {MODEL_TYPES[kind]!r} checkpoint"
        )
    return data


def load_config(cfg: EncoderConfig):
    """The transformers config of ``cfg``'s checkpoint without loading weights (local dir, known id or hub cache)."""
    config_cls, _ = _classes(cfg.name)
    path, local = resolve_path(cfg)
    if local:
        _local_config_dict(path, cfg.name)
        config = config_cls.from_pretrained(path)
    elif path in KNOWN_CONFIGS:
        config = config_cls(**KNOWN_CONFIGS[path])
    else:
        try:
            config = config_cls.from_pretrained(path, revision=cfg.revision)
        except OSError as e:
            raise CheckpointError(
                f"cannot fetch the config of hub checkpoint {path!r} ({e}); "
                "download it first or point encoder.path at a local directory"
            ) from None
    if cfg.name == "vjepa2":
        config.crop_size = cfg.image_size  # the RoPE grid follows crop_size
    _check_size(cfg, config)
    return config


def _hub_commit(cfg: EncoderConfig) -> str | None:
    """The commit hash a hub checkpoint's ``revision`` resolves to (from the cached snapshot's folder name)."""
    from huggingface_hub import hf_hub_download

    path = Path(hf_hub_download(cfg.path or DEFAULT_PATHS[cfg.name], "config.json", revision=cfg.revision))
    return path.parent.name if path.parent.parent.name == "snapshots" else cfg.revision


def image_statistics(cfg: EncoderConfig) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(mean, std)`` from the checkpoint's ``preprocessor_config.json`` (``image_mean`` / ``image_std``),
    ImageNet's where it has none. (DINOv3's satellite checkpoints, ``*-sat493m``, use other statistics.)"""
    from duetwm.encoders.base import IMAGENET_MEAN, IMAGENET_STD

    path, local = resolve_path(cfg)
    if local:
        file = Path(path) / "preprocessor_config.json"
        if not file.is_file():
            return IMAGENET_MEAN, IMAGENET_STD
    else:
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

        try:
            file = Path(hf_hub_download(path, "preprocessor_config.json", revision=cfg.revision))
        except LocalEntryNotFoundError:  # offline and not cached (a subclass: first): what earlier versions used
            log.warning("%s: preprocessor_config.json is not cached; normalising with ImageNet statistics", path)
            return IMAGENET_MEAN, IMAGENET_STD
        except EntryNotFoundError:  # the repo has none
            return IMAGENET_MEAN, IMAGENET_STD
    try:
        data = json.loads(file.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{file}: unreadable preprocessor config ({e})") from None
    if data.get("do_normalize") is False:
        return (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    mean, std = data.get("image_mean", IMAGENET_MEAN), data.get("image_std", IMAGENET_STD)
    ok = all(
        isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v)
        for v in (mean, std)
    )
    if not ok or min(std) <= 0:
        raise CheckpointError(f"{file}: image_mean / image_std must be 3 numbers each, std > 0 (got {mean}, {std})")
    return tuple(float(m) for m in mean), tuple(float(s) for s in std)


def _check_size(cfg: EncoderConfig, config) -> None:
    ps = config.patch_size if isinstance(config.patch_size, int) else config.patch_size[0]
    if cfg.image_size % ps:
        raise CheckpointError(
            f"encoder.image_size={cfg.image_size} is not a multiple of the " f"{cfg.name} patch size {ps}"
        )


def _weights_hash(path: str) -> str:
    """Content hash of a local checkpoint: config.json plus size and head/tail bytes of each weight file."""
    h = hashlib.sha256((Path(path) / "config.json").read_bytes())
    for f in sorted(Path(path).iterdir()):
        if f.suffix in (".safetensors", ".bin", ".pt", ".pth") and f.is_file():
            size = f.stat().st_size
            h.update(f"{f.name}:{size}".encode())
            with open(f, "rb") as fh:
                h.update(fh.read(1 << 20))
                if size > 2 << 20:
                    fh.seek(-(1 << 20), os.SEEK_END)
                    h.update(fh.read())
    return h.hexdigest()


def describe(cfg: EncoderConfig) -> dict:
    """Name, width, patch grid, image size and parameter count, counted on the meta device (no weights)."""
    config = load_config(cfg)
    _, model_cls = _classes(cfg.name)
    with torch.device("meta"):
        model = model_cls(config)
    module = model.encoder if cfg.name == "vjepa2" else model  # V-JEPA 2's masked predictor is not used
    n = sum(p.numel() for p in module.parameters())
    g = cfg.image_size // (config.patch_size if isinstance(config.patch_size, int) else config.patch_size[0])
    return {
        "name": cfg.name,
        "dim": int(config.hidden_size),
        "patch_grid": (g, g),
        "image_size": cfg.image_size,
        "params": int(n),
    }


class _HFEncoder(FrozenEncoder):
    """Shared loading for the transformers backbones."""

    def __init__(self, cfg: EncoderConfig, device="cpu"):
        super().__init__(cfg, device)
        config = load_config(cfg)
        _, model_cls = _classes(cfg.name)
        self.source, self.local = resolve_path(cfg)
        self._hash: str | None = None  # of a local checkpoint's files, computed on first use
        from safetensors import SafetensorError

        try:
            model = model_cls.from_pretrained(self.source, config=config, dtype=self.dtype, revision=cfg.revision)
        except (OSError, SafetensorError, RuntimeError, ValueError) as e:  # missing, corrupt or mismatched weights
            hint = (
                " — the DINOv3 checkpoints are gated: accept the licence on huggingface.co and run " "`hf auth login`"
                if cfg.name == "dinov3" and not self.local
                else ""
            )
            raise CheckpointError(f"cannot load {cfg.name} weights from {self.source!r}: {e}{hint}") from None
        ps = config.patch_size if isinstance(config.patch_size, int) else config.patch_size[0]
        self.patch_size = ps
        self.patch_grid = (cfg.image_size // ps, cfg.image_size // ps)
        self.dim = int(config.hidden_size)
        self._revision = getattr(config, "_commit_hash", None) or (None if self.local else _hub_commit(cfg))
        self.model = model
        self._freeze()
        self.set_normalization(*image_statistics(cfg))

    def _weights_identity(self) -> str:
        if self.local:
            if self._hash is None:
                self._hash = _weights_hash(self.source)
            return self._hash
        return f"{self.source}@{self._revision}"


class DINOv3Encoder(_HFEncoder):
    """DINOv3 ViT patch tokens (CLS and register tokens dropped), 224 px by default."""

    name = "dinov3"

    def __init__(self, cfg: EncoderConfig, device="cpu"):
        super().__init__(cfg, device)
        self.num_register_tokens = int(self.model.config.num_register_tokens)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.model(pixel_values=x).last_hidden_state  # [b, 1 + R + P, D]
        return h[:, 1 + self.num_register_tokens :]  # [b, P, D], row-major


class VJEPA2Encoder(_HFEncoder):
    """V-JEPA 2 encoder tokens of one image duplicated into a 2-frame tubelet, 256 px by default."""

    name = "vjepa2"

    def __init__(self, cfg: EncoderConfig, device="cpu"):
        super().__init__(cfg, device)
        del self.model.predictor  # the masked-prediction predictor is never used
        self.tubelet = int(self.model.config.tubelet_size)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        video = x.unsqueeze(1).expand(-1, self.tubelet, -1, -1, -1)  # [b, T=tubelet, 3, S, S]
        return self.model.get_vision_features(pixel_values_videos=video)  # [b, P, D]
