"""``--json``: in every command that has it, stdout holds exactly one JSON object (logs go to stderr).

Captured at the file-descriptor level, so output of C code or of worker processes counts too. The study and
the demo are checked the same way by their slow tests (tests/eval/test_eval_study.py, tests/test_first_hour.py).
"""

import json
import sys
from pathlib import Path

import pytest

from duetwm.cli import build_parser, main

sys.path.insert(0, str(Path(__file__).parent / "train"))
from _train_helpers import tiny_config, write_tiny_dataset  # noqa: E402

CHECKED_BY_SLOW_TESTS = {"study", "demo"}


def json_commands() -> set[str]:
    """Every sub-command path (``"data inspect"``) whose parser has a ``--json`` option."""
    import argparse

    found = set()

    def walk(parser, path):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif "--json" in action.option_strings:
                found.add(" ".join(path))

    walk(build_parser(), [])
    return found


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("json")
    data = write_tiny_dataset(tmp)
    cfg = tmp / "tiny.yaml"
    cfg.write_text(tiny_config(data, steps=2, warmup_steps=1, anneal_steps=1, val_every=2, ckpt_every=2).to_yaml())
    clip = tmp / "clip.npz"
    assert main(["data", "clip", f"lerobot:{data}", "--start", "0", "--frames", "3", "--out", str(clip)]) == 0
    return tmp, data, cfg, clip


def cases(work) -> dict[str, list[str]]:
    tmp, data, cfg, clip = work
    enc = ["--encoder", "efficientnet-lite0@32", "--episode", str(clip)]
    return {
        "info": ["info", "--config", "cpu-duet"],
        "data inspect": ["data", "inspect", f"lerobot:{data}"],
        "encode": ["encode", "--config", str(cfg), "--out", str(tmp / "cache")],
        "train": ["train", "--config", str(cfg), "--out", str(tmp / "run")],
        "eval": ["eval", "--planner", "zero", "--suite", "reach", "--tasks", "reach_apple", "--runs", "1"]
        + ["--max-steps", "2", "--out", str(tmp / "eval")],
        "analyze latents": ["analyze", "latents", *enc, "--out", str(tmp / "lat")],
        "analyze patches": ["analyze", "patches", *enc, "--t", "0", "--patch", "0,0", "--out", str(tmp / "pat")],
        "doctor": ["doctor", "--out", str(tmp)],
    }


def test_every_json_command_is_checked(work):
    assert json_commands() == set(cases(work)) | CHECKED_BY_SLOW_TESTS


SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "command",
    ["info", "data inspect", pytest.param("encode", marks=SLOW), "train", pytest.param("eval", marks=SLOW)]
    + ["analyze latents", "analyze patches", "doctor"],
)
def test_stdout_is_only_json(work, command, capfd):
    capfd.readouterr()
    assert main([*cases(work)[command], "--json"]) == 0
    out = capfd.readouterr().out
    assert isinstance(json.loads(out), (dict, list)), out  # any other line on stdout fails to parse
