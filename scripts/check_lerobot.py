"""Optional check (not in CI): read a dataset written by ``duet collect`` with the real ``lerobot`` package and
with duetwm, and report every difference.

What is compared (``lerobot.datasets.lerobot_dataset.LeRobotDataset`` against ``duetwm.data.lerobot``):

- metadata: episode and frame totals, fps, camera keys, the task table;
- per episode: length, tasks, video file paths and start times in them;
- per sampled frame: every feature's shape and dtype against ``info.json``, ``timestamp`` (= frame / fps),
  ``frame_index``, ``episode_index``, ``index``, ``task_index`` and ``task``, the state, both camera frames;
- clips: LeRobot's ``delta_timestamps`` loading of duetwm's clip rows (8 frames 4 rows apart) against
  duetwm's frames and states for the same rows;
- stats: ``meta/stats.json`` against the stats LeRobot's own ``get_feature_stats`` / ``aggregate_stats``
  compute from the data (every statistic LeRobot computes, for every feature it computes them for); camera
  stats also exactly, for the decoded frames written again through duetwm's ``LeRobotWriter``;
- with ``--images``: a copy of the first episodes written by LeRobot's own writer with ``image`` cameras
  (PNG in the data files), read back by duetwm (frames exactly, states, tasks).

It exits 0 and prints ``no differences`` when both readers agree: states to 1e-6, frames to a mean absolute
difference of ``--frame-tol`` (default 2 of 255: the two decode the same video through different FFmpeg
builds), stats.json's image stats to ``--stats-tol`` (0.02; quantiles 2x, min and max 4x: here LeRobot's
functions get every decoded frame, duetwm's writer had the frames before encoding), other stats to 1e-4
relative (quantiles to 1e-3 of the range: LeRobot reads them off a 5000-bin histogram), identical lengths,
indices, paths and tasks. Otherwise it lists each difference and exits 1.

Result here (2026-12-16, a 4-episode 128 px ``duet collect`` dataset): ``no differences`` with both video
backends and ``--images``, after two fixes it found (PyAV < 17 support; LeRobot's quantile and index-column
stats). Run with lerobot 0.4.4 on Python 3.11.7, torch 2.13.0+cpu: lerobot >= 0.5 needs Python
3.12, and a Python 3.12 venv would need a CUDA build of torch from PyPI (the CPU build on these machines is
for Python 3.11). lerobot 0.4.4 is the newest release for Python 3.11 and reads codebase version v3.0.
It pins torch < 2.11, torchvision < 0.26, av < 16 and torchcodec < 0.11, so it is installed without its
dependencies and given only what its dataset module imports::

    python3.11 -m venv /tmp/lerobot-venv
    echo torch==2.13.0 > /tmp/lr-constraints.txt
    /tmp/lerobot-venv/bin/pip install torch==2.13.0                      # the local CPU wheel
    /tmp/lerobot-venv/bin/pip install --no-deps lerobot==0.4.4 torchvision==0.25.0 torchcodec==0.13.0
    /tmp/lerobot-venv/bin/pip install -c /tmp/lr-constraints.txt "datasets>=4,<5" \\
        "huggingface-hub>=0.34.2,<0.36" "av>=15,<16" "packaging>=24.2,<26" "accelerate>=1.10,<2" \\
        pandas pyarrow pillow fsspec numpy pyyaml safetensors tqdm filelock
    apt-get install libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8
    duet collect --episodes 4 --image-size 128 --out /tmp/lr-sim     # in duetwm's own environment
    PYTHONPATH=src /tmp/lerobot-venv/bin/python scripts/check_lerobot.py /tmp/lr-sim --images
    PYTHONPATH=src /tmp/lerobot-venv/bin/python scripts/check_lerobot.py /tmp/lr-sim --backend pyav

Video decoding: LeRobot's default backend is torchcodec; torchcodec 0.13.0 is the newest PyPI build linked
against the CPU torch libraries only (0.14 and later link libtorch_cuda) and loads FFmpeg from the system
(Debian's FFmpeg 5.1 libraries above). ``--backend pyav`` uses torchvision's ``io.VideoReader`` instead
(removed in torchvision 0.26). PyPI's torchvision is a CUDA build: beside the CPU torch its compiled ops do
not load, and it then fails at import ("operator torchvision::nms does not exist"); this script declares
that operator's schema first (no kernel), which is all its Python parts need. LeRobot's dataset module
uses none of torchvision's compiled ops.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

CLIP_FRAMES, CLIP_STRIDE = 8, 4  # duetwm's default clip: 8 frames at 4 FPS on a 15 Hz clock


def _torchvision_importable() -> None:
    """Declare ``torchvision::nms`` when torchvision's compiled ops cannot load (a CUDA wheel beside a CPU
    torch), so that its pure-Python modules import; leaves a working torchvision alone."""
    spec = importlib.util.find_spec("torchvision")
    if spec is None or not spec.submodule_search_locations:
        return
    import torch

    libs = glob.glob(str(Path(spec.submodule_search_locations[0]) / "_C*.so"))
    try:
        for lib in libs:
            torch.ops.load_library(lib)
        if libs:
            return
    except OSError:
        pass
    torch.library.define("torchvision::nms", "(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")


def _as_np(x) -> np.ndarray:
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)


def _frames(item, key: str) -> np.ndarray:
    """LeRobot's camera tensor (``[C, H, W]`` or ``[T, C, H, W]`` float in [0, 1]) as uint8-scale HWC."""
    x = _as_np(item[key]).astype(np.float64) * 255
    return np.moveaxis(x, -3, -1).round()


