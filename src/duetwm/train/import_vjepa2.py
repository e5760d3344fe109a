"""``duet import vjepa2-ac CHECKPOINT.pt --out RUN``: Meta's V-JEPA 2-AC as a run directory.

The official file holds ``{"encoder": state_dict, "predictor": state_dict}``. The run directory written
here is an ordinary one (``RUN/config.yaml``, ``RUN/checkpoints/step_00000000/...``), so ``duet eval
--checkpoint RUN`` and ``duet serve --checkpoint RUN`` plan with it as the single-view V-JEPA 2-AC*
entry, and ``load_world_model(RUN)`` rebuilds it.

Conventions kept from V-JEPA 2-AC (facts §2): one view, the *left* exterior camera (``data.side_camera:
left`` on its DROID source; our single view is called ``side``); raw 7-D end-effector actions whose rotation part is the
relative rotation ``R_{t+1} R_t^T`` as Euler "xyz" (``duetwm.geometry``'s convention) and raw 7-D states;
256 px images; layer-normalised encoder features and predictions (its ``normalize_reps``); the
official RoPE layout (``model.rope: vjepa2``).

The encoder is the V-JEPA 2 ViT-g/16 of ``duetwm.encoders.hf`` (Hugging Face ``VJEPA2Model``), loaded
from ``--encoder-path`` (default ``facebook/vjepa2-vitg-fpc64-256``), not from the file's ``encoder``
weights: V-JEPA 2-AC trains its predictor on the frozen pretrained ViT-g, so those weights are the
same network, and the transformers port is the encoder this project already runs, checks and
fingerprints; translating the official ViT keys into it would add a second copy of a 1B-parameter
model to every run directory. The file's ``encoder`` tensors are checked for the width the predictor
expects, and their count and parameter total are recorded in ``meta.json`` (``source``).
"""

from __future__ import annotations

from pathlib import Path

from duetwm.config import add_command
from duetwm.core import file_sha256
from duetwm.errors import CheckpointError

DEFAULT_ENCODER = "facebook/vjepa2-vitg-fpc64-256"
IMAGE_SIZE = 256


def read_official_checkpoint(path: str | Path) -> tuple[dict, dict]:
    """``(encoder_state_dict, predictor_state_dict)`` of an official V-JEPA 2-AC file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such V-JEPA 2-AC checkpoint file")
    try:
        import torch  # here, not at the top: `duet --help` stays torch-free

        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated/corrupt pickles
        raise CheckpointError(f"{path}: not a readable torch checkpoint: {e}") from None
    if not isinstance(ck, dict) or "predictor" not in ck:
        keys = sorted(ck) if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"{path}: expected {{'encoder': ..., 'predictor': ...}}, got keys {keys}")
    enc, pred = ck.get("encoder") or {}, ck["predictor"]
    if not isinstance(pred, dict) or not isinstance(enc, dict):
        raise CheckpointError(f"{path}: 'encoder' and 'predictor' must be state dicts")
    return enc, pred


def _encoder_width(enc_sd: dict) -> int | None:
    """The official ViT's width, from its patch embedding (``patch_embed.proj.weight [D, 3, t, p, p]``)."""
    from duetwm.models.vjepa2_ac import strip_prefixes

    w = strip_prefixes(enc_sd).get("patch_embed.proj.weight")
    return int(w.shape[0]) if w is not None else None


def init_heads_from_vjepa2_ac(model, checkpoint: str | Path) -> None:
    """Copy the official predictor of ``checkpoint`` into every predictor head of ``model`` (fine-tuning).

    Each head must have the official layout (``model.rope: vjepa2``, raw 7-D states, the predictor's sizes
    and encoder width); a mismatch is a :class:`CheckpointError` naming the tensor.
    """
    _, pred_sd = read_official_checkpoint(checkpoint)
    from duetwm.models.vjepa2_ac import load_into

    for view in model.views:
        try:
            load_into(model.predictors[view], pred_sd)
        except CheckpointError as e:
            raise CheckpointError(f"train.init_heads_from {str(checkpoint)!r}, head {view!r}: {e}") from None


