"""Checkpoints: atomic writes (a crash mid-save keeps the previous one), keep-last-k."""

import pytest
import torch

from duetwm.config import load_config
from duetwm.errors import CheckpointError
from duetwm.models.world_model import build_world_model
from duetwm.train import checkpoint as ckpt_mod
from duetwm.train.checkpoint import (
    latest_checkpoint,
    list_checkpoints,
    load_world_model,
    read_checkpoint,
    save_checkpoint,
    trainable_state_dict,
)

CFG = {
    "model": {
        "variant": "duet",
        "depth": 1,
        "width": 16,
        "heads": 2,
        "xattn_depth": 1,
        "xattn_heads": 2,
        "max_frames": 8,
    }
}


def _model(seed):
    torch.manual_seed(seed)
    cfg = load_config(CFG)
    return build_world_model(cfg.model, enc_dim=8, patch_grid=(2, 2)), cfg


def _save(run, step, model, cfg, keep_last=3):
    return save_checkpoint(
        run,
        step,
        model_state=trainable_state_dict(model),
        state={"step": step},
        config_yaml=cfg.to_yaml(),
        meta={"enc_dim": 8, "patch_grid": [2, 2], "encoder_fingerprint": "x"},
        keep_last=keep_last,
    )


def test_crash_during_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    m1, cfg = _model(0)
    first = _save(tmp_path, 5, m1, cfg)
    m2, _ = _model(1)

    def crash(obj, path):  # the weights are already written when the state save dies
        path.write_bytes(b"partial")
        raise OSError("killed")

    monkeypatch.setattr(ckpt_mod, "_torch_save", crash)
    with pytest.raises(OSError, match="killed"):
        _save(tmp_path, 10, m2, cfg)
    assert list_checkpoints(tmp_path) == [first]
    assert latest_checkpoint(tmp_path) == first
    ck = read_checkpoint(tmp_path)  # the run directory resolves to the intact step-5 checkpoint
    assert ck["meta"]["step"] == 5
    for k, v in trainable_state_dict(m1).items():
        assert torch.equal(ck["model"][k], v)
    monkeypatch.undo()
    second = _save(tmp_path, 10, m2, cfg)  # a later save cleans up the half-written directory
    assert latest_checkpoint(tmp_path) == second
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "checkpoints").iterdir())


def test_keep_last_and_resave(tmp_path):
    m, cfg = _model(0)
    for step in (1, 2, 3, 4):
        _save(tmp_path, step, m, cfg, keep_last=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000003", "step_00000004"]
    _save(tmp_path, 4, m, cfg, keep_last=2)  # same step again (e.g. after a resume) replaces it
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000003", "step_00000004"]


def test_corrupt_weights_are_reported(tmp_path):
    m, cfg = _model(0)
    path = _save(tmp_path, 1, m, cfg)
    (path / "model.safetensors").write_bytes(b"\x00" * 10)
    with pytest.raises(CheckpointError, match="model.safetensors"):
        read_checkpoint(path)
    path = _save(tmp_path, 2, m, cfg)
    (path / "meta.json").write_text('{"step": 2}')  # a hand-edited or foreign meta.json: no raw KeyError
    with pytest.raises(CheckpointError, match="meta.json must be an object with keys"):
        load_world_model(path, with_encoder=False)
    (tmp_path / "empty_run").mkdir()
    with pytest.raises(CheckpointError, match="no complete checkpoint"):
        read_checkpoint(tmp_path / "empty_run")
    with pytest.raises(CheckpointError, match="no such run directory"):
        read_checkpoint(tmp_path / "missing")
