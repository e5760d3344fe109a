"""``duet analyze latents|patches``: the paper's embedding analyses on your encoders, models and episodes."""

from __future__ import annotations

import argparse
import json

from duetwm.config import add_command
from duetwm.errors import DataError

EPISODE_HELP = (
    "a clip .npz written by `duet data clip`, an episode path the data module reads (DROID raw "
    "folder, RoboArena npz), SOURCE#N for episode N of a dataset [FORMAT:]PATH such as lerobot:data/sim#0 "
    "(numbered as `duet data inspect` does), or INDEX.parquet#N for the N-th usable episode of a `duet data index` file"
)
ENCODER_HELP = (
    "frozen encoder NAME[@SIZE][=PATH], e.g. dinov3, vjepa2@256=/ckpt/vjepa2, efficientnet-lite0@128 "
    "(repeatable; default: the checkpoints' encoders, or efficientnet-lite0 without checkpoints)"
)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--checkpoint",
        action="extend",
        nargs="+",
        default=[],
        metavar="RUN",
        help="world-model run directory or checkpoint file (repeatable)",
    )
    p.add_argument("--encoder", action="extend", nargs="+", default=[], metavar="SPEC", help=ENCODER_HELP)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--fps",
        type=float,
        default=4.0,
        help="sampling rate on the episode's control clock (default 4; clips are used as they are)",
    )
    p.add_argument("--format", default=None, help="dataset format if it cannot be guessed from the path")
    p.add_argument("--side-camera", default="right", help="which exterior camera is the side view (default right)")
    p.add_argument(
        "--context",
        type=int,
        default=1,
        help="history frames each prediction sees (1 = from frame t alone, as when planning)",
    )
    p.add_argument(
        "--raw-features",
        action="store_true",
        help="compare raw encoder features instead of layer-normalised ones (encoder rows only)",
    )
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print the result summary as JSON")


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers, "analyze", help="embedding analyses: latent-change curves, patch-wise L1 maps", description=__doc__
    )
    sub = p.add_subparsers(dest="analysis", metavar="ANALYSIS")
    sub.required = True

    lat = add_command(
        sub,
        "latents",
        run_latents_cmd,
        help="mean L1 latent change per action step: encoders vs. predictors",
        description="Per view: L1 between consecutive encoded feature maps (frozen encoders) and "
        "between encoded inputs and predicted next features (world models); "
        "aggregated over episodes. Writes latents.{png,pdf,json,csv}.",
    )
    lat.add_argument(
        "--episode",
        action="extend",
        nargs="+",
        required=True,
        metavar="PATH_OR_INDEX",
        help=EPISODE_HELP + " (repeatable: curves are aggregated)",
    )
    _common(lat)

    pat = add_command(
        sub,
        "patches",
        run_patches_cmd,
        help="patch-wise L1 distance maps from a reference patch",
        description="L1 distance of a reference patch at t to every patch at t, t+1 and the "
        "predicted t+1. Writes patches.{png,pdf,npz,json}.",
    )
    pat.add_argument("--episode", required=True, metavar="PATH_OR_INDEX", help=EPISODE_HELP)
    pat.add_argument("--t", type=int, required=True, help="sampled frame index of the reference (needs t+1)")
    pat.add_argument("--view", default="wrist", help="side or wrist (default wrist)")
    where = pat.add_mutually_exclusive_group(required=True)
    where.add_argument("--patch", metavar="ROW,COL", help="reference patch in each encoder's grid")
    where.add_argument("--pixel", metavar="X,Y", help="reference pixel of the original frame (mapped to each grid)")
    _common(pat)


def _pair(text: str, flag: str, cast) -> tuple:
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return cast(parts[0]), cast(parts[1])
    except ValueError:
        raise DataError(f"{flag} {text!r}: expected two comma-separated numbers like 3,7") from None


def _sources(args):
    from duetwm.analysis.sources import FeatureSource, checkpoint_sources, encoder_sources, unique_encoder_labels

    predictors = checkpoint_sources(args.checkpoint, device=args.device)
    specs = list(args.encoder) or ([] if predictors else ["efficientnet-lite0"])
    encoders = encoder_sources(specs, device=args.device)
    seen = {s.encoder.fingerprint() for s in encoders}
    for p in predictors:  # the checkpoints' encoders join the frozen-encoder column
        if p.encoder.fingerprint() not in seen:
            seen.add(p.encoder.fingerprint())
            encoders.append(FeatureSource(label=p.encoder_label, encoder=p.encoder))
    unique_encoder_labels(encoders, predictors)
    return encoders, predictors


def run_latents_cmd(args) -> int:
    from duetwm.analysis.episodes import load_episode
    from duetwm.analysis.latents import run_latents

    if args.context < 1:
        raise DataError(f"--context {args.context}: must be >= 1")
    episodes = [load_episode(e, fps=args.fps, fmt=args.format, side_camera=args.side_camera) for e in args.episode]
    encoders, predictors = _sources(args)
    res = run_latents(
        episodes,
        encoders,
        predictors,
        args.out,
        normalize=not args.raw_features,
        context=args.context,
        device=args.device,
    )
    if args.json:
        print(json.dumps({k: res[k] for k in ("episodes", "encoders", "predictors", "files")}))
        return 0
    print(f"{len(episodes)} episode(s), {sum(e.length for e in episodes)} frames")
    for label, e in res["encoders"].items():
        means = {v: sum(c["mean"]) / max(1, len(c["mean"])) for v, c in e["curves"].items()}
        print(f"  encoder {label:24s} " + "  ".join(f"{v} {m:.4f}" for v, m in means.items()))
    for label, p in res["predictors"].items():
        for v in p["views"]:
            gt, pr = p["gt"][v]["mean"], p["pred"][v]["mean"]
            print(f"  model   {label:24s} {v}: encoded {sum(gt) / len(gt):.4f}  predicted {sum(pr) / len(pr):.4f}")
    print("wrote " + ", ".join(res["files"]))
    return 0


def run_patches_cmd(args) -> int:
    from duetwm.analysis.episodes import check_view, load_episode
    from duetwm.analysis.patches import check_time, run_patches

    check_view(args.view)
    patch = _pair(args.patch, "--patch", int) if args.patch else None
    pixel = _pair(args.pixel, "--pixel", float) if args.pixel else None
    ep = load_episode(args.episode, fps=args.fps, fmt=args.format, side_camera=args.side_camera)
    check_time(args.t, ep)  # before loading any model
    encoders, predictors = _sources(args)
    # encoders that a checkpoint already covers appear once, as the checkpoint's row (with its prediction)
    covered = {p.encoder.fingerprint() for p in predictors}
    sources = [e for e in encoders if e.encoder.fingerprint() not in covered or args.encoder] + predictors
    res = run_patches(
        ep,
        args.t,
        args.view,
        sources,
        args.out,
        patch=patch,
        pixel=pixel,
        normalize=not args.raw_features,
        context=args.context,
        device=args.device,
    )
    if args.json:
        print(json.dumps(res))
        return 0
    for s in res["sources"]:
        parts = "  ".join(
            f"{k}: mean {m['mean']:.4f} min-elsewhere at {m['argmin_excluding_patch']}" for k, m in s["maps"].items()
        )
        print(f"  {s['label']:24s} grid {s['grid'][0]}x{s['grid'][1]} patch {tuple(s['patch'])}  {parts}")
    print("wrote " + ", ".join(res["files"]))
    return 0