def import_vjepa2_ac(
    checkpoint: str | Path,
    out: str | Path,
    *,
    encoder_path: str | None = None,
    name: str = "vjepa2-ac",
    heads: int | None = None,
    force: bool = False,
) -> Path:
    """Write the run directory ``out`` for the official checkpoint file; returns its checkpoint directory."""
    import torch

    from duetwm.config import Config
    from duetwm.data.config import DataConfig, SourceConfig
    from duetwm.encoders.build import build_encoder
    from duetwm.encoders.config import EncoderConfig
    from duetwm.models.vjepa2_ac import load_into, vjepa2_ac_model_config
    from duetwm.models.world_model import build_world_model
    from duetwm.train.checkpoint import list_checkpoints, save_checkpoint, trainable_state_dict

    checkpoint, out = Path(checkpoint), Path(out)
    if list_checkpoints(out) and not force:
        raise CheckpointError(f"--out {out} already holds a run (use another directory or --force)")
    enc_sd, pred_sd = read_official_checkpoint(checkpoint)
    model_cfg, enc_dim = vjepa2_ac_model_config(pred_sd, heads=heads, views=("side",))
    width = _encoder_width(enc_sd)
    if width is not None and width != enc_dim:
        raise CheckpointError(
            f"{checkpoint}: the encoder's patch_embed.proj.weight is {width} wide, the "
            f"predictor's predictor_embed expects {enc_dim}"
        )
    enc_cfg = EncoderConfig(name="vjepa2", path=encoder_path or DEFAULT_ENCODER, image_size=IMAGE_SIZE)
    encoder = build_encoder(enc_cfg, device="cpu")
    if encoder.dim != enc_dim:
        raise CheckpointError(
            f"encoder {enc_cfg.path!r} is {encoder.dim} wide; the V-JEPA 2-AC predictor in "
            f"{checkpoint} was trained on a {enc_dim}-wide encoder (ViT-g/16: 1408)"
        )
    # the data it was trained on: DROID, left exterior camera (for fine-tuning or validation from this run)
    data = DataConfig(sources=[SourceConfig(format="droid-raw", root="data/droid_raw", side_camera="left")])
    cfg = Config(name=name, encoder=enc_cfg, model=model_cfg, data=data)
    model = build_world_model(model_cfg, enc_dim, tuple(encoder.patch_grid))
    load_into(model.predictors["side"], pred_sd)
    source = {
        "format": "vjepa2-ac",
        "file": checkpoint.name,
        "sha256": file_sha256(checkpoint),
        "encoder_tensors": len(enc_sd),
        "encoder_params": int(sum(t.numel() for t in enc_sd.values() if isinstance(t, torch.Tensor))),
    }
    meta = {
        "encoder_fingerprint": encoder.fingerprint(),
        "enc_dim": int(enc_dim),
        "patch_grid": [int(g) for g in encoder.patch_grid],
        "image_size": IMAGE_SIZE,
        "source": source,
    }
    out.mkdir(parents=True, exist_ok=True)
    yaml_text = cfg.to_yaml()
    (out / "config.yaml").write_text(yaml_text)
    state = {"step": 0, "flops_done": 0.0, "imported": source}
    return save_checkpoint(
        out, 0, model_state=trainable_state_dict(model), state=state, config_yaml=yaml_text, meta=meta, keep_last=1
    )


def run(args) -> int:
    ckpt = import_vjepa2_ac(
        args.checkpoint, args.out, encoder_path=args.encoder_path, name=args.name, heads=args.heads, force=args.force
    )
    print(
        f"imported {args.checkpoint} -> {ckpt} (single view 'side' = left exterior camera, 256 px, "
        f"rope vjepa2); plan with: duet eval --checkpoint {args.out} --suite reach"
    )
    return 0


def add_parser(subparsers) -> None:
    summary = "turn an external checkpoint into a run directory (vjepa2-ac)"
    p = add_command(subparsers, "import", run, help=summary, description=__doc__.split("\n\n")[0])
    p.add_argument("format", choices=("vjepa2-ac",), help="the checkpoint's format: Meta's V-JEPA 2-AC file")
    p.add_argument("checkpoint", help="the official file ({'encoder': ..., 'predictor': ...})")
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument(
        "--encoder-path",
        default=None,
        help=f"hub id or save_pretrained directory of the V-JEPA 2 encoder (default {DEFAULT_ENCODER})",
    )
    p.add_argument("--name", default="vjepa2-ac", help="run name (the row name in duet eval tables)")
    p.add_argument("--heads", type=int, default=None, help="attention heads (default width / 64, V-JEPA 2's)")
    p.add_argument("--force", action="store_true", help="overwrite a run already in --out")
