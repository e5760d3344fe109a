"""What the analyses compare: frozen encoders on their own, and world models (each with its encoder).

Encoder specs on the command line are ``NAME[@SIZE][=PATH]``: ``dinov3`` (paper checkpoint, 224 px),
``vjepa2@256=/ckpt/vjepa2-vitg``, ``efficientnet-lite0@128``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import torch

from duetwm.encoders.base import FrozenEncoder
from duetwm.encoders.build import build_encoder
from duetwm.encoders.config import ENCODER_NAMES, EncoderConfig
from duetwm.errors import ConfigError, DuetError

DEFAULT_SIZES = {"dinov3": 224, "vjepa2": 256, "efficientnet-lite0": 224}
_SPEC = re.compile(r"^(?P<name>[\w.\-]+?)(?:@(?P<size>\d+))?(?:=(?P<path>.+))?$")


@dataclass
class FeatureSource:
    """One column of the analyses.

    Attributes:
        label: name in plots and tables.
        encoder: the frozen encoder producing the features.
        encoder_label: name of the encoder in plots (``NAME@SIZE``, made unique by :func:`unique_encoder_labels`).
        model: a world model (``views``, ``latents``, ``forward_clip``) or ``None`` for an encoder alone.
        checkpoint: where the model came from (for the JSON record).
    """

    label: str
    encoder: FrozenEncoder
    model: object | None = None
    checkpoint: str | None = None
    encoder_label: str = ""

    def __post_init__(self):
        self.encoder_label = self.encoder_label or f"{self.encoder.name}@{self.encoder.image_size}"

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(self.model.views) if self.model is not None else ("side", "wrist")


def parse_encoder_spec(spec: str, batch_size: int = 32) -> EncoderConfig:
    """``NAME[@SIZE][=PATH]`` -> :class:`EncoderConfig`; :class:`ConfigError` naming the spec otherwise."""
    m = _SPEC.match(spec.strip())
    if not m or m["name"] not in ENCODER_NAMES:
        raise ConfigError(f"--encoder {spec!r}: expected NAME[@SIZE][=PATH] with NAME one of {list(ENCODER_NAMES)}")
    size = int(m["size"]) if m["size"] else DEFAULT_SIZES[m["name"]]
    return EncoderConfig(name=m["name"], image_size=size, path=m["path"], batch_size=batch_size)


def encoder_sources(specs: list[str], device: str = "cpu") -> list[FeatureSource]:
    """Build the frozen encoders named by ``specs`` (duplicates by fingerprint are dropped)."""
    out, seen = [], set()
    for spec in specs:
        enc = build_encoder(parse_encoder_spec(spec), device=device)
        if enc.fingerprint() in seen:
            continue
        seen.add(enc.fingerprint())
        out.append(FeatureSource(label=f"{enc.name}@{enc.image_size}", encoder=enc))
    return out


def unique_encoder_labels(encoders: list[FeatureSource], predictors: list[FeatureSource]) -> None:
    """Give encoders of equal ``NAME@SIZE`` but different weights distinct labels, and predictors the label
    of their encoder's entry (matched by fingerprint)."""
    by_fp, used = {}, set()
    for src in encoders:
        fp = src.encoder.fingerprint()
        label = src.encoder_label
        if label in used:
            label = f"{label}-{fp[-6:]}"
        used.add(label)
        src.label = src.encoder_label = by_fp[fp] = label
    for src in predictors:
        src.encoder_label = by_fp.get(src.encoder.fingerprint(), src.encoder_label)


def checkpoint_sources(paths: list[str], device: str = "cpu") -> list[FeatureSource]:
    """Load each run directory / checkpoint with its encoder through ``duetwm.train.checkpoint.load_world_model``."""
    from duetwm.train.checkpoint import load_world_model

    out, labels = [], set()
    for path in paths:
        model, _cfg = load_world_model(path, device=device, with_encoder=True)
        model.eval()
        enc = model.encoder
        if enc is None:
            raise DuetError(f"checkpoint {path}: the loaded world model has no encoder attached")
        p = Path(path)
        label = p.name if p.is_dir() else f"{p.parent.name}/{p.stem}"
        base, k = label, 2
        while label in labels:
            label, k = f"{base}-{k}", k + 1
        labels.add(label)
        out.append(FeatureSource(label=label, encoder=enc, model=model, checkpoint=str(path)))
    return out


class FeatureMemo:
    """Encoded features per (encoder fingerprint, episode, view), so each encoder runs once per frame set."""

    def __init__(self):
        self._store: dict[tuple, torch.Tensor] = {}

    def get(self, encoder: FrozenEncoder, key: tuple, images_fn) -> torch.Tensor:
        k = (encoder.fingerprint(),) + tuple(key)
        if k not in self._store:
            self._store[k] = encoder.encode(images_fn()).cpu()  # [T, P, D]
        return self._store[k]
