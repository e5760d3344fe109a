"""What the analyses compare: frozen encoders on their own, and world models (each with its encoder).

Encoder specs on the command line are ``NAME[@SIZE][=PATH]``: ``dinov3`` (paper checkpoint, 224 px),
``vjepa2@256=/ckpt/vjepa2-vitg``, ``efficientnet-lite0@128``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import torch

from duetwm.encoders import ENCODER_NAMES, EncoderConfig, FrozenEncoder, build_encoder
from duetwm.errors import ConfigError, DuetError

DEFAULT_SIZES = {"dinov3": 224, "vjepa2": 256, "efficientnet-lite0": 224}
_SPEC = re.compile(r"^(?P<name>[\w.\-]+?)(?:@(?P<size>\d+))?(?:=(?P<path>.+))?$")


@dataclass
class FeatureSource:
    """One column of the analyses.

    Attributes:
        label: name in plots and tables.
        encoder: the frozen encoder producing the features.
        model: a world model (``views``, ``latents``, ``forward_clip``) or ``None`` for an encoder alone.
        checkpoint: where the model came from (for the JSON record).
    """

    label: str
    encoder: FrozenEncoder
    model: object | None = None
    checkpoint: str | None = None

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(self.model.views) if self.model is not None else ("side", "wrist")

    @property
    def encoder_label(self) -> str:
        return f"{self.encoder.name}@{self.encoder.image_size}"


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


def model_encoder(model) -> FrozenEncoder | None:
    """The frozen encoder attached to a world model (or to the sub-models of an independent dual view)."""
    enc = getattr(model, "encoder", None)
    if enc is None and hasattr(model, "models"):
        subs = [getattr(m, "encoder", None) for m in dict(model.models).values()]
        enc = next((e for e in subs if e is not None), None)
    return enc


def checkpoint_sources(paths: list[str], device: str = "cpu") -> list[FeatureSource]:
    """Load each run directory / checkpoint with its encoder through ``duetwm.train.load_world_model``."""
    from duetwm.train import load_world_model

    out, labels = [], set()
    for path in paths:
        model, _cfg = load_world_model(path, device=device, with_encoder=True)
        model.eval()
        enc = model_encoder(model)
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


class FeatureCache:
    """Encoded features per (encoder fingerprint, episode, view), so each encoder runs once per frame set."""

    def __init__(self):
        self._store: dict[tuple, torch.Tensor] = {}

    def get(self, encoder: FrozenEncoder, key: tuple, images_fn) -> torch.Tensor:
        k = (encoder.fingerprint(),) + tuple(key)
        if k not in self._store:
            self._store[k] = encoder.encode(images_fn()).cpu()  # [T, P, D]
        return self._store[k]
