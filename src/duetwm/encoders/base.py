"""The frozen-encoder interface shared by every backbone: input checks, resizing, normalisation, chunking.

A backbone subclass only implements ``_forward`` (normalised float images of the encoder's own
size -> patch tokens). Everything a caller relies on — uint8/float inputs, squash-resizing,
ImageNet normalisation, bounded-memory chunking, ``inference_mode``, float32 output, a stable
fingerprint for feature caches — lives here once.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from duetwm.encoders.config import EncoderConfig
from duetwm.errors import DataError

# ImageNet statistics used by DINOv3, V-JEPA 2 and the EfficientNet-Lite port alike.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def resolve_dtype(dtype: str, device: torch.device) -> torch.dtype:
    """``auto`` is bf16 on CUDA and fp32 elsewhere; explicit names map to torch dtypes."""
    if dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[dtype]


def channels_first(images: np.ndarray) -> torch.Tensor:
    """Images ``uint8 [..., H, W, 3]`` (files, simulator, requests) -> a new tensor ``[..., 3, H, W]`` (the encoders' layout)."""
    return torch.from_numpy(np.array(images, dtype=np.uint8)).movedim(-1, -3).contiguous()


def as_image_batch(images) -> torch.Tensor:
    """Validate an image batch ``[B, 3, H, W]`` (uint8, or float in [0, 1]) and return it as a tensor.

    Raises :class:`DataError` naming the problem (wrong rank, channel-last layout, channel count,
    dtype, float values outside [0, 1]).
    """
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(np.ascontiguousarray(images))
    if not isinstance(images, torch.Tensor):
        raise DataError(f"encoder input must be a torch.Tensor [B, 3, H, W], got {type(images).__name__}")
    shape = tuple(images.shape)
    if images.ndim != 4:
        hint = " (a single image? add a batch dimension with images[None])" if images.ndim == 3 else ""
        raise DataError(f"encoder input must have shape [B, 3, H, W], got {images.ndim}-D shape {shape}{hint}")
    if shape[1] != 3:
        hint = " (channel-last images: use images.permute(0, 3, 1, 2))" if shape[-1] == 3 else ""
        raise DataError(f"encoder input must have 3 channels in dim 1 ([B, 3, H, W]), got shape {shape}{hint}")
    if shape[0] == 0 or shape[2] == 0 or shape[3] == 0:
        raise DataError(f"encoder input is empty: shape {shape}")
    if images.dtype == torch.uint8:
        return images
    if not images.is_floating_point():
        raise DataError(f"encoder input must be uint8 or float in [0, 1], got dtype {images.dtype}")
    lo, hi = float(images.min()), float(images.max())
    if lo < -1e-3 or hi > 1 + 1e-3 or not np.isfinite(lo + hi):
        raise DataError(
            f"float encoder input must lie in [0, 1], got values in [{lo:.3g}, {hi:.3g}] "
            "(pass uint8 images, or divide by 255)"
        )
    return images


class FrozenEncoder(nn.Module):
    """A frozen image encoder: ``encode(images [B, 3, H, W]) -> patch latents [B, P, D]`` (float32).

    Attributes:
        name: encoder kind (``dinov3``, ``vjepa2``, ``efficientnet-lite0``).
        dim: feature width D.
        patch_grid: (h, w) of the patch grid; patches are returned row-major, ``P = h * w``.
        image_size: square side S every input is resized (squashed) to.
        device / dtype: where and in which precision the backbone runs.
    """

    name: str = ""

    def __init__(self, cfg: EncoderConfig, device: str | torch.device = "cpu"):
        super().__init__()
        self.cfg = cfg
        self.device = torch.device(device)
        self.dtype = resolve_dtype(cfg.dtype, self.device)
        self.image_size = cfg.image_size
        self.batch_size = cfg.batch_size
        self.dim: int = 0
        self.patch_grid: tuple[int, int] = (0, 0)
        self.register_buffer("mean", torch.empty(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.empty(1, 3, 1, 1), persistent=False)
        self.set_normalization(IMAGENET_MEAN, IMAGENET_STD)

    def set_normalization(self, mean, std) -> None:
        """The per-channel mean / std images are normalised with (ImageNet's unless the checkpoint says
        otherwise); part of the :meth:`fingerprint`."""
        self.image_mean = tuple(float(m) for m in mean)
        self.image_std = tuple(float(s) for s in std)
        self.mean.copy_(torch.tensor(self.image_mean).view(1, 3, 1, 1))
        self.std.copy_(torch.tensor(self.image_std).view(1, 3, 1, 1))

    # -- subclasses -------------------------------------------------------------------------
    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised images ``[b, 3, S, S]`` (backbone dtype, on device) -> ``[b, P, D]``."""
        raise NotImplementedError

    def _weights_identity(self) -> str:
        """A string identifying the exact weights (content hash or hub id + revision)."""
        raise NotImplementedError

    def _freeze(self) -> None:
        """eval() and requires_grad False on every parameter; call at the end of subclass __init__."""
        for p in self.parameters():
            p.requires_grad_(False)
        super().train(False)
        self.to(self.device)

    # -- public -------------------------------------------------------------------------------
    @property
    def num_patches(self) -> int:
        return self.patch_grid[0] * self.patch_grid[1]

    @property
    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def train(self, mode: bool = True):
        """Frozen: always stays in eval mode (BatchNorm statistics and DINOv3's RoPE jitter depend on it)."""
        return super().train(False)

    def fingerprint(self) -> str:
        """A stable hash over what defines the features: kind, weights, layer and preprocessing.

        The compute dtype is left out on purpose: ``auto`` is bf16 on CUDA and fp32 on a CPU, and a model
        trained on one must load on the other (the features differ by rounding only).
        """
        return self._fingerprint(self._fingerprint_key())

    def _fingerprint_key(self) -> dict:
        preprocess = {
            "resize": "squash-bilinear-antialias",
            "size": self.image_size,
            "mean": list(self.image_mean),
            "std": list(self.image_std),
        }
        return {
            "name": self.name,
            "weights": self._weights_identity(),
            "image_size": self.image_size,
            "layer": self._layer_identity(),
            "preprocess": preprocess,
        }

    def _fingerprint(self, key: dict) -> str:
        digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
        return f"{self.name}-{self.image_size}px-{digest}"

    def accepted_fingerprints(self) -> tuple[str, ...]:
        """:meth:`fingerprint` and the earlier form (which hashed the compute dtype instead of the
        preprocessing) for every dtype, so runs and caches written before stay usable."""
        base = {k: v for k, v in self._fingerprint_key().items() if k != "preprocess"}
        legacy = tuple(self._fingerprint({**base, "dtype": d}) for d in ("float32", "bfloat16", "float16"))
        return (self.fingerprint(),) + legacy

    def fingerprint_matches(self, fingerprint: str) -> bool:
        """Whether ``fingerprint`` (from a checkpoint or feature cache) names this encoder's features."""
        return fingerprint in self.accepted_fingerprints()

    def _layer_identity(self) -> str:
        return "last"

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 / [0, 1] float ``[b, 3, H, W]`` -> normalised float ``[b, 3, S, S]`` on device.

        Squash-resize (bilinear, antialias) straight to ``S x S``, as ``DINOv3ViTImageProcessor`` does.
        """
        x = images.to(self.device, non_blocking=True)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(
                x, size=(self.image_size, self.image_size), mode="bilinear", antialias=True, align_corners=False
            )
        x = (x - self.mean) / self.std
        return x.to(self.dtype)

    @torch.inference_mode()
    def encode(self, images) -> torch.Tensor:
        """Images ``[B, 3, H, W]`` (uint8, or float in [0, 1]) -> patch latents ``[B, P, D]`` float32 on device.

        Runs in chunks of ``cfg.batch_size`` images to bound peak memory.
        """
        images = as_image_batch(images)
        out = []
        for start in range(0, images.shape[0], self.batch_size):
            x = self.preprocess(images[start : start + self.batch_size])  # [b, 3, S, S]
            z = self._forward(x)  # [b, P, D]
            out.append(z.float())
        z = torch.cat(out, dim=0)
        assert z.shape[1:] == (self.num_patches, self.dim), (z.shape, self.patch_grid, self.dim)
        return z

    def forward(self, images) -> torch.Tensor:
        return self.encode(images)

    def extra_repr(self) -> str:
        return (
            f"name={self.name}, dim={self.dim}, patch_grid={self.patch_grid}, "
            f"image_size={self.image_size}, dtype={self.dtype}"
        )
