"""`duet demo --quick --json`, the README's main job at smoke-test size, end to end on a fresh directory.

Checks the pipeline, not the learning (the quick models train for a few dozen steps): every stage
writes its artefacts, the JSON table has every entry with finite metrics, and a second run resumes
(collection and training are skipped) instead of starting over.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ENTRIES = ("DUET", "Wrist-single-view", "random", "zero")


def run_quick(out: Path) -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.run([sys.executable, "-m", "duetwm.cli", "demo", "--quick", "--json", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout[proc.stdout.index("{"):])


@pytest.mark.slow
def test_demo_quick_runs_every_stage_and_resumes(tmp_path):
    out = tmp_path / "demo"
    table = run_quick(out)
    assert set(table["reach"]) == set(ENTRIES)
    for name in ENTRIES:
        row = table["reach"][name]
        assert row["runs"] >= 1 and 0.0 <= row["sr"] <= 100.0
        assert math.isfinite(row["fpe_mean"]) and row["fpe_mean"] >= 0.0
    summary = json.loads(Path(table["summary"]).read_text())
    for key in ("duet", "wrist"):
        assert (out / "train" / key / "summary.json").is_file()
    assert (out / "data" / "meta" / "info.json").is_file()
    assert (out / "cache").is_dir() and any((out / "cache").iterdir())
    assert (out / "eval" / "reach" / "results.md").read_text().count("|") > 10
    assert summary["collected"]["episodes"] >= 1

    again = json.loads(Path(run_quick(out)["summary"]).read_text())
    assert all(again["train"][k]["skipped"] for k in ("duet", "wrist"))
    assert again["collected"]["episodes"] == summary["collected"]["episodes"]
