"""``duet doctor`` on this machine: rendering and EfficientNet ok, DINOv3 found only where it is, CUDA as torch sees it."""

import json
import os
import subprocess
import sys

import pytest
import torch

from duetwm import doctor as D
from duetwm.cli import main

DINOV3 = "facebook/dinov3-vith16plus-pretrain-lvd1689m"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """One real ``duet doctor --json`` in a plain environment: no MUJOCO_GL, no DISPLAY, an empty hub cache."""
    tmp = tmp_path_factory.mktemp("doctor")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    env["HF_HUB_CACHE"] = str(tmp / "hub")
    argv = [sys.executable, "-m", "duetwm.cli", "doctor", "--json", "--out", str(tmp / "not" / "yet")]
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "robosuite WARNING" not in proc.stderr, proc.stderr
    return tmp, json.loads(proc.stdout)  # --json: stdout holds only the object


@pytest.fixture(scope="module")
def tiny_dinov3(tmp_path_factory):
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    d = tmp_path_factory.mktemp("dinov3")
    cfg = DINOv3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2)
    DINOv3ViTModel(cfg).save_pretrained(d)
    return d


def test_doctor_reports_this_machine(report):
    tmp, r = report
    assert r["need"] == [] and r["missing"] == [] and list(r["checks"]) == list(D.ITEMS)
    c = r["checks"]
    assert c["sim"]["ok"] and "MUJOCO_GL=egl rendered a 32x32 frame" in c["sim"]["detail"]
    assert c["efficientnet"]["ok"] and c["python"]["ok"] and c["torch"]["ok"]
    assert not c["dinov3"]["ok"] and DINOV3 in c["dinov3"]["detail"]
    assert "hf auth login" in c["dinov3"]["hint"] and f"hf download {DINOV3}" in c["dinov3"]["hint"]
    assert not c["vjepa2"]["ok"] and "hf download facebook/vjepa2-vitg-fpc64-256" in c["vjepa2"]["hint"]
    assert c["cuda"]["ok"] == torch.cuda.is_available()
    assert c["disk"]["ok"] and c["disk"]["detail"].endswith(f"at {tmp}")  # nearest existing folder of --out
    assert c["openpi-client"]["ok"] and c["vlagents"]["ok"]  # test extras


def test_need_sets_the_exit_code_and_the_table_says_why(report, monkeypatch, capfd):
    checks = {k: D.Check(**v) for k, v in report[1]["checks"].items()}
    monkeypatch.setattr(D, "run_checks", lambda *a, **k: checks)
    assert main(["doctor", "--json", "--need", "sim,dinov3,cuda"]) == 1
    cuda = [] if torch.cuda.is_available() else ["cuda"]
    assert json.loads(capfd.readouterr().out)["missing"] == ["dinov3"] + cuda
    assert main(["doctor", "--need", "sim,efficientnet"]) == 0
    out, err = capfd.readouterr()
    lines = out.splitlines()
    assert lines[0].split() == ["item", "status", "found", "fix"] and len(lines) == 1 + len(D.ITEMS) and not err
    assert main(["doctor", "--need", "dinov3"]) == 1
    out, err = capfd.readouterr()
    assert any(x.startswith("dinov3") and "MISSING (needed)" in x and "hf auth login" in x for x in out.splitlines())
    assert "needed but missing: dinov3" in err
    assert main(["doctor", "--need", "sim,gpu"]) == 2
    assert "unknown item(s) ['gpu']" in capfd.readouterr().err


def test_dinov3_from_a_directory_or_the_hub_cache(tmp_path, tiny_dinov3, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    assert not D._hf_encoder("dinov3", None).ok
    c = D._hf_encoder("dinov3", str(tiny_dinov3))
    assert c.ok and "hidden size 32" in c.detail
    # the layout the hub client writes: models--ORG--NAME/{refs/main, snapshots/REV/...}
    repo = tmp_path / "hub" / ("models--" + DINOV3.replace("/", "--"))
    snap = repo / "snapshots" / "0123abc"
    snap.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0123abc")
    for f in tiny_dinov3.iterdir():
        (snap / f.name).write_bytes(f.read_bytes())
    c = D._hf_encoder("dinov3", None)
    assert c.ok and c.detail.startswith(f"{DINOV3} in the Hugging Face cache")
    wrong = D._hf_encoder("vjepa2", str(tiny_dinov3))  # a DINOv3 directory is no V-JEPA 2
    assert not wrong.ok and "needs a 'vjepa2' checkpoint" in wrong.detail
    (snap / "model.safetensors").unlink()
    c = D._hf_encoder("dinov3", None)
    assert not c.ok and "no *.safetensors" in c.detail


def test_disk_is_short_below_the_threshold(tmp_path):
    assert not D._disk(str(tmp_path), 1e9).ok and D._disk(str(tmp_path), 0).ok


def test_busy_cores_sees_a_process_that_spins_on_our_cores():
    core = min(os.sched_getaffinity(0))
    spin = subprocess.Popen(
        [sys.executable, "-c", f"import os; os.sched_setaffinity(0, {{{core}}})\nwhile True: pass"],
    )
    try:
        import time

        time.sleep(0.5)  # the child has started and pinned itself
        assert D.busy_cores(0.5) >= 0.7
    finally:
        spin.kill()
        spin.wait()


def test_a_cpu_job_is_warned_only_when_other_processes_keep_its_cores_busy(monkeypatch, capsys):
    monkeypatch.setattr(D, "busy_cores", lambda sample_s=0.5: 1.3)
    D.warn_if_cores_busy("duet train", torch.device("cpu"))
    err = capsys.readouterr().err
    assert err.startswith("duet train: warning: other processes keep 1.3 of the") and "taskset" in err
    D.warn_if_cores_busy("duet train", torch.device("cuda", 0))  # a GPU job does not spin on these cores
    monkeypatch.setattr(D, "busy_cores", lambda sample_s=0.5: 0.2)
    D.warn_if_cores_busy("duet train", "cpu")
    monkeypatch.setattr(D, "busy_cores", lambda sample_s=0.5: None)  # no /proc/stat: nothing to say
    D.warn_if_cores_busy("duet train", "cpu")
    assert capsys.readouterr().err == ""
