"""Build a frozen encoder from its config, or describe it without loading weights (see the package docstring)."""

from __future__ import annotations

import torch

from duetwm.encoders.base import FrozenEncoder
from duetwm.encoders.config import ENCODER_NAMES, EncoderConfig
from duetwm.errors import ConfigError


def _check_name(cfg: EncoderConfig) -> None:
    if cfg.name not in ENCODER_NAMES:
        raise ConfigError(
            f"config field 'encoder.name' = {cfg.name!r}: unknown encoder " f"(known: {list(ENCODER_NAMES)})"
        )


def _check_device(device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device``; a :class:`ConfigError` if it is malformed or not available here."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"device {device!r} is not a valid torch device ({e})") from None
    if dev.type == "cuda" and (not torch.cuda.is_available() or (dev.index or 0) >= torch.cuda.device_count()):
        raise ConfigError(
            f"device {device!r} is not available on this machine "
            f"({torch.cuda.device_count()} CUDA device(s)); use --device cpu"
        )
    return dev


def build_encoder(cfg: EncoderConfig, device: str | torch.device = "cpu") -> FrozenEncoder:
    """Load the frozen encoder described by ``cfg`` onto ``device`` (eval mode, no gradients)."""
    _check_name(cfg)
    device = _check_device(device)
    if cfg.name == "efficientnet-lite0":
        from duetwm.encoders.efficientnet import EfficientNetLite0Encoder

        return EfficientNetLite0Encoder(cfg, device)
    from duetwm.encoders.hf import DINOv3Encoder, VJEPA2Encoder

    return (DINOv3Encoder if cfg.name == "dinov3" else VJEPA2Encoder)(cfg, device)


def describe_encoder(cfg: EncoderConfig) -> dict:
    """``{"name", "dim", "patch_grid": (h, w), "image_size", "params"}`` without loading weights."""
    _check_name(cfg)
    if cfg.name == "efficientnet-lite0":
        from duetwm.encoders.efficientnet import describe
    else:
        from duetwm.encoders.hf import describe
    return describe(cfg)
