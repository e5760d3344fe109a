"""Configuration of the frozen image encoder."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from duetwm.errors import check

ENCODER_NAMES = ("efficientnet-lite0", "dinov3", "vjepa2")


@dataclass
class EncoderConfig:
    """Which frozen encoder turns a camera image into patch latents ``[P, D]``.

    Attributes:
        name: ``efficientnet-lite0`` (offline default, PyPI weights), ``dinov3`` or ``vjepa2``
            (Hugging Face transformers).  ``describe_encoder`` / ``build_encoder`` accept these only.
        path: hub id or local directory of the transformers checkpoint (``dinov3``/``vjepa2``);
            ``None`` uses the paper's checkpoint id. Ignored by ``efficientnet-lite0``.
        revision: hub revision (branch, tag or commit hash) of ``path``; ``None`` is the hub's default
            branch. Only for hub ids (a local directory has no revisions).
        image_size: square input side in pixels (224 for DINOv3, 256 for V-JEPA 2, 128 for the CPU presets).
        batch_size: images per forward chunk, bounds peak memory for large batches.
        dtype: ``auto`` (bf16 on CUDA, fp32 on CPU), ``float32``, ``bfloat16`` or ``float16``.
        block: EfficientNet block whose stride-16 output is used (10 = the last stride-16 block).
    """

    name: Literal["efficientnet-lite0", "dinov3", "vjepa2"] = "efficientnet-lite0"
    path: str | None = None
    revision: str | None = None
    image_size: int = 224
    batch_size: int = 64
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"
    block: int = 10

    def __post_init__(self):
        check(self.name in ENCODER_NAMES, "encoder.name", self.name, f"unknown encoder (known: {list(ENCODER_NAMES)})")
        check(
            self.dtype in ("auto", "float32", "bfloat16", "float16"),
            "encoder.dtype",
            self.dtype,
            "must be auto, float32, bfloat16 or float16",
        )
        check(
            self.image_size >= 32 and self.image_size % 16 == 0,
            "encoder.image_size",
            self.image_size,
            "must be a multiple of 16 and at least 32",
        )
        check(self.batch_size >= 1, "encoder.batch_size", self.batch_size, "must be >= 1")
        check(5 <= self.block <= 10, "encoder.block", self.block, "EfficientNet stride-16 blocks are 5..10")
