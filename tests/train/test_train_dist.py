"""DDP on 2 CPU processes (gloo): ranks stay identical and match one process with the same global batch.

The workers run the real entry point (``python -m duetwm.train`` = ``duetwm.train.__main__.main``) with
the environment ``torchrun`` sets (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT).
"""

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as tmp_mp
from _train_helpers import tiny_config

STEPS = 4


def _run_capturing(argv, monkeypatch):
    """Run the training entry point and return the parameters of the model it trained."""
    import duetwm.models.world_model as wm
    from duetwm.train.__main__ import main

    built = []
    real = wm.build_world_model

    def capture(*a, **k):
        built.append(real(*a, **k))
        return built[-1]

    monkeypatch.setattr(wm, "build_world_model", capture)
    assert main(argv) == 0
    return {k: v.detach().clone() for k, v in built[0].state_dict().items()}


def _worker(rank, world, port, argv, out):
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        params = _run_capturing(argv, mp)
    torch.save(params, Path(out) / f"rank{rank}.pt")


def _encode_worker(rank, world, port, argv):
    os.environ.update(
        RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port)
    )
    torch.set_num_threads(1)
    from duetwm.train.__main__ import main

    assert main(argv) == 0


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_processes_match_single_process(tiny_data, tiny_cache, tmp_path, monkeypatch):
    import json

    cfg = tiny_config(
        tiny_data,
        steps=STEPS,
        batch_size=4,
        warmup_steps=1,
        anneal_steps=1,
        log_every=2,
        val_every=STEPS,
        ckpt_every=STEPS,
    )
    (tmp_path / "cfg.yaml").write_text(cfg.to_yaml())
    common = ["--config", str(tmp_path / "cfg.yaml"), "--cache", str(tiny_cache), "--device", "cpu", "--no-progress"]
    ddp_out = tmp_path / "ddp"
    ddp_out.mkdir()
    tmp_mp.spawn(_worker, args=(2, _free_port(), common + ["--out", str(ddp_out)], str(ddp_out)), nprocs=2, join=True)
    r0, r1 = (torch.load(ddp_out / f"rank{r}.pt") for r in (0, 1))
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k
    ddp = json.loads((ddp_out / "summary.json").read_text())
    assert ddp["world_size"] == 2 and ddp["micro_batch"] == 2 and ddp["steps"] == STEPS

    single_out = tmp_path / "single"
    single = _run_capturing(common + ["--out", str(single_out)], monkeypatch)
    one = json.loads((single_out / "summary.json").read_text())
    assert one["world_size"] == 1 and one["micro_batch"] == 4
    for k in single:
        torch.testing.assert_close(r0[k], single[k], rtol=1e-4, atol=1e-5)
    assert ddp["train"]["loss/total"] == pytest.approx(one["train"]["loss/total"], rel=1e-4)
    assert ddp["val"]["loss"] == pytest.approx(one["val"]["loss"], rel=1e-4)
    # only rank 0 wrote: one metrics file, checkpoints of the rank-0 model
    ck = torch.load(ddp_out / "rank0.pt")
    from safetensors.torch import load_file

    saved = load_file(str(ddp_out / "checkpoints" / f"step_{STEPS:08d}" / "model.safetensors"))
    for k in saved:
        assert torch.equal(saved[k], ck[k])


@pytest.mark.slow
def test_encode_shards_over_two_processes(tiny_data, tiny_cache, tmp_path):
    from duetwm.train.cache import FeatureCache

    cfg = tiny_config(tiny_data, cache_dtype="float32")
    (tmp_path / "cfg.yaml").write_text(cfg.to_yaml())
    out = tmp_path / "cache"
    argv = ["encode", "--config", str(tmp_path / "cfg.yaml"), "--out", str(out), "--device", "cpu", "--no-progress"]
    tmp_mp.spawn(_encode_worker, args=(2, _free_port(), argv), nprocs=2, join=True)
    two, one = FeatureCache(out), FeatureCache(tiny_cache)
    assert two.manifest["num_shards"] == one.manifest["num_shards"] == 4 and two.manifest["complete"]
    from safetensors import safe_open

    from duetwm.train.cache import shard_path

    writers = [safe_open(str(shard_path(out, i)), "pt").metadata()["rank"] for i in range(4)]
    assert writers == ["0", "1", "0", "1"]  # rank r encoded shards r, r + 2
    for e in two.episode_ids.tolist():
        rows = list(range(0, 20, 2))
        for v in ("side", "wrist"):
            torch.testing.assert_close(two.features(e, rows)[v], one.features(e, rows)[v], rtol=1e-4, atol=1e-4)
