"""``train.wandb``: the same scalars as TensorBoard go to a real Weights & Biases run in offline mode (no
network), the run resumes with the run directory, and a missing ``wandb`` package is a clear error."""

import json
import sys
from dataclasses import replace

import pytest
from _train_helpers import tiny_config

from duetwm.config import load_config
from duetwm.errors import ConfigError, MissingExtra
from duetwm.train.config import WandbConfig
from duetwm.train.trainer import train

wandb = pytest.importorskip("wandb")  # installed with the test extras (vlagents depends on it)


def _cfg(tiny_data, **wb):
    cfg = tiny_config(tiny_data, steps=4, warmup_steps=1, anneal_steps=1, log_every=2, val_every=4, ckpt_every=2)
    return replace(cfg, train=replace(cfg.train, wandb=WandbConfig(project="duet-test", mode="offline", **wb)))


@pytest.mark.slow
def test_offline_wandb_gets_the_tensorboard_scalars_and_resumes(tiny_data, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "run"
    cfg = _cfg(tiny_data)
    train(cfg, run, max_steps=2, device="cpu", progress=False)
    train(cfg, run, resume=True, device="cpu", progress=False)
    runs = sorted((run / "wandb").glob("offline-run-*"))
    run_id = (run / "wandb_id.txt").read_text().strip()
    assert len(runs) == 2 and all(p.name.endswith(run_id) for p in runs)  # one W&B run id, continued on resume
    logged = {}  # step -> W&B history row, over both sessions
    for r in runs:
        for row in _history(r / f"run-{run_id}.wandb"):
            logged.setdefault(row["_step"], {}).update(row)
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {m["step"] for m in metrics} == set(logged) == {2, 4}
    for m in metrics:  # every TensorBoard / metrics.jsonl scalar, at its step
        for k, v in m.items():
            if k not in ("kind", "step"):
                assert logged[m["step"]][f"{m['kind']}/{k}"] == pytest.approx(v), (m["kind"], k)


def _history(path):
    """History rows of a W&B run file: LevelDB-log records (32 KiB blocks, 7-byte record headers) after W&B's
    7-byte file header, each a ``wandb_internal_pb2.Record``."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, block, buf, rows = 7, 32768, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # block trailer: padding
            pos += block - pos % block
            continue
        length, kind = int.from_bytes(data[pos + 4 : pos + 6], "little"), data[pos + 6]
        buf += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # FULL or LAST
            rec = wandb_internal_pb2.Record()
            rec.ParseFromString(buf)
            buf = b""
            if rec.WhichOneof("record_type") == "history":
                rows.append({(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in rec.history.item})
    return rows


def test_missing_wandb_is_a_clear_error(tiny_data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)
    with pytest.raises(MissingExtra, match=r"train.wandb .*needs the \[wandb\] extra"):
        train(_cfg(tiny_data), tmp_path / "run", device="cpu", progress=False)


def test_wandb_config_is_validated_by_the_loader(tiny_data):
    d = tiny_config(tiny_data).to_dict()
    d["train"]["wandb"] = {"project": "p", "mode": "sometimes"}
    with pytest.raises(ConfigError, match="train.wandb.mode"):
        load_config(d)
    d["train"]["wandb"] = {"project": "p", "colour": "red"}
    with pytest.raises(ConfigError, match="train.wandb.colour"):
        load_config(d)
