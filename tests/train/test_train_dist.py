"""DDP on 2 CPU processes (gloo): ranks stay identical and match one process with the same global batch."""

import os
import socket
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as tmp_mp

sys.path.insert(0, str(Path(__file__).parent))
import _train_fakes as F  # noqa: E402

from duetwm.config import load_config  # noqa: E402
from duetwm.train.trainer import train  # noqa: E402

STEPS = 4


def _train_capturing(cfg, out, monkeypatch):
    """Run train() and return the trained model's parameters (rank 1 writes no checkpoint)."""
    import duetwm.models.world_model as wm

    built = []
    real = wm.build_world_model

    def capture(*a, **k):
        built.append(real(*a, **k))
        return built[-1]

    monkeypatch.setattr(wm, "build_world_model", capture)
    summary = train(cfg, out, device="cpu", progress=False)
    return {k: v.detach().clone() for k, v in built[0].state_dict().items()}, summary


def _worker(rank, world, port, out, cfg_dict):
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        F.install(mp)
        params, summary = _train_capturing(load_config(cfg_dict), out, mp)
    torch.save({"params": params, "summary": summary}, Path(out) / f"rank{rank}.pt")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_processes_match_single_process(tmp_path, monkeypatch):
    cfg = F.tiny_config(steps=STEPS, batch_size=4, warmup_steps=1, anneal_steps=1, log_every=2,
                        val_every=STEPS, ckpt_every=STEPS)
    out = tmp_path / "ddp"
    out.mkdir()
    tmp_mp.spawn(_worker, args=(2, _free_port(), str(out), cfg.to_dict()), nprocs=2, join=True)
    r0, r1 = (torch.load(out / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert r0["summary"]["world_size"] == 2 and r0["summary"]["micro_batch"] == 2
    assert r0["summary"]["checkpoint"] is not None and r1["summary"]["checkpoint"] is None  # rank 0 writes
    assert not (out / "checkpoints" / "rank1").exists()
    for k in r0["params"]:
        assert torch.equal(r0["params"][k], r1["params"][k]), k

    F.install(monkeypatch)
    single, s = _train_capturing(cfg, tmp_path / "single", monkeypatch)
    assert s["world_size"] == 1 and s["micro_batch"] == 4
    for k in single:
        torch.testing.assert_close(r0["params"][k], single[k], rtol=1e-4, atol=1e-5)
    # the same losses were logged (every rank's window averaged into rank 0's metrics)
    assert r0["summary"]["train"]["loss/total"] == pytest.approx(s["train"]["loss/total"], rel=1e-4)
    assert r0["summary"]["val"]["loss"] == pytest.approx(s["val"]["loss"], rel=1e-4)
