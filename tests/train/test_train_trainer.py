"""The trainer: exact resume, non-finite handling, logs and summary, loading a run for planning."""

import json

import pytest
import torch
from _train_helpers import tiny_config
from safetensors.torch import load_file

from duetwm.data.clips import ClipDataset
from duetwm.train.checkpoint import latest_checkpoint, list_checkpoints, load_world_model
from duetwm.train.trainer import LossModule, NonFiniteLossError, train


def _weights(path):
    path = latest_checkpoint(path) if (path / "checkpoints").is_dir() else path
    return load_file(str(path / "model.safetensors"))


def test_resume_is_exact(tiny_data, tiny_cache, tmp_path):
    cfg = tiny_config(tiny_data, steps=10)
    full = train(cfg, tmp_path / "full", cache_dir=tiny_cache, device="cpu", progress=False)
    half = train(cfg, tmp_path / "split", cache_dir=tiny_cache, device="cpu", max_steps=5, progress=False)
    assert half["steps"] == 5 and latest_checkpoint(tmp_path / "split").name == "step_00000005"
    rest = train(cfg, tmp_path / "split", cache_dir=tiny_cache, device="cpu", resume=True, progress=False)
    assert rest["start_step"] == 5 and rest["steps"] == 10 and rest["resumed_from"].endswith("step_00000005")
    a, b = _weights(tmp_path / "full"), _weights(tmp_path / "split")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert full["total_flops"] == pytest.approx(rest["total_flops"])  # FLOPs continue across the resume
    assert full["val"]["loss"] == rest["val"]["loss"]
    # training did move the weights between step 5 and step 10
    mid = _weights(tmp_path / "split" / "checkpoints" / "step_00000005")
    assert not torch.equal(mid["predictors.side.out.weight"], a["predictors.side.out.weight"])


def test_logs_summary_and_load_for_planning(tiny_data, tmp_path):
    cfg = tiny_config(tiny_data, steps=6, keep_last=2, ckpt_every=2, log_every=2, val_every=3)
    train(cfg, tmp_path, device="cpu", progress=False)  # encodes on the fly
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000004", "step_00000006"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 6 and summary["total_flops"] == pytest.approx(6 * summary["flops_per_step"])
    assert summary["model_flops_per_step"] > 0 and summary["encoder_flops_per_step"] > 0
    assert summary["train_clips"] == 28 and summary["val_clips"] == 4
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    train_lines = [x for x in lines if x["kind"] == "train"]
    assert [x["step"] for x in train_lines] == [2, 4, 6]
    for key in (
        "loss/total",
        "loss/side/tf",
        "loss/side/ar",
        "loss/wrist/tf",
        "loss/wrist/ar",
        "lr",
        "grad_norm",
        "clips_per_s",
        "flops/step",
        "flops/total",
    ):
        assert key in train_lines[-1]
    val_lines = [x for x in lines if x["kind"] == "val"]
    assert [x["step"] for x in val_lines] == [3, 6]
    assert {"side/rollout_l1", "wrist/rollout_l1", "side/tf", "loss"} <= set(val_lines[-1])
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())

    model, cfg2 = load_world_model(tmp_path, device="cpu", with_encoder=True)
    assert cfg2.to_dict() == cfg.to_dict() and not model.training
    for k, v in _weights(tmp_path).items():
        assert torch.equal(model.state_dict()[k], v)
    clip = ClipDataset.from_config(cfg.data, image_size=32, split="val")[0]
    z0 = model.encode({v: clip[v][:1] for v in ("side", "wrist")})  # the encoder travels with the model
    pred = model.rollout(z0, clip["states"][:1], clip["actions"][None, :2])
    assert pred["side"].shape == (1, 2, 4, 112) and torch.isfinite(pred["wrist"]).all()
    bare, _ = load_world_model(latest_checkpoint(tmp_path), with_encoder=False)
    assert bare.encoder is None


def _nan_on(monkeypatch, bad_calls):
    """Make the training forward return a NaN loss on the given (1-based) calls."""
    calls = {"n": 0}
    real = LossModule.forward

    def forward(self, feats, states, actions):
        calls["n"] += 1
        total, terms = real(self, feats, states, actions)
        if calls["n"] in bad_calls:
            total = total * float("nan")
        return total, terms

    monkeypatch.setattr(LossModule, "forward", forward)


