"""Preemption: SIGUSR1 / SIGTERM finish the step, checkpoint it, exit "requeue me"; resume is bit-exact."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _train_helpers import tiny_config
from safetensors.torch import load_file

from duetwm.errors import REQUEUE_EXIT_CODE
from duetwm.train import trainer
from duetwm.train.checkpoint import latest_checkpoint, list_checkpoints
from duetwm.train.trainer import train, truncate_metrics

REPO = Path(__file__).resolve().parents[2]


def _weights(run):
    return load_file(str(latest_checkpoint(run) / "model.safetensors"))


def _train_steps(lines):
    return [json.loads(x)["step"] for x in lines if json.loads(x)["kind"] == "train"]


def _assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("sig", [signal.SIGUSR1, signal.SIGTERM])
def test_signal_mid_step_checkpoints_that_step_and_resume_is_exact(tiny_data, tiny_cache, tmp_path, monkeypatch, sig):
    cfg = tiny_config(tiny_data, steps=10, ckpt_every=100, log_every=1, val_every=100)  # no periodic checkpoint
    train(cfg, tmp_path / "full", cache_dir=tiny_cache, device="cpu", progress=False)

    backward, calls = trainer._backward, []

    def signalled_backward(*args, **kwargs):  # the signal arrives in the middle of step 4's backward pass
        calls.append(1)
        out = backward(*args, **kwargs)
        if len(calls) == 4:
            os.kill(os.getpid(), sig)
        return out

    monkeypatch.setattr(trainer, "_backward", signalled_backward)
    cut = train(cfg, tmp_path / "split", cache_dir=tiny_cache, device="cpu", progress=False)
    assert cut["preempted"] == sig.name and cut["steps"] == 4
    assert [c.name for c in list_checkpoints(tmp_path / "split")] == ["step_00000004"]
    assert signal.getsignal(sig) is not None and signal.getsignal(sig) != signal.SIG_IGN  # handlers restored
    monkeypatch.setattr(trainer, "_backward", backward)
    rest = train(cfg, tmp_path / "split", cache_dir=tiny_cache, device="cpu", resume=True, progress=False)
    assert rest["start_step"] == 4 and rest["steps"] == 10 and rest["preempted"] is None
    _assert_same_weights(_weights(tmp_path / "full"), _weights(tmp_path / "split"))
    steps = [json.loads(x)["step"] for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    full = [json.loads(x)["step"] for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert steps == full  # one curve, no repeated steps


def test_resume_truncates_metrics_to_the_checkpoint(tiny_data, tiny_cache, tmp_path):
    """A run killed after its last checkpoint logged steps 6-7; the resumed run logs them again once."""
    cfg = tiny_config(tiny_data, steps=8, ckpt_every=5, log_every=1, val_every=100)
    train(cfg, tmp_path / "run", cache_dir=tiny_cache, device="cpu", max_steps=7, progress=False)
    metrics = tmp_path / "run" / "metrics.jsonl"
    for c in list_checkpoints(tmp_path / "run")[1:]:  # as if killed before the step-7 checkpoint
        shutil.rmtree(c)
    with open(metrics, "a") as f:
        f.write('{"kind": "train", "st')  # torn last line
    assert _train_steps(metrics.read_text().splitlines()[:-1]) == [1, 2, 3, 4, 5, 6, 7]
    train(cfg, tmp_path / "run", cache_dir=tiny_cache, device="cpu", resume=True, progress=False)
    assert _train_steps(metrics.read_text().splitlines()) == [1, 2, 3, 4, 5, 6, 7, 8]
    truncate_metrics(metrics, 3)
    assert _train_steps(metrics.read_text().splitlines()) == [1, 2, 3]
    assert truncate_metrics(tmp_path / "none.jsonl", 3) == 0


@pytest.mark.slow
def test_sigusr1_to_a_running_duet_train_exits_requeue_and_resumes_bit_exact(tiny_data, tiny_cache, tmp_path):
    """The real command: `duet train` gets SIGUSR1 while training, writes the step's checkpoint, exits 75;
    `duet train --resume` finishes; the weights equal an uninterrupted run's."""
    cfg = tiny_config(tiny_data, steps=40, ckpt_every=1000, log_every=1, val_every=1000)
    config = tmp_path / "tiny.yaml"
    config.write_text(cfg.to_yaml())
    run = tmp_path / "split"
    cmd = [sys.executable, "-m", "duetwm.cli", "train", "--config", str(config), "--cache", str(tiny_cache)]
    cmd += ["--out", str(run), "--device", "cpu", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        metrics, deadline = run / "metrics.jsonl", time.time() + 300
        while not (metrics.is_file() and len(metrics.read_text().splitlines()) >= 5):
            assert proc.poll() is None and time.time() < deadline, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGUSR1)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == REQUEUE_EXIT_CODE, err
    cut = int(latest_checkpoint(run).name.split("_")[1])
    assert 5 <= cut < 40 and "SIGUSR1" in err and "requeue" in err
    resumed = subprocess.run(cmd + ["--resume"], env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    train(cfg, tmp_path / "full", cache_dir=tiny_cache, device="cpu", progress=False)
    _assert_same_weights(_weights(tmp_path / "full"), _weights(run))
    assert _train_steps((run / "metrics.jsonl").read_text().splitlines()) == list(range(1, 41))


def test_a_second_training_into_a_run_directory_in_use_fails_and_writes_nothing(tiny_data, tiny_cache, tmp_path):
    """Two trainings of one run directory would interleave checkpoints and logs: the second one fails at
    once, naming the directory, and the first one's files are untouched."""
    from duetwm.core import exclusive_dir
    from duetwm.errors import DuetError

    cfg = tiny_config(tiny_data, steps=5, ckpt_every=100, log_every=1, val_every=100)
    with exclusive_dir(tmp_path / "run", "a test"):
        with pytest.raises(DuetError, match=r"run is in use by another process \(pid \d+\)"):
            train(cfg, tmp_path / "run", cache_dir=tiny_cache, device="cpu", progress=False)
        assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [".lock"]
    train(cfg, tmp_path / "run", cache_dir=tiny_cache, device="cpu", progress=False)  # free again
    assert (tmp_path / "run" / "summary.json").is_file()
