"""A GL backend that cannot start gives one clear line naming the packages and the setup command."""

import os
import subprocess
import sys
from pathlib import Path

from duetwm.sim.rendering import EGL_PACKAGES

ROOT = Path(__file__).resolve().parents[2]


def _collect(tmp_path, workers=1, **env_over):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "PYOPENGL_PLATFORM")} | env_over
    argv = ["collect", "--episodes", str(workers), "--workers", str(workers), "--steps", "4", "--image-size", "32"]
    argv.append("--no-progress")
    return subprocess.run(
        [sys.executable, "-m", "duetwm.cli", *argv, "--out", str(tmp_path / "d")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def test_missing_mesa_egl_vendor_is_one_line_with_the_fix(tmp_path):
    # libglvnd without Mesa's vendor file is what a machine without libegl-mesa0 has
    # in worker processes: the error crosses the pool, which is shut down without noise
    proc = _collect(tmp_path, 2, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "none.json"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("duet collect: error: offscreen rendering (MUJOCO_GL=egl) cannot start")
    assert "sudo apt-get install -y " + " ".join(EGL_PACKAGES) in lines[0] and "scripts/setup.sh" in lines[0]


def test_glfw_without_a_display_names_the_headless_backend(tmp_path):
    proc = _collect(tmp_path, MUJOCO_GL="glfw")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].endswith("unset MUJOCO_GL or set MUJOCO_GL=egl")


def test_setup_script_installs_the_named_packages():
    script = (ROOT / "scripts" / "setup.sh").read_text()
    pkgs = next(line for line in script.splitlines() if line.startswith("pkgs=("))
    assert set(EGL_PACKAGES) <= set(pkgs[len("pkgs=(") : -1].split())
