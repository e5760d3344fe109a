"""The receding-horizon (MPC) controller: encode, plan, execute the first m actions, repeat.

``run_episode(env, policy, seed)`` drives any environment with the simulator's interface
(``reset(seed) -> obs``, ``step(action) -> (obs, info)``, ``goal_observation() -> obs``) until the
task reports success or the step budget runs out, logging per step the cost, the chosen action and
the position / orientation errors to the goal pose, and optionally writing a video
(side | wrist | goal side | goal wrist).

Policies share one small interface, so the learned planner and the model-free baselines run through
the same loop and are measured the same way:

- :class:`PlannerPolicy`: a world model + :class:`~duetwm.plan.cem.CEMPlanner`; the goal is encoded
  once per goal (once per episode, again when a multi-stage task moves to its next goal), the
  current observation once per planning step;
- :class:`ZeroPolicy` (never moves), :class:`RandomPolicy` (samples the planner's initial proposal),
  :class:`CallablePolicy` (wraps a function ``(obs, goal_state) -> action``, e.g. a scripted oracle).

Multi-stage tasks: when ``env.stage`` changes (e.g. reach -> grasp -> lift) the controller asks the
environment for the new ``goal_observation()`` and resets the policy's goal (and discards the rest of
the executed chunk).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from duetwm import geometry
from duetwm.errors import SimulationUnstable
from duetwm.plan.cem import CEMPlanner, build_planner, shift_plan
from duetwm.plan.config import PlanConfig

# --------------------------------------------------------------------------------------------- policies


def images_to_tensor(image: np.ndarray) -> torch.Tensor:
    """``uint8 [H, W, 3]`` -> ``uint8 [1, 3, H, W]`` (the encoder interface's layout)."""
    arr = np.ascontiguousarray(np.asarray(image))
    return torch.from_numpy(arr).permute(2, 0, 1).unsqueeze(0).contiguous()


def encode_observation(model, obs: dict) -> dict[str, torch.Tensor]:
    """Latents ``{view: [P, D]}`` of one observation for the model's views.

    Models that compute latents from the state (the analytic test model) provide
    ``encode_observation(obs)``; learned models go through ``model.encode(images)``.
    """
    if hasattr(model, "encode_observation"):
        return model.encode_observation(obs)
    with torch.no_grad():
        z = model.encode({v: images_to_tensor(obs[v]) for v in model.views})  # {v: [1, P, D]}
    return {v: z[v][0] for v in model.views}


class Policy:
    """What the MPC loop drives: ``set_goal(goal_obs)`` then ``act(obs) -> (actions [m, 7], info)``."""

    name = "policy"

    def set_goal(self, goal_obs: dict) -> None:
        self.goal_obs = goal_obs

    def act(self, obs: dict) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


class PlannerPolicy(Policy):
    """Latent planning with a world model: encodes, plans with CEM/MPPI, returns the first m actions.

    Args:
        model: world model (``views``, ``rollout``, ``encode`` or ``encode_observation``).
        cfg: planner settings (``execute`` = m, ``warm_start``).
        seed: seed of the planner's ``torch.Generator`` for this episode (shared across models).
    """

    name = "cem"

    def __init__(self, model, cfg: PlanConfig, seed: int = 0):
        self.model = model
        self.cfg = cfg
        self.planner: CEMPlanner = build_planner(cfg)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.goal_z = None
        self.prev_plan = None

    def set_goal(self, goal_obs: dict) -> None:
        super().set_goal(goal_obs)
        self.goal_z = encode_observation(self.model, goal_obs)  # once per goal
        self.prev_plan = None

    def act(self, obs: dict) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        z = encode_observation(self.model, obs)  # once per step
        t_enc = time.perf_counter() - t0
        init = shift_plan(self.prev_plan, self.cfg.execute) if (self.cfg.warm_start and self.prev_plan is not None) else None
        res = self.planner.plan(self.model, z, torch.as_tensor(obs["state"], dtype=torch.float32), self.goal_z,
                                self.generator, init_mean=init)
        self.prev_plan = res.actions
        info = {"cost": res.cost, "view_costs": res.info["view_costs"], "best_sample_cost": res.info["best_sample_cost"],
                "plan_seconds": res.info["seconds"], "encode_seconds": t_enc}
        return res.actions[: self.cfg.execute].numpy().astype(np.float64), info


class ZeroPolicy(Policy):
    """Baseline that never moves (its final error is the initial error)."""

    name = "zero"

    def act(self, obs):
        return np.zeros((1, 7)), {}


class RandomPolicy(Policy):
    """Baseline that executes samples of the planner's initial proposal ``N(0, init_std)``, clipped."""

    name = "random"

    def __init__(self, cfg: PlanConfig, seed: int = 0):
        self.std = np.asarray(cfg.init_std, dtype=np.float64)
        self.bound = np.asarray(cfg.max_action, dtype=np.float64)
        self.rng = np.random.default_rng(int(seed))

    def act(self, obs):
        return np.clip(self.rng.normal(0.0, self.std)[None], -self.bound, self.bound), {}


class CallablePolicy(Policy):
    """Wraps ``fn(obs, goal_obs) -> action [7]`` (e.g. the simulator's scripted oracle)."""

    def __init__(self, fn: Callable, name: str = "oracle"):
        self.fn, self.name = fn, name

    def act(self, obs):
        return np.asarray(self.fn(obs, self.goal_obs), dtype=np.float64).reshape(1, 7), {}


# ------------------------------------------------------------------------------------------- the loop


def pose_errors(state: np.ndarray, goal_state: np.ndarray) -> tuple[float, float]:
    """(position error in metres, orientation error in degrees) between two states ``[7]``."""
    state, goal_state = np.asarray(state, dtype=np.float64), np.asarray(goal_state, dtype=np.float64)
    pos = float(geometry.position_error(state[:3], goal_state[:3]))
    ang = float(np.degrees(geometry.euler_orientation_error(state[3:6], goal_state[3:6])))
    return pos, ang


class VideoWriter:
    """Writes ``side | wrist | goal side | goal wrist`` frames to an MP4 with PyAV (atomically on close)."""

    def __init__(self, path: str | Path, fps: int = 10):
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(self.path.name + ".tmp.mp4")
        self.container = av.open(str(self.tmp), mode="w")
        self.fps = fps
        self.stream = None

    def add(self, obs: dict, goal_obs: dict) -> None:
        import av

        tiles = [np.asarray(o[v]) for o in (obs, goal_obs) for v in ("side", "wrist") if v in o]
        h = min(t.shape[0] for t in tiles)
        frame = np.concatenate([t[:h] for t in tiles], axis=1)
        frame = frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]  # even sides for yuv420p
        if self.stream is None:
            self.stream = self.container.add_stream("libx264", rate=self.fps)
            self.stream.width, self.stream.height = frame.shape[1], frame.shape[0]
            self.stream.pix_fmt = "yuv420p"
        for packet in self.stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
            self.container.mux(packet)

    def close(self) -> None:
        if self.stream is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
        self.container.close()
        os.replace(self.tmp, self.path)


