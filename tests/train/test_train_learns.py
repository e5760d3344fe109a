"""Training learns: 30 steps of the tiny DUET model bring the held-out loss down clearly."""

import json

from _train_helpers import tiny_config

from duetwm.train.trainer import train


def test_thirty_steps_lower_the_validation_loss_clearly(tiny_data, tiny_cache, tmp_path):
    cfg = tiny_config(tiny_data, steps=30, val_every=5, log_every=5, ckpt_every=100, val_clips=8, anneal_steps=5)
    summary = train(cfg, tmp_path / "run", cache_dir=tiny_cache, device="cpu", progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    val = {r["step"]: r for r in rows if r["kind"] == "val"}
    assert sorted(val) == [5, 10, 15, 20, 25, 30] and summary["val"]["loss"] == val[30]["loss"]
    # measured: 3.09 at step 5 -> 2.21 at step 30 (held-out clips; every view's rollout error falls too)
    assert val[30]["loss"] < 0.85 * val[5]["loss"], {s: r["loss"] for s, r in val.items()}
    for v in ("side", "wrist"):
        assert val[30][f"{v}/rollout_l1"] < 0.9 * val[5][f"{v}/rollout_l1"], v
    train_loss = [r["loss/total"] for r in rows if r["kind"] == "train"]
    assert train_loss[-1] < 0.85 * train_loss[0]
