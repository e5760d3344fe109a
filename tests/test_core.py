"""The shared vocabulary: defined once (checked over ``src/``), atomic writes, pose-error units."""

import ast
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from duetwm import core
from duetwm.core import atomic_path, exclusive_dir, file_sha256, pose_errors, write_json, write_text

SRC = Path(core.__file__).resolve().parent
CORE = Path(core.__file__).resolve()


def _sources():
    return sorted(p for p in SRC.rglob("*.py"))


def test_views_are_defined_once():
    defined = [p for p in _sources() if re.search(r"^\s*VIEWS\s*(:[^=]*)?=", p.read_text(), re.M)]
    assert defined == [CORE], f"VIEWS is defined outside duetwm/core.py: {[str(p) for p in defined]}"


def test_files_are_renamed_into_place_in_one_module():
    renames = re.compile(r"\bos\.(replace|rename)\(|\.rename\(|\bshutil\.move\(")
    writers = [p for p in _sources() if p != CORE and renames.search(p.read_text())]
    assert not writers, f"atomic writers outside duetwm/core.py (use core.atomic_path): {[str(p) for p in writers]}"


def test_interfaces_are_declared_not_discovered():
    found = [
        f"{p}:{i}" for p in _sources() for i, line in enumerate(p.read_text().splitlines(), 1) if "hasattr(" in line
    ]
    assert not found, f"hasattr dispatch (declare a Protocol or base class instead): {found}"


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The package modules that ``path`` imports anywhere in it (top level or inside a function)."""

    def module_of(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        out |= {m for n in names if n.startswith("duetwm") and (m := module_of(n)) is not None}
    return out


def test_no_import_cycles_between_files():
    def name(p: Path) -> str:
        parts = p.relative_to(SRC.parent).with_suffix("").parts
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    files = {name(p): p for p in _sources()}
    graph = {m: _imports(p, set(files)) - {m} for m, p in files.items()}

    def reaches(start: str, goal: str) -> list[str] | None:  # a path start -> ... -> goal, depth first
        stack, seen = [(start, [start])], set()
        while stack:
            m, path = stack.pop()
            for n in sorted(graph[m]):
                if n == goal:
                    return path + [n]
                if n not in seen:
                    seen.add(n)
                    stack.append((n, path + [n]))
        return None

    cycles = [c for m in sorted(graph) if (c := reaches(m, m))]
    assert not cycles, f"import cycles (also through imports inside functions): {cycles[:3]}"


def test_atomic_path_replaces_whole_or_not_at_all(tmp_path):
    target = tmp_path / "sub" / "out.npz"
    with atomic_path(target) as a, atomic_path(target) as b:  # concurrent writers get distinct files
        assert a != b and a.parent == b.parent == target.parent and a.suffix == ".npz"
        np.savez(a, x=np.arange(3))
        np.savez(b, x=np.arange(4))
    assert np.load(target)["x"].tolist() == [0, 1, 2]  # the last one to finish (a, the outer block) wins, whole
    with pytest.raises(RuntimeError), atomic_path(target) as c:
        c.write_text("half")
        raise RuntimeError("killed mid-write")
    assert np.load(target)["x"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.npz"]  # no temporaries left
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_directory_swaps_an_existing_one(tmp_path):
    final = tmp_path / "ckpt"
    for text in ("one", "two"):
        with atomic_path(final, directory=True) as d:
            (d / "meta.json").write_text(text)
    assert (final / "meta.json").read_text() == "two"
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt"]


def test_write_json_and_text(tmp_path):
    write_json(tmp_path / "a.json", {"x": np.float64(1.5)}, default=float)
    assert (tmp_path / "a.json").read_text() == '{\n  "x": 1.5\n}\n'
    write_text(tmp_path / "b.md", "# hi\n")
    assert (tmp_path / "b.md").read_text() == "# hi\n"


def test_file_sha256_hashes_the_whole_file(tmp_path):
    import hashlib

    data = os.urandom((1 << 22) + 12345)  # more than one 4 MiB chunk
    (tmp_path / "w.bin").write_bytes(data)
    assert file_sha256(tmp_path / "w.bin") == hashlib.sha256(data).hexdigest()
    assert file_sha256(str(tmp_path / "w.bin")) == file_sha256(tmp_path / "w.bin")


def test_pose_errors_units():
    a = np.array([0.0, 0.0, 0.0, math.pi, 0.0, 0.0, 0.0])
    b = np.array([0.03, 0.04, 0.0, math.pi, 0.0, math.radians(30), 1.0])
    pos, rad = pose_errors(a, b)
    _, deg = pose_errors(a, b, angle_unit="deg")
    assert pos == pytest.approx(0.05) and rad == pytest.approx(math.radians(30)) and deg == pytest.approx(30.0)
    with pytest.raises(ValueError, match="angle_unit"):
        pose_errors(a, b, angle_unit="turns")


def test_config_modules_and_the_simulator_do_not_import_torch():
    import subprocess
    import sys

    code = (
        "import sys, duetwm.config, duetwm.core, duetwm.serve.config, duetwm.sim.tasks, duetwm.sim.collect, "
        "duetwm.data.lerobot, duetwm.cli; duetwm.cli.build_parser(); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_exclusive_dir_admits_one_holder_and_frees_the_directory_when_its_holder_dies(tmp_path):
    import subprocess
    import sys

    from duetwm.errors import DuetError

    with exclusive_dir(tmp_path / "d"):
        with pytest.raises(DuetError, match=f"pid {os.getpid()}"):
            with exclusive_dir(tmp_path / "d"):
                pass
    with exclusive_dir(tmp_path / "d"):  # released on exit
        pass
    # a holder killed with SIGKILL runs no cleanup; the kernel drops its lock all the same
    code = "import sys, time; from duetwm.core import exclusive_dir\nwith exclusive_dir(sys.argv[1]):\n print('held', flush=True); time.sleep(60)"
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "d")], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(DuetError, match=f"pid {proc.pid}"):
            with exclusive_dir(tmp_path / "d"):
                pass
    finally:
        proc.kill()
        proc.wait()
    with exclusive_dir(tmp_path / "d"):
        pass
