"""A new user's first commands in a plain headless shell (no MUJOCO_GL, no DISPLAY): they work and are quiet."""

import json
import os
import subprocess
import sys

import pytest

NOISE = ("robosuite WARNING", "GLFWError", "Traceback")


def plain_duet(*argv, timeout=3600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    proc = subprocess.run(
        [sys.executable, "-m", "duetwm.cli", *argv], capture_output=True, text=True, env=env, timeout=timeout
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for noise in NOISE:
        assert noise not in proc.stderr, proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_collect_in_worker_processes_is_quiet(tmp_path):
    proc = plain_duet(
        "collect", "--episodes", "2", "--workers", "2", "--steps", "6", "--image-size", "64", "--out", str(tmp_path)
    )
    summary = json.loads(proc.stdout)
    assert summary["episodes_total"] == 2 and summary["failed"] == [] and summary["frames_total"] > 0


@pytest.mark.slow
def test_quick_demo_is_quiet_and_prints_only_json(tmp_path):
    proc = plain_duet("demo", "--quick", "--json", "--out", str(tmp_path / "demo"))
    report = json.loads(proc.stdout)  # --json: stdout holds only the JSON object
    assert {"DUET", "wrist", "random", "zero"} <= set(report["tables"]["reach"])
    assert "[study demo] 4 evaluate" in proc.stderr  # the logs went to stderr