def test_nonfinite_steps_are_skipped(tiny_data, tiny_cache, tmp_path, monkeypatch):
    _nan_on(monkeypatch, {3, 4})
    cfg = tiny_config(tiny_data, steps=6, max_nonfinite=3, log_every=1, ckpt_every=2)
    s = train(cfg, tmp_path, cache_dir=tiny_cache, device="cpu", progress=False)
    assert s["nonfinite_total"] == 2 and s["steps"] == 6
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["kind"] == "nonfinite"] == [3, 4]
    ck = tmp_path / "checkpoints"
    assert all(torch.isfinite(t).all() for t in _weights(tmp_path).values())
    # the skipped steps 3 and 4 left the weights as they were after step 2
    for k, v in _weights(ck / "step_00000002").items():
        assert torch.equal(v, _weights(ck / "step_00000004")[k])
    assert not torch.equal(
        _weights(ck / "step_00000004")["predictors.side.out.weight"],
        _weights(ck / "step_00000006")["predictors.side.out.weight"],
    )


def test_too_many_nonfinite_stop_and_keep_last_good(tiny_data, tiny_cache, tmp_path, monkeypatch):
    _nan_on(monkeypatch, set(range(3, 100)))
    cfg = tiny_config(tiny_data, steps=10, max_nonfinite=3, ckpt_every=2)
    with pytest.raises(NonFiniteLossError, match=r"3 consecutive non-finite.*step 5.*step_00000004"):
        train(cfg, tmp_path, cache_dir=tiny_cache, device="cpu", progress=False)
    assert latest_checkpoint(tmp_path).name == "step_00000004"
    model, _ = load_world_model(tmp_path, with_encoder=False)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def _with_model(cfg, **model):
    from duetwm.config import load_config

    d = cfg.to_dict()
    d["model"].update(model)
    return load_config(d)


def test_independent_variant_trains_like_a_single_view_run(tiny_data, tiny_cache, tmp_path):
    base = tiny_config(tiny_data, steps=3, warmup_steps=1, anneal_steps=1, grad_clip=0.01, val_clips=0)
    indep = train(
        _with_model(base, variant="independent"), tmp_path / "indep", cache_dir=tiny_cache, device="cpu", progress=False
    )
    train(
        _with_model(base, variant="single", views=["side"]),
        tmp_path / "side",
        cache_dir=tiny_cache,
        device="cpu",
        progress=False,
    )
    a, b = _weights(tmp_path / "indep"), _weights(tmp_path / "side")
    side_keys = [k for k in b if k.startswith("predictors.side.")]
    assert side_keys and indep["train"]["grad_norm"] > 0.01  # clipping was active
    for k in side_keys:  # per-view clipping: the side head is unaffected by the wrist head's gradients
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6)


def test_resume_refuses_another_model(tiny_data, tiny_cache, tmp_path):
    from duetwm.errors import CheckpointError

    cfg = tiny_config(tiny_data, steps=4, warmup_steps=1, anneal_steps=1)
    train(cfg, tmp_path, cache_dir=tiny_cache, device="cpu", max_steps=1, progress=False)
    with pytest.raises(CheckpointError, match=r"model config changed: model.width \(checkpoint 16, config 32\)"):
        train(_with_model(cfg, width=32), tmp_path, cache_dir=tiny_cache, device="cpu", resume=True, progress=False)


def test_grad_accum_reaches_the_same_global_batch(tiny_data, tiny_cache, tmp_path):
    """2 micro-batches of 2 clips per step train like 1 batch of 4 (same clips, same update)."""
    base = dict(steps=3, warmup_steps=1, anneal_steps=1, val_clips=0, log_every=3, ckpt_every=3)
    one = train(tiny_config(tiny_data, **base), tmp_path / "one", cache_dir=tiny_cache, device="cpu", progress=False)
    two = train(
        tiny_config(tiny_data, grad_accum=2, **base),
        tmp_path / "two",
        cache_dir=tiny_cache,
        device="cpu",
        progress=False,
    )
    assert one["micro_batch"] == 4 and two["micro_batch"] == 2
    assert two["train"]["loss/total"] == pytest.approx(one["train"]["loss/total"], rel=1e-5)
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)  # summation order (Adam scales tiny grads up)
