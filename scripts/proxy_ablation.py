"""Train model variants on a study's data and cache, and print their validation proxy side by side.

The proxy (error/copy and action/world per view, on held-out episodes) is the fast check before
planning: a variant whose prediction does not move with the action cannot be planned with.

    python scripts/proxy_ablation.py --study runs/study --config study-duet --steps 600 \\
        --variant 'normalised={}' \\
        --variant 'raw={"model": {"action_scale": null, "state_encoding": "raw"}}' --out runs/ablation

Each ``--variant NAME=JSON`` is a dict of config overrides applied on top of ``--config``; runs go to
``OUT/NAME`` (a finished run is reused) and the table is printed and written to ``OUT/proxy.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def merge(base: dict, over: dict) -> dict:
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            merge(base[k], v)
        else:
            base[k] = v
    return base


def main() -> None:
    from duetwm.config import load_config
    from duetwm.eval.study import model_config
    from duetwm.train.trainer import train

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--study", required=True, help="a `duet study` directory (its data/ and cache/ are used)")
    p.add_argument("--config", default="study-duet", help="model preset the variants start from")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--variant", action="append", required=True, metavar="NAME=JSON")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    study, out = Path(args.study), Path(args.out)
    rows = []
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
        rows.append((name, over or "{}", val, time.perf_counter() - t0))
    keys = ("side/error_over_copy", "side/action_over_world", "wrist/error_over_copy", "wrist/action_over_world")
    lines = [
        f"Variants of `{args.config}`, {args.steps} steps on `{study}` (held-out proxy):",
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
