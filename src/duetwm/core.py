"""The shared vocabulary of every stage (no torch, no simulator): view names, the seams between the
stages as ``typing.Protocol``\\ s, the one atomic file writer and the units of pose errors.

A name defined here is never defined again elsewhere (``tests/test_core.py`` checks ``VIEWS`` and the
atomic writer).

- :data:`VIEWS`: the camera views, in the order dual-view code loops over them.
- :class:`WorldModel`: what the planner, the MPC loop and the policy server call.
- :class:`Environment`: what the MPC loop drives (the simulator, or a test double).
- :func:`atomic_path`, :func:`write_text`, :func:`write_json`: files appear whole or not at all;
  :func:`file_sha256` names a file by its bytes; :func:`exclusive_dir`: one writer per directory.
- :func:`pose_errors`: position error in metres and orientation error in the unit asked for.
- :data:`HUB_ID`: the form of a Hugging Face Hub repo id, ``user/name`` (models, datasets, encoders).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from duetwm import geometry
from duetwm.errors import DuetError

if TYPE_CHECKING:
    import torch

VIEWS = ("side", "wrist")
HUB_ID = re.compile(r"^[A-Za-z0-9][\w.\-]*/[\w.\-]+$")


# ------------------------------------------------------------------------------------------ the seams
class WorldModel(Protocol):
    """The planner-facing world model (the learned models and the analytic test model).

    - ``views``: the views it predicts, a subset of :data:`VIEWS` in that order;
    - ``cost_normalization``: ``joint`` (one ratio over the summed views) or ``per_view``;
    - ``needs_state``: ``encode`` reads the robot state instead of the images (the analytic model);
    - ``encode(images {view: uint8 [B, 3, H, W]}, states [B, 7] | None) -> {view: [B, P, D]}``;
    - ``rollout(z0 {view: [B, P, D]}, s0 [B, 7], actions [B, H, 7]) -> {view: [B, H, P, D]}``.
    """

    views: tuple[str, ...]
    cost_normalization: str
    needs_state: bool

    def encode(self, images: Mapping[str, torch.Tensor], states: torch.Tensor | None = None) -> dict: ...

    def rollout(self, z0: dict, s0: torch.Tensor, actions: torch.Tensor) -> dict: ...


class Environment(Protocol):
    """What the MPC loop drives; observations are ``{view: uint8 [H, W, 3], "state": [7]}``.

    - ``episode_steps``: the task's step budget; ``stage.name``: the current stage (it moves on by itself);
    - ``reset(seed) -> obs``; ``step(action [7]) -> (obs, info)`` with ``info["success"]`` (and ``"stage"``);
    - ``goal_observation() -> obs`` at the current stage's goal (its ``"state"`` is the goal pose);
    - ``episode_summary() -> {"success", "stages": [{"stage", "success"}, ...]}`` of the episode so far.
    """

    episode_steps: int

    @property
    def stage(self) -> Any: ...

    def reset(self, seed: int) -> dict: ...

    def step(self, action: np.ndarray) -> tuple[dict, dict]: ...

    def goal_observation(self) -> dict: ...

    def episode_summary(self) -> dict: ...


# ------------------------------------------------------------------------------------- atomic writes
_UMASK = os.umask(0o022)  # read the process umask (at import, before any thread) and put it back
os.umask(_UMASK)


def _fsync_tree(path: Path) -> None:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for f in files:
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, directory: bool = False) -> Iterator[Path]:
    """A fresh temporary file (or directory) beside ``path`` that replaces ``path`` when the block succeeds.

    The name is unique (``tempfile``: concurrent writers never collide), hidden, and keeps ``path``'s
    suffix (libraries pick the format from it). On success the file (every file of the directory) is
    fsynced and renamed onto ``path`` (an existing directory is swapped out); on an exception it is
    removed and ``path`` is untouched. Permissions follow the umask, as ``open`` would.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{path.name}."
    if directory:
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=prefix, suffix=".tmp"))
        os.chmod(tmp, 0o777 & ~_UMASK)
    else:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=f".tmp{path.suffix}")
        os.close(fd)
        tmp = Path(name)
        os.chmod(tmp, 0o666 & ~_UMASK)
    try:
        yield tmp
        _fsync_tree(tmp)
        if directory and path.exists():
            old = Path(tempfile.mkdtemp(dir=path.parent, prefix=prefix, suffix=".old"))
            os.replace(path, old)  # a directory replaces an empty one: swap, then drop the old
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


@contextlib.contextmanager
def exclusive_dir(path: str | os.PathLike, what: str = "a job") -> Iterator[Path]:
    """Hold ``path`` (created if missing) for this process only while the block runs.

    Two jobs writing into one directory (two trainings of one run, say) corrupt each other's checkpoints
    and logs; the second one to start fails here instead, with the first one's pid. The lock is a
    ``flock`` on ``path/.lock``, which the kernel drops when its holder exits, however it exits.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    with open(path / ".lock", "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            raise DuetError(
                f"{path} is in use by another process (pid {holder}): {what} is already writing into it; "
                "wait for it to end, or use another directory"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        try:
            yield path
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, default=None) -> None:
    """Write ``obj`` as JSON (and a final newline) to ``path`` atomically; ``default`` as in ``json.dumps``."""
    write_text(path, json.dumps(obj, indent=indent, default=default) + "\n")


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the bytes of the file at ``path`` (read in 4 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------- pose errors
def pose_errors(state, goal, angle_unit: Literal["rad", "deg"] = "rad") -> tuple[float, float]:
    """(position error in metres, orientation error in ``angle_unit``) between two states ``[7]``.

    The states are position + Euler "xyz" (+ gripper, ignored); the orientation error is the angle of
    the relative rotation, ``2 * acos(|q_a . q_b|)``.
    """
    if angle_unit not in ("rad", "deg"):
        raise ValueError(f"angle_unit {angle_unit!r}: must be 'rad' or 'deg'")
    state, goal = np.asarray(state, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    pos = float(geometry.position_error(state[:3], goal[:3]))
    ang = float(geometry.euler_orientation_error(state[3:6], goal[3:6]))
    return pos, (float(np.degrees(ang)) if angle_unit == "deg" else ang)
