"""Train model variants on a study's data and cache, and print their validation proxy side by side.

The proxy (error/copy and action/world per view, on held-out episodes) is the fast check before
planning: a variant whose prediction does not move with the action cannot be planned with.

    python scripts/proxy_ablation.py --study runs/study --config study-duet --steps 600 \\
        --variant 'normalised={}' \\
        --variant 'raw={"model": {"action_scale": null, "state_encoding": "raw"}}' --out runs/ablation

Each ``--variant NAME=JSON`` is a dict of config overrides applied on top of ``--config``; runs go to
``OUT/NAME`` (a finished run is reused) and the table is printed and written to ``OUT/proxy.md``.

A variant that holds out more episodes (``{"data": {"val_fraction": 0.55}}`` trains on about half the
data) validates on other clips than the preset. ``--score-val-fraction 0.1`` scores every variant's final
model again on the held-out clips of that fraction, which every larger fraction also holds out (episodes go
to validation by a hash threshold), so the rows compare on the same clips.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def held_out_proxy(run: Path, val_fraction: float, cache: Path) -> dict:
    """The validation metrics of ``run``'s final model on the held-out clips of ``data.val_fraction``."""
    from dataclasses import replace

    from duetwm.train import dist
    from duetwm.train.batches import CachedClips, build_clip_datasets, val_indices
    from duetwm.train.cache import FeatureCache
    from duetwm.train.checkpoint import load_world_model
    from duetwm.train.trainer import val_rollout_steps, validate

    model, cfg = load_world_model(run, with_encoder=False)
    cfg = replace(cfg, data=replace(cfg.data, val_fraction=val_fraction))
    _, val_ds, _ = build_clip_datasets(cfg, image_size=cfg.encoder.image_size, load_images=False)
    val_ds = CachedClips(val_ds, FeatureCache(cache), cfg.model.views)
    idx = val_indices(val_ds, cfg.train.val_clips, cfg.train.seed)
    return validate(
        model,
        val_ds,
        idx,
        encoder=None,
        env=dist.setup("cpu"),
        micro_batch=cfg.train.batch_size,
        rollout_steps=val_rollout_steps(cfg),
        amp=cfg.train.amp,
    )


def main() -> None:
    from duetwm.config import load_config, merge
    from duetwm.eval.study import model_config
    from duetwm.train.trainer import train

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", required=True, help="a `duet study` directory (its data/ and cache/ are used)")
    p.add_argument("--config", default="study-duet", help="model preset the variants start from")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--variant", action="append", required=True, metavar="NAME=JSON")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--score-val-fraction",
        type=float,
        default=None,
        metavar="F",
        help="score every variant again on the held-out clips of data.val_fraction=F (the same clips for all)",
    )
    args = p.parse_args()
    study, out = Path(args.study), Path(args.out)
    rows, clips = [], []
    for spec in args.variant:
        name, _, over = spec.partition("=")
        base = model_config(args.config, study / "data", args.steps).to_dict()
        cfg = load_config(merge(base, json.loads(over or "{}")))
        run = out / name
        t0 = time.perf_counter()
        summary_path = run / "summary.json"
        if summary_path.is_file() and json.loads(summary_path.read_text()).get("steps") == args.steps:
            s = json.loads(summary_path.read_text())
        else:
            s = train(cfg, run, cache_dir=study / "cache", device="cpu", progress=False)
        val = s["val"]
        if args.score_val_fraction is not None:
            val = held_out_proxy(run, args.score_val_fraction, study / "cache")
        rows.append((name, over or "{}", val, time.perf_counter() - t0))
        clips.append((name, s["train_clips"]))
    keys = ("side/error_over_copy", "side/action_over_world", "wrist/error_over_copy", "wrist/action_over_world")
    on = (
        "" if args.score_val_fraction is None else f", every row on the clips of val_fraction {args.score_val_fraction}"
    )
    trained = ", ".join(f"{n} {c}" for n, c in clips)
    lines = [
        f"Variants of `{args.config}`, {args.steps} steps on `{study}` (held-out proxy{on}; train clips: {trained}):",
        "",
        "| variant | overrides | val loss | " + " | ".join(keys) + " |",
        "|:--|:--|:-:|" + ":-:|" * len(keys),
    ]
    for name, over, val, _ in rows:
        cells = [f"{val[k]:.3f}" if k in val else "--" for k in keys]
        lines.append(f"| {name} | `{over}` | {val['loss']:.4f} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "proxy.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
