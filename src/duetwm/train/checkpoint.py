"""Checkpoints: atomic, resumable, loadable for planning with one call.

Layout of a run directory::

    RUN_DIR/config.yaml, metrics.jsonl, summary.json, tb/        (logs, written by rank 0)
    RUN_DIR/checkpoints/step_00005000/
        model.safetensors   trainable world-model weights (the frozen encoder is not stored)
        state.pt            optimiser, LR scheduler, data-sampler state, counters
        config.yaml         the full experiment config: the checkpoint rebuilds its model on its own
        meta.json           step, encoder fingerprint / dim / patch grid; written last

A checkpoint is written into a hidden temporary directory and renamed into place (``duetwm.core.atomic_path``), so a
kill during a save leaves the previous checkpoints untouched and the half-written one invisible.
Only directories named ``step_*`` that contain ``meta.json`` count as checkpoints.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import torch
import yaml

from duetwm.core import HUB_ID, atomic_path
from duetwm.errors import CheckpointError, ConfigError, DuetError

CKPT_SUBDIR = "checkpoints"
PORTABLE_FILES = ("model.safetensors", "config.yaml", "meta.json")  # what planning needs (state.pt resumes)
_STEP_RE = re.compile(r"^step_(\d{8})$")


def _torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` (a module-level seam so tests can simulate a crash in the middle of a save)."""
    torch.save(obj, path)


# -------------------------------------------------------------------------------------- save / find
def trainable_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The world model's weights without any frozen encoder attached to it (``encoder.*``)."""
    return {
        k: v.detach().to("cpu").clone().contiguous()
        for k, v in model.state_dict().items()
        if not k.startswith("encoder.")
    }


def save_checkpoint(
    run_dir: str | Path,
    step: int,
    *,
    model_state: dict[str, torch.Tensor],
    state: dict,
    config_yaml: str,
    meta: dict,
    keep_last: int = 3,
) -> Path:
    """Write checkpoint ``step`` atomically, then delete all but the newest ``keep_last``."""
    from safetensors.torch import save_file

    ckpt_root = Path(run_dir) / CKPT_SUBDIR
    ckpt_root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:08d}"
    final = ckpt_root / name
    with atomic_path(final, directory=True) as tmp:  # re-saving a step (after a resume) swaps it
        save_file(model_state, str(tmp / "model.safetensors"), metadata={"step": str(step)})
        _torch_save(state, tmp / "state.pt")
        (tmp / "config.yaml").write_text(config_yaml)
        (tmp / "meta.json").write_text(json.dumps({"step": step, **meta}, indent=2) + "\n")
    for stale in list_checkpoints(run_dir)[:-keep_last]:
        shutil.rmtree(stale, ignore_errors=True)
    return final


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints of a run, oldest first."""
    root = Path(run_dir) / CKPT_SUBDIR
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and _STEP_RE.match(p.name) and (p / "meta.json").is_file()]
    return sorted(found, key=lambda p: int(_STEP_RE.match(p.name).group(1)))


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1] if ckpts else None


def split_revision(source: str, revision: str | None = None) -> tuple[str, str | None]:
    """``"user/repo@v1"`` -> ``("user/repo", "v1")``; an explicit ``revision`` wins."""
    if revision is None and "@" in source and not Path(source).exists():
        source, _, revision = source.rpartition("@")
    return source, revision


def resolve_run(source: str | Path, revision: str | None = None, cache_dir: str | Path | None = None) -> Path:
    """A local run / checkpoint directory, or the cached snapshot of hub model repo ``source`` (``duet push``
    uploads one; downloaded through the Hugging Face cache unless ``HF_HUB_OFFLINE=1``)."""
    source, revision = split_revision(str(source), revision)
    if Path(source).exists():
        if revision is not None:
            raise ConfigError(f"{source}: a local run has no revisions (revision {revision!r})")
        return Path(source)
    if not HUB_ID.match(source):
        raise CheckpointError(f"{source}: no such run directory or checkpoint (nor a hub id user/repo)")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError, RepositoryNotFoundError

    try:
        path = snapshot_download(
            source, revision=revision, cache_dir=cache_dir, allow_patterns=[*PORTABLE_FILES, "*.json"]
        )
    except LocalEntryNotFoundError as e:
        raise CheckpointError(
            f"{source}: not a local run, and hub repo {source!r}"
            f"{'@' + revision if revision else ''} is not in the Hugging Face cache "
            f"(offline: HF_HUB_OFFLINE=1, or no network): {e}"
        ) from None
    except (RepositoryNotFoundError, HfHubHTTPError) as e:
        raise CheckpointError(f"{source}: cannot download hub repo {source!r} ({e})") from None
    return Path(path)


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory, given itself or a run directory (its newest checkpoint), or a hub model repo
    id ``user/repo[@revision]`` that is not a local path (its cached snapshot, :func:`resolve_run`)."""
    p = Path(path)
    if not p.exists() and HUB_ID.match(split_revision(str(path))[0]):
        p = resolve_run(str(path))
    if (p / "meta.json").is_file() and (p / "model.safetensors").is_file():
        return p
    if p.is_dir():
        latest = latest_checkpoint(p)
        if latest is not None:
            return latest
        raise CheckpointError(f"{p}: no complete checkpoint (expected {p / CKPT_SUBDIR}/step_*/meta.json)")
    raise CheckpointError(f"{p}: no such run directory or checkpoint")


