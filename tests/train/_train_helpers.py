"""Tiny real data and configs for the training tests (LeRobot v3 written by duetwm.data.testing)."""

from pathlib import Path

from duetwm.config import load_config

N_EPISODES, LENGTH = 6, 20


def write_tiny_dataset(root: Path) -> Path:
    """6 LeRobot episodes of 20 rows at 15 Hz, 32x48 row-coded frames; the root is named ``ds`` so that
    episode ids (``ds/00000i``) and hence the train / val split are the same in every test run."""
    from duetwm.data.testing import write_lerobot

    root = Path(root) / "ds"
    write_lerobot(root, lengths=(LENGTH,) * N_EPISODES, h=32, w=48)
    return root


def tiny_config(data_root, **train):
    """EfficientNet-Lite0 at 32 px (2x2 patches of 112), depth-1 DUET, 4-frame clips every 2 rows."""
    t = {
        "steps": 10,
        "batch_size": 4,
        "lr": 1e-3,
        "warmup_start_lr": 1e-4,
        "warmup_steps": 2,
        "anneal_steps": 3,
        "val_every": 5,
        "log_every": 2,
        "ckpt_every": 5,
        "val_clips": 4,
        "grad_clip": 1.0,
        "cache_shard_frames": 16,
    }
    t.update(train)
    return load_config(
        {
            "name": "tiny",
            "encoder": {"name": "efficientnet-lite0", "image_size": 32, "batch_size": 64},
            "model": {
                "variant": "duet",
                "depth": 1,
                "width": 16,
                "heads": 2,
                "xattn_depth": 1,
                "xattn_heads": 4,
                "max_frames": 8,
            },
            "data": {
                "sources": [{"format": "lerobot", "root": str(data_root)}],
                "frames": 4,
                "fps": 7.5,
                "val_fraction": 0.3,
            },
            "train": t,
        }
    )
