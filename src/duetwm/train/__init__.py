"""Training: trainer, LR schedule, checkpoints, frozen-feature cache, distributed setup (docs/training.md).

Public API (imported lazily, so ``import duetwm.train`` and its config stay light)::

    train(cfg, out_dir, sources=None, cache_dir=None, max_steps=None, resume=False, device=None) -> summary
    encode_dataset(cfg, out_dir, sources=None, device=None) -> manifest
    load_world_model(run_dir_or_checkpoint, device="cpu", with_encoder=True) -> (model, cfg)
"""

from duetwm._lazy import lazy_exports

_LAZY = {
    "train": "duetwm.train.trainer",
    "NonFiniteLossError": "duetwm.train.trainer",
    "encode_dataset": "duetwm.train.cache",
    "FeatureCache": "duetwm.train.cache",
    "load_world_model": "duetwm.train.checkpoint",
    "latest_checkpoint": "duetwm.train.checkpoint",
    "lr_at": "duetwm.train.schedule",
}

__all__ = list(_LAZY)


__getattr__ = lazy_exports(__name__, _LAZY)
