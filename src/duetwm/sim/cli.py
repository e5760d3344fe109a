"""``duet collect``: scripted data collection in the simulator into a LeRobot v3 dataset."""

from __future__ import annotations

import argparse
import json

from duetwm.config import add_command


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "collect",
        _run,
        help="collect scripted simulator episodes (15 Hz) into a LeRobot v3 dataset",
        description="Run scripted motions (random poses, yaw/pitch/roll changes, gripper open/close, "
        "approaches, grasps and lifts) in randomised simulator scenes and write a LeRobot v3 dataset. "
        "Re-running with the same --out resumes: finished episodes are kept and skipped.",
    )
    p.add_argument(
        "--scene",
        choices=("reach", "lift", "mixed"),
        default="mixed",
        help="fixed objects only (reach), a graspable object (lift), or alternating (mixed)",
    )
    p.add_argument("--episodes", type=int, required=True, help="number of episodes")
    p.add_argument("--out", required=True, help="dataset folder (created, or resumed)")
    p.add_argument("--workers", type=int, default=1, help="worker processes generating episodes")
    p.add_argument("--image-size", type=int, default=224, help="square image side in pixels")
    p.add_argument("--steps", type=int, default=60, help="4 FPS steps per episode (0.25 s each)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i: seed + i)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--push",
        default=None,
        metavar="USER/DATASET",
        help="then upload the dataset to this Hugging Face Hub dataset repo, tagged v3.0 (log in first)",
    )
    p.add_argument("--private", action="store_true", help="with --push: create the repo private")


def _run(args: argparse.Namespace) -> int:
    from duetwm.config import from_args
    from duetwm.core import HUB_ID
    from duetwm.errors import ConfigError
    from duetwm.sim.collect import CollectConfig, collect

    cfg = from_args(CollectConfig, args)
    if args.push is not None and not HUB_ID.match(args.push):
        raise ConfigError(f"--push {args.push!r}: expected a hub dataset repo id USER/DATASET")
    summary = collect(cfg, args.out, progress=not args.no_progress)
    short = {k: v for k, v in summary.items() if k != "episodes"}
    if args.push is not None:
        from duetwm.data.lerobot import push_dataset

        short["pushed"] = push_dataset(args.out, args.push, private=args.private)
    print(json.dumps(short, indent=2))
    return 0
