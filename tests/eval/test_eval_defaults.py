"""``duet eval`` defaults: the paper's run count per suite, ``--device``, the hardware preset's budget."""

from pathlib import Path

import pytest

import duetwm.eval.runner as runner
from duetwm.cli import main


@pytest.fixture
def captured(monkeypatch):
    calls = {}

    def fake_evaluate(entries, tasks, runs, seed, out, **kw):
        calls.update(entries=entries, tasks=tasks, runs=runs, **kw)
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "results.md").write_text("table\n")
        return {"entries": {}}

    monkeypatch.setattr(runner, "evaluate", fake_evaluate)
    return calls


@pytest.mark.parametrize(
    "suite, cases, runs",
    [("reach", 10, 10), ("angled_reach", 4, 10), ("lift", 4, 10), ("shifts", 100, 1), ("camera", 30, 1)],
)
def test_each_suite_gets_the_papers_run_count(tmp_path, captured, suite, cases, runs):
    assert main(["eval", "--planner", "zero", "--suite", suite, "--out", str(tmp_path)]) == 0
    assert (len(captured["tasks"]), captured["runs"]) == (cases, runs)
    assert captured["device"] == "cpu" and captured["max_steps"] is None


def test_runs_device_and_hardware_budget_are_passed_on(tmp_path, captured):
    assert (
        main(
            [
                "eval",
                "--planner",
                "zero",
                "--suite",
                "reach",
                "--runs",
                "3",
                "--plan",
                "paper-hardware",
                "--device",
                "cpu",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert captured["runs"] == 3 and captured["max_steps"] == 15  # the paper's 15 planning steps on hardware
    assert captured["entries"][0].plan.samples == 500 and captured["entries"][0].plan.iterations == 1
    assert (
        main(
            [
                "eval",
                "--planner",
                "zero",
                "--suite",
                "reach",
                "--plan",
                "paper-hardware",
                "--max-steps",
                "7",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    assert captured["max_steps"] == 7


@pytest.mark.parametrize("device, msg", [("cuda:7", "no such CUDA device"), ("tpu-ish", "not a torch device")])
def test_bad_device_is_refused_up_front(tmp_path, capsys, device, msg):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has 8 GPUs")
    rc = main(["eval", "--planner", "zero", "--suite", "reach", "--device", device, "--out", str(tmp_path)])
    assert rc == 2 and msg in capsys.readouterr().err
