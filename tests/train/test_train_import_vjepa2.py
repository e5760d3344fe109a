"""``duet import vjepa2-ac``: a small checkpoint written in the official layout becomes a run directory
that ``load_world_model`` (hence ``duet eval`` / ``duet serve``) plans with."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from duetwm.cli import main
from duetwm.errors import CheckpointError
from duetwm.models.config import ModelConfig
from duetwm.models.predictor import ActionConditionedPredictor
from duetwm.models.vjepa2_ac import import_vjepa2_ac_predictor
from duetwm.plan import mpc
from duetwm.plan.config import PlanConfig
from duetwm.train.checkpoint import load_world_model

ENC_DIM, GRID = 32, (16, 16)  # the tiny encoder below at 256 px: 16 x 16 patches, like ViT-g/16


@pytest.fixture(scope="module")
def tiny_vjepa2_dir(tmp_path_factory):
    from transformers import VJEPA2Config, VJEPA2Model

    torch.manual_seed(0)
    cfg = VJEPA2Config(
        hidden_size=ENC_DIM,
        num_hidden_layers=1,
        num_attention_heads=2,
        mlp_ratio=2.0,
        crop_size=256,
        frames_per_clip=4,
        pred_hidden_size=32,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
    )
    d = tmp_path_factory.mktemp("vjepa2")
    VJEPA2Model(cfg).eval().save_pretrained(d)
    return d


def official_file(path, seed=0, width=64, depth=2):
    """``{"encoder", "predictor"}`` with the official key names and DDP prefixes (random weights)."""
    torch.manual_seed(seed)
    cfg = ModelConfig(variant="single", views=("side",), depth=depth, width=width, heads=1, rope="vjepa2")
    ours = ActionConditionedPredictor(cfg, ENC_DIM, GRID).state_dict()
    back = {
        "patch_embed": "predictor_embed",
        "action_embed": "action_encoder",
        "state_embed": "state_encoder",
        "blocks": "predictor_blocks",
        "norm": "predictor_norm",
        "out": "predictor_proj",
    }
    pred = {}
    for k, v in ours.items():
        head, rest = k.split(".", 1)
        pred[f"module.backbone.{back[head]}.{rest}"] = torch.randn_like(v) * 0.1
    pred["module.backbone.extrinsics_encoder.weight"] = torch.randn(width, 6)
    pred["module.backbone.extrinsics_encoder.bias"] = torch.randn(width)
    enc = {
        "module.backbone.patch_embed.proj.weight": torch.randn(ENC_DIM, 3, 2, 16, 16),
        "module.backbone.norm.weight": torch.ones(ENC_DIM),
    }
    torch.save({"encoder": enc, "predictor": pred, "epoch": 1}, path)
    return pred


def test_import_writes_a_run_that_load_world_model_plans_with(tmp_path, tiny_vjepa2_dir, capsys):
    pred_sd = official_file(tmp_path / "vjepa2-ac-tiny.pt")
    run = tmp_path / "run"
    rc = main(
        [
            "import",
            "vjepa2-ac",
            str(tmp_path / "vjepa2-ac-tiny.pt"),
            "--out",
            str(run),
            "--encoder-path",
            str(tiny_vjepa2_dir),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    model, cfg = load_world_model(run, with_encoder=True)
    assert cfg.model.variant == "single" and cfg.model.views == ("side",) and cfg.model.rope == "vjepa2"
    assert cfg.model.width == 64 and cfg.model.heads == 1 and cfg.model.depth == 2
    assert cfg.model.normalize_predictions and cfg.model.state_encoding == "raw" and cfg.model.action_scale is None
    assert cfg.encoder.name == "vjepa2" and cfg.encoder.image_size == 256 and cfg.data.sources[0].side_camera == "left"
    meta = json.loads(next((run / "checkpoints").iterdir()).joinpath("meta.json").read_text())
    assert meta["source"]["format"] == "vjepa2-ac" and meta["patch_grid"] == [16, 16]

    # the head computes the official forward, layer-normalised (V-JEPA 2-AC's normalize_reps)
    ref = import_vjepa2_ac_predictor(pred_sd, GRID, heads=1)
    g = torch.Generator().manual_seed(1)
    z, a, s = (
        torch.randn(2, 3, 256, ENC_DIM, generator=g),
        torch.randn(2, 3, 7, generator=g),
        torch.randn(2, 3, 7, generator=g),
    )
    with torch.no_grad():
        want = F.layer_norm(ref(z, a, s), (ENC_DIM,))
        got = model.predictors["side"](z, a, s)
    assert (got - want).abs().max() < 1e-5

    # one planning step on camera images, as duet eval / duet serve run it
    rng = np.random.default_rng(0)
    img = lambda: rng.integers(0, 256, (180, 320, 3), dtype=np.uint8)  # noqa: E731
    policy = mpc.PlannerPolicy(model, PlanConfig(samples=8, topk=2, iterations=1), seed=0)
    policy.set_goal({"side": img(), "state": np.zeros(7)})
    actions, info = policy.act({"side": img(), "state": np.zeros(7)})
    assert actions.shape == (1, 7) and np.isfinite(info["cost"])


def test_import_errors_name_the_problem(tmp_path, tiny_vjepa2_dir):
    from duetwm.train.import_vjepa2 import import_vjepa2_ac

    with pytest.raises(CheckpointError, match="no such V-JEPA 2-AC checkpoint"):
        import_vjepa2_ac(tmp_path / "missing.pt", tmp_path / "r")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="'predictor'"):
        import_vjepa2_ac(tmp_path / "other.pt", tmp_path / "r")
    official_file(tmp_path / "ok.pt")
    ck = torch.load(tmp_path / "ok.pt")
    ck["encoder"]["module.backbone.patch_embed.proj.weight"] = torch.zeros(1408, 3, 2, 16, 16)
    torch.save(ck, tmp_path / "wide.pt")
    with pytest.raises(CheckpointError, match="1408 wide"):
        import_vjepa2_ac(tmp_path / "wide.pt", tmp_path / "r", encoder_path=str(tiny_vjepa2_dir))
    import_vjepa2_ac(tmp_path / "ok.pt", tmp_path / "r", encoder_path=str(tiny_vjepa2_dir))
    with pytest.raises(CheckpointError, match="already holds a run"):
        import_vjepa2_ac(tmp_path / "ok.pt", tmp_path / "r", encoder_path=str(tiny_vjepa2_dir))


def test_init_heads_from_the_official_predictor_for_fine_tuning(tmp_path, tiny_data):
    """``train.init_heads_from``: every head of a DUET model starts as the official predictor."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _train_helpers import tiny_config

    from duetwm.models.world_model import build_world_model
    from duetwm.train.import_vjepa2 import init_heads_from_vjepa2_ac
    from duetwm.train.trainer import train

    torch.manual_seed(0)
    # the tiny training config: EfficientNet-Lite0 at 32 px (2 x 2 patches of 112), depth 1, width 16, 2 heads
    src = ModelConfig(variant="single", views=("side",), depth=1, width=16, heads=2, rope="vjepa2")
    back = {
        "patch_embed": "predictor_embed",
        "action_embed": "action_encoder",
        "state_embed": "state_encoder",
        "blocks": "predictor_blocks",
        "norm": "predictor_norm",
        "out": "predictor_proj",
    }
    pred = {
        f"module.{back[k.split('.', 1)[0]]}.{k.split('.', 1)[1]}": torch.randn_like(v) * 0.1
        for k, v in ActionConditionedPredictor(src, 112, (2, 2)).state_dict().items()
    }
    torch.save({"encoder": {}, "predictor": pred}, tmp_path / "ac.pt")

    cfg = tiny_config(tiny_data, init_heads_from=str(tmp_path / "ac.pt"))
    cfg.model.rope = "vjepa2"
    model = build_world_model(cfg.model, 112, (2, 2))
    init_heads_from_vjepa2_ac(model, tmp_path / "ac.pt")
    ref = import_vjepa2_ac_predictor(pred, (2, 2), heads=2, normalize_predictions=True)
    g = torch.Generator().manual_seed(2)
    z, a, s = (
        torch.randn(2, 3, 4, 112, generator=g),
        torch.randn(2, 3, 7, generator=g),
        torch.randn(2, 3, 7, generator=g),
    )
    with torch.no_grad():
        for v in model.views:
            assert (model.predictors[v](z, a, s) - ref(z, a, s)).abs().max() < 1e-6
    summary = train(cfg, tmp_path / "run", max_steps=1, progress=False)  # the trainer takes the setting
    assert summary["steps"] == 1

    cfg.model.rope = "duet"  # heads of our own layout would silently compute something else: refused
    with pytest.raises(CheckpointError, match="init_heads_from.*rope='vjepa2'"):
        init_heads_from_vjepa2_ac(build_world_model(cfg.model, 112, (2, 2)), tmp_path / "ac.pt")