def compare_meta(ref, ours, diffs: list[str]) -> None:
    if ref.meta.total_episodes != len(ours):
        diffs.append(f"episodes: lerobot {ref.meta.total_episodes}, duetwm {len(ours)}")
    total = sum(int(e["length"]) for e in ours.episodes)
    if ref.num_frames != total or ref.meta.total_frames != total:
        diffs.append(f"frames: lerobot {ref.num_frames} (info {ref.meta.total_frames}), duetwm {total}")
    if float(ref.fps) != ours.fps:
        diffs.append(f"fps: lerobot {ref.fps}, duetwm {ours.fps}")
    for key in (ours.side_key, ours.wrist_key):
        if key not in ref.meta.camera_keys:
            diffs.append(f"camera {key}: not a lerobot camera (lerobot cameras {ref.meta.camera_keys})")
    tasks = {t: int(i) for t, i in zip(ref.meta.tasks.index, ref.meta.tasks["task_index"])}
    ours_tasks = {t for e in ours.episodes for t in (e.get("tasks") or [])}
    if set(tasks) != ours_tasks or sorted(tasks.values()) != list(range(len(tasks))):
        diffs.append(f"task table: lerobot {tasks}, duetwm episodes' tasks {sorted(ours_tasks)}")
    if ref.meta.total_tasks != len(tasks):
        diffs.append(f"total_tasks {ref.meta.total_tasks}, task table has {len(tasks)}")


