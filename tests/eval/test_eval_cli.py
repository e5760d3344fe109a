"""``duet eval`` end to end on the real simulator with the model-free baselines, and its argument errors."""

import json

import pytest

from duetwm.cli import main
from duetwm.eval.runner import run_seed, suite_tasks


@pytest.mark.slow
def test_duet_eval_baselines_on_real_sim(tmp_path, capsys):
    out = tmp_path / "res"
    args = [
        "eval",
        "--planner",
        "zero",
        "--planner",
        "oracle",
        "--suite",
        "reach",
        "--tasks",
        "reach_apple",
        "--runs",
        "1",
        "--max-steps",
        "8",
        "--out",
        str(out),
        "--json",
    ]
    assert main(args) == 0
    ent = json.loads(capsys.readouterr().out)  # --json: nothing else on stdout
    assert ent == json.loads((out / "results.json").read_text())["entries"]
    assert ent["oracle"]["overall"]["sr"] == 100.0 and ent["zero"]["overall"]["sr"] == 0.0
    assert ent["oracle"]["overall"]["fpe_mean"] < 5.0 < ent["zero"]["overall"]["fpe_mean"]
    assert "| -- | -- | oracle | 1 | 100.0% [21, 100] |" in (out / "results.md").read_text()
    run = json.loads((out / "runs" / "oracle" / "reach_apple" / "run0000.json").read_text())
    # a --tasks subset replays the whole suite's runs: reach_apple keeps its seed from the suite
    assert run["steps"] == 8 and run["seed"] == run_seed(0, suite_tasks("reach").index("reach_apple"), 0) > 0


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--planner", "cem"], "needs at least one --checkpoint"),
        ([], "needs --checkpoint"),
        (["--planner", "zero", "--tasks", "reach_nothing"], "not in suite"),
        (["--planner", "zero", "--shard", "3/2"], "--shard"),
        (["--planner", "zero", "--max-steps", "0"], "--max-steps 0"),
    ],
)
def test_duet_eval_argument_errors(tmp_path, capsys, argv, msg):
    rc = main(["eval", "--suite", "reach", "--out", str(tmp_path), *argv])
    assert rc == 2 and msg in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--train-seeds", "0,a"], "--train-seeds '0,a': expected integers"),
        (["--train-seeds", "1,1"], "give distinct seeds"),
        (["--train-seeds", "0,1", "--set", "train.seed=2"], "one way"),
    ],
)
def test_duet_study_argument_errors_come_before_any_stage(tmp_path, capsys, argv, msg):
    rc = main(["study", "--preset", "cpu", "--out", str(tmp_path / "s"), *argv])
    assert rc == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
