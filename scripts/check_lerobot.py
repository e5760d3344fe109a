"""Optional check (not in CI): read a dataset written by ``duet collect`` with the real ``lerobot`` package and
with duetwm, and report every difference (frames, states, lengths, tasks).

``lerobot`` >= 0.5 needs Python >= 3.12, so run it in its own venv, with duetwm's core installed beside it::

    python3.12 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install lerobot /path/to/duetwm        # duetwm's core only, no extras needed
    duet collect --episodes 4 --image-size 128 --out /tmp/sim         # in duetwm's own environment
    /tmp/lerobot-venv/bin/python scripts/check_lerobot.py /tmp/sim

It exits 0 and prints ``no differences`` when both readers agree: states to 1e-6, frames to a mean
absolute difference of ``--frame-tol`` (default 2 of 255: the two decode the same video through
different PyAV / torchvision paths), identical lengths and tasks. Otherwise it lists each difference and
exits 1.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="dataset folder written by duet collect")
    p.add_argument("--frame-tol", type=float, default=2.0, help="mean |difference| allowed per frame (0-255)")
    p.add_argument("--rows", type=int, default=5, help="frames compared per episode (spread over it)")
    args = p.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset as Reference

    from duetwm.data.lerobot import LeRobotDataset

    ours = LeRobotDataset(args.root)
    ref = Reference("local/duet-collect", root=args.root)
    diffs = []
    if ref.meta.total_episodes != len(ours):
        diffs.append(f"episodes: lerobot {ref.meta.total_episodes}, duetwm {len(ours)}")
    for e in range(min(ref.meta.total_episodes, len(ours))):
        ep = ours.episode(e)
        lo, hi = int(ref.meta.episodes["dataset_from_index"][e]), int(ref.meta.episodes["dataset_to_index"][e])
        if hi - lo != ep.length:
            diffs.append(f"episode {e}: length lerobot {hi - lo}, duetwm {ep.length}")
            continue
        for row in np.linspace(0, ep.length - 1, args.rows).round().astype(int):
            item = ref[lo + int(row)]
            state = item["observation.state"].numpy().astype(np.float64)
            if not np.allclose(state, ep.states[row], atol=1e-6):
                diffs.append(f"episode {e} row {row}: state lerobot {state}, duetwm {ep.states[row]}")
            if item["task"] != ep.meta["task"]:
                diffs.append(f"episode {e} row {row}: task lerobot {item['task']!r}, duetwm {ep.meta['task']!r}")
            for view in ("side", "wrist"):
                theirs = (item[f"observation.images.{view}"].numpy().transpose(1, 2, 0) * 255).round()
                mine = ep.frames(view, [row])[0].astype(np.float64)
                err = float(np.abs(theirs - mine).mean())
                if theirs.shape != mine.shape or err > args.frame_tol:
                    diffs.append(
                        f"episode {e} row {row} {view}: mean |frame difference| {err:.2f} (shape {mine.shape})"
                    )
    print("\n".join(diffs) if diffs else f"no differences ({len(ours)} episodes)")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
