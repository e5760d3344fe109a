"""``duet data index | inspect | clip``: build an index, look at a dataset, cut one clip to an npz."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from duetwm.config import add_command
from duetwm.core import atomic_path, write_json
from duetwm.data.config import FORMATS
from duetwm.data.sources import parse_source

SOURCE_HELP = "dataset as [FORMAT:]PATH, e.g. lerobot:data/sim (FORMAT: " + ", ".join(FORMATS) + "; default: detected)"


def _reader_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("reader options")
    g.add_argument(
        "--side-camera",
        default="right",
        help="right (default: exterior camera with the smaller extrinsic y), left, ext1, ext2; "
        "for lerobot a video key",
    )
    g.add_argument("--wrist-key", default=None, help="lerobot: wrist video key (default observation.images.wrist)")
    g.add_argument("--state-key", default=None, help="lerobot: state key (default observation.state)")
    g.add_argument("--gripper-key", default=None, help="lerobot: gripper key when the state is a 6-D pose")
    g.add_argument(
        "--frame-slack", type=int, default=None, help="droid-raw: tolerated missing video frames (default 1)"
    )


def _reader_options(args, format: str) -> dict:
    opts: dict = {"side_camera": args.side_camera}
    if format == "lerobot":
        for name in ("wrist_key", "state_key", "gripper_key"):
            if getattr(args, name) is not None:
                opts[name] = getattr(args, name)
    elif any(getattr(args, n) is not None for n in ("wrist_key", "state_key", "gripper_key")):
        from duetwm.errors import DataError

        raise DataError(f"--wrist-key/--state-key/--gripper-key apply to lerobot only, not {format}")
    if format == "droid-raw" and args.frame_slack is not None:
        opts["frame_slack"] = args.frame_slack
    return opts


def add_parser(subparsers) -> None:
    p = add_command(subparsers, "data", help="index, inspect and cut clips from datasets (DROID, RoboArena, LeRobot)")
    sub = p.add_subparsers(dest="data_command", metavar="ACTION")
    sub.required = True

    q = add_command(sub, "index", _index, help="scan a dataset once and write a parquet index of usable episodes")
    q.add_argument("root", metavar="SOURCE", help=SOURCE_HELP)
    q.add_argument("--format", choices=FORMATS, default=None, help="the format, if SOURCE has no FORMAT: prefix")
    q.add_argument("--out", required=True, help="index file (.parquet); a summary .json is written next to it")
    q.add_argument("--frames", type=int, default=8, help="clip length the episodes must hold (default 8)")
    q.add_argument("--fps", type=float, default=4.0, help="clip rate on the control clock (default 4)")
    q.add_argument("--min-motion", type=float, default=0.01, help="idle below this end-effector path in metres")
    q.add_argument("--min-rotation", type=float, default=0.05, help="idle below this accumulated rotation in radians")
    q.add_argument("--min-gripper", type=float, default=0.1, help="idle below this gripper range")
    q.add_argument("--exclude-failures", action="store_true", help="skip episodes marked as failures")
    q.add_argument("--no-check-decode", action="store_true", help="do not decode first/last frames while indexing")
    q.add_argument("--filters", default="length,motion,success", help="comma-separated filters to run")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    _reader_args(q)

    q = add_command(sub, "inspect", _inspect, help="episodes, cameras, lengths and rates of a dataset or one episode")
    q.add_argument("path", metavar="SOURCE", help=SOURCE_HELP)
    q.add_argument("--format", choices=FORMATS, default=None, help="the format, if SOURCE has no FORMAT: prefix")
    q.add_argument("--json", action="store_true", help="print JSON instead of a table")
    q.add_argument("--limit", type=int, default=20, help="read at most this many episodes (default 20)")
    _reader_args(q)

    q = add_command(sub, "clip", _clip, help="write one clip (side, wrist, states, actions) to an npz")
    q.add_argument("path", metavar="SOURCE", help=SOURCE_HELP)
    q.add_argument("--format", choices=FORMATS, default=None, help="the format, if SOURCE has no FORMAT: prefix")
    q.add_argument("--episode", type=int, default=0, help="episode number under PATH (order of `inspect`)")
    q.add_argument("--start", type=int, required=True, help="first row of the clip")
    q.add_argument("--frames", type=int, default=8)
    q.add_argument("--fps", type=float, default=4.0)
    q.add_argument("--out", required=True)
    _reader_args(q)


def _index(args) -> int:
    from duetwm.config import from_args
    from duetwm.data.config import IndexConfig
    from duetwm.data.index import build_index, summary
    from duetwm.errors import ConfigError, DataError

    try:
        cfg = from_args(
            IndexConfig,
            args,
            include_failures=not args.exclude_failures,
            check_decode=not args.no_check_decode,
            filters=tuple(f for f in args.filters.split(",") if f),
        )
    except ConfigError as e:
        raise DataError(str(e)) from None
    out = Path(args.out)
    src = parse_source(args.root, args.format)
    rows, meta = build_index(
        src.root,
        src.format,
        out=out,
        cfg=cfg,
        reader_options=_reader_options(args, src.format),
        progress=not args.quiet,
    )
    s = summary(rows)
    s.update(index=str(out), root=src.root, format=src.format)
    write_json(out.with_suffix(".json"), s, default=str)
    print(f"{s['episodes']} episodes, {s['usable']} usable ({s['usable_rows']} rows) -> {out}")
    print(f"{'status':<16}{'episodes':>10}")
    for k, v in s["counts"].items():
        print(f"{k:<16}{v:>10}")
    return 0


def _describe(ep) -> dict:
    from duetwm.data.episode import VideoFrames

    cams = {}
    for view in ("side", "wrist"):
        src = getattr(ep, view)
        d = {"frames": int(src.num_frames)}
        if isinstance(src, VideoFrames):
            d.update(path=src.path, width=src.reader.width, height=src.reader.height, fps_tag=src.reader.fps_tag)
        else:
            h, w = ep.frames(view, [0]).shape[1:3]
            d.update(width=int(w), height=int(h), encoding="jpeg")
        cams[view] = d
    return {
        "episode_id": ep.meta.get("episode_id"),
        "length": ep.length,
        "rate_hz": ep.rate,
        "seconds": ep.length / ep.rate,
        "task": ep.meta.get("task"),
        "success": ep.meta.get("success"),
        "scene": ep.meta.get("scene"),
        "cameras": cams,
        "meta_cameras": ep.meta.get("cameras"),
    }


def _inspect(args) -> int:
    from duetwm.data.readers import list_episodes, read_episode
    from duetwm.errors import DataError

    src = parse_source(args.path, args.format)
    fmt = src.format
    opts = _reader_options(args, fmt)
    list_opts = {k: v for k, v in opts.items() if k not in ("side_camera", "frame_slack")}
    refs = list_episodes(src.root, fmt, **list_opts)
    report = {"path": src.root, "format": fmt, "episodes": len(refs), "read": []}
    for path, key in refs[: args.limit]:
        try:
            with read_episode(path, format=fmt, episode=key or None, **opts) as ep:
                report["read"].append(_describe(ep) | {"path": path, "key": key})
        except DataError as e:
            report["read"].append({"path": path, "key": key, "error": str(e)})
    if args.json:
        print(json.dumps(report, indent=2, default=str))
        return 0
    print(f"{src.root}: {fmt}, {len(refs)} episodes (showing {len(report['read'])})")
    print(f"{'#':>4}  {'length':>6}  {'Hz':>5}  {'side':>12}  {'wrist':>12}  {'success':>7}  episode / task")
    for i, r in enumerate(report["read"]):
        if "error" in r:
            print(f"{i:>4}  error: {r['error']}")
            continue
        c = r["cameras"]
        size = lambda d: f"{d['width']}x{d['height']}/{d['frames']}"  # noqa: E731
        print(
            f"{i:>4}  {r['length']:>6}  {r['rate_hz']:>5g}  {size(c['side']):>12}  {size(c['wrist']):>12}  "
            f"{str(r['success']):>7}  {r['episode_id']} / {r['task']}"
        )
    return 0


def _clip(args) -> int:
    import numpy as np

    from duetwm.data.clips import sample_clip
    from duetwm.data.readers import list_episodes, read_episode
    from duetwm.errors import DataError

    src = parse_source(args.path, args.format)
    fmt = src.format
    opts = _reader_options(args, fmt)
    refs = list_episodes(src.root, fmt, **{k: v for k, v in opts.items() if k not in ("side_camera", "frame_slack")})
    if not 0 <= args.episode < len(refs):
        raise DataError(f"{src.root}: --episode {args.episode} out of range ({len(refs)} episodes)")
    path, key = refs[args.episode]
    with read_episode(path, format=fmt, episode=key or None, **opts) as ep:
        clip = sample_clip(ep, args.start, args.frames, args.fps)
        meta = {k: v for k, v in ep.meta.items() if isinstance(v, (str, int, float, bool, type(None)))}
        rate = ep.rate
    out = Path(args.out)
    with atomic_path(out) as tmp:
        np.savez(
            tmp,
            side=clip["side"],
            wrist=clip["wrist"],
            states=clip["states"],
            actions=clip["actions"],
            rows=clip["rows"],
            rate=np.float64(rate),
            meta=json.dumps(meta),
        )
    print(f"clip of {args.frames} frames (rows {clip['rows'].tolist()}) -> {out}")
    return 0
