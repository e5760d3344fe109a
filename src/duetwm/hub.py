"""Trained world models to the Hugging Face Hub: ``duet push RUN --repo user/repo``, through ``huggingface_hub``.

A pushed repo is a checkpoint directory (``duetwm.train.checkpoint``) plus what a reader of the hub page
needs::

    model.safetensors   the trainable world-model weights (the frozen encoder is not stored)
    config.yaml         the full experiment config (rebuilds the model; names the encoder)
    meta.json           step, encoder fingerprint / width / patch grid
    duetwm.json         duetwm version, encoder name / checkpoint / revision, training summary, eval metrics
    README.md           the model card: citation, training data, metrics, the command that plans with it

``duetwm.load_world_model("user/repo")`` (``duetwm.train.checkpoint.load_world_model``) plans with it again.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from duetwm.config import add_command
from duetwm.core import HUB_ID
from duetwm.errors import ConfigError

CITATION = """@misc{nilavadi2025duetdino,
  title  = {{DUET-DINO}: Simultaneous Cross-View World Modeling for Latent Planning in Robot Manipulation},
  author = {Nilavadi, Nisarga and R{\\"o}mer, Ralf and Reuss, Moritz and Krawez, Michael and J{\\"u}lg, Tobias and
            Schoellig, Angela P. and Lioutikov, Rudolf and Burgard, Wolfram},
  year   = {2025}
}"""


# ------------------------------------------------------------------------------------------------ push
def _eval_metrics(eval_dirs: list[Path], entry: str) -> list[dict]:
    """This run's rows of ``duet eval`` results (``results.json`` of each directory), by suite."""
    rows = []
    for d in eval_dirs:
        f = Path(d) / "results.json"
        try:
            res = json.loads(f.read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"--eval {d}: cannot read {f} ({e})") from None
        entries = res.get("entries", {})
        if entry not in entries:
            raise ConfigError(f"--eval {d}: no entry {entry!r} in {f} (entries: {sorted(entries)})")
        tasks = res.get("tasks", [])
        title = f"{Path(d).name} ({len(tasks)} tasks: {', '.join(tasks[:3])}{', ...' if len(tasks) > 3 else ''})"
        rows.append({"results": str(d), "title": title, **entries[entry]["overall"]})
    return rows


