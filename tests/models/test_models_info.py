"""`duet info` on the presets (meta device, no weights) and config errors that name the field."""

import json

import pytest

from duetwm import cli
from duetwm.config import CONFIG_DIR, load_config
from duetwm.errors import ConfigError
from duetwm.models.config import ModelConfig
from duetwm.models.world_model import build_world_model

HEAD_PARAMS_DINO = 24 * 12_596_224 + (1280 * 1024 + 1024) + 2 * (7 * 1024 + 1024) + 2 * 1024 + (1024 * 1280 + 1280)


def info_json(capsys, config):
    assert cli.main(["info", "--config", config, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_paper_duet_dino_reports_300m_per_head_and_198_tokens(capsys):
    info = info_json(capsys, "paper-duet-dino")
    assert HEAD_PARAMS_DINO == 304_951_552
    assert info["params"]["predictor/side"] == HEAD_PARAMS_DINO
    assert info["params"]["predictor/wrist"] == HEAD_PARAMS_DINO
    assert info["params"]["encoder"] == 840_592_640
    assert info["tokens_per_frame"] == 198
    assert info["params"]["xattn/side"] == info["params"]["xattn/wrist"] > 0
    assert info["trainable_params"] == sum(v for k, v in info["params"].items() if k != "encoder")
    assert info["frozen_params"] == info["params"]["encoder"]
    # facts: about 0.6 GFLOP per token forward, 198 tokens -> about 120 GFLOP per step (+ cross-view blocks)
    assert 110e9 < info["flops_per_step"]["side"] < 160e9


def test_paper_vjepa_and_single_view_presets(capsys):
    info = info_json(capsys, "paper-duet-vjepa")
    assert info["tokens_per_frame"] == 258 and info["params"]["encoder"] == 1_012_173_952
    assert 300e6 < info["params"]["predictor/side"] < 310e6
    single = info_json(capsys, "paper-single-wrist-dino")
    assert set(single["params"]) == {"encoder", "predictor/wrist"}
    assert single["params"]["predictor/wrist"] == HEAD_PARAMS_DINO
    assert single["flops_per_step"]["wrist"] < info_json(capsys, "paper-duet-dino")["flops_per_step"]["wrist"]


def test_info_table_for_cpu_preset(capsys):
    assert cli.main(["info", "--config", "cpu-duet"]) == 0
    out = capsys.readouterr().out
    assert "tokens per frame: 66" in out and "xattn/wrist" in out and "predictor/side" in out


def test_every_preset_loads_and_builds_on_meta():
    import torch

    from duetwm.encoders.build import describe_encoder

    presets = sorted(CONFIG_DIR.glob("*.yaml"))
    names = {p.stem for p in presets}
    for want in (
        "paper-duet-dino",
        "paper-duet-vjepa",
        "paper-single-side-dino",
        "paper-single-wrist-dino",
        "paper-single-side-vjepa",
        "paper-single-wrist-vjepa",
        "paper-independent-dino",
        "paper-independent-vjepa",
        "paper-duet-dino-noxattn",
        "cpu-duet",
        "cpu-single-wrist",
        "cpu-single-side",
        "cpu-noxattn",
    ):
        assert want in names
    for p in presets:
        cfg = load_config(p)
        assert cfg.name == p.stem
        if p.stem.startswith("cpu-"):
            continue  # cpu encoder described in test_info_table_for_cpu_preset
        enc = describe_encoder(cfg.encoder)
        with torch.device("meta"):
            build_world_model(cfg.model, enc["dim"], tuple(enc["patch_grid"]))


@pytest.mark.parametrize(
    "model,field",
    [
        ({"variant": "bad"}, "model.variant"),
        ({"variant": "single", "views": ["side", "wrist"]}, "model.views"),
        ({"variant": "duet", "views": ["wrist"]}, "model.views"),
        ({"views": ["side", "top"]}, "model.views"),
        ({"width": 100, "heads": 16}, "model.width"),
        ({"width": 64, "heads": 16}, "model.heads"),
        ({"variant": "duet", "xattn_depth": 0}, "model.xattn_depth"),
        ({"depth": 0}, "model.depth"),
        ({"wdith": 64}, "model.wdith"),
    ],
)
def test_config_errors_name_the_field(model, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config({"model": model})


def test_cross_view_heads_must_divide_encoder_width():
    with pytest.raises(ConfigError, match=r"model\.xattn_heads"):
        build_world_model(ModelConfig(depth=1, width=24, heads=2, xattn_heads=5), 112, (8, 8))


def test_info_bad_config_exits_with_code_2(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  width: 100\n")
    assert cli.main(["info", "--config", str(bad)]) == 2
    assert "model.width" in capsys.readouterr().err
