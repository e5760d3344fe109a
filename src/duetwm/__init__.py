"""duetwm: cross-view latent world models and latent planning for robot manipulation (DUET-DINO)."""

__version__ = "0.1.0"


def load_world_model(source, revision=None, *, device="cpu", with_encoder=True, cache_dir=None):
    """``(model, cfg)``: a trained world model from a local run / checkpoint directory or a Hugging Face
    hub repo id ``"user/repo"`` (at ``revision``); see :func:`duetwm.train.checkpoint.load_world_model`."""
    from duetwm.train.checkpoint import load_world_model as _load

    return _load(source, device=device, with_encoder=with_encoder, revision=revision, cache_dir=cache_dir)
