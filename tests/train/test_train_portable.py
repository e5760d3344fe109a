"""Portable checkpoints: a run trained in bf16 (as ``auto`` does on CUDA) loads and plans in fp32 on a CPU."""

import json

import numpy as np
import torch
from _train_helpers import tiny_config

import duetwm.encoders.base as encoder_base
from duetwm.encoders.build import build_encoder
from duetwm.plan import mpc
from duetwm.plan.config import PlanConfig
from duetwm.train.checkpoint import load_world_model
from duetwm.train.trainer import train


def test_train_bf16_then_evaluate_fp32_on_cpu(tiny_data, tmp_path, monkeypatch):
    cfg = tiny_config(tiny_data, steps=6, amp="bf16", val_every=3, ckpt_every=3)  # bf16 autocast on the CPU
    assert cfg.encoder.dtype == "auto"
    real = encoder_base.resolve_dtype
    monkeypatch.setattr(encoder_base, "resolve_dtype", lambda d, dev: torch.bfloat16 if d == "auto" else real(d, dev))
    bf16_encoder = build_encoder(cfg.encoder)
    assert bf16_encoder.dtype == torch.bfloat16
    summary = train(cfg, tmp_path / "run", max_steps=3, progress=False)
    assert summary["steps"] == 3 and summary["nonfinite_total"] == 0
    assert np.isfinite(summary["train"]["loss/total"]) and np.isfinite(summary["val"]["loss"])
    monkeypatch.setattr(encoder_base, "resolve_dtype", real)  # back on a CPU: auto is fp32

    model, cfg2 = load_world_model(tmp_path / "run", device="cpu", with_encoder=True)
    assert model.encoder.dtype == torch.float32 and next(model.parameters()).dtype == torch.float32
    assert model.encoder.fingerprint() == bf16_encoder.fingerprint()  # weights + preprocessing, not dtype
    rng = np.random.default_rng(0)
    obs = lambda: {v: rng.integers(0, 256, (32, 48, 3), dtype=np.uint8) for v in ("side", "wrist")} | {
        "state": np.zeros(7)
    }  # noqa: E731
    policy = mpc.PlannerPolicy(model, PlanConfig(samples=8, topk=2, iterations=1), seed=0)
    policy.set_goal(obs())
    actions, info = policy.act(obs())
    assert actions.shape == (1, 7) and np.isfinite(info["cost"])


def test_fingerprints_written_before_the_change_still_match():
    import hashlib

    cfg = tiny_config("unused").encoder
    enc = build_encoder(cfg)
    old_key = {
        "name": enc.name,
        "weights": enc._weights_identity(),
        "image_size": enc.image_size,
        "layer": enc._layer_identity(),
        "dtype": "bfloat16",
    }  # the earlier form hashed the dtype
    old = (
        f"{enc.name}-{enc.image_size}px-"
        + hashlib.sha256(json.dumps(old_key, sort_keys=True).encode()).hexdigest()[:16]
    )
    assert old != enc.fingerprint() and enc.fingerprint_matches(old)
    assert not enc.fingerprint_matches(old.replace(old[-4:], "0000" if old[-4:] != "0000" else "1111"))
