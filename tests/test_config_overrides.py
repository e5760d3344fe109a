"""``--set KEY.PATH=VALUE``: typed overrides through the strict config loader, on every command that loads a
config (train and encode end to end in tests/train/test_train_cli.py)."""

import pytest

from duetwm.cli import build_parser
from duetwm.config import load_config, parse_overrides
from duetwm.errors import ConfigError


def test_values_are_typed_yaml_and_keys_nest():
    over = parse_overrides(
        [
            "train.steps=500",
            "train.lr=3e-4",
            "train.weight_decay=.5",
            "name=my run",
            "encoder.path=null",
            "data.sources=[{format: lerobot, root: /d}]",
            "plan.warm_start=false",
        ]
    )
    assert over == {
        "train": {"steps": 500, "lr": 3e-4, "weight_decay": 0.5},
        "name": "my run",
        "encoder": {"path": None},
        "data": {"sources": [{"format": "lerobot", "root": "/d"}]},
        "plan": {"warm_start": False},
    }
    cfg = load_config("cpu-duet", overrides=over)
    assert (cfg.train.steps, cfg.train.lr, cfg.name, cfg.plan.warm_start) == (500, 3e-4, "my run", False)
    assert cfg.data.sources[0].root == "/d" and load_config("cpu-duet").train.steps != 500


@pytest.mark.parametrize(
    "item, msg",
    [
        ("train.steps", "expected KEY.PATH=VALUE"),
        ("train..steps=3", "expected KEY.PATH=VALUE"),
        ("train.steps=[1", "not valid YAML"),
    ],
)
def test_malformed_items_are_refused(item, msg):
    with pytest.raises(ConfigError, match=msg):
        parse_overrides([item])


def test_a_key_set_to_a_value_and_then_used_as_a_section_is_refused():
    with pytest.raises(ConfigError, match="train.lr was set"):
        parse_overrides(["train.lr=1", "train.lr.x=2"])


@pytest.mark.parametrize(
    "item, msg",
    [
        ("train.stepz=3", r"unknown config field\(s\) \['train.stepz'\]"),
        ("train.steps=abc", "config field 'train.steps' = 'abc': expected an integer"),
        ("encoder.name=resnet", "config field 'encoder.name' = 'resnet'"),
        ("bogus=1", r"unknown config field\(s\) \['bogus'\]"),
    ],
)
def test_unknown_keys_and_wrong_types_name_the_field(item, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config("cpu-duet", overrides=parse_overrides([item]))


def test_eval_applies_plan_overrides_and_refuses_other_sections():
    from duetwm.eval.cli import _plan_config

    argv = ["eval", "--suite", "reach", "--out", "x", "--planner", "zero", "--plan", "cpu"]
    args = build_parser().parse_args(
        argv + ["--set", "plan.samples=12", "--set", "plan.topk=4", "--set", "plan.temperature=0.5"]
    )
    cfg = _plan_config(args, None)
    assert (cfg.samples, cfg.topk, cfg.temperature) == (12, 4, 0.5)
    with pytest.raises(ConfigError, match=r"plan\.\* keys only"):
        _plan_config(build_parser().parse_args(argv + ["--set", "train.steps=3"]), None)
    with pytest.raises(ConfigError, match="plan.samplez"):
        _plan_config(build_parser().parse_args(argv + ["--set", "plan.samplez=3"]), None)


def test_eval_set_error_through_the_command_line(tmp_path, capsys):
    from duetwm.cli import main

    rc = main(["eval", "--suite", "reach", "--out", str(tmp_path), "--planner", "zero", "--set", "plan.topk=x"])
    assert rc == 2 and "config field 'plan.topk' = 'x': expected an integer" in capsys.readouterr().err


def test_serve_applies_overrides_on_its_yaml():
    from duetwm.serve.cli import _serve_config

    cfg = _serve_config(None, None, False, ["safety.table_height=0.05", "action_space=eef"])
    assert cfg.safety.table_height == 0.05 and cfg.action_space == "eef"
    with pytest.raises(ConfigError, match="safety.bogus"):
        _serve_config(None, None, False, ["safety.bogus=1"])
    args = build_parser().parse_args(["serve", "--demo", "--set", "safety.enabled=false"])
    assert args.overrides == ["safety.enabled=false"]


def test_study_overrides_go_on_top_of_every_entry(tmp_path):
    from duetwm.eval.study import model_config

    cfg = model_config("cpu-duet", tmp_path, 40, parse_overrides(["model.depth=3", "train.steps=80"]))
    assert cfg.model.depth == 3 and cfg.train.steps == 80 and cfg.data.sources[0].root == str(tmp_path)
    args = build_parser().parse_args(["study", "--preset", "demo", "--out", "x", "--set", "train.lr=1e-4"])
    assert parse_overrides(args.overrides) == {"train": {"lr": 1e-4}}
