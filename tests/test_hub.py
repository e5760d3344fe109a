"""World models on the Hugging Face Hub, offline: ``duet push --out`` writes the repo folder, laid out here as
a hub snapshot in a test-written cache (``HF_HUB_OFFLINE=1``, set in conftest), and loaded back by repo id."""

import json

import pytest
import torch
import yaml

import duetwm
from duetwm.cli import main
from duetwm.data.testing import write_hub_snapshot
from duetwm.errors import CheckpointError, ConfigError

REPO = "someone/duet-tiny"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A real (random-initialised) DUET run: EfficientNet-Lite0 at 64 px, one checkpoint, a summary."""
    from duetwm.config import load_config
    from duetwm.encoders.build import build_encoder
    from duetwm.models.world_model import build_world_model
    from duetwm.train.checkpoint import save_checkpoint, trainable_state_dict

    cfg = load_config(
        {
            "name": "tiny-hub",
            "encoder": {"name": "efficientnet-lite0", "image_size": 64},
            "model": {"variant": "duet", "depth": 1, "width": 32, "heads": 2, "xattn_depth": 1, "xattn_heads": 4},
            "data": {"sources": [{"format": "lerobot", "root": "data/sim"}]},
            "plan": {"samples": 8, "topk": 2, "iterations": 1, "horizon": 1, "chunk_size": 8},
        }
    )
    enc = build_encoder(cfg.encoder)
    torch.manual_seed(0)
    model = build_world_model(cfg.model, enc_dim=enc.dim, patch_grid=enc.patch_grid)
    meta = {"encoder_fingerprint": enc.fingerprint(), "enc_dim": enc.dim, "patch_grid": list(enc.patch_grid)}
    d = tmp_path_factory.mktemp("hub") / "run"
    save_checkpoint(d, 7, model_state=trainable_state_dict(model), state={}, config_yaml=cfg.to_yaml(), meta=meta)
    (d / "summary.json").write_text(json.dumps({"steps": 7, "val": {"loss": 0.25}, "train": {}}))
    return d


@pytest.mark.slow
def test_push_folder_loads_back_by_repo_id_and_revision_offline(run, tmp_path, capsys, monkeypatch):
    # real `duet eval` metrics for the model card: one reach run of 3 steps
    res = tmp_path / "eval"
    argv = ["eval", "--checkpoint", str(run), "--suite", "reach", "--tasks", "reach_apple", "--runs", "1"]
    assert main([*argv, "--max-steps", "3", "--out", str(res), "--json"]) == 0
    sr = json.loads((res / "results.json").read_text())["entries"]["tiny-hub"]["overall"]["sr"]
    folder = tmp_path / "push"
    assert main(["push", str(run), "--repo", REPO, "--out", str(folder), "--eval", str(res)]) == 0
    assert sorted(p.name for p in folder.iterdir()) == [
        "README.md",
        "config.yaml",
        "duetwm.json",
        "meta.json",
        "model.safetensors",
    ]
    card = (folder / "README.md").read_text()
    assert "@misc{nilavadi2025duetdino" in card and "DUET-DINO" in card
    assert f"duet eval --checkpoint {REPO}" in card and f'duetwm.load_world_model("{REPO}")' in card
    assert "`lerobot` dataset `data/sim`" in card and f"| 1 | {sr:.1f}% [" in card
    info = json.loads((folder / "duetwm.json").read_text())
    assert info["encoder"]["name"] == "efficientnet-lite0" and info["eval"][0]["runs"] == 1
    assert yaml.safe_load((folder / "config.yaml").read_text())["name"] == "tiny-hub"

    cache = tmp_path / "hf-cache"
    write_hub_snapshot(cache, REPO, folder, revisions=("main", "v1"))
    model, cfg = duetwm.load_world_model(REPO, cache_dir=cache)
    ref, _ = duetwm.load_world_model(run)
    assert cfg.name == "tiny-hub" and not model.training
    for k, v in ref.state_dict().items():
        assert torch.equal(v, model.state_dict()[k]), k
    assert duetwm.load_world_model(REPO, revision="v1", cache_dir=cache, with_encoder=False)[1].name == "tiny-hub"
    with pytest.raises(CheckpointError, match="not in the Hugging Face cache"):
        duetwm.load_world_model(REPO, revision="v2", cache_dir=cache)
    with pytest.raises(CheckpointError, match="not in the Hugging Face cache"):
        duetwm.load_world_model("someone/other", cache_dir=cache)
    with pytest.raises(ConfigError, match="a local run has no revisions"):
        duetwm.load_world_model(run, revision="v1")

    # the commands take the repo id as --checkpoint (the default cache: HF_HUB_CACHE)
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))
    capsys.readouterr()
    assert main([*argv[:2], f"{REPO}@v1", *argv[3:], "--max-steps", "3", "--out", str(tmp_path / "e2"), "--json"]) == 0
    assert json.loads((tmp_path / "e2" / "results.json").read_text())["entries"]["tiny-hub"]["overall"]["runs"] == 1


def test_push_argument_errors(run, tmp_path, capsys):
    assert main(["push", str(run), "--repo", "not a repo", "--out", str(tmp_path / "x")]) == 2
    assert "expected a hub repo id USER/REPO" in capsys.readouterr().err
    (tmp_path / "res").mkdir()
    (tmp_path / "res" / "results.json").write_text(json.dumps({"entries": {"other": {}}, "tasks": []}))
    argv = ["push", str(run), "--repo", REPO, "--out", str(tmp_path / "x"), "--eval", str(tmp_path / "res")]
    assert main(argv) == 2
    assert "no entry 'tiny-hub'" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_a_card_without_eval_says_so(run, tmp_path):
    from duetwm.hub import export_run

    card = (export_run(run, tmp_path / "f", REPO) / "README.md").read_text()
    assert "No `duet eval` results were pushed" in card and "trained for 7 steps" in card
    assert "final validation loss 0.2500" in card