def _model_card(repo_id: str, cfg, meta: dict, summary: dict, metrics: list[dict]) -> str:
    enc = cfg.encoder
    encoder = enc.name if enc.name == "efficientnet-lite0" else f"{enc.name} `{enc.path or 'default'}`"
    if enc.revision:
        encoder += f" at revision `{enc.revision}`"
    data = "\n".join(f"- `{s.format}` dataset `{s.root}` (weight {s.weight})" for s in cfg.data.sources) or "- (none)"
    lines = [
        "---",
        "library_name: duetwm",
        "tags: [robotics, world-model, latent-planning, duetwm]",
        "license: apache-2.0",
        "---",
        f"# {repo_id}",
        "",
        f"A `{cfg.model.variant}` latent world model ({', '.join(cfg.model.views)} views) trained with "
        f"[duetwm](https://pypi.org/project/duetwm/) on frozen {encoder} features "
        f"({enc.image_size} px, patch grid {meta['patch_grid']}, width {meta['enc_dim']}).",
        "",
        "## Plan with it",
        "",
        "```bash",
        f"duet eval --checkpoint {repo_id} --suite reach --runs 1 --out results/reach   # simulated reach suite",
        f"duet serve --checkpoint {repo_id} --goal goals/   # openpi websocket policy server (goal side.png + wrist.png)",
        "```",
        "",
        "```python",
        "import duetwm",
        f'model, cfg = duetwm.load_world_model("{repo_id}")',
        "```",
        "",
        "## Training data",
        "",
        data,
        "",
        f"{cfg.data.frames}-frame clips at {cfg.data.fps:g} FPS; trained for {summary.get('steps', meta.get('step'))} "
        f"steps (batch {cfg.train.batch_size}, lr {cfg.train.lr:g})"
        + (f", final validation loss {summary['val']['loss']:.4f}" if summary.get("val", {}).get("loss") else "")
        + ".",
        "",
        "## Evaluation",
        "",
    ]
    if metrics:
        lines += [
            "`duet eval` in the simulated benchmark (success rate with its 95% Wilson interval; final position"
            " and orientation errors):",
            "",
            "| results | runs | success rate | FPE (cm) | FAE (deg) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for m in metrics:
            lines.append(
                f"| {m['title']} | {m['runs']} | {m['sr']:.1f}% [{m['sr_lo']:.0f}, {m['sr_hi']:.0f}] | "
                f"{m['fpe_mean']:.1f} | {m['fae_mean']:.1f} |"
            )
    else:
        lines.append("No `duet eval` results were pushed with this model.")
    lines += ["", "## Citation", "", "```bibtex", CITATION, "```", ""]
    return "\n".join(lines)


def export_run(
    run: str | Path, out: str | Path, repo_id: str, eval_dirs: list[Path] = (), eval_name: str | None = None
) -> Path:
    """Write the folder that ``duet push`` uploads: the run's newest checkpoint, ``duetwm.json`` and the card."""
    import duetwm
    from duetwm.core import atomic_path, write_json, write_text
    from duetwm.train.checkpoint import PORTABLE_FILES, read_checkpoint

    ck = read_checkpoint(run, with_state=False)
    cfg, meta = ck["config"], ck["meta"]
    summary_path = Path(run) / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    metrics = _eval_metrics(list(eval_dirs), eval_name or cfg.name)
    out = Path(out)
    with atomic_path(out, directory=True) as tmp:
        for name in PORTABLE_FILES:
            shutil.copy2(ck["dir"] / name, tmp / name)
        enc = cfg.encoder
        write_json(
            tmp / "duetwm.json",
            {
                "duetwm_version": duetwm.__version__,
                "encoder": {
                    "name": enc.name,
                    "path": enc.path,
                    "revision": enc.revision,
                    "image_size": enc.image_size,
                    "fingerprint": meta["encoder_fingerprint"],
                },
                "step": meta.get("step"),
                "train_summary": {k: summary[k] for k in ("steps", "train", "val", "wall_s") if k in summary},
                "eval": metrics,
            },
        )
        write_text(tmp / "README.md", _model_card(repo_id, cfg, meta, summary, metrics))
    return out


def push_run(
    run, repo_id: str, *, eval_dirs=(), eval_name: str | None = None, revision: str | None = None, private=False
) -> str:
    """Export ``run`` and upload it to hub model repo ``repo_id`` (created if missing); returns the commit URL."""
    import tempfile

    from huggingface_hub import HfApi

    api = HfApi()
    with tempfile.TemporaryDirectory() as tmp:
        folder = export_run(run, Path(tmp) / "repo", repo_id, eval_dirs, eval_name)
        api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
        if revision:
            api.create_branch(repo_id, branch=revision, exist_ok=True)
        info = api.upload_folder(
            repo_id=repo_id, folder_path=folder, revision=revision, commit_message=f"duet push {Path(run).name}"
        )
    return str(info)


def add_parser(subparsers) -> None:
    p = add_command(
        subparsers,
        "push",
        _push_main,
        help="upload a trained world model to the Hugging Face Hub (weights, config, model card)",
        description="Upload RUN's newest checkpoint as safetensors with its config, encoder, training data, "
        "`duet eval` metrics and a model card to the hub model repo --repo (log in first: `hf auth login`). "
        "With --out, write the folder only, without uploading.",
    )
    p.add_argument("run", metavar="RUN", help="training run directory or checkpoint directory")
    p.add_argument("--repo", required=True, metavar="USER/REPO", help="hub model repo id")
    p.add_argument(
        "--eval", action="append", default=[], metavar="RESULTS_DIR", help="duet eval --out directory (repeatable)"
    )
    p.add_argument("--name", default=None, help="the run's row name in the eval results (default: its config name)")
    p.add_argument("--revision", default=None, help="branch to push to (created if missing; default main)")
    p.add_argument("--private", action="store_true", help="create the repo private")
    p.add_argument("--out", default=None, metavar="DIR", help="write the repo folder here instead of uploading")


def _push_main(args: argparse.Namespace) -> int:
    if not HUB_ID.match(args.repo):
        raise ConfigError(f"--repo {args.repo!r}: expected a hub repo id USER/REPO")
    evals = [Path(d) for d in args.eval]
    if args.out:
        out = export_run(args.run, args.out, args.repo, evals, args.name)
        print(f"wrote {out} ({', '.join(sorted(p.name for p in out.iterdir()))})")
    else:
        url = push_run(
            args.run, args.repo, eval_dirs=evals, eval_name=args.name, revision=args.revision, private=args.private
        )
        print(url)
    return 0
