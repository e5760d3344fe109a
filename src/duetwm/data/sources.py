"""Where a dataset is: the one source syntax of every command that takes a dataset.

A source is ``[FORMAT:]PATH``: ``lerobot:data/sim``, ``droid-raw:/data/droid`` or just ``data/sim``, whose
format is then told from its files (``detect_format``). ``duet data index|inspect|clip``, ``duet encode``,
``duet train --data`` and ``duet analyze --episode`` all read it through :func:`parse_source`.
"""

from __future__ import annotations

import re
from pathlib import Path

from duetwm.data.config import FORMATS, SourceConfig
from duetwm.errors import DataError

_FORMAT_WORD = re.compile(r"^[a-z][a-z0-9-]*$")  # what a FORMAT prefix looks like (not a path, not C:)


def detect_format(path: str) -> str:
    """Guess the format of ``path`` from its files (LeRobot meta, h5, TFRecord, RoboArena npz)."""
    p = Path(path)
    if (p / "meta" / "info.json").exists():
        return "lerobot"
    if p.is_file():
        if ".tfrecord" in p.name:
            return "droid-rlds"
        if p.name.endswith("_npz_file.npz"):
            return "roboarena"
        if p.name == "trajectory.h5":
            return "droid-raw"
    if p.is_dir():
        for pattern, fmt in (
            ("trajectory.h5", "droid-raw"),
            ("*.tfrecord*", "droid-rlds"),
            ("*_npz_file.npz", "roboarena"),
        ):
            if next(p.rglob(pattern), None) is not None:
                return fmt
    raise DataError(
        f"{path}: cannot tell the dataset format; write it as FORMAT:{path} or pass --format ({', '.join(FORMATS)})"
    )


def split_source(spec: str, what: str = "dataset") -> tuple[str | None, str]:
    """``"FORMAT:PATH"`` -> ``(FORMAT, PATH)``; a plain path -> ``(None, PATH)`` (no files are read).

    A prefix counts as a format when it looks like one (a lowercase word) and ``spec`` is not an existing
    path; an unknown format is an error naming ``what`` and the known ones.
    """
    if not isinstance(spec, str) or not spec:
        raise DataError(f"{what} {spec!r}: expected [FORMAT:]PATH with FORMAT one of {list(FORMATS)}")
    prefix, sep, rest = spec.partition(":")
    if not sep or not _FORMAT_WORD.match(prefix) or Path(spec).exists():
        return None, spec
    if prefix not in FORMATS:
        raise DataError(f"{what} {spec!r}: unknown format {prefix!r} (known: {list(FORMATS)})")
    if not rest:
        raise DataError(f"{what} {spec!r}: empty dataset path")
    return prefix, rest


def parse_source(spec: str | SourceConfig, format: str | None = None, what: str = "dataset") -> SourceConfig:
    """A ``SourceConfig`` for ``[FORMAT:]PATH``: the format from the prefix, else ``format`` (e.g. a
    ``--format`` flag), else detected from the files. A prefix and ``format`` that disagree are an error."""
    if isinstance(spec, SourceConfig):
        return spec
    fmt, root = split_source(spec, what)
    if format is not None and format not in FORMATS:
        raise DataError(f"--format {format!r}: unknown format (known: {list(FORMATS)})")
    if fmt is not None and format is not None and fmt != format:
        raise DataError(f"{what} {spec!r} says {fmt!r} but --format says {format!r}")
    fmt = fmt or format
    if fmt is None:
        if not Path(root).exists():
            raise DataError(f"{what} {spec!r}: {root} does not exist")
        fmt = detect_format(root)
    return SourceConfig(format=fmt, root=root)