def read_checkpoint(path: str | Path, *, with_state: bool = True, device: str | torch.device = "cpu") -> dict:
    """Load a checkpoint's parts: ``{"dir", "meta", "config" (Config), "model" (tensors), "state"}``."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from duetwm.config import load_config

    ckpt = resolve_checkpoint(path)
    try:
        meta = json.loads((ckpt / "meta.json").read_text())
        cfg_dict = yaml.safe_load((ckpt / "config.yaml").read_text())
    except (OSError, ValueError, yaml.YAMLError) as e:
        raise CheckpointError(f"{ckpt}: unreadable meta.json/config.yaml: {e}") from None
    need = ("encoder_fingerprint", "enc_dim", "patch_grid")
    if not isinstance(meta, dict) or any(k not in meta for k in need):
        raise CheckpointError(f"{ckpt}/meta.json must be an object with keys {list(need)}")
    try:
        cfg = load_config(cfg_dict)
    except DuetError as e:
        raise CheckpointError(f"{ckpt}/config.yaml does not load with this version of duetwm: {e}") from None
    try:
        weights = load_file(str(ckpt / "model.safetensors"), device=str(device))
    except (SafetensorError, OSError, RuntimeError) as e:
        raise CheckpointError(f"{ckpt}/model.safetensors is corrupt or unreadable: {e}") from None
    out = {"dir": ckpt, "meta": meta, "config": cfg, "model": weights, "state": None}
    if with_state:
        try:
            out["state"] = torch.load(ckpt / "state.pt", map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises many types for truncated/corrupt pickles
            raise CheckpointError(f"{ckpt}/state.pt is corrupt or unreadable: {e}") from None
    return out


def load_model_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], where: str | Path) -> None:
    """``load_state_dict`` that allows only a frozen encoder's keys to be absent, naming any other mismatch."""
    try:
        missing, unexpected = model.load_state_dict(weights, strict=False)
    except RuntimeError as e:  # shape mismatches
        raise CheckpointError(f"{where}: weights do not fit the model built from its config: {e}") from None
    missing = [k for k in missing if not k.startswith("encoder.")]
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: weights do not match the model built from its config "
            f"(missing {missing[:5]}, unexpected {list(unexpected)[:5]})"
        )


def resume(
    run_dir: str | Path, *, model: torch.nn.Module, optimizer, scheduler, sampler, model_cfg, accepted_fingerprints
) -> dict:
    """Continue from the newest checkpoint of ``run_dir``: restore the weights, optimiser, LR scheduler and
    data sampler in place (the loop draws from no global generator, so there is no RNG state to restore).

    Refuses (:class:`CheckpointError`) a checkpoint trained on another encoder (``accepted_fingerprints``:
    the encoder's fingerprints, :meth:`FrozenEncoder.accepted_fingerprints`) or model config. Returns
    the loop counters ``{"step", "flops_done", "nonfinite_total", "resumed_from"}`` (a fresh start:
    zeros and ``None``, when the run has no checkpoint yet).
    """
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        return {"step": 0, "flops_done": 0.0, "nonfinite_total": 0, "resumed_from": None}
    ck = read_checkpoint(ckpt, with_state=True, device="cpu")
    if ck["meta"].get("encoder_fingerprint") not in accepted_fingerprints:
        raise CheckpointError(
            f"cannot resume from {ckpt}: trained with encoder "
            f"{ck['meta'].get('encoder_fingerprint')!r}, the config gives {accepted_fingerprints[0]!r}"
        )
    if ck["config"].model != model_cfg:
        a, b = ck["config"].model.__dict__, model_cfg.__dict__
        diff = [f"model.{k} (checkpoint {a[k]!r}, config {b[k]!r})" for k in a if a[k] != b[k]]
        raise CheckpointError(f"cannot resume from {ckpt}: the model config changed: {', '.join(diff)}")
    load_model_weights(model, ck["model"], ckpt / "model.safetensors")
    state = ck["state"]
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    sampler.check_state(state["sampler"])
    return {
        "step": int(state["step"]),
        "flops_done": float(state["flops_done"]),
        "nonfinite_total": int(state["nonfinite_total"]),
        "resumed_from": str(ckpt),
    }


# --------------------------------------------------------------------------------------- planning
def load_world_model(
    run_dir_or_checkpoint: str | Path,
    device: str | torch.device = "cpu",
    with_encoder: bool = True,
    *,
    revision: str | None = None,
    cache_dir: str | Path | None = None,
):
    """Rebuild a trained world model from its run directory (newest checkpoint), a checkpoint directory or
    a hub model repo id ``user/repo`` (at ``revision``, through the Hugging Face cache ``cache_dir``).

    Returns ``(model, cfg)``: the model in ``eval()`` mode on ``device`` and the experiment config that
    travelled inside the checkpoint. With ``with_encoder`` the frozen encoder named by the config is
    built too (``model.encode(images)`` then works) and must have the fingerprint the model was trained
    with, else :class:`CheckpointError`.
    """
    from duetwm.encoders.build import build_encoder
    from duetwm.models.world_model import build_world_model

    ck = read_checkpoint(resolve_run(run_dir_or_checkpoint, revision, cache_dir), with_state=False, device="cpu")
    cfg, meta = ck["config"], ck["meta"]
    encoder = None
    if with_encoder:
        encoder = build_encoder(cfg.encoder, device=device)
        if not encoder.fingerprint_matches(meta["encoder_fingerprint"]):
            raise CheckpointError(
                f"{ck['dir']}: the encoder built from its config has fingerprint "
                f"{encoder.fingerprint()!r}, the model was trained on {meta['encoder_fingerprint']!r}"
            )
    model = build_world_model(
        cfg.model, enc_dim=int(meta["enc_dim"]), patch_grid=tuple(meta["patch_grid"]), encoder=encoder
    )
    load_model_weights(model, ck["model"], ck["dir"] / "model.safetensors")
    model.to(device).eval()
    return model, cfg