def compare_episode(ref, ours, e: int, rows: int, frame_tol: float, diffs: list[str]) -> None:
    ep = ours.episode(e)
    row = ref.meta.episodes[e]
    lo, hi = int(row["dataset_from_index"]), int(row["dataset_to_index"])
    if hi - lo != ep.length or int(row["length"]) != ep.length:
        diffs.append(f"episode {e}: length lerobot {hi - lo} (table {row['length']}), duetwm {ep.length}")
        return
    if list(row["tasks"]) != [ep.meta["task"]]:
        diffs.append(f"episode {e}: tasks lerobot {list(row['tasks'])}, duetwm {[ep.meta['task']]}")
    for key in (ours.side_key, ours.wrist_key):
        path, t0 = ours.video_path(e, key)
        theirs = ref.root / ref.meta.get_video_file_path(e, key)
        if Path(theirs) != path or float(row[f"videos/{key}/from_timestamp"]) != t0:
            diffs.append(
                f"episode {e} {key}: video lerobot {theirs}@{row[f'videos/{key}/from_timestamp']}, duetwm {path}@{t0}"
            )
    feats = ref.meta.features
    for r in np.linspace(0, ep.length - 1, rows).round().astype(int).tolist():
        item = ref[lo + r]
        where = f"episode {e} row {r}"
        for key, ft in feats.items():
            if key not in item:
                diffs.append(f"{where}: lerobot item has no {key!r}")
                continue
            got = tuple(_as_np(item[key]).shape)
            if ft["dtype"] in ("video", "image"):
                want = (ft["shape"][2], ft["shape"][0], ft["shape"][1])
            else:
                want = tuple(ft["shape"]) if tuple(ft["shape"]) != (1,) else ()
                if str(_as_np(item[key]).dtype) != ft["dtype"]:
                    diffs.append(f"{where} {key}: dtype lerobot {_as_np(item[key]).dtype}, info.json {ft['dtype']}")
            if got != want:
                diffs.append(f"{where} {key}: shape lerobot {got}, info.json {ft['shape']}")
        ints = {"episode_index": e, "frame_index": r, "index": lo + r}
        ints["task_index"] = ref.meta.get_task_index(ep.meta["task"])
        for key, want in ints.items():
            if int(item[key]) != want:
                diffs.append(f"{where}: {key} lerobot {int(item[key])}, duetwm {want}")
        if abs(float(item["timestamp"]) - r / ours.fps) > 1e-4:
            diffs.append(f"{where}: timestamp lerobot {float(item['timestamp'])}, duetwm row / fps {r / ours.fps}")
        if item["task"] != ep.meta["task"]:
            diffs.append(f"{where}: task lerobot {item['task']!r}, duetwm {ep.meta['task']!r}")
        state = _as_np(item[ours.state_key]).astype(np.float64)
        if not np.allclose(state, ep.states[r], atol=1e-6):
            diffs.append(f"{where}: state lerobot {state}, duetwm {ep.states[r]}")
        for view, key in (("side", ours.side_key), ("wrist", ours.wrist_key)):
            theirs, mine = _frames(item, key), ep.frames(view, [r])[0].astype(np.float64)
            err = float(np.abs(theirs - mine).mean()) if theirs.shape == mine.shape else float("inf")
            if err > frame_tol:
                diffs.append(f"{where} {view}: mean |frame difference| {err:.2f}, shapes {theirs.shape} {mine.shape}")


