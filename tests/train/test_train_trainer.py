"""The trainer: exact resume, non-finite handling, logs and summary, loading a run for planning."""

import json
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).parent))
import _train_fakes as F  # noqa: E402

from duetwm.train import load_world_model  # noqa: E402
from duetwm.train.checkpoint import latest_checkpoint, list_checkpoints  # noqa: E402
from duetwm.train.trainer import LossModule, NonFiniteLossError, train  # noqa: E402


def _weights(run):
    return load_file(str(latest_checkpoint(run) / "model.safetensors"))


def test_resume_is_exact(tmp_path, monkeypatch):
    F.install(monkeypatch)
    cfg = F.tiny_config(steps=10)
    full = train(cfg, tmp_path / "full", device="cpu", progress=False)
    half = train(cfg, tmp_path / "split", device="cpu", max_steps=5, progress=False)
    assert half["steps"] == 5 and latest_checkpoint(tmp_path / "split").name == "step_00000005"
    rest = train(cfg, tmp_path / "split", device="cpu", resume=True, progress=False)
    assert rest["start_step"] == 5 and rest["steps"] == 10 and rest["resumed_from"].endswith("step_00000005")
    a, b = _weights(tmp_path / "full"), _weights(tmp_path / "split")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert full["total_flops"] == pytest.approx(rest["total_flops"])  # FLOPs continue across the resume
    # parameters moved (the test would pass trivially if nothing trained)
    torch.manual_seed(cfg.train.seed)
    init = train(cfg, tmp_path / "zero", device="cpu", max_steps=1, progress=False)
    assert init["steps"] == 1 and not torch.equal(_weights(tmp_path / "zero")["predictors.side.out.weight"],
                                                  a["predictors.side.out.weight"])


def test_logs_summary_and_load_for_planning(tmp_path, monkeypatch):
    F.install(monkeypatch)
    cfg = F.tiny_config(steps=6, keep_last=2, ckpt_every=2, log_every=2, val_every=3)
    s = train(cfg, tmp_path, device="cpu", progress=False)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000004", "step_00000006"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 6 and summary["total_flops"] == pytest.approx(6 * summary["flops_per_step"])
    assert summary["model_flops_per_step"] > 0 and summary["encoder_flops_per_step"] > 0
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    train_lines = [x for x in lines if x["kind"] == "train"]
    assert [x["step"] for x in train_lines] == [2, 4, 6]
    for key in ("loss/total", "loss/side/tf", "loss/side/ar", "loss/wrist/tf", "loss/wrist/ar", "lr", "grad_norm",
                "clips_per_s", "flops/step", "flops/total"):
        assert key in train_lines[-1]
    val_lines = [x for x in lines if x["kind"] == "val"]
    assert [x["step"] for x in val_lines] == [3, 6]
    assert {"side/rollout_l1", "wrist/rollout_l1", "side/tf", "loss"} <= set(val_lines[-1])
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())

    model, cfg2 = load_world_model(tmp_path, device="cpu", with_encoder=True)
    assert cfg2.to_dict() == cfg.to_dict() and not model.training
    for k, v in _weights(tmp_path).items():
        assert torch.equal(model.state_dict()[k], v)
    imgs = {v: torch.from_numpy(F.frame("a", 0, v, 32))[None] for v in ("side", "wrist")}
    z0 = model.encode(imgs)  # the encoder travels with the model
    pred = model.rollout(z0, torch.zeros(1, 7), torch.zeros(1, 2, 7))
    assert pred["side"].shape == (1, 2, 4, 112) and torch.isfinite(pred["wrist"]).all()
    bare, _ = load_world_model(latest_checkpoint(tmp_path), with_encoder=False)
    assert bare.encoder is None


def _nan_on(monkeypatch, bad_calls):
    """Make LossModule return NaN on the given (1-based) training forward calls."""
    calls = {"n": 0}
    real = LossModule.forward

    def forward(self, feats, states, actions):
        calls["n"] += 1
        total, terms = real(self, feats, states, actions)
        if calls["n"] in bad_calls:
            total = total * float("nan")
        return total, terms

    monkeypatch.setattr(LossModule, "forward", forward)


def test_nonfinite_steps_are_skipped(tmp_path, monkeypatch):
    F.install(monkeypatch)
    _nan_on(monkeypatch, {3, 4})
    cfg = F.tiny_config(steps=6, max_nonfinite=3, log_every=1, ckpt_every=2)
    s = train(cfg, tmp_path, device="cpu", progress=False)
    assert s["nonfinite_total"] == 2 and s["steps"] == 6
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["kind"] == "nonfinite"] == [3, 4]
    w = _weights(tmp_path)
    assert all(torch.isfinite(t).all() for t in w.values())


def test_too_many_nonfinite_stop_and_keep_last_good(tmp_path, monkeypatch):
    F.install(monkeypatch)
    _nan_on(monkeypatch, set(range(3, 100)))
    cfg = F.tiny_config(steps=10, max_nonfinite=3, ckpt_every=2)
    with pytest.raises(NonFiniteLossError, match=r"3 consecutive non-finite.*step 5.*step_00000004"):
        train(cfg, tmp_path, device="cpu", progress=False)
    # steps 3 and 4 were skipped, so the step-4 checkpoint still holds the step-2 weights: finite and loadable
    assert latest_checkpoint(tmp_path).name == "step_00000004"
    model, _ = load_world_model(tmp_path, with_encoder=False)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    step2 = load_file(str(tmp_path / "checkpoints" / "step_00000002" / "model.safetensors"))
    for k, v in _weights(tmp_path).items():
        assert torch.equal(step2[k], v)
