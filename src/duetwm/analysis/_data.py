"""Open one episode through the data module (``read_episode`` / ``list_episodes``; format detected
by ``duetwm.data.sources.detect_format`` unless given), or through a ``duet data index`` file."""

from __future__ import annotations

from duetwm.errors import DataError


def read(path: str, index: int | None = None, fmt: str | None = None, side_camera: str = "right"):
    """A data-module ``Episode`` (frames decoded lazily).

    Without ``index``, ``path`` is one episode (a DROID trajectory folder, a RoboArena npz; a LeRobot root
    or RLDS shard gives its first episode). With ``index``, ``path`` may be any dataset root and the
    episode is the ``index``-th of ``list_episodes`` (the numbering ``duet data inspect`` / ``clip`` use).
    """
    from duetwm.data.readers import list_episodes, read_episode
    from duetwm.data.sources import detect_format

    fmt = fmt or detect_format(path)
    if index is None:
        return read_episode(path, format=fmt, side_camera=side_camera)
    refs = list_episodes(path, fmt)
    if not 0 <= index < len(refs):
        raise DataError(f"{path}#{index}: episode index out of range ({len(refs)} episodes)")
    ep_path, key = refs[index]
    return read_episode(ep_path, format=fmt, side_camera=side_camera, episode=key or None)


def read_from_index(index_path: str, n: int):
    """Episode ``n`` of the usable (status ``ok``) rows of a ``duet data index`` parquet file."""
    from duetwm.data.index import iter_usable, load_index
    from duetwm.data.readers import read_episode

    rows, meta = load_index(index_path)
    usable = list(iter_usable(rows))
    if not 0 <= n < len(usable):
        raise DataError(f"{index_path}#{n}: the index has {len(usable)} usable episode(s) (0..{len(usable) - 1})")
    row = usable[n]
    opts = dict(meta.get("reader_options") or {})
    side_camera = opts.pop("side_camera", "right")
    return read_episode(
        row["path"], format=row["format"], side_camera=side_camera, episode=row["key"] or None, **opts
    ), row["episode_id"]
