"""Shared fixtures for the serving tests: a tiny real checkpoint, goal files, analytic policies, DROID requests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from duetwm.plan.analytic import AnalyticWorldModel
from duetwm.plan.config import PlanConfig
from duetwm.serve.config import SafetyConfig, ServeConfig
from duetwm.serve.policy import Goal, Policy
from duetwm.serve.safety import DecisionLog
from duetwm.sim.kinematics import HOME_Q, PandaKinematics

IMAGE = 64  # px; the tiny checkpoint's encoder runs at this size

# A workspace for robosuite's Panda base frame (the home eef is 5 cm above the base, the table lower).
SIM_SAFETY = dict(workspace_min=(0.2, -0.5, -0.15), workspace_max=(0.8, 0.5, 0.6), table_height=-0.15)


def write_tiny_checkpoint(run_dir: Path) -> Path:
    """A randomly initialised but real DUET world model (EfficientNet-Lite0 at 64 px) saved as a run."""
    import torch

    from duetwm.config import load_config
    from duetwm.encoders.build import build_encoder
    from duetwm.models.world_model import build_world_model
    from duetwm.train.checkpoint import save_checkpoint, trainable_state_dict

    cfg = load_config(
        {
            "name": "tiny-serve",
            "encoder": {"name": "efficientnet-lite0", "image_size": IMAGE, "block": 10},
            "model": {
                "variant": "duet",
                "depth": 1,
                "width": 32,
                "heads": 2,
                "xattn_depth": 1,
                "xattn_heads": 4,
                "max_frames": 8,
            },
            "plan": {"samples": 16, "topk": 4, "iterations": 1, "horizon": 1, "chunk_size": 16},
        }
    )
    enc = build_encoder(cfg.encoder)
    torch.manual_seed(0)
    model = build_world_model(cfg.model, enc_dim=enc.dim, patch_grid=enc.patch_grid)
    meta = {"encoder_fingerprint": enc.fingerprint(), "enc_dim": enc.dim, "patch_grid": list(enc.patch_grid)}
    save_checkpoint(run_dir, 1, model_state=trainable_state_dict(model), state={}, config_yaml=cfg.to_yaml(), meta=meta)
    return run_dir


def write_goal_dir(folder: Path, state: np.ndarray | None = None, seed: int = 0) -> Path:
    """side.png + wrist.png (+ state.json) goal folder."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for view in ("side", "wrist"):
        Image.fromarray(rng.integers(0, 255, (IMAGE, IMAGE, 3), dtype=np.uint8)).save(folder / f"{view}.png")
    if state is not None:
        (folder / "state.json").write_text(json.dumps([float(x) for x in state]))
    return folder


def home_state() -> np.ndarray:
    return PandaKinematics().fk_state(HOME_Q)


def analytic_policy(
    goal_state: np.ndarray | None,
    *,
    samples: int = 64,
    safety: dict | None = None,
    log_path=None,
    plan: dict | None = None,
    **serve_kw,
) -> Policy:
    """The analytic (pose-based) world model behind a real CEM planner and the Panda model."""
    model = AnalyticWorldModel()
    plan_cfg = PlanConfig(samples=samples, topk=max(4, samples // 8), iterations=2, temperature=0.1, **(plan or {}))
    cfg = ServeConfig(safety=SafetyConfig(**{**SIM_SAFETY, **(safety or {})}), **serve_kw)
    img = np.zeros((IMAGE, IMAGE, 3), np.uint8)
    goal = None if goal_state is None else Goal({"side": img, "wrist": img}, np.asarray(goal_state, float))
    return Policy(model, plan_cfg, cfg, goal=goal, decision_log=DecisionLog(log_path))


def droid_request(q: np.ndarray, gripper: float = 0.0, seed: int = 0, size: int = IMAGE, **extra) -> dict:
    """An inference request with the DROID keys."""
    rng = np.random.default_rng(seed)
    req = {
        "observation/exterior_image_1_left": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image_left": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
        "observation/joint_position": np.asarray(q, dtype=np.float64),
        "observation/gripper_position": np.array([gripper]),
        "prompt": "reach the goal",
    }
    req.update(extra)
    return req
