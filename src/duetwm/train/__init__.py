"""Training: trainer, LR schedule, checkpoints, frozen-feature cache, distributed setup (docs/training.md).

Public API (each in its module; ``duetwm.train.config`` does not import torch)::

    trainer.train(cfg, out_dir, sources=None, cache_dir=None, max_steps=None, resume=False, device=None) -> summary
    cache.encode_dataset(cfg, out_dir, sources=None, device=None) -> manifest
    checkpoint.load_world_model(run_dir_or_checkpoint, device="cpu", with_encoder=True) -> (model, cfg)
    checkpoint.latest_checkpoint(run_dir) -> Path | None
"""