def compare_clips(ref_clip, ours, frame_tol: float, diffs: list[str]) -> None:
    """LeRobot's delta_timestamps loading of duetwm's clip rows: start, start + 4, ... start + 28."""
    span = (CLIP_FRAMES - 1) * CLIP_STRIDE
    for e in range(len(ours)):
        ep = ours.episode(e)
        lo = int(ref_clip.meta.episodes[e]["dataset_from_index"])
        for start in sorted({0, (ep.length - 1 - span) // 2, ep.length - 1 - span}):
            if start < 0:
                continue
            rows = list(range(start, start + span + 1, CLIP_STRIDE))
            item = ref_clip[lo + start]
            where = f"episode {e} clip at row {start}"
            states = _as_np(item[ours.state_key]).astype(np.float64)
            if not np.allclose(states, ep.states[rows], atol=1e-6):
                diffs.append(f"{where}: states differ (max {np.abs(states - ep.states[rows]).max():.2e})")
            for view, key in (("side", ours.side_key), ("wrist", ours.wrist_key)):
                if bool(_as_np(item[f"{key}_is_pad"]).any()):
                    diffs.append(f"{where} {view}: lerobot pads a clip that lies inside the episode")
                theirs, mine = _frames(item, key), ep.frames(view, rows).astype(np.float64)
                errs = np.abs(theirs - mine).mean(axis=(1, 2, 3)) if theirs.shape == mine.shape else [np.inf]
                if max(errs) > frame_tol:
                    diffs.append(f"{where} {view}: mean |frame difference| per frame {np.round(errs, 2).tolist()}")


def _stat_diffs(have: dict, want: dict, feats: dict, camera_tol: float, what: str, diffs: list[str]) -> None:
    for key, st in want.items():
        if key not in have:
            diffs.append(f"stats: no {key!r} in {what} (lerobot computes {sorted(st)})")
            continue
        if sorted(have[key]) != sorted(st):
            diffs.append(f"stats {key}: {what} has {sorted(have[key])}, lerobot computes {sorted(st)}")
        camera = feats[key]["dtype"] in ("video", "image")
        for name, v in st.items():
            if name not in have[key]:
                continue
            mine = np.asarray(have[key][name], dtype=np.float64)
            if mine.shape != np.shape(v):
                diffs.append(f"stats {key} {name}: shape {what} {mine.shape}, lerobot {np.shape(v)}")
                continue
            tol = 1e-4 * max(1.0, float(np.abs(v).max()))
            if name.startswith("q"):  # lerobot reads quantiles off a 5000-bin histogram of the range
                tol = 1e-3 * max(1e-9, float(np.max(np.asarray(st["max"]) - np.asarray(st["min"]))))
            if camera and camera_tol:  # lossy video: the extremes and the quantiles move most
                tol = max(tol, camera_tol * (4 if name in ("min", "max") else 2 if name.startswith("q") else 1))
            err = float(np.abs(mine - v).max())
            if err > tol:
                diffs.append(f"stats {key} {name}: {what} {mine.ravel()}, lerobot {np.ravel(v)} (|diff| {err:.3g})")


def compare_stats(ref, ours, stats_tol: float, diffs: list[str]) -> None:
    """``meta/stats.json`` against LeRobot's own statistics (``get_feature_stats``, ``aggregate_stats``) of the
    same data. Camera stats two ways: duetwm's writer computed them from the frames before encoding, so
    against LeRobot's of the decoded frames they agree to ``stats_tol``; and the decoded frames written again
    through duetwm's writer must give LeRobot's statistics of those very frames (exactly, up to LeRobot's
    histogram quantiles)."""
    from lerobot.datasets.compute_stats import aggregate_stats, get_feature_stats

    from duetwm.data.lerobot import LeRobotWriter

    feats, table = ref.meta.features, ref.hf_dataset.with_format("numpy")
    per_episode, decoded = [], []
    for e in range(len(ours)):
        row = ref.meta.episodes[e]
        lo, hi = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        ep, s = ours.episode(e), {}
        views = {"side": ep.frames("side", range(ep.length)), "wrist": ep.frames("wrist", range(ep.length))}
        decoded.append((ep, views))
        for key, ft in feats.items():
            if ft["dtype"] in ("video", "image"):
                # every frame (LeRobot's writer samples up to 100 an episode), as float: lerobot 0.4.4 passes
                # uint8 frames, whose squares overflow (its own image std comes out too small)
                frames = views["side" if key == ours.side_key else "wrist"].transpose(0, 3, 1, 2).astype(np.float64)
                st = get_feature_stats(frames, axis=(0, 2, 3), keepdims=True)
                s[key] = {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in st.items()}
            elif ft["dtype"] != "string":
                data = np.asarray(table[key][lo:hi])
                s[key] = get_feature_stats(data, axis=0, keepdims=data.ndim == 1)
        per_episode.append(s)
    want = aggregate_stats(per_episode)
    _stat_diffs(ref.meta.stats or {}, want, feats, stats_tol, "stats.json", diffs)
    cameras = (ours.side_key, ours.wrist_key)
    h, w = feats[ours.side_key]["shape"][:2]
    with tempfile.TemporaryDirectory() as tmp:
        with LeRobotWriter(tmp, fps=ours.fps, image_size=(h, w), camera_keys=cameras) as wr:
            for ep, views in decoded:
                wr.add_episode(views["side"], views["wrist"], ep.states, task=ep.meta["task"])
        again = json.loads((Path(tmp) / "meta" / "stats.json").read_text())
    _stat_diffs(again, {k: want[k] for k in cameras}, feats, 0.0, "duetwm's stats of the decoded frames", diffs)


def check_image_features(Reference, ours, episodes: int, diffs: list[str]) -> None:
    """Write the first ``episodes`` episodes with LeRobot's own writer, cameras as ``image`` features, and read
    them back with duetwm."""
    from duetwm.data.lerobot import LeRobotDataset

    feats = {}
    for key in (ours.side_key, ours.wrist_key):
        ft = ours.info["features"][key]
        feats[key] = {"dtype": "image", "shape": tuple(ft["shape"]), "names": ft["names"]}
    for key in (ours.state_key, "action"):
        ft = ours.info["features"][key]
        feats[key] = {"dtype": ft["dtype"], "shape": tuple(ft["shape"]), "names": ft["names"]}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "images"
        out = Reference.create("local/duet-images", fps=int(ours.fps), features=feats, root=root, use_videos=False)
        eps = [ours.episode(e) for e in range(min(episodes, len(ours)))]
        for ep in eps:
            side, wrist = ep.frames("side", range(ep.length)), ep.frames("wrist", range(ep.length))
            for r in range(ep.length):
                out.add_frame(
                    {
                        ours.side_key: side[r],
                        ours.wrist_key: wrist[r],
                        ours.state_key: ep.states[r].astype(np.float32),
                        "action": np.zeros(7, np.float32),
                        "task": ep.meta["task"],
                    }
                )
            out.save_episode()
        out.finalize()
        back = LeRobotDataset(root)
        if len(back) != len(eps):
            diffs.append(f"image features: lerobot wrote {len(eps)} episodes, duetwm reads {len(back)}")
        for e, ep in enumerate(eps[: len(back)]):
            mine, where = back.episode(e), f"image features: episode {e}"
            if mine.length != ep.length or mine.meta["task"] != ep.meta["task"]:
                diffs.append(
                    f"{where}: length/task {mine.length}/{mine.meta['task']!r}, wrote {ep.length}/{ep.meta['task']!r}"
                )
                continue
            if not np.allclose(mine.states, ep.states.astype(np.float32), atol=1e-6):
                diffs.append(f"{where}: states differ")
            for view in ("side", "wrist"):
                a, b = mine.frames(view, range(mine.length)), ep.frames(view, range(ep.length))
                if a.shape != b.shape or not np.array_equal(a, b):
                    diffs.append(f"{where} {view}: frames differ (lossless PNG)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="dataset folder written by duet collect")
    p.add_argument("--frame-tol", type=float, default=2.0, help="mean |difference| allowed per frame (0-255)")
    p.add_argument("--stats-tol", type=float, default=0.02, help="|difference| allowed in image stats (0-1)")
    p.add_argument("--rows", type=int, default=5, help="frames compared per episode (spread over it)")
    p.add_argument("--backend", choices=("torchcodec", "pyav"), default=None, help="lerobot's video decoder")
    p.add_argument("--images", type=int, nargs="?", const=2, default=0, help="also check image features (episodes)")
    args = p.parse_args()

    _torchvision_importable()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset as Reference

    from duetwm.data.lerobot import LeRobotDataset

    ours = LeRobotDataset(args.root)
    ref = Reference("local/duet-collect", root=args.root, video_backend=args.backend)
    deltas = [k * CLIP_STRIDE / ours.fps for k in range(CLIP_FRAMES)]
    clip_keys = (ours.side_key, ours.wrist_key, ours.state_key)
    ref_clip = Reference(
        "local/duet-collect",
        root=args.root,
        video_backend=args.backend,
        delta_timestamps=dict.fromkeys(clip_keys, deltas),
    )
    diffs: list[str] = []
    compare_meta(ref, ours, diffs)
    for e in range(min(ref.meta.total_episodes, len(ours))):
        compare_episode(ref, ours, e, args.rows, args.frame_tol, diffs)
    compare_clips(ref_clip, ours, args.frame_tol, diffs)
    compare_stats(ref, ours, args.stats_tol, diffs)
    if args.images:
        check_image_features(Reference, ours, args.images, diffs)
    backend = args.backend or "lerobot's default"
    print("\n".join(diffs) if diffs else f"no differences ({len(ours)} episodes, video backend: {backend})")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