def write_json(path: str | Path, data) -> None:
    """Write JSON atomically (``path.tmp`` then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _stage_name(env):
    stage = getattr(env, "stage", None)
    return getattr(stage, "name", stage)


def run_episode(env, policy: Policy, seed: int, max_steps: int | None = None, video: str | Path | None = None,
                log_path: str | Path | None = None, stop_on_success: bool = False, progress: bool = False) -> dict:
    """Run one closed-loop episode; returns (and optionally writes) its JSON-able record.

    Args:
        env: simulator environment (see the module docstring); its step ``info`` may carry ``success``
            (this step within tolerance), ``episode_success`` (every stage succeeded at some step) and
            ``stage``; ``env.stage`` / ``env.episode_summary()`` are used when present.
        policy: what chooses the actions.
        seed: episode seed passed to ``env.reset``.
        max_steps: step budget (``None``: ``env.episode_steps``, the task's budget).
        video: MP4 path for ``side | wrist | goal`` frames (``None``: no video).
        log_path: where to write the record as JSON (``None``: not written).
        stop_on_success: end the episode at the first success (default: run the whole budget, so the
            final errors include what happens after success, as in the paper).

    Returns:
        ``{"success", "unstable_step", "steps", "final_position_error" (m), "final_orientation_error" (deg),
        "stages", "seconds", "log": [per-step dicts]}``; ``stages`` maps each stage of the task to its
        success; ``unstable_step`` is the step in which the environment raised
        :class:`~duetwm.errors.SimulationUnstable` (``None``: none): the episode ends there and counts as
        a failure.
    """
    t0 = time.perf_counter()
    budget = int(max_steps if max_steps is not None else getattr(env, "episode_steps", None) or env.max_steps)
    obs = env.reset(seed)
    goal = env.goal_observation()
    goal_stage = _stage_name(env)
    policy.set_goal(goal)
    writer = VideoWriter(video) if video else None
    if writer:
        writer.add(obs, goal)
    log, steps, success, unstable = [], 0, False, None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=budget, desc=f"{policy.name} seed {seed}", leave=False)
    try:
        while steps < budget and not (stop_on_success and success) and unstable is None:
            actions, pinfo = policy.act(obs)
            for action in actions:
                if steps >= budget:
                    break
                try:
                    obs, info = env.step(np.asarray(action, dtype=np.float64))
                except SimulationUnstable:
                    unstable = steps + 1  # the physics blew up: the run ends as a failure
                    break
                steps += 1
                if bar:
                    bar.update(1)
                pos, ang = pose_errors(obs["state"], goal["state"])
                success = bool(info.get("episode_success", success or info.get("success", False)))
                entry = {"step": steps, "action": [float(a) for a in action], "position_error": pos,
                         "orientation_error": ang, "success": success}
                entry.update(pinfo)
                if "stage" in info:
                    entry["stage"] = info["stage"]
                log.append(entry)
                if writer:
                    writer.add(obs, goal)
                if stop_on_success and success:
                    break
                stage = _stage_name(env)
                if stage != goal_stage:  # a multi-stage task moved on: plan towards its next goal
                    goal, goal_stage = env.goal_observation(), stage
                    policy.set_goal(goal)
                    break
    finally:
        if writer:
            writer.close()
        if bar:
            bar.close()
    pos, ang = pose_errors(obs["state"], goal["state"])  # after an instability: the last good observation
    stages = {}
    if hasattr(env, "episode_summary") and unstable is None:
        summary = env.episode_summary()
        stages = {s["stage"]: bool(s["success"]) for s in summary["stages"]}
        success = bool(summary["success"])
    record = {
        "policy": policy.name,
        "seed": int(seed),
        "success": success and unstable is None,
        "unstable_step": unstable,
        "steps": steps,
        "final_position_error": pos,
        "final_orientation_error": ang,
        "stages": stages if len(stages) > 1 else {},
        "seconds": time.perf_counter() - t0,
        "log": log,
    }
    if log_path:
        write_json(log_path, record)
    return record
